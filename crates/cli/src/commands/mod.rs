//! One module per command.

pub mod bench;
pub mod check_reference;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod export;
pub mod generate;
pub mod grid_stats;
pub mod onpolicy;
pub mod plot_loss;
pub mod render;
pub mod scene;
pub mod serve;
pub mod simulate;
pub mod surface;
pub mod sweep;
pub mod train;

use anyhow::{Context, Result, bail};
use micelle_io::ExportFormat;
use std::path::Path;

/// The octree's root cell (docs/method.md §2), as a flag.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum RootArg {
    /// The cube bounding the container
    Container,
    /// The cube bounding the frame's fluid (the paper's form)
    Fluid,
}

impl From<RootArg> for micelle_core::gridding::RootKind {
    fn from(r: RootArg) -> Self {
        match r {
            RootArg::Container => Self::Container,
            RootArg::Fluid => Self::Fluid,
        }
    }
}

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

/// Where a command's scene comes from: a scene file, a random 6K-box seed, or
/// the built-in default box scene.
#[derive(clap::Args)]
pub struct SceneArgs {
    /// A DeepLagrangianFluids scene file (walls, fluids, emitters), or the
    /// built-in DPI DamBreak scene `dambreak` / `dambreak:SEED`; default: the
    /// built-in default box scene (8,000 particles)
    #[arg(long, conflicts_with = "random")]
    pub scene: Option<std::path::PathBuf>,
    /// The random 6K-box scene of this seed instead (docs/cconv_spec.md §4.4)
    #[arg(long)]
    pub random: Option<u64>,
    /// Fluid particles of a random scene (exact count)
    #[arg(long, default_value_t = 6000, requires = "random")]
    pub particles: usize,
}

impl SceneArgs {
    /// The scene's start.
    pub fn start(&self) -> Result<micelle_sim::Start> {
        use micelle_sim::Start;
        if self.particles == 0 {
            bail!("--particles must be positive");
        }
        Ok(match (self.random, &self.scene) {
            (Some(seed), _) => Start::random(
                seed,
                &micelle_core::random_scene::RandomSceneParams {
                    particles: self.particles,
                    ..Default::default()
                },
            )?,
            (None, Some(path)) => Start::from_scene_arg(path, None)?,
            (None, None) => Start::default_box()?,
        })
    }
}

/// Creates `dir` (and parents), naming it in the error.
pub fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create folder", dir.display()))
}

/// Prints `value` as one JSON line on stdout.
pub fn print_json(value: &impl serde::Serialize) {
    println!(
        "{}",
        serde_json::to_string(value).expect("a summary serialises")
    );
}

/// Prints a rollout's plausibility summary as two indented lines.
/// Builds `spec`'s solver for `start` and rolls it out `frames` frames into
/// `sink` behind a progress bar (hidden with `quiet`); returns the solver's label
/// and the rollout's summary.
pub fn roll_out(
    spec: &micelle_sim::SolverSpec,
    start: &micelle_sim::Start,
    frames: usize,
    sink: &mut dyn micelle_sim::FrameSink,
    quiet: bool,
) -> Result<(String, micelle_sim::RolloutSummary)> {
    let bar = crate::progress::Bar(crate::progress::bar(
        frames as u64,
        spec.kind().name(),
        quiet,
    ));
    let mut sim = spec.build(start, &bar)?;
    let label = sim.label();
    bar.0.set_message(label.clone());
    let summary = micelle_sim::rollout(&mut sim, start, frames, sink, &bar)?;
    drop(sim);
    bar.0.finish_and_clear();
    Ok((label, summary))
}

pub fn print_plausibility(s: &micelle_sim::plausibility::PlausibilitySummary) {
    println!(
        "  kinetic energy: max {:.3} J/kg, last second {:.4} J/kg ({} of {} frames calm); height: final {:.3} m, max {:.3} m, last-second range {:.4} m",
        s.kinetic_energy_max,
        s.kinetic_energy_late,
        s.calm_frames,
        s.frames,
        s.height_final_m,
        s.height_max_m,
        s.height_late_range_m
    );
    println!(
        "  compression: mean {:.3} %, last second {:.3} %, 99th percentile up to {:.2} %; outside the box: {} at the end, at most {} in a frame",
        s.compression_mean_pct,
        s.compression_late_pct,
        s.compression_p99_max_pct,
        s.outside_final,
        s.outside_max
    );
}

/// Whether `formats` asks for records, and the per-frame exports it asks for.
pub fn split_formats(formats: &[OutFormat]) -> (bool, Vec<ExportFormat>) {
    (
        formats.contains(&OutFormat::Records),
        formats
            .iter()
            .filter_map(|f| match f {
                OutFormat::Frame(e) => Some(*e),
                OutFormat::Records => None,
            })
            .collect(),
    )
}

/// The options of a learned rollout, as flags.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct RolloutFlags {
    /// Project particles back inside the container box after every frame
    #[arg(long)]
    pub project: bool,
    /// Micelle net: NN-RK2, two frames per network call
    #[arg(long)]
    pub rk2: bool,
    /// Micelle net: NN-RK2 as the paper prints it, x2 = 2 x1 - x0 and v2 = v1,
    /// without the gravity of the skipped frame (the default adds g dt², g dt)
    #[arg(long, requires = "rk2")]
    pub rk2_paper: bool,
    /// Micelle net: NN-RK2 extrapolating with the network's last acceleration,
    /// v2 = 2 v1 - v0, x2 = x1 + v2 dt (gravity in free flight, none at rest)
    #[arg(long, requires = "rk2", conflicts_with = "rk2_paper")]
    pub rk2_accel: bool,
    /// Micelle net: grid every frame by velocity entropy, not by the predicted scales
    #[arg(long)]
    pub exact_gridding: bool,
    /// Micelle net: variance threshold ε of the inference gridding (model's if unset)
    #[arg(long)]
    pub epsilon: Option<f32>,
    /// Micelle net: deepest octree level at inference (model's if unset)
    #[arg(long)]
    pub max_depth: Option<u8>,
    /// Micelle net: most particles per micelle at inference (model's if unset)
    #[arg(long)]
    pub max_pts: Option<usize>,
    /// Micelle net: fewest particles a cell needs to split at inference (model's
    /// if unset); larger values make fewer, bigger micelles
    #[arg(long)]
    pub min_pts: Option<usize>,
    /// Micelle net: the paper's Algorithm 1 as printed (particles inserted one by
    /// one) instead of the top-down form of the inference gridding
    #[arg(long)]
    pub insertion_order: bool,
    /// Micelle net: a cell of the inference gridding splits when its members'
    /// mean predicted scale exceeds its depth by more than this (model's if unset;
    /// 0 is the paper's rule)
    #[arg(long, value_parser = margin)]
    pub mean_margin: Option<f32>,
    /// Micelle net with --rk2: passes of pressure relaxation (an SPH density
    /// constraint) on each frame made without a network call (0: none)
    #[arg(long, default_value_t = 0, requires = "rk2")]
    pub relax: usize,
    /// Arithmetic of the conv layers: f32 (the same numbers as Open3D) or bf16
    /// (inputs rounded to bfloat16, f32 sums; on AMX tiles where the CPU has them)
    #[arg(long, default_value = "f32")]
    pub precision: micelle_learn::bf16::Precision,
}

/// `X,Y,Z`, three finite numbers (a gravity vector).
pub fn parse_gravity(s: &str) -> std::result::Result<[f32; 3], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|c| c.trim().parse::<f32>().map_err(|e| format!("'{s}': {e}")))
        .collect::<std::result::Result<_, _>>()?;
    match v[..] {
        [x, y, z] if v.iter().all(|c| c.is_finite()) => Ok([x, y, z]),
        _ => Err(format!("'{s}': give three finite numbers X,Y,Z")),
    }
}

/// A margin of the mean-scale rule: finite and not negative.
pub fn margin(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(m) if m.is_finite() && m >= 0.0 => Ok(m),
        _ => Err(format!("a finite number ≥ 0, not {s:?}")),
    }
}

/// How NN-RK2 makes the frame between two network calls.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Rk2Arg {
    /// As the paper prints it: x2 = 2 x1 - x0, v2 = v1 (keeps a pool still)
    Paper,
    /// With the skipped frame's gravity (free flight exact; the shipped model leaks)
    Gravity,
    /// With the network's last acceleration
    Accel,
}

impl From<Rk2Arg> for micelle_learn::micelle_net::Rk2Form {
    fn from(a: Rk2Arg) -> Self {
        use micelle_learn::micelle_net::Rk2Form;
        match a {
            Rk2Arg::Paper => Rk2Form::Paper,
            Rk2Arg::Gravity => Rk2Form::Gravity,
            Rk2Arg::Accel => Rk2Form::Acceleration,
        }
    }
}

/// The `--rk2-paper` / `--rk2-accel` flag given, with its form.
pub fn form_flag(
    paper: bool,
    accel: bool,
) -> Option<(&'static str, micelle_learn::micelle_net::Rk2Form)> {
    use micelle_learn::micelle_net::Rk2Form;
    match (paper, accel) {
        (true, _) => Some(("--rk2-paper", Rk2Form::Paper)),
        (false, true) => Some(("--rk2-accel", Rk2Form::Acceleration)),
        (false, false) => None,
    }
}

/// The NN-RK2 form of the `--rk2-paper` / `--rk2-accel` flags (the gravity
/// form without either).
pub fn rk2_form(paper: bool, accel: bool) -> micelle_learn::micelle_net::Rk2Form {
    form_flag(paper, accel).map_or(micelle_learn::micelle_net::Rk2Form::Gravity, |f| f.1)
}

/// `--solver`'s values: the solver list's names (`micelle_sim::solver`), each
/// with its line of help.
pub fn solver_parser() -> impl clap::builder::TypedValueParser<Value = micelle_sim::SolverKind> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    use micelle_sim::SolverKind;
    PossibleValuesParser::new(SolverKind::ALL.map(|k| PossibleValue::new(k.name()).help(k.about())))
        .map(|name| SolverKind::parse(&name).expect("clap accepts only the listed names"))
}

impl RolloutFlags {
    /// The model at `path`, refused in one line where these flags do not
    /// apply to it (`micelle_sim::model::check_options`).
    pub fn load_model(&self, path: &Path) -> Result<micelle_sim::Model> {
        let model = micelle_sim::Model::load(path)?;
        micelle_sim::model::check_options(&model, path, &self.micelle_only(), self.form_flag())?;
        Ok(model)
    }

    /// The NN-RK2 form flag given, if any, with its name.
    pub fn form_flag(&self) -> Option<(&'static str, micelle_learn::micelle_net::Rk2Form)> {
        form_flag(self.rk2_paper, self.rk2_accel)
    }

    /// The flags given that only the Micelle net uses.
    pub fn micelle_only(&self) -> Vec<&'static str> {
        [
            ("--rk2", self.rk2),
            ("--rk2-paper", self.rk2_paper),
            ("--rk2-accel", self.rk2_accel),
            ("--exact-gridding", self.exact_gridding),
            ("--epsilon", self.epsilon.is_some()),
            ("--max-depth", self.max_depth.is_some()),
            ("--max-pts", self.max_pts.is_some()),
            ("--min-pts", self.min_pts.is_some()),
            ("--insertion-order", self.insertion_order),
            ("--mean-margin", self.mean_margin.is_some()),
            ("--relax", self.relax > 0),
        ]
        .into_iter()
        .filter(|f| f.1)
        .map(|f| f.0)
        .collect()
    }

    /// The library's options.
    pub fn options(&self) -> micelle_sim::LearnedOptions {
        micelle_sim::LearnedOptions {
            project: self.project,
            rk2: self.rk2,
            rk2_form: rk2_form(self.rk2_paper, self.rk2_accel),
            exact_gridding: self.exact_gridding,
            epsilon: self.epsilon,
            max_depth: self.max_depth,
            max_pts: self.max_pts,
            min_pts: self.min_pts,
            insertion_order: self.insertion_order,
            mean_margin: self.mean_margin,
            relax_passes: self.relax,
            precision: self.precision,
        }
    }
}
