//! Position based fluids (Macklin & Müller 2013, "Position Based Fluids") with the
//! variant NVIDIA FleX documents: a unilateral density constraint (it only pushes
//! particles apart), cohesion that pulls them back together, XSPH viscosity,
//! vorticity confinement, analytic collision planes kept `collisionDistance` away,
//! and a clamp on the acceleration. Configured with FleX's parameter names, set up
//! by default as PyFleX's `yz_DamBreak` scene (docs/pbf.md). Knows nothing of
//! neural networks, record files or scenes.
//!
//! - [`params`]: the parameters (FleX's names) and their checks.
//! - [`kernel`]: the poly6 and spiky kernels, the cohesion kernel, the rest density.
//! - [`planes`]: collision planes and a sphere, their projection and friction.
//! - [`density`]: the density constraint and cohesion iterations.
//! - [`velocity`]: vorticity confinement and XSPH viscosity.
//! - [`solver`]: the substep loop, its statistics and errors.
//!
//! No cargo features.

#![warn(missing_docs)]

pub mod density;
pub mod kernel;
pub mod params;
pub mod planes;
pub mod solver;
pub mod velocity;

pub use params::{PbfError, PbfParams, RestPacking};
pub use planes::{Plane, Sphere};
pub use solver::{DensityError, PbfSolver, SubstepMeans, SubstepStats};
