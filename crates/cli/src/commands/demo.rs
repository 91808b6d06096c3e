//! `micelle demo`: the main job. Until a solver lands, it builds the default box
//! scene (DeepLagrangianFluids' example scene), writes its initial state as
//! records and PLY, and renders it — and says that no simulation was run.

use super::{OutFormat, render::render_frames, scene};
use anyhow::Result;
use micelle_io::{ExportFormat, RenderOptions};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Output folder
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let t0 = Instant::now();
    let state = scene::from_scene_file(None)?;
    let t_scene = t0.elapsed();
    let files = scene::write_all(
        &state.rollout,
        &state.scene_id,
        &a.out,
        &[OutFormat::Records, OutFormat::Frame(ExportFormat::Ply)],
    )?;
    let (_, images) = render_frames(&state.rollout, &[0], RenderOptions::default(), 50.0, true);
    let png = a.out.join("frame_000000.png");
    images[0].save_png(&png).map_err(anyhow::Error::msg)?;
    let n = state.rollout.pos[0].len();
    let nb = state.rollout.boundary.as_ref().map_or(0, |b| b.pos.len());
    if a.json {
        super::print_json(&serde_json::json!({
            "scene_id": state.scene_id, "fluid_particles": n, "wall_particles": nb,
            "simulated_frames": 0, "files": files.iter().chain([&png]).collect::<Vec<_>>(),
        }));
        return Ok(());
    }
    println!(
        "micelle demo: default box scene (Box.obj walls, Fluid.obj at y + 1 m, v = (0.3, 0, 0.2) m/s)"
    );
    println!(
        "  {n} fluid particles, {nb} wall particles, built in {:.2} s",
        t_scene.as_secs_f64()
    );
    println!("  no solver is available yet (DFSPH and the learned models are open issues):");
    println!("  this is the scene's initial state only, not a simulation.");
    for f in files.iter().chain([&png]) {
        println!("  wrote {}", f.display());
    }
    Ok(())
}
