//! `micelle sweep --model W --data DIR --out DIR`: the paper's Figure 5 for a
//! trained Micelle net — n+1, n+2 and whole-sequence error and ms/frame against
//! the inference gridding's ε, max depth and max particles per micelle, one
//! parameter at a time, the others at the model's values. Writes `sweep.json`,
//! `sweep.md` and a PNG per parameter (errors; ms/frame).

use super::RolloutFlags;
use super::print_json;
use anyhow::{Result, bail};
use micelle_io::plot::{PALETTE, Plot, Series};
use micelle_sim::Model;
use micelle_sim::eval::{evaluate, load_scenes, scoring};
use serde_json::json;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Micelle model (.safetensors)
    #[arg(long)]
    model: PathBuf,
    /// Folder of ground-truth records (its valid/ subfolder if there is one)
    #[arg(long)]
    data: PathBuf,
    /// Output folder for sweep.json, sweep.md and the plots
    #[arg(long)]
    out: PathBuf,
    /// Replace the results of another run in --out (refused without)
    #[arg(long)]
    overwrite: bool,
    /// Values of the scale-variance threshold ε (comma-separated; empty: skip)
    #[arg(long, default_value = "0.2,0.4,0.8,1.6,3.2")]
    epsilon: String,
    /// Values of the deepest octree level
    #[arg(long, default_value = "4,5,6,8,10")]
    max_depth: String,
    /// Values of the most particles per micelle
    #[arg(long, default_value = "25,50,100,200,400")]
    max_pts: String,
    /// Use NN-RK2 in every configuration
    #[arg(long)]
    rk2: bool,
    /// Every k-th frame starts an n+1/n+2 window and is compared in the rollout
    #[arg(long, default_value_t = 5)]
    frame_skip: usize,
    /// Print one JSON object instead of the table
    #[arg(long)]
    json: bool,
}

/// The values of a comma-separated list: non-negative numbers, or with
/// `whole = Some((lo, hi))` whole numbers in lo..=hi (a depth or a count is
/// used as given, never rounded or clamped).
fn values(list: &str, what: &str, whole: Option<(f64, f64)>) -> Result<Vec<f64>> {
    list.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            let v = s
                .trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0);
            match (v, whole) {
                (Some(v), None) => Ok(v),
                (Some(v), Some((lo, hi))) if v.fract() == 0.0 && (lo..=hi).contains(&v) => Ok(v),
                (_, Some((lo, hi))) => {
                    bail!("--{what}: {s:?} is not a whole number in {lo}..={hi}")
                }
                (None, None) => bail!("--{what}: {s:?} is not a non-negative number"),
            }
        })
        .collect()
}

pub fn run(a: Args) -> Result<()> {
    let model = Model::load(&a.model)?;
    let Model::Micelle(net) = &model else {
        bail!("{}: sweep needs a Micelle model", a.model.display());
    };
    let params = [
        ("epsilon", values(&a.epsilon, "epsilon", None)?),
        (
            "max_depth",
            values(&a.max_depth, "max-depth", Some((0.0, 255.0)))?,
        ),
        ("max_pts", values(&a.max_pts, "max-pts", Some((0.0, 1e9)))?),
    ];
    let scenes = load_scenes(&a.data)?;
    let scoring = scoring(&model, &a.model, &a.data, a.frame_skip, None)?;
    let out = micelle_sim::output::OutputDir::new(&a.out, a.overwrite, &[&a.data, &a.model])?;
    let mut rows = Vec::new();
    let mut md = String::from(
        "| parameter | value | n+1 mm | n+2 mm | whole-seq mm | ms/frame | micelles | per micelle | exploded scenes |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for (name, vals) in &params {
        let mut points = Vec::new();
        for &v in vals {
            let mut opts = RolloutFlags {
                rk2: a.rk2,
                ..RolloutFlags::default()
            };
            match *name {
                "epsilon" => opts.epsilon = Some(v as f32),
                "max_depth" => opts.max_depth = Some(v as u8),
                _ => opts.max_pts = Some(v as usize),
            }
            let options = opts.options();
            let r = evaluate(&mut |w| options.simulator(&model, w), &scenes, &scoring)?;
            let st = r.micelle_stats.clone().unwrap_or_default();
            let e = &r.all;
            md.push_str(&format!(
                "| {name} | {v} | {:.3} | {:.3} | {:.1} | {:.1} | {:.0} | {:.1} | {} |\n",
                e.err_n1_mm,
                e.err_n2_mm,
                e.whole_seq_mm,
                e.ms_per_frame,
                st.mean_micelles(),
                st.mean_size(),
                e.exploded.len()
            ));
            if !a.json {
                eprintln!(
                    "{name} = {v}: n+1 {:.3} mm, n+2 {:.3} mm, whole-seq {:.1} mm, {:.1} ms/frame, {:.0} micelles of {:.1}",
                    e.err_n1_mm,
                    e.err_n2_mm,
                    e.whole_seq_mm,
                    e.ms_per_frame,
                    st.mean_micelles(),
                    st.mean_size()
                );
            }
            points.push((v, e.clone(), st.mean_micelles(), st.mean_size()));
            rows.push(json!({
                "parameter": name, "value": v, "err_n1_mm": e.err_n1_mm, "err_n2_mm": e.err_n2_mm,
                "whole_seq_mm": e.whole_seq_mm, "whole_seq_dlf_mm": e.whole_seq_dlf_mm,
                "ms_per_frame": e.ms_per_frame, "mean_micelles": st.mean_micelles(), "exploded": e.exploded,
                "mean_particles_per_micelle": st.mean_size(), "depth_histogram": st.depth_histogram,
            }));
        }
        if points.is_empty() {
            continue;
        }
        let series =
            |label: &str, k: usize, f: &dyn Fn(&micelle_sim::eval::EvalErrors) -> f64| Series {
                label: label.into(),
                points: points.iter().map(|p| (p.0, f(&p.1))).collect(),
                colour: PALETTE[k],
            };
        let errors = Plot {
            title: format!("error against {name} (other settings: the model's)"),
            x_label: name.to_string(),
            y_label: "mm".into(),
            series: vec![
                series("n+1", 0, &|e| e.err_n1_mm),
                series("n+2", 1, &|e| e.err_n2_mm),
                series("whole-seq / 10", 2, &|e| e.whole_seq_mm / 10.0),
            ],
            log_y: false,
        };
        errors
            .render(720, 360)
            .save_png(&out.path().join(format!("{name}_error.png")))?;
        let speed = Plot {
            title: format!("ms per frame against {name}"),
            x_label: name.to_string(),
            y_label: "ms/frame".into(),
            series: vec![series("ms/frame", 0, &|e| e.ms_per_frame)],
            log_y: false,
        };
        speed
            .render(720, 360)
            .save_png(&out.path().join(format!("{name}_ms.png")))?;
    }
    let report = json!({
        "model": a.model, "data": a.data, "rk2": a.rk2, "frame_skip": a.frame_skip,
        "model_scale_gridding": net.scale_gridding, "rows": rows,
    });
    micelle_io::record::write_atomic(
        &out.path().join("sweep.json"),
        (serde_json::to_string_pretty(&report)? + "\n").as_bytes(),
    )?;
    micelle_io::record::write_atomic(&out.path().join("sweep.md"), md.as_bytes())?;
    out.finish()?;
    if a.json {
        print_json(&report);
    } else {
        print!("{md}");
        println!("wrote {}", a.out.display());
    }
    Ok(())
}
