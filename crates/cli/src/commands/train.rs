//! `micelle train --arch cconv|micelle --data DIR --out W`: trains the CConv network
//! with the 2-step loss, or the Micelle net with that loss (a bundled one: two calls of two frames) plus the scale
//! cross-entropy, on ground-truth records (`micelle_sim::training`), checkpointing
//! atomically and resuming exactly; logs the loss to `W.loss.csv` and a PNG plot.

use super::print_json;
use crate::progress::{self, Bar};
use anyhow::{Result, bail};
use micelle_core::gridding::Criterion;
use micelle_learn::micelle_net::{FluidConv0, Rk2Form, TrainMicelles};
use micelle_learn::train::{TrainConfig, Trainable};
use micelle_learn::{CConvNet, MicelleNet};
use micelle_sim::Model;
use micelle_sim::training::{TrainOutcome, TrainRun, load_train_files, train};
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Arch {
    /// The CConv network of Ummenhofer et al. 2020
    Cconv,
    /// The Micelle net (multi-scale micelles, scale head)
    Micelle,
    /// CConv's network with SplineCNN's convolutions (B-splines of degree 1, 4³ cells; docs/baselines.md)
    Splinecnn,
    /// CConv's network with SplineCNN's convolutions of degree 3 (4³ cells)
    Splinecnn3,
    /// CConv's network with KPConv's rigid convolutions (15 kernel points from --seed)
    Kpconv,
    /// CConv's network with SPNets' ConvSP (3³ SPH cells)
    Convsp,
    /// CConv's network with PCNN's parametric convolutions (kernel MLPs 3 → 32 → 32 from --seed)
    Pcnn,
    /// DPI-Nets (Li et al. 2019): its graph network, normaliser and one-step velocity loss
    Dpi,
}

impl Arch {
    /// The basis of a CConv-network architecture; `None` for the Micelle net.
    fn basis(self, seed: u64) -> Option<micelle_learn::net_basis::NetBasis> {
        let name = match self {
            Arch::Micelle | Arch::Dpi => return None,
            Arch::Cconv => "cconv",
            Arch::Splinecnn => "splinecnn",
            Arch::Splinecnn3 => "splinecnn3",
            Arch::Kpconv => "kpconv",
            Arch::Convsp => "convsp",
            Arch::Pcnn => "pcnn",
        };
        micelle_learn::net_basis::NetBasis::of_arch(name, seed)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    /// Split cells on velocity entropy and particle count (docs/method.md §2)
    VelocityEntropy,
    /// Split on the particle count only (the paper's Table 2 ablation)
    DensityOnly,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TrainMicellesArg {
    /// Step 2 on the gridding of step 1's predicted scales (docs/method.md §5)
    Predicted,
    /// Both steps on the exact velocity-entropy gridding
    Exact,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FluidConv0Arg {
    /// At the micelles' gravity centres (docs/method.md §4, the paper)
    Micelle,
    /// At every particle over its fluid neighbours, as CConv's conv0_fluid
    Particle,
}

#[derive(clap::Args)]
pub struct Args {
    /// Architecture
    #[arg(long, value_enum, default_value = "cconv")]
    arch: Arch,
    /// Ground-truth records (its train/ subfolder if there is one)
    #[arg(long)]
    data: PathBuf,
    /// More training records, drawn from beside --data's (each window equally
    /// likely): e.g. on-policy data from `micelle onpolicy`; repeatable
    #[arg(long)]
    extra_data: Vec<PathBuf>,
    /// Each window of --extra-data is drawn this many times as often as a
    /// window of --data (its files are listed this many times)
    #[arg(long, default_value_t = 1)]
    extra_repeat: usize,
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
    /// Micelle net: how the octree splits cells (training micelles and labels;
    /// velocity-entropy for a new model, a model given by --init keeps its own
    /// unless this is given)
    #[arg(long, value_enum)]
    split: Option<Split>,
    /// Micelle net: the octree's root (a model given by --init keeps its own
    /// unless this is given)
    #[arg(long, value_enum)]
    root: Option<super::RootArg>,
    /// Micelle net: the micelles of the second unrolled step: the gridding of
    /// step 1's predicted scales, as inference, or the exact gridding (a model
    /// given by --init keeps its own unless this is given)
    #[arg(long, value_enum)]
    train_micelles: Option<TrainMicellesArg>,
    /// Micelle net: where layer 0's fluid conv runs: at the micelles (the
    /// paper) or at every particle over its neighbours, as CConv's (a model
    /// given by --init keeps its own unless this is given)
    #[arg(long, value_enum)]
    fluid_conv0: Option<FluidConv0Arg>,
    /// Micelle net: filter radius (m) of layer 0's particle-level fluid conv
    /// (CConv's 0.1125 if never given; a model given by --init keeps its own
    /// unless this is given)
    #[arg(long, value_parser = radius)]
    fluid_conv0_radius: Option<f32>,
    /// Micelle net: divide each micelle's conv sum by its members' window
    /// weight (a model given by --init keeps its own setting unless this is given)
    #[arg(long)]
    normalize_micelles: Option<bool>,
    /// Micelle net: margin of the mean-scale rule of the gridding from predicted
    /// scales, in training's second step and in the model's inference (0: the
    /// paper's rule; a model given by --init keeps its own unless this is given)
    #[arg(long, value_parser = super::margin)]
    mean_margin: Option<f32>,
    /// Micelle net: a second position output that corrects NN-RK2's skipped
    /// frame in this form, zero at the start (NN-RK2 exactly), trained in the
    /// two-frames-per-call loop (docs/method.md §7, "Bundled"); a model given
    /// by --init keeps its own
    #[arg(long, value_enum)]
    bundle: Option<super::Rk2Arg>,
    /// Frame rate of the data (the model's time step is stride / fps); default:
    /// what the data's info files record (60 for `generate --dataset
    /// dpi-dambreak`), else 50
    #[arg(long)]
    fps: Option<f64>,
    /// Gravity of the network's explicit step as X,Y,Z (m/s²; default: the
    /// --init model's, else 0,-9.81,0; DLF's DamBreak: 0,-8.91818181818182,0)
    #[arg(long, value_parser = super::parse_gravity, allow_hyphen_values = true)]
    gravity: Option<[f32; 3]>,
    /// Train on the samples as they are, without DLF's random rotation about y
    /// (DLF's DamBreak configuration: the box is not square)
    #[arg(long)]
    no_random_rotation: bool,
    /// Micelle net: the most particles a micelle holds (cells with more always
    /// split), in training's griddings and in the model's inference (default
    /// 100; the paper's DamBreak setting: 64; a model given by --init keeps its
    /// own unless this is given)
    #[arg(long)]
    max_pts: Option<usize>,
    /// Standard deviation (m) of the random-walk noise on each sample's input
    /// frame (x += δ, v += δ/dt; 0: none)
    #[arg(long, default_value_t = 0.0)]
    input_noise: f32,
    /// Arithmetic of the conv GEMMs, forward and backward: f32 (exact) or bf16
    /// inputs with f32 sums (on AMX where present; elsewhere slower than f32)
    #[arg(long, default_value = "f32")]
    precision: micelle_learn::bf16::Precision,
    /// Round Adam's moments to bf16 every N iterations (0: never), so that a
    /// checkpoint taken then is exact at two thirds of the size (small enough to commit)
    #[arg(long, default_value_t = 0)]
    bf16_moments_every: u64,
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

/// A filter radius in metres: finite, positive and at most CConv's.
fn radius(s: &str) -> std::result::Result<f32, String> {
    use micelle_learn::cconv::geometry::{DLF_EXTENT, radius_of_extent};
    let max = radius_of_extent(DLF_EXTENT);
    match s.parse::<f32>() {
        Ok(r) if r.is_finite() && r > 0.0 && r <= max => Ok(r),
        _ => Err(format!("a radius in metres in (0, {max}], not {s:?}")),
    }
}

/// The data's frame interval: --fps, checked against what the data's info
/// files record, or theirs, or 1/50 s.
fn frame_dt(a: &Args) -> Result<f32> {
    let dir = micelle_io::rollout::split_dir(&a.data, "train");
    let recorded = micelle_sim::generate::data_recipe(&dir)?.map(|r| r.fps);
    let fps = match (a.fps, recorded) {
        (Some(f), _) if !(f.is_finite() && f > 0.0) => bail!("--fps must be positive, not {f}"),
        (Some(f), Some(r)) if f != r => bail!(
            "{}: its records are at {r} fps, not the --fps {f} given",
            dir.display()
        ),
        (Some(f), _) => f,
        (None, Some(r)) => r,
        (None, None) => 1.0 / f64::from(micelle_learn::FRAME_DT),
    };
    Ok((1.0 / fps) as f32)
}

pub fn run(a: Args) -> Result<()> {
    if a.stride == 0 {
        bail!("--stride must be positive");
    }
    if a.max_pts == Some(0) {
        bail!("--max-pts must be positive");
    }
    let frame_dt = frame_dt(&a)?;
    match a.arch {
        Arch::Cconv
        | Arch::Splinecnn
        | Arch::Splinecnn3
        | Arch::Kpconv
        | Arch::Convsp
        | Arch::Pcnn => {
            let basis = a.arch.basis(a.seed).expect("a CConv-network architecture");
            refuse_micelle_only(&a)?;
            let mut init = match &a.init {
                Some(p) => Model::load_cconv(p)?,
                None => CConvNet::init_in(basis.clone(), a.seed),
            };
            if init.basis.name() != basis.name() {
                bail!(
                    "{}: a {} network, not --arch {}",
                    a.init.as_deref().unwrap_or(Path::new("")).display(),
                    init.basis.name(),
                    basis.name()
                );
            }
            init.dt = frame_dt;
            if let Some(g) = a.gravity {
                init.gravity = g;
            }
            run_training(a, init, frame_dt)
        }
        Arch::Dpi => train_dpi(a, frame_dt),
        Arch::Micelle => {
            let mut init = match &a.init {
                Some(p) => match Model::load(p)? {
                    Model::Micelle(m) => m,
                    Model::Cconv(c) if c.basis == micelle_learn::net_basis::NetBasis::Cube => {
                        MicelleNet::from_cconv(&c, a.seed)
                    }
                    other => bail!(
                        "{}: a {} network; the Micelle net starts from CConv's layers only",
                        p.display(),
                        other.arch()
                    ),
                },
                None => MicelleNet::init(a.seed),
            };
            init.frame_dt = frame_dt;
            init.dt = frame_dt * a.stride as f32;
            if let Some(g) = a.gravity {
                init.gravity = g;
            }
            if let Some(n) = a.max_pts {
                init.gridding.max_pts = n;
                init.scale_gridding.max_pts = n;
            }
            if let Some(split) = a.split {
                init.gridding.criterion = match split {
                    Split::VelocityEntropy => Criterion::VelocityEntropy,
                    Split::DensityOnly => Criterion::DensityOnly,
                };
            }
            if let Some(r) = a.root {
                init.root = r.into();
            }
            if let Some(f) = a.fluid_conv0 {
                init.fluid_conv0 = match f {
                    FluidConv0Arg::Micelle => FluidConv0::Micelle,
                    FluidConv0Arg::Particle => FluidConv0::Particle,
                };
            }
            if let Some(r) = a.fluid_conv0_radius {
                if init.fluid_conv0 != FluidConv0::Particle {
                    bail!(
                        "--fluid-conv0-radius needs layer 0's fluid conv at the particles (--fluid-conv0 particle)"
                    );
                }
                init.fluid_conv0_radius = Some(r);
            }
            if let Some(n) = a.normalize_micelles {
                init.normalize_micelles = n;
            }
            if let Some(m) = a.mean_margin {
                init.scale_gridding.mean_margin = m;
            }
            if let Some(t) = a.train_micelles {
                init.train_micelles = match t {
                    TrainMicellesArg::Predicted => TrainMicelles::Predicted,
                    TrainMicellesArg::Exact => TrainMicelles::Exact,
                };
            }
            if let Some(form) = a.bundle.map(Rk2Form::from) {
                match &init.bundle {
                    None => init = init.with_bundle(form),
                    Some(b) if b.form == form => {}
                    Some(b) => bail!(
                        "{}: its second output corrects the {:?} form, not {form:?}",
                        a.init.as_deref().unwrap_or(Path::new("--init")).display(),
                        b.form
                    ),
                }
            }
            run_training(a, init, frame_dt)
        }
    }
}

/// Refuses the flags that only the Micelle net's training has.
fn refuse_micelle_only(a: &Args) -> Result<()> {
    let micelle_only = [
        ("--stride", a.stride != 1),
        ("--split", a.split.is_some()),
        ("--root", a.root.is_some()),
        ("--train-micelles", a.train_micelles.is_some()),
        ("--fluid-conv0", a.fluid_conv0.is_some()),
        ("--fluid-conv0-radius", a.fluid_conv0_radius.is_some()),
        ("--normalize-micelles", a.normalize_micelles.is_some()),
        ("--mean-margin", a.mean_margin.is_some()),
        ("--bundle", a.bundle.is_some()),
        ("--max-pts", a.max_pts.is_some()),
    ];
    let given: Vec<&str> = micelle_only.iter().filter(|f| f.1).map(|f| f.0).collect();
    if !given.is_empty() {
        bail!("{} act on --arch micelle only", given.join(", "));
    }
    Ok(())
}

/// DPI-Nets from scratch (or `--init` a DPI-Nets file) at the data's frame
/// interval; its normaliser and radii come from the data (`Trainable::fit_data`).
fn train_dpi(a: Args, frame_dt: f32) -> Result<()> {
    use micelle_learn::dpi_net::{DpiNet, DpiSettings};
    refuse_micelle_only(&a)?;
    let conv_only = [
        ("--gravity", a.gravity.is_some()),
        (
            "--precision",
            a.precision != micelle_learn::bf16::Precision::F32,
        ),
    ];
    let given: Vec<&str> = conv_only.iter().filter(|f| f.1).map(|f| f.0).collect();
    if !given.is_empty() {
        bail!(
            "{} {} no effect on --arch dpi (it learns gravity from the data; its layers are f32)",
            given.join(", "),
            if given.len() == 1 { "has" } else { "have" }
        );
    }
    let mut init = match &a.init {
        Some(p) => match Model::load(p)? {
            Model::Dpi(d) => d,
            other => bail!(
                "{}: a {} network, not --arch dpi",
                p.display(),
                other.arch()
            ),
        },
        None => DpiNet::init(a.seed, DpiSettings::new(0.05, frame_dt)),
    };
    init.settings.dt = frame_dt;
    run_training(a, init, frame_dt)
}

fn run_training<M: Trainable>(a: Args, mut init: M, frame_dt: f32) -> Result<()> {
    if a.extra_repeat == 0 {
        bail!("--extra-repeat must be positive");
    }
    let k = init.unroll_frames();
    let mut files = load_train_files(&a.data, a.stride, k)?;
    for d in &a.extra_data {
        let extra = load_train_files(d, a.stride, k)?;
        for _ in 0..a.extra_repeat {
            files.extend(extra.iter().cloned());
        }
    }
    init.fit_data(&files);
    let run = TrainRun {
        config: TrainConfig {
            iterations: a.iterations,
            batch: a.batch,
            lr: a.lr,
            seed: a.seed,
            random_rotation: !a.no_random_rotation,
            stride: a.stride,
            input_noise: a.input_noise,
            frame_dt,
            precision: a.precision,
            bf16_moments_every: a.bf16_moments_every,
        },
        init: a
            .init
            .as_ref()
            .map(|p| format!("fine-tuned from {}", p.display()))
            .unwrap_or_else(|| format!("random initialisation, seed {}", a.seed)),
        data: a.data,
        extra_data: a.extra_data,
        extra_repeat: a.extra_repeat,
        out: a.out,
        checkpoint_every: a.checkpoint_every,
        resume: a.resume,
        stop_after: a.stop_after,
    };
    let bar = Bar(progress::bar(a.iterations, "train", a.json));
    let outcome = train(&run, init, &files, &bar)?;
    bar.0.finish_and_clear();
    if a.json {
        print_json(&outcome);
        return Ok(());
    }
    match outcome {
        TrainOutcome::Stopped {
            checkpoint,
            iteration,
            iterations,
        } => println!(
            "stopped at iteration {iteration} of {iterations}; checkpoint {} (continue with --resume)",
            checkpoint.display()
        ),
        TrainOutcome::Finished {
            out,
            recipe,
            checkpoint,
            log,
            plot,
            ..
        } => {
            println!(
                "trained {} iterations x batch {} ({} windows from {} files) in {:.0} s ({:.2} s/iteration); final loss {:.4}",
                recipe.iterations,
                recipe.batch,
                recipe.windows,
                recipe.train_files,
                recipe.seconds,
                recipe.seconds_per_iteration,
                recipe.final_loss_mean_last10
            );
            println!(
                "  wrote {} (log {}, plot {}, checkpoint {})",
                out.display(),
                log.display(),
                plot.display(),
                checkpoint.display()
            );
        }
    }
    Ok(())
}
