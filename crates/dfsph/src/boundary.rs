//! Static walls as boundary particles (Akinci et al. 2012, "Versatile rigid-fluid
//! coupling for incompressible SPH"): each wall particle k carries the volume
//! `V_k = 1 / Σ_l W(x_k - x_l)` over the wall particles l within the support
//! (itself included), so that a wall sampled densely or sparsely contributes the
//! same density `ρ0 V_k W_ik` to a fluid particle i near it.

use crate::kernel::CubicSpline;
use micelle_core::mesh::TriMesh;
use micelle_core::neighbors::{PointGrid, SearchParams};
use micelle_core::sampling::{self, PoissonDiskParams};
use rand::SeedableRng;
use rayon::prelude::*;

/// Wall particles per area in SPlisHSPlasH's own Poisson-disk sampling at radius r,
/// as `count · π r² / area`: its runs for `shared/reference/dfsph` put 39,382
/// particles on Box.obj's 40 m² (DLF's network sampling uses 1.9).
pub const SPLISHSPLASH_WALL_DENSITY: f64 = 1.9332;

/// Boundary particles of the static walls, with their Akinci volumes and a grid
/// for the fluid→wall search built once.
#[derive(Clone, Debug)]
pub struct AkinciBoundary {
    /// Wall particle positions (m).
    pub pos: Vec<[f32; 3]>,
    /// Volume V_k of each wall particle (m³).
    pub volume: Vec<f32>,
    pub(crate) grid: PointGrid,
}

impl AkinciBoundary {
    /// Samples `mesh` (Poisson disk, [`SPLISHSPLASH_WALL_DENSITY`]) and computes the
    /// volumes for `kernel`.
    pub fn sample(mesh: &TriMesh, radius: f64, kernel: &CubicSpline, seed: u64) -> AkinciBoundary {
        let count = (SPLISHSPLASH_WALL_DENSITY * mesh.surface_area()
            / (std::f64::consts::PI * radius * radius))
            .floor() as usize;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let pts =
            sampling::sample_surface_poisson(mesh, count, PoissonDiskParams::default(), &mut rng);
        Self::from_points(pts.pos, kernel)
    }

    /// Boundary from given wall particle positions.
    pub fn from_points(pos: Vec<[f32; 3]>, kernel: &CubicSpline) -> AkinciBoundary {
        let h = kernel.support();
        let grid = PointGrid::new(&pos, h);
        let mut list = Default::default();
        grid.query_into(&pos, SearchParams::new(h), &mut list);
        let volume = (0..pos.len())
            .into_par_iter()
            .map(|k| {
                let delta: f32 = kernel.w_zero()
                    + list
                        .distances_sq(k)
                        .iter()
                        .map(|&d2| kernel.w(d2.sqrt()))
                        .sum::<f32>();
                1.0 / delta
            })
            .collect();
        AkinciBoundary { pos, volume, grid }
    }

    /// Keeps the particles up to `first` and puts `other`'s after them (a moving
    /// obstacle after the static walls, with the volumes `other` computed alone:
    /// a rigid body's own volumes do not change as it moves). The grid is
    /// rebuilt in its own buffers.
    pub fn set_tail(&mut self, first: usize, other: Option<&AkinciBoundary>) {
        self.pos.truncate(first);
        self.volume.truncate(first);
        if let Some(o) = other {
            self.pos.extend_from_slice(&o.pos);
            self.volume.extend_from_slice(&o.volume);
        }
        let radius = self.grid.radius();
        self.grid.build(&self.pos, radius);
    }

    /// Number of wall particles.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when there are no wall particles.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flat_wall_gives_a_half_space_of_density() {
        // A fluid particle resting on a dense flat wall should see roughly the
        // density of the missing half space: for a regular wall lattice of spacing
        // s, Σ_k V_k W_ik at distance r from the wall is independent of s.
        let kernel = CubicSpline::new(0.1);
        let sum_at = |s: f32| {
            let n = (2.0 / s) as i32;
            let pos: Vec<[f32; 3]> = (-n..=n)
                .flat_map(|a| (-n..=n).map(move |b| [a as f32 * s, 0.0, b as f32 * s]))
                .collect();
            let b = AkinciBoundary::from_points(pos, &kernel);
            let x = [0.0, 0.025, 0.0];
            b.pos
                .iter()
                .zip(&b.volume)
                .map(|(p, v)| {
                    let d = [x[0] - p[0], x[1] - p[1], x[2] - p[2]];
                    v * kernel.w((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
                })
                .sum::<f32>()
        };
        let (a, b) = (sum_at(0.03), sum_at(0.04));
        approx::assert_relative_eq!(a, b, max_relative = 0.05);
        assert!(a > 0.1 && a < 1.0, "{a}");
    }
}
