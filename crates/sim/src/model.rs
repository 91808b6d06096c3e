//! Model files: loading either architecture by the file's `arch` metadata, and
//! turning a loaded model plus rollout options into a [`Simulator`].

use crate::learned::{CConvSim, DpiSim, MicelleSim};
use crate::nn_rk2::{NnRk2, NnRk2Options};
use crate::projection::Projected;
use crate::{SimError, Simulator};
use micelle_core::Walls;
use micelle_core::gridding::ScaleGriddingForm;
use micelle_learn::bf16::Precision;
use micelle_learn::dpi_net::DpiNet;
use micelle_learn::micelle_net::Rk2Form;
use micelle_learn::tensors::TensorFile;
use micelle_learn::{CConvNet, MicelleNet};
use std::path::{Path, PathBuf};

/// The shipped CConv model (DeepLagrangianFluids' published weights).
pub const DEFAULT_CCONV: &str = "models/cconv-dlf.safetensors";
/// The shipped Micelle model.
pub const DEFAULT_MICELLE: &str = "models/micelle-6k.safetensors";
/// The shipped CConv trained on the DamBreak data (DLF's DamBreak configuration).
pub const DAMBREAK_CCONV: &str = "models/cconv-dambreak.safetensors";
/// The shipped Micelle net trained on the DamBreak data.
pub const DAMBREAK_MICELLE: &str = "models/micelle-dambreak.safetensors";

/// Two frame rates are one when they agree to 0.1 % (a rate stored as an f32
/// interval does not come back exactly).
pub fn same_frame_rate(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-3 * a.abs().max(b.abs())
}

/// The model file format this micelle writes (metadata `format`) and the newest
/// it reads. Format 1: the `arch`, `micelle` and recipe metadata as docs/micelle.md
/// lists them; a setting a file does not hold takes the value it had before the
/// setting existed (the published DeepLagrangianFluids weights, which have no
/// metadata at all, are format 1 CConv).
pub const MODEL_FORMAT: u32 = 1;

/// `path` itself if it exists; a relative path that does not is also looked up
/// in the checkout micelle was built from (so `models/...` works from any folder
/// of a development checkout).
pub fn resolve(path: &Path) -> PathBuf {
    if path.exists() || path.is_absolute() {
        return path.to_owned();
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path);
    if repo.exists() { repo } else { path.to_owned() }
}

/// Refuses an NN-RK2 form (`given`: the name of the option that asked for it,
/// and the form) for a bundled model, naming its file `path`: its second
/// output corrects the form it was trained in.
pub fn check_bundle_form(
    model: &Model,
    path: &Path,
    given: Option<(&str, Rk2Form)>,
) -> Result<(), SimError> {
    if let (Model::Micelle(net), Some((option, form))) = (model, given)
        && let Some(b) = &net.bundle
        && b.form != form
    {
        return Err(SimError::Input(format!(
            "{}: a bundled model corrects the {:?} form it was trained in; {option} does not apply",
            path.display(),
            b.form
        )));
    }
    Ok(())
}

/// Refuses rollout options that `model` (the file `path`) would not act on:
/// options only the Micelle net has (`micelle_only`: the names the caller gave
/// them) for a CConv model, and an NN-RK2 form other than a bundled model's
/// own ([`check_bundle_form`]).
pub fn check_options(
    model: &Model,
    path: &Path,
    micelle_only: &[&str],
    form: Option<(&str, Rk2Form)>,
) -> Result<(), SimError> {
    if !matches!(model, Model::Micelle(_)) && !micelle_only.is_empty() {
        return Err(SimError::Input(format!(
            "{}: a {} model; {} only act on a Micelle model",
            path.display(),
            model.family(),
            micelle_only.join(", ")
        )));
    }
    check_bundle_form(model, path, form)
}

/// A model file of any architecture.
#[derive(Clone, Debug)]
pub enum Model {
    /// CConv (the published weights or `micelle train --arch cconv`), or CConv's
    /// network in a Table 1 baseline's convolutions.
    Cconv(CConvNet),
    /// Micelle net (`micelle train --arch micelle`).
    Micelle(MicelleNet),
    /// DPI-Nets, a Table 1 baseline (`micelle train --arch dpi`).
    Dpi(DpiNet),
}

impl Model {
    /// Loads a model file (see [`resolve`]); its `arch` metadata picks the
    /// architecture (none: CConv, as in DeepLagrangianFluids' files).
    pub fn load(path: &Path) -> Result<Model, SimError> {
        let path = &resolve(path);
        let file = TensorFile::read(path)?;
        let in_file = |e: micelle_learn::LearnError| SimError::from(e.in_file(path));
        let format = match file.metadata.get("format") {
            None => 1,
            Some(v) => v.parse::<u32>().map_err(|_| {
                SimError::Input(format!(
                    "{}: model format {v:?} is not a number",
                    path.display()
                ))
            })?,
        };
        if format > MODEL_FORMAT {
            return Err(SimError::Input(format!(
                "{}: model format {format}, newer than this micelle reads (up to {MODEL_FORMAT})",
                path.display()
            )));
        }
        match file.metadata.get("arch").map(String::as_str) {
            None | Some("cconv") => Ok(Model::Cconv(
                CConvNet::from_tensors(&file, "").map_err(in_file)?,
            )),
            Some("micelle") => Ok(Model::Micelle(
                MicelleNet::from_file(&file).map_err(in_file)?,
            )),
            Some("dpi") => Ok(Model::Dpi(DpiNet::from_tensors(&file).map_err(in_file)?)),
            Some(other) => Err(SimError::Input(format!(
                "{}: unknown architecture {other:?} (cconv, micelle or dpi)",
                path.display()
            ))),
        }
    }

    /// Loads a model file that must be a CConv network.
    pub fn load_cconv(path: &Path) -> Result<CConvNet, SimError> {
        match Model::load(path)? {
            Model::Cconv(c) => Ok(c),
            other => Err(SimError::Input(format!(
                "{}: a {} model where a CConv model is needed",
                resolve(path).display(),
                other.family()
            ))),
        }
    }

    /// Frames per second it steps at: the rate of the frames it was trained on.
    pub fn fps(&self) -> f64 {
        let frame_dt = match self {
            Model::Cconv(c) => c.dt,
            Model::Micelle(m) => m.frame_dt,
            Model::Dpi(d) => d.settings.dt,
        };
        1.0 / f64::from(frame_dt)
    }

    /// Its network in words: `CConv` (in any basis), `Micelle`, `DPI-Nets`.
    pub fn family(&self) -> &'static str {
        match self {
            Model::Cconv(_) => "CConv",
            Model::Micelle(_) => "Micelle",
            Model::Dpi(_) => "DPI-Nets",
        }
    }

    /// `micelle`, `dpi`, or the CConv network's basis: `cconv`, or a Table 1
    /// baseline's (`splinecnn`, `kpconv`, ...).
    pub fn arch(&self) -> &'static str {
        match self {
            Model::Cconv(net) => net.basis.name(),
            Model::Micelle(_) => "micelle",
            Model::Dpi(_) => "dpi",
        }
    }
}

/// Options of a learned rollout (the Micelle ones are ignored for CConv).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LearnedOptions {
    /// Project particles back inside the container box after every frame.
    pub project: bool,
    /// Micelle net: NN-RK2, two frames per network call.
    pub rk2: bool,
    /// Micelle net: how NN-RK2 makes the frame without a network call.
    #[serde(default)]
    pub rk2_form: Rk2Form,
    /// Micelle net: grid every frame by velocity entropy, not by the predicted
    /// scales.
    pub exact_gridding: bool,
    /// Micelle net: variance threshold ε of the inference gridding.
    pub epsilon: Option<f32>,
    /// Micelle net: deepest octree level at inference.
    pub max_depth: Option<u8>,
    /// Micelle net: most particles per micelle at inference.
    pub max_pts: Option<usize>,
    /// Micelle net: fewest particles a cell needs to split at inference.
    pub min_pts: Option<usize>,
    /// Micelle net: the paper's Algorithm 1 as printed (insertion order).
    pub insertion_order: bool,
    /// Micelle net: margin of the inference gridding's mean-scale rule.
    #[serde(default)]
    pub mean_margin: Option<f32>,
    /// Micelle net: passes of pressure relaxation on each frame NN-RK2 makes
    /// without a network call (crate::relax; 0: none).
    #[serde(default, skip_serializing_if = "no_passes")]
    pub relax_passes: usize,
    /// Arithmetic of the conv layers.
    pub precision: Precision,
}

/// Options without relaxation serialise as before it existed.
fn no_passes(passes: &usize) -> bool {
    *passes == 0
}

impl LearnedOptions {
    /// `net` with these options' precision.
    pub fn cconv(&self, mut net: CConvNet) -> CConvNet {
        net.precision = self.precision;
        net
    }

    /// `net` with these options applied to both griddings, and their precision.
    pub fn micelle_net(&self, mut net: MicelleNet) -> MicelleNet {
        if let Some(e) = self.epsilon {
            net.scale_gridding.epsilon = e;
        }
        if let Some(d) = self.max_depth {
            net.scale_gridding.max_depth = d;
            net.gridding.max_depth = d;
        }
        if let Some(m) = self.max_pts {
            net.scale_gridding.max_pts = m;
            net.gridding.max_pts = m;
        }
        if let Some(m) = self.min_pts {
            net.scale_gridding.min_pts = m;
            net.gridding.min_pts = m;
        }
        if let Some(m) = self.mean_margin {
            net.scale_gridding.mean_margin = m;
        }
        if self.insertion_order {
            net.scale_gridding.form = ScaleGriddingForm::InsertionOrder;
        }
        net.precision = self.precision;
        net
    }

    /// The rollout driver of `net` with these options applied.
    pub fn micelle(&self, net: MicelleNet) -> NnRk2 {
        let options = NnRk2Options {
            rk2: self.rk2,
            form: self.rk2_form,
            exact_gridding: self.exact_gridding,
        };
        NnRk2::new(self.micelle_net(net), options)
    }

    /// `model` as a simulator in the container of `walls`, projected if asked.
    pub fn simulator(&self, model: &Model, walls: &Walls) -> Box<dyn Simulator> {
        let sim: Box<dyn Simulator> = match model {
            Model::Cconv(net) => Box::new(CConvSim::new(self.cconv(net.clone()), walls)),
            Model::Micelle(net) => Box::new(
                MicelleSim::new(self.micelle(net.clone()), walls).relaxed(self.relax_passes, walls),
            ),
            Model::Dpi(net) => Box::new(DpiSim::new(net.clone(), walls)),
        };
        if self.project {
            Box::new(Projected::new(sim, walls))
        } else {
            sim
        }
    }
}
