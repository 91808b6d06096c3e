//! `micelle check-reference DIR`: runs every golden case file in DIR (format of
//! `shared/reference/cconv/README.md`) and prints the worst error of each tensor
//! against its tolerance; exits non-zero on any failure.

use super::print_json;
use anyhow::{Result, bail};
use micelle_learn::reference::check_dir;
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Folder of golden .safetensors files
    dir: PathBuf,
    /// Print one JSON object instead of the table
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let cases = check_dir(&a.dir)?;
    let failed = cases.iter().filter(|c| !c.pass).count();
    if a.json {
        print_json(&json!({ "cases": cases, "failed": failed }));
    } else {
        println!(
            "{:<28} {:<36} {:>12} {:>12} {:>12}  result",
            "file", "tensor", "max abs", "max rel", "tolerance"
        );
        for c in &cases {
            println!(
                "{:<28} {:<36} {:>12.3e} {:>12.3e} {:>8.1e} {:<3}  {}",
                c.file,
                c.tensor,
                c.max_abs,
                c.max_rel,
                c.tolerance,
                c.kind,
                if c.pass { "PASS" } else { "FAIL" }
            );
        }
        println!("{} of {} checks pass", cases.len() - failed, cases.len());
    }
    if failed > 0 {
        bail!("{failed} of {} reference checks failed", cases.len());
    }
    Ok(())
}
