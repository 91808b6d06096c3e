//! Continuous convolutions (Ummenhofer et al. 2020; Open3D's ContinuousConv):
//! [`geometry`] builds the per-pair filter cells and coefficients once per point
//! configuration in a [`basis`] ([`trilinear`]: CConv's; [`bspline`]: SplineCNN's; [`kernel_points`]: KPConv's;
//! [`sph_cells`]: SPNets' ConvSP), [`op`] runs the forward and backward kernels over it.

pub mod basis;
pub mod bspline;
pub mod cellwise;
mod columns;
pub mod geometry;
pub mod kernel_points;
pub mod op;
mod plan;
mod shared;
pub mod sph_cells;
mod transform_first;
pub mod trilinear;

pub use basis::FilterBasis;
pub use bspline::BSpline;
pub use columns::KeptColumns;
pub use geometry::{ConvConfig, ConvGeometry, Radius};
pub use kernel_points::KernelPoints;
pub use op::{ConvGrads, ConvWeights, conv_backward, conv_forward};
pub use sph_cells::SphCells;
pub use trilinear::{CoordinateMapping, TrilinearCube};
