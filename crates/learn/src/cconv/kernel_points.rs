//! KPConv's rigid kernel points as a filter basis (Thomas et al., ICCV 2019;
//! the definition of KPConv-PyTorch, docs/baselines.md §KPConv): K points x̃_k
//! in the ball of radius R, one at its centre, and each neighbour at relative
//! position d weighted on cell k by the linear influence
//! h_k(d) = max(0, 1 − ‖d − x̃_k‖ / σ). The sum is not normalised.

use super::basis::FilterBasis;

/// Kernel points and their influence distance, in units of the search radius R.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KernelPoints<const K: usize> {
    /// x̃_k / R; point 0 is the centre.
    pub points: [[f32; 3]; K],
    /// σ / R.
    pub sigma: f32,
}

/// KPConv's default extent: σ = 0.4 R (`KP_extent` / `conv_radius` = 1.0 / 2.5).
pub const KPCONV_SIGMA: f32 = 0.4;

/// KPConv's default mean radius of the non-centre points, 0.66 R.
pub const KPCONV_RADIUS_RATIO: f32 = 0.66;

impl<const K: usize> KernelPoints<K> {
    /// KPConv's `center` disposition, seeded: point 0 at the centre, the others
    /// placed in the unit ball by gradient descent on a repulsion between the
    /// points (1/‖x̃_i − x̃_j‖) against an attraction to the centre (‖x̃‖²), as
    /// KPConv-PyTorch's `kernel_point_optimization_debug`, then scaled so that
    /// their mean radius is [`KPCONV_RADIUS_RATIO`]; σ = [`KPCONV_SIGMA`].
    /// The same seed gives the same points on every machine (f64, fixed order).
    pub fn disposition(seed: u64) -> Self {
        assert!(
            K >= 2,
            "KPConv needs the centre and at least one more point"
        );
        let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
        let mut next = || {
            // splitmix64
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut p = vec![[0f64; 3]; K];
        for q in p.iter_mut().skip(1) {
            loop {
                let c = [next(), next(), next()].map(|u| 2.0 * u - 1.0);
                if c.iter().map(|x| x * x).sum::<f64>() <= 1.0 {
                    *q = c;
                    break;
                }
            }
        }
        let step = 0.01;
        for _ in 0..2000 {
            let mut grad = vec![[0f64; 3]; K];
            for i in 1..K {
                let g = &mut grad[i];
                for a in 0..3 {
                    g[a] += 2.0 * p[i][a];
                }
                for j in 0..K {
                    if i == j {
                        continue;
                    }
                    let d = [0, 1, 2].map(|a| p[i][a] - p[j][a]);
                    let r2 = d.iter().map(|x| x * x).sum::<f64>().max(1e-9);
                    let r3 = r2 * r2.sqrt();
                    for a in 0..3 {
                        g[a] -= d[a] / r3;
                    }
                }
            }
            for i in 1..K {
                let norm = grad[i].iter().map(|x| x * x).sum::<f64>().sqrt();
                // A bounded step, as KPConv's moving factor: no point jumps.
                let s = step / norm.max(1.0);
                for a in 0..3 {
                    p[i][a] -= s * grad[i][a];
                }
                let r = p[i].iter().map(|x| x * x).sum::<f64>().sqrt();
                if r > 1.0 {
                    p[i] = p[i].map(|x| x / r);
                }
            }
        }
        let mean_r = p[1..]
            .iter()
            .map(|q| q.iter().map(|x| x * x).sum::<f64>().sqrt())
            .sum::<f64>()
            / (K - 1) as f64;
        let scale = KPCONV_RADIUS_RATIO as f64 / mean_r.max(1e-12);
        let mut points = [[0f32; 3]; K];
        for (dst, src) in points.iter_mut().zip(&p) {
            *dst = src.map(|x| (x * scale) as f32);
        }
        KernelPoints {
            points,
            sigma: KPCONV_SIGMA,
        }
    }

    /// h_k of relative position `d_unit` = d / R: max(0, 1 − ‖d/R − x̃_k/R‖ / (σ/R)).
    #[inline(always)]
    pub fn influence(&self, d_unit: [f32; 3], k: usize) -> f32 {
        let p = self.points[k];
        let e = [0, 1, 2].map(|a| d_unit[a] - p[a]);
        let r = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
        (1.0 - r / self.sigma).max(0.0)
    }
}

impl<const K: usize> FilterBasis for KernelPoints<K> {
    // Every pair lists every point (most weights 0): the points a pair reaches
    // vary, and the geometry needs one count.
    const TAPS: usize = K;

    fn cells(&self) -> usize {
        K
    }

    #[inline(always)]
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]) {
        let u = d.map(|x| x * inv_radius);
        for k in 0..K {
            cells[k] = k as u16;
            weights[k] = self.influence(u, k);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_disposition_is_seeded_centred_and_spread() {
        let a = KernelPoints::<15>::disposition(7);
        assert_eq!(a, KernelPoints::<15>::disposition(7));
        assert_ne!(a.points, KernelPoints::<15>::disposition(8).points);
        assert_eq!(a.points[0], [0.0; 3]);
        let radius = |p: [f32; 3]| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        let mean = a.points[1..].iter().map(|&p| radius(p)).sum::<f32>() / 14.0;
        approx::assert_abs_diff_eq!(mean, KPCONV_RADIUS_RATIO, epsilon = 1e-5);
        // Repulsion spreads them: no two closer than a third of the mean radius,
        // and every one inside the ball.
        for i in 0..15 {
            assert!(radius(a.points[i]) <= 1.0);
            for j in 0..i {
                let d = [0, 1, 2].map(|c| a.points[i][c] - a.points[j][c]);
                assert!(radius(d) > 0.22, "points {i} and {j}: {}", radius(d));
            }
        }
    }

    #[test]
    fn influence_is_linear_in_the_distance_and_zero_past_sigma() {
        let kp = KernelPoints::<15>::disposition(1);
        let p = kp.points[3];
        approx::assert_abs_diff_eq!(kp.influence(p, 3), 1.0, epsilon = 1e-6);
        for f in [0.1f32, 0.25, 0.5, 0.9] {
            let at = [p[0] + f * kp.sigma, p[1], p[2]];
            approx::assert_abs_diff_eq!(kp.influence(at, 3), 1.0 - f, epsilon = 1e-5);
        }
        assert_eq!(kp.influence([p[0], p[1] + 1.01 * kp.sigma, p[2]], 3), 0.0);
        // Through pair_taps, in metres: the same numbers, cell k for point k.
        let r = 0.1125f32;
        let (mut cells, mut w) = ([0u16; 15], [0f32; 15]);
        kp.pair_taps([p[0] * r, p[1] * r, p[2] * r], 1.0 / r, &mut cells, &mut w);
        assert_eq!(cells[3], 3);
        approx::assert_abs_diff_eq!(w[3], 1.0, epsilon = 1e-5);
    }
}
