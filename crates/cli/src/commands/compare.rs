//! `micelle compare A B`: how far rollout B is from reference A, per frame: the
//! mean distance from each reference particle to the nearest particle of B (the
//! whole-sequence metric of docs/cconv_spec.md §5, no correspondence needed), the
//! centre-of-mass offset and both kinetic energies. Writes a PNG plot.

use super::print_json;
use anyhow::{Result, bail};
use micelle_io::Rollout;
use micelle_io::plot::{PALETTE, Plot, Series};
use micelle_sim::metrics::{compare, energy_summary};
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Reference rollout: a record file, a folder of one scene, or DIR/<scene>
    reference: PathBuf,
    /// Rollout to compare (same forms)
    candidate: PathBuf,
    /// PNG plot of the per-frame curves (default: next to the candidate)
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Only frames below this index
    #[arg(long)]
    max_frame: Option<i64>,
    /// First frame of the summary's mean kinetic energies (in the 2 s reference
    /// scenes the fall and the first impact are over by frame 40)
    #[arg(long, default_value_t = 40)]
    energy_from: i64,
    /// Print one JSON object instead of the table
    #[arg(long)]
    json: bool,
}

/// Last path component, for plot titles.
fn name(p: &std::path::Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

pub fn run(a: Args) -> Result<()> {
    let ra = Rollout::load(&a.reference)?;
    let rb = Rollout::load(&a.candidate)?;
    let rows = compare(&ra, &rb, a.max_frame);
    if rows.is_empty() {
        bail!(
            "{} and {} share no frame index",
            a.reference.display(),
            a.candidate.display()
        );
    }
    let n = rows.len() as f64;
    let mean_mm = rows.iter().map(|r| r.mean_mm).sum::<f64>() / n;
    let com_max = rows.iter().map(|r| r.com_mm).fold(0.0, f64::max);
    let com_max_50 = rows
        .iter()
        .filter(|r| r.frame <= 50)
        .map(|r| r.com_mm)
        .fold(0.0, f64::max);
    let energy = energy_summary(&rows, a.energy_from);
    let plot_path = a.plot.clone().unwrap_or_else(|| {
        let base = if a.candidate.is_dir() {
            a.candidate.clone()
        } else {
            a.candidate
                .parent()
                .map(|p| p.to_owned())
                .unwrap_or_default()
        };
        base.join("compare.png")
    });
    let series =
        |label: &str, k: usize, f: &dyn Fn(&micelle_sim::metrics::FrameComparison) -> f64| Series {
            label: label.into(),
            points: rows.iter().map(|r| (r.frame as f64, f(r))).collect(),
            colour: PALETTE[k],
        };
    let top = Plot {
        title: format!("{} vs reference {}", name(&a.candidate), name(&a.reference)),
        x_label: "frame".into(),
        y_label: "mm".into(),
        series: vec![
            series("mean dist to nearest", 0, &|r| r.mean_mm),
            series("centre of mass", 1, &|r| r.com_mm),
        ],
        log_y: false,
    }
    .render(720, 320);
    let bottom = Plot {
        title: "kinetic energy".into(),
        x_label: "frame".into(),
        y_label: "J/kg".into(),
        series: vec![
            series("reference", 2, &|r| r.ke[0]),
            series("candidate", 3, &|r| r.ke[1]),
        ],
        log_y: false,
    }
    .render(720, 320);
    let mut both = top.clone();
    both.height += bottom.height;
    both.rgb.extend_from_slice(&bottom.rgb);
    both.save_png(&plot_path)?;
    if a.json {
        print_json(&json!({
            "mean_mm": mean_mm, "per_frame_mm": rows.iter().map(|r| r.mean_mm).collect::<Vec<_>>(),
            "frames": rows.iter().map(|r| r.frame).collect::<Vec<_>>(),
            "com_max_dev_mm": com_max, "com_max_dev_first50_mm": com_max_50,
            "com_dev_mm": rows.iter().map(|r| r.com_mm).collect::<Vec<_>>(),
            "kinetic_energy_reference": rows.iter().map(|r| r.ke[0]).collect::<Vec<_>>(),
            "kinetic_energy_candidate": rows.iter().map(|r| r.ke[1]).collect::<Vec<_>>(),
            "kinetic_energy_peak": {
                "reference": {"frame": energy.peak[0].0, "j_per_kg": energy.peak[0].1},
                "candidate": {"frame": energy.peak[1].0, "j_per_kg": energy.peak[1].1},
            },
            "kinetic_energy_mean_from": a.energy_from,
            "kinetic_energy_mean": {"reference": energy.mean_from[0], "candidate": energy.mean_from[1]},
            "plot": plot_path,
        }));
    } else {
        println!(
            "{:>6} {:>12} {:>10} {:>12} {:>12}",
            "frame", "mean mm", "COM mm", "KE ref", "KE cand"
        );
        for r in &rows {
            println!(
                "{:>6} {:>12.2} {:>10.2} {:>12.4} {:>12.4}",
                r.frame, r.mean_mm, r.com_mm, r.ke[0], r.ke[1]
            );
        }
        println!(
            "mean over {} frames: {mean_mm:.2} mm; centre of mass: max {com_max:.2} mm (frames <= 50: {com_max_50:.2} mm); plot {}",
            rows.len(),
            plot_path.display()
        );
        let [(fa, pa), (fb, pb)] = energy.peak;
        let [ma, mb] = energy.mean_from;
        println!(
            "kinetic energy (J/kg), reference / candidate: peak {pa:.3} (frame {fa}) / {pb:.3} (frame {fb}); mean over frames >= {}: {ma:.3} / {mb:.3}",
            a.energy_from
        );
    }
    Ok(())
}
