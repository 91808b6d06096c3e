//! Evaluation of a learned simulator on ground-truth scenes (CCONV_SPEC §5):
//!
//! - n+1 / n+2 errors: from the ground-truth state of every frame f0 with
//!   `f0 % frame_skip == 0` (with f0+2 in the scene), two model steps; the mean
//!   distance between corresponding particles and ground truth at f0+1, f0+2;
//! - whole-sequence error: one rollout per scene from frame 0, never re-fed with
//!   ground truth; at every frame k > 0 with `k % frame_skip == 0`, the mean
//!   distance from each ground-truth particle to the nearest predicted one —
//!   aligned (after k steps) and in DeepLagrangianFluids' variant (after k+1
//!   steps, their issue #29).

use crate::projection::{count_outside, inner_bounds};
use micelle_core::neighbors::nearest_distances;
use serde::Serialize;
use std::time::Instant;

/// One ground-truth scene: frames in order, frame 0 first, and its walls.
#[derive(Clone, Debug, Default)]
pub struct GtScene {
    /// Scene name.
    pub scene_id: String,
    /// Positions per frame (m).
    pub pos: Vec<Vec<[f32; 3]>>,
    /// Velocities per frame (m/s).
    pub vel: Vec<Vec<[f32; 3]>>,
    /// Wall particles (network input).
    pub box_pos: Vec<[f32; 3]>,
    /// Their normals.
    pub box_normals: Vec<[f32; 3]>,
}

/// A learned simulator as the evaluation sees it.
pub trait Simulator {
    /// Per-scene state (e.g. a grid over the walls), made once per scene.
    type SceneState;
    /// What a rollout carries from frame to frame (predicted scales, an NN-RK2
    /// frame due); a fresh one starts every rollout and every n+1/n+2 window.
    type RolloutState: Default;
    /// Prepares a scene.
    fn prepare(&self, box_pos: &[[f32; 3]]) -> Self::SceneState;
    /// One 1/50 s step.
    fn step(
        &self,
        scene: &Self::SceneState,
        rollout: &mut Self::RolloutState,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>);
}

/// Errors of one scene (or the mean over scenes).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct EvalErrors {
    /// Scene name ("all" for the mean).
    pub scene: String,
    /// Mean n+1 error (mm).
    pub err_n1_mm: f64,
    /// Mean n+2 error (mm).
    pub err_n2_mm: f64,
    /// Whole-sequence error, aligned (mm).
    pub whole_seq_mm: f64,
    /// Whole-sequence error, DLF-code variant (mm).
    pub whole_seq_dlf_mm: f64,
    /// Mean wall time per model step (ms).
    pub ms_per_frame: f64,
    /// Fraction of particles outside the walls' bounding box at the end of the rollout.
    pub left_box_frac: f64,
    /// Frames of the scene(s).
    pub frames: usize,
    /// Number of (scene, f0) n+1/n+2 entries.
    pub n_entries: usize,
    /// Scenes whose rollout exploded (a non-finite state or a particle faster
    /// than [`EXPLODED_SPEED`]); their whole-sequence errors cover the frames
    /// before it.
    pub exploded: Vec<(String, usize)>,
}

/// A rollout with a particle faster than this (m/s) has exploded.
pub const EXPLODED_SPEED: f32 = 1000.0;

/// Why a rolled-out state `(x, v)` is broken, naming the first bad particle: a
/// non-finite position or velocity, or a speed over [`EXPLODED_SPEED`].
pub fn blowup(x: &[[f32; 3]], v: &[[f32; 3]]) -> Option<String> {
    if let Some(i) = x
        .iter()
        .chain(v)
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Some(format!(
            "particle {} has a non-finite position or velocity",
            i % x.len().max(1)
        ));
    }
    v.iter()
        .position(|v| v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > EXPLODED_SPEED * EXPLODED_SPEED)
        .map(|i| {
            format!("the rollout exploded (particle {i} moves faster than {EXPLODED_SPEED} m/s)")
        })
}

/// The full report.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct EvalReport {
    /// Means over the scenes' entries (n+1/n+2 over all entries, whole-sequence
    /// over all compared frames — DLF's averaging).
    pub all: EvalErrors,
    /// Each scene.
    pub per_scene: Vec<EvalErrors>,
}

fn mean_pair_distance(a: &[[f32; 3]], b: &[[f32; 3]]) -> Option<f64> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for (p, q) in a.iter().zip(b) {
        let d = ((p[0] - q[0]) as f64).powi(2)
            + ((p[1] - q[1]) as f64).powi(2)
            + ((p[2] - q[2]) as f64).powi(2);
        if d.is_finite() {
            sum += d.sqrt();
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

fn mean_nearest(gt: &[[f32; 3]], pred: &[[f32; 3]]) -> f64 {
    let d = nearest_distances(pred, gt, 0.05);
    let finite: Vec<f64> = d
        .iter()
        .filter(|x| x.is_finite())
        .map(|&x| x as f64)
        .collect();
    finite.iter().sum::<f64>() / finite.len().max(1) as f64
}

/// Evaluates `sim` on `scenes` with the given frame skip (DLF's CLI default: 5).
pub fn evaluate<S: Simulator>(sim: &S, scenes: &[GtScene], frame_skip: usize) -> EvalReport {
    let skip = frame_skip.max(1);
    let mut per_scene = Vec::new();
    let (mut n1_all, mut n2_all, mut ws_all, mut wsd_all) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut steps, mut secs) = (0usize, 0f64);
    let mut left = (0usize, 0usize);
    for s in scenes {
        let state = sim.prepare(&s.box_pos);
        let mut timed = |ro: &mut S::RolloutState, x: &[[f32; 3]], v: &[[f32; 3]]| {
            let t = Instant::now();
            let r = sim.step(&state, ro, x, v, &s.box_pos, &s.box_normals);
            secs += t.elapsed().as_secs_f64();
            steps += 1;
            r
        };
        let nf = s.pos.len();
        let (mut n1, mut n2) = (Vec::new(), Vec::new());
        for f0 in (0..nf.saturating_sub(2)).step_by(skip) {
            let mut ro = S::RolloutState::default();
            let (p1, v1) = timed(&mut ro, &s.pos[f0], &s.vel[f0]);
            let (p2, _) = timed(&mut ro, &p1, &v1);
            if let Some(e) = mean_pair_distance(&p1, &s.pos[f0 + 1]) {
                n1.push(e);
            }
            if let Some(e) = mean_pair_distance(&p2, &s.pos[f0 + 2]) {
                n2.push(e);
            }
        }
        // One rollout; keep the state after k steps (aligned) and compare the
        // state after k+1 steps with frame k too (DLF variant).
        let (mut ws, mut wsd) = (Vec::new(), Vec::new());
        let (mut x, mut v) = (s.pos[0].clone(), s.vel[0].clone());
        let mut ro = S::RolloutState::default();
        let mut blew = None;
        for k in 1..nf {
            let (x1, v1) = timed(&mut ro, &x, &v);
            if blowup(&x1, &v1).is_some() {
                blew = Some(k);
                break;
            }
            // x1 is the prediction for frame k; DLF compares it with frame k-1.
            if k % skip == 0 {
                ws.push(mean_nearest(&s.pos[k], &x1));
            }
            if (k - 1) > 0 && (k - 1) % skip == 0 {
                wsd.push(mean_nearest(&s.pos[k - 1], &x1));
            }
            x = x1;
            v = v1;
        }
        if blew.is_none() && nf > 1 && (nf - 1) % skip == 0 {
            // DLF's last compared frame needs one more application.
            let (x1, _) = timed(&mut ro, &x, &v);
            wsd.push(mean_nearest(&s.pos[nf - 1], &x1));
        }
        let (lo, hi) = inner_bounds(&s.box_pos, 0.0);
        let out = count_outside(&x, lo, hi);
        left.0 += out;
        left.1 += x.len();
        let mean = |v: &[f64]| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        per_scene.push(EvalErrors {
            scene: s.scene_id.clone(),
            err_n1_mm: 1e3 * mean(&n1),
            err_n2_mm: 1e3 * mean(&n2),
            whole_seq_mm: 1e3 * mean(&ws),
            whole_seq_dlf_mm: 1e3 * mean(&wsd),
            ms_per_frame: 0.0,
            left_box_frac: out as f64 / x.len().max(1) as f64,
            frames: nf,
            n_entries: n1.len(),
            exploded: blew.map(|k| (s.scene_id.clone(), k)).into_iter().collect(),
        });
        n1_all.extend(n1);
        n2_all.extend(n2);
        ws_all.extend(ws);
        wsd_all.extend(wsd);
    }
    let ms = 1e3 * secs / steps.max(1) as f64;
    for p in &mut per_scene {
        p.ms_per_frame = ms;
    }
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    EvalReport {
        all: EvalErrors {
            scene: "all".into(),
            err_n1_mm: 1e3 * mean(&n1_all),
            err_n2_mm: 1e3 * mean(&n2_all),
            whole_seq_mm: 1e3 * mean(&ws_all),
            whole_seq_dlf_mm: 1e3 * mean(&wsd_all),
            ms_per_frame: ms,
            left_box_frac: left.0 as f64 / left.1.max(1) as f64,
            frames: per_scene.iter().map(|p| p.frames).sum(),
            n_entries: n1_all.len(),
            exploded: per_scene.iter().flat_map(|p| p.exploded.clone()).collect(),
        },
        per_scene,
    }
}

impl<S: Simulator> Simulator for &S {
    type SceneState = S::SceneState;
    type RolloutState = S::RolloutState;

    fn prepare(&self, box_pos: &[[f32; 3]]) -> Self::SceneState {
        (*self).prepare(box_pos)
    }

    fn step(
        &self,
        scene: &Self::SceneState,
        rollout: &mut Self::RolloutState,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        (*self).step(scene, rollout, pos, vel, box_pos, box_normals)
    }
}

impl Simulator for crate::net::CConvNet {
    type SceneState = micelle_core::neighbors::PointGrid;
    type RolloutState = ();

    fn prepare(&self, box_pos: &[[f32; 3]]) -> Self::SceneState {
        self.wall_grid(box_pos)
    }

    fn step(
        &self,
        grid: &Self::SceneState,
        _: &mut (),
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let o = crate::net::CConvNet::step(self, pos, vel, box_pos, box_normals, grid);
        (o.pos, o.vel)
    }
}

impl Simulator for crate::micelle_net::MicelleSolver {
    type SceneState = micelle_core::neighbors::PointGrid;
    type RolloutState = crate::micelle_net::MicelleRollout;

    fn prepare(&self, box_pos: &[[f32; 3]]) -> Self::SceneState {
        micelle_core::neighbors::PointGrid::new(
            box_pos,
            crate::cconv::geometry::radius_of_extent(crate::cconv::geometry::DLF_EXTENT),
        )
    }

    fn step(
        &self,
        grid: &Self::SceneState,
        rollout: &mut Self::RolloutState,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (x, v, _) = self.advance(grid, rollout, pos, vel, box_pos, box_normals);
        (x, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ground truth that moves with constant velocity; the "model" is exact
    /// ballistic motion, so every error is 0 except the DLF variant, which compares
    /// a prediction one frame ahead.
    struct Drift;
    impl Simulator for Drift {
        type SceneState = ();
        type RolloutState = ();
        fn prepare(&self, _: &[[f32; 3]]) {}
        fn step(
            &self,
            _: &(),
            _: &mut (),
            pos: &[[f32; 3]],
            vel: &[[f32; 3]],
            _: &[[f32; 3]],
            _: &[[f32; 3]],
        ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
            (
                pos.iter()
                    .zip(vel)
                    .map(|(p, v)| [p[0] + 0.02 * v[0], p[1], p[2]])
                    .collect(),
                vel.to_vec(),
            )
        }
    }

    #[test]
    fn exact_model_scores_zero_and_dlf_variant_sees_one_frame_of_motion() {
        let n = 50;
        let frames = 21;
        let scene = GtScene {
            scene_id: "s".into(),
            pos: (0..frames)
                .map(|k| {
                    (0..n)
                        .map(|i| [i as f32 * 1.0 + 0.02 * k as f32, 0.0, 0.0])
                        .collect()
                })
                .collect(),
            vel: (0..frames).map(|_| vec![[1.0, 0.0, 0.0]; n]).collect(),
            box_pos: vec![[-10.0, -10.0, -10.0], [100.0, 10.0, 10.0]],
            box_normals: vec![[0.0, 1.0, 0.0]; 2],
        };
        let r = evaluate(&Drift, &[scene], 5);
        assert!(r.all.err_n1_mm < 1e-3 && r.all.err_n2_mm < 1e-3 && r.all.whole_seq_mm < 1e-2);
        // One frame ahead: 0.02 m = 20 mm.
        approx::assert_abs_diff_eq!(r.all.whole_seq_dlf_mm, 20.0, epsilon = 1e-2);
        assert_eq!(r.all.n_entries, 4); // f0 = 0, 5, 10, 15
        assert_eq!(r.all.left_box_frac, 0.0);
    }
}
