//! Rollout B against reference A, frame by frame (the library behind
//! `micelle compare`): the whole-sequence distance of docs/cconv_spec.md §5,
//! the centre-of-mass offset, and both rollouts' plausibility (docs/method.md
//! §8.2), so a rollout that boils or leaks shows beside one that settles.

use crate::metrics::{FrameComparison, compare, energy_summary};
use crate::plausibility::{Plausibility, PlausibilityReport};
use micelle_core::Walls;
use micelle_io::Rollout;
use serde::Serialize;
use std::collections::HashSet;

/// A figure of the reference and of the candidate.
#[derive(Clone, Debug, Serialize)]
pub struct Both<T> {
    /// Of the reference.
    pub reference: T,
    /// Of the candidate.
    pub candidate: T,
}

/// The largest kinetic energy of a rollout.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct EnergyPeak {
    /// Where.
    pub frame: i64,
    /// How much (J/kg).
    pub j_per_kg: f64,
}

/// What `compare` measured. The JSON keys name the figures: `kinetic_energy_*`,
/// `plausibility.{reference,candidate}.frames[].height_m`, `…compression…`,
/// `…outside`.
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    /// Mean over frames of the mean nearest distance (mm).
    pub mean_mm: f64,
    /// Per frame (mm).
    pub per_frame_mm: Vec<f64>,
    /// Per frame, the mean distance between particles of the same index (mm;
    /// `null` where the counts differ): how far the candidate's particles are
    /// from the reference's own, not from the nearest.
    pub per_frame_matched_mm: Vec<Option<f64>>,
    /// The frames both rollouts have.
    pub frames: Vec<i64>,
    /// Largest centre-of-mass offset (mm).
    pub com_max_dev_mm: f64,
    /// Largest centre-of-mass offset up to frame 50 (mm).
    pub com_max_dev_first50_mm: f64,
    /// Centre-of-mass offset per frame (mm).
    pub com_dev_mm: Vec<f64>,
    /// Kinetic energy of the reference per frame (J/kg).
    pub kinetic_energy_reference: Vec<f64>,
    /// Kinetic energy of the candidate per frame (J/kg).
    pub kinetic_energy_candidate: Vec<f64>,
    /// First frame of the kinetic-energy means.
    pub kinetic_energy_mean_from: i64,
    /// Largest kinetic energies.
    pub kinetic_energy_peak: Both<EnergyPeak>,
    /// Mean kinetic energies from `kinetic_energy_mean_from` on (J/kg).
    pub kinetic_energy_mean: Both<f64>,
    /// Plausibility of both rollouts' shared frames.
    pub plausibility: Both<PlausibilityReport>,
    /// Per-frame rows.
    #[serde(skip)]
    pub rows: Vec<FrameComparison>,
}

/// The plausibility of the frames of `r` listed in `frames`, in `walls`.
fn plausibility_of(r: &Rollout, walls: &Walls, frames: &HashSet<i64>) -> PlausibilityReport {
    let mut m = Plausibility::new(walls);
    PlausibilityReport::new(
        r.frame_ids
            .iter()
            .enumerate()
            .filter(|(_, f)| frames.contains(f))
            .map(|(k, &f)| m.frame(f, &r.pos[k], &r.vel[k]))
            .collect(),
    )
}

impl Comparison {
    /// Compares the frames both rollouts have (below `max_frame`, if given);
    /// `None` when they share none. Both rollouts are measured in the reference's
    /// walls (the candidate's where the reference has none, e.g. PLY frames).
    pub fn new(
        reference: &Rollout,
        candidate: &Rollout,
        max_frame: Option<i64>,
        energy_from: i64,
    ) -> Option<Comparison> {
        let rows = compare(reference, candidate, max_frame);
        if rows.is_empty() {
            return None;
        }
        let walls = reference
            .boundary
            .as_ref()
            .or(candidate.boundary.as_ref())
            .cloned()
            .unwrap_or_default();
        let shared: HashSet<i64> = rows.iter().map(|r| r.frame).collect();
        let com_max = |rows: &mut dyn Iterator<Item = &FrameComparison>| {
            rows.map(|r| r.com_mm).fold(0.0, f64::max)
        };
        let energy = energy_summary(&rows, energy_from);
        let peak = |k: usize| EnergyPeak {
            frame: energy.peak[k].0,
            j_per_kg: energy.peak[k].1,
        };
        Some(Comparison {
            mean_mm: rows.iter().map(|r| r.mean_mm).sum::<f64>() / rows.len() as f64,
            per_frame_mm: rows.iter().map(|r| r.mean_mm).collect(),
            per_frame_matched_mm: rows.iter().map(|r| r.matched_mm).collect(),
            frames: rows.iter().map(|r| r.frame).collect(),
            com_max_dev_mm: com_max(&mut rows.iter()),
            com_max_dev_first50_mm: com_max(&mut rows.iter().filter(|r| r.frame <= 50)),
            com_dev_mm: rows.iter().map(|r| r.com_mm).collect(),
            kinetic_energy_reference: rows.iter().map(|r| r.ke[0]).collect(),
            kinetic_energy_candidate: rows.iter().map(|r| r.ke[1]).collect(),
            kinetic_energy_mean_from: energy_from,
            kinetic_energy_peak: Both {
                reference: peak(0),
                candidate: peak(1),
            },
            kinetic_energy_mean: Both {
                reference: energy.mean_from[0],
                candidate: energy.mean_from[1],
            },
            plausibility: Both {
                reference: plausibility_of(reference, &walls, &shared),
                candidate: plausibility_of(candidate, &walls, &shared),
            },
            rows,
        })
    }
}
