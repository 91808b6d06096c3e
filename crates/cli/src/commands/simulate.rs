//! `micelle simulate`: roll out a scene (a scene file or frame 0 of a record) with a
//! solver and write every frame as records and/or per-frame exports.

use super::eval::LoadedModel;
use super::{OutFormat, create_dir, parse_formats, print_json};
use crate::progress;
use anyhow::{Context, Result, bail};
use micelle_core::mesh::{self, TriMesh};
use micelle_core::scene::{Scene, SceneOptions};
use micelle_dfsph::{DfsphParams, DfsphSolver, StepStats};
use micelle_io::record::DLF_ZSTD_LEVEL;
use micelle_io::rollout::FRAMES_PER_FILE;
use micelle_io::{Boundary, ExportFormat, RecordWriter};
use micelle_learn::eval::{Simulator, blowup};
use micelle_learn::projection::{inner_bounds, project_into};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SolverKind {
    /// Divergence-free SPH ground truth
    Dfsph,
    /// The CConv network (Ummenhofer et al. 2020), one step per frame
    Cconv,
    /// The Micelle net (with --rk2: two frames per network call)
    Micelle,
}

#[derive(clap::Args)]
pub struct Args {
    /// Solver
    #[arg(long, value_enum, default_value = "dfsph")]
    solver: SolverKind,
    /// A DeepLagrangianFluids scene file (walls, fluids, emitters)
    #[arg(long, conflicts_with = "init", required_unless_present = "init")]
    scene: Option<PathBuf>,
    /// Start from frame 0 of this record file (its pos, vel and box)
    #[arg(long)]
    init: Option<PathBuf>,
    /// Model of a learned solver (.safetensors; default models/cconv-dlf.safetensors
    /// for cconv, models/micelle-6k.safetensors for micelle)
    #[arg(long)]
    model: Option<PathBuf>,
    #[command(flatten)]
    micelle: super::eval::RolloutOptions,
    /// Container mesh of an --init record (file or built-in name)
    #[arg(long, default_value = "Box.obj")]
    container: String,
    /// Frames to simulate after frame 0
    #[arg(long, default_value_t = 100)]
    frames: usize,
    /// Output folder
    #[arg(long)]
    out: PathBuf,
    /// Comma-separated output formats: records, ply, vtk, bgeo
    #[arg(long, default_value = "records")]
    format: String,
    /// Frames per second of the output (the network's dt is 1/fps)
    #[arg(long, default_value_t = 50.0)]
    fps: f64,
    /// DFSPH time step (s); with --cfl the largest step
    #[arg(long, default_value_t = 0.001)]
    dt: f32,
    /// Adaptive (CFL) time stepping instead of the fixed step
    #[arg(long)]
    cfl: bool,
    /// DFSPH viscosity coefficient (Bender & Koschier 2017)
    #[arg(long, default_value_t = 0.01)]
    viscosity: f32,
    /// Fluid particle volume as a fraction of (2r)^3 (SPlisHSPlasH 2.19: 1)
    #[arg(long, default_value_t = 1.0)]
    volume_factor: f32,
    /// Start each density solve without the previous step's pressures
    #[arg(long)]
    no_warm_start: bool,
    /// Start each divergence solve without the previous step's pressures
    #[arg(long)]
    no_warm_start_v: bool,
    /// Skip DFSPH's divergence-free solve (SPlisHSPlasH's `enableDivergenceSolver` false)
    #[arg(long)]
    no_divergence_solver: bool,
    /// Stop with an error when a pressure solve does not converge (default: report and go on)
    #[arg(long)]
    strict: bool,
    /// Seed of the solver's wall sampling
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Scene name in record files (default: from the input)
    #[arg(long)]
    scene_id: Option<String>,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// Where a simulation starts: walls, network wall particles, initial fluid and
/// later emissions.
pub struct Start {
    /// Scene name.
    pub scene_id: String,
    /// Container mesh (all walls).
    pub walls: TriMesh,
    /// The network's wall particles (DLF sampling), written into records.
    pub boundary: Boundary,
    /// Frame-0 fluid.
    pub pos: Vec<[f32; 3]>,
    /// Frame-0 velocities.
    pub vel: Vec<[f32; 3]>,
    /// Scene file with emitters, if any (particles added at later frames).
    pub scene: Option<Scene>,
}

impl Start {
    /// Frame 0 of a loaded scene: its walls as one mesh, their DLF wall particles,
    /// the fluid emitted at step 0, and the scene kept for later emissions.
    pub fn from_scene(scene_id: String, s: Scene) -> Start {
        let (pos, vel) = s.emitted_at(0);
        let b = s.boundary();
        Start {
            scene_id,
            walls: merge_walls(&s),
            boundary: Boundary {
                pos: b.pos,
                normals: b.normals,
            },
            pos,
            vel,
            scene: Some(s),
        }
    }
}

fn merge_walls(scene: &Scene) -> TriMesh {
    let mut m = TriMesh::default();
    for w in &scene.walls {
        let base = m.vertices.len() as u32;
        m.vertices.extend_from_slice(&w.mesh.vertices);
        m.triangles
            .extend(w.mesh.triangles.iter().map(|t| t.map(|i| i + base)));
    }
    m
}

/// Reads the start state from a scene file or a record.
pub fn load_start(
    scene: Option<&Path>,
    init: Option<&Path>,
    container: &str,
    scene_id: Option<&str>,
) -> Result<Start> {
    if let Some(path) = scene {
        let s = Scene::load(path, SceneOptions::default())?;
        if s.walls.is_empty() {
            bail!(
                "{}: scene has no walls to contain the fluid",
                path.display()
            );
        }
        let name = scene_id.map(str::to_owned).unwrap_or_else(|| {
            path.file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("scene")
                .to_owned()
        });
        return Ok(Start::from_scene(name, s));
    }
    let path = init.context("give --scene or --init")?;
    let frames = micelle_io::read_record(path)?;
    let f0 = frames.into_iter().next().context("record has no frames")?;
    if f0.frame_id != 0 {
        eprintln!(
            "note: {} starts at frame {}; simulating from there",
            path.display(),
            f0.frame_id
        );
    }
    let boundary = f0.boundary.with_context(|| {
        format!(
            "{}: first frame has no 'box' (wall particles)",
            path.display()
        )
    })?;
    let walls = match mesh::builtin(container) {
        Some(m) => m,
        None => TriMesh::read_obj(Path::new(container))?,
    };
    Ok(Start {
        scene_id: scene_id.map(str::to_owned).unwrap_or(f0.scene_id),
        walls,
        boundary,
        pos: f0.pos,
        vel: f0.vel,
        scene: None,
    })
}

/// Where a rollout's frames go: DLF records (written file by file) and/or one
/// export file per frame.
pub struct FrameSink {
    records: Option<RecordWriter>,
    frames: Vec<ExportFormat>,
    out: PathBuf,
}

impl FrameSink {
    /// A sink writing `formats` into `out`, records with the start's wall particles.
    pub fn new(start: &Start, out: &Path, formats: &[OutFormat]) -> FrameSink {
        FrameSink {
            records: formats.contains(&OutFormat::Records).then(|| {
                RecordWriter::new(
                    out,
                    &start.scene_id,
                    start.boundary.clone(),
                    FRAMES_PER_FILE,
                    DLF_ZSTD_LEVEL,
                )
            }),
            frames: formats
                .iter()
                .filter_map(|f| {
                    if let OutFormat::Frame(e) = f {
                        Some(*e)
                    } else {
                        None
                    }
                })
                .collect(),
            out: out.to_owned(),
        }
    }

    /// Writes frame `k`.
    pub fn write(&mut self, k: usize, x: &[[f32; 3]], v: &[[f32; 3]]) -> Result<()> {
        if let Some(w) = self.records.as_mut() {
            w.push(k as i64, x, v).map_err(anyhow::Error::msg)?;
        }
        for f in &self.frames {
            let p = f.frame_path(&self.out, k);
            f.write(&p, x, v).with_context(|| p.display().to_string())?;
        }
        Ok(())
    }

    /// Writes the last record file; returns every record file written.
    pub fn finish(self) -> Result<Vec<PathBuf>> {
        match self.records {
            Some(w) => w.finish().map_err(anyhow::Error::msg),
            None => Ok(Vec::new()),
        }
    }
}

/// Solver settings of a DFSPH rollout.
#[derive(Clone, Copy, Debug)]
pub struct DfsphRun {
    /// Solver parameters.
    pub params: DfsphParams,
    /// Frames after frame 0.
    pub frames: usize,
    /// Output frame rate (1/s).
    pub fps: f64,
    /// Wall sampling seed.
    pub seed: u64,
}

/// Rolls out `start` with DFSPH, writing frames 0..=frames to `out` as they come.
/// Returns the run's summary (with `"error"` set, and the frames written so far
/// kept on disk, if the solver failed).
pub fn run_dfsph(
    start: &Start,
    run: DfsphRun,
    out: &Path,
    formats: &[OutFormat],
    bar: &indicatif::ProgressBar,
) -> Result<serde_json::Value> {
    let params = run.params;
    let t_init = Instant::now();
    let mut solver = DfsphSolver::new(
        &start.walls,
        start.pos.clone(),
        start.vel.clone(),
        params,
        run.seed,
    );
    let init_s = t_init.elapsed().as_secs_f64();

    let mut sink = FrameSink::new(start, out, formats);
    sink.write(0, &start.pos, &start.vel)?;

    let frame_dt = 1.0 / run.fps;
    let max_dt = params.dt;
    // Fixed steps: exactly round(frame_dt / dt) per frame, so frame k is the
    // state after k·20 steps at the defaults.
    let n_fixed = (frame_dt / max_dt as f64).round().max(1.0) as usize;
    let mut per_frame = Vec::with_capacity(run.frames);
    let (mut steps_total, mut p_iter, mut v_iter, mut visc_iter) = (0usize, 0usize, 0usize, 0usize);
    let (mut max_err, mut sum_err, mut max_p_iter) = (0f32, 0f64, 0usize);
    let t_run = Instant::now();
    let mut failure = None;
    let mut unconverged: Vec<String> = Vec::new();
    let mut unconverged_count = 0usize;
    'frames: for k in 1..=run.frames {
        if let Some(scene) = &start.scene {
            let (x, v) = scene.emitted_at(k as u32);
            if !x.is_empty() {
                solver.add_particles(&x, &v);
            }
        }
        let t_frame = Instant::now();
        let target = k as f64 * frame_dt;
        let mut steps = 0usize;
        let mut last = StepStats::default();
        while if params.cfl {
            solver.time() < target - 1e-9
        } else {
            steps < n_fixed
        } {
            if params.cfl {
                solver.params.dt = max_dt.min((target - solver.time()) as f32).max(1e-7);
            }
            match solver.step() {
                Ok(s) => {
                    steps += 1;
                    steps_total += 1;
                    p_iter += s.pressure_iterations;
                    v_iter += s.divergence_iterations;
                    visc_iter += s.viscosity_iterations;
                    max_err = max_err.max(s.density_error_percent);
                    sum_err += s.density_error_percent as f64;
                    max_p_iter = max_p_iter.max(s.pressure_iterations);
                    if !(s.density_converged && s.divergence_converged) {
                        unconverged_count += 1;
                        if unconverged.len() < 20 {
                            let which = if s.density_converged {
                                "divergence"
                            } else {
                                "density"
                            };
                            let msg = format!(
                                "frame {k}, step {}: {which} solve stopped at its iteration cap (density error {:.4} %)",
                                steps_total - 1,
                                s.density_error_percent
                            );
                            if unconverged.len() < 3 {
                                bar.println(format!("warning: {msg}"));
                            }
                            unconverged.push(msg);
                        }
                    }
                    last = s;
                }
                Err(e) => {
                    failure = Some(format!("frame {k}: {e}"));
                    break 'frames;
                }
            }
        }
        let (x, v) = solver.state();
        sink.write(k, &x, &v)?;
        per_frame.push(json!({
            "frame": k, "steps": steps, "wall_s": t_frame.elapsed().as_secs_f64(),
            "last_pressure_iterations": last.pressure_iterations,
            "last_density_error_percent": last.density_error_percent,
        }));
        bar.inc(1);
    }
    let files = sink.finish()?;
    let run_s = t_run.elapsed().as_secs_f64();
    let frames_done = per_frame.len();
    let steps = steps_total.max(1) as f64;
    let stages: serde_json::Map<String, serde_json::Value> = solver
        .times
        .named()
        .iter()
        .map(|(n, s)| (format!("{n}_ms_per_step"), json!(s * 1e3 / steps)))
        .collect();
    Ok(json!({
        "solver": "dfsph", "scene_id": start.scene_id, "fluid_particles": solver.len(),
        "solver_wall_particles": solver.boundary().len(), "frames": frames_done, "steps": steps_total,
        "seconds_per_frame": run_s / frames_done.max(1) as f64, "run_s": run_s, "init_s": init_s,
        "mean_pressure_iterations": p_iter as f64 / steps, "max_pressure_iterations": max_p_iter,
        "mean_divergence_iterations": v_iter as f64 / steps, "mean_viscosity_iterations": visc_iter as f64 / steps,
        "mean_density_error_percent": sum_err / steps, "max_density_error_percent": max_err,
        "stages": stages, "params": params, "fps": run.fps, "seed": run.seed, "files": files,
        "unconverged_steps": unconverged_count, "unconverged": unconverged,
        "error": failure, "per_frame": per_frame,
    }))
}

/// Rolls out `start` with a learned simulator (one call per 1/50 s frame),
/// writing frames 0..=frames as they come; stops with an error at a non-finite
/// state.
pub fn run_learned<S: Simulator>(
    start: &Start,
    sim: &S,
    run: &LearnedRun,
    out: &Path,
    formats: &[OutFormat],
    bar: &indicatif::ProgressBar,
) -> Result<serde_json::Value> {
    let mut sink = FrameSink::new(start, out, formats);
    let (bp, bn) = (&start.boundary.pos, &start.boundary.normals);
    let scene_state = sim.prepare(bp);
    let (lo, hi) = inner_bounds(bp, micelle_core::PARTICLE_RADIUS);
    let mut projected = 0usize;
    // Solver time only: writing records (zstd level 22) and exports is reported
    // apart, as it can cost more than a learned step.
    let mut step_s = 0f64;
    let mut rollout = S::RolloutState::default();
    let (mut x, mut v) = (start.pos.clone(), start.vel.clone());
    sink.write(0, &x, &v)?;
    let t0 = Instant::now();
    let mut failure = None;
    let mut done = 0;
    for k in 1..=run.frames {
        if let Some(scene) = &start.scene {
            let (ex, ev) = scene.emitted_at(k as u32);
            x.extend(ex);
            v.extend(ev);
        }
        let t_step = Instant::now();
        let (mut x1, mut v1) = sim.step(&scene_state, &mut rollout, &x, &v, bp, bn);
        step_s += t_step.elapsed().as_secs_f64();
        if run.project {
            projected += project_into(&mut x1, &mut v1, lo, hi);
        }
        if let Some(why) = blowup(&x1, &v1) {
            failure = Some(format!("frame {k}: {why}"));
            break;
        }
        x = x1;
        v = v1;
        sink.write(k, &x, &v)?;
        done = k;
        bar.inc(1);
    }
    let files = sink.finish()?;
    let run_s = t0.elapsed().as_secs_f64();
    Ok(json!({
        "solver": run.label, "scene_id": start.scene_id, "fluid_particles": x.len(), "frames": done,
        "project": run.project, "projected_particle_frames": projected,
        "run_s": run_s, "solver_s": step_s, "output_s": (run_s - step_s).max(0.0),
        "seconds_per_frame": step_s / done.max(1) as f64, "ms_per_frame": 1e3 * step_s / done.max(1) as f64,
        "files": files, "error": failure,
    }))
}

/// What a learned rollout does besides stepping.
pub struct LearnedRun {
    /// Solver name in the summary ("cconv", "micelle", "micelle+rk2").
    pub label: String,
    /// Frames after frame 0.
    pub frames: usize,
    /// Project particles back into the container box after every frame.
    pub project: bool,
}

/// The model file a learned solver uses when none is given.
pub fn default_model(solver: SolverKind) -> PathBuf {
    PathBuf::from(match solver {
        SolverKind::Micelle => "models/micelle-6k.safetensors",
        _ => "models/cconv-dlf.safetensors",
    })
}

/// Writes a rollout's summary beside its frames as `<scene>.simulate.json`; a
/// rollout that stopped early becomes the error, after the summary is written.
/// Returns the summary's path.
fn write_summary(out: &Path, scene_id: &str, summary: &serde_json::Value) -> Result<PathBuf> {
    let info = out.join(format!("{scene_id}.simulate.json"));
    std::fs::write(&info, serde_json::to_string_pretty(summary)? + "\n")
        .with_context(|| format!("{}: cannot write", info.display()))?;
    if let Some(f) = summary["error"].as_str() {
        bail!(
            "{f} ({} frames written to {})",
            summary["frames"].as_u64().unwrap_or(0) + 1,
            out.display()
        );
    }
    Ok(info)
}

pub fn run(a: Args) -> Result<()> {
    let formats = parse_formats(&a.format)?;
    if a.solver == SolverKind::Dfsph && (a.fps <= 0.0 || a.dt <= 0.0) {
        bail!("--fps and --dt must be positive");
    }
    let model_path = a.model.clone().unwrap_or_else(|| default_model(a.solver));
    let model = match a.solver {
        SolverKind::Dfsph => None,
        _ => Some(super::eval::load_model(&model_path)?),
    };
    let start = load_start(
        a.scene.as_deref(),
        a.init.as_deref(),
        &a.container,
        a.scene_id.as_deref(),
    )?;
    if let Some(model) = model {
        create_dir(&a.out)?;
        let label = match (&model, a.micelle.rk2) {
            (LoadedModel::Cconv(_), _) => "cconv",
            (LoadedModel::Micelle(_), false) => "micelle",
            (LoadedModel::Micelle(_), true) => "micelle+rk2",
        };
        if (a.solver == SolverKind::Micelle) != matches!(model, LoadedModel::Micelle(_)) {
            bail!(
                "{}: a {} model, but --solver {}",
                model_path.display(),
                if label == "cconv" { "CConv" } else { "Micelle" },
                if a.solver == SolverKind::Micelle {
                    "micelle"
                } else {
                    "cconv"
                }
            );
        }
        let bar = progress::bar(a.frames as u64, label, a.json);
        let run = LearnedRun {
            label: label.to_owned(),
            frames: a.frames,
            project: a.micelle.project,
        };
        let summary = match model {
            LoadedModel::Cconv(net) => {
                run_learned(&start, &a.micelle.cconv(net), &run, &a.out, &formats, &bar)?
            }
            LoadedModel::Micelle(net) => {
                run_learned(&start, &a.micelle.solver(net), &run, &a.out, &formats, &bar)?
            }
        };
        bar.finish_and_clear();
        write_summary(&a.out, &start.scene_id, &summary)?;
        if a.json {
            print_json(&summary);
        } else {
            println!(
                "{label}: {} particles, {} frames in {:.1} s = {:.1} ms/frame; wrote {}",
                summary["fluid_particles"],
                summary["frames"],
                summary["run_s"].as_f64().unwrap_or(0.0),
                summary["ms_per_frame"].as_f64().unwrap_or(0.0),
                a.out.display()
            );
        }
        return Ok(());
    }
    if start.pos.is_empty() {
        bail!("the scene has no fluid at frame 0");
    }
    create_dir(&a.out)?;
    let mut params = DfsphParams {
        dt: a.dt,
        cfl: a.cfl,
        warm_start: !a.no_warm_start,
        warm_start_v: !a.no_warm_start_v,
        divergence_solver: !a.no_divergence_solver,
        strict: a.strict,
        ..DfsphParams::default()
    };
    params.viscosity.viscosity = a.viscosity;
    params.volume_factor = a.volume_factor;
    let bar = progress::bar(a.frames as u64, "dfsph", a.json);
    let run = DfsphRun {
        params,
        frames: a.frames,
        fps: a.fps,
        seed: a.seed,
    };
    let summary = run_dfsph(&start, run, &a.out, &formats, &bar)?;
    bar.finish_and_clear();
    let info = write_summary(&a.out, &start.scene_id, &summary)?;
    let frames_done = summary["frames"].as_u64().unwrap_or(0);
    if a.json {
        let mut s = summary;
        s.as_object_mut().expect("object").remove("per_frame");
        print_json(&s);
    } else {
        let g = |k: &str| summary[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "dfsph: {} particles, {frames_done} frames ({} steps) in {:.1} s = {:.3} s/frame",
            summary["fluid_particles"],
            summary["steps"],
            g("run_s"),
            g("seconds_per_frame")
        );
        println!(
            "  density error after solve: mean {:.5} %, max {:.5} % (bound {} %); pressure iterations mean {:.2}, max {}",
            g("mean_density_error_percent"),
            g("max_density_error_percent"),
            params.max_error_percent,
            g("mean_pressure_iterations"),
            summary["max_pressure_iterations"]
        );
        let st: Vec<String> = summary["stages"]
            .as_object()
            .map(|m| {
                m.iter()
                    .map(|(k, v)| {
                        format!(
                            "{} {:.2}",
                            k.trim_end_matches("_ms_per_step"),
                            v.as_f64().unwrap_or(0.0)
                        )
                    })
                    .collect()
            })
            .unwrap_or_default();
        println!("  ms per step: {}", st.join(", "));
        if summary["unconverged_steps"].as_u64().unwrap_or(0) > 0 {
            println!(
                "  {} steps stopped at a solver's iteration cap (listed in the stats file)",
                summary["unconverged_steps"]
            );
        }
        println!(
            "  wrote {} frames to {}; stats in {}",
            frames_done + 1,
            a.out.display(),
            info.display()
        );
    }
    Ok(())
}
