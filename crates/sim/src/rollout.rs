//! The rollout loop: a [`Simulator`] from a [`Start`] for a number of frames,
//! each frame handed to a [`FrameSink`] as it comes, and a typed
//! [`RolloutSummary`] at the end. `simulate`, `demo` and `generate` roll out
//! through [`rollout`]; evaluation and on-policy data, which look at each frame
//! themselves, through its core [`step_frames`]. Either way every frame is one
//! [`checked_step`] (the one blow-up check).

use crate::plausibility::{Plausibility, PlausibilityReport};
use crate::simulator::{SolverReport, State, StepFailure, checked_step};
use crate::start::Start;
use crate::{SimError, Simulator};
use micelle_io::export::series;
use micelle_io::record::DLF_ZSTD_LEVEL;
use micelle_io::rollout::FRAMES_PER_FILE;
use micelle_io::{ExportFormat, RecordWriter, Walls};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Where a long job reports how far it is (a progress bar in the binary).
/// `Sync`: DFSPH's simulator holds one, and simulators are `Send`.
pub trait Progress: Sync {
    /// The job has `n` units of work in all.
    fn length(&self, _n: u64) {}
    /// `n` more units of work are done.
    fn advance(&self, _n: u64) {}
    /// What is being worked on now.
    fn message(&self, _msg: &str) {}
    /// Something the user should see, without stopping the job.
    fn warn(&self, msg: &str) {
        eprintln!("warning: {msg}");
    }
}

/// Reports nowhere but warnings on stderr.
pub struct Quiet;

impl Progress for Quiet {}

/// Where a rollout's frames go.
pub trait FrameSink {
    /// Takes frame `k`.
    fn write(&mut self, k: usize, state: &State) -> Result<(), SimError>;
    /// Ends the rollout; returns every file written.
    fn finish(&mut self) -> Result<Vec<PathBuf>, SimError>;
}

/// Frames go nowhere (a timed rollout).
pub struct Discard;

impl FrameSink for Discard {
    fn write(&mut self, _: usize, _: &State) -> Result<(), SimError> {
        Ok(())
    }
    fn finish(&mut self) -> Result<Vec<PathBuf>, SimError> {
        Ok(Vec::new())
    }
}

/// Frames passed on to another sink, every `every`-th (frame 0 first) also
/// kept in memory, e.g. to draw them.
pub struct Keep<'a> {
    inner: &'a mut dyn FrameSink,
    every: usize,
    /// The kept frames (with the walls the sink was made with).
    pub kept: micelle_io::Rollout,
}

impl<'a> Keep<'a> {
    /// Keeps every `every`-th frame of what goes to `inner`.
    pub fn new(inner: &'a mut dyn FrameSink, every: usize, walls: &Walls) -> Keep<'a> {
        Keep {
            inner,
            every: every.max(1),
            kept: micelle_io::Rollout {
                boundary: Some(walls.clone()),
                ..Default::default()
            },
        }
    }
}

impl FrameSink for Keep<'_> {
    fn write(&mut self, k: usize, state: &State) -> Result<(), SimError> {
        if k.is_multiple_of(self.every) {
            self.kept.frame_ids.push(k as i64);
            self.kept.pos.push(state.pos.clone());
            self.kept.vel.push(state.vel.clone());
        }
        self.inner.write(k, state)
    }

    fn finish(&mut self) -> Result<Vec<PathBuf>, SimError> {
        self.inner.finish()
    }
}

/// Frames written into a folder: DLF records (file by file, as each fills) and
/// one export file per frame for each of `exports`, with ParaView's
/// `frame.<ext>.series` of them at the end.
pub struct FileSink {
    records: Option<RecordWriter>,
    exports: Vec<ExportFormat>,
    out: PathBuf,
    frame_rate: f64,
    exported: Vec<usize>,
}

impl FileSink {
    /// A sink writing into `out`: records of `scene_id` with `walls` if
    /// `records`, and per-frame `exports` (their series timed at `frame_rate`
    /// frames per second).
    pub fn new(
        out: &Path,
        scene_id: &str,
        walls: &Walls,
        records: bool,
        exports: &[ExportFormat],
        frame_rate: f64,
    ) -> FileSink {
        FileSink {
            records: records.then(|| {
                RecordWriter::new(
                    out,
                    scene_id,
                    walls.clone(),
                    FRAMES_PER_FILE,
                    DLF_ZSTD_LEVEL,
                )
            }),
            exports: exports.to_vec(),
            out: out.to_owned(),
            frame_rate,
            exported: Vec::new(),
        }
    }
}

impl FrameSink for FileSink {
    fn write(&mut self, k: usize, state: &State) -> Result<(), SimError> {
        if let Some(w) = self.records.as_mut() {
            w.push(k as i64, &state.pos, &state.vel)?;
        }
        for f in &self.exports {
            let p = f.frame_path(&self.out, k);
            f.write(&p, &state.pos, &state.vel)
                .map_err(|e| SimError::file(&p, e))?;
        }
        if !self.exports.is_empty() {
            self.exported.push(k);
        }
        Ok(())
    }

    fn finish(&mut self) -> Result<Vec<PathBuf>, SimError> {
        let mut files = match self.records.take() {
            Some(w) => w.finish()?,
            None => Vec::new(),
        };
        for f in &self.exports {
            let listed: Vec<(PathBuf, f64)> = (self.exported.iter())
                .map(|&k| (f.frame_path(&self.out, k), k as f64 / self.frame_rate))
                .collect();
            let path = series::series_path(&self.out, "frame", f.extension());
            series::write(&path, &listed)?;
            files.push(path);
        }
        Ok(files)
    }
}

/// What a rollout did.
#[derive(Clone, Debug, Serialize)]
pub struct RolloutSummary {
    /// The simulator's label.
    pub solver: String,
    /// Scene name.
    pub scene_id: String,
    /// Fluid particles at the end.
    pub fluid_particles: usize,
    /// Frames simulated after frame 0.
    pub frames: usize,
    /// Wall-clock seconds of the whole loop.
    pub run_s: f64,
    /// Of `run_s`: the simulator's steps.
    pub solver_s: f64,
    /// Of `run_s`: writing frames (records at zstd level 22 can cost more than
    /// a learned step).
    pub output_s: f64,
    /// Of `run_s`: measuring each frame's plausibility.
    pub plausibility_s: f64,
    /// Solver seconds per frame.
    pub seconds_per_frame: f64,
    /// Solver milliseconds per frame.
    pub ms_per_frame: f64,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Why the rollout stopped early ("frame k: ..."); the frames before it are
    /// written.
    pub error: Option<String>,
    /// Kinetic energy, height, compression and escapes of every frame written
    /// (docs/method.md §8.2).
    pub plausibility: PlausibilityReport,
    /// The solver's own report.
    #[serde(flatten)]
    pub report: Box<dyn SolverReport>,
}

/// What a frame's visitor of [`step_frames`] decides.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flow {
    /// Make the next frame.
    Continue,
    /// End the rollout with this frame.
    Stop,
}

/// How [`step_frames`] ended.
#[derive(Debug)]
pub struct Stepped {
    /// Frames made and visited after the start.
    pub frames: usize,
    /// Seconds in the simulator's steps (the failed one included).
    pub solver_s: f64,
    /// The frame that could not be had, and why; the state holds what the
    /// failed step left.
    pub failure: Option<(usize, StepFailure)>,
}

/// The core of every rollout: frames 1..=`frames` of `sim` from `state`, with
/// `start`'s emissions where given, each made by one [`checked_step`] and then
/// handed to `visit(k, state)`, until a step fails, `visit` says
/// [`Flow::Stop`], or the frames are made. Errors of `visit` are returned.
pub fn step_frames<S: Simulator + ?Sized>(
    sim: &mut S,
    state: &mut State,
    frames: usize,
    start: Option<&Start>,
    mut visit: impl FnMut(usize, &State) -> Result<Flow, SimError>,
) -> Result<Stepped, SimError> {
    let mut done = Stepped {
        frames: 0,
        solver_s: 0.0,
        failure: None,
    };
    for k in 1..=frames {
        if let Some(e) = start.and_then(|s| s.emitted_at(k)) {
            sim.emit(state, &e.pos, &e.vel);
        }
        let t = Instant::now();
        let stepped = checked_step(sim, state);
        done.solver_s += t.elapsed().as_secs_f64();
        if let Err(f) = stepped {
            done.failure = Some((k, f));
            break;
        }
        let flow = visit(k, state)?;
        done.frames = k;
        if flow == Flow::Stop {
            break;
        }
    }
    Ok(done)
}

/// Rolls `sim` out from `start` for `frames` frames after frame 0, writing every
/// frame to `sink` as it comes. A solver failure or a broken state ends the
/// rollout early with [`RolloutSummary::error`] set (not an `Err`); errors of the
/// sink are returned.
pub fn rollout<S: Simulator + ?Sized>(
    sim: &mut S,
    start: &Start,
    frames: usize,
    sink: &mut dyn FrameSink,
    progress: &dyn Progress,
) -> Result<RolloutSummary, SimError> {
    let mut state = start.state.clone();
    sink.write(0, &state)?;
    let t0 = Instant::now();
    let mut measure = Plausibility::new(&start.walls);
    let mut measured = vec![measure.frame(0, &state.pos, &state.vel)];
    let mut plausibility_s = t0.elapsed().as_secs_f64();
    let stepped = step_frames(sim, &mut state, frames, Some(start), |k, state| {
        let t = Instant::now();
        measured.push(measure.frame(k as i64, &state.pos, &state.vel));
        plausibility_s += t.elapsed().as_secs_f64();
        sink.write(k, state)?;
        progress.advance(1);
        Ok(Flow::Continue)
    })?;
    let (done, step_s) = (stepped.frames, stepped.solver_s);
    let files = sink.finish()?;
    let run_s = t0.elapsed().as_secs_f64();
    Ok(RolloutSummary {
        solver: sim.label(),
        scene_id: start.scene_id.clone(),
        fluid_particles: state.len(),
        frames: done,
        run_s,
        solver_s: step_s,
        output_s: (run_s - step_s - plausibility_s).max(0.0),
        plausibility_s,
        seconds_per_frame: step_s / done.max(1) as f64,
        ms_per_frame: 1e3 * step_s / done.max(1) as f64,
        files,
        error: stepped.failure.map(|(k, e)| format!("frame {k}: {e}")),
        plausibility: PlausibilityReport::new(measured),
        report: sim.report(),
    })
}

impl RolloutSummary {
    /// Ends a rollout written into `out`: the files are named where they will
    /// be, the summary is written beside them, and the folder is put in place.
    /// Returns the summary and its final path.
    pub fn finish(
        mut self,
        out: crate::output::OutputDir,
    ) -> Result<(RolloutSummary, PathBuf), SimError> {
        self.files = self.files.iter().map(|f| out.final_path(f)).collect();
        let info = out.final_path(&self.write(out.path())?);
        out.finish()?;
        Ok((self, info))
    }

    /// Writes the summary beside the frames as `<out>/<scene>.simulate.json`;
    /// returns its path.
    pub fn write(&self, out: &Path) -> Result<PathBuf, SimError> {
        let info = out.join(format!("{}.simulate.json", self.scene_id));
        let text = serde_json::to_string_pretty(self).expect("a summary serialises") + "\n";
        micelle_io::record::write_atomic(&info, text.as_bytes())?;
        Ok(info)
    }
}
