//! `micelle generate`: ground-truth data sets (`micelle_sim::generate`) — random
//! 6K-box scenes simulated with DFSPH, or DPI DamBreak scenes simulated with
//! PBF, as records under `OUT/train` and `OUT/valid`, resumable.

use super::print_json;
use crate::progress::{self, Bar};
use anyhow::{Result, bail};
use micelle_sim::generate::{DataSpec, Dataset, generate};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Which scenes: `6k` (random 6K-box scenes, DFSPH, 50 fps) or
    /// `dpi-dambreak` (the DPI DamBreak block, PBF, 60 fps; docs/pbf.md)
    #[arg(long, default_value = "6k", value_parser = parse_dataset)]
    dataset: Dataset,
    /// Output folder (train/ and valid/ are created inside)
    #[arg(long)]
    out: PathBuf,
    /// Training scenes
    #[arg(long)]
    scenes: usize,
    /// Seed of the first scene; scene k uses seed + k (valid scenes follow the training ones)
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames per scene after frame 0: for 6k 800 (16 s at 50 fps,
    /// DeepLagrangianFluids' length, with the splash and the calm phase), for
    /// dpi-dambreak 420 (7 s at 60 fps: the collapse, the sloshing and two
    /// seconds of calm; docs/pbf.md, "Frames per scene")
    #[arg(long)]
    frames: Option<usize>,
    /// Fluid particles per scene (exact; 6k only, default 6000)
    #[arg(long)]
    particles: Option<usize>,
    /// Validation scenes
    #[arg(long, default_value_t = 0)]
    valid: usize,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

fn parse_dataset(s: &str) -> Result<Dataset, String> {
    Dataset::parse(s).ok_or_else(|| format!("'{s}': the data sets are 6k and dpi-dambreak"))
}

pub fn run(a: Args) -> Result<()> {
    if a.dataset == Dataset::DpiDamBreak && a.particles.is_some() {
        bail!("--particles has no effect on --dataset dpi-dambreak (its block has 3456 particles)");
    }
    let spec = DataSpec {
        dataset: a.dataset,
        out: a.out,
        scenes: a.scenes,
        valid: a.valid,
        seed: a.seed,
        frames: a.frames.unwrap_or(a.dataset.default_frames()),
        particles: a.particles.unwrap_or(a.dataset.default_particles()),
    };
    let bar = Bar(progress::bar(0, "generate", a.json));
    let summary = generate(&spec, &bar)?;
    bar.0.finish_and_clear();
    if a.json {
        print_json(&summary);
    } else {
        println!(
            "generate: {} scenes in {} ({} made, {} already complete, {} failed) in {:.1} s",
            summary.scenes,
            spec.out.display(),
            summary.made,
            summary.skipped,
            summary.failed.len(),
            summary.seconds
        );
    }
    if !summary.failed.is_empty() {
        bail!(
            "{} of {} scenes failed: {}",
            summary.failed.len(),
            summary.scenes,
            summary.failed.join("; ")
        );
    }
    Ok(())
}
