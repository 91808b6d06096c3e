//! A moving obstacle in the fluid: a sphere that a user pushes through it
//! (`micelle serve`). The networks see it as more wall particles, with normals
//! pointing out of the sphere into the fluid, so it enters their obstacle conv as
//! the container's walls do (docs/cconv_spec.md §1.3); DFSPH sees the same
//! particles as Akinci boundary particles.

use crate::SimError;
use micelle_core::Walls;
use micelle_core::sampling::dlf_surface_count;

/// Radii a pushing sphere may have (m): from two particle diameters (smaller
/// spheres slip between the particles) to half a metre.
pub const RADIUS_RANGE: (f32, f32) = (0.1, 0.5);

/// A sphere and its wall particles.
#[derive(Clone, Debug, PartialEq)]
pub struct Obstacle {
    /// Centre (m).
    pub centre: [f32; 3],
    /// Radius (m).
    pub radius: f32,
    /// Its surface particles, normals outward.
    pub walls: Walls,
}

impl Obstacle {
    /// A sphere at `centre`, sampled as DeepLagrangianFluids samples walls
    /// ([`dlf_surface_count`] particles for particle radius `particle_radius`),
    /// on a Fibonacci lattice (even spacing, no random draw: the same sphere
    /// always has the same particles).
    pub fn sphere(
        centre: [f32; 3],
        radius: f32,
        particle_radius: f32,
    ) -> Result<Obstacle, SimError> {
        let (lo, hi) = RADIUS_RANGE;
        if !(radius >= lo && radius <= hi) {
            return Err(SimError::Input(format!(
                "the pushing sphere's radius {radius} m is outside [{lo}, {hi}] m"
            )));
        }
        if !centre.iter().all(|c| c.is_finite()) {
            return Err(SimError::Input(format!(
                "the pushing sphere's centre {centre:?} is not finite"
            )));
        }
        let area = 4.0 * std::f64::consts::PI * (radius as f64).powi(2);
        let n = dlf_surface_count(area, particle_radius as f64).max(1);
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let normals: Vec<[f32; 3]> = (0..n)
            .map(|k| {
                let y = 1.0 - 2.0 * (k as f64 + 0.5) / n as f64;
                let ring = (1.0 - y * y).sqrt();
                let phi = golden * k as f64;
                [
                    (ring * phi.cos()) as f32,
                    y as f32,
                    (ring * phi.sin()) as f32,
                ]
            })
            .collect();
        let pos = normals
            .iter()
            .map(|d| std::array::from_fn(|a| centre[a] + radius * d[a]))
            .collect();
        Ok(Obstacle {
            centre,
            radius,
            walls: Walls { pos, normals },
        })
    }

    /// The same sphere moved to `centre`.
    pub fn moved_to(&mut self, centre: [f32; 3]) {
        let d: [f32; 3] = std::array::from_fn(|a| centre[a] - self.centre[a]);
        for p in &mut self.walls.pos {
            for a in 0..3 {
                p[a] += d[a];
            }
        }
        self.centre = centre;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sphere_is_evenly_covered_with_outward_normals_and_moves_rigidly() {
        let mut o = Obstacle::sphere([0.5, 1.0, -0.5], 0.2, 0.025).unwrap();
        // 1.9 · 4π 0.2² / (π 0.025²) = 486 particles.
        assert_eq!(o.walls.len(), 486);
        for (p, n) in o.walls.pos.iter().zip(&o.walls.normals) {
            let d: [f32; 3] = std::array::from_fn(|a| p[a] - o.centre[a]);
            let r = d.iter().map(|c| c * c).sum::<f32>().sqrt();
            assert!((r - 0.2).abs() < 1e-5);
            let cos = (0..3).map(|a| d[a] * n[a]).sum::<f32>() / r;
            assert!(cos > 0.9999, "normal not outward: {cos}");
        }
        // Even spacing: every particle's nearest neighbour is about the same
        // distance away (no clumps, no holes).
        let nearest: Vec<f32> = o
            .walls
            .pos
            .iter()
            .enumerate()
            .map(|(i, p)| {
                o.walls
                    .pos
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, q)| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>().sqrt())
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        let (lo, hi) = nearest
            .iter()
            .fold((f32::INFINITY, 0f32), |(l, h), &d| (l.min(d), h.max(d)));
        assert!(lo > 0.6 * hi, "spacing from {lo} to {hi}");
        let before = o.walls.pos[7];
        o.moved_to([0.0, 0.5, 0.0]);
        let after = o.walls.pos[7];
        for a in 0..3 {
            assert!((after[a] - before[a] - [-0.5, -0.5, 0.5][a]).abs() < 1e-6);
        }
    }

    #[test]
    fn bad_spheres_are_refused() {
        assert!(Obstacle::sphere([0.0; 3], 0.01, 0.025).is_err());
        assert!(Obstacle::sphere([0.0; 3], 2.0, 0.025).is_err());
        assert!(Obstacle::sphere([0.0; 3], f32::NAN, 0.025).is_err());
        assert!(Obstacle::sphere([f32::NAN, 0.0, 0.0], 0.2, 0.025).is_err());
    }
}
