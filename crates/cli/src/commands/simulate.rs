//! `micelle simulate`: roll out a scene (a scene file or frame 0 of a record) with a
//! solver and write every frame as records and/or per-frame exports.

use super::{RolloutFlags, parse_formats, print_json, split_formats};
use crate::progress::{self, Bar};
use anyhow::{Context, Result, bail};
use micelle_dfsph::DfsphParams;
use micelle_sim::dfsph::{DfsphReport, DfsphRun, DfsphSim};
use micelle_sim::model::{DEFAULT_CCONV, DEFAULT_MICELLE};
use micelle_sim::output::OutputDir;
use micelle_sim::rollout::FileSink;
use micelle_sim::{Model, RolloutSummary, Start, rollout};
use std::path::{Path, PathBuf};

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
    micelle: RolloutFlags,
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
    /// Frames per second of DFSPH's output (a learned model steps 1/50 s per frame)
    #[arg(long, default_value_t = DfsphRun::default().fps)]
    fps: f64,
    /// DFSPH time step (s); with --cfl the largest step
    #[arg(long, default_value_t = DfsphParams::default().dt)]
    dt: f32,
    /// Adaptive (CFL) time stepping instead of the fixed step
    #[arg(long)]
    cfl: bool,
    /// DFSPH viscosity coefficient (Bender & Koschier 2017)
    #[arg(long, default_value_t = DfsphParams::default().viscosity.viscosity)]
    viscosity: f32,
    /// Fluid particle volume as a fraction of (2r)^3 (SPlisHSPlasH 2.19: 1)
    #[arg(long, default_value_t = DfsphParams::default().volume_factor)]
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
    #[arg(long, default_value_t = DfsphRun::default().seed)]
    seed: u64,
    /// Scene name in record files (default: from the input)
    #[arg(long)]
    scene_id: Option<String>,
    /// Replace the results of another run in --out (refused without)
    #[arg(long)]
    overwrite: bool,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// Refuses the flags `a.solver` would ignore, naming them: every flag either
/// acts or is refused.
fn refuse_unused_flags(a: &Args) -> Result<()> {
    let m = &a.micelle;
    // A flag at its default value is taken as not given.
    let (run, params) = (DfsphRun::default(), DfsphParams::default());
    let dfsph_only = [
        ("--fps", a.fps != run.fps),
        ("--dt", a.dt != params.dt),
        ("--cfl", a.cfl),
        ("--viscosity", a.viscosity != params.viscosity.viscosity),
        ("--volume-factor", a.volume_factor != params.volume_factor),
        ("--no-warm-start", a.no_warm_start),
        ("--no-warm-start-v", a.no_warm_start_v),
        ("--no-divergence-solver", a.no_divergence_solver),
        ("--strict", a.strict),
        ("--seed", a.seed != run.seed),
    ];
    let learned_only = [
        ("--project", m.project),
        (
            "--precision",
            m.precision != micelle_learn::bf16::Precision::F32,
        ),
        ("--model", a.model.is_some()),
    ];
    let set = |flags: &[(&'static str, bool)]| -> Vec<&'static str> {
        flags.iter().filter(|f| f.1).map(|f| f.0).collect()
    };
    let ignored: Vec<&str> = match a.solver {
        SolverKind::Dfsph => [set(&learned_only), m.micelle_only()].concat(),
        SolverKind::Cconv => [set(&dfsph_only), m.micelle_only()].concat(),
        SolverKind::Micelle => set(&dfsph_only),
    };
    if !ignored.is_empty() {
        bail!(
            "{} {} no effect on --solver {} (a learned model steps 1/50 s per frame; DFSPH has no network)",
            ignored.join(", "),
            if ignored.len() == 1 { "has" } else { "have" },
            format!("{:?}", a.solver).to_lowercase()
        );
    }
    if !(a.fps.is_finite() && a.fps > 0.0 && a.dt.is_finite() && a.dt > 0.0) {
        bail!("--fps and --dt must be positive and finite");
    }
    Ok(())
}

/// The model file a learned solver uses when none is given.
pub fn default_model(solver: SolverKind) -> PathBuf {
    PathBuf::from(match solver {
        SolverKind::Micelle => DEFAULT_MICELLE,
        _ => DEFAULT_CCONV,
    })
}

/// Reads the start state from a scene file or a record.
pub fn load_start(
    scene: Option<&Path>,
    init: Option<&Path>,
    container: &str,
    scene_id: Option<&str>,
) -> Result<Start> {
    if let Some(path) = scene {
        return Ok(Start::from_scene_file(path, scene_id)?);
    }
    let path = init.context("give --scene or --init")?;
    let start = Start::from_record(path, container, scene_id)?;
    if let micelle_sim::start::Origin::Record { frame_id, .. } = start.origin
        && frame_id != 0
    {
        eprintln!(
            "note: {} starts at frame {frame_id}; simulating from there",
            path.display()
        );
    }
    Ok(start)
}

/// Puts a rollout's folder in place with its summary beside the frames; a
/// rollout that stopped early becomes the error, after its frames and summary
/// are in place. Returns the summary and its path.
fn finish(out: OutputDir, summary: RolloutSummary) -> Result<(RolloutSummary, PathBuf)> {
    let target = out.target().to_owned();
    let (summary, info) = summary.finish(out)?;
    if let Some(f) = &summary.error {
        bail!(
            "{f} ({} frames written to {})",
            summary.frames + 1,
            target.display()
        );
    }
    Ok((summary, info))
}

pub fn run(a: Args) -> Result<()> {
    let formats = parse_formats(&a.format)?;
    let (records, exports) = split_formats(&formats);
    refuse_unused_flags(&a)?;
    let model_path = a.model.clone().unwrap_or_else(|| default_model(a.solver));
    let model = match a.solver {
        SolverKind::Dfsph => None,
        _ => Some(Model::load(&model_path)?),
    };
    if let Some(model) = &model
        && (a.solver == SolverKind::Micelle) != matches!(model, Model::Micelle(_))
    {
        bail!(
            "{}: a {} model, but --solver {}",
            model_path.display(),
            if model.arch() == "cconv" {
                "CConv"
            } else {
                "Micelle"
            },
            if a.solver == SolverKind::Micelle {
                "micelle"
            } else {
                "cconv"
            }
        );
    }
    let start = load_start(
        a.scene.as_deref(),
        a.init.as_deref(),
        &a.container,
        a.scene_id.as_deref(),
    )?;
    if model.is_none() && start.state.is_empty() {
        bail!("the scene has no fluid at frame 0");
    }
    let inputs: Vec<&Path> = [a.scene.as_deref(), a.init.as_deref()]
        .into_iter()
        .flatten()
        .collect();
    let out = OutputDir::new(&a.out, a.overwrite, &inputs)?;
    // The learned solvers step one 0.02 s frame; DFSPH writes --fps frames a second.
    let frame_rate = if model.is_some() {
        micelle_core::FRAME_RATE
    } else {
        a.fps
    };
    let mut sink = FileSink::new(
        out.path(),
        &start.scene_id,
        &start.walls,
        records,
        &exports,
        frame_rate,
    );
    if let Some(model) = model {
        super::refuse_form_for_bundle(&model, &model_path, a.micelle.form_flag())?;
        let mut sim = a.micelle.options().simulator(&model, &start.walls);
        let label = sim.label();
        let bar = Bar(progress::bar(a.frames as u64, &label, a.json));
        let summary = rollout(&mut sim, &start, a.frames, &mut sink, &bar)?;
        bar.0.finish_and_clear();
        let (summary, _) = finish(out, summary)?;
        if a.json {
            print_json(&summary);
        } else {
            println!(
                "{label}: {} particles, {} frames in {:.1} s = {:.1} ms/frame; wrote {}",
                summary.fluid_particles,
                summary.frames,
                summary.run_s,
                summary.ms_per_frame,
                a.out.display()
            );
            print!("{}", summary.report);
            super::print_plausibility(&summary.plausibility.summary);
        }
        return Ok(());
    }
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
    let bar = Bar(progress::bar(a.frames as u64, "dfsph", a.json));
    let run = DfsphRun {
        params,
        fps: a.fps,
        seed: a.seed,
    };
    let mut sim = DfsphSim::new(&start, run, &bar);
    let summary = rollout(&mut sim, &start, a.frames, &mut sink, &bar)?;
    bar.0.finish_and_clear();
    let (summary, info) = finish(out, summary)?;
    if a.json {
        // Every frame's solver statistics are in the stats file, not on stdout.
        let mut s = summary.clone();
        if let Some(d) = s.report.downcast_mut::<DfsphReport>() {
            d.per_frame.clear();
        }
        print_json(&s);
    } else {
        println!(
            "dfsph: {} particles, {} frames in {:.1} s = {:.3} s/frame",
            summary.fluid_particles, summary.frames, summary.run_s, summary.seconds_per_frame
        );
        print!("{}", summary.report);
        super::print_plausibility(&summary.plausibility.summary);
        println!(
            "  wrote {} frames to {}; stats in {}",
            summary.frames + 1,
            a.out.display(),
            info.display()
        );
    }
    Ok(())
}
