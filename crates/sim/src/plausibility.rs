//! Physical plausibility of a frame, with or without ground truth
//! (docs/method.md §8.2): what a user would see in a picture, as numbers. A
//! settled fluid has a kinetic energy near zero, a flat height and almost no
//! compression; a boiling or exploding one does not.
//!
//! - kinetic energy per unit mass, `mean |v|² / 2` (J/kg), of the particles
//!   inside the container (a particle that left it falls without end and would
//!   outweigh the fluid; it is counted as outside) and of all particles;
//! - height: the 95th-percentile particle y above the container floor (the
//!   lowest wall particle), so that a few splashing particles do not count;
//! - compression: `max(ρ_i / ρ0 − 1, 0)` per particle, ρ_i the SPH density of
//!   the DFSPH solver (cubic spline, h = 4r, fluid volume (2r)³), mean and 99th
//!   percentile in percent, over the particles with no wall particle within h.
//!   Near a wall the density depends on how the wall was sampled: a fluid that
//!   DFSPH settled against one Poisson-disk sampling of Box.obj reads 0.008 %
//!   with that sampling's Akinci volumes but 0.23 % (99th percentile 3.9 %)
//!   with any other, the records' included, so those particles are left out.
//!   Particles at the free surface are under-dense, not compressed, and count
//!   as 0;
//! - particles outside the container (the walls' bounding box);
//! - the centre of mass.

use crate::metrics::{centre_of_mass, kinetic_energy};
use micelle_core::Walls;
use micelle_core::neighbors::{NeighborList, NeighborSearch, PointGrid, SearchParams};
use micelle_dfsph::DfsphParams;
use micelle_dfsph::kernel::CubicSpline;
use rayon::prelude::*;
use serde::Serialize;

/// Kinetic energy per unit mass below which a frame is calm (J/kg).
pub const CALM_KINETIC_ENERGY: f64 = 0.1;

/// One frame's plausibility numbers.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FramePlausibility {
    /// Frame index.
    pub frame: i64,
    /// Kinetic energy per unit mass of the particles inside the container (J/kg).
    pub kinetic_energy: f64,
    /// Kinetic energy per unit mass of all particles (J/kg).
    pub kinetic_energy_all: f64,
    /// 95th-percentile height above the container floor (m).
    pub height_m: f64,
    /// Mean compression over all particles (%).
    pub compression_mean_pct: f64,
    /// 99th percentile of the compression (%).
    pub compression_p99_pct: f64,
    /// Particles the compression is measured on (none within h of a wall).
    pub compression_particles: usize,
    /// Particles outside the container.
    pub outside: usize,
    /// Centre of mass (m).
    pub centre_of_mass: [f64; 3],
}

/// The numbers of [`FramePlausibility`] that need no neighbour search.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bulk {
    /// Kinetic energy per unit mass of the particles inside the container (J/kg).
    pub kinetic_energy: f64,
    /// 95th-percentile height above the container floor (m).
    pub height_m: f64,
    /// Particles outside the container.
    pub outside: usize,
}

/// Measures frames in one container. Holds a grid over the walls and the
/// fluid's neighbour search, reused frame after frame. The measured particles
/// have no wall particle within h, so the walls only decide which particles
/// count: their Akinci term is 0 and never computed.
pub struct Plausibility {
    kernel: CubicSpline,
    params: DfsphParams,
    floor: f32,
    bounds: ([f32; 3], [f32; 3]),
    walls: Option<PointGrid>,
    search: NeighborSearch,
    fluid: NeighborList,
    compression: Vec<f32>,
}

impl Plausibility {
    /// A measure for fluid in `walls`, with the default DFSPH particle size and
    /// rest density.
    pub fn new(walls: &Walls) -> Plausibility {
        let params = DfsphParams::default();
        let kernel = CubicSpline::new(params.support());
        // Without walls (PLY frames) nothing is outside and the floor is y = 0.
        let bounds = if walls.is_empty() {
            ([f32::NEG_INFINITY; 3], [f32::INFINITY; 3])
        } else {
            walls.inner_bounds(0.0)
        };
        Plausibility {
            walls: (!walls.is_empty()).then(|| walls.grid(kernel.support())),
            kernel,
            params,
            floor: if walls.is_empty() { 0.0 } else { bounds.0[1] },
            bounds,
            search: NeighborSearch::default(),
            fluid: NeighborList::default(),
            compression: Vec::new(),
        }
    }

    /// Whether `p` lies inside the container's box.
    fn is_inside(&self, p: &[f32; 3]) -> bool {
        let (lo, hi) = self.bounds;
        (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a])
    }

    /// The particles of `pos` outside the container's box.
    pub fn outside(&self, pos: &[[f32; 3]]) -> usize {
        pos.iter().filter(|p| !self.is_inside(p)).count()
    }

    /// The numbers of a frame that need no neighbour search (what `micelle
    /// serve` shows, several times a second): kinetic energy of the particles
    /// inside, height, particles outside. Non-finite positions give NaN height.
    pub fn bulk(&self, pos: &[[f32; 3]], vel: &[[f32; 3]]) -> Bulk {
        let finite = pos.iter().flatten().all(|c| c.is_finite());
        let mut heights: Vec<f32> = pos.iter().map(|p| p[1] - self.floor).collect();
        Bulk {
            kinetic_energy: kinetic_energy(
                pos.iter()
                    .zip(vel)
                    .filter(|(p, _)| self.is_inside(p))
                    .map(|(_, v)| v),
            ),
            height_m: if finite {
                percentile(&mut heights, 0.95) as f64
            } else {
                f64::NAN
            },
            outside: self.outside(pos),
        }
    }

    /// The numbers of frame `frame` with positions `pos` and velocities `vel`.
    /// Non-finite positions give NaN height and compression (they are reported,
    /// not averaged away).
    pub fn frame(&mut self, frame: i64, pos: &[[f32; 3]], vel: &[[f32; 3]]) -> FramePlausibility {
        let finite = pos.iter().flatten().all(|c| c.is_finite());
        let (compression_mean_pct, compression_p99_pct) = if finite {
            self.compression(pos)
        } else {
            self.compression.clear();
            (f64::NAN, f64::NAN)
        };
        let bulk = self.bulk(pos, vel);
        FramePlausibility {
            frame,
            kinetic_energy: bulk.kinetic_energy,
            kinetic_energy_all: kinetic_energy(vel),
            height_m: bulk.height_m,
            compression_mean_pct,
            compression_p99_pct,
            compression_particles: self.compression.len(),
            outside: bulk.outside,
            centre_of_mass: centre_of_mass(pos),
        }
    }

    /// Mean and 99th percentile of the compression (%) of the particles away
    /// from the walls (0 when there are none); leaves their compressions in
    /// `self.compression`.
    fn compression(&mut self, pos: &[[f32; 3]]) -> (f64, f64) {
        self.compression.clear();
        if pos.is_empty() {
            return (0.0, 0.0);
        }
        let h = self.kernel.support();
        // The searches of the DFSPH step (`Pairs::update`): fluid pairs without
        // the particle itself, wall pairs with any wall particle.
        self.search
            .search_into(pos, pos, SearchParams::new(h), &mut self.fluid);
        let near = self
            .walls
            .as_ref()
            .map(|g| g.count_into(pos, SearchParams::new(h).ignore_query_point(false)));
        let (vol, rho0, w0) = (
            self.params.volume(),
            self.params.density0,
            self.kernel.w_zero(),
        );
        let (kernel, fluid) = (&self.kernel, &self.fluid);
        // ρ_i = ρ0 (V W(0) + V Σ_j W_ij), the DFSPH density (`Pairs::density`)
        // of a particle with no wall neighbour, summed in the same order.
        let compression = |i: usize| {
            let sum: f32 = fluid
                .distances_sq(i)
                .iter()
                .map(|&d2| kernel.w(d2.sqrt()))
                .sum();
            (rho0 * (vol * w0 + vol * sum) / rho0 - 1.0).max(0.0)
        };
        self.compression.par_extend(
            (0..pos.len())
                .into_par_iter()
                .filter(|&i| near.as_ref().is_none_or(|n| n[i] == 0))
                .map(compression),
        );
        if self.compression.is_empty() {
            return (0.0, 0.0);
        }
        let mean =
            self.compression.iter().map(|&c| c as f64).sum::<f64>() / self.compression.len() as f64;
        let p99 = percentile(&mut self.compression, 0.99) as f64;
        (100.0 * mean, 100.0 * p99)
    }
}

/// The `q`-quantile of `values` (nearest rank; reorders them).
fn percentile(values: &mut [f32], q: f64) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let k = ((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1;
    *values.select_nth_unstable_by(k, f32::total_cmp).1
}

/// A rollout's plausibility: every frame and a summary.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlausibilityReport {
    /// The summary.
    pub summary: PlausibilitySummary,
    /// Every frame, in order.
    pub frames: Vec<FramePlausibility>,
}

/// A rollout's plausibility in a few numbers. "Late" is the last second (50
/// frames) or the whole rollout if shorter: where a settling fluid is calm.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlausibilitySummary {
    /// Frames measured.
    pub frames: usize,
    /// Frames with kinetic energy below [`CALM_KINETIC_ENERGY`].
    pub calm_frames: usize,
    /// Largest kinetic energy (J/kg).
    pub kinetic_energy_max: f64,
    /// Mean kinetic energy of the last second (J/kg).
    pub kinetic_energy_late: f64,
    /// Height of the last frame (m).
    pub height_final_m: f64,
    /// Highest height (m).
    pub height_max_m: f64,
    /// Range (max − min) of the height over the last second (m): flat when settled.
    pub height_late_range_m: f64,
    /// Mean over frames of the mean compression (%).
    pub compression_mean_pct: f64,
    /// Mean compression of the last second (%).
    pub compression_late_pct: f64,
    /// Largest 99th-percentile compression of any frame (%).
    pub compression_p99_max_pct: f64,
    /// Most particles outside the container in a frame.
    pub outside_max: usize,
    /// Particles outside the container in the last frame.
    pub outside_final: usize,
    /// Centre of mass of the last frame (m).
    pub centre_of_mass_final: [f64; 3],
}

/// Frames in the "late" window of the summary (1 s at 50 fps).
const LATE_FRAMES: usize = 50;

impl PlausibilityReport {
    /// The report of measured `frames` (in order).
    pub fn new(frames: Vec<FramePlausibility>) -> PlausibilityReport {
        PlausibilityReport {
            summary: PlausibilitySummary::of(&frames),
            frames,
        }
    }
}

impl PlausibilitySummary {
    /// The summary of `frames` (NaN entries where there are none).
    pub fn of(frames: &[FramePlausibility]) -> PlausibilitySummary {
        let late = &frames[frames.len().saturating_sub(LATE_FRAMES)..];
        let mean = |s: &[FramePlausibility], f: fn(&FramePlausibility) -> f64| {
            s.iter().map(f).sum::<f64>() / s.len() as f64
        };
        // NaN-propagating extremes: a broken frame shows in the summary.
        let extreme = |s: &[FramePlausibility], f: fn(&FramePlausibility) -> f64, sign: f64| {
            sign * s
                .iter()
                .map(|p| sign * f(p))
                .fold(f64::NEG_INFINITY, |a, b| {
                    if a.is_nan() || b.is_nan() {
                        f64::NAN
                    } else {
                        a.max(b)
                    }
                })
        };
        let max = |s: &[FramePlausibility], f: fn(&FramePlausibility) -> f64| extreme(s, f, 1.0);
        let min = |s: &[FramePlausibility], f: fn(&FramePlausibility) -> f64| extreme(s, f, -1.0);
        let last = frames.last();
        PlausibilitySummary {
            frames: frames.len(),
            calm_frames: frames
                .iter()
                .filter(|f| f.kinetic_energy < CALM_KINETIC_ENERGY)
                .count(),
            kinetic_energy_max: max(frames, |f| f.kinetic_energy),
            kinetic_energy_late: mean(late, |f| f.kinetic_energy),
            height_final_m: last.map_or(f64::NAN, |f| f.height_m),
            height_max_m: max(frames, |f| f.height_m),
            height_late_range_m: max(late, |f| f.height_m) - min(late, |f| f.height_m),
            compression_mean_pct: mean(frames, |f| f.compression_mean_pct),
            compression_late_pct: mean(late, |f| f.compression_mean_pct),
            compression_p99_max_pct: max(frames, |f| f.compression_p99_pct),
            outside_max: frames.iter().map(|f| f.outside).max().unwrap_or(0),
            outside_final: last.map_or(0, |f| f.outside),
            centre_of_mass_final: last.map_or([f64::NAN; 3], |f| f.centre_of_mass),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::box_walls;

    /// A block of `side`³ particles on the 2r lattice resting on the floor of
    /// Box.obj (centres one radius above the lowest wall particle).
    fn resting_block(walls: &Walls, side: usize) -> Vec<[f32; 3]> {
        let r = micelle_core::PARTICLE_RADIUS;
        let floor = walls.inner_bounds(0.0).0[1];
        let mut pos = Vec::new();
        for y in 0..side {
            for z in 0..side {
                for x in 0..side {
                    let c = |k: usize| -0.5 * side as f32 * 2.0 * r + r + k as f32 * 2.0 * r;
                    pos.push([c(x), floor + r + y as f32 * 2.0 * r, c(z)]);
                }
            }
        }
        pos
    }

    #[test]
    fn a_resting_block_has_no_energy_and_almost_no_compression() {
        let walls = box_walls();
        let pos = resting_block(&walls, 12);
        let vel = vec![[0.0; 3]; pos.len()];
        let mut m = Plausibility::new(&walls);
        let f = m.frame(0, &pos, &vel);
        assert_eq!(f.kinetic_energy, 0.0);
        assert_eq!(f.outside, 0);
        assert!(f.compression_mean_pct < 0.01, "{f:?}");
        assert!(f.compression_p99_pct < 0.01, "{f:?}");
        // The two layers within h of the floor are left out.
        assert_eq!(f.compression_particles, 10 * 12 * 12);
        // 12 layers of 2r: the 95th percentile is in the top layer.
        let top = 0.025 + 11.0 * 0.05;
        assert!((f.height_m - top).abs() < 1e-4, "{f:?}");
    }

    #[test]
    fn a_squeezed_block_is_compressed() {
        let walls = box_walls();
        let pos: Vec<[f32; 3]> = resting_block(&walls, 12)
            .into_iter()
            .map(|p| p.map(|c| 0.9 * c))
            .collect();
        let vel = vec![[0.0; 3]; pos.len()];
        let f = Plausibility::new(&walls).frame(0, &pos, &vel);
        // (1/0.9)³ − 1 = 37 % in the interior.
        assert!(f.compression_p99_pct > 30.0, "{f:?}");
        assert!(f.compression_mean_pct > 10.0, "{f:?}");
    }

    #[test]
    fn free_fall_has_the_energy_of_free_fall_and_escapes_are_counted() {
        let walls = box_walls();
        let pos = resting_block(&walls, 6);
        let t = 0.5f32;
        let vel = vec![[0.0, -9.81 * t, 0.0]; pos.len()];
        let f = Plausibility::new(&walls).frame(25, &pos, &vel);
        let expected = 0.5 * (9.81 * 0.5f64).powi(2);
        assert!((f.kinetic_energy - expected).abs() < 1e-4 * expected);
        assert_eq!(f.kinetic_energy, f.kinetic_energy_all);
        // Two escapees, one of them fast: counted outside, not in the fluid's energy.
        let (mut out, mut v) = (pos.clone(), vel.clone());
        out[0][1] = -5.0;
        out[1][0] = 7.0;
        v[0] = [0.0, -80.0, 0.0];
        let g = Plausibility::new(&walls).frame(0, &out, &v);
        assert_eq!(g.outside, 2);
        assert!((g.kinetic_energy - expected).abs() < 1e-4 * expected);
        assert!(g.kinetic_energy_all > 2.0 * expected);
    }

    #[test]
    fn a_nan_position_shows_in_the_frame_and_the_summary() {
        let walls = box_walls();
        let mut pos = resting_block(&walls, 4);
        pos[3][1] = f32::NAN;
        let vel = vec![[0.0; 3]; pos.len()];
        let mut m = Plausibility::new(&walls);
        let good = m.frame(0, &pos[4..], &vel[4..]);
        let bad = m.frame(1, &pos, &vel);
        assert!(bad.height_m.is_nan() && bad.compression_mean_pct.is_nan());
        assert_eq!(bad.compression_particles, 0);
        let s = PlausibilitySummary::of(&[good, bad]);
        assert!(s.height_max_m.is_nan() && s.height_final_m.is_nan());
        assert_eq!(s.frames, 2);
    }
}
