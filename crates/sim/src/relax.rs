//! Pressure relaxation of a frame made without a network call (issue 34; after
//! Toshev et al. 2024, "Neural SPH"): NN-RK2's extrapolated frame has no pressure
//! response, so resting fluid is pushed into the floor. A few passes of the
//! unilateral SPH density constraint of position based fluids (Macklin & Müller
//! 2013; docs/method.md §7, "Relaxed") move apart the particles packed denser than
//! the rest density, against the walls' particles, and the velocities take the
//! displacement over the frame.
//!
//! ```text
//! d_i  = V (W(0) + Σ_j W_ij) + Σ_k V_k W_ik          (density / ρ0; walls by Akinci volumes)
//! C_i  = max(d_i − 1, 0)
//! λ_i  = −C_i / (|V Σ_j ∇W_ij + Σ_k V_k ∇W_ik|² + Σ_j |V ∇W_ij|² + ε)
//! Δx_i = V Σ_j (λ_i + λ_j) ∇W_ij + λ_i Σ_k V_k ∇W_ik,     |Δx_i| ≤ r/2,   v_i += Δx_i / dt
//! ```

use micelle_core::{PARTICLE_RADIUS, Walls};
use micelle_dfsph::DfsphParams;
use micelle_dfsph::boundary::AkinciBoundary;
use micelle_dfsph::kernel::CubicSpline;
use micelle_dfsph::pairs::Pairs;
use rayon::prelude::*;

/// Softens the constraint's denominator where a particle has few neighbours
/// (PBF's relaxation parameter, in units of the squared volume gradient).
const SOFTENING: f32 = 1e-4;

/// The most a pass moves a particle (m): a particle packed far above the rest
/// density (a splash into a wall) would otherwise be thrown through the walls.
const MAX_SHIFT: f32 = 0.5 * PARTICLE_RADIUS;

/// The relaxation of one container: its walls' particles with their volumes, and
/// the buffers of the passes.
#[derive(Clone, Debug)]
pub struct Relaxation {
    passes: usize,
    kernel: CubicSpline,
    boundary: AkinciBoundary,
    volume: f32,
    /// The walls' box: the pressure moves no particle out of it, and none that is
    /// out already (the walls' particles would push that one further out).
    bounds: ([f32; 3], [f32; 3]),
    pairs: Pairs,
    lambda: Vec<f32>,
    excess: Vec<f32>,
    shift: Vec<[f32; 3]>,
}

impl Relaxation {
    /// `passes` passes against the wall particles of `walls`, with DFSPH's
    /// kernel support and particle volume.
    pub fn new(walls: &Walls, passes: usize) -> Relaxation {
        let params = DfsphParams::default();
        let kernel = CubicSpline::new(params.support());
        let d = 2.0 * PARTICLE_RADIUS;
        Relaxation {
            passes,
            boundary: AkinciBoundary::from_points(walls.pos.clone(), &kernel),
            kernel,
            volume: params.volume_factor * d * d * d,
            bounds: walls.inner_bounds(0.0),
            pairs: Pairs::default(),
            lambda: Vec::new(),
            excess: Vec::new(),
            shift: Vec::new(),
        }
    }

    /// Relaxes the frame `pos`, `vel` that was made `dt` seconds after the
    /// previous one; returns the largest density excess (d − 1) before the
    /// first pass.
    pub fn apply(&mut self, pos: &mut [[f32; 3]], vel: &mut [[f32; 3]], dt: f32) -> f32 {
        let mut first = 0.0f32;
        for pass in 0..self.passes {
            let excess = self.pass(pos, vel, dt);
            if pass == 0 {
                first = excess;
            }
        }
        first
    }

    /// One pass; returns the largest density excess it found.
    fn pass(&mut self, pos: &mut [[f32; 3]], vel: &mut [[f32; 3]], dt: f32) -> f32 {
        let (v, w0) = (self.volume, self.kernel.w_zero());
        self.pairs.update(pos, &self.boundary, &self.kernel);
        let pairs = &self.pairs;
        let n = pos.len();
        self.lambda.resize(n, 0.0);
        self.excess.resize(n, 0.0);
        self.lambda
            .par_iter_mut()
            .zip(self.excess.par_iter_mut())
            .enumerate()
            .for_each(|(i, (l, e))| {
                let c = (pairs.density(i, v, 1.0, w0) - 1.0).max(0.0);
                *e = c;
                if c == 0.0 {
                    *l = 0.0;
                    return;
                }
                let (f0, f1) = (pairs.fluid.row_splits[i], pairs.fluid.row_splits[i + 1]);
                let (k0, k1) = (pairs.wall.row_splits[i], pairs.wall.row_splits[i + 1]);
                let mut gi = [0.0f32; 3];
                let mut sum_sq = 0.0f32;
                for g in &pairs.grad[f0..f1] {
                    for a in 0..3 {
                        gi[a] += v * g[a];
                    }
                    sum_sq += v * v * (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
                }
                for g in &pairs.wall_vgrad[k0..k1] {
                    for a in 0..3 {
                        gi[a] += g[a];
                    }
                }
                let denom = gi[0] * gi[0] + gi[1] * gi[1] + gi[2] * gi[2] + sum_sq;
                *l = -c / (denom + SOFTENING * v * v * w0 * w0);
            });
        let lambda = &self.lambda;
        self.shift.resize(n, [0.0; 3]);
        self.shift.par_iter_mut().enumerate().for_each(|(i, out)| {
            let (f0, f1) = (pairs.fluid.row_splits[i], pairs.fluid.row_splits[i + 1]);
            let (k0, k1) = (pairs.wall.row_splits[i], pairs.wall.row_splits[i + 1]);
            let mut d = [0.0f32; 3];
            for (s, g) in (f0..f1).zip(&pairs.grad[f0..f1]) {
                let j = pairs.fluid.indices[s] as usize;
                let l = v * (lambda[i] + lambda[j]);
                for a in 0..3 {
                    d[a] += l * g[a];
                }
            }
            for g in &pairs.wall_vgrad[k0..k1] {
                for a in 0..3 {
                    d[a] += lambda[i] * g[a];
                }
            }
            *out = d;
        });
        let (lo, hi) = self.bounds;
        for ((p, u), d) in pos.iter_mut().zip(vel.iter_mut()).zip(&self.shift) {
            if (0..3).any(|a| p[a] < lo[a] || p[a] > hi[a]) {
                continue;
            }
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let scale = if len > MAX_SHIFT {
                MAX_SHIFT / len
            } else {
                1.0
            };
            for a in 0..3 {
                let to = (p[a] + scale * d[a]).clamp(lo[a], hi[a]);
                u[a] += (to - p[a]) / dt;
                p[a] = to;
            }
        }
        self.excess.iter().copied().fold(0.0, f32::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Start;

    #[test]
    fn a_packed_block_is_pushed_apart_and_a_loose_one_is_left_alone() {
        let start = Start::default_box().unwrap();
        let mut relax = Relaxation::new(&start.walls, 3);
        // A lattice at 0.8 of the rest spacing, in the middle of the box: denser
        // than water, so the passes push it apart.
        let side = 8;
        let lattice = |spacing: f32| -> Vec<[f32; 3]> {
            (0..side * side * side)
                .map(|k| {
                    let (x, y, z) = (k % side, (k / side) % side, k / (side * side));
                    [x, y, z].map(|c| c as f32 * spacing)
                })
                .map(|p| [p[0] - 0.2, p[1] + 1.0, p[2] - 0.2])
                .collect()
        };
        let mut pos = lattice(0.8 * 2.0 * PARTICLE_RADIUS);
        let mut vel = vec![[0.0; 3]; pos.len()];
        let before = pos.clone();
        let first = relax.apply(&mut pos, &mut vel, 0.02);
        assert!(first > 0.5, "packed: density excess {first}");
        let after = relax.apply(&mut pos.clone(), &mut vel.clone(), 0.02);
        assert!(after < first, "{after} after {first}");
        let moved = crate::metrics::mean_displacement(&before, &pos).unwrap();
        assert!(moved > 1e-3, "moved {moved} m");
        // Velocities took the displacement over the frame.
        let (i, d) = (0, [0, 1, 2].map(|a| pos[0][a] - before[0][a]));
        assert!((0..3).all(|a| (vel[i][a] - d[a] / 0.02).abs() < 1e-3));
        // A lattice at twice the rest spacing is never denser than water.
        let mut loose = lattice(2.0 * 2.0 * PARTICLE_RADIUS);
        let kept = loose.clone();
        let mut v = vec![[0.0; 3]; loose.len()];
        assert_eq!(relax.apply(&mut loose, &mut v, 0.02), 0.0);
        assert_eq!(loose, kept);
    }

    #[test]
    fn the_pressure_moves_nothing_out_of_the_box_nor_what_is_out_already() {
        let start = Start::default_box().unwrap();
        let (lo, hi) = start.walls.inner_bounds(0.0);
        let mut relax = Relaxation::new(&start.walls, 4);
        // A packed slab pressed onto the floor, and one particle under it.
        let s = 0.6 * 2.0 * PARTICLE_RADIUS;
        let mut pos: Vec<[f32; 3]> = (0..12 * 12 * 3)
            .map(|k| {
                [
                    (k % 12) as f32 * s,
                    lo[1] + 0.005 + (k / 144) as f32 * s,
                    ((k / 12) % 12) as f32 * s,
                ]
            })
            .collect();
        let under = [0.1, lo[1] - 0.01, 0.1];
        pos.push(under);
        let mut vel = vec![[0.0; 3]; pos.len()];
        assert!(relax.apply(&mut pos, &mut vel, 0.02) > 0.5);
        assert_eq!(*pos.last().unwrap(), under);
        assert!(
            pos[..pos.len() - 1]
                .iter()
                .all(|p| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
        );
    }
}
