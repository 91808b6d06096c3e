//! Learned fluids for micelle: the continuous convolution (forward and backward),
//! the CConv network of Ummenhofer et al. 2020 with its published weights, and
//! the reference checks against Open3D's golden vectors.
//!
//! - [`cconv`]: the op (geometry + tiled kernels).
//! - [`gemm`]: matrix products used inside the kernels.
//! - [`bf16`]: the opt-in bfloat16 products (AMX tiles where present).
//! - [`mcconv`]: Micelle-CConv (a conv per micelle, interpolated back).
//! - [`micelle_net`]: the Micelle network: forward, backward, loss, NN-RK2 rollouts.
//! - [`net`]: the CConv network (inference).
//! - [`projection`]: optional projection of a rollout back into its container.
//! - [`tensors`]: safetensors reading and writing.
//! - [`reference`]: checks against Open3D's golden vectors.
//! - [`eval`]: n+1, n+2 and whole-sequence errors on ground-truth scenes.
//! - [`train`]: the CConv backward pass, the 2-step loss, Adam, the trainer.
//!
//! No cargo features.

#![warn(missing_docs)]

#[macro_use]
mod simd;

pub mod bf16;
pub mod cconv;
pub mod eval;
pub mod gemm;
pub mod mcconv;
pub mod micelle_net;
pub mod net;
pub mod projection;
pub mod reference;
pub mod tensors;
pub mod train;
