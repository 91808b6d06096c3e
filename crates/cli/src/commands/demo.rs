//! `micelle demo`: the main job. The default box scene (DeepLagrangianFluids'
//! example scene) rolled out with the shipped Micelle net for 10 s of simulated
//! time, written as records, PLY frames, surface meshes (OBJ, once a second by
//! default), PNG frames and an animated GIF, with its speed beside CConv's on the
//! same scene. The Micelle net makes one frame per network call (`--rk2`:
//! NN-RK2's two) and is not projected back into the box (`--project` does).
//! `--solver dfsph` runs the ground-truth solver instead, `--solver cconv` the
//! CConv network.

use super::print_json;
use super::render::{Picture, render_frames, save_pngs};
use crate::progress::{self, Bar};
use anyhow::{Result, bail};
use micelle_io::{ExportFormat, RenderOptions, Rollout};
use micelle_sim::output::OutputDir;
use micelle_sim::rollout::{Discard, FileSink, Keep, Quiet};
use micelle_sim::start::Origin;
use micelle_sim::surface::{MeshFormat, SurfaceParams, surface_frames};
use micelle_sim::{LearnedOptions, SolverKind, SolverSpec, Start, rollout};
use serde_json::json;
use std::path::PathBuf;

/// Where the demo writes unless told otherwise.
const DEFAULT_OUT: &str = "out/demo";

#[derive(clap::Args)]
pub struct Args {
    /// Output folder (the demo replaces its own earlier output there)
    #[arg(long, default_value = DEFAULT_OUT)]
    out: PathBuf,
    /// Replace the results of another run in a --out other than the default
    #[arg(long)]
    overwrite: bool,
    /// The scene: the default box (DeepLagrangianFluids' example scene), a
    /// scene file, or `dambreak[:SEED]`, the DPI DamBreak block (60 fps, with
    /// the models trained on its data)
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Frames to simulate (the default box's 50 fps: 500 = 10 s; the
    /// DamBreak's 60 fps: 600 = 10 s)
    #[arg(long, default_value_t = 500)]
    frames: usize,
    /// Solver
    #[arg(long, value_parser = super::solver_parser(), default_value = "micelle")]
    solver: SolverKind,
    /// Model file (default: the shipped model of the solver for the scene)
    #[arg(long)]
    model: Option<PathBuf>,
    /// Micelle net: NN-RK2, two frames per network call (twice as fast; with the
    /// shipped micelle-6k the fluid then leaks out of the box, see the README)
    #[arg(long)]
    rk2: bool,
    /// Micelle net: NN-RK2 as the paper prints it (no gravity on the skipped frame)
    #[arg(long, requires = "rk2")]
    rk2_paper: bool,
    /// Micelle net: NN-RK2 extrapolating with the network's last acceleration
    /// (gravity in free flight, none at rest)
    #[arg(long, requires = "rk2", conflicts_with = "rk2_paper")]
    rk2_accel: bool,
    /// Project the learned rollout back into the box after every frame
    #[arg(long, conflicts_with = "no_project")]
    project: bool,
    /// No projection back into the box (the default)
    #[arg(long)]
    no_project: bool,
    /// Arithmetic of the conv layers: f32 (exact) or bf16 (AMX tiles) [default:
    /// bf16 where the CPU has AMX, else f32]
    #[arg(long)]
    precision: Option<micelle_learn::bf16::Precision>,
    /// CConv frames timed on the same scene for the speed comparison (0: none)
    #[arg(long, default_value_t = 20)]
    compare_frames: usize,
    /// Every k-th frame goes into the GIF and the PNGs
    #[arg(long, default_value_t = 4)]
    picture_every: usize,
    /// Every k-th frame's fluid surface as an OBJ mesh in OUT/surface/ (with a
    /// ParaView .series; 1: every frame, 0: none)
    #[arg(long, default_value_t = 50)]
    mesh_every: usize,
    /// Show the fluid's surface in the GIF and the PNGs instead of particle splats
    #[arg(long)]
    surface: bool,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    // The default scene emits everything at step 0, so no later emissions are due.
    if a.solver != SolverKind::Micelle && a.rk2 {
        bail!("--rk2, --rk2-paper and --rk2-accel only act on --solver micelle");
    }
    let learned = !matches!(a.solver, SolverKind::Dfsph | SolverKind::Pbf);
    if !learned && (a.project || a.no_project || a.precision.is_some() || a.model.is_some()) {
        bail!(
            "--project, --no-project, --precision and --model have no effect on --solver {}",
            a.solver
        );
    }
    let start = match &a.scene {
        Some(s) => Start::from_scene_arg(s, None)?,
        None => Start::default_box()?,
    };
    let dambreak = matches!(start.origin, Origin::DamBreak { .. });
    if a.solver == SolverKind::Pbf && !dambreak {
        bail!(
            "--solver pbf runs the DamBreak scene only (FleX's planes are its box): micelle demo --solver pbf --scene dambreak"
        );
    }
    let rk2 = a.rk2;
    let opts = LearnedOptions {
        rk2,
        rk2_form: super::rk2_form(a.rk2_paper, a.rk2_accel),
        project: a.project,
        precision: a
            .precision
            .unwrap_or_else(micelle_learn::bf16::Precision::fastest),
        ..LearnedOptions::default()
    };
    let model_path = a
        .model
        .clone()
        .or(a.solver.shipped_model(&start).map(PathBuf::from));
    let spec = SolverSpec::of_kind(a.solver, model_path.as_deref(), opts)?;
    let fps = spec.frame_rate();
    if let (SolverSpec::Learned { model, .. }, Some(path)) = (&spec, &model_path) {
        micelle_sim::model::check_bundle_form(
            model,
            path,
            super::form_flag(a.rk2_paper, a.rk2_accel),
        )?;
    }
    // The demo replaces its own earlier output in the default folder; another
    // folder with results in it needs --overwrite.
    let overwrite = a.overwrite || a.out == std::path::Path::new(DEFAULT_OUT);
    let out = OutputDir::new(&a.out, overwrite, &[])?;
    let mut files = FileSink::new(
        out.path(),
        &start.scene_id,
        &start.walls,
        true,
        &[ExportFormat::Ply],
        fps,
    );
    // The frames to mesh and the frames to picture are kept as they pass (no
    // reading back of the records just written).
    let mut meshed = Keep::new(&mut files, a.mesh_every.max(1), &start.walls);
    let mut sink = Keep::new(&mut meshed, a.picture_every, &start.walls);
    let (label, summary) = super::roll_out(&spec, &start, a.frames, &mut sink, a.json)?;
    let shown = std::mem::take(&mut sink.kept);
    // The frames and the summary (with every frame's plausibility) are kept,
    // also for a rollout that blew up.
    if summary.error.is_some() {
        let (summary, info) = summary.finish(out)?;
        bail!(
            "{} (frames so far are in {}, their summary in {})",
            summary.error.unwrap_or_default(),
            a.out.display(),
            info.display()
        );
    }
    let ms = 1e3 * summary.seconds_per_frame;
    let cconv_model = SolverKind::Cconv.shipped_model(&start);
    let cconv_ms = if learned && a.compare_frames > 0 {
        // The scene's shipped CConv as it runs by default, in the demo's arithmetic.
        let timing = LearnedOptions {
            precision: opts.precision,
            ..LearnedOptions::default()
        };
        let cconv = SolverSpec::learned(SolverKind::Cconv, cconv_model, timing)?;
        let mut sim = cconv.build(&start, &Quiet)?;
        // No output: the frames are timed, not written.
        let timed = rollout(&mut sim, &start, a.compare_frames, &mut Discard, &Quiet)?;
        Some(timed.ms_per_frame)
    } else {
        None
    };
    let surface = SurfaceParams {
        normals: true,
        ..SurfaceParams::default()
    };
    let meshes = if a.mesh_every > 0 {
        let every = Rollout {
            source: out.final_path(&out.path().join(&start.scene_id)),
            ..std::mem::take(&mut meshed.kept)
        };
        let bar = Bar(progress::bar(every.len() as u64, "surface", a.json));
        let dir = out.path().join("surface");
        let s = surface_frames(
            &every,
            &start.scene_id,
            &dir,
            MeshFormat::Obj,
            &surface,
            fps,
            false,
            &bar,
        )?;
        bar.0.finish_and_clear();
        s.frames.len()
    } else {
        0
    };
    let frames: Vec<usize> = (0..shown.len()).collect();
    let picture = if a.surface {
        Picture::Surface(surface)
    } else {
        Picture::Splats
    };
    let (_, images) = render_frames(
        &shown,
        &frames,
        RenderOptions::default(),
        fps as f32,
        a.json,
        picture,
    )?;
    let pngs = save_pngs(&out.path().join("png"), &shown.frame_ids, &images)?;
    let delay_cs = (2 * a.picture_every.max(1)).min(u16::MAX as usize) as u16;
    micelle_io::render::write_gif(&out.path().join("demo.gif"), &images, delay_cs)?;
    let gif = out.final_path(&out.path().join("demo.gif"));
    let (summary, _) = summary.finish(out)?;
    let plausibility = &summary.plausibility.summary;
    if a.json {
        print_json(&json!({
            "scene_id": start.scene_id, "solver": label, "model": model_path,
            "fluid_particles": start.state.len(), "wall_particles": start.walls.len(), "frames": a.frames,
            "precision": opts.precision.name(), "ms_per_frame": ms, "cconv_ms_per_frame": cconv_ms, "speedup_vs_cconv": cconv_ms.map(|c| c / ms),
            "project": a.project, "outside_box_last_frame": plausibility.outside_final, "outside_box_max": plausibility.outside_max, "plausibility": plausibility,
            "gif": gif, "pngs": pngs.len(), "meshes": meshes, "records": summary.files,
        }));
        return Ok(());
    }
    match (&a.scene, &start.origin) {
        (None, _) => println!(
            "micelle demo: default box scene (Box.obj, Fluid.obj raised by 1 m, v = (0.3, 0, 0.2) m/s)"
        ),
        (_, Origin::DamBreak { seed, .. }) => println!(
            "micelle demo: the DPI DamBreak block, seed {seed} (12 x 24 x 12 particles in the 1.6 x 0.8 m box, FleX units / 1.1)"
        ),
        (Some(s), _) => println!("micelle demo: scene {}", s.display()),
    }
    match a.solver {
        SolverKind::Dfsph | SolverKind::Pbf => println!(
            "  {} fluid particles, {} ground truth: {} frames ({:.2} s simulated) at {:.3} s per frame",
            start.state.len(),
            label.to_uppercase(),
            a.frames,
            a.frames as f64 / fps,
            ms / 1e3,
        ),
        _ => println!(
            "  {} fluid particles, {label} ({}, {} convs): {} frames ({:.1} s simulated) at {ms:.1} ms per frame{}",
            start.state.len(),
            model_path
                .as_deref()
                .unwrap_or(std::path::Path::new(""))
                .display(),
            opts.precision.name(),
            a.frames,
            a.frames as f64 / fps,
            if a.project {
                ", projected into the box"
            } else {
                ""
            }
        ),
    }
    if let Some(c) = cconv_ms {
        let ratio = if c >= ms {
            format!("{:.1}x faster", c / ms)
        } else {
            format!("{:.1}x slower", ms / c)
        };
        println!(
            "  cconv ({}, {} convs) on the same scene: {c:.1} ms per frame ({} frames timed) -> {label} is {ratio}",
            cconv_model.unwrap_or(std::path::Path::new("")).display(),
            opts.precision.name(),
            a.compare_frames,
        );
    }
    super::print_plausibility(plausibility);
    println!(
        "  wrote records and PLY frames to {}, {} surface meshes to {}, {} PNG frames to {}, animation {}",
        a.out.display(),
        meshes,
        a.out.join("surface").display(),
        pngs.len(),
        a.out.join("png").display(),
        gif.display()
    );
    Ok(())
}
