//! Files and pictures for micelle: DeepLagrangianFluids records (read + write),
//! per-frame exports (ply, vtk, bgeo), and rendering of rollouts to PNG and GIF.
//!
//! - [`record`]: the DLF msgpack + zstd record format, byte-compatible both ways.
//! - [`export`]: `.ply`, `.vtk` and `.bgeo` frames.
//! - [`rollout`]: loading a rollout from records or frames.
//! - [`render`]: splat rendering, PNG and animated GIF.
//!
//! No cargo features.

#![warn(missing_docs)]

pub mod error;
pub mod export;
pub mod plot;
pub mod record;
pub mod render;
pub mod rollout;

pub use error::IoError;
pub use export::ExportFormat;
pub use record::{Frame, RecordError, Walls, read_record, write_record, write_record_file};
pub use render::{RenderOptions, Renderer};
pub use rollout::{RecordWriter, Rollout};

/// Particle radius used for splats by default (m).
pub const PARTICLE_RADIUS: f32 = micelle_core::PARTICLE_RADIUS;
