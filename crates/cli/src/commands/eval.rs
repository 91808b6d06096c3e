//! `micelle eval --model W --data DIR`: n+1, n+2 and whole-sequence errors of a
//! learned model on ground-truth records (docs/cconv_spec.md §5), and its speed.

use super::{RolloutFlags, print_json};
use crate::progress;
use anyhow::Result;
use std::path::PathBuf;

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
    /// Multiply every distance by this before it is reported (default: the
    /// data set's, 1.1 for `generate --dataset dpi-dambreak` records, whose
    /// errors are then in FleX's metres as DLF reports them; else 1)
    #[arg(long)]
    scale: Option<f64>,
    #[command(flatten)]
    micelle: RolloutFlags,
    /// Micelle net: the scale head's confusion matrix against the next frame's
    /// exact labels, and predicted against exact micelle sizes on calm and moving frames
    #[arg(long)]
    scales: bool,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let model = a.micelle.load_model(&a.model)?;
    let bar = progress::bar(0, "eval", true);
    let e = micelle_sim::eval::evaluate_model(
        &model,
        &a.model,
        &a.data,
        &a.micelle.options(),
        a.frame_skip,
        a.scale,
        a.scales,
    )?;
    bar.finish_and_clear();
    let r = &e.all;
    if a.json {
        // Through a JSON value: its keys in order, as the summaries before.
        print_json(&serde_json::to_value(&e)?);
    } else {
        println!(
            "{:<12} {:>10} {:>12} {:>12} {:>10} {:>14} {:>12} {:>12} {:>14} {:>10}",
            "scene",
            "n+1 mm",
            "walls mm",
            "inner mm",
            "n+2 mm",
            "whole-seq mm",
            "<= 2 s mm",
            "> 2 s mm",
            "DLF-var mm",
            "left box"
        );
        for p in e.per_scene.iter().chain([r]) {
            println!(
                "{:<12} {:>10.3} {:>12.3} {:>12.3} {:>10.3} {:>14.2} {:>12.2} {:>12.2} {:>14.2} {:>10.4}",
                p.scene,
                p.err_n1_mm,
                p.err_n1_near_walls_mm,
                p.err_n1_interior_mm,
                p.err_n2_mm,
                p.whole_seq_mm,
                p.whole_seq_first_2s_mm,
                p.whole_seq_after_2s_mm,
                p.whole_seq_dlf_mm,
                p.left_box_frac
            );
        }
        println!(
            "{:<12} {:>22} {:>22} {:>22} {:>18}",
            "plausibility",
            "KE last 1 s J/kg",
            "height final m",
            "compression last 1 s",
            "outside max"
        );
        println!(
            "{:<12} {:>22} {:>22} {:>22} {:>18}",
            "", "model / truth", "model / truth", "model / truth %", "model / truth"
        );
        for p in &e.plausibility {
            let (m, t) = (&p.rollout, &p.ground_truth);
            println!(
                "{:<12} {:>22} {:>22} {:>22} {:>18}",
                p.scene,
                format!(
                    "{:.4} / {:.4}",
                    m.kinetic_energy_late, t.kinetic_energy_late
                ),
                format!("{:.3} / {:.3}", m.height_final_m, t.height_final_m),
                format!(
                    "{:.3} / {:.3}",
                    m.compression_late_pct, t.compression_late_pct
                ),
                format!("{} / {}", m.outside_max, t.outside_max)
            );
        }
        println!(
            "{} scenes, {} frames at {} fps, {:.1} ms per model step{}",
            e.scenes,
            r.frames,
            e.fps,
            r.ms_per_frame,
            if e.scale == 1.0 {
                String::new()
            } else {
                format!("; distances x {} (the data set's units)", e.scale)
            }
        );
        for (scene, k) in &r.exploded {
            println!(
                "{scene}: the rollout exploded at frame {k}; its whole-sequence error covers the frames before"
            );
        }
        if let Some(sc) = &e.scales {
            println!(
                "scale head: {:.1} % of the particles get the next frame's exact label; rows exact, columns predicted:",
                100.0 * sc.accuracy
            );
            for (d, row) in sc.confusion.iter().enumerate() {
                if row.iter().any(|&n| n > 0) || sc.confusion.iter().any(|r| r[d] > 0) {
                    let cells: Vec<String> = row.iter().map(|n| format!("{n:>8}")).collect();
                    println!("  {d:>2} {}", cells.join(""));
                }
            }
            for (name, m) in [("calm", &sc.calm), ("moving", &sc.moving)] {
                println!(
                    "  {name} frames ({}): {:.1} particles per micelle predicted, {:.1} exact",
                    m.frames, m.predicted_particles_per_micelle, m.exact_particles_per_micelle
                );
            }
        }
        if let Some(st) = &e.micelle_stats {
            println!(
                "micelles: {:.0} per network call, {:.1} particles per micelle, micelles per depth {:?} (over {} calls)",
                st.mean_micelles,
                st.mean_particles_per_micelle,
                st.depth_histogram,
                st.network_calls
            );
        }
    }
    Ok(())
}
