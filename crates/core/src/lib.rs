//! Geometry for micelle: particles, fixed-radius neighbour search, meshes, sampling
//! and scenes. Knows nothing of neural networks (README, "Layout").
//!
//! - [`frames`]: wall particles and ground-truth sequences, shared by every crate.
//! - [`neighbors`]: the uniform-grid fixed-radius search shared by every solver.
//! - [`gridding`]: the velocity-entropy octree into micelles (and the inference
//!   gridding from predicted scales).
//! - [`mesh`]: .obj triangle meshes and the built-in DeepLagrangianFluids geometry.
//! - [`poly6`]: the poly6 SPH kernel (PBF's, and ConvSP's cells).
//! - [`sampling`]: wall particles on surfaces, fluid particles in volumes.
//! - [`scene`]: DeepLagrangianFluids scene files (walls, fluids, emitters).
//! - [`dambreak`]: the DPI DamBreak scene (PyFleX's `yz_DamBreak`).
//! - [`random_scene`]: the random "6K box" scenes of docs/cconv_spec.md §4.4.
//!
//! No cargo features.

#![warn(missing_docs)]

pub mod dambreak;
pub mod frames;
pub mod gridding;
pub mod mesh;
pub mod neighbors;
pub mod poly6;
pub mod random_scene;
pub mod sampling;
pub mod scene;
pub mod stages;

pub use frames::{GroundTruth, Walls};
pub use gridding::{Micelle, Micelles};
pub use mesh::{MeshError, TriMesh};
pub use neighbors::{NeighborList, NeighborSearch, PointGrid, SearchParams};
pub use sampling::OrientedPoints;
pub use scene::{Scene, SceneError};

/// Particle radius r of every DeepLagrangianFluids setting (m), docs/cconv_spec.md §1.1.
pub const PARTICLE_RADIUS: f32 = 0.025;

/// Frames per second of DeepLagrangianFluids rollouts and of the learned solvers
/// (a frame is 0.02 s).
pub const FRAME_RATE: f64 = 50.0;
