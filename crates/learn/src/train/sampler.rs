//! Training samples: a uniformly random window (t, t+s, t+2s) of a uniformly
//! random ground-truth file, rotated about y (docs/cconv_spec.md §3).

use micelle_core::frames::rotate_y;
use micelle_core::{GroundTruth, Walls};

/// One training sample: three ground-truth frames and the walls.
#[derive(Clone, Debug, Default)]
pub struct Sample {
    /// Frame t positions.
    pub pos0: Vec<[f32; 3]>,
    /// Frame t velocities.
    pub vel0: Vec<[f32; 3]>,
    /// Frame t+s positions.
    pub pos1: Vec<[f32; 3]>,
    /// Frame t+s velocities (the Micelle net's scale labels).
    pub vel1: Vec<[f32; 3]>,
    /// Frame t+2s positions.
    pub pos2: Vec<[f32; 3]>,
    /// Frame t+2s velocities.
    pub vel2: Vec<[f32; 3]>,
    /// Wall particles.
    pub walls: Walls,
}

/// Settings of a training run. `Default` follows docs/cconv_spec.md §3
/// (batch 16, lr 1e-3, Adam ε 1e-6, halving schedule); the iteration count is
/// the budget.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    /// Iterations (batches). DLF: 50,000.
    pub iterations: u64,
    /// Samples per batch. DLF: 16.
    pub batch: usize,
    /// Base learning rate. DLF: 1e-3.
    pub lr: f32,
    /// Seed of the sample draws and rotations.
    pub seed: u64,
    /// Rotate each sample about y by U[0, 2π) (DLF's 6k-box setting).
    pub random_rotation: bool,
    /// Frames between the three frames of a sample (1: consecutive; 2 trains a
    /// model with dt' = 2 dt, the "Euler 2Δt" of the paper's Table 3).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub stride: usize,
}

fn one() -> usize {
    1
}

fn is_one(s: &usize) -> bool {
    *s == 1
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            iterations: 50_000,
            batch: 16,
            lr: 1e-3,
            seed: 0,
            random_rotation: true,
            stride: 1,
        }
    }
}

/// Draws sample `k` of iteration `it`: a uniformly random window of a uniformly
/// random file (with replacement — DLF shuffles files and windows per pass; a
/// draw per (seed, iteration, k) makes a resumed run continue the same stream).
/// `files` must hold at least one window.
pub fn draw_sample(files: &[GroundTruth], cfg: &TrainConfig, it: u64, k: usize) -> Sample {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(
        cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (it << 16) ^ k as u64,
    );
    let st = cfg.stride.max(1);
    let total: usize = files.iter().map(|f| f.windows(st)).sum();
    let mut w = rng.random_range(0..total.max(1));
    let f = files.iter().find(|f| {
        if w < f.windows(st) {
            true
        } else {
            w -= f.windows(st);
            false
        }
    });
    let f = f.expect("at least one window");
    let (c, s) = if cfg.random_rotation {
        let th = rng.random_range(0.0..std::f32::consts::TAU);
        (th.cos(), th.sin())
    } else {
        (1.0, 0.0)
    };
    Sample {
        pos0: rotate_y(&f.pos[w], c, s),
        vel0: rotate_y(&f.vel[w], c, s),
        pos1: rotate_y(&f.pos[w + st], c, s),
        vel1: rotate_y(&f.vel[w + st], c, s),
        pos2: rotate_y(&f.pos[w + 2 * st], c, s),
        vel2: rotate_y(&f.vel[w + 2 * st], c, s),
        walls: Walls {
            pos: rotate_y(&f.walls.pos, c, s),
            normals: rotate_y(&f.walls.normals, c, s),
        },
    }
}
