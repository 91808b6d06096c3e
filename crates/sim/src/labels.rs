//! The scale head's training distribution (docs/method.md §2, §5): for every
//! frame of a data set, the exact velocity-entropy gridding, its particles'
//! depth labels and its micelle sizes, counted separately over calm frames
//! (kinetic energy below [`CALM_KINETIC_ENERGY`]) and moving ones. A head
//! trained on splashing fluid alone shows here as an empty calm column.

use crate::SimError;
use crate::metrics::kinetic_energy;
use crate::plausibility::CALM_KINETIC_ENERGY;
use crate::rollout::Progress;
use micelle_core::gridding::{GriddingParams, Root, RootKind, grid_by_velocity_entropy};
use micelle_io::record::record_files;
use micelle_io::rollout::{load_scene, scene_names, split_dir};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;

/// Micelle-size bins: bin b holds sizes in `[2^b, 2^(b+1))`.
const SIZE_BINS: usize = 12;

/// Labels and micelles over a set of frames.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LabelHistogram {
    /// Frames counted.
    pub frames: usize,
    /// Particles counted (over all frames).
    pub particles: u64,
    /// Micelles counted (over all frames).
    pub micelles: u64,
    /// Particles per depth label (index = depth).
    pub particles_by_depth: Vec<u64>,
    /// Micelles per size bin: entry b counts micelles of `2^b ..= 2^(b+1) − 1`
    /// particles.
    pub micelles_by_size: Vec<u64>,
}

impl LabelHistogram {
    fn add(&mut self, other: &LabelHistogram) {
        self.frames += other.frames;
        self.particles += other.particles;
        self.micelles += other.micelles;
        for (dst, src) in [
            (&mut self.particles_by_depth, &other.particles_by_depth),
            (&mut self.micelles_by_size, &other.micelles_by_size),
        ] {
            if dst.len() < src.len() {
                dst.resize(src.len(), 0);
            }
            for (d, s) in dst.iter_mut().zip(src) {
                *d += s;
            }
        }
    }

    /// Mean particles per micelle.
    pub fn mean_particles_per_micelle(&self) -> f64 {
        self.particles as f64 / self.micelles.max(1) as f64
    }

    /// Mean depth label of a particle.
    pub fn mean_depth(&self) -> f64 {
        self.particles_by_depth
            .iter()
            .enumerate()
            .map(|(d, &n)| d as f64 * n as f64)
            .sum::<f64>()
            / self.particles.max(1) as f64
    }
}

/// The label statistics of a data set.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LabelStats {
    /// The gridding that made the labels.
    pub gridding: GriddingParams,
    /// Its root cell.
    pub root: RootKind,
    /// Scenes read (train and valid).
    pub scenes: usize,
    /// Every `every`-th frame was gridded.
    pub every: usize,
    /// Kinetic energy below which a frame is calm (J/kg).
    pub calm_below_j_per_kg: f64,
    /// Calm frames.
    pub calm: LabelHistogram,
    /// Moving frames.
    pub moving: LabelHistogram,
}

/// The histogram of one frame's exact gridding.
fn frame_histogram(
    pos: &[[f32; 3]],
    vel: &[[f32; 3]],
    p: &GriddingParams,
    root: Root,
) -> LabelHistogram {
    let m = grid_by_velocity_entropy(pos, vel, p, root);
    let mut h = LabelHistogram {
        frames: 1,
        particles: pos.len() as u64,
        micelles: m.len() as u64,
        particles_by_depth: Vec::new(),
        micelles_by_size: vec![0; SIZE_BINS],
    };
    for &d in &m.label {
        if h.particles_by_depth.len() <= d as usize {
            h.particles_by_depth.resize(d as usize + 1, 0);
        }
        h.particles_by_depth[d as usize] += 1;
    }
    for k in 0..m.len() {
        let size = m.get(k).members.len().max(1);
        h.micelles_by_size[(size.ilog2() as usize).min(SIZE_BINS - 1)] += 1;
    }
    h
}

/// Grids every `every`-th frame of every scene of `data` (its `train/` and
/// `valid/` folders, or the folder itself) from the `root` of each scene's
/// container, one scene in memory at a time.
pub fn label_stats(
    data: &Path,
    gridding: &GriddingParams,
    root: RootKind,
    every: usize,
    progress: &dyn Progress,
) -> Result<LabelStats, SimError> {
    let every = every.max(1);
    let mut dirs: Vec<_> = ["train", "valid"]
        .iter()
        .map(|s| split_dir(data, s))
        .collect();
    dirs.dedup();
    let mut scenes = Vec::new();
    for dir in dirs {
        for name in scene_names(&record_files(&dir)?) {
            scenes.push((dir.clone(), name));
        }
    }
    if scenes.is_empty() {
        return Err(SimError::Input(format!(
            "{}: no record files (nor in train/ or valid/)",
            data.display()
        )));
    }
    progress.length(scenes.len() as u64);
    let mut stats = LabelStats {
        gridding: *gridding,
        root,
        scenes: scenes.len(),
        every,
        calm_below_j_per_kg: CALM_KINETIC_ENERGY,
        calm: LabelHistogram::default(),
        moving: LabelHistogram::default(),
    };
    for (dir, name) in &scenes {
        progress.message(name);
        let gt = load_scene(dir, name)?;
        let scene_root = Root::new(root, &gt.walls.pos);
        let frames: Vec<(bool, LabelHistogram)> = (0..gt.pos.len())
            .step_by(every)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|k| {
                (
                    kinetic_energy(&gt.vel[k]) < CALM_KINETIC_ENERGY,
                    frame_histogram(&gt.pos[k], &gt.vel[k], gridding, scene_root),
                )
            })
            .collect();
        for (calm, h) in &frames {
            if *calm {
                stats.calm.add(h)
            } else {
                stats.moving.add(h)
            }
        }
        progress.advance(1);
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_still_block_is_one_coarse_label_and_sizes_are_binned() {
        let pos: Vec<[f32; 3]> = (0..512)
            .map(|i| {
                [
                    (i % 8) as f32 * 0.05,
                    (i / 64) as f32 * 0.05,
                    ((i / 8) % 8) as f32 * 0.05,
                ]
            })
            .collect();
        let still = vec![[0.0; 3]; pos.len()];
        let p = GriddingParams::default();
        let h = frame_histogram(&pos, &still, &p, Root::Fluid);
        assert_eq!(h.particles, 512);
        assert_eq!(h.particles_by_depth.iter().sum::<u64>(), 512);
        assert_eq!(h.micelles_by_size.iter().sum::<u64>(), h.micelles);
        // Still fluid splits on the count alone: 512 → 8 octants of 64.
        assert_eq!(h.micelles, 8);
        assert_eq!(h.micelles_by_size[6], 8);
        assert_eq!(h.mean_depth(), 1.0);
        // Shearing the block makes finer labels.
        let sheared: Vec<[f32; 3]> = pos.iter().map(|p| [20.0 * p[1], 0.0, 0.0]).collect();
        assert!(frame_histogram(&pos, &sheared, &p, Root::Fluid).mean_depth() > 1.5);
    }
}
