//! CConv's filter basis (docs/cconv_spec.md §2.3–2.5): the relative position,
//! scaled to the unit ball, is mapped into the cube [-½, ½]³ and interpolated
//! trilinearly between the 8 nearest cells of a D × H × W grid of filter values.

use super::basis::FilterBasis;

/// How a relative position in the ball of radius R maps to the filter cube
/// (docs/cconv_spec.md §2.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum CoordinateMapping {
    /// `q = d / E`: no ball-to-cube mapping.
    Identity,
    /// Radial stretch of the sphere onto the cube surface.
    BallToCubeRadial,
    /// Volume-preserving map (sphere → cylinder → cube); the model's choice.
    BallToCubeVolumePreserving,
}

impl CoordinateMapping {
    /// Parses Open3D's names (`identity`, `ball_to_cube_radial`,
    /// `ball_to_cube_volume_preserving`).
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "identity" => Some(Self::Identity),
            "ball_to_cube_radial" => Some(Self::BallToCubeRadial),
            "ball_to_cube_volume_preserving" => Some(Self::BallToCubeVolumePreserving),
            _ => None,
        }
    }
}

/// Volume-preserving ball → cube map of p ∈ unit ball, result in [-1, 1]³
/// (before the ½ scaling), docs/cconv_spec.md §2.3 (a)+(b); f32 like Open3D's CPU op.
/// Both branches of each case are computed and one is selected, so that loops
/// over many points vectorise; the selected value is the same expression.
#[inline(always)]
fn ball_to_cube_volume_preserving(p: [f32; 3]) -> [f32; 3] {
    let [px, py, pz] = p;
    let n2 = px * px + py * py + pz * pz;
    let n = n2.sqrt();
    let xy2 = px * px + py * py;
    // (a) sphere → cylinder with axis z: the caps, or the side.
    let cap = 1.25 * pz * pz > xy2;
    let s = if cap {
        (3.0 * n / (n + pz.abs())).sqrt()
    } else {
        n / xy2.sqrt()
    };
    let (x, y) = (s * px, s * py);
    let z = if cap { n.copysign(pz) } else { 1.5 * pz };
    // (b) cylinder → cube in x, y: the axis |x| or |y| is the larger.
    let t = (x * x + y * y).sqrt();
    let four_over_pi = 4.0 / std::f32::consts::PI;
    let x_major = y.abs() <= x.abs();
    let (major, minor) = if x_major { (x, y) } else { (y, x) };
    let c_major = t.copysign(major);
    let c_minor = c_major * four_over_pi * atan_unit(minor / major);
    let (cx, cy) = if x_major {
        (c_major, c_minor)
    } else {
        (c_minor, c_major)
    };
    if n2 < 1e-12 {
        [0.0; 3]
    } else if x * x + y * y < 1e-12 {
        [0.0, 0.0, z]
    } else {
        [cx, cy, z]
    }
}

/// atan(r) for |r| ≤ 1 (the minor/major ratio above), branch-free: Cephes'
/// single-precision reduction at tan(π/8) and its degree-9 polynomial, within
/// 3 ulp of the C library's `atanf` (tested over [-1, 1]).
#[inline(always)]
fn atan_unit(r: f32) -> f32 {
    let a = r.abs();
    let reduce = a > 0.414_213_57;
    let x = if reduce { (a - 1.0) / (a + 1.0) } else { a };
    let base = if reduce {
        std::f32::consts::FRAC_PI_4
    } else {
        0.0
    };
    let z = x * x;
    let poly =
        (((8.053_744e-2 * z - 1.387_768_6e-1) * z + 1.997_771_1e-1) * z - 3.333_295e-1) * z * x + x;
    (base + poly).copysign(r)
}

/// Filter-cube coordinate q ∈ [-½, ½]³ of the relative position d = x_i - x for
/// a ball of radius R.
#[inline(always)]
pub fn map_to_cube(mapping: CoordinateMapping, d: [f32; 3], inv_radius: f32) -> [f32; 3] {
    let p = d.map(|c| c * inv_radius);
    match mapping {
        CoordinateMapping::Identity => p.map(|c| 0.5 * c),
        CoordinateMapping::BallToCubeRadial => {
            let rho = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let m = p[0].abs().max(p[1].abs()).max(p[2].abs());
            if m < 1e-8 {
                [0.0; 3]
            } else {
                p.map(|c| 0.5 * c * rho / m)
            }
        }
        CoordinateMapping::BallToCubeVolumePreserving => {
            ball_to_cube_volume_preserving(p).map(|c| 0.5 * c)
        }
    }
}

/// The trilinear cube of a [`super::geometry::ConvConfig`] (its basis settings).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrilinearCube {
    /// Filter cells [D, H, W] along (z, y, x).
    pub kernel_size: [usize; 3],
    /// Ball → cube map.
    pub mapping: CoordinateMapping,
    /// Cell centres at the cube's faces (Open3D's `align_corners`).
    pub align_corners: bool,
    /// Filter offset (used only without align_corners).
    pub offset: [f32; 3],
}

impl TrilinearCube {
    /// The 8 corners (cell index, weight) of q ∈ [-½, ½]³ (docs/cconv_spec.md
    /// §2.4–2.5, linear interpolation with clamping). Corner j = cx + 2 cy + 4 cz.
    #[inline(always)]
    pub fn corners(&self, q: [f32; 3]) -> ([u16; 8], [f32; 8]) {
        let [kd, kh, kw] = self.kernel_size;
        // Axis a of q (x, y, z) uses the kernel extent W, H, D.
        let sizes = [kw, kh, kd];
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f32; 3];
        for a in 0..3 {
            let k = sizes[a];
            let u = if self.align_corners {
                (q[a] + 0.5) * (k as f32 - 1.0)
            } else {
                let mut u = q[a] * k as f32 + self.offset[a] + (k / 2) as f32;
                if k % 2 == 0 {
                    u -= 0.5;
                }
                u
            };
            let lo = (u as i64).clamp(0, k as i64 - 1) as usize;
            i0[a] = lo;
            i1[a] = (lo + 1).min(k - 1);
            f[a] = (u - lo as f32).clamp(0.0, 1.0);
        }
        let mut cells = [0u16; 8];
        let mut w = [0f32; 8];
        for j in 0..8 {
            let (cx, cy, cz) = (j & 1, (j >> 1) & 1, (j >> 2) & 1);
            let ix = if cx == 1 { i1[0] } else { i0[0] };
            let iy = if cy == 1 { i1[1] } else { i0[1] };
            let iz = if cz == 1 { i1[2] } else { i0[2] };
            cells[j] = (iz * kh * kw + iy * kw + ix) as u16;
            let wx = if cx == 1 { f[0] } else { 1.0 - f[0] };
            let wy = if cy == 1 { f[1] } else { 1.0 - f[1] };
            let wz = if cz == 1 { f[2] } else { 1.0 - f[2] };
            w[j] = wx * wy * wz;
        }
        (cells, w)
    }
}

impl FilterBasis for TrilinearCube {
    const TAPS: usize = 8;

    fn cells(&self) -> usize {
        self.kernel_size.iter().product()
    }

    #[inline(always)]
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]) {
        let (c, w) = self.corners(map_to_cube(self.mapping, d, inv_radius));
        cells.copy_from_slice(&c);
        weights.copy_from_slice(&w);
    }

    #[inline(always)]
    fn row_taps(
        &self,
        rel: &mut [[f32; 3]],
        inv_radius: f32,
        cells: &mut [u16],
        weights: &mut [f32],
    ) {
        // The cube map as a plain loop over a contiguous array, which the
        // compiler vectorises, with the networks' mapping as a constant so that
        // the loop has no match.
        match self.mapping {
            CoordinateMapping::BallToCubeVolumePreserving => {
                for d in rel.iter_mut() {
                    *d = map_to_cube(
                        CoordinateMapping::BallToCubeVolumePreserving,
                        *d,
                        inv_radius,
                    );
                }
            }
            mapping => {
                for d in rel.iter_mut() {
                    *d = map_to_cube(mapping, *d, inv_radius);
                }
            }
        }
        let taps = cells
            .as_chunks_mut::<8>()
            .0
            .iter_mut()
            .zip(weights.as_chunks_mut::<8>().0);
        for (q, (c8, w8)) in rel.iter().zip(taps) {
            (*c8, *w8) = self.corners(*q);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn ball_maps_into_the_cube(x in -1.0f32..1.0, y in -1.0f32..1.0, z in -1.0f32..1.0) {
            let n = (x * x + y * y + z * z).sqrt();
            prop_assume!(n <= 1.0);
            for m in [CoordinateMapping::Identity, CoordinateMapping::BallToCubeRadial, CoordinateMapping::BallToCubeVolumePreserving] {
                let q = map_to_cube(m, [x, y, z], 1.0);
                prop_assert!(q.iter().all(|c| c.abs() <= 0.5 + 1e-5), "{m:?} {q:?}");
            }
        }
    }

    #[test]
    fn branch_free_atan_is_within_three_ulp() {
        let ulp = |x: f32| f32::from_bits(x.abs().to_bits() + 1) - x.abs();
        let mut worst = 0f32;
        for k in -100_000..=100_000 {
            let r = k as f32 / 100_000.0;
            let (ours, libm) = (atan_unit(r), r.atan());
            worst = worst.max((ours - libm).abs() / ulp(libm).max(f32::MIN_POSITIVE));
        }
        assert!(worst <= 3.0, "{worst} ulp");
    }

    #[test]
    fn volume_preserving_map_fixes_axes_and_fills_the_cube() {
        // The z axis is the cylinder axis: (0, 0, 1) maps to the cube face centre.
        let q = map_to_cube(
            CoordinateMapping::BallToCubeVolumePreserving,
            [0.0, 0.0, 1.0],
            1.0,
        );
        approx::assert_abs_diff_eq!(q[2], 0.5, epsilon = 1e-6);
        // Volume preserving: uniform samples of the ball land uniformly in the cube,
        // so each octant-shell count is balanced; check the mean |q| coordinate.
        let mut sum = 0.0f64;
        let mut n = 0;
        let k = 40;
        for i in 0..k {
            for j in 0..k {
                for l in 0..k {
                    let p = [
                        (i as f32 + 0.5) / k as f32 * 2.0 - 1.0,
                        (j as f32 + 0.5) / k as f32 * 2.0 - 1.0,
                        (l as f32 + 0.5) / k as f32 * 2.0 - 1.0,
                    ];
                    if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= 1.0 {
                        let q = map_to_cube(CoordinateMapping::BallToCubeVolumePreserving, p, 1.0);
                        sum += q[0].abs() as f64;
                        n += 1;
                    }
                }
            }
        }
        // Uniform on [-0.5, 0.5]: E|q_x| = 0.25.
        approx::assert_abs_diff_eq!(sum / n as f64, 0.25, epsilon = 0.01);
    }

    #[test]
    fn trilinear_weights_sum_to_one_and_hit_the_right_cells() {
        let cube = crate::cconv::ConvConfig::default().trilinear();
        let (cells, w) = cube.corners([0.5, 0.5, 0.5]);
        // u = 3 on every axis: all corners in the last cell (3, 3, 3) = 63.
        assert!(cells.iter().all(|&c| c == 63));
        approx::assert_abs_diff_eq!(w.iter().sum::<f32>(), 1.0, epsilon = 1e-6);
        let (cells, w) = cube.corners([-0.5, -0.5, -0.5]);
        assert_eq!(cells[0], 0);
        approx::assert_abs_diff_eq!(w[0], 1.0, epsilon = 1e-6);
        // A 3×4×5 kernel: x uses 5 cells, z uses 3.
        let cube = TrilinearCube {
            kernel_size: [3, 4, 5],
            ..cube
        };
        let (cells, _) = cube.corners([0.5, -0.5, 0.5]);
        // (ix, iy, iz) = (4, 0, 2): iz·H·W + iy·W + ix
        assert_eq!(cells[0], 2 * 4 * 5 + 4);
    }
}
