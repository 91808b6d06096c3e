//! A filter basis: where a neighbour's features land in a continuous
//! convolution's kernel (docs/cconv.md, "Filter bases"). For the neighbours of
//! one output point, at relative positions d = x_i − x within the search radius
//! R, a basis names `TAPS` kernel cells per pair and their weights; the geometry
//! ([`super::geometry::ConvGeometry`]) multiplies them by the window and the
//! normalisation, sorts them by cell, and every convolution form, forward and
//! backward, runs on the result. CConv's trilinear cube
//! ([`super::trilinear::TrilinearCube`]) is the first basis; another (a spline,
//! kernel points, SPH cells) is a file that implements this trait, passed to
//! [`super::geometry::ConvGeometry::build_in`] or `from_neighbors_in`.

/// How a relative position becomes taps into the kernel's cells.
pub trait FilterBasis: Sync {
    /// Kernel cells each pair touches (with repeats where a pair's weight
    /// falls on fewer).
    const TAPS: usize;

    /// Kernel cells: the kernel is (cells·Cin × Cout); at most 65,536.
    fn cells(&self) -> usize;

    /// The taps of one pair at relative position `d` (`‖d‖ ≤ R = 1 /
    /// inv_radius`): `TAPS` cells and their weights, written to `cells` and
    /// `weights` (each `TAPS` long). Implementations should be
    /// `#[inline(always)]`: the geometry calls this in loops compiled for the
    /// CPU's widest vectors.
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]);

    /// The taps of one output point's neighbours: pair k at relative position
    /// `rel[k]` gets the cells `cells[k·TAPS..(k + 1)·TAPS]` and their weights
    /// at the same places of `weights`. `rel` is scratch: a basis may
    /// overwrite it. [`FilterBasis::pair_taps`] pair by pair unless a basis does
    /// a whole row better (CConv's cube map vectorises over the row).
    #[inline(always)]
    fn row_taps(
        &self,
        rel: &mut [[f32; 3]],
        inv_radius: f32,
        cells: &mut [u16],
        weights: &mut [f32],
    ) {
        for ((d, c), w) in rel
            .iter()
            .zip(cells.chunks_exact_mut(Self::TAPS))
            .zip(weights.chunks_exact_mut(Self::TAPS))
        {
            self.pair_taps(*d, inv_radius, c, w);
        }
    }
}
