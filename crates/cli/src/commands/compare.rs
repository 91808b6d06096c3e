//! `micelle compare A B`: how far rollout B is from reference A, per frame
//! (`micelle_sim::compare`): the mean distance from each reference particle to
//! the nearest particle of B (the whole-sequence metric of docs/cconv_spec.md §5,
//! no correspondence needed), the centre-of-mass offset, and both rollouts'
//! kinetic energy, height, compression and escapes. Writes a PNG plot only
//! where `--plot` says: the inputs are often read-only reference data.

use super::print_json;
use anyhow::{Context, Result, bail};
use micelle_io::Rollout;
use micelle_io::plot::{PALETTE, Plot, Series};
use micelle_io::render::Image;
use micelle_sim::compare::Comparison;
use micelle_sim::plausibility::FramePlausibility;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Reference rollout: a record file, a folder of one scene, or DIR/<scene>
    reference: PathBuf,
    /// Rollout to compare (same forms)
    candidate: PathBuf,
    /// PNG plot of the per-frame curves (none without it)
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
    let Some(c) = Comparison::new(&ra, &rb, a.max_frame, a.energy_from) else {
        bail!(
            "{} and {} share no frame index",
            a.reference.display(),
            a.candidate.display()
        );
    };
    if let Some(path) = &a.plot {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("{}: cannot make the plot's folder", dir.display()))?;
        }
        plot(
            &c,
            &format!("{} vs reference {}", name(&a.candidate), name(&a.reference)),
        )
        .save_png(path)?;
    }
    if a.json {
        #[derive(serde::Serialize)]
        struct Out<'a> {
            #[serde(flatten)]
            comparison: &'a Comparison,
            plot: Option<&'a PathBuf>,
        }
        print_json(&Out {
            comparison: &c,
            plot: a.plot.as_ref(),
        });
        return Ok(());
    }
    let (pa, pb) = (
        &c.plausibility.reference.frames,
        &c.plausibility.candidate.frames,
    );
    println!(
        "{:>6} {:>10} {:>8} {:>10} {:>10} {:>8} {:>8} {:>8} {:>8} {:>6} {:>6}",
        "frame",
        "mean mm",
        "COM mm",
        "KE ref",
        "KE cand",
        "h ref",
        "h cand",
        "cmp ref",
        "cmp cand",
        "out r",
        "out c"
    );
    for (k, r) in c.rows.iter().enumerate() {
        println!(
            "{:>6} {:>10.2} {:>8.2} {:>10.4} {:>10.4} {:>8.3} {:>8.3} {:>7.3}% {:>7.3}% {:>6} {:>6}",
            r.frame,
            r.mean_mm,
            r.com_mm,
            r.ke[0],
            r.ke[1],
            pa[k].height_m,
            pb[k].height_m,
            pa[k].compression_mean_pct,
            pb[k].compression_mean_pct,
            pa[k].outside,
            pb[k].outside
        );
    }
    println!(
        "mean over {} frames: {:.2} mm; centre of mass: max {:.2} mm (frames <= 50: {:.2} mm){}",
        c.rows.len(),
        c.mean_mm,
        c.com_max_dev_mm,
        c.com_max_dev_first50_mm,
        a.plot
            .as_ref()
            .map(|p| format!("; plot {}", p.display()))
            .unwrap_or_default()
    );
    let (ea, eb) = (
        c.kinetic_energy_peak.reference,
        c.kinetic_energy_peak.candidate,
    );
    println!(
        "kinetic energy (J/kg), reference / candidate: peak {:.3} (frame {}) / {:.3} (frame {}); mean over frames >= {}: {:.3} / {:.3}",
        ea.j_per_kg,
        ea.frame,
        eb.j_per_kg,
        eb.frame,
        a.energy_from,
        c.kinetic_energy_mean.reference,
        c.kinetic_energy_mean.candidate
    );
    println!("reference {}:", name(&a.reference));
    super::print_plausibility(&c.plausibility.reference.summary);
    println!("candidate {}:", name(&a.candidate));
    super::print_plausibility(&c.plausibility.candidate.summary);
    Ok(())
}

/// Five panels, one above the other: distance and centre-of-mass offset, then
/// kinetic energy, height, mean compression and particles outside, reference
/// against candidate.
fn plot(c: &Comparison, title: &str) -> Image {
    let frames = |f: &dyn Fn(usize) -> f64| -> Vec<(f64, f64)> {
        (0..c.rows.len())
            .map(|k| (c.rows[k].frame as f64, f(k)))
            .collect()
    };
    let line = |label: &str, colour: usize, points| Series {
        label: label.into(),
        points,
        colour: PALETTE[colour],
    };
    let (pa, pb) = (
        &c.plausibility.reference.frames,
        &c.plausibility.candidate.frames,
    );
    let pair = |title: &str, unit: &str, f: fn(&FramePlausibility) -> f64| Plot {
        title: title.into(),
        x_label: "frame".into(),
        y_label: unit.into(),
        series: vec![
            line("reference", 2, frames(&|k| f(&pa[k]))),
            line("candidate", 3, frames(&|k| f(&pb[k]))),
        ],
        log_y: false,
    };
    let panels = [
        Plot {
            title: title.into(),
            x_label: "frame".into(),
            y_label: "mm".into(),
            series: vec![
                line("mean dist to nearest", 0, frames(&|k| c.rows[k].mean_mm)),
                line("centre of mass", 1, frames(&|k| c.rows[k].com_mm)),
            ],
            log_y: false,
        },
        pair("kinetic energy", "J/kg", |p| p.kinetic_energy),
        pair("height (95th percentile above the floor)", "m", |p| {
            p.height_m
        }),
        pair("mean compression", "%", |p| p.compression_mean_pct),
        pair("particles outside the box", "count", |p| p.outside as f64),
    ];
    let mut out: Option<Image> = None;
    for p in &panels {
        let img = p.render(720, 260);
        match out.as_mut() {
            None => out = Some(img),
            Some(o) => {
                o.height += img.height;
                o.rgb.extend_from_slice(&img.rgb);
            }
        }
    }
    out.expect("five panels")
}
