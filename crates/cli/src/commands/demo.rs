//! `micelle demo`: the main job. Until the learned models ship, it rolls out the
//! default box scene (DeepLagrangianFluids' example scene) with the DFSPH ground
//! truth solver and writes records, PLY frames, PNG frames and an animated GIF.

use super::render::{render_frames, save_pngs};
use super::simulate::{DfsphRun, Start, run_dfsph};
use super::{OutFormat, print_json};
use crate::progress;
use anyhow::{Result, bail};
use micelle_core::scene::{Scene, SceneOptions};
use micelle_dfsph::DfsphParams;
use micelle_io::{ExportFormat, RenderOptions, Rollout};
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Output folder
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Frames to simulate (50 fps)
    #[arg(long, default_value_t = 50)]
    frames: usize,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    // The default scene emits everything at step 0, so no later emissions are due.
    let start = Start::from_scene(
        "default_box".into(),
        Scene::default_box(SceneOptions::default()),
    );
    super::create_dir(&a.out)?;
    let bar = progress::bar(a.frames as u64, "dfsph", a.json);
    let run = DfsphRun {
        params: DfsphParams::default(),
        frames: a.frames,
        fps: 50.0,
        seed: 0,
    };
    let summary = run_dfsph(
        &start,
        run,
        &a.out,
        &[OutFormat::Records, OutFormat::Frame(ExportFormat::Ply)],
        &bar,
    )?;
    bar.finish_and_clear();
    if let Some(e) = summary["error"].as_str() {
        bail!("{e} (frames so far are in {})", a.out.display());
    }
    let rollout = Rollout::load(&a.out.join(&start.scene_id)).map_err(anyhow::Error::msg)?;
    let frames: Vec<usize> = (0..rollout.len()).collect();
    let (_, images) = render_frames(&rollout, &frames, RenderOptions::default(), 50.0, a.json);
    let pngs = save_pngs(&a.out.join("png"), &rollout.frame_ids, &images)?;
    let gif = a.out.join("demo.gif");
    micelle_io::render::write_gif(&gif, &images, 2).map_err(anyhow::Error::msg)?;
    let spf = summary["seconds_per_frame"].as_f64().unwrap_or(0.0);
    if a.json {
        print_json(&json!({
            "scene_id": start.scene_id, "solver": "dfsph", "fluid_particles": start.pos.len(),
            "wall_particles": start.boundary.pos.len(), "frames": a.frames, "seconds_per_frame": spf,
            "gif": gif, "pngs": pngs.len(), "records": summary["files"],
        }));
        return Ok(());
    }
    println!(
        "micelle demo: default box scene (Box.obj, Fluid.obj raised by 1 m, v = (0.3, 0, 0.2) m/s)"
    );
    println!(
        "  {} fluid particles simulated with DFSPH (the learned models are not shipped yet)",
        start.pos.len()
    );
    println!(
        "  {} frames (1/50 s each) at {:.3} s per frame = {:.1} ms per 1 ms step",
        a.frames,
        spf,
        spf * 1e3 / 20.0
    );
    println!(
        "  wrote records and PLY frames to {}, PNG frames to {}, animation {}",
        a.out.display(),
        a.out.join("png").display(),
        gif.display()
    );
    Ok(())
}
