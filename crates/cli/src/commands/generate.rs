//! `micelle generate`: ground-truth data sets (`micelle_sim::generate`) — random
//! 6K-box scenes simulated with DFSPH, as records under `OUT/train` and
//! `OUT/valid`, resumable.

use super::print_json;
use crate::progress::{self, Bar};
use anyhow::{Result, bail};
use micelle_sim::generate::{DataSpec, generate};
use std::path::PathBuf;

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
    /// Frames per scene after frame 0 (50 fps): 800 = 16 s, DeepLagrangianFluids'
    /// length, with the splash and the calm phase
    #[arg(long, default_value_t = 800)]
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

pub fn run(a: Args) -> Result<()> {
    let spec = DataSpec {
        out: a.out,
        scenes: a.scenes,
        valid: a.valid,
        seed: a.seed,
        frames: a.frames,
        particles: a.particles,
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
