//! Training samples: a uniformly random window (t, t+s, t+2s) of a uniformly
//! random ground-truth file, rotated about y (docs/cconv_spec.md §3).

use crate::bf16::Precision;
use crate::cconv::geometry::{DLF_EXTENT, radius_of_extent};
use micelle_core::frames::rotate_y;
use micelle_core::neighbors::cell_order;
use micelle_core::{GroundTruth, Walls};

/// One training sample: three ground-truth frames and the walls, the particles
/// in grid-cell order of frame t (the same permutation in every frame).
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
    /// Frame t+2s positions (empty for a one-step loss).
    pub pos2: Vec<[f32; 3]>,
    /// Frame t+2s velocities.
    pub vel2: Vec<[f32; 3]>,
    /// Frames t+3s and t+4s (positions, velocities) of a bundled net's unroll
    /// (two calls of two frames each; docs/method.md §7); empty otherwise.
    pub later: Vec<crate::PosVel>,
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
    /// Standard deviation σ (m) of the noise on each sample's input frame, as
    /// if the step before it had gone wrong by δ ~ N(0, σ²) per coordinate:
    /// x_t += δ, v_t += δ / dt (random-walk input noise, Sanchez-Gonzalez et al.
    /// 2020). The targets stay the ground truth, so the network learns to correct
    /// its own drift. 0 (the default) draws nothing.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub input_noise: f32,
    /// Interval (s) of the data's frames, which turns the input noise's δ into
    /// a velocity: 1/50 for the 6K data (the default, not written), 1/60 for
    /// the DamBreak.
    #[serde(
        default = "crate::default_frame_dt",
        skip_serializing_if = "crate::is_default_frame_dt"
    )]
    pub frame_dt: f32,
    /// Arithmetic of the conv GEMMs, forward and backward: f32 (exact, the
    /// default) or bf16 inputs with f32 sums (docs/training/bf16/README.md).
    #[serde(default, skip_serializing_if = "is_f32")]
    pub precision: Precision,
    /// Every this many iterations Adam's moments are rounded to bfloat16 in
    /// memory, so that a checkpoint written then stores them in bf16 and still
    /// holds the exact state: 5.6 instead of 8.5 MB for the Micelle net, small
    /// enough to commit and resume bit for bit in a later session
    /// (docs/training/long34/README.md). 0 (the default) never rounds.
    #[serde(default, skip_serializing_if = "is_zero_u64")]
    pub bf16_moments_every: u64,
}

fn is_zero_u64(x: &u64) -> bool {
    *x == 0
}

fn is_f32(p: &Precision) -> bool {
    *p == Precision::F32
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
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
            input_noise: 0.0,
            frame_dt: crate::FRAME_DT,
            precision: Precision::F32,
            bf16_moments_every: 0,
        }
    }
}

/// One draw of N(0, 1) (Box–Muller; no extra dependency).
fn standard_normal(rng: &mut impl rand::Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::MIN_POSITIVE..1.0);
    let u2: f32 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Draws sample `k` of iteration `it`: a uniformly random window of `frames`
/// frames after t (2, or 4 for a bundled net) of a uniformly random file (with
/// replacement — DLF shuffles files and windows per pass; a draw per (seed,
/// iteration, k) makes a resumed run continue the same stream). `files` must
/// hold at least one window.
pub fn draw_sample(
    files: &[GroundTruth],
    cfg: &TrainConfig,
    it: u64,
    k: usize,
    frames: usize,
) -> Sample {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(
        cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (it << 16) ^ k as u64,
    );
    let st = cfg.stride.max(1);
    let total: usize = files.iter().map(|f| f.windows(st, frames)).sum();
    let mut w = rng.random_range(0..total.max(1));
    let f = files.iter().find(|f| {
        if w < f.windows(st, frames) {
            true
        } else {
            w -= f.windows(st, frames);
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
    // The particles in grid-cell order of frame t (the model is equivariant to
    // their order): a conv's neighbouring output rows then read mostly the same
    // input rows, in cache, where the data's own order scatters them.
    let order = cell_order(&f.pos[w], radius_of_extent(DLF_EXTENT));
    let frame = |x: &[[f32; 3]]| -> Vec<[f32; 3]> {
        let r = rotate_y(x, c, s);
        order.iter().map(|&i| r[i as usize]).collect()
    };
    let (mut pos0, mut vel0) = (frame(&f.pos[w]), frame(&f.vel[w]));
    if cfg.input_noise > 0.0 {
        let dt = cfg.frame_dt * st as f32;
        for (x, v) in pos0.iter_mut().zip(vel0.iter_mut()) {
            for k in 0..3 {
                let d = cfg.input_noise * standard_normal(&mut rng);
                x[k] += d;
                v[k] += d / dt;
            }
        }
    }
    Sample {
        pos0,
        vel0,
        pos1: frame(&f.pos[w + st]),
        vel1: frame(&f.vel[w + st]),
        // A one-step loss (DPI-Nets') draws windows of two frames.
        pos2: if frames >= 2 {
            frame(&f.pos[w + 2 * st])
        } else {
            Vec::new()
        },
        vel2: if frames >= 2 {
            frame(&f.vel[w + 2 * st])
        } else {
            Vec::new()
        },
        later: (3..=frames)
            .map(|j| (frame(&f.pos[w + j * st]), frame(&f.vel[w + j * st])))
            .collect(),
        walls: Walls {
            pos: rotate_y(&f.walls.pos, c, s),
            normals: rotate_y(&f.walls.normals, c, s),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> GroundTruth {
        let frame = |k: usize| -> Vec<[f32; 3]> {
            (0..500)
                .map(|i| [i as f32 * 0.01, 0.5 + 0.01 * k as f32, 0.0])
                .collect()
        };
        GroundTruth {
            scene_id: "s".into(),
            pos: (0..4).map(frame).collect(),
            vel: vec![vec![[0.0, 0.5, 0.0]; 500]; 4],
            walls: Walls::default(),
        }
    }

    #[test]
    fn particles_come_in_cell_order_the_same_in_every_frame() {
        // Input order scrambled along x; each particle keeps its x in every frame.
        let mut f = scene();
        for frame in &mut f.pos {
            for (i, p) in frame.iter_mut().enumerate() {
                p[0] = ((i * 7919) % 500) as f32 * 0.01;
            }
        }
        let cfg = TrainConfig {
            random_rotation: false,
            ..TrainConfig::default()
        };
        let x = |frame: &[[f32; 3]]| frame.iter().map(|p| p[0]).collect::<Vec<f32>>();
        let mut want = x(&f.pos[0]);
        want.sort_by(f32::total_cmp);
        let s = draw_sample(&[f], &cfg, 3, 1, 2);
        assert_eq!(x(&s.pos0), x(&s.pos1));
        assert_eq!(x(&s.pos0), x(&s.pos2));
        let mut sorted = x(&s.pos0);
        sorted.sort_by(f32::total_cmp);
        assert_eq!(sorted, want, "a permutation of the particles");
        // Along x the cells come in order: no step back by more than a cell.
        let cell = radius_of_extent(DLF_EXTENT);
        assert!(x(&s.pos0).windows(2).all(|w| w[1] > w[0] - cell));
    }

    #[test]
    fn input_noise_perturbs_frame_t_only_with_the_asked_spread() {
        let files = [scene()];
        let clean = TrainConfig {
            random_rotation: false,
            ..TrainConfig::default()
        };
        let noisy = TrainConfig {
            input_noise: 1e-3,
            ..clean
        };
        let (a, b) = (
            draw_sample(&files, &clean, 3, 1, 2),
            draw_sample(&files, &noisy, 3, 1, 2),
        );
        assert_eq!(
            (a.pos1.clone(), a.pos2.clone()),
            (b.pos1.clone(), b.pos2.clone())
        );
        let d: Vec<f32> = a
            .pos0
            .iter()
            .zip(&b.pos0)
            .flat_map(|(p, q)| (0..3).map(move |k| q[k] - p[k]))
            .collect();
        let rms = (d.iter().map(|x| x * x).sum::<f32>() / d.len() as f32).sqrt();
        assert!((rms - 1e-3).abs() < 1e-4, "{rms}");
        // The velocity moves as if the last step had gone wrong by the same δ.
        let (i, k) = (7, 1);
        let dv = b.vel0[i][k] - a.vel0[i][k];
        approx::assert_relative_eq!(
            dv,
            (b.pos0[i][k] - a.pos0[i][k]) / 0.02,
            max_relative = 1e-3
        );
        // The same draw again: a resumed run continues the same stream.
        assert_eq!(draw_sample(&files, &noisy, 3, 1, 2).pos0, b.pos0);
    }
}
