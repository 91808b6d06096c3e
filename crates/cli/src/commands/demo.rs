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
    /// Frames to simulate (50 fps; 500 = 10 s)
    #[arg(long, default_value_t = 500)]
    frames: usize,
    /// Solver
    #[arg(long, value_parser = super::solver_parser(), default_value = "micelle")]
    solver: SolverKind,
    /// Model file (default: the shipped model of the solver)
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
    if a.solver == SolverKind::Pbf {
        bail!(
            "--solver pbf: the demo is the default box scene at 50 fps; PBF's is the DamBreak: micelle simulate --solver pbf --scene dambreak --frames 600 --out out/dambreak"
        );
    }
    if a.solver == SolverKind::Dfsph
        && (a.project || a.no_project || a.precision.is_some() || a.model.is_some())
    {
        bail!("--project, --no-project, --precision and --model have no effect on --solver dfsph");
    }
    let start = Start::default_box()?;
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
        micelle_core::FRAME_RATE,
    );
    // The frames to mesh and the frames to picture are kept as they pass (no
    // reading back of the records just written).
    let mut meshed = Keep::new(&mut files, a.mesh_every.max(1), &start.walls);
    let mut sink = Keep::new(&mut meshed, a.picture_every, &start.walls);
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
    let spec = SolverSpec::of_kind(a.solver, a.model.as_deref(), opts)?;
    let model_path = a
        .model
        .clone()
        .or(a.solver.default_model().map(PathBuf::from));
    if let (SolverSpec::Learned { model, .. }, Some(path)) = (&spec, &model_path) {
        super::refuse_form_for_bundle(model, path, super::form_flag(a.rk2_paper, a.rk2_accel))?;
    }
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
    let cconv_ms = if a.solver != SolverKind::Dfsph && a.compare_frames > 0 {
        // The published CConv as it runs by default, in the demo's arithmetic.
        let timing = LearnedOptions {
            precision: opts.precision,
            ..LearnedOptions::default()
        };
        let cconv = SolverSpec::learned(SolverKind::Cconv, None, timing)?;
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
            micelle_core::FRAME_RATE,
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
        micelle_core::FRAME_RATE as f32,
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
    println!(
        "micelle demo: default box scene (Box.obj, Fluid.obj raised by 1 m, v = (0.3, 0, 0.2) m/s)"
    );
    match a.solver {
        SolverKind::Dfsph => println!(
            "  {} fluid particles, DFSPH ground truth: {} frames at {:.3} s per frame = {:.1} ms per 1 ms step",
            start.state.len(),
            a.frames,
            ms / 1e3,
            ms / 20.0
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
            a.frames as f64 / 50.0,
            if a.project {
                ", projected into the box"
            } else {
                ""
            }
        ),
    }
    if let Some(c) = cconv_ms {
        println!(
            "  cconv (models/cconv-dlf.safetensors, {} convs) on the same scene: {c:.1} ms per frame ({} frames timed) -> {label} is {:.1}x faster",
            opts.precision.name(),
            a.compare_frames,
            c / ms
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
