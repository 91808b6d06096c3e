//! `micelle export`: a rollout (records or .ply frames) to per-frame files or records.

use super::{parse_formats, print_json, scene::write_all};
use anyhow::Result;
use micelle_io::Rollout;
use micelle_sim::output::OutputDir;
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A record file, a folder of record files, a .ply frame or a folder of .ply frames
    input: PathBuf,
    /// Output folder
    #[arg(long)]
    out: PathBuf,
    /// Replace the results of another run in --out (refused without)
    #[arg(long)]
    overwrite: bool,
    /// Comma-separated formats: ply, vtk, bgeo, records
    #[arg(long, default_value = "ply")]
    format: String,
    /// Scene name for record files (default: the input's file stem)
    #[arg(long)]
    scene_id: Option<String>,
    /// Frames per second of the rollout (the times in the per-frame files' .series)
    #[arg(long, default_value_t = micelle_core::FRAME_RATE)]
    fps: f64,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let formats = parse_formats(&a.format)?;
    if !(a.fps.is_finite() && a.fps > 0.0) {
        anyhow::bail!("--fps must be positive and finite");
    }
    let rollout = Rollout::load(&a.input)?;
    let stem = a
        .input
        .file_name()
        .and_then(|s| s.to_str())
        .unwrap_or("scene");
    let scene_id = a
        .scene_id
        .clone()
        .unwrap_or_else(|| stem.split('.').next().unwrap_or("scene").to_owned());
    let out = OutputDir::new(&a.out, a.overwrite, &[&a.input])?;
    let files = write_all(&rollout, &scene_id, &out, &formats, a.fps)?;
    out.finish()?;
    if a.json {
        print_json(&json!({ "frames": rollout.len(), "files": files.len(), "out": a.out }));
    } else {
        println!(
            "{} frames from {} -> {} files in {}",
            rollout.len(),
            a.input.display(),
            files.len(),
            a.out.display()
        );
    }
    Ok(())
}
