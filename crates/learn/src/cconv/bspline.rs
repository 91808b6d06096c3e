//! SplineCNN's filter basis (Fey et al., CVPR 2018; the definition of
//! pytorch_spline_conv, docs/baselines.md §SplineCNN): the relative position d
//! (‖d‖ ≤ R) becomes pseudo-coordinates u = d / (2R) + ½ ∈ [0, 1]³, and each
//! axis a weights the kernel's K_a cells by an open B-spline of degree m:
//! v = u·(K_a − m), t = v − ⌊v⌋, cells (⌊v⌋ + k) mod K_a for k = 0..=m. A pair
//! touches the tensor product, (m + 1)³ cells. Degree 1 is CConv's trilinear
//! interpolation with the identity mapping and cell centres at the faces.

use super::basis::FilterBasis;

/// An open B-spline kernel of degree `DEGREE` (1, 2 or 3) on a grid of
/// `kernel_size` = [D, H, W] cells along (z, y, x), laid out as CConv's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BSpline<const DEGREE: usize> {
    /// Cells along (z, y, x); each at least `DEGREE + 1`.
    pub kernel_size: [usize; 3],
}

impl<const DEGREE: usize> BSpline<DEGREE> {
    /// A spline of `kernel_size` cells; panics for a degree other than 1–3 or
    /// an axis with fewer cells than the spline has pieces.
    pub fn new(kernel_size: [usize; 3]) -> Self {
        assert!((1..=3).contains(&DEGREE), "B-spline degree {DEGREE}");
        assert!(
            kernel_size.iter().all(|&k| k > DEGREE),
            "a degree-{DEGREE} spline needs more than {DEGREE} cells per axis, not {kernel_size:?}"
        );
        BSpline { kernel_size }
    }

    /// The basis values of one axis at t ∈ [0, 1): Fey et al.'s open spline
    /// pieces (entries past `DEGREE` are 0).
    #[inline(always)]
    pub fn pieces(t: f32) -> [f32; 4] {
        let s = 1.0 - t;
        match DEGREE {
            1 => [s, t, 0.0, 0.0],
            2 => [0.5 * s * s, -t * t + t + 0.5, 0.5 * t * t, 0.0],
            _ => [
                s * s * s / 6.0,
                (3.0 * t * t * t - 6.0 * t * t + 4.0) / 6.0,
                (-3.0 * t * t * t + 3.0 * t * t + 3.0 * t + 1.0) / 6.0,
                t * t * t / 6.0,
            ],
        }
    }
}

impl<const DEGREE: usize> FilterBasis for BSpline<DEGREE> {
    const TAPS: usize = (DEGREE + 1) * (DEGREE + 1) * (DEGREE + 1);

    fn cells(&self) -> usize {
        self.kernel_size.iter().product()
    }

    /// Tap j = kx + (m + 1)(ky + (m + 1) kz).
    #[inline(always)]
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]) {
        let [kd, kh, kw] = self.kernel_size;
        // Axis a of d (x, y, z) has the kernel extent W, H, D.
        let sizes = [kw, kh, kd];
        let mut first = [0usize; 3];
        let mut w = [[0f32; 4]; 3];
        for a in 0..3 {
            let k = sizes[a];
            let u = (0.5 * d[a] * inv_radius + 0.5).clamp(0.0, 1.0);
            let v = u * (k - DEGREE) as f32;
            let lo = (v as usize).min(k - DEGREE);
            first[a] = lo;
            w[a] = Self::pieces(v - lo as f32);
        }
        let n = DEGREE + 1;
        for kz in 0..n {
            let iz = (first[2] + kz) % kd;
            for ky in 0..n {
                let iy = (first[1] + ky) % kh;
                for kx in 0..n {
                    let ix = (first[0] + kx) % kw;
                    let j = kx + n * (ky + n * kz);
                    cells[j] = (iz * kh * kw + iy * kw + ix) as u16;
                    weights[j] = w[0][kx] * w[1][ky] * w[2][kz];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cconv::{CoordinateMapping, TrilinearCube};

    fn partition_of_unity<const M: usize>() {
        let s = BSpline::<M>::new([5, 6, 7]);
        let mut cells = vec![0u16; BSpline::<M>::TAPS];
        let mut w = vec![0f32; BSpline::<M>::TAPS];
        for k in 0..=200 {
            let t = k as f32 / 200.0;
            let p = BSpline::<M>::pieces(t.min(0.999_999));
            assert!(p.iter().all(|&x| x >= 0.0), "degree {M} at {t}: {p:?}");
            approx::assert_abs_diff_eq!(p.iter().sum::<f32>(), 1.0, epsilon = 1e-6);
            let d = [2.0 * t - 1.0, 0.3 - 0.6 * t, 0.9 * t - 0.45];
            s.pair_taps(d, 1.0, &mut cells, &mut w);
            approx::assert_abs_diff_eq!(w.iter().sum::<f32>(), 1.0, epsilon = 1e-5);
            assert!(cells.iter().all(|&c| (c as usize) < 5 * 6 * 7));
        }
    }

    #[test]
    fn every_degree_is_a_partition_of_unity() {
        partition_of_unity::<1>();
        partition_of_unity::<2>();
        partition_of_unity::<3>();
    }

    #[test]
    fn cubic_pieces_are_the_uniform_b_spline() {
        // At a knot (t = 0) the cubic B-spline is 1/6, 4/6, 1/6; its pieces
        // join with continuous first and second derivatives.
        let p = BSpline::<3>::pieces(0.0);
        for (a, b) in p.iter().zip([1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0, 0.0]) {
            approx::assert_abs_diff_eq!(*a, b, epsilon = 1e-7);
        }
        let h = 1e-3f32;
        let end = BSpline::<3>::pieces(1.0 - h);
        let start = BSpline::<3>::pieces(h);
        // The basis function that is piece k + 1 at t → 1⁻ is piece k at 0⁺.
        for k in 0..3 {
            approx::assert_abs_diff_eq!(end[k + 1], start[k], epsilon = 2e-3);
        }
    }

    #[test]
    fn degree_one_is_cconvs_trilinear_cube_with_the_identity_mapping() {
        let spline = BSpline::<1>::new([4, 4, 4]);
        let cube = TrilinearCube {
            kernel_size: [4, 4, 4],
            mapping: CoordinateMapping::Identity,
            align_corners: true,
            offset: [0.0; 3],
        };
        let mut cells = [0u16; 8];
        let mut w = [0f32; 8];
        let r = 0.1125f32;
        for k in 0..1000 {
            let f = |s: u32| ((k * 7919 + s * 104_729) % 1000) as f32 / 1000.0 - 0.5;
            let d = [f(1), f(2), f(3)].map(|c| 2.0 * c * r);
            spline.pair_taps(d, 1.0 / r, &mut cells, &mut w);
            let q = crate::cconv::trilinear::map_to_cube(CoordinateMapping::Identity, d, 1.0 / r);
            let (cc, cw) = cube.corners(q);
            // The same weight on every cell (the spline wraps where the cube
            // clamps, with weight 0 there).
            let mut ours = [0f32; 64];
            let mut theirs = [0f32; 64];
            for j in 0..8 {
                ours[cells[j] as usize] += w[j];
                theirs[cc[j] as usize] += cw[j];
            }
            for c in 0..64 {
                approx::assert_abs_diff_eq!(ours[c], theirs[c], epsilon = 1e-6);
            }
        }
    }
}
