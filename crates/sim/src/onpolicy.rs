//! On-policy training data (DAgger, Ross et al. 2011;
//! docs/training/compression/README.md §4): the states a *student* model visits
//! when it rolls out the training scenes, each continued for a few frames by a
//! *teacher* (the published CConv by default, or the ground truth's own
//! solver, [`Teacher::Pbf`]) as the targets.
//!
//! Ground-truth windows only ever show the fluid where the fluid really is; a
//! model that has drifted a few millimetres into a wall has never seen that
//! state, so nothing taught it to push back. Training on the student's own
//! states labelled by a solver that does push back is the remedy the issue
//! names. Each start becomes one record `OUT/train/<scene>-op<frame>_00.msgpack.zst`
//! with the student's state as frame 0 and the teacher's frames after it, so that
//! `micelle train --data GT --extra-data OUT` draws its windows beside the ground
//! truth's.
//!
//! A scene is finished when `<scene>.onpolicy.json` lists its starts; re-running
//! skips finished scenes. `OUT/onpolicy.json` holds the settings, and a folder
//! made with other settings is refused rather than mixed.

use crate::SimError;
use crate::model::{LearnedOptions, Model, same_frame_rate};
use crate::pbf::{PbfRun, PbfSim};
use crate::plausibility::Plausibility;
use crate::rollout::Progress;
use crate::rollout::{Flow, step_frames};
use crate::simulator::{Simulator, State, StepFailure};
use micelle_core::{GroundTruth, Walls};
use micelle_io::record::{Frame, write_atomic, write_record};
use micelle_io::rollout::{load_scene, scene_names, split_dir};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// zstd level of the on-policy records (written once, read once per run).
const ZSTD_LEVEL: i32 = 3;

/// What an on-policy data set is made from; kept as `OUT/onpolicy.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OnPolicySpec {
    /// Ground-truth data folder whose training scenes the student rolls out.
    pub data: PathBuf,
    /// The student's model file.
    pub student: PathBuf,
    /// How the student rolls out (NN-RK2, gridding, ...; as it will be used).
    pub student_options: LearnedOptions,
    /// The teacher's model file, or `pbf` for [`Teacher::Pbf`].
    pub teacher: PathBuf,
    /// Frames the student rolls out from each scene's frame 0.
    pub frames: usize,
    /// Frames between two starts (the first start is frame `every`).
    pub every: usize,
    /// Teacher frames after each start (≥ 2: one window per frame after the second).
    pub label_frames: usize,
    /// The student's rollout of a scene stops once more than this fraction of its
    /// particles is outside the walls' box: later states teach falling outside.
    pub max_outside: f64,
}

/// What labels the student's states.
pub enum Teacher {
    /// A learned model, one frame per step, unprojected (boxed: a network is
    /// many times PBF's settings).
    Model(Box<Model>),
    /// The DamBreak data's own solver, from each state in the planes of its
    /// walls' box: the ground truth's answer to the student's state, which
    /// also puts back a particle that went through a wall.
    Pbf(PbfRun),
}

impl Teacher {
    /// Frames per second of its labels.
    pub fn fps(&self) -> f64 {
        match self {
            Teacher::Model(m) => m.fps(),
            Teacher::Pbf(run) => run.fps,
        }
    }

    /// Its simulator from `state` in `walls`.
    fn simulator<'a>(
        &'a self,
        walls: &Walls,
        state: &State,
    ) -> Result<Box<dyn Simulator + 'a>, SimError> {
        Ok(match self {
            Teacher::Model(m) => LearnedOptions::default().simulator(m, walls),
            Teacher::Pbf(run) => Box::new(PbfSim::from_state(walls, state, *run)?),
        })
    }
}

/// What one scene gave.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OnPolicyScene {
    /// Scene name.
    pub scene: String,
    /// The frame the student's rollout stopped at, and why, if before `frames`.
    pub stopped: Option<(usize, String)>,
    /// Every start state, in order.
    pub starts: Vec<OnPolicyStart>,
}

/// One start state of the student's rollout.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OnPolicyStart {
    /// Its frame in the student's rollout.
    pub frame: usize,
    /// Fraction of its particles outside the walls' box.
    pub outside: f64,
    /// The 99th percentile of its compression away from the walls (%,
    /// docs/method.md §8.2): 0 for incompressible ground truth.
    pub compression_p99_pct: f64,
    /// Its record (a name in `OUT/train`), or why the teacher could not
    /// continue it (it blew up from the student's state).
    pub record: Result<String, String>,
}

impl OnPolicyScene {
    /// The record files written.
    pub fn files(&self) -> impl Iterator<Item = &String> {
        self.starts.iter().filter_map(|s| s.record.as_ref().ok())
    }
}

/// What [`generate_onpolicy`] did.
#[derive(Clone, Debug, Serialize)]
pub struct OnPolicySummary {
    /// Output folder.
    pub out: PathBuf,
    /// Scenes in the data set.
    pub scenes: usize,
    /// Made by this run.
    pub made: usize,
    /// Already finished.
    pub skipped: usize,
    /// Record files (starts) over all scenes.
    pub starts: usize,
    /// Training windows they hold.
    pub windows: usize,
    /// Starts the teacher could not continue.
    pub teacher_failed: usize,
    /// The frame each scene's student rollout stopped at (None: it ran all
    /// `frames`), in scene order.
    pub stopped: Vec<Option<usize>>,
    /// By start frame: the median over the scenes of the start states' 99th
    /// percentile compression (%), and how many scenes reached that frame.
    pub compression_by_frame: Vec<FrameCompression>,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The compression of the student's states at one start frame, over the scenes.
#[derive(Clone, Debug, Serialize)]
pub struct FrameCompression {
    /// Start frame.
    pub frame: usize,
    /// Median over the scenes of the 99th-percentile compression (%).
    pub median_p99_pct: f64,
    /// Scenes whose rollout reached the frame.
    pub scenes: usize,
}

/// [`FrameCompression`] rows of the starts of `scenes`, in frame order.
fn compression_by_frame(scenes: &[OnPolicyScene]) -> Vec<FrameCompression> {
    let mut by: std::collections::BTreeMap<usize, Vec<f64>> = Default::default();
    for s in scenes.iter().flat_map(|s| &s.starts) {
        by.entry(s.frame).or_default().push(s.compression_p99_pct);
    }
    by.into_iter()
        .map(|(frame, mut v)| {
            v.sort_by(f64::total_cmp);
            FrameCompression {
                frame,
                median_p99_pct: v[v.len() / 2],
                scenes: v.len(),
            }
        })
        .collect()
}

impl OnPolicySpec {
    fn check(&self) -> Result<(), SimError> {
        if self.frames == 0 || self.every == 0 || self.label_frames < 2 {
            return Err(SimError::Input(
                "--frames and --every must be positive and --label-frames at least 2".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.max_outside) {
            return Err(SimError::Input(format!(
                "--max-outside {} is not a fraction in [0, 1]",
                self.max_outside
            )));
        }
        Ok(())
    }
}

/// Rolls `student` out on every training scene of `spec.data` and writes each
/// start state with `teacher`'s continuation under `out/train` (resumable).
pub fn generate_onpolicy(
    spec: &OnPolicySpec,
    student: &Model,
    teacher: &Teacher,
    out: &Path,
    progress: &dyn Progress,
) -> Result<OnPolicySummary, SimError> {
    spec.check()?;
    if !same_frame_rate(student.fps(), teacher.fps()) {
        return Err(SimError::Input(format!(
            "{}: a teacher of {:.3} fps frames for {}'s {:.3}: its labels would not be the student's frames",
            spec.teacher.display(),
            teacher.fps(),
            spec.student.display(),
            student.fps()
        )));
    }
    let dir = out.join("train");
    let spec_path = out.join("onpolicy.json");
    if spec_path.is_file() {
        let text =
            std::fs::read_to_string(&spec_path).map_err(|e| SimError::file(&spec_path, e))?;
        let old: OnPolicySpec = serde_json::from_str(&text)
            .map_err(|e| SimError::Input(format!("{}: {e}", spec_path.display())))?;
        if &old != spec {
            return Err(SimError::Input(format!(
                "{}: made with other settings; use another --out or remove it",
                spec_path.display()
            )));
        }
    } else if out.is_dir()
        && std::fs::read_dir(out)
            .map_err(|e| SimError::file(out, e))?
            .next()
            .is_some()
    {
        return Err(SimError::Input(format!(
            "{}: not empty and not an on-policy data set; use another --out",
            out.display()
        )));
    }
    let gt_dir = split_dir(&spec.data, "train");
    let files = micelle_io::record::record_files(&gt_dir)?;
    let names = scene_names(&files);
    if names.is_empty() {
        return Err(SimError::Input(format!(
            "{}: no record files",
            gt_dir.display()
        )));
    }
    std::fs::create_dir_all(&dir).map_err(|e| SimError::file(&dir, e))?;
    let text = serde_json::to_string_pretty(spec).expect("a spec serialises") + "\n";
    write_atomic(&spec_path, text.as_bytes())?;
    progress.length((names.len() * spec.frames) as u64);
    let t0 = Instant::now();
    let (mut made, mut skipped) = (0, 0);
    let mut scenes = Vec::new();
    for name in &names {
        let done = dir.join(format!("{name}.onpolicy.json"));
        let scene = match read_done(&done, &dir)? {
            Some(s) => {
                skipped += 1;
                progress.advance(spec.frames as u64);
                s
            }
            None => {
                progress.message(name);
                let gt = load_scene(&gt_dir, name)?;
                let s = onpolicy_scene(spec, &gt, student, teacher, &dir, progress)?;
                let text = serde_json::to_string_pretty(&s).expect("a scene serialises") + "\n";
                write_atomic(&done, text.as_bytes())?;
                made += 1;
                s
            }
        };
        scenes.push(scene);
    }
    let starts: usize = scenes.iter().map(|s| s.files().count()).sum();
    let all: usize = scenes.iter().map(|s| s.starts.len()).sum();
    Ok(OnPolicySummary {
        out: out.to_owned(),
        scenes: names.len(),
        made,
        skipped,
        starts,
        windows: starts * (spec.label_frames - 1),
        teacher_failed: all - starts,
        stopped: scenes
            .iter()
            .map(|s| s.stopped.as_ref().map(|x| x.0))
            .collect(),
        compression_by_frame: compression_by_frame(&scenes),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// A finished scene's record, if its marker and every file it lists exist.
fn read_done(done: &Path, dir: &Path) -> Result<Option<OnPolicyScene>, SimError> {
    if !done.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(done).map_err(|e| SimError::file(done, e))?;
    let s: OnPolicyScene = serde_json::from_str(&text)
        .map_err(|e| SimError::Input(format!("{}: {e}", done.display())))?;
    let complete = s.files().all(|f| dir.join(f).is_file());
    Ok(complete.then_some(s))
}

/// One scene: the student's rollout from the ground truth's frame 0 and the
/// teacher's (unprojected) labels of every `every`-th state.
fn onpolicy_scene(
    spec: &OnPolicySpec,
    gt: &GroundTruth,
    student: &Model,
    teacher: &Teacher,
    dir: &Path,
    progress: &dyn Progress,
) -> Result<OnPolicyScene, SimError> {
    let (name, walls) = (&gt.scene_id, &gt.walls);
    let mut sim = spec.student_options.simulator(student, walls);
    let mut measure = Plausibility::new(walls);
    let mut st = State::new(gt.pos[0].clone(), gt.vel[0].clone());
    let mut scene = OnPolicyScene {
        scene: name.clone(),
        stopped: None,
        starts: Vec::new(),
    };
    let stepped = step_frames(&mut sim, &mut st, spec.frames, None, |k, st| {
        progress.advance(1);
        // Only the count every frame; the whole measure at the starts.
        let outside = measure.outside(&st.pos) as f64 / st.len().max(1) as f64;
        if outside > spec.max_outside {
            scene.stopped = Some((
                k,
                format!("{:.1} % of the particles outside the box", 100.0 * outside),
            ));
            return Ok(Flow::Stop);
        }
        if k % spec.every != 0 {
            return Ok(Flow::Continue);
        }
        let id = format!("{name}-op{k:04}");
        let file = format!("{id}_00.msgpack.zst");
        let m = measure.frame(k as i64, &st.pos, &st.vel);
        let mut label = teacher.simulator(walls, st)?;
        let record = match teacher_frames(&mut *label, st, walls, &id, spec.label_frames)? {
            Ok(frames) => {
                write_record(&dir.join(&file), &frames, ZSTD_LEVEL)?;
                Ok(file)
            }
            Err(why) => {
                progress.warn(&format!("{id}: {why}; start skipped"));
                Err(why)
            }
        };
        scene.starts.push(OnPolicyStart {
            frame: k,
            outside,
            compression_p99_pct: m.compression_p99_pct,
            record,
        });
        Ok(Flow::Continue)
    })?;
    match stepped.failure {
        Some((_, StepFailure::Solver(e))) => return Err(e),
        Some((k, StepFailure::Broken(why))) => {
            progress.advance(1);
            scene.stopped = Some((k, why));
        }
        None => {}
    }
    Ok(scene)
}

/// `start` and `n` frames of `teacher` after it, as a record whose first frame
/// carries the walls; or why the teacher blew up from it.
fn teacher_frames(
    teacher: &mut dyn Simulator,
    start: &State,
    walls: &Walls,
    scene_id: &str,
    n: usize,
) -> Result<Result<Vec<Frame>, String>, SimError> {
    teacher.restart();
    let frame = |k: usize, s: &State| Frame {
        boundary: (k == 0).then(|| walls.clone()),
        frame_id: k as i64,
        scene_id: scene_id.to_owned(),
        pos: s.pos.clone(),
        vel: s.vel.clone(),
        ..Frame::default()
    };
    let mut st = start.clone();
    let mut frames = vec![frame(0, &st)];
    let stepped = step_frames(teacher, &mut st, n, None, |k, st| {
        frames.push(frame(k, st));
        Ok(Flow::Continue)
    })?;
    match stepped.failure {
        Some((_, StepFailure::Solver(e))) => return Err(e),
        Some((k, StepFailure::Broken(why))) => {
            return Ok(Err(format!("the teacher's frame {k}: {why}")));
        }
        None => {}
    }
    Ok(Ok(frames))
}

#[cfg(test)]
mod tests {
    use super::*;
    use micelle_learn::cconv_net::CConvNet;

    fn spec(data: PathBuf) -> OnPolicySpec {
        OnPolicySpec {
            data,
            student: "s".into(),
            student_options: LearnedOptions::default(),
            teacher: "t".into(),
            frames: 6,
            every: 3,
            label_frames: 2,
            max_outside: 0.5,
        }
    }

    /// A scene of fluid at rest in a box: two starts (frames 3 and 6), each the
    /// student's state and two teacher frames; a second run skips the scene; a
    /// run with other settings in the same folder is refused.
    #[test]
    fn writes_one_record_per_start_resumes_and_refuses_other_settings() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        std::fs::create_dir_all(&data).unwrap();
        // The built-in scene's box and a corner of its fluid.
        let start = crate::Start::default_box().unwrap();
        let walls = start.walls.clone();
        let pos: Vec<[f32; 3]> = start.state.pos[..300].to_vec();
        let frame = Frame {
            boundary: Some(walls.clone()),
            frame_id: 0,
            scene_id: "sim_0001".into(),
            pos: pos.clone(),
            vel: vec![[0.0; 3]; pos.len()],
            ..Frame::default()
        };
        write_record(
            &data.join("sim_0001_00.msgpack.zst"),
            &[
                frame.clone(),
                Frame {
                    frame_id: 1,
                    boundary: None,
                    ..frame
                },
            ],
            1,
        )
        .unwrap();
        let student = Model::Cconv(CConvNet::init(1));
        let teacher = Teacher::Model(Box::new(Model::Cconv(CConvNet::init(2))));
        let out = tmp.path().join("op");
        let s = spec(data.clone());
        let r = generate_onpolicy(&s, &student, &teacher, &out, &crate::rollout::Quiet).unwrap();
        let marker = std::fs::read_to_string(out.join("train/sim_0001.onpolicy.json")).unwrap();
        assert_eq!((r.made, r.starts, r.windows), (1, 2, 2), "{marker}");
        assert_eq!(
            r.compression_by_frame
                .iter()
                .map(|c| (c.frame, c.scenes))
                .collect::<Vec<_>>(),
            [(3, 1), (6, 1)]
        );
        let gt = load_scene(&out.join("train"), "sim_0001-op0003").unwrap();
        assert_eq!(gt.pos.len(), 3);
        assert_eq!(gt.walls, walls);
        let again =
            generate_onpolicy(&s, &student, &teacher, &out, &crate::rollout::Quiet).unwrap();
        assert_eq!((again.made, again.skipped), (0, 1));
        let other = OnPolicySpec { every: 2, ..s };
        let e = generate_onpolicy(&other, &student, &teacher, &out, &crate::rollout::Quiet)
            .unwrap_err();
        assert!(e.to_string().contains("other settings"), "{e}");
    }
}
