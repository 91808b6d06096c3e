//! The kernels of Macklin & Müller 2013 (docs/pbf.md, "Kernels"), all of support
//! h = `radius`: poly6 `W(r) = 315/(64π h⁹) (h² − r²)³` for the density, XSPH and
//! the cohesion's neighbour weights, the spiky gradient `∇W(x) = −45/(π h⁶) (h −
//! r)² x/r` for every gradient, and the cohesion kernel of the SPNets PBF (the
//! public proxy of FleX's fluid step) `C(q) = −6q³ + 7q² − 1`, q = r/h: repulsive
//! below h/2, attractive from h/2 to h.

use crate::params::RestPacking;
use micelle_core::poly6::Poly6;

/// The poly6 and spiky kernels of support `h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Kernels {
    h: f32,
    h2: f32,
    poly6: Poly6,
    spiky: f32,
}

impl Kernels {
    /// The kernels of support `h` (m).
    pub fn new(h: f32) -> Kernels {
        let pi = std::f32::consts::PI;
        Kernels {
            h,
            h2: h * h,
            poly6: Poly6::new(h),
            spiky: -45.0 / (pi * h.powi(6)),
        }
    }

    /// Support h (m).
    pub fn support(&self) -> f32 {
        self.h
    }

    /// Poly6 `W` at squared distance `r2` (1/m³).
    #[inline(always)]
    pub fn w(&self, r2: f32) -> f32 {
        self.poly6.w(r2)
    }

    /// Spiky `∇W(x)` for the offset `x` = x_i − x_j at distance `r` (1/m⁴); zero
    /// at r = 0 and beyond h.
    #[inline(always)]
    pub fn grad(&self, x: [f32; 3], r: f32) -> [f32; 3] {
        if r >= self.h || r <= 1e-9 * self.h {
            return [0.0; 3];
        }
        let d = self.h - r;
        let s = self.spiky * d * d / r;
        [s * x[0], s * x[1], s * x[2]]
    }

    /// The poly6 kernel's mass beyond a plane at distance `d` from its centre,
    /// `Φ(d) = ∫_{z > d} W`, and `Φ'(d)`: `Φ(d) = 315/(256 h⁹) ∫_d^h (h² −
    /// z²)⁴ dz` (½ at d = 0, 0 from h on). A half-space of fluid at ρ0 beyond
    /// a plane adds `ρ0 Φ(d)` to a particle's kernel sum.
    #[inline(always)]
    pub fn half_space(&self, d: f32) -> (f32, f32) {
        if d >= self.h {
            return (0.0, 0.0);
        }
        let d = d.max(0.0);
        let (h, h2) = (self.h, self.h2);
        let f = |z: f32| {
            let z2 = z * z;
            z * (h2 * h2 * h2 * h2
                - z2 * (4.0 / 3.0 * h2 * h2 * h2
                    - z2 * (6.0 / 5.0 * h2 * h2 - z2 * (4.0 / 7.0 * h2 - z2 / 9.0))))
        };
        let c = 315.0 / (256.0 * h.powi(9));
        let e = h2 - d * d;
        (c * (f(h) - f(d)), -c * e * e * e * e)
    }

    /// The cohesion kernel `C(r/h)` (dimensionless), zero beyond h.
    #[inline(always)]
    pub fn cohesion(&self, r: f32) -> f32 {
        let q = r / self.h;
        if q >= 1.0 {
            return 0.0;
        }
        (-6.0 * q + 7.0) * q * q - 1.0
    }
}

/// The rest state of a fluid at spacing `rest` (FleX derives the rest density
/// "from the rest distance and radius"; docs/pbf.md, "Rest density"): the kernel
/// sum of a particle in the lattice `packing` of nearest distance `rest`,
/// itself included, and the λ denominator `Σ_k |∇_k C|²` of that particle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RestState {
    /// ρ0: number density by the poly6 kernel (1/m³).
    pub density: f32,
    /// `ρ0² Σ_k |∇_k C|²` at rest (1/m⁸): the scale of the constraint mixing.
    pub grad_sq: f32,
    /// Neighbours within h (the particle itself not counted).
    pub neighbours: usize,
}

/// The rest state of lattice `packing` at spacing `rest` with the kernels `k`.
pub fn rest_state(k: &Kernels, rest: f32, packing: RestPacking) -> RestState {
    let h = k.support();
    let n = (h / rest).ceil() as i32 + 1;
    let mut density = k.w(0.0) as f64;
    let mut sum_grad = [0.0f64; 3];
    let mut grad_sq = 0.0f64;
    let mut neighbours = 0;
    // Cubic: one point per cell of side `rest`. Close packed: FCC (as dense
    // as a hexagonal close packing), the cube corners and face centres of
    // cell a = √2 · rest.
    let (a, basis): (f64, &[[f64; 3]]) = match packing {
        RestPacking::Cubic => (rest as f64, &[[0.0, 0.0, 0.0]]),
        RestPacking::ClosePacked => (
            std::f64::consts::SQRT_2 * rest as f64,
            &[
                [0.0, 0.0, 0.0],
                [0.5, 0.5, 0.0],
                [0.5, 0.0, 0.5],
                [0.0, 0.5, 0.5],
            ],
        ),
    };
    for i in -n..=n {
        for j in -n..=n {
            for l in -n..=n {
                for b in basis {
                    let p = [
                        (i as f64 + b[0]) * a,
                        (j as f64 + b[1]) * a,
                        (l as f64 + b[2]) * a,
                    ];
                    let r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
                    if r2 == 0.0 || r2 >= (h * h) as f64 {
                        continue;
                    }
                    neighbours += 1;
                    let x = p.map(|c| c as f32);
                    density += k.w(r2 as f32) as f64;
                    let g = k.grad(x, (r2 as f32).sqrt());
                    for c in 0..3 {
                        sum_grad[c] += g[c] as f64;
                    }
                    grad_sq += g.iter().map(|&g| (g * g) as f64).sum::<f64>();
                }
            }
        }
    }
    let self_sq: f64 = sum_grad.iter().map(|g| g * g).sum();
    RestState {
        density: density as f32,
        grad_sq: (grad_sq + self_sq) as f32,
        neighbours,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poly6_integrates_to_one_and_the_spiky_gradient_is_its_kernel_s_derivative() {
        let k = Kernels::new(0.1);
        // ∫ 4π r² W dr over [0, h].
        let n = 20_000;
        let dr = 0.1 / n as f64;
        let int: f64 = (0..n)
            .map(|i| {
                let r = (i as f64 + 0.5) * dr;
                4.0 * std::f64::consts::PI * r * r * k.w((r * r) as f32) as f64 * dr
            })
            .sum();
        assert!((int - 1.0).abs() < 1e-4, "{int}");
        // Spiky W(r) = 15/(π h⁶)(h − r)³: its derivative at r = 0.04.
        let h = 0.1f32;
        let spiky = |r: f32| 15.0 / (std::f32::consts::PI * h.powi(6)) * (h - r).powi(3);
        let r = 0.04f32;
        let fd = (spiky(r + 1e-4) - spiky(r - 1e-4)) / 2e-4;
        let g = k.grad([r, 0.0, 0.0], r);
        assert!((g[0] - fd).abs() < 1e-3 * fd.abs(), "{} {fd}", g[0]);
        assert_eq!(k.grad([0.0; 3], 0.0), [0.0; 3]);
        assert_eq!(k.w(0.011), 0.0);
    }

    #[test]
    fn the_half_space_mass_is_the_kernel_s_integral_beyond_the_plane() {
        let k = Kernels::new(0.1);
        assert!((k.half_space(0.0).0 - 0.5).abs() < 1e-5);
        assert_eq!(k.half_space(0.1), (0.0, 0.0));
        // A lattice sum over a fine grid beyond z = d, and Φ' by differences.
        let d = 0.03f32;
        let s = 0.002f32;
        let n = (0.1 / s) as i32 + 1;
        let mut sum = 0.0f64;
        for i in -n..=n {
            for j in -n..=n {
                for l in 0..=n {
                    let z = d + (l as f32 + 0.5) * s;
                    let (x, y) = (i as f32 * s, j as f32 * s);
                    sum += k.w(x * x + y * y + z * z) as f64 * (s * s * s) as f64;
                }
            }
        }
        let (phi, dphi) = k.half_space(d);
        assert!((phi as f64 - sum).abs() < 2e-3, "{phi} {sum}");
        let fd = (k.half_space(d + 1e-3).0 - k.half_space(d - 1e-3).0) / 2e-3;
        assert!((dphi - fd).abs() < 1e-3 * fd.abs().max(1.0), "{dphi} {fd}");
    }

    #[test]
    fn cohesion_is_repulsive_below_half_h_and_attractive_above() {
        let k = Kernels::new(0.1);
        assert_eq!(k.cohesion(0.0), -1.0);
        assert!(k.cohesion(0.05).abs() < 1e-6);
        assert!(k.cohesion(0.03) < 0.0 && k.cohesion(0.075) > 0.0);
        assert_eq!(k.cohesion(0.1), 0.0);
    }

    #[test]
    fn the_rest_lattices_at_the_dambreak_spacing_have_their_neighbour_shells() {
        let k = Kernels::new(0.1);
        let fcc = rest_state(&k, 0.055, RestPacking::ClosePacked);
        // FCC shells within 0.1: 12 at 0.055, 6 at 0.0778, 24 at 0.0953.
        assert_eq!(fcc.neighbours, 42);
        // Cubic: 6 at 0.055, 12 at 0.0778, 8 at 0.0953.
        let cubic = rest_state(&k, 0.055, RestPacking::Cubic);
        assert_eq!(cubic.neighbours, 26);
        let sum: f32 = (-2i32..=2)
            .flat_map(|i| (-2i32..=2).flat_map(move |j| (-2i32..=2).map(move |l| (i, j, l))))
            .map(|(i, j, l)| k.w(((i * i + j * j + l * l) as f32) * 0.055 * 0.055))
            .sum();
        assert!((cubic.density - sum).abs() < 1e-3 * sum, "{sum} {cubic:?}");
        // The kernel sums are near the lattices' number densities.
        let n = 1.0 / 0.055f32.powi(3);
        assert!((cubic.density / n - 1.0).abs() < 0.1, "{cubic:?}");
        assert!(
            (fcc.density / (std::f32::consts::SQRT_2 * n) - 1.0).abs() < 0.1,
            "{fcc:?}"
        );
        assert!(cubic.grad_sq > 0.0 && fcc.grad_sq > cubic.grad_sq);
    }
}
