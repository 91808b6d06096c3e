//! The cell-major form's plan ([`super::cellwise`]): a geometry's output rows
//! in blocks, each with its occupied (output point, cell) pairs grouped by
//! cell, and the rule for when a geometry gets one. Built from the geometry's
//! cell offsets alone, once per geometry ([`super::geometry::ConvGeometry`]
//! keeps it).

/// Where the cell-major form is the faster, measured conv by conv (`micelle bench
/// --conv-forms`, docs/training/conv_forms.txt): below this share of occupied
/// (output point, cell) pairs, forward and backward — above it each cell's
/// product is written and added apart while the columns' GEMM sums all cells in
/// registers; and the backward of every M-CConv (more inputs than outputs, where
/// its forward is the slower one).
const MAX_FILL: f64 = 0.7;

/// What a plan is built from: a geometry's shape and its cell offsets
/// (`cell_splits`, n_out·cells + 1 of them).
#[derive(Clone, Copy, Debug)]
pub(crate) struct PlanShape<'a> {
    /// Kernel cells.
    pub cells: usize,
    /// Input points.
    pub n_in: usize,
    /// Output points.
    pub n_out: usize,
    /// Entries of cell c of output point q: `cell_splits[q·cells + c] .. [.. + 1]`.
    pub cell_splits: &'a [u32],
}

/// The share of the `slots` (output point, cell) pairs with entries.
pub(crate) fn fill(cell_splits: &[u32], slots: usize) -> f64 {
    if slots == 0 {
        return 0.0;
    }
    let occupied = cell_splits[..=slots]
        .windows(2)
        .filter(|w| w[1] > w[0])
        .count();
    occupied as f64 / slots as f64
}

/// Output rows per block: each block's cell-major pairs (A: pairs × cin) stay in
/// cache while its 64 products read them (one plan over all rows made A tens of
/// megabytes for CConv's particle convs and the products twice as slow as the
/// columns), and a conv of a hundred micelles still has a block for each core.
pub(super) fn block_rows(n_out: usize) -> usize {
    n_out.div_ceil(8).clamp(16, 128)
}

/// The cell-major plan of a geometry: its output rows in blocks, each with its
/// occupied (output point, cell) pairs grouped by cell. Built once per geometry
/// (every layer, forward and backward, uses it); `None` from [`CellPlan::new`]
/// where the columns are the faster.
#[derive(Clone, Debug)]
pub(crate) struct CellPlan {
    /// Whether the forward runs cell-major too (fill below [`MAX_FILL`]).
    pub(super) forward: bool,
    /// Blocks of [`block_rows`] output rows each (the last one shorter).
    pub(super) blocks: Vec<BlockPairs>,
}

/// Block rows q0..q1: cell c's points are `rows[starts[c]..starts[c + 1]]`, ascending.
#[derive(Clone, Debug)]
pub(super) struct BlockPairs {
    pub(super) q0: usize,
    pub(super) q1: usize,
    pub(super) starts: Vec<usize>,
    pub(super) rows: Vec<u32>,
}

impl CellPlan {
    /// The plan of `geom`, or `None` where the columns are the faster
    /// ([`MAX_FILL`]).
    pub(crate) fn new(shape: PlanShape<'_>) -> Option<CellPlan> {
        let PlanShape {
            cells,
            n_in,
            n_out,
            cell_splits,
        } = shape;
        if n_out * cells == 0 {
            return None;
        }
        let sparse = fill(cell_splits, n_out * cells) < MAX_FILL;
        let pooling = n_in > n_out;
        (sparse || pooling).then(|| CellPlan {
            forward: sparse,
            ..Self::build(shape)
        })
    }

    /// The plan of a geometry whatever its fill.
    pub(crate) fn build(shape: PlanShape<'_>) -> CellPlan {
        let PlanShape {
            cells,
            n_out,
            cell_splits,
            ..
        } = shape;
        let rows = block_rows(n_out);
        let splits = &cell_splits[..=n_out * cells];
        let occupied = |q: usize, c: usize| splits[q * cells + c + 1] > splits[q * cells + c];
        let blocks: Vec<BlockPairs> = (0..n_out.div_ceil(rows))
            .map(|t| {
                let (q0, q1) = (t * rows, ((t + 1) * rows).min(n_out));
                let mut starts = vec![0usize; cells + 1];
                for q in q0..q1 {
                    for c in 0..cells {
                        starts[c + 1] += occupied(q, c) as usize;
                    }
                }
                for c in 0..cells {
                    starts[c + 1] += starts[c];
                }
                let mut cursor = starts.clone();
                let mut rows = vec![0u32; starts[cells]];
                for q in q0..q1 {
                    for c in 0..cells {
                        if occupied(q, c) {
                            rows[cursor[c]] = q as u32;
                            cursor[c] += 1;
                        }
                    }
                }
                BlockPairs {
                    q0,
                    q1,
                    starts,
                    rows,
                }
            })
            .collect();
        CellPlan {
            forward: true,
            blocks,
        }
    }
}

impl BlockPairs {
    pub(super) fn pairs(&self) -> usize {
        self.rows.len()
    }

    pub(super) fn cell(&self, c: usize) -> (usize, &[u32]) {
        let (s, e) = (self.starts[c], self.starts[c + 1]);
        (s, &self.rows[s..e])
    }
}
