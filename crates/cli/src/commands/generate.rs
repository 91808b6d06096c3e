//! `micelle generate`: ground-truth data sets — random 6K-box scenes (CCONV_SPEC
//! §4.4) simulated with DFSPH and written as DeepLagrangianFluids records under
//! `OUT/train` and `OUT/valid`, one scene per seed.
//!
//! A scene is finished when its `<scene>.info.json` says `"complete": true` and
//! every file it lists exists; re-running skips finished scenes and redoes any
//! other (half-written or failed) one from scratch.

use super::simulate::{DfsphRun, Start, run_dfsph};
use super::{OutFormat, create_dir, print_json};
use crate::progress;
use anyhow::{Context, Result, bail};
use micelle_core::random_scene::{self, RandomSceneParams};
use micelle_dfsph::DfsphParams;
use micelle_io::Boundary;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Output folder (train/ and valid/ are created inside)
    #[arg(long)]
    out: PathBuf,
    /// Training scenes
    #[arg(long)]
    scenes: usize,
    /// Seed of the first scene; scene k uses seed + k (valid scenes follow the training ones)
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames per scene after frame 0 (50 fps)
    #[arg(long, default_value_t = 100)]
    frames: usize,
    /// Fluid particles per scene (exact)
    #[arg(long, default_value_t = 6000)]
    particles: usize,
    /// Validation scenes
    #[arg(long, default_value_t = 0)]
    valid: usize,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// Whether `info` describes a finished scene whose files are all present.
fn is_complete(dir: &Path, info: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(info) else {
        return false;
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return false;
    };
    v["complete"] == json!(true)
        && v["files"].as_array().is_some_and(|fs| {
            !fs.is_empty()
                && fs
                    .iter()
                    .all(|f| f.as_str().is_some_and(|f| dir.join(f).is_file()))
        })
}

/// Removes every file of `scene_id` in `dir` (records, temporaries, info).
fn clear_scene(dir: &Path, scene_id: &str) -> Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| dir.display().to_string())? {
        let p = e?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with(&format!("{scene_id}_"))
            || name.starts_with(&format!(".{scene_id}_"))
            || name == format!("{scene_id}.info.json")
        {
            std::fs::remove_file(&p).with_context(|| p.display().to_string())?;
        }
    }
    Ok(())
}

/// Makes one scene; returns its info (with `"complete"` false and an `"error"` if
/// the solver failed; the scene's records are then removed).
fn make_scene(
    dir: &Path,
    seed: u64,
    a: &Args,
    bar: &indicatif::ProgressBar,
) -> Result<serde_json::Value> {
    let scene_id = format!("sim_{seed:04}");
    let t0 = Instant::now();
    let params = RandomSceneParams {
        particles: a.particles,
        ..RandomSceneParams::default()
    };
    let s = random_scene::generate(seed, &params)?;
    let t_scene = t0.elapsed().as_secs_f64();
    let start = Start {
        scene_id: scene_id.clone(),
        walls: s.container.clone(),
        boundary: Boundary {
            pos: s.boundary.pos.clone(),
            normals: s.boundary.normals.clone(),
        },
        pos: s.pos.clone(),
        vel: s.vel.clone(),
        scene: None,
    };
    let run = DfsphRun {
        params: DfsphParams::default(),
        frames: a.frames,
        fps: 50.0,
        seed,
    };
    let mut summary = run_dfsph(&start, run, dir, &[OutFormat::Records], bar)?;
    let failed = !summary["error"].is_null();
    if failed {
        clear_scene(dir, &scene_id)?;
        summary["files"] = json!([]);
    }
    let files: Vec<String> = summary["files"]
        .as_array()
        .map(|fs| {
            fs.iter()
                .filter_map(|f| {
                    f.as_str()
                        .and_then(|p| Path::new(p).file_name())
                        .and_then(|n| n.to_str())
                        .map(str::to_owned)
                })
                .collect()
        })
        .unwrap_or_default();
    let info = json!({
        "scene_id": scene_id, "seed": seed, "complete": !failed, "error": summary["error"],
        "generator": format!("micelle {} generate", env!("CARGO_PKG_VERSION")),
        "recipe": {
            "particles": a.particles, "frames": a.frames, "fps": 50.0, "container": s.container_name,
            "shapes": params.shapes, "num_objects": params.num_objects, "scale": params.scale,
            "speed_xz": params.speed_xz, "speed_y": params.speed_y, "erosions": params.erosions,
        },
        "bodies": s.bodies, "generation_log": s.log, "n_box_particles": s.boundary.len(),
        "solver": summary, "scene_s": t_scene, "files": files,
    });
    let path = dir.join(format!("{scene_id}.info.json"));
    micelle_io::record::write_atomic(
        &path,
        (serde_json::to_string_pretty(&info)? + "\n").as_bytes(),
    )?;
    Ok(info)
}

pub fn run(a: Args) -> Result<()> {
    if a.scenes + a.valid == 0 || a.frames == 0 || a.particles == 0 {
        bail!("--scenes (or --valid), --frames and --particles must be positive");
    }
    let jobs: Vec<(PathBuf, u64)> = (0..a.scenes as u64)
        .map(|k| (a.out.join("train"), a.seed + k))
        .chain((0..a.valid as u64).map(|k| (a.out.join("valid"), a.seed + a.scenes as u64 + k)))
        .collect();
    for (dir, _) in &jobs {
        create_dir(dir)?;
    }
    let todo: Vec<&(PathBuf, u64)> = jobs
        .iter()
        .filter(|(dir, seed)| !is_complete(dir, &dir.join(format!("sim_{seed:04}.info.json"))))
        .collect();
    let bar = progress::bar((todo.len() * a.frames) as u64, "generate", a.json);
    let t0 = Instant::now();
    let mut failed = Vec::new();
    for (dir, seed) in &todo {
        clear_scene(dir, &format!("sim_{seed:04}"))?;
        bar.set_message(format!("sim_{seed:04}"));
        let info = make_scene(dir, *seed, &a, &bar)?;
        if let Some(e) = info["error"].as_str() {
            bar.println(format!("sim_{seed:04}: {e}"));
            failed.push(format!("sim_{seed:04} ({e})"));
        }
    }
    bar.finish_and_clear();
    let summary = json!({
        "out": a.out, "scenes": jobs.len(), "made": todo.len() - failed.len(), "skipped": jobs.len() - todo.len(),
        "failed": failed, "seconds": t0.elapsed().as_secs_f64(),
    });
    if a.json {
        print_json(&summary);
    } else {
        println!(
            "generate: {} scenes in {} ({} made, {} already complete, {} failed) in {:.1} s",
            jobs.len(),
            a.out.display(),
            todo.len() - failed.len(),
            jobs.len() - todo.len(),
            failed.len(),
            t0.elapsed().as_secs_f64()
        );
    }
    if !failed.is_empty() {
        bail!(
            "{} of {} scenes failed: {}",
            failed.len(),
            jobs.len(),
            failed.join("; ")
        );
    }
    Ok(())
}
