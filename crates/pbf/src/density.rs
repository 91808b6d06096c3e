//! One Jacobi iteration of the density constraint with cohesion (docs/pbf.md,
//! "Density constraint"): every λ from the positions as they are, then every
//! correction from the λ, then the move and the plane collisions.
//!
//! - the constraint is FleX's unilateral one, `C_i = max(ρ_i/ρ0 − 1, 0)`, with
//!   `ρ_i = Σ_j W(x_i − x_j) + solidPressure · ρ0 Σ_planes Φ(d)` over the
//!   particle and its neighbours (poly6) and the planes within h, each
//!   standing for a half-space of fluid at rest (Φ: [`Kernels::half_space`]);
//! - `λ_i = −C_i / (Σ_k |∇_k C_i|² + ε)` (Macklin & Müller 2013, eq. 11), ε the
//!   constraint mixing as a fraction of a particle's value at rest;
//! - `Δp_i = (1/ρ0) Σ_j (λ_i + λ_j) ∇W(x_i − x_j)` (eq. 12, without s_corr: the
//!   unilateral constraint cannot pull particles into clumps);
//! - cohesion `Δc_i = −cohesion · h · Σ_j x̂_ij C(|x_ij|/h) / n_i`, averaged over
//!   the particle's n_i neighbours (the SPNets PBF);
//! - `x_i += (1 + relaxationFactor)(Δp_i + Δc_i)`, then the planes.

use crate::kernel::{Kernels, RestState};
use crate::params::PbfParams;
use crate::planes::{Plane, Sphere, collide, dot, sub};
use micelle_core::NeighborList;
use rayon::prelude::*;

/// Buffers of the iterations, kept between substeps: per particle λ and the
/// correction, per pair the kernel gradient and the cohesion vector the λ
/// pass computes and the correction pass reuses (the positions do not move
/// between them).
#[derive(Clone, Debug, Default)]
pub struct DensityScratch {
    lambda: Vec<f32>,
    delta: Vec<[f32; 3]>,
    /// `∇W(x_ij)` and `C(r_ij/h) x_ij / r_ij` of each pair slot.
    pairs: Vec<[[f32; 3]; 2]>,
    /// The gradient of the planes' density term of each particle.
    solid: Vec<[f32; 3]>,
}

/// Where the constraint is evaluated: the substep's neighbours (fixed over
/// its iterations), the kernels, the rest state and the settings.
pub struct Constraint<'a> {
    /// Neighbours of each particle (itself excluded), from the predicted
    /// positions at the substep's start.
    pub neighbours: &'a NeighborList,
    /// Kernels of support h.
    pub kernels: &'a Kernels,
    /// ρ0 and the rest denominator.
    pub rest: &'a RestState,
    /// Settings.
    pub params: &'a PbfParams,
    /// Collision planes.
    pub planes: &'a [Plane],
    /// A sphere in the fluid.
    pub sphere: Option<&'a Sphere>,
}

/// Rows per rayon task.
const ROWS: usize = 256;

impl Constraint<'_> {
    /// The kernel sum `ρ_i` of particle i at positions `x`: itself, its
    /// neighbours and the planes' term.
    pub fn density(&self, x: &[[f32; 3]], i: usize) -> f32 {
        let k = self.kernels;
        k.w(0.0)
            + self.solid_density(x[i]).0
            + self
                .neighbours
                .neighbors(i)
                .iter()
                .map(|&j| {
                    let d = sub(x[i], x[j as usize]);
                    k.w(dot(d, d))
                })
                .sum::<f32>()
    }

    /// The constraint `C_i` of particle i at positions `x` and its λ; fills
    /// `pairs` (i's slots) with each pair's gradient and cohesion vector.
    #[inline]
    fn lambda(
        &self,
        x: &[[f32; 3]],
        i: usize,
        pairs: &mut [[[f32; 3]; 2]],
        solid: &mut [f32; 3],
    ) -> (f32, f32) {
        let k = self.kernels;
        let (mut rho, g) = self.solid_density(x[i]);
        *solid = g;
        rho += k.w(0.0);
        let mut sum = g;
        let mut sq = 0.0f32;
        for (&j, pair) in self.neighbours.neighbors(i).iter().zip(pairs) {
            let d = sub(x[i], x[j as usize]);
            let r2 = dot(d, d);
            let r = r2.sqrt();
            rho += k.w(r2);
            let g = k.grad(d, r);
            sum = [sum[0] + g[0], sum[1] + g[1], sum[2] + g[2]];
            sq += dot(g, g);
            let c = if r > 0.0 { k.cohesion(r) / r } else { 0.0 };
            *pair = [g, d.map(|d| c * d)];
        }
        let rho0 = self.rest.density;
        let c = (rho / rho0 - 1.0).max(0.0);
        let eps = self.params.constraint_mixing * self.rest.grad_sq;
        // λ ρ0² form: Σ|∇C|² ρ0² = |Σ∇W|² + Σ|∇W|².
        let lambda = -c * rho0 * rho0 / (dot(sum, sum) + sq + eps);
        (c, lambda)
    }

    /// The planes' part of the kernel sum at `x` (`solidPressure · ρ0 Φ(d)`
    /// per plane within h) and its gradient.
    #[inline]
    pub fn solid_density(&self, x: [f32; 3]) -> (f32, [f32; 3]) {
        let s = self.params.solid_pressure * self.rest.density;
        let (mut rho, mut g) = (0.0f32, [0.0f32; 3]);
        if s == 0.0 {
            return (rho, g);
        }
        for p in self.planes {
            let (phi, dphi) = self.kernels.half_space(p.distance(x));
            rho += s * phi;
            g = [0, 1, 2].map(|c| g[c] + s * dphi * p.normal[c]);
        }
        (rho, g)
    }

    /// The correction of particle i from the λ of every particle, i's pair
    /// terms and its planes' (which have no λ of their own).
    #[inline]
    fn delta(
        &self,
        lambda: &[f32],
        i: usize,
        pairs: &[[[f32; 3]; 2]],
        solid: [f32; 3],
    ) -> [f32; 3] {
        let h = self.kernels.support();
        let mut dp = solid.map(|g| lambda[i] * g);
        let mut dc = [0.0f32; 3];
        let nb = self.neighbours.neighbors(i);
        for (&j, [g, cv]) in nb.iter().zip(pairs) {
            let l = lambda[i] + lambda[j as usize];
            dp = [dp[0] + l * g[0], dp[1] + l * g[1], dp[2] + l * g[2]];
            dc = [dc[0] + cv[0], dc[1] + cv[1], dc[2] + cv[2]];
        }
        let p = 1.0 / self.rest.density;
        let c = -self.params.cohesion * h / nb.len().max(1) as f32;
        let s = 1.0 + self.params.relaxation_factor;
        [
            s * (p * dp[0] + c * dc[0]),
            s * (p * dp[1] + c * dc[1]),
            s * (p * dp[2] + c * dc[2]),
        ]
    }

    /// One iteration on `x` (`prev`: positions at the substep's start, for the
    /// planes' friction). Returns the mean of `C_i` (the relative
    /// over-density) it started from.
    pub fn iterate(&self, x: &mut [[f32; 3]], prev: &[[f32; 3]], s: &mut DensityScratch) -> f32 {
        let n = x.len();
        let nb = self.neighbours;
        s.lambda.resize(n, 0.0);
        s.delta.resize(n, [0.0; 3]);
        s.pairs.resize(nb.num_pairs(), [[0.0; 3]; 2]);
        s.solid.resize(n, [0.0; 3]);
        let xs: &[[f32; 3]] = x;
        let split = |i: usize| nb.row_splits[i];
        let over: f64 = nb
            .row_blocks_mut(&mut s.pairs, 1, ROWS)
            .into_par_iter()
            .zip(s.lambda.par_chunks_mut(ROWS))
            .zip(s.solid.par_chunks_mut(ROWS))
            .map(|(((r0, _, pairs), chunk), solid)| {
                let mut over = 0.0f64;
                for (o, (l, g)) in chunk.iter_mut().zip(solid).enumerate() {
                    let i = r0 + o;
                    let slots = split(i) - split(r0)..split(i + 1) - split(r0);
                    let (c, lambda) = self.lambda(xs, i, &mut pairs[slots], g);
                    *l = lambda;
                    over += c as f64;
                }
                over
            })
            .sum();
        let (lambda, pairs, solid) = (&s.lambda, &s.pairs, &s.solid);
        s.delta
            .par_chunks_mut(ROWS)
            .enumerate()
            .for_each(|(b, chunk)| {
                for (o, d) in chunk.iter_mut().enumerate() {
                    let i = b * ROWS + o;
                    *d = self.delta(lambda, i, &pairs[split(i)..split(i + 1)], solid[i]);
                }
            });
        let (dist, mu) = (self.params.collision_distance, self.params.dynamic_friction);
        x.par_iter_mut()
            .zip(s.delta.par_iter())
            .zip(prev.par_iter())
            .for_each(|((x, d), &p)| {
                *x = [x[0] + d[0], x[1] + d[1], x[2] + d[2]];
                collide(self.planes, self.sphere, x, p, dist, mu);
            });
        (over / n.max(1) as f64) as f32
    }
}
