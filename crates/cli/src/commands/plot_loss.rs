//! `micelle plot-loss A.loss.csv B.loss.csv --out X.png`: the loss curves of
//! training runs side by side (`micelle_sim::training::plot_losses`), e.g. a
//! bf16 run beside the f32 run of the same seed.

use anyhow::{Result, bail};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Loss logs (the W.loss.csv that `micelle train` writes beside W)
    #[arg(required = true)]
    logs: Vec<PathBuf>,
    /// Labels of the curves, comma-separated, one per log (default: the file names)
    #[arg(long, value_delimiter = ',')]
    labels: Vec<String>,
    /// The PNG to write
    #[arg(long)]
    out: PathBuf,
}

pub fn run(a: Args) -> Result<()> {
    if !a.labels.is_empty() && a.labels.len() != a.logs.len() {
        bail!(
            "--labels has {} names for {} logs",
            a.labels.len(),
            a.logs.len()
        );
    }
    let logs: Vec<(String, PathBuf)> = a
        .logs
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let label = a.labels.get(k).cloned().unwrap_or_else(|| {
                p.file_name().map_or_else(
                    || p.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                )
            });
            (label, p.clone())
        })
        .collect();
    micelle_sim::training::plot_losses(&logs, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
