//! `micelle simulate`: roll out a scene (a scene file or frame 0 of a record) with a
//! solver and write every frame as records and/or per-frame exports.

use super::{RolloutFlags, parse_formats, print_json, split_formats};
use anyhow::{Context, Result, bail};
use micelle_dfsph::DfsphParams;
use micelle_pbf::PbfParams;
use micelle_sim::dfsph::{DfsphReport, DfsphRun};
use micelle_sim::output::OutputDir;
use micelle_sim::pbf::PbfRun;
use micelle_sim::rollout::FileSink;
use micelle_sim::{RolloutSummary, SolverKind, SolverSpec, Start};
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Solver
    #[arg(long, value_parser = super::solver_parser(), default_value = "dfsph")]
    solver: SolverKind,
    /// A DeepLagrangianFluids scene file (walls, fluids, emitters), or the
    /// built-in DPI DamBreak scene `dambreak` / `dambreak:SEED` (docs/pbf.md)
    #[arg(long, conflicts_with = "init", required_unless_present = "init")]
    scene: Option<PathBuf>,
    /// Start from frame 0 of this record file (its pos, vel and box)
    #[arg(long)]
    init: Option<PathBuf>,
    /// Model of a learned solver (.safetensors; default models/cconv-dlf.safetensors
    /// for cconv, models/micelle-6k.safetensors for micelle; for --scene
    /// dambreak models/cconv-dambreak.safetensors, models/micelle-dambreak.safetensors)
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
    /// Frames per second of DFSPH's (default 50) or PBF's (default 60) output
    /// (a learned model steps 1/50 s per frame)
    #[arg(long)]
    fps: Option<f64>,
    /// Gravity of DFSPH or PBF as X,Y,Z (m/s², the records' units; default DFSPH
    /// 0,-9.81,0, PBF FleX's 0,-9.8,0 scaled to 0,-8.909,0)
    #[arg(long, value_parser = super::parse_gravity, allow_hyphen_values = true)]
    gravity: Option<[f32; 3]>,
    /// PBF parameters: a JSON object of FleX's names (`{"viscosity": 1.0,
    /// "numIterations": 8}`), the others at the DamBreak scene's values
    #[arg(long)]
    pbf_config: Option<PathBuf>,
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
    let physics_only = [
        ("--fps", a.fps.is_some()),
        ("--gravity", a.gravity.is_some()),
    ];
    let pbf_only = [("--pbf-config", a.pbf_config.is_some())];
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
        SolverKind::Dfsph => [set(&learned_only), set(&pbf_only), m.micelle_only()].concat(),
        SolverKind::Pbf => [set(&learned_only), set(&dfsph_only), m.micelle_only()].concat(),
        SolverKind::Cconv | SolverKind::Dpi => [
            set(&physics_only),
            set(&dfsph_only),
            set(&pbf_only),
            m.micelle_only(),
        ]
        .concat(),
        SolverKind::Micelle => [set(&physics_only), set(&dfsph_only), set(&pbf_only)].concat(),
    };
    if !ignored.is_empty() {
        bail!(
            "{} {} no effect on --solver {} (a learned model steps 1/50 s per frame; DFSPH and PBF have no network)",
            ignored.join(", "),
            if ignored.len() == 1 { "has" } else { "have" },
            format!("{:?}", a.solver).to_lowercase()
        );
    }
    let fps = a.fps.unwrap_or(1.0);
    if !(fps.is_finite() && fps > 0.0 && a.dt.is_finite() && a.dt > 0.0) {
        bail!("--fps and --dt must be positive and finite");
    }
    Ok(())
}

/// Reads the start state from a scene file or a record.
pub fn load_start(
    scene: Option<&Path>,
    init: Option<&Path>,
    container: &str,
    scene_id: Option<&str>,
) -> Result<Start> {
    if let Some(path) = scene {
        return Ok(Start::from_scene_arg(path, scene_id)?);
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
    let start = load_start(
        a.scene.as_deref(),
        a.init.as_deref(),
        &a.container,
        a.scene_id.as_deref(),
    )?;
    let model_path = a.model.as_deref().or(a.solver.shipped_model(&start));
    let spec = match a.solver {
        SolverKind::Dfsph => {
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
            if let Some(g) = a.gravity {
                params.gravity = g;
            }
            SolverSpec::Dfsph(DfsphRun {
                params,
                fps: a.fps.unwrap_or(DfsphRun::default().fps),
                seed: a.seed,
            })
        }
        SolverKind::Pbf => {
            let mut params = match &a.pbf_config {
                Some(path) => micelle_sim::pbf::read_params(path)?,
                None => PbfParams::default(),
            };
            if let Some(g) = a.gravity {
                params.gravity = g.map(|c| c * micelle_sim::pbf::FLEX_UNIT);
            }
            SolverSpec::Pbf(PbfRun {
                params,
                fps: a.fps.unwrap_or(PbfRun::default().fps),
            })
        }
        kind => SolverSpec::of_kind(kind, model_path, a.micelle.options())?,
    };
    if let (SolverSpec::Learned { model, .. }, Some(path)) = (&spec, model_path) {
        micelle_sim::model::check_bundle_form(model, path, a.micelle.form_flag())?;
    }
    if matches!(a.solver, SolverKind::Dfsph | SolverKind::Pbf) && start.state.is_empty() {
        bail!("the scene has no fluid at frame 0");
    }
    let inputs: Vec<&Path> = [a.scene.as_deref(), a.init.as_deref()]
        .into_iter()
        .flatten()
        .collect();
    let out = OutputDir::new(&a.out, a.overwrite, &inputs)?;
    let frame_rate = spec.frame_rate();
    let mut sink = FileSink::new(
        out.path(),
        &start.scene_id,
        &start.walls,
        records,
        &exports,
        frame_rate,
    );
    let (label, summary) = super::roll_out(&spec, &start, a.frames, &mut sink, a.json)?;
    let (summary, info) = finish(out, summary)?;
    if a.json {
        // Every frame's solver statistics are in the stats file, not on stdout.
        let mut s = summary.clone();
        if let Some(d) = s.report.downcast_mut::<DfsphReport>() {
            d.per_frame.clear();
        }
        print_json(&s);
        return Ok(());
    }
    if matches!(a.solver, SolverKind::Dfsph | SolverKind::Pbf) {
        println!(
            "{label}: {} particles, {} frames in {:.1} s = {:.3} s/frame",
            summary.fluid_particles, summary.frames, summary.run_s, summary.seconds_per_frame
        );
    } else {
        println!(
            "{label}: {} particles, {} frames in {:.1} s = {:.1} ms/frame",
            summary.fluid_particles, summary.frames, summary.run_s, summary.ms_per_frame
        );
    }
    print!("{}", summary.report);
    super::print_plausibility(&summary.plausibility.summary);
    println!(
        "  wrote {} frames to {}; summary in {}",
        summary.frames + 1,
        a.out.display(),
        info.display()
    );
    Ok(())
}
