//! A training run on disk: the ground truth of a data folder, the model file
//! `W`, its checkpoint `W.ckpt.safetensors` (atomic, every few iterations, exact
//! resume), the loss log `W.loss.csv` with its plot `W.loss.png`, and the recipe
//! kept in the finished model's metadata. The iterations themselves are
//! `micelle_learn::train` (one trainer for both networks).

use crate::SimError;
use crate::generate::data_seeds;
use crate::rollout::Progress;
use micelle_core::GroundTruth;
use micelle_io::plot::{PALETTE, Plot, Series};
use micelle_io::rollout::{Grouping, load_ground_truth, split_dir};
use micelle_learn::bf16::Precision;
use micelle_learn::train::{LossLog, LossRow, TrainConfig, TrainState, Trainable, lr_factor};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A run's files and settings.
#[derive(Clone, Debug)]
pub struct TrainRun {
    /// Ground-truth records (its train/ subfolder if there is one).
    pub data: PathBuf,
    /// More record folders trained on beside `data` (on-policy data).
    pub extra_data: Vec<PathBuf>,
    /// How many times each of their files is listed among the training files.
    pub extra_repeat: usize,
    /// The model file to write.
    pub out: PathBuf,
    /// Iterations, batch, learning rate, seed, stride.
    pub config: TrainConfig,
    /// Iterations between checkpoints.
    pub checkpoint_every: u64,
    /// Continue from the checkpoint.
    pub resume: bool,
    /// Stop (with a checkpoint) after this many iterations of this invocation.
    pub stop_after: Option<u64>,
    /// Where the weights started ("random initialisation, seed 0", ...).
    pub init: String,
}

/// The recipe kept in a finished model's `recipe` metadata.
#[derive(Clone, Debug, Serialize)]
pub struct Recipe {
    /// Data folder.
    pub data: PathBuf,
    /// Its scenes' seeds.
    pub data_seeds: Vec<u64>,
    /// More record folders trained on beside it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub extra_data: Vec<PathBuf>,
    /// How many times their files are listed (their windows' weight).
    pub extra_repeat: usize,
    /// Record files trained on.
    pub train_files: usize,
    /// Sample windows in them.
    pub windows: usize,
    /// Frames between a sample's frames.
    pub stride: usize,
    /// Iterations.
    pub iterations: u64,
    /// Batch.
    pub batch: usize,
    /// Base learning rate.
    pub lr: f32,
    /// Seed.
    pub seed: u64,
    /// Random-walk input noise σ (m).
    pub input_noise: f32,
    /// Arithmetic of the conv GEMMs.
    pub precision: Precision,
    /// Where the weights started.
    pub init: String,
    /// Mean loss of the last 10 iterations.
    pub final_loss_mean_last10: f64,
    /// Seconds of training (over resumes).
    pub seconds: f64,
    /// Seconds per iteration.
    pub seconds_per_iteration: f64,
    /// Commit of the code.
    pub commit: String,
    /// The budget against the paper's.
    pub budget_vs_paper: String,
}

/// How a run ended.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum TrainOutcome {
    /// Stopped early (`stop_after`); resume from the checkpoint.
    Stopped {
        /// The checkpoint.
        checkpoint: PathBuf,
        /// Iterations done.
        iteration: u64,
        /// Iterations of the run.
        iterations: u64,
    },
    /// The model is written.
    Finished {
        /// The model file.
        out: PathBuf,
        /// Its recipe.
        recipe: Box<Recipe>,
        /// Iteration the run resumed from (0: a fresh run).
        resumed_from: u64,
        /// The checkpoint, loss log and plot beside it.
        checkpoint: PathBuf,
        /// The loss log.
        log: PathBuf,
        /// Its plot.
        plot: PathBuf,
    },
}

/// `W` with `.safetensors` replaced by `suffix`.
pub fn sibling(out: &Path, suffix: &str) -> PathBuf {
    let stem = out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("model")
        .trim_end_matches(".safetensors");
    out.with_file_name(format!("{stem}{suffix}"))
}

/// The training files of a data folder, one sequence per record file; some
/// must hold `k` frames after a frame t at `stride` (2, or 4 for a bundled net).
pub fn load_train_files(
    data: &Path,
    stride: usize,
    k: usize,
) -> Result<Vec<GroundTruth>, SimError> {
    let dir = split_dir(data, "train");
    let files = load_ground_truth(&dir, Grouping::File)?;
    if files.iter().all(|f| f.windows(stride, k) == 0) {
        return Err(SimError::Input(format!(
            "{}: no file has frames t, t+{stride}, …, t+{}",
            dir.display(),
            k * stride
        )));
    }
    Ok(files)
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

fn write_log(csv: &Path, png: &Path, log: &LossLog) -> Result<(), SimError> {
    micelle_io::record::write_atomic(csv, log.to_csv().as_bytes())?;
    let rows = &log.rows;
    let series = std::iter::once(loss_series("loss", log, |r| r.loss, 0))
        .chain(
            rows.iter()
                .any(|r| r.scale_loss > 0.0)
                .then(|| loss_series("scale cross-entropy part", log, |r| r.scale_loss, 1)),
        )
        .collect();
    Ok(loss_plot(series).render(720, 360).save_png(png)?)
}

fn loss_series(label: &str, log: &LossLog, y: impl Fn(&LossRow) -> f64, colour: usize) -> Series {
    Series {
        label: label.into(),
        points: log
            .rows
            .iter()
            .map(|r| (r.iteration as f64, y(r)))
            .collect(),
        colour: PALETTE[colour % PALETTE.len()],
    }
}

fn loss_plot(series: Vec<Series>) -> Plot {
    Plot {
        title: "training loss (128 x unrolled position loss [+ scale cross-entropy])".into(),
        x_label: "iteration".into(),
        y_label: "loss".into(),
        series,
        log_y: true,
    }
}

/// The loss curves of several runs in one plot (`micelle plot-loss`), each
/// log's total loss labelled; a log that cannot be read is an error naming it.
pub fn plot_losses(logs: &[(String, PathBuf)], png: &Path) -> Result<(), SimError> {
    let mut series = Vec::new();
    for (k, (label, csv)) in logs.iter().enumerate() {
        let log = LossLog::read(csv, u64::MAX).map_err(|e| e.in_file(csv))?;
        if log.rows.is_empty() {
            return Err(SimError::Input(format!("{}: no loss rows", csv.display())));
        }
        series.push(loss_series(label, &log, |r| r.loss, k));
    }
    Ok(loss_plot(series).render(720, 360).save_png(png)?)
}

/// Trains `init` (or resumes its checkpoint) as `run` says, on `files`.
pub fn train<M: Trainable>(
    run: &TrainRun,
    init: M,
    files: &[GroundTruth],
    progress: &dyn Progress,
) -> Result<TrainOutcome, SimError> {
    let cfg = run.config;
    if cfg.iterations == 0 || cfg.batch == 0 {
        return Err(SimError::Input(
            "--iterations and --batch must be positive".into(),
        ));
    }
    if cfg.precision == Precision::Bf16 && Precision::fastest() != Precision::Bf16 {
        // Without the tile unit bf16 rounds the inputs in software for the same
        // f32 products, so it is slower than f32 (measured in
        // docs/training/speed.md).
        progress.warn(
            "--precision bf16 without AMX: the inputs are rounded in software for f32 products, so this trains slower than f32 on this CPU",
        );
    }
    let windows: usize = files
        .iter()
        .map(|f| f.windows(cfg.stride, init.unroll_frames()))
        .sum();
    let (ckpt, csv, png) = (
        sibling(&run.out, ".ckpt.safetensors"),
        sibling(&run.out, ".loss.csv"),
        sibling(&run.out, ".loss.png"),
    );
    if let Some(dir) = run.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| SimError::file(dir, e))?;
    }
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_owned(), M::ARCH.to_owned());
    meta.insert("format".to_owned(), crate::model::MODEL_FORMAT.to_string());
    meta.extend(init.metadata());
    meta.insert(
        "config".to_owned(),
        serde_json::to_string(&cfg).expect("a config serialises"),
    );
    meta.insert("data".to_owned(), run.data.display().to_string());
    if !run.extra_data.is_empty() {
        let extra: Vec<String> = run
            .extra_data
            .iter()
            .map(|d| d.display().to_string())
            .collect();
        meta.insert(
            "extra_data".to_owned(),
            format!(
                "{} (each file listed {} times)",
                extra.join(", "),
                run.extra_repeat
            ),
        );
    }
    meta.insert("init".to_owned(), run.init.clone());
    let (mut st, mut log) = if ckpt.is_file() {
        if !run.resume {
            return Err(SimError::Input(format!(
                "{}: a checkpoint exists; pass --resume to continue it or remove it to start over",
                ckpt.display()
            )));
        }
        let st = TrainState::<M>::resume(&ckpt, &meta, &["config", "micelle"])?;
        let log = LossLog::read(&csv, st.iteration).map_err(|e| e.in_file(&csv))?;
        (st, log)
    } else if run.resume {
        return Err(SimError::Input(format!(
            "{}: no checkpoint to resume (--resume); start without it",
            ckpt.display()
        )));
    } else {
        (TrainState::new(init), LossLog::default())
    };
    let start_it = st.iteration;
    progress.advance(start_it);
    let t0 = Instant::now();
    let offset = log.rows.last().map(|r| r.seconds).unwrap_or(0.0);
    let stop_at = run
        .stop_after
        .map_or(cfg.iterations, |k| (start_it + k).min(cfg.iterations));
    while st.iteration < stop_at {
        let lr = cfg.lr * lr_factor(st.iteration, cfg.iterations);
        let parts = st.iterate(files, &cfg);
        let loss = parts.total();
        if !loss.is_finite() {
            st.save(&ckpt, true, &meta)?;
            return Err(SimError::Input(format!(
                "iteration {}: the loss is not finite ({loss}); checkpoint kept at {}",
                st.iteration,
                ckpt.display()
            )));
        }
        log.rows.push(LossRow {
            iteration: st.iteration,
            loss,
            lr,
            seconds: offset + t0.elapsed().as_secs_f64(),
            scale_loss: parts.scale,
        });
        progress.message(&format!("{loss:.4}"));
        progress.advance(1);
        if st.iteration.is_multiple_of(run.checkpoint_every.max(1)) || st.iteration == stop_at {
            st.save(&ckpt, true, &meta)?;
            write_log(&csv, &png, &log)?;
        }
    }
    if st.iteration < cfg.iterations {
        return Ok(TrainOutcome::Stopped {
            checkpoint: ckpt,
            iteration: st.iteration,
            iterations: cfg.iterations,
        });
    }
    let secs = log.rows.last().map(|r| r.seconds).unwrap_or(0.0);
    let recipe = Recipe {
        data: run.data.clone(),
        data_seeds: data_seeds(&split_dir(&run.data, "train")),
        extra_data: run.extra_data.clone(),
        extra_repeat: run.extra_repeat,
        train_files: files.len(),
        windows,
        stride: cfg.stride,
        iterations: cfg.iterations,
        batch: cfg.batch,
        lr: cfg.lr,
        seed: cfg.seed,
        input_noise: cfg.input_noise,
        precision: cfg.precision,
        init: run.init.clone(),
        final_loss_mean_last10: log.tail_mean(10),
        seconds: secs,
        seconds_per_iteration: secs / cfg.iterations as f64,
        commit: git_commit(),
        budget_vs_paper: format!("{} x {} vs 50000 x 16", cfg.iterations, cfg.batch),
    };
    meta.insert(
        "recipe".to_owned(),
        serde_json::to_string(&recipe).expect("a recipe serialises"),
    );
    st.save(&run.out, false, &meta)?;
    write_log(&csv, &png, &log)?;
    Ok(TrainOutcome::Finished {
        out: run.out.clone(),
        recipe: Box::new(recipe),
        resumed_from: start_it,
        checkpoint: ckpt,
        log: csv,
        plot: png,
    })
}
