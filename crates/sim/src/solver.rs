//! The solvers, in one list: a [`SolverKind`] names one (the CLI's `--solver`,
//! `serve`'s switch), a [`SolverSpec`] is one with its settings, and
//! [`SolverSpec::build`] makes its [`Simulator`] for a start. Every command builds
//! its solvers here; a new solver is its own module (a `Simulator` and its report)
//! plus its entries in this file: its `SolverKind` variant and [`SolverKind::info`]
//! line, and its `SolverSpec` variant with its arms in `kind`, `of_kind` and
//! `build`.

use crate::dfsph::{DfsphRun, DfsphSim};
use crate::model::{
    DAMBREAK_CCONV, DAMBREAK_MICELLE, DEFAULT_CCONV, DEFAULT_MICELLE, LearnedOptions, Model,
};
use crate::pbf::{PbfRun, PbfSim};
use crate::rollout::Progress;
use crate::{SimError, Simulator, Start};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::Path;

/// A solver by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SolverKind {
    /// Divergence-free SPH, the ground truth (docs/dfsph.md).
    Dfsph,
    /// Position based fluids as FleX runs them, the DamBreak data's solver
    /// (docs/pbf.md).
    Pbf,
    /// The CConv network (Ummenhofer et al. 2020).
    Cconv,
    /// The Micelle net (docs/method.md).
    Micelle,
    /// DPI-Nets (Li et al. 2019), a Table 1 baseline (docs/baselines.md).
    Dpi,
}

/// What the solver list says of one solver.
#[derive(Clone, Copy, Debug)]
pub struct SolverInfo {
    /// Its name on the command line and in summaries.
    pub name: &'static str,
    /// One line on what it is, for help texts.
    pub about: &'static str,
    /// The shipped model file of a learned solver; `None` for a solver
    /// without a network.
    pub default_model: Option<&'static str>,
    /// Its shipped model for the DamBreak scene (trained on its data, at its
    /// 60 fps); `None` for a solver without a network.
    pub dambreak_model: Option<&'static str>,
}

impl SolverKind {
    /// Every solver, in the order the CLI lists them.
    pub const ALL: [SolverKind; 5] = [
        SolverKind::Dfsph,
        SolverKind::Pbf,
        SolverKind::Cconv,
        SolverKind::Micelle,
        SolverKind::Dpi,
    ];

    /// The solver list's entry: one line per solver.
    pub fn info(self) -> SolverInfo {
        let (name, about, models) = match self {
            SolverKind::Dfsph => ("dfsph", "Divergence-free SPH ground truth", None),
            SolverKind::Pbf => (
                "pbf",
                "Position based fluids, FleX-like (the DPI DamBreak data's solver)",
                None,
            ),
            SolverKind::Cconv => (
                "cconv",
                "The CConv network (Ummenhofer et al. 2020), one step per frame",
                Some((DEFAULT_CCONV, DAMBREAK_CCONV)),
            ),
            SolverKind::Micelle => (
                "micelle",
                "The Micelle net (with --rk2: two frames per network call)",
                Some((DEFAULT_MICELLE, DAMBREAK_MICELLE)),
            ),
            SolverKind::Dpi => (
                "dpi",
                "DPI-Nets (Li et al. 2019), a Table 1 baseline; none ships: give --model",
                None,
            ),
        };
        SolverInfo {
            name,
            about,
            default_model: models.map(|m| m.0),
            dambreak_model: models.map(|m| m.1),
        }
    }

    /// Its name: `dfsph`, `cconv`, `micelle`.
    pub fn name(self) -> &'static str {
        self.info().name
    }

    /// One line on what it is, for help texts.
    pub fn about(self) -> &'static str {
        self.info().about
    }

    /// The solver named `name`, if there is one.
    pub fn parse(name: &str) -> Option<SolverKind> {
        SolverKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The shipped model file of a learned solver; `None` for a solver without
    /// a network.
    pub fn default_model(self) -> Option<&'static Path> {
        self.info().default_model.map(Path::new)
    }

    /// The shipped model file of a learned solver for the DamBreak scene.
    pub fn dambreak_model(self) -> Option<&'static Path> {
        self.info().dambreak_model.map(Path::new)
    }

    /// The shipped model of a learned solver for `start`: the DamBreak's for
    /// the DamBreak scene, else the default.
    pub fn shipped_model(self, start: &Start) -> Option<&'static Path> {
        if matches!(start.origin, crate::start::Origin::DamBreak { .. }) {
            self.dambreak_model()
        } else {
            self.default_model()
        }
    }

    /// The learned solver that runs `model`.
    pub fn of_model(model: &Model) -> SolverKind {
        match model {
            Model::Cconv(_) => SolverKind::Cconv,
            Model::Micelle(_) => SolverKind::Micelle,
            Model::Dpi(_) => SolverKind::Dpi,
        }
    }
}

impl fmt::Display for SolverKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A solver with its settings, ready to build for any start.
#[derive(Clone, Debug)]
pub enum SolverSpec {
    /// DFSPH with its parameters.
    Dfsph(DfsphRun),
    /// PBF with its parameters.
    Pbf(PbfRun),
    /// A learned model with its rollout options.
    Learned {
        /// The network (boxed: a network is many times DFSPH's settings).
        model: Box<Model>,
        /// How it rolls out (NN-RK2, projection, gridding, precision).
        options: LearnedOptions,
    },
}

impl SolverSpec {
    /// `kind` with its default settings: a physics solver's defaults, or a
    /// learned one running the model file `model` (the shipped one when
    /// `None`) with `options`.
    pub fn of_kind(
        kind: SolverKind,
        model: Option<&Path>,
        options: LearnedOptions,
    ) -> Result<SolverSpec, SimError> {
        match kind {
            SolverKind::Dfsph => Ok(SolverSpec::Dfsph(DfsphRun::default())),
            SolverKind::Pbf => Ok(SolverSpec::Pbf(PbfRun::default())),
            kind => Self::learned(kind, model, options),
        }
    }

    /// The learned solver `kind` running the model file `path` (the shipped one
    /// when `None`); refused, naming the file, when it holds another solver's
    /// network or `kind` has none.
    pub fn learned(
        kind: SolverKind,
        path: Option<&Path>,
        options: LearnedOptions,
    ) -> Result<SolverSpec, SimError> {
        let path = path.or(kind.default_model()).ok_or_else(|| {
            SimError::Input(format!(
                "--solver {kind}: no model ships with it; give --model"
            ))
        })?;
        let model = Model::load(path)?;
        let holds = SolverKind::of_model(&model);
        if holds != kind {
            return Err(SimError::Input(format!(
                "{}: a {holds} model, but --solver {kind}",
                path.display()
            )));
        }
        Ok(SolverSpec::Learned {
            model: Box::new(model),
            options,
        })
    }

    /// Frames per second of its output: DFSPH's and PBF's settings, a
    /// network's training frames.
    pub fn frame_rate(&self) -> f64 {
        match self {
            SolverSpec::Dfsph(run) => run.fps,
            SolverSpec::Pbf(run) => run.fps,
            SolverSpec::Learned { model, .. } => model.fps(),
        }
    }

    /// Which solver it is.
    pub fn kind(&self) -> SolverKind {
        match self {
            SolverSpec::Dfsph(_) => SolverKind::Dfsph,
            SolverSpec::Pbf(_) => SolverKind::Pbf,
            SolverSpec::Learned { model, .. } => SolverKind::of_model(model),
        }
    }

    /// Its simulator for `start` (DFSPH samples the start's container, PBF
    /// collides with its bounding box; the networks take its wall particles).
    /// DFSPH warns of unconverged steps on `progress`, which the simulator
    /// borrows. Refused, in one line, when the settings cannot run.
    pub fn build<'p>(
        &self,
        start: &Start,
        progress: &'p dyn Progress,
    ) -> Result<Box<dyn Simulator + 'p>, SimError> {
        Ok(match self {
            SolverSpec::Dfsph(run) => Box::new(DfsphSim::new(start, *run, progress)),
            SolverSpec::Pbf(run) => Box::new(PbfSim::new(start, *run)?),
            SolverSpec::Learned { model, options } => options.simulator(model, &start.walls),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use micelle_learn::{CConvNet, Trainable};

    #[test]
    fn every_solver_parses_by_its_own_name() {
        for k in SolverKind::ALL {
            assert_eq!(SolverKind::parse(k.name()), Some(k));
            assert_eq!(k.to_string(), k.name());
        }
        assert_eq!(SolverKind::parse("flip"), None);
    }

    #[test]
    fn a_learned_solver_refuses_the_other_network_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let net = CConvNet::init(1);
        micelle_learn::tensors::write_f32(&path, &net.named_params(), net.metadata()).unwrap();
        let spec = SolverSpec::learned(SolverKind::Cconv, Some(&path), Default::default());
        assert_eq!(spec.unwrap().kind(), SolverKind::Cconv);
        let e = SolverSpec::learned(SolverKind::Micelle, Some(&path), Default::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("c.safetensors") && e.contains("a cconv model, but --solver micelle"),
            "{e}"
        );
        // A solver with no shipped model (DPI-Nets) needs a file.
        let e = SolverSpec::learned(SolverKind::Dpi, None, Default::default()).unwrap_err();
        assert!(
            e.to_string()
                .contains("--solver dpi: no model ships with it"),
            "{e}"
        );
    }
}
