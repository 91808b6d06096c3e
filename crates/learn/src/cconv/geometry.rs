//! Geometry of a continuous convolution (docs/cconv_spec.md §2): for every (output point,
//! neighbour) pair the filter cells its basis taps (8 for CConv's trilinear
//! cube) and their coefficients `a · w_j / ψ` — window a, basis weight w_j,
//! normalisation ψ. It depends only on positions, so a network step builds it
//! once per point-set pair and every layer, forward and backward, reuses it
//! (docs/cconv.md, "Speed").

use super::basis::FilterBasis;
use super::plan::{CellPlan, PlanShape};
pub use super::trilinear::CoordinateMapping;
use super::trilinear::TrilinearCube;
use crate::pool::{F32, Pooled, U32};
use micelle_core::neighbors::{NeighborList, PointGrid, SearchParams};
use rayon::prelude::*;
use std::sync::OnceLock;

/// Settings of one continuous convolution (docs/cconv_spec.md §1.1, §2).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConvConfig {
    /// Filter cells [D, H, W] along (z, y, x). Default [4, 4, 4].
    pub kernel_size: [usize; 3],
    /// Default volume preserving.
    pub mapping: CoordinateMapping,
    /// Default true.
    pub align_corners: bool,
    /// Divide by ψ (sum of window values, or neighbour count). Default false.
    pub normalize: bool,
    /// Poly6-style window `clamp((1 - |d|²/R²)³, 0, 1)`. Default true.
    pub window: bool,
    /// Skip input points bit-equal to the output point. Default true.
    pub ignore_query_point: bool,
    /// Filter offset (used only without align_corners). Default 0.
    pub offset: [f32; 3],
}

impl Default for ConvConfig {
    fn default() -> Self {
        Self {
            kernel_size: [4, 4, 4],
            mapping: CoordinateMapping::BallToCubeVolumePreserving,
            align_corners: true,
            normalize: false,
            window: true,
            ignore_query_point: true,
            offset: [0.0; 3],
        }
    }
}

impl ConvConfig {
    /// Number of filter cells D·H·W.
    pub fn cells(&self) -> usize {
        self.kernel_size.iter().product()
    }

    /// The filter basis of these settings: CConv's trilinear cube.
    pub fn trilinear(&self) -> TrilinearCube {
        TrilinearCube {
            kernel_size: self.kernel_size,
            mapping: self.mapping,
            align_corners: self.align_corners,
            offset: self.offset,
        }
    }
}

/// The model's filter extent `radius_scale · 6 · r` = 0.225 m, as f32 (docs/cconv_spec.md §1.1).
pub const DLF_EXTENT: f32 = 0.225;

/// Search radius of an extent: `0.5 · extent` in f32 (Open3D's `extent / 2`).
pub const fn radius_of_extent(extent: f32) -> f32 {
    0.5 * extent
}

/// The window `clamp((1 - s)³, 0, 1)` of s = |d|²/R² (docs/cconv_spec.md §2.6).
#[inline(always)]
pub fn window(s: f32) -> f32 {
    let t = 1.0 - s;
    (t * t * t).clamp(0.0, 1.0)
}

/// Radius of the fixed-radius search of a convolution: one for all output points
/// (the model), or one per output point (M-CConv's per-micelle radius).
#[derive(Clone, Debug, PartialEq)]
pub enum Radius<'a> {
    /// The same radius R for every output point (m).
    Fixed(f32),
    /// Radius of each output point (m).
    PerPoint(&'a [f32]),
}

/// Geometry of one (input points → output points) convolution.
///
/// Every (output point q, neighbour i) pair touches 8 filter cells; the 8·pairs
/// (input point, coefficient) entries are stored grouped by (q, cell), so a
/// kernel sums each cell of q in registers and writes it once.
#[derive(Clone, Debug, Default)]
pub struct ConvGeometry {
    /// Kernel cells D·H·W.
    pub cells: usize,
    /// Number of input points.
    pub n_in: usize,
    /// Neighbour lists of the output points (CSR, with squared distances).
    pub neighbors: NeighborList,
    /// Entries of cell c of output point q: `cell_splits[q·cells + c] ..
    /// cell_splits[q·cells + c + 1]` (n_out·cells + 1 offsets).
    pub cell_splits: Pooled<u32>,
    /// Input point of each entry (pairs × taps; the pool's buffers, back to it
    /// with the geometry: the largest buffers a step makes).
    pub entry_input: Pooled<u32>,
    /// Coefficient `a · w_j / ψ` of each entry (pairs × taps).
    pub entry_coef: Pooled<f32>,
    /// The cell-major plan, built on first use (none where the columns are the
    /// faster).
    pub(crate) cell_plan: OnceLock<Option<CellPlan>>,
}

impl ConvGeometry {
    /// Number of output points.
    pub fn n_out(&self) -> usize {
        self.neighbors.num_queries()
    }

    /// The output points with a neighbour, ascending. The others are their bias in a conv's forward pass and
    /// add nothing in the backward one (the walls → fluid conv: about half the
    /// particles are away from the walls).
    pub(crate) fn rows_with_pairs(&self) -> Pooled<u32> {
        let mut rows = U32.buffer(self.n_out(), false);
        let splits = &self.neighbors.row_splits;
        let mut kept = 0;
        for q in 0..self.n_out() {
            if splits[q + 1] > splits[q] {
                rows[kept] = q as u32;
                kept += 1;
            }
        }
        rows.truncate_rows(kept);
        rows
    }

    /// The share of (output point, cell) pairs with entries.
    pub fn fill(&self) -> f64 {
        super::plan::fill(&self.cell_splits, self.n_out() * self.cells)
    }

    /// What its cell-major plan is built from.
    pub(crate) fn plan_shape(&self) -> PlanShape<'_> {
        PlanShape {
            cells: self.cells,
            n_in: self.n_in,
            n_out: self.n_out(),
            cell_splits: &self.cell_splits,
        }
    }

    /// The cell-major plan of this geometry, `None` when it is too full for it
    /// (built on the first call).
    pub(crate) fn cell_plan(&self) -> Option<&CellPlan> {
        self.cell_plan
            .get_or_init(|| CellPlan::new(self.plan_shape()))
            .as_ref()
    }

    /// The entries of output point q's cell c.
    #[inline(always)]
    pub fn cell_entries(&self, q: usize, c: usize) -> std::ops::Range<usize> {
        let k = q * self.cells + c;
        self.cell_splits[k] as usize..self.cell_splits[k + 1] as usize
    }

    /// Neighbour count of every output point (as f32, e.g. the loss weights).
    pub fn counts(&self) -> Vec<f32> {
        (0..self.n_out())
            .map(|q| self.neighbors.count(q) as f32)
            .collect()
    }

    /// Builds the geometry of `inp → out` for `cfg` (allocating a grid; see
    /// [`ConvGeometry::from_grid`] to reuse one over static input points).
    pub fn build(
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        radius: Radius<'_>,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        Self::build_in(&cfg.trilinear(), inp, out, radius, cfg)
    }

    /// [`ConvGeometry::build`] in another filter basis (`cfg`'s window,
    /// normalisation and query-point rule; its kernel size and mapping are the
    /// trilinear cube's and unused here).
    pub fn build_in<B: FilterBasis>(
        basis: &B,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        radius: Radius<'_>,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        let max_r = match &radius {
            Radius::Fixed(r) => *r,
            Radius::PerPoint(rs) => rs.iter().copied().fold(1e-6f32, f32::max),
        };
        let grid = PointGrid::new(inp, max_r);
        let neighbors = search(&grid, out, &radius, cfg);
        Self::from_neighbors_in(basis, inp, out, neighbors, radius, cfg)
    }

    /// Builds the geometry with a prebuilt grid over `inp` (whose radius must be
    /// at least the largest search radius).
    pub fn from_grid(
        grid: &PointGrid,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        radius: Radius<'_>,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        Self::from_grid_in(&cfg.trilinear(), grid, inp, out, radius, cfg)
    }

    /// [`ConvGeometry::from_grid`] in the filter basis `basis`.
    pub fn from_grid_in<B: FilterBasis>(
        basis: &B,
        grid: &PointGrid,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        radius: Radius<'_>,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        let neighbors = search(grid, out, &radius, cfg);
        Self::from_neighbors_in(basis, inp, out, neighbors, radius, cfg)
    }

    /// Builds the geometry for given neighbour lists (rows = output points, with
    /// squared distances), e.g. the members of each micelle in M-CConv.
    pub fn from_neighbors(
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        neighbors: NeighborList,
        radius: Radius<'_>,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        Self::from_neighbors_in(&cfg.trilinear(), inp, out, neighbors, radius, cfg)
    }

    /// [`ConvGeometry::from_neighbors`] in the filter basis `basis`.
    pub fn from_neighbors_in<B: FilterBasis>(
        basis: &B,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        neighbors: NeighborList,
        radius: Radius<'_>,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        assert_eq!(
            neighbors.num_queries(),
            out.len(),
            "one neighbour row per output point"
        );
        let cells = basis.cells();
        assert!(cells <= u16::MAX as usize + 1, "kernel has too many cells");
        let entries = B::TAPS * neighbors.num_pairs();
        let n_out = out.len();
        assert!(
            entries < u32::MAX as usize,
            "too many neighbour pairs for one convolution"
        );
        // Every entry and offset is written below: reused buffers need no zeroing.
        let mut entry_input = U32.matrix(neighbors.num_pairs(), B::TAPS, false);
        let mut entry_coef = F32.matrix(neighbors.num_pairs(), B::TAPS, false);
        let mut cell_splits = U32.buffer(n_out * cells + 1, false);
        const ROWS: usize = 128;
        let blocks = neighbors
            .row_blocks_mut(&mut entry_input, B::TAPS, ROWS)
            .into_iter()
            .zip(neighbors.row_blocks_mut(&mut entry_coef, B::TAPS, ROWS))
            .zip(cell_splits[..n_out * cells].chunks_mut(ROWS * cells));
        blocks.collect::<Vec<_>>().into_par_iter().for_each_init(
            BlockScratch::default,
            |tmp, (((r0, r1, input), (_, _, coef)), splits)| {
                let block = Block {
                    rows: r0..r1,
                    input,
                    coef,
                    splits,
                };
                fill_block(basis, &neighbors, inp, out, &radius, cfg, block, tmp);
            },
        );
        cell_splits[n_out * cells] = entries as u32;
        ConvGeometry {
            cells,
            n_in: inp.len(),
            neighbors,
            cell_splits,
            entry_input,
            entry_coef,
            cell_plan: OnceLock::new(),
        }
    }
}

/// The neighbours of `out` in `grid` within `radius`, under `cfg`'s query-point rule.
fn search(
    grid: &PointGrid,
    out: &[[f32; 3]],
    radius: &Radius<'_>,
    cfg: &ConvConfig,
) -> NeighborList {
    let params = |r: f32| SearchParams::new(r).ignore_query_point(cfg.ignore_query_point);
    match radius {
        Radius::Fixed(r) => {
            let mut list = NeighborList::default();
            grid.query_into(out, params(*r), &mut list);
            list
        }
        Radius::PerPoint(rs) => {
            assert_eq!(rs.len(), out.len(), "one radius per output point");
            let max_r = rs.iter().copied().fold(1e-6f32, f32::max);
            let mut wide = NeighborList::default();
            grid.query_into(out, params(max_r), &mut wide);
            filter_per_point(&wide, rs)
        }
    }
}

/// The part of the geometry that one task fills: rows `rows`, their entries
/// (from entry TAPS·row_splits[rows.start]) and their cell offsets.
struct Block<'a> {
    rows: std::ops::Range<usize>,
    input: &'a mut [u32],
    coef: &'a mut [f32],
    splits: &'a mut [u32],
}

/// A task's reusable buffers: per pair of the current row, the relative
/// position and window value, then its taps.
#[derive(Default)]
struct BlockScratch {
    rel: Vec<[f32; 3]>,
    window: Vec<f32>,
    tap_cells: Vec<u16>,
    tap_weights: Vec<f32>,
    cursor: Vec<u32>,
}

dispatch!(fill_block<B: FilterBasis>(basis: &B, nb: &NeighborList, inp: &[[f32; 3]], out: &[[f32; 3]], radius: &Radius<'_>, cfg: &ConvConfig, block: Block<'_>, tmp: &mut BlockScratch) => fill_block_body);

/// Coefficients of the rows of one block (docs/cconv_spec.md §2.3–2.6), sorted by cell per row.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn fill_block_body<B: FilterBasis>(
    basis: &B,
    nb: &NeighborList,
    inp: &[[f32; 3]],
    out: &[[f32; 3]],
    radius: &Radius<'_>,
    cfg: &ConvConfig,
    block: Block<'_>,
    tmp: &mut BlockScratch,
) {
    let (cells, taps) = (basis.cells(), B::TAPS);
    let Block {
        rows,
        input: ei,
        coef: ec,
        splits,
    } = block;
    let r0 = rows.start;
    let block_base = taps * nb.row_splits[r0];
    tmp.cursor.resize(cells, 0);
    for q in rows {
        let r = match radius {
            Radius::Fixed(r) => *r,
            Radius::PerPoint(rs) => rs[q],
        };
        let inv_r = 1.0 / r;
        let inv_r2 = 1.0 / (r * r);
        let (s0, s1) = (nb.row_splits[q], nb.row_splits[q + 1]);
        let o = out[q];
        // Pass 1: relative positions (a gather, bounds-checked), then the
        // window and the basis's taps as plain loops over contiguous arrays,
        // which the compiler vectorises (no closures: they would not inherit
        // the target features of this function).
        let m = s1 - s0;
        tmp.rel.resize(m, [0.0; 3]);
        tmp.window.resize(m, 0.0);
        tmp.tap_cells.resize(m * taps, 0);
        tmp.tap_weights.resize(m * taps, 0.0);
        for k in 0..m {
            let p = inp[nb.indices[s0 + k] as usize];
            tmp.rel[k] = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        }
        let mut psi = 0.0f32;
        for (w, &d2) in tmp.window.iter_mut().zip(&nb.dist_sq[s0..s1]) {
            *w = if cfg.window { window(d2 * inv_r2) } else { 1.0 };
            psi += *w;
        }
        let scale = if cfg.normalize && psi != 0.0 {
            1.0 / psi
        } else {
            1.0
        };
        basis.row_taps(
            &mut tmp.rel,
            inv_r,
            &mut tmp.tap_cells,
            &mut tmp.tap_weights,
        );
        // Pass 2: coefficients, then a counting sort of the row's entries by cell.
        for (w, &a) in tmp.tap_weights.chunks_exact_mut(taps).zip(&tmp.window) {
            for wj in w {
                *wj = a * *wj * scale;
            }
        }
        let starts = &mut splits[(q - r0) * cells..][..cells];
        starts.fill(0);
        for &c in &tmp.tap_cells {
            starts[c as usize] += 1;
        }
        let mut at = (taps * s0) as u32;
        for (st, cur) in starts.iter_mut().zip(tmp.cursor.iter_mut()) {
            let count = *st;
            *st = at;
            *cur = at;
            at += count;
        }
        let pair_taps = tmp
            .tap_cells
            .chunks_exact(taps)
            .zip(tmp.tap_weights.chunks_exact(taps));
        for (&i, (c, w)) in nb.indices[s0..s1].iter().zip(pair_taps) {
            for (&cell, &coef) in c.iter().zip(w) {
                let slot = &mut tmp.cursor[cell as usize];
                let e = *slot as usize - block_base;
                *slot += 1;
                ei[e] = i;
                ec[e] = coef;
            }
        }
    }
}

/// Keeps the pairs of each row q within its own radius `rs[q]`.
fn filter_per_point(wide: &NeighborList, rs: &[f32]) -> NeighborList {
    let mut out = NeighborList::default();
    out.row_splits.push(0);
    for q in 0..wide.num_queries() {
        let r2 = rs[q] * rs[q];
        for (&i, &d2) in wide.neighbors(q).iter().zip(wide.distances_sq(q)) {
            if d2 <= r2 {
                out.indices.push(i);
                out.dist_sq.push(d2);
            }
        }
        out.row_splits.push(out.indices.len());
    }
    out
}
