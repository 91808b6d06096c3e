//! The DPI DamBreak scene (PyFleX's `yz_DamBreak`, docs/pbf.md, "The scene"): a
//! 12 × 24 × 12 block of 3,456 particles at spacing 0.055, each jittered by
//! 0.005 along a random direction (none closer to the floor than
//! `collisionDistance`), at a random (x, z) offset in [0, 0.15)² on the floor of
//! an open-topped 1.6 × 0.8 box — in FleX units, which the
//! DeepLagrangianFluids records scale by [`FLEX_TO_DLF`] = 1/1.1. The walls
//! the networks see are the box's five planes sampled as a regular grid.

use crate::mesh::TriMesh;
use crate::sampling::OrientedPoints;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Serialize;

/// Length scale from FleX units to the records' (0.05 / 0.055): FleX's rest
/// distance becomes DeepLagrangianFluids' particle diameter.
pub const FLEX_TO_DLF: f32 = 0.05 / 0.055;

/// Block dimensions in particles (x, y, z).
pub const BLOCK: [usize; 3] = [12, 24, 12];

/// Particle spacing of the block (FleX units): `fluidRestDistance`.
pub const SPACING: f32 = 0.055;

/// Jitter radius of each particle (FleX units).
pub const JITTER: f32 = 0.005;

/// The box before it is grown around the particles (FleX units): x and z
/// extent; the floor is y = 0.
pub const BOX: [f32; 2] = [1.6, 0.8];

/// Range of the block's random x and z offsets (FleX units).
pub const OFFSET_RANGE: f32 = 0.15;

/// Height of the sampled walls in the records' units (the block's top is
/// 1.15 there; FleX's planes are unbounded, and the run-up on the far wall
/// reaches 1.59: docs/pbf.md, "The scene").
pub const WALL_HEIGHT_DLF: f32 = 2.0;

/// Height of the closed box that DFSPH gets for this scene (records' units):
/// above any splash, so that a particle never leaves it over the top.
pub const DFSPH_BOX_HEIGHT_DLF: f32 = 2.0;

/// How much farther out DFSPH's walls are than FleX's planes (records'
/// units): DFSPH's fluid keeps about a particle radius (0.025) from its wall
/// particles, PBF's keeps `collisionDistance` (0.01 / 1.1) from its planes, so
/// that the two fluids have the same room.
pub const DFSPH_WALL_OFFSET_DLF: f32 = 0.025 - 0.01 * FLEX_TO_DLF;

/// One DamBreak scene.
#[derive(Clone, Debug, Serialize)]
pub struct DamBreak {
    /// Its seed.
    pub seed: u64,
    /// The block's (x, z) offset (FleX units).
    pub offset: [f32; 2],
    /// The jittered block (FleX units), 3,456 particles.
    pub fluid: Vec<[f32; 3]>,
    /// Box corner: the walls at its x and z; the floor at y = 0 (FleX units).
    pub lower: [f32; 3],
    /// Opposite corner (its y is unused: no ceiling).
    pub upper: [f32; 3],
}

/// A uniformly random unit vector.
fn unit_vector(rng: &mut impl Rng) -> [f32; 3] {
    let z: f64 = 2.0 * rng.random::<f64>() - 1.0;
    let phi = std::f64::consts::TAU * rng.random::<f64>();
    let s = (1.0 - z * z).max(0.0).sqrt();
    [(s * phi.cos()) as f32, (s * phi.sin()) as f32, z as f32]
}

impl DamBreak {
    /// The scene of `seed`; `collision_distance` (FleX units) grows the box
    /// around the particles as PyFleX does.
    pub fn new(seed: u64, collision_distance: f32) -> DamBreak {
        let mut rng = Pcg64::seed_from_u64(seed);
        let offset = [
            rng.random::<f32>() * OFFSET_RANGE,
            rng.random::<f32>() * OFFSET_RANGE,
        ];
        let mut fluid = Vec::with_capacity(BLOCK.iter().product());
        for i in 0..BLOCK[0] {
            for j in 0..BLOCK[1] {
                for k in 0..BLOCK[2] {
                    let u = unit_vector(&mut rng);
                    fluid.push([
                        offset[0] + i as f32 * SPACING + JITTER * u[0],
                        j as f32 * SPACING + JITTER * u[1],
                        offset[1] + k as f32 * SPACING + JITTER * u[2],
                    ]);
                }
            }
        }
        // The jitter puts some of the bottom layer up to 5 mm below the floor,
        // which FleX's first substep lifts to collisionDistance (a spurious
        // 1-2 m/s in frame 1's backward differences); lifted here at once.
        for p in &mut fluid {
            p[1] = p[1].max(collision_distance);
        }
        // PyFleX: the scene bounds (0,0,0)–(1.6,0,0.8) united with the
        // particles' and grown by collisionDistance; the floor stays at 0.
        let (mut lower, mut upper) = ([0.0, 0.0, 0.0], [BOX[0], 0.0, BOX[1]]);
        for p in &fluid {
            for c in 0..3 {
                lower[c] = f32::min(lower[c], p[c]);
                upper[c] = f32::max(upper[c], p[c]);
            }
        }
        let lower = [
            lower[0] - collision_distance,
            0.0,
            lower[2] - collision_distance,
        ];
        let upper = [
            upper[0] + collision_distance,
            upper[1] + collision_distance,
            upper[2] + collision_distance,
        ];
        DamBreak {
            seed,
            offset,
            fluid,
            lower,
            upper,
        }
    }

    /// The fluid in the records' units.
    pub fn fluid_dlf(&self) -> Vec<[f32; 3]> {
        self.fluid
            .iter()
            .map(|p| p.map(|c| c * FLEX_TO_DLF))
            .collect()
    }

    /// The walls the networks see (records' units): the floor and the four
    /// walls, up to [`WALL_HEIGHT_DLF`], each a regular grid of spacing
    /// `r √(π/1.9)` (DeepLagrangianFluids' wall density, `1.9 · area / (π
    /// r²)` particles) with its points at the cell centres, normals inside.
    pub fn walls(&self, radius: f32) -> OrientedPoints {
        let s = FLEX_TO_DLF;
        let lo = [self.lower[0] * s, 0.0, self.lower[2] * s];
        let hi = [self.upper[0] * s, WALL_HEIGHT_DLF, self.upper[2] * s];
        let spacing = radius * (std::f32::consts::PI / 1.9).sqrt();
        let mut out = OrientedPoints::default();
        // (axis held fixed, its value, inward normal sign)
        let faces = [
            (1, lo[1], 1.0),
            (0, lo[0], 1.0),
            (0, hi[0], -1.0),
            (2, lo[2], 1.0),
            (2, hi[2], -1.0),
        ];
        for (axis, at, sign) in faces {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            let na = ((hi[a] - lo[a]) / spacing).round().max(1.0) as usize;
            let nb = ((hi[b] - lo[b]) / spacing).round().max(1.0) as usize;
            for i in 0..na {
                for j in 0..nb {
                    let mut p = [0.0; 3];
                    p[axis] = at;
                    p[a] = lo[a] + (i as f32 + 0.5) * (hi[a] - lo[a]) / na as f32;
                    p[b] = lo[b] + (j as f32 + 0.5) * (hi[b] - lo[b]) / nb as f32;
                    let mut n = [0.0; 3];
                    n[axis] = sign;
                    out.pos.push(p);
                    out.normals.push(n);
                }
            }
        }
        out
    }

    /// The box as a closed mesh for DFSPH (records' units, wound outward like
    /// DeepLagrangianFluids' boxes), [`DFSPH_BOX_HEIGHT_DLF`] high, its floor
    /// and walls [`DFSPH_WALL_OFFSET_DLF`] outside the planes.
    pub fn container(&self) -> TriMesh {
        let s = FLEX_TO_DLF as f64;
        let g = DFSPH_WALL_OFFSET_DLF as f64;
        let (x0, z0) = (self.lower[0] as f64 * s - g, self.lower[2] as f64 * s - g);
        let (x1, z1) = (self.upper[0] as f64 * s + g, self.upper[2] as f64 * s + g);
        let (y0, y1) = (-g, DFSPH_BOX_HEIGHT_DLF as f64);
        let vertices = vec![
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y0, z1],
            [x0, y0, z1],
            [x0, y1, z0],
            [x1, y1, z0],
            [x1, y1, z1],
            [x0, y1, z1],
        ];
        let quads = [
            [0, 1, 2, 3],
            [4, 7, 6, 5],
            [0, 4, 5, 1],
            [1, 5, 6, 2],
            [2, 6, 7, 3],
            [3, 7, 4, 0],
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        TriMesh {
            vertices,
            triangles,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_block_is_3456_jittered_particles_at_a_seeded_offset() {
        let a = DamBreak::new(7, 0.01);
        let b = DamBreak::new(7, 0.01);
        assert_eq!(a.fluid, b.fluid);
        assert_ne!(a.fluid, DamBreak::new(8, 0.01).fluid);
        assert_eq!(a.fluid.len(), 3456);
        assert!(a.offset.iter().all(|&o| (0.0..OFFSET_RANGE).contains(&o)));
        // Each particle is within the jitter of its lattice point; none is
        // closer to the floor than the collision distance.
        assert!(a.fluid.iter().all(|p| p[1] >= 0.01));
        let p = a.fluid[(5 * 24 + 3) * 12 + 2];
        let q = [
            a.offset[0] + 5.0 * SPACING,
            3.0 * SPACING,
            a.offset[1] + 2.0 * SPACING,
        ];
        let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        assert!((d - JITTER).abs() < 1e-5, "{d}");
        assert!(a.lower[0] <= -0.01 && a.upper[0] >= 1.61 && a.lower[1] == 0.0);
    }

    #[test]
    fn the_walls_are_a_regular_grid_with_inward_normals_and_the_mesh_is_closed() {
        let s = DamBreak::new(1, 0.01);
        let w = s.walls(0.025);
        let floor = w.normals.iter().filter(|n| n[1] == 1.0).count();
        // DLF's density: about 1.9 · area / (π r²) per face.
        let lo = s.lower.map(|c| c * FLEX_TO_DLF);
        let hi = s.upper.map(|c| c * FLEX_TO_DLF);
        let area = (hi[0] - lo[0]) * (hi[2] - lo[2]);
        let want = 1.9 * area / (std::f32::consts::PI * 0.025 * 0.025);
        assert!((floor as f32 / want - 1.0).abs() < 0.05, "{floor} {want}");
        for (p, n) in w.pos.iter().zip(&w.normals) {
            let inside = [p[0] + 0.01 * n[0], p[1] + 0.01 * n[1], p[2] + 0.01 * n[2]];
            assert!(inside[0] > lo[0] && inside[0] < hi[0] && inside[1] > 0.0);
            assert!(inside[2] > lo[2] && inside[2] < hi[2]);
        }
        let m = s.container();
        assert!(crate::sampling::signed_volume(&m) > 0.0);
    }
}
