//! Learned fluids for micelle: the continuous convolution (forward and backward),
//! the CConv network of Ummenhofer et al. 2020 with its published weights, the
//! Micelle net, one trainer for both, and the reference checks against Open3D's
//! golden vectors.
//!
//! - [`cconv`]: the op (geometry + tiled kernels).
//! - [`gemm`]: matrix products used inside the kernels.
//! - [`bf16`]: the opt-in bfloat16 products (AMX tiles where present).
//! - [`layers`]: conv and dense layers, forward and backward side by side.
//! - [`cconv_net`]: the CConv network, forward and backward.
//! - [`dpi_net`]: DPI-Nets (a Table 1 baseline), forward and backward.
//! - [`mcconv`]: Micelle-CConv (a conv per micelle, interpolated back).
//! - [`pcnn`]: PCNN's kernel MLP as a learnable filter basis, its backward.
//! - [`micelle_net`]: the Micelle network: forward, backward, NN-RK2 rollouts,
//!   and ([`micelle_net::bundle`]) a bundled net's skipped frame (NN-RK2 plus its
//!   second output) with the loss of the two-frames-per-call loop.
//! - [`train`]: the trainer both networks share (loss, sampler, Adam,
//!   checkpoints).
//! - [`tensors`]: safetensors reading and writing.
//! - [`reference`]: checks against Open3D's golden vectors.
//! - [`error`]: the crate's error type.
//!
//! No cargo features.

#![warn(missing_docs)]

#[macro_use]
mod simd;

pub mod bf16;
pub mod cconv;
pub mod cconv_net;
pub mod dpi_net;
pub mod error;
pub mod gemm;
pub mod layers;
pub mod mcconv;
pub mod micelle_net;
pub mod net_basis;
pub mod pcnn;
pub mod pool;
pub mod profile;
pub mod reference;
pub mod tensors;
pub mod train;

/// The frame interval of the data (50 fps).
pub const FRAME_DT: f32 = 0.02;

/// DeepLagrangianFluids' gravity (m/s²), the default of both networks.
pub const DLF_GRAVITY: [f32; 3] = [0.0, -9.81, 0.0];

/// Serde default of a model's or a run's frame interval: files and recipes
/// from before it was a setting are at 50 fps.
pub(crate) fn default_frame_dt() -> f32 {
    FRAME_DT
}

/// The frame interval is written only where it is not the default, so that
/// the settings of a run begun before it existed still match its checkpoint's.
pub(crate) fn is_default_frame_dt(dt: &f32) -> bool {
    *dt == FRAME_DT
}

/// Positions and velocities of one frame.
pub type PosVel = (Vec<[f32; 3]>, Vec<[f32; 3]>);

pub use cconv_net::CConvNet;
pub use error::LearnError;
pub use micelle_net::MicelleNet;
pub use train::Trainable;
