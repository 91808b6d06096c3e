//! `micelle grid-stats DATA`: the depth labels and micelle sizes of a data set's
//! exact velocity-entropy gridding, calm frames apart from moving ones
//! (`micelle_sim::labels`).

use super::RootArg;
use super::print_json;
use crate::progress::{self, Bar};
use anyhow::Result;
use micelle_core::gridding::GriddingParams;
use micelle_sim::labels::{LabelHistogram, label_stats};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Data folder (train/ and valid/ inside, or record files)
    data: PathBuf,
    /// Grid every n-th frame
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Entropy threshold δ (m/s)
    #[arg(long, default_value_t = GriddingParams::default().delta)]
    delta: f32,
    /// Cells with more particles always split
    #[arg(long, default_value_t = GriddingParams::default().max_pts)]
    max_pts: usize,
    /// Cells with fewer particles never split
    #[arg(long, default_value_t = GriddingParams::default().min_pts)]
    min_pts: usize,
    /// Deepest level
    #[arg(long, default_value_t = GriddingParams::default().max_depth)]
    max_depth: u8,
    /// The octree's root: the container's cube (the default) or the fluid's
    /// (the paper's form, what models before the change were trained with)
    #[arg(long, value_enum, default_value = "container")]
    root: RootArg,
    /// Print one JSON object instead of the tables
    #[arg(long)]
    json: bool,
}

/// `part / whole` in percent.
fn pct(part: u64, whole: u64) -> f64 {
    100.0 * part as f64 / whole.max(1) as f64
}

pub fn run(a: Args) -> Result<()> {
    let gridding = GriddingParams {
        delta: a.delta,
        max_pts: a.max_pts,
        min_pts: a.min_pts,
        max_depth: a.max_depth,
        ..GriddingParams::default()
    };
    let bar = Bar(progress::bar(0, "grid-stats", a.json));
    let s = label_stats(&a.data, &gridding, a.root.into(), a.every, &bar)?;
    bar.0.finish_and_clear();
    if a.json {
        print_json(&s);
        return Ok(());
    }
    let (c, m) = (&s.calm, &s.moving);
    println!(
        "{}: {} scenes, every {} frame(s), root {:?}; calm = kinetic energy < {} J/kg: {} calm frames, {} moving",
        a.data.display(),
        s.scenes,
        s.every,
        s.root,
        s.calm_below_j_per_kg,
        c.frames,
        m.frames
    );
    println!("particles per depth label (% of the frames' particles)");
    println!("{:>6} {:>10} {:>10}", "depth", "calm", "moving");
    let depths = c.particles_by_depth.len().max(m.particles_by_depth.len());
    let at = |h: &LabelHistogram, d: usize| h.particles_by_depth.get(d).copied().unwrap_or(0);
    for d in 0..depths {
        println!(
            "{d:>6} {:>9.2}% {:>9.2}%",
            pct(at(c, d), c.particles),
            pct(at(m, d), m.particles)
        );
    }
    println!("micelles per size (% of the frames' micelles)");
    println!("{:>12} {:>10} {:>10}", "particles", "calm", "moving");
    let sizes = c.micelles_by_size.len().max(m.micelles_by_size.len());
    let size = |h: &LabelHistogram, b: usize| h.micelles_by_size.get(b).copied().unwrap_or(0);
    for b in 0..sizes {
        if size(c, b) + size(m, b) == 0 {
            continue;
        }
        println!(
            "{:>12} {:>9.2}% {:>9.2}%",
            format!("{}-{}", 1u64 << b, (1u64 << (b + 1)) - 1),
            pct(size(c, b), c.micelles),
            pct(size(m, b), m.micelles)
        );
    }
    println!(
        "mean depth: calm {:.2}, moving {:.2}; mean particles per micelle: calm {:.1}, moving {:.1}",
        c.mean_depth(),
        m.mean_depth(),
        c.mean_particles_per_micelle(),
        m.mean_particles_per_micelle()
    );
    Ok(())
}
