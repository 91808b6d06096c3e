//! One module per command.

pub mod bench;
pub mod check_reference;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod export;
pub mod generate;
pub mod render;
pub mod scene;
pub mod simulate;
pub mod sweep;
pub mod train;

use anyhow::{Context, Result, bail};
use micelle_io::ExportFormat;
use std::path::Path;

/// An output format of per-frame writers: a frame export or DLF records.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutFormat {
    /// One file per frame.
    Frame(ExportFormat),
    /// DeepLagrangianFluids record files.
    Records,
}

/// Parses a comma-separated list such as `records,ply`.
pub fn parse_formats(list: &str) -> Result<Vec<OutFormat>> {
    let mut out = Vec::new();
    for name in list.split(',').filter(|s| !s.trim().is_empty()) {
        let f = if name.trim() == "records" {
            OutFormat::Records
        } else {
            OutFormat::Frame(ExportFormat::parse(name).with_context(|| {
                format!("unknown format {name:?} (expected records, ply, vtk, bgeo)")
            })?)
        };
        if !out.contains(&f) {
            out.push(f);
        }
    }
    if out.is_empty() {
        bail!("no output format given (expected records, ply, vtk, bgeo)");
    }
    Ok(out)
}

/// Creates `dir` (and parents), naming it in the error.
pub fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create folder", dir.display()))
}

/// Prints `value` as one JSON line on stdout.
pub fn print_json(value: &serde_json::Value) {
    println!("{value}");
}
