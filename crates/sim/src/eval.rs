//! Evaluation of a simulator on ground-truth scenes (docs/cconv_spec.md §5):
//!
//! - n+1 / n+2 errors: from the ground-truth state of every frame f0 with
//!   `f0 % frame_skip == 0` (with f0+2 in the scene), two model steps; the mean
//!   distance between corresponding particles and ground truth at f0+1, f0+2;
//! - whole-sequence error: one rollout per scene from frame 0, never re-fed with
//!   ground truth; at every frame k > 0 with `k % frame_skip == 0`, the mean
//!   distance from each ground-truth particle to the nearest predicted one —
//!   aligned (after k steps) and in DeepLagrangianFluids' variant (after k+1
//!   steps, their issue #29) — and split into the splash (frames up to 2 s)
//!   and the rest, so that a calm-phase failure cannot hide behind the splash;
//! - the plausibility (docs/method.md §8.2) of every rollout frame and of the
//!   ground truth, side by side;
//! - the n+1 error split into the particles that start within the obstacle
//!   conv's radius of a wall particle and the rest, so that a model which
//!   has not learned the walls shows it before its rollouts leak.

use crate::learned::LearnedReport;
use crate::metrics::mean_nearest_distance;
use crate::plausibility::{Plausibility, PlausibilitySummary};
use crate::rollout::{Flow, step_frames};
use crate::scales::{ScaleReport, scale_report};
use crate::simulator::{State, StepFailure, checked_step};
use crate::{LearnedOptions, Model, SimError, Simulator};
use micelle_core::neighbors::{PointGrid, SearchParams};
use micelle_core::{GroundTruth, Walls};
use micelle_io::rollout::{Grouping, load_ground_truth, split_dir};
use micelle_learn::cconv::geometry::{DLF_EXTENT, radius_of_extent};
use micelle_learn::micelle_net::MicelleStats;
use micelle_learn::micelle_net::Rk2Form;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Errors of one scene (or the mean over scenes).
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct EvalErrors {
    /// Scene name ("all" for the mean).
    pub scene: String,
    /// Mean n+1 error (mm).
    pub err_n1_mm: f64,
    /// Mean n+2 error (mm).
    pub err_n2_mm: f64,
    /// Mean n+1 error of the particles with a wall particle within
    /// [`WALL_RANGE`] at the start frame (mm; NaN when there are none).
    pub err_n1_near_walls_mm: f64,
    /// Mean n+1 error of the other particles (mm).
    pub err_n1_interior_mm: f64,
    /// Whole-sequence error, aligned (mm).
    pub whole_seq_mm: f64,
    /// Whole-sequence error, DLF-code variant (mm).
    pub whole_seq_dlf_mm: f64,
    /// Whole-sequence error (aligned) over frames 1..=100, the first 2 s (mm).
    pub whole_seq_first_2s_mm: f64,
    /// Whole-sequence error (aligned) over the frames after 2 s (mm; NaN for
    /// scenes of 2 s or less).
    pub whole_seq_after_2s_mm: f64,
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

/// The full report.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct EvalReport {
    /// Means over the scenes' entries (n+1/n+2 over all entries, whole-sequence
    /// over all compared frames — DLF's averaging).
    pub all: EvalErrors,
    /// How they were scored.
    pub scoring: Scoring,
    /// Each scene.
    pub per_scene: Vec<EvalErrors>,
    /// The Micelle net's micelles over all its network calls.
    pub micelle_stats: Option<MicelleStats>,
    /// Plausibility of each scene's rollout against its ground truth.
    pub plausibility: Vec<ScenePlausibility>,
}

/// One scene's whole-sequence rollout and its ground truth, as plausibility
/// summaries over all their frames.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ScenePlausibility {
    /// Scene name.
    pub scene: String,
    /// Of the rollout (up to a blow-up).
    pub rollout: PlausibilitySummary,
    /// Of the ground truth.
    pub ground_truth: PlausibilitySummary,
}

/// Seconds of the splash phase, split off the whole-sequence error.
pub const SPLASH_S: f64 = 2.0;

/// How the errors are scored: which frames, in which units.
#[derive(Clone, Copy, Debug, Serialize, PartialEq)]
pub struct Scoring {
    /// Every k-th frame starts an n+1/n+2 window and is compared in the
    /// rollout (DLF's CLI default: 5).
    pub frame_skip: usize,
    /// Distances are multiplied by this before they are reported: 1.1 for
    /// the DamBreak, whose records are FleX's metres / 1.1, so that its errors
    /// are in FleX's units as DLF's `evaluation.scale` reports them
    /// (docs/pbf.md); 1 elsewhere.
    pub scale: f64,
    /// Frame rate of the records, which places the splash's end.
    pub fps: f64,
}

impl Scoring {
    /// DLF's scoring of the 6K data: every 5th frame, metres, 50 fps.
    pub fn dlf() -> Scoring {
        Scoring {
            frame_skip: 5,
            scale: 1.0,
            fps: micelle_core::FRAME_RATE,
        }
    }

    /// Frames of the splash phase.
    pub fn splash_frames(&self) -> usize {
        (SPLASH_S * self.fps).round() as usize
    }
}

/// A particle is near the walls when a wall particle is within the obstacle
/// conv's radius (0.1125 m): the particles whose wall features are not zero.
pub const WALL_RANGE: f32 = radius_of_extent(DLF_EXTENT);

/// The mean of `v`; NaN when empty (no frame to compare is not a zero error).
fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn mean_pair_distance(a: &[[f32; 3]], b: &[[f32; 3]]) -> Option<f64> {
    mean_pair_distance_where(a, b, |_| true)
}

/// The mean distance over the pairs `keep` selects by index; None when it
/// selects none that is finite.
fn mean_pair_distance_where(
    a: &[[f32; 3]],
    b: &[[f32; 3]],
    keep: impl Fn(usize) -> bool,
) -> Option<f64> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for (i, (p, q)) in a.iter().zip(b).enumerate() {
        if !keep(i) {
            continue;
        }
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

/// The per-entry errors (m) behind [`EvalErrors`]: of one scene, or of all.
#[derive(Default)]
struct Entries {
    splash_frames: usize,
    n1: Vec<f64>,
    n2: Vec<f64>,
    n1_walls: Vec<f64>,
    n1_interior: Vec<f64>,
    whole: Vec<f64>,
    whole_dlf: Vec<f64>,
    early: Vec<f64>,
    late: Vec<f64>,
}

impl Entries {
    /// Adds a whole-sequence entry of frame `k`.
    fn push_whole(&mut self, k: usize, e: f64) {
        self.whole.push(e);
        if k <= self.splash_frames {
            self.early.push(e)
        } else {
            self.late.push(e)
        }
    }

    fn extend(&mut self, o: Entries) {
        self.n1.extend(o.n1);
        self.n2.extend(o.n2);
        self.n1_walls.extend(o.n1_walls);
        self.n1_interior.extend(o.n1_interior);
        self.whole.extend(o.whole);
        self.whole_dlf.extend(o.whole_dlf);
        self.early.extend(o.early);
        self.late.extend(o.late);
    }

    fn new(scoring: &Scoring) -> Entries {
        Entries {
            splash_frames: scoring.splash_frames(),
            ..Entries::default()
        }
    }

    /// The means in mm (times the scoring's scale), with the rest of the row.
    fn errors(&self, scene: String, left_box_frac: f64, frames: usize, scale: f64) -> EvalErrors {
        let mm = |v: &[f64]| 1e3 * scale * mean(v);
        EvalErrors {
            scene,
            err_n1_mm: mm(&self.n1),
            err_n2_mm: mm(&self.n2),
            err_n1_near_walls_mm: mm(&self.n1_walls),
            err_n1_interior_mm: mm(&self.n1_interior),
            whole_seq_mm: mm(&self.whole),
            whole_seq_dlf_mm: mm(&self.whole_dlf),
            whole_seq_first_2s_mm: mm(&self.early),
            whole_seq_after_2s_mm: mm(&self.late),
            ms_per_frame: 0.0,
            left_box_frac,
            frames,
            n_entries: self.n1.len(),
            exploded: Vec::new(),
        }
    }
}

/// Evaluates the simulators `make` builds, one per scene's walls, on `scenes`,
/// scored as `scoring` says.
pub fn evaluate(
    make: &mut dyn FnMut(&Walls) -> Box<dyn Simulator + '_>,
    scenes: &[GroundTruth],
    scoring: &Scoring,
) -> Result<EvalReport, SimError> {
    let skip = scoring.frame_skip.max(1);
    let mut per_scene = Vec::new();
    let mut all = Entries::new(scoring);
    let (mut steps, mut secs) = (0usize, 0f64);
    let mut left = (0usize, 0usize);
    let mut stats: Option<MicelleStats> = None;
    let mut plausibility = Vec::new();
    for s in scenes {
        let mut sim = make(&s.walls);
        // Every step is timed and checked; a broken state is the caller's to
        // handle, a solver error ends the evaluation.
        let mut timed = |sim: &mut Box<dyn Simulator + '_>, st: &mut State| {
            let t = Instant::now();
            let r = checked_step(sim, st);
            secs += t.elapsed().as_secs_f64();
            steps += 1;
            match r {
                Err(StepFailure::Solver(e)) => Err(e),
                Err(StepFailure::Broken(why)) => Ok(Some(why)),
                Ok(()) => Ok(None),
            }
        };
        let nf = s.pos.len();
        let mut e = Entries::new(scoring);
        let walls = PointGrid::new(&s.walls.pos, WALL_RANGE);
        for f0 in (0..nf.saturating_sub(2)).step_by(skip) {
            sim.restart();
            let mut st = State::new(s.pos[f0].clone(), s.vel[f0].clone());
            timed(&mut sim, &mut st)?;
            e.n1.extend(mean_pair_distance(&st.pos, &s.pos[f0 + 1]));
            let near = walls.count_into(&s.pos[f0], SearchParams::new(WALL_RANGE));
            let (p, t) = (&st.pos, &s.pos[f0 + 1]);
            e.n1_walls
                .extend(mean_pair_distance_where(p, t, |i| near[i] > 0));
            e.n1_interior
                .extend(mean_pair_distance_where(p, t, |i| near[i] == 0));
            timed(&mut sim, &mut st)?;
            e.n2.extend(mean_pair_distance(&st.pos, &s.pos[f0 + 2]));
        }
        // One rollout; keep the state after k steps (aligned) and compare the
        // state after k+1 steps with frame k too (DLF variant), whose last
        // compared frame needs one application more.
        sim.restart();
        let mut st = State::new(s.pos[0].clone(), s.vel[0].clone());
        let mut measure = Plausibility::new(&s.walls);
        let mut rolled = vec![measure.frame(0, &st.pos, &st.vel)];
        let dlf_last = nf > 1 && (nf - 1) % skip == 0;
        let frames = nf.saturating_sub(1) + dlf_last as usize;
        let stepped = step_frames(&mut sim, &mut st, frames, None, |k, st| {
            // st is the prediction for frame k; DLF compares it with frame k-1.
            if k < nf {
                rolled.push(measure.frame(k as i64, &st.pos, &st.vel));
                if k % skip == 0 {
                    e.push_whole(k, mean_nearest_distance(&s.pos[k], &st.pos));
                }
            }
            if (k - 1) > 0 && (k - 1) % skip == 0 {
                e.whole_dlf
                    .push(mean_nearest_distance(&s.pos[k - 1], &st.pos));
            }
            Ok(Flow::Continue)
        })?;
        secs += stepped.solver_s;
        steps += stepped.frames + stepped.failure.is_some() as usize;
        let blew = match stepped.failure {
            Some((_, StepFailure::Solver(e))) => return Err(e),
            // The DLF variant's extra application is compared whatever it made.
            Some((k, StepFailure::Broken(_))) if k == nf => {
                e.whole_dlf
                    .push(mean_nearest_distance(&s.pos[nf - 1], &st.pos));
                None
            }
            Some((k, StepFailure::Broken(_))) => Some(k),
            None => None,
        };
        // The last sound frame's particles outside the walls' box.
        let out = rolled.last().map_or(0, |f| f.outside);
        let n = st.pos.len();
        if let Some(m) = sim
            .report()
            .downcast_ref::<LearnedReport>()
            .and_then(|r| r.micelle_stats.as_ref())
        {
            stats.get_or_insert_with(MicelleStats::default).merge(m);
        }
        let truth: Vec<_> = (0..nf)
            .map(|k| measure.frame(k as i64, &s.pos[k], &s.vel[k]))
            .collect();
        plausibility.push(ScenePlausibility {
            scene: s.scene_id.clone(),
            rollout: PlausibilitySummary::of(&rolled),
            ground_truth: PlausibilitySummary::of(&truth),
        });
        left.0 += out;
        left.1 += n;
        per_scene.push(EvalErrors {
            exploded: blew.map(|k| (s.scene_id.clone(), k)).into_iter().collect(),
            ..e.errors(
                s.scene_id.clone(),
                out as f64 / n.max(1) as f64,
                nf,
                scoring.scale,
            )
        });
        all.extend(e);
    }
    let ms = 1e3 * secs / steps.max(1) as f64;
    for p in &mut per_scene {
        p.ms_per_frame = ms;
    }
    let frames = per_scene.iter().map(|p| p.frames).sum();
    Ok(EvalReport {
        all: EvalErrors {
            ms_per_frame: ms,
            exploded: per_scene.iter().flat_map(|p| p.exploded.clone()).collect(),
            ..all.errors(
                "all".into(),
                left.0 as f64 / left.1.max(1) as f64,
                frames,
                scoring.scale,
            )
        },
        scoring: *scoring,
        per_scene,
        micelle_stats: stats,
        plausibility,
    })
}

/// Ground-truth scenes of a data folder (its `valid/` subfolder if there is one),
/// one sequence per scene.
pub fn load_scenes(data: &Path) -> Result<Vec<GroundTruth>, SimError> {
    Ok(load_ground_truth(
        &split_dir(data, "valid"),
        Grouping::Scene,
    )?)
}

/// How `model`'s errors on `data` are scored: the frame rate and scale the
/// data's info files record (else the model's frame and 1), `scale` if given.
/// A model trained at another frame rate than the records' is refused, naming
/// `model_path`: its steps would not be their frames.
pub fn scoring(
    model: &Model,
    model_path: &Path,
    data: &Path,
    frame_skip: usize,
    scale: Option<f64>,
) -> Result<Scoring, SimError> {
    let dir = split_dir(data, "valid");
    let recipe = crate::generate::data_recipe(&dir)?;
    let model_fps = model.fps();
    let fps = recipe.map_or(model_fps, |r| r.fps);
    if !crate::model::same_frame_rate(fps, model_fps) {
        return Err(SimError::Input(format!(
            "{}: a model of {model_fps:.3} fps frames, but the records of {} are at {fps} fps",
            model_path.display(),
            dir.display()
        )));
    }
    let scale = match scale {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            return Err(SimError::Input(format!(
                "the scale must be positive, not {s}"
            )));
        }
        Some(s) => s,
        None => recipe.map_or(1.0, |r| r.dataset.eval_scale()),
    };
    Ok(Scoring {
        frame_skip,
        scale,
        fps,
    })
}

/// A model file evaluated on a data folder: what `micelle eval --json` prints
/// and `micelle.evaluate` returns.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ModelEval {
    /// The model file.
    pub model: PathBuf,
    /// The data folder.
    pub data: PathBuf,
    /// Scenes evaluated.
    pub scenes: usize,
    /// The errors over every scene (its `scene` is "all").
    #[serde(flatten)]
    pub all: EvalErrors,
    /// Each scene's rollout and ground truth side by side.
    pub plausibility: Vec<ScenePlausibility>,
    /// The scale head against the exact labels (when asked; Micelle nets only).
    pub scales: Option<ScaleReport>,
    /// Every k-th frame starts a window.
    pub frame_skip: usize,
    /// Distances were multiplied by this.
    pub scale: f64,
    /// Frames per second of the records.
    pub fps: f64,
    /// Per scene.
    pub per_scene: Vec<EvalErrors>,
    /// `cconv` or `micelle`.
    pub arch: &'static str,
    /// The micelles of the Micelle net's calls.
    pub micelle_stats: Option<MicelleSummary>,
    /// NN-RK2.
    pub rk2: bool,
    /// NN-RK2 in the paper's printed form.
    pub rk2_paper: bool,
    /// The NN-RK2 form.
    pub rk2_form: Rk2Form,
    /// Velocity-entropy gridding every frame.
    pub exact_gridding: bool,
    /// Projection into the box.
    pub project: bool,
    /// The inference gridding's ε, if set.
    pub epsilon: Option<f32>,
    /// Deepest octree level, if set.
    pub max_depth: Option<u8>,
    /// Most particles per micelle, if set.
    pub max_pts: Option<usize>,
    /// Fewest particles to split, if set.
    pub min_pts: Option<usize>,
    /// Algorithm 1 as printed.
    pub insertion_order: bool,
    /// `f32` or `bf16`.
    pub precision: &'static str,
}

/// The micelles of a Micelle net's calls, averaged.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct MicelleSummary {
    /// Network calls.
    pub network_calls: usize,
    /// Micelles per call.
    pub mean_micelles: f64,
    /// Particles per micelle.
    pub mean_particles_per_micelle: f64,
    /// Micelles per depth summed over calls.
    pub depth_histogram: Vec<usize>,
}

/// Evaluates the model of the file `model_path` (loaded: `model`) with
/// `options` on the scenes of `data`, scored by [`scoring`]; with `scales` also
/// the scale head against the exact labels (a CConv model is refused).
pub fn evaluate_model(
    model: &Model,
    model_path: &Path,
    data: &Path,
    options: &LearnedOptions,
    frame_skip: usize,
    scale: Option<f64>,
    scales: bool,
) -> Result<ModelEval, SimError> {
    if scales && !matches!(model, Model::Micelle(_)) {
        return Err(SimError::Input(format!(
            "{}: the scale report needs a Micelle model (a {} network has no scale head)",
            model_path.display(),
            model.arch()
        )));
    }
    let scenes = load_scenes(data)?;
    let scoring = scoring(model, model_path, data, frame_skip, scale)?;
    let report = evaluate(
        &mut |walls| options.simulator(model, walls),
        &scenes,
        &scoring,
    )?;
    let scales = match (model, scales) {
        (Model::Micelle(net), true) => Some(scale_report(
            &options.micelle_net(net.clone()),
            &scenes,
            frame_skip,
        )),
        _ => None,
    };
    Ok(ModelEval {
        model: model_path.to_owned(),
        data: data.to_owned(),
        scenes: scenes.len(),
        all: report.all,
        plausibility: report.plausibility,
        scales,
        frame_skip,
        scale: scoring.scale,
        fps: scoring.fps,
        per_scene: report.per_scene,
        arch: model.arch(),
        micelle_stats: report.micelle_stats.map(|s| MicelleSummary {
            network_calls: s.calls,
            mean_micelles: s.mean_micelles(),
            mean_particles_per_micelle: s.mean_size(),
            depth_histogram: s.depth_histogram,
        }),
        rk2: options.rk2,
        rk2_paper: options.rk2 && options.rk2_form == Rk2Form::Paper,
        rk2_form: options.rk2_form,
        exact_gridding: options.exact_gridding,
        project: options.project,
        epsilon: options.epsilon,
        max_depth: options.max_depth,
        max_pts: options.max_pts,
        min_pts: options.min_pts,
        insertion_order: options.insertion_order,
        precision: options.precision.name(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulator::SolverReport;

    /// Exact ballistic motion along x at the particles' velocity, except that
    /// particles with x below the field do not move.
    struct Drift(f32);
    impl Simulator for Drift {
        fn label(&self) -> String {
            "drift".into()
        }
        fn step(&mut self, st: &mut State) -> Result<(), SimError> {
            for (p, v) in st.pos.iter_mut().zip(&st.vel) {
                if p[0] >= self.0 {
                    p[0] += 0.02 * v[0];
                }
            }
            Ok(())
        }
        // Drift feels no gravity and no obstacle.
        fn set_gravity(&mut self, _: [f32; 3]) {}
        fn set_obstacle(&mut self, _: Option<&crate::obstacle::Obstacle>) {}
        fn report(&self) -> Box<dyn SolverReport> {
            Box::new(LearnedReport::default())
        }
    }

    /// Ground truth that moves with constant velocity and the exact model: every
    /// error is 0 except the DLF variant, which compares a prediction one frame
    /// ahead.
    #[test]
    fn exact_model_scores_zero_and_dlf_variant_sees_one_frame_of_motion() {
        let n = 50;
        let frames = 21;
        let scene = GroundTruth {
            scene_id: "s".into(),
            pos: (0..frames)
                .map(|k| {
                    (0..n)
                        .map(|i| [i as f32 * 1.0 + 0.02 * k as f32, 0.0, 0.0])
                        .collect()
                })
                .collect(),
            vel: (0..frames).map(|_| vec![[1.0, 0.0, 0.0]; n]).collect(),
            walls: Walls {
                pos: vec![[-10.0, -10.0, -10.0], [100.0, 10.0, 10.0]],
                normals: vec![[0.0, 1.0, 0.0]; 2],
            },
        };
        let r = evaluate(
            &mut |_| Box::new(Drift(f32::NEG_INFINITY)),
            &[scene],
            &Scoring::dlf(),
        )
        .unwrap();
        assert!(r.all.err_n1_mm < 1e-3 && r.all.err_n2_mm < 1e-3 && r.all.whole_seq_mm < 1e-2);
        // One frame ahead: 0.02 m = 20 mm.
        approx::assert_abs_diff_eq!(r.all.whole_seq_dlf_mm, 20.0, epsilon = 1e-2);
        assert_eq!(r.all.n_entries, 4); // f0 = 0, 5, 10, 15
        assert_eq!(r.all.left_box_frac, 0.0);
        assert!(r.all.err_n1_near_walls_mm.is_nan());
        // A 21-frame scene is all splash.
        assert_eq!(r.all.whole_seq_first_2s_mm, r.all.whole_seq_mm);
        assert!(r.all.whole_seq_after_2s_mm.is_nan());
    }

    /// One particle next to a wall particle, the rest far from it: the error of
    /// the one the model gets wrong is the near-walls error, the others' is 0.
    #[test]
    fn the_n1_error_splits_at_the_walls() {
        let (n, frames) = (10, 6);
        let scene = GroundTruth {
            scene_id: "w".into(),
            pos: (0..frames)
                .map(|k| {
                    (0..n)
                        .map(|i| [i as f32 + 0.02 * k as f32, 0.0, 0.0])
                        .collect()
                })
                .collect(),
            vel: vec![vec![[1.0, 0.0, 0.0]; n]; frames],
            walls: Walls {
                pos: vec![[-0.05, 0.0, 0.0], [20.0, 5.0, 5.0]],
                normals: vec![[1.0, 0.0, 0.0]; 2],
            },
        };
        let r = evaluate(&mut |_| Box::new(Drift(0.5)), &[scene], &Scoring::dlf()).unwrap();
        // Particle 0 stays behind by one frame of motion, 20 mm; f0 = 0 only.
        approx::assert_abs_diff_eq!(r.all.err_n1_near_walls_mm, 20.0, epsilon = 1e-3);
        assert!(r.all.err_n1_interior_mm < 1e-3);
        approx::assert_abs_diff_eq!(r.all.err_n1_mm, 2.0, epsilon = 1e-3);
    }

    /// Fluid at rest for 2 s that then drifts: a model that never moves is exact
    /// in the first 2 s and wrong after, and the split says so.
    #[test]
    fn the_whole_sequence_error_splits_at_two_seconds() {
        let dambreak = Scoring {
            frame_skip: 5,
            scale: 1.1,
            fps: 60.0,
        };
        // Frames 105..150 drift 5..50 mm at 50 fps: mean 27.5 mm; at 60 fps
        // frames 125..150 drift 5..30 mm, 17.5 mm, reported x 1.1.
        for (scoring, late_mm) in [(Scoring::dlf(), 27.5), (dambreak, 1.1 * 17.5)] {
            let (n, frames) = (20, 151);
            let at = |k: usize| -> Vec<[f32; 3]> {
                let dx = 0.001 * k.saturating_sub(scoring.splash_frames()) as f32;
                (0..n).map(|i| [i as f32 + dx, 0.5, 0.0]).collect()
            };
            let scene = GroundTruth {
                scene_id: "late".into(),
                pos: (0..frames).map(at).collect(),
                vel: vec![vec![[0.0; 3]; n]; frames],
                walls: Walls {
                    pos: vec![[-10.0, 0.0, -10.0], [100.0, 10.0, 10.0]],
                    normals: vec![[0.0, 1.0, 0.0]; 2],
                },
            };
            let r = evaluate(
                &mut |_| Box::new(Drift(f32::NEG_INFINITY)),
                &[scene],
                &scoring,
            )
            .unwrap();
            assert!(r.all.whole_seq_first_2s_mm < 1e-6);
            approx::assert_abs_diff_eq!(r.all.whole_seq_after_2s_mm, late_mm, epsilon = 1e-2);
            let p = &r.plausibility[0];
            assert_eq!(p.rollout.frames, frames);
            assert_eq!(p.ground_truth.kinetic_energy_max, 0.0);
        }
    }
}
