//! `micelle eval --model W --data DIR`: n+1, n+2 and whole-sequence errors of a
//! learned model on ground-truth records (CCONV_SPEC §5), and its speed.

use super::print_json;
use crate::progress;
use anyhow::{Context, Result, bail};
use micelle_io::Rollout;
use micelle_io::rollout::scene_names;
use micelle_learn::eval::{GtScene, evaluate};
use micelle_learn::net::CConvNet;
use micelle_learn::tensors::TensorFile;
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Model (.safetensors; DeepLagrangianFluids tensor names load as CConv)
    #[arg(long)]
    model: PathBuf,
    /// Folder of ground-truth records (its valid/ subfolder if there is one)
    #[arg(long)]
    data: PathBuf,
    /// Every k-th frame starts an n+1/n+2 window and is compared in the rollout
    #[arg(long, default_value_t = 5)]
    frame_skip: usize,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// `path` itself if it exists; a relative path that does not is also looked up
/// in the checkout micelle was built from (so `models/...` works from any folder
/// of a development checkout).
pub fn resolve(path: &Path) -> PathBuf {
    if path.exists() || path.is_absolute() {
        return path.to_owned();
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path);
    if repo.exists() { repo } else { path.to_owned() }
}

/// Loads a model file as a CConv network (the only learned architecture so far).
pub fn load_cconv(path: &Path) -> Result<CConvNet> {
    let path = &resolve(path);
    let file = TensorFile::read(path).map_err(anyhow::Error::msg)?;
    if let Some(arch) = file.metadata.get("arch")
        && arch != "cconv"
    {
        bail!(
            "{}: architecture {arch:?} is not supported by this build (only cconv)",
            path.display()
        );
    }
    CConvNet::from_tensors(&file, "").map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// Ground-truth scenes of a data folder, one per scene name.
pub fn load_scenes(data: &Path) -> Result<Vec<GtScene>> {
    let dir = if data.join("valid").is_dir() {
        data.join("valid")
    } else {
        data.to_owned()
    };
    let files = micelle_io::record::record_files(&dir).map_err(anyhow::Error::msg)?;
    let names = scene_names(&files);
    if names.is_empty() {
        bail!("{}: no record files", dir.display());
    }
    names
        .iter()
        .map(|name| {
            let r = Rollout::load(&dir.join(name)).map_err(anyhow::Error::msg)?;
            let b = r.boundary.with_context(|| {
                format!("{}/{name}: no box particles in the records", dir.display())
            })?;
            if r.pos.iter().any(|p| p.len() != r.pos[0].len()) {
                bail!(
                    "{}/{name}: the particle count changes between frames",
                    dir.display()
                );
            }
            Ok(GtScene {
                scene_id: name.clone(),
                pos: r.pos,
                vel: r.vel,
                box_pos: b.pos,
                box_normals: b.normals,
            })
        })
        .collect()
}

pub fn run(a: Args) -> Result<()> {
    let net = load_cconv(&a.model)?;
    let scenes = load_scenes(&a.data)?;
    let bar = progress::bar(0, "eval", true);
    let report = evaluate(&net, &scenes, a.frame_skip);
    bar.finish_and_clear();
    let r = &report.all;
    if a.json {
        print_json(&json!({
            "model": a.model, "data": a.data, "scenes": scenes.len(), "frames": r.frames,
            "err_n1_mm": r.err_n1_mm, "err_n2_mm": r.err_n2_mm, "whole_seq_mm": r.whole_seq_mm,
            "whole_seq_dlf_mm": r.whole_seq_dlf_mm, "ms_per_frame": r.ms_per_frame, "left_box_frac": r.left_box_frac,
            "frame_skip": a.frame_skip, "per_scene": report.per_scene,
        }));
    } else {
        println!(
            "{:<12} {:>10} {:>10} {:>14} {:>14} {:>10}",
            "scene", "n+1 mm", "n+2 mm", "whole-seq mm", "DLF-var mm", "left box"
        );
        for p in report.per_scene.iter().chain([r]) {
            println!(
                "{:<12} {:>10.3} {:>10.3} {:>14.2} {:>14.2} {:>10.4}",
                p.scene,
                p.err_n1_mm,
                p.err_n2_mm,
                p.whole_seq_mm,
                p.whole_seq_dlf_mm,
                p.left_box_frac
            );
        }
        println!(
            "{} scenes, {} frames, {:.1} ms per model step",
            scenes.len(),
            r.frames,
            r.ms_per_frame
        );
    }
    Ok(())
}
