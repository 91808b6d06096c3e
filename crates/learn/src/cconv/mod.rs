//! Continuous convolutions (Ummenhofer et al. 2020; Open3D's ContinuousConv):
//! [`geometry`] builds the per-pair filter cells and coefficients once per point
//! configuration in a [`basis`] ([`trilinear`]: CConv's), [`op`] runs the forward and backward kernels over it.

pub mod basis;
pub mod cellwise;
mod columns;
pub mod geometry;
pub mod op;
mod plan;
mod shared;
mod transform_first;
pub mod trilinear;

pub use basis::FilterBasis;
pub use columns::KeptColumns;
pub use geometry::{ConvConfig, ConvGeometry, Radius};
pub use op::{ConvGrads, ConvWeights, conv_backward, conv_forward};
pub use trilinear::{CoordinateMapping, TrilinearCube};
