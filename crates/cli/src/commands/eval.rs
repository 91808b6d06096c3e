//! `micelle eval --model W --data DIR`: n+1, n+2 and whole-sequence errors of a
//! learned model on ground-truth records (docs/cconv_spec.md §5), and its speed.

use super::{RolloutFlags, print_json};
use crate::progress;
use anyhow::Result;
use micelle_core::GroundTruth;
use micelle_io::rollout::{Grouping, load_ground_truth, split_dir};
use micelle_sim::Model;
use micelle_sim::eval::{EvalReport, Scoring, evaluate};
use serde_json::json;
use std::path::{Path, PathBuf};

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

/// Evaluates a model with the rollout options of `flags` on `scenes`.
pub fn evaluate_model(
    model: &Model,
    flags: &RolloutFlags,
    scenes: &[GroundTruth],
    scoring: &Scoring,
) -> Result<EvalReport> {
    let opts = flags.options();
    Ok(evaluate(
        &mut |walls| opts.simulator(model, walls),
        scenes,
        scoring,
    )?)
}

/// How a model's errors on `data` are scored: the frame rate and scale its
/// info files record (or the model's frame and 1), `scale` if given. A model
/// trained at another frame rate than the records' is refused: its steps
/// would not be their frames.
pub fn scoring(
    model: &Model,
    model_path: &Path,
    data: &Path,
    frame_skip: usize,
    scale: Option<f64>,
) -> Result<Scoring> {
    let dir = split_dir(data, "valid");
    let recipe = micelle_sim::generate::data_recipe(&dir)?;
    let model_fps = model.fps();
    let fps = recipe.map_or(model_fps, |r| r.fps);
    if !micelle_sim::model::same_frame_rate(fps, model_fps) {
        anyhow::bail!(
            "{}: a model of {model_fps:.3} fps frames, but the records of {} are at {fps} fps",
            model_path.display(),
            dir.display()
        );
    }
    let scale = match scale {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            anyhow::bail!("--scale must be positive, not {s}")
        }
        Some(s) => s,
        None => recipe.map_or(1.0, |r| r.dataset.eval_scale()),
    };
    Ok(Scoring {
        frame_skip,
        scale,
        fps,
    })
}

/// Ground-truth scenes of a data folder (its valid/ subfolder if there is one).
pub fn load_scenes(data: &Path) -> Result<Vec<GroundTruth>> {
    Ok(load_ground_truth(
        &split_dir(data, "valid"),
        Grouping::Scene,
    )?)
}

pub fn run(a: Args) -> Result<()> {
    let model = Model::load(&a.model)?;
    super::refuse_form_for_bundle(&model, &a.model, a.micelle.form_flag())?;
    let ignored = a.micelle.micelle_only();
    if matches!(model, Model::Cconv(_)) && !ignored.is_empty() {
        anyhow::bail!(
            "{}: a CConv model; {} only act on a Micelle model",
            a.model.display(),
            ignored.join(", ")
        );
    }
    let scenes = load_scenes(&a.data)?;
    let bar = progress::bar(0, "eval", true);
    let scoring = scoring(&model, &a.model, &a.data, a.frame_skip, a.scale)?;
    let report = evaluate_model(&model, &a.micelle, &scenes, &scoring)?;
    let stats = &report.micelle_stats;
    let scales = match (&model, a.scales) {
        (Model::Micelle(net), true) => Some(micelle_sim::scales::scale_report(
            &a.micelle.options().micelle_net(net.clone()),
            &scenes,
            a.frame_skip,
        )),
        (Model::Cconv(_), true) => anyhow::bail!(
            "{}: --scales needs a Micelle model (a CConv network has no scale head)",
            a.model.display()
        ),
        _ => None,
    };
    bar.finish_and_clear();
    let r = &report.all;
    if a.json {
        print_json(&json!({
            "model": a.model, "data": a.data, "scenes": scenes.len(), "frames": r.frames,
            "err_n1_mm": r.err_n1_mm, "err_n2_mm": r.err_n2_mm,
            "err_n1_near_walls_mm": r.err_n1_near_walls_mm, "err_n1_interior_mm": r.err_n1_interior_mm, "whole_seq_mm": r.whole_seq_mm,
            "whole_seq_dlf_mm": r.whole_seq_dlf_mm, "whole_seq_first_2s_mm": r.whole_seq_first_2s_mm,
            "whole_seq_after_2s_mm": r.whole_seq_after_2s_mm, "plausibility": report.plausibility, "scales": scales, "ms_per_frame": r.ms_per_frame, "left_box_frac": r.left_box_frac,
            "frame_skip": a.frame_skip, "scale": scoring.scale, "fps": scoring.fps, "per_scene": report.per_scene, "exploded": r.exploded,
            "arch": model.arch(),
            "micelle_stats": stats.as_ref().map(|s| json!({
                "network_calls": s.calls, "mean_micelles": s.mean_micelles(),
                "mean_particles_per_micelle": s.mean_size(), "depth_histogram": s.depth_histogram,
            })),
            "rk2": a.micelle.rk2, "rk2_paper": a.micelle.rk2_paper, "rk2_form": a.micelle.options().rk2_form, "exact_gridding": a.micelle.exact_gridding, "project": a.micelle.project, "epsilon": a.micelle.epsilon, "max_depth": a.micelle.max_depth, "max_pts": a.micelle.max_pts, "min_pts": a.micelle.min_pts, "insertion_order": a.micelle.insertion_order, "precision": a.micelle.precision.name(),
        }));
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
        for p in report.per_scene.iter().chain([r]) {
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
        for p in &report.plausibility {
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
            scenes.len(),
            r.frames,
            scoring.fps,
            r.ms_per_frame,
            if scoring.scale == 1.0 {
                String::new()
            } else {
                format!("; distances x {} (the data set's units)", scoring.scale)
            }
        );
        for (scene, k) in &r.exploded {
            println!(
                "{scene}: the rollout exploded at frame {k}; its whole-sequence error covers the frames before"
            );
        }
        if let Some(sc) = &scales {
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
        if let Some(st) = stats {
            println!(
                "micelles: {:.0} per network call, {:.1} particles per micelle, micelles per depth {:?} (over {} calls)",
                st.mean_micelles(),
                st.mean_size(),
                st.depth_histogram,
                st.calls
            );
        }
    }
    Ok(())
}
