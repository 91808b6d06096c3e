//! `micelle train --arch cconv|micelle --data DIR --out W`: trains the CConv network
//! with the 2-step loss (CCONV_SPEC §3), or the Micelle net with that loss plus the
//! scale cross-entropy (METHOD §5), on ground-truth records, checkpointing
//! atomically and resuming exactly; logs the loss to `W.loss.csv` and a PNG plot.

use super::print_json;
use crate::progress;
use anyhow::{Context, Result, bail};
use micelle_core::gridding::Criterion;
use micelle_io::plot::{PALETTE, Plot, Series};
use micelle_learn::micelle_net::MicelleNet;
use micelle_learn::net::CConvNet;
use micelle_learn::tensors::{TensorFile, write_f32};
use micelle_learn::train::{Model, TrainConfig, TrainFile, TrainState};
use serde_json::json;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Arch {
    /// The CConv network of Ummenhofer et al. 2020
    Cconv,
    /// The Micelle net (multi-scale micelles, scale head)
    Micelle,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    /// Split cells on velocity entropy and particle count (METHOD §2)
    VelocityEntropy,
    /// Split on the particle count only (the paper's Table 2 ablation)
    DensityOnly,
}

#[derive(clap::Args)]
pub struct Args {
    /// Architecture
    #[arg(long, value_enum, default_value = "cconv")]
    arch: Arch,
    /// Ground-truth records (its train/ subfolder if there is one)
    #[arg(long)]
    data: PathBuf,
    /// Output model (.safetensors); W.ckpt.safetensors, W.loss.csv and W.loss.png beside it
    #[arg(long)]
    out: PathBuf,
    /// Iterations (batches)
    #[arg(long, default_value_t = 1000)]
    iterations: u64,
    /// Samples per batch
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Base learning rate (halved at 50, 60, 70, 80, 90 % of the iterations)
    #[arg(long, default_value_t = 1e-3)]
    lr: f32,
    /// Seed of the initialisation and of the sample draws
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start from these weights (fine-tuning) instead of a random initialisation;
    /// for --arch micelle a CConv file starts its shared layers
    #[arg(long)]
    init: Option<PathBuf>,
    /// Frames between a sample's frames; the model's time step is stride / 50 s
    /// (2: the "Euler 2Δt" ablation)
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Micelle net: how the octree splits cells (training micelles and labels)
    #[arg(long, value_enum, default_value = "velocity-entropy")]
    split: Split,
    /// Iterations between checkpoints
    #[arg(long, default_value_t = 25)]
    checkpoint_every: u64,
    /// Continue from W.ckpt.safetensors
    #[arg(long)]
    resume: bool,
    /// Stop (with a checkpoint) after this many iterations in this invocation; resume later
    #[arg(long)]
    stop_after: Option<u64>,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let stem = out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("model")
        .trim_end_matches(".safetensors");
    out.with_file_name(format!("{stem}{suffix}"))
}

/// Training files of a data folder.
pub fn load_train_files(data: &Path) -> Result<Vec<TrainFile>> {
    let dir = if data.join("train").is_dir() {
        data.join("train")
    } else {
        data.to_owned()
    };
    let paths = micelle_io::record::record_files(&dir).map_err(anyhow::Error::msg)?;
    if paths.is_empty() {
        bail!("{}: no record files to train on", dir.display());
    }
    let mut files = Vec::new();
    for p in paths {
        let frames = micelle_io::read_record(&p)?;
        let b = frames[0]
            .boundary
            .clone()
            .with_context(|| format!("{}: first frame has no box", p.display()))?;
        if frames.iter().any(|f| f.pos.len() != frames[0].pos.len()) {
            bail!("{}: the particle count changes between frames", p.display());
        }
        files.push(TrainFile {
            pos: frames.iter().map(|f| f.pos.clone()).collect(),
            vel: frames.iter().map(|f| f.vel.clone()).collect(),
            box_pos: b.pos,
            box_normals: b.normals,
        });
    }
    if files.iter().all(|f| f.windows(1) == 0) {
        bail!("{}: no file has 3 consecutive frames", dir.display());
    }
    Ok(files)
}

/// Scene seeds of a generated data folder (from its `<scene>.info.json` files).
fn data_seeds(data: &Path) -> Vec<u64> {
    let dir = if data.join("train").is_dir() {
        data.join("train")
    } else {
        data.to_owned()
    };
    let mut seeds: Vec<u64> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".info.json"))
        .filter_map(|e| std::fs::read_to_string(e.path()).ok())
        .filter_map(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .filter_map(|v| v["seed"].as_u64())
        .collect();
    seeds.sort_unstable();
    seeds
}

fn git_commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned())
        .unwrap_or_else(|| "unknown".into())
}

fn save<M: Model>(
    path: &Path,
    st: &TrainState<M>,
    with_optimizer: bool,
    meta: &BTreeMap<String, String>,
) -> Result<()> {
    let mut m = meta.clone();
    m.insert("iteration".into(), st.iteration.to_string());
    m.insert("adam_t".into(), st.adam.t.to_string());
    m.extend(st.net.metadata());
    write_f32(path, &st.tensors(with_optimizer), m).map_err(anyhow::Error::msg)
}

/// One logged iteration: (iteration, loss, lr, seconds, scale cross-entropy part).
type Row = (u64, f64, f32, f64, f64);

fn write_log(csv: &Path, png: &Path, rows: &[Row]) -> Result<()> {
    let mut text = String::from("iteration,loss,lr,seconds,scale_loss\n");
    for (i, l, lr, s, c) in rows {
        text.push_str(&format!("{i},{l},{lr},{s},{c}\n"));
    }
    micelle_io::record::write_atomic(csv, text.as_bytes())?;
    let plot = Plot {
        title: "training loss (128 x 2-step loss [+ scale cross-entropy])".into(),
        x_label: "iteration".into(),
        y_label: "loss".into(),
        series: std::iter::once(Series {
            label: "loss".into(),
            points: rows.iter().map(|r| (r.0 as f64, r.1)).collect(),
            colour: PALETTE[0],
        })
        .chain(rows.iter().any(|r| r.4 > 0.0).then(|| Series {
            label: "scale cross-entropy part".into(),
            points: rows.iter().map(|r| (r.0 as f64, r.4)).collect(),
            colour: PALETTE[1],
        }))
        .collect(),
        log_y: true,
    };
    plot.render(720, 360)
        .save_png(png)
        .map_err(anyhow::Error::msg)
}

pub fn run(a: Args) -> Result<()> {
    if a.stride == 0 {
        bail!("--stride must be positive");
    }
    match a.arch {
        Arch::Cconv => {
            if a.stride != 1 {
                bail!("--stride is implemented for --arch micelle only");
            }
            let init = match &a.init {
                Some(p) => super::eval::load_cconv(p)?,
                None => CConvNet::init(a.seed),
            };
            train(a, init)
        }
        Arch::Micelle => {
            let mut init = match &a.init {
                Some(p) => match super::eval::load_model(p)? {
                    super::eval::LoadedModel::Micelle(m) => m,
                    super::eval::LoadedModel::Cconv(c) => MicelleNet::from_cconv(&c, a.seed),
                },
                None => MicelleNet::init(a.seed),
            };
            init.dt = micelle_learn::micelle_net::FRAME_DT * a.stride as f32;
            init.gridding.criterion = match a.split {
                Split::VelocityEntropy => Criterion::VelocityEntropy,
                Split::DensityOnly => Criterion::DensityOnly,
            };
            train(a, init)
        }
    }
}

fn train<M: Model>(a: Args, init: M) -> Result<()> {
    if a.iterations == 0 || a.batch == 0 {
        bail!("--iterations and --batch must be positive");
    }
    let files = load_train_files(&a.data)?;
    let windows: usize = files.iter().map(|f| f.windows(a.stride)).sum();
    if windows == 0 {
        bail!(
            "{}: no file has frames t, t+{}, t+{}",
            a.data.display(),
            a.stride,
            2 * a.stride
        );
    }
    let cfg = TrainConfig {
        iterations: a.iterations,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
        random_rotation: true,
        stride: a.stride,
    };
    let (ckpt, csv, png) = (
        sibling(&a.out, ".ckpt.safetensors"),
        sibling(&a.out, ".loss.csv"),
        sibling(&a.out, ".loss.png"),
    );
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        super::create_dir(dir)?;
    }
    let init_desc = a
        .init
        .as_ref()
        .map(|p| format!("fine-tuned from {}", p.display()))
        .unwrap_or_else(|| format!("random initialisation, seed {}", a.seed));
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_owned(), M::ARCH.to_owned());
    meta.extend(init.metadata());
    meta.insert("config".to_owned(), serde_json::to_string(&cfg)?);
    meta.insert("data".to_owned(), a.data.display().to_string());
    meta.insert("init".to_owned(), init_desc.clone());
    let mut rows: Vec<Row> = Vec::new();
    let mut st = if ckpt.is_file() {
        if !a.resume {
            bail!(
                "{}: a checkpoint exists; pass --resume to continue it or remove it to start over",
                ckpt.display()
            );
        }
        let file = TensorFile::read(&ckpt).map_err(anyhow::Error::msg)?;
        if file.metadata.get("config") != meta.get("config")
            || file.metadata.get("micelle") != meta.get("micelle")
        {
            bail!(
                "{}: checkpoint was made with other settings ({})",
                ckpt.display(),
                file.metadata.get("config").cloned().unwrap_or_default()
            );
        }
        let st = TrainState::<M>::from_checkpoint(&file)
            .map_err(|e| anyhow::anyhow!("{}: {e}", ckpt.display()))?;
        if let Ok(text) = std::fs::read_to_string(&csv) {
            for line in text.lines().skip(1) {
                let v: Vec<&str> = line.split(',').collect();
                if let (Some(i), Some(l), Some(lr), Some(s)) =
                    (v.first(), v.get(1), v.get(2), v.get(3))
                    && let (Ok(i), Ok(l), Ok(lr), Ok(s)) = (
                        i.parse::<u64>(),
                        l.parse::<f64>(),
                        lr.parse::<f32>(),
                        s.parse::<f64>(),
                    )
                    && i <= st.iteration
                {
                    let c = v.get(4).and_then(|c| c.parse::<f64>().ok()).unwrap_or(0.0);
                    rows.push((i, l, lr, s, c));
                }
            }
        }
        st
    } else {
        TrainState::new(init)
    };
    let start_it = st.iteration;
    let bar = progress::bar(a.iterations, "train", a.json);
    bar.set_position(start_it);
    let t0 = Instant::now();
    let offset = rows.last().map(|r| r.3).unwrap_or(0.0);
    let stop_at = a
        .stop_after
        .map_or(a.iterations, |k| (start_it + k).min(a.iterations));
    while st.iteration < stop_at {
        let lr = a.lr * micelle_learn::train::lr_factor(st.iteration, a.iterations);
        let parts = st.iterate(&files, &cfg);
        let loss = parts.total();
        if !loss.is_finite() {
            save(&ckpt, &st, true, &meta)?;
            bail!(
                "iteration {}: the loss is not finite ({loss}); checkpoint kept at {}",
                st.iteration,
                ckpt.display()
            );
        }
        rows.push((
            st.iteration,
            loss,
            lr,
            offset + t0.elapsed().as_secs_f64(),
            parts.scale,
        ));
        bar.set_message(format!("{loss:.4}"));
        bar.inc(1);
        if st.iteration.is_multiple_of(a.checkpoint_every) || st.iteration == stop_at {
            save(&ckpt, &st, true, &meta)?;
            write_log(&csv, &png, &rows)?;
        }
    }
    bar.finish_and_clear();
    if st.iteration < a.iterations {
        if a.json {
            print_json(
                &json!({ "checkpoint": ckpt, "iteration": st.iteration, "iterations": a.iterations }),
            );
        } else {
            println!(
                "stopped at iteration {} of {}; checkpoint {} (continue with --resume)",
                st.iteration,
                a.iterations,
                ckpt.display()
            );
        }
        return Ok(());
    }
    let tail = &rows[rows.len().saturating_sub(10)..];
    let final_loss = tail.iter().map(|r| r.1).sum::<f64>() / tail.len().max(1) as f64;
    let secs = rows.last().map(|r| r.3).unwrap_or(0.0);
    let recipe = json!({
        "data": a.data, "data_seeds": data_seeds(&a.data), "train_files": files.len(), "windows": windows,
        "stride": a.stride, "iterations": a.iterations, "batch": a.batch,
        "lr": a.lr, "seed": a.seed, "init": init_desc, "final_loss_mean_last10": final_loss, "seconds": secs,
        "seconds_per_iteration": secs / a.iterations as f64, "commit": git_commit(),
        "budget_vs_paper": format!("{} x {} vs 50000 x 16", a.iterations, a.batch),
    });
    meta.insert("recipe".to_owned(), recipe.to_string());
    save(&a.out, &st, false, &meta)?;
    write_log(&csv, &png, &rows)?;
    if a.json {
        print_json(&json!({ "out": a.out, "recipe": recipe, "resumed_from": start_it }));
    } else {
        println!(
            "trained {} iterations x batch {} ({} windows from {} files) in {:.0} s ({:.2} s/iteration); final loss {final_loss:.4}",
            a.iterations,
            a.batch,
            windows,
            files.len(),
            secs,
            secs / a.iterations as f64
        );
        println!(
            "  wrote {} (log {}, plot {}, checkpoint {})",
            a.out.display(),
            csv.display(),
            png.display(),
            ckpt.display()
        );
    }
    Ok(())
}
