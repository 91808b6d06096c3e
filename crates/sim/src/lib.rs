//! The simulation layer of micelle, on which the `micelle` binary is a thin
//! shell (as splashsurf's CLI is on `splashsurf_lib`): one [`Simulator`]
//! interface over DFSPH, PBF, the CConv network and the Micelle net, stepping a
//! shared [`State`]; the [`rollout`] loop with its typed [`RolloutSummary`];
//! where a simulation starts ([`Start`]); model files ([`Model`]); evaluation
//! against ground truth; ground-truth data sets; and training runs on disk.
//!
//! - [`simulator`]: the trait, the state, blow-up detection.
//! - [`dfsph`], [`pbf`], [`learned`]: the solvers as simulators; [`nn_rk2`]: the Micelle
//!   net's rollout driver (NN-RK2).
//! - [`projection`]: projection back into the container, as a wrapper.
//! - [`interactive`]: a simulation driven live by commands (`micelle serve`).
//! - [`obstacle`]: a moving sphere in the fluid, as more wall particles.
//! - [`start`]: scene files, records, the default and random scenes.
//! - [`rollout`]: the rollout loop, frame sinks, progress reports.
//! - [`stepper`]: a rollout its caller steps frame by frame (the Python binding).
//! - [`model`]: loading either architecture; rollout options.
//! - [`compare`]: one rollout against another, frame by frame.
//! - [`eval`]: n+1, n+2 and whole-sequence errors.
//! - [`metrics`]: distances, centre of mass, kinetic energy.
//! - [`plausibility`]: energy, height, compression, escapes of a frame.
//! - [`generate`]: ground-truth data sets.
//! - [`onpolicy`]: a student's own states labelled by a teacher (DAgger).
//! - [`labels`]: the depth labels and micelle sizes of a data set.
//! - [`scales`]: a Micelle net's predicted scales against the exact labels.
//! - [`training`]: a training run's files (checkpoint, log, recipe).
//! - [`output`]: output folders written as a whole.
//! - [`surface`]: fluid surface meshes per frame (splashsurf_lib), resumable.
//! - [`bench`]: stage timings of every solver and of training, side by side.
//!
//! No cargo features.

#![warn(missing_docs)]

pub mod bench;
pub mod compare;
pub mod dfsph;
pub mod error;
pub mod eval;
pub mod generate;
pub mod interactive;
pub mod labels;
pub mod learned;
pub mod metrics;
pub mod model;
pub mod nn_rk2;
pub mod obstacle;
pub mod onpolicy;
pub mod output;
pub mod pbf;
pub mod plausibility;
pub mod projection;
pub mod relax;
pub mod rollout;
pub mod scales;
pub mod simulator;
pub mod solver;
pub mod start;
pub mod stepper;
pub mod surface;
pub mod training;

pub use error::SimError;
pub use model::{LearnedOptions, Model};
pub use rollout::{FrameSink, Progress, RolloutSummary, rollout};
pub use simulator::{Simulator, SolverReport, State};
pub use solver::{SolverKind, SolverSpec};
pub use start::Start;
pub use stepper::Stepper;
