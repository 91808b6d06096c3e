//! `micelle scene`: a scene's initial state (frame 0), from a scene file, the
//! built-in default scene, or a random 6K-box seed.

use super::{OutFormat, parse_formats, print_json};
use anyhow::Result;
use micelle_io::{Rollout, record::DLF_ZSTD_LEVEL, rollout::FRAMES_PER_FILE};
use micelle_sim::Start;
use micelle_sim::output::OutputDir;
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    source: super::SceneArgs,
    /// Output folder
    #[arg(long)]
    out: PathBuf,
    /// Replace the results of another run in --out (refused without)
    #[arg(long)]
    overwrite: bool,
    /// Comma-separated output formats: records, ply, vtk, bgeo
    #[arg(long, default_value = "records,ply")]
    format: String,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// Frame 0 of `start` as a one-frame rollout.
fn frame0(start: &Start) -> Rollout {
    let source = match &start.origin {
        micelle_sim::start::Origin::SceneFile { source, .. }
        | micelle_sim::start::Origin::Record { source, .. } => source.clone(),
        micelle_sim::start::Origin::Random { seed, .. } => format!("random scene {seed}").into(),
        micelle_sim::start::Origin::DamBreak { seed, .. } => {
            format!("dambreak scene {seed}").into()
        }
    };
    Rollout {
        source,
        boundary: Some(start.walls.clone()),
        frame_ids: vec![0],
        pos: vec![start.state.pos.clone()],
        vel: vec![start.state.vel.clone()],
    }
}

/// Writes a rollout in every requested format into `out` (per-frame files with
/// their series, timed at `frame_rate` frames per second); returns the files
/// written (where they will be once `out` is finished).
pub fn write_all(
    rollout: &Rollout,
    scene_id: &str,
    out: &OutputDir,
    formats: &[OutFormat],
    frame_rate: f64,
) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for f in formats {
        let written = match f {
            OutFormat::Records => {
                rollout.write_records(out.path(), scene_id, FRAMES_PER_FILE, DLF_ZSTD_LEVEL)
            }
            OutFormat::Frame(e) => rollout.write_frames(out.path(), *e, frame_rate),
        };
        files.extend(written?.iter().map(|p| out.final_path(p)));
    }
    Ok(files)
}

pub fn run(a: Args) -> Result<()> {
    let formats = parse_formats(&a.format)?;
    let start = a.source.start()?;
    let rollout = frame0(&start);
    let inputs: Vec<&Path> = a.source.scene.as_deref().into_iter().collect();
    let out = OutputDir::new(&a.out, a.overwrite, &inputs)?;
    let files = write_all(
        &rollout,
        &start.scene_id,
        &out,
        &formats,
        micelle_core::FRAME_RATE,
    )?;
    let info = out.path().join(format!("{}.info.json", start.scene_id));
    micelle_io::record::write_atomic(
        &info,
        (serde_json::to_string_pretty(&start.origin)? + "\n").as_bytes(),
    )?;
    let info_path = out.final_path(&info);
    out.finish()?;
    let (n, nb) = (start.state.len(), start.walls.len());
    if a.json {
        print_json(&json!({
            "scene_id": start.scene_id, "fluid_particles": n, "wall_particles": nb,
            "files": files, "info": start.origin,
        }));
    } else {
        println!(
            "{}: {n} fluid particles, {nb} wall particles",
            start.scene_id
        );
        for f in &files {
            println!("  wrote {}", f.display());
        }
        println!("  wrote {}", info_path.display());
    }
    Ok(())
}
