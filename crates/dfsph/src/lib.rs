//! Ground truth for micelle: divergence-free SPH (Bender & Koschier 2015/2017) with
//! the implicit viscosity of Bender & Koschier 2017 and Akinci et al. 2012 wall
//! particles, set up as SPlisHSPlasH ran it for the DeepLagrangianFluids data
//! (`shared/reference/dfsph/README.md`). Knows nothing of neural networks.
//!
//! - [`kernel`]: the cubic spline kernel.
//! - [`boundary`]: wall particles and their Akinci volumes.
//! - [`pairs`]: the per-step neighbourhood with kernel terms.
//! - [`pressure`]: the density and divergence solves.
//! - [`viscosity`]: the implicit viscosity solve.
//! - [`solver`]: the time step, parameters, statistics and errors.
//!
//! No cargo features.

#![warn(missing_docs)]

pub mod boundary;
pub mod kernel;
pub mod pairs;
pub mod pressure;
pub mod solver;
pub mod viscosity;

pub use solver::{DfsphError, DfsphParams, DfsphSolver, StepStats};
