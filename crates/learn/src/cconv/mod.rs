//! Continuous convolutions (Ummenhofer et al. 2020; Open3D's ContinuousConv):
//! [`geometry`] builds the per-pair filter cells and coefficients once per point
//! configuration, [`op`] runs the forward and backward kernels over it.

pub mod cellwise;
pub mod geometry;
pub mod op;

pub use geometry::{ConvConfig, ConvGeometry, CoordinateMapping, Radius};
pub use op::{ConvGrads, conv_backward, conv_forward};
