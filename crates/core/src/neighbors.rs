//! Fixed-radius neighbour search (docs/cconv_spec.md §2.2).
//!
//! A point `x_i` is a neighbour of the query `x` iff `|x_i - x|² <= R²`, with the
//! squared distance computed in f32 as `(dx² + dy²) + dz²` — the same inclusive test
//! as Open3D's `FixedRadiusSearch`. With `ignore_query_point`, input points whose three
//! coordinates are bit-equal to the query's are skipped (the particle itself in a
//! fluid→fluid convolution, and any exact duplicate of it).
//!
//! The fast path is a uniform grid of cell size ≥ R: points are counting-sorted by cell
//! so that the 3×3×3 block around a query is nine contiguous runs of the sorted array,
//! each tested four points at a time (SSE, same arithmetic as the scalar test).
//! The result is CSR storage ([`NeighborList`]). [`search_naive`] is the O(N·M)
//! reference the tests compare against.

use rayon::prelude::*;

/// Squared distance `|b - a|²` in f32, summed as `(dx² + dy²) + dz²`.
///
/// Every caller that decides "inside the radius" uses this one function so the
/// inclusive boundary is decided identically everywhere.
#[inline(always)]
pub fn dist_sq(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    let dx = b[0] - a[0];
    let dy = b[1] - a[1];
    let dz = b[2] - a[2];
    (dx * dx + dy * dy) + dz * dz
}

#[inline(always)]
fn bit_equal(a: &[f32; 3], b: &[f32; 3]) -> bool {
    a[0].to_bits() == b[0].to_bits()
        && a[1].to_bits() == b[1].to_bits()
        && a[2].to_bits() == b[2].to_bits()
}

/// Neighbour lists in CSR form: the neighbours of query `q` are
/// `indices[row_splits[q]..row_splits[q + 1]]`, with their squared distances at the
/// same positions of `dist_sq`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NeighborList {
    /// Prefix sums of the per-query counts; length = number of queries + 1.
    pub row_splits: Vec<usize>,
    /// Index into the searched point set of each neighbour.
    pub indices: Vec<u32>,
    /// Squared distance `|x_i - x|²` (m²) of each neighbour, f32 as in Open3D.
    pub dist_sq: Vec<f32>,
}

impl NeighborList {
    /// Number of query points.
    pub fn num_queries(&self) -> usize {
        self.row_splits.len().saturating_sub(1)
    }

    /// Total number of (query, neighbour) pairs.
    pub fn num_pairs(&self) -> usize {
        self.indices.len()
    }

    /// Neighbour indices of query `q`.
    pub fn neighbors(&self, q: usize) -> &[u32] {
        &self.indices[self.row_splits[q]..self.row_splits[q + 1]]
    }

    /// Squared distances of the neighbours of query `q`.
    pub fn distances_sq(&self, q: usize) -> &[f32] {
        &self.dist_sq[self.row_splits[q]..self.row_splits[q + 1]]
    }

    /// Number of neighbours of query `q`.
    pub fn count(&self, q: usize) -> usize {
        self.row_splits[q + 1] - self.row_splits[q]
    }

    /// Mean number of neighbours per query (0 for no queries).
    pub fn mean_count(&self) -> f64 {
        if self.num_queries() == 0 {
            0.0
        } else {
            self.num_pairs() as f64 / self.num_queries() as f64
        }
    }

    /// Splits per-pair data (`per_pair` elements per neighbour slot) into blocks
    /// of about `rows_per_block` rows: `(first_row, end_row, elements of those
    /// rows)`. The blocks are disjoint, so they can be filled in parallel
    /// without locks.
    pub fn row_blocks_mut<'a, T>(
        &self,
        data: &'a mut [T],
        per_pair: usize,
        rows_per_block: usize,
    ) -> Vec<(usize, usize, &'a mut [T])> {
        assert_eq!(
            data.len(),
            per_pair * self.num_pairs(),
            "per-pair data must have per_pair elements per neighbour"
        );
        let n = self.num_queries();
        let step = rows_per_block.max(1);
        let mut blocks = Vec::with_capacity(n / step + 1);
        let mut rest = data;
        let mut start = 0;
        while start < n {
            let end = (start + step).min(n);
            let (head, tail) =
                rest.split_at_mut(per_pair * (self.row_splits[end] - self.row_splits[start]));
            blocks.push((start, end, head));
            rest = tail;
            start = end;
        }
        blocks
    }

    fn clear(&mut self) {
        self.row_splits.clear();
        self.indices.clear();
        self.dist_sq.clear();
    }
}

/// Parameters of a fixed-radius search.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SearchParams {
    /// Search radius R in metres (inclusive). CConv uses R = 0.1125 (4.5 r).
    pub radius: f32,
    /// Skip input points bit-equal to the query point (Open3D's
    /// `ignore_query_point`). Default true, as in every CConv layer.
    pub ignore_query_point: bool,
    /// Run the query loop on the rayon pool. Default true.
    pub parallel: bool,
}

impl SearchParams {
    /// The CConv setting: the given radius, query point ignored, parallel.
    pub fn new(radius: f32) -> Self {
        Self {
            radius,
            ignore_query_point: true,
            parallel: true,
        }
    }

    /// Same parameters with `ignore_query_point` set to `ignore`.
    pub fn ignore_query_point(mut self, ignore: bool) -> Self {
        self.ignore_query_point = ignore;
        self
    }

    /// Same parameters with the parallel switch set to `parallel`.
    pub fn parallel(mut self, parallel: bool) -> Self {
        self.parallel = parallel;
        self
    }
}

/// Reference search: every query against every point, O(N·M). Neighbours come in
/// ascending index order.
pub fn search_naive(
    points: &[[f32; 3]],
    queries: &[[f32; 3]],
    params: SearchParams,
) -> NeighborList {
    assert_radius(params.radius);
    let r2 = params.radius * params.radius;
    let mut out = NeighborList::default();
    out.row_splits.push(0);
    for q in queries {
        for (i, p) in points.iter().enumerate() {
            if params.ignore_query_point && bit_equal(p, q) {
                continue;
            }
            let d2 = dist_sq(q, p);
            if d2 <= r2 {
                out.indices.push(i as u32);
                out.dist_sq.push(d2);
            }
        }
        out.row_splits.push(out.indices.len());
    }
    out
}

/// Neighbours of `queries` among `points` (allocates; see [`NeighborSearch`] to reuse
/// buffers across steps).
pub fn search(points: &[[f32; 3]], queries: &[[f32; 3]], params: SearchParams) -> NeighborList {
    let mut ws = NeighborSearch::default();
    let mut out = NeighborList::default();
    ws.search_into(points, queries, params, &mut out);
    out
}

/// Neighbours of each point within the same set (queries = points).
pub fn search_within(points: &[[f32; 3]], params: SearchParams) -> NeighborList {
    search(points, points, params)
}

/// The indices of `points` in the order of a grid of `cell`-sized cells (z, y,
/// x; input order within a cell): points near each other near each other in
/// the list, so that the neighbours of one are mostly the next one's.
pub fn cell_order(points: &[[f32; 3]], cell: f32) -> Vec<u32> {
    PointGrid::new(points, cell).sorted_index
}

/// The number of neighbours of each point among `points` within the radius:
/// the row lengths of [`search_within`], without building the lists.
pub fn count_within(points: &[[f32; 3]], params: SearchParams) -> Vec<u32> {
    PointGrid::new(points, params.radius).count_own(params)
}

fn assert_radius(radius: f32) {
    assert!(
        radius.is_finite() && radius > 0.0,
        "search radius must be finite and positive, got {radius}"
    );
}

/// Points one group of distance tests covers ([`hits`]): one SSE vector, part
/// of every x86-64 CPU (no run-time dispatch).
const LANES: usize = 4;

/// Which of `LANES` points (coordinates by axis) are neighbours of `q`, bit k
/// for point k: the test of [`PointGrid::visit`] on four points at once, with
/// [`dist_sq`]'s arithmetic in the same order (no fused multiply-add), so the
/// same decisions; a NaN distance compares false as in the scalar test.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn hits(q: &[f32; 3], r2: f32, ignore_query_point: bool, p: [&[f32; LANES]; 3]) -> u32 {
    use std::arch::x86_64::*;
    // SAFETY: SSE and SSE2 are part of x86-64 itself (every such CPU has them,
    // and the compiler assumes them for the whole crate); the intrinsics take
    // their operands by value and touch no memory.
    unsafe {
        let x = _mm_set_ps(p[0][3], p[0][2], p[0][1], p[0][0]);
        let y = _mm_set_ps(p[1][3], p[1][2], p[1][1], p[1][0]);
        let z = _mm_set_ps(p[2][3], p[2][2], p[2][1], p[2][0]);
        let dx = _mm_sub_ps(x, _mm_set1_ps(q[0]));
        let dy = _mm_sub_ps(y, _mm_set1_ps(q[1]));
        let dz = _mm_sub_ps(z, _mm_set1_ps(q[2]));
        let d2 = _mm_add_ps(
            _mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy)),
            _mm_mul_ps(dz, dz),
        );
        let inside = _mm_movemask_ps(_mm_cmple_ps(d2, _mm_set1_ps(r2))) as u32;
        if !ignore_query_point {
            return inside;
        }
        let bits = q.map(|v| v.to_bits() as i32);
        let own = _mm_and_si128(
            _mm_and_si128(
                _mm_cmpeq_epi32(_mm_castps_si128(x), _mm_set1_epi32(bits[0])),
                _mm_cmpeq_epi32(_mm_castps_si128(y), _mm_set1_epi32(bits[1])),
            ),
            _mm_cmpeq_epi32(_mm_castps_si128(z), _mm_set1_epi32(bits[2])),
        );
        inside & !(_mm_movemask_ps(_mm_castsi128_ps(own)) as u32)
    }
}

/// [`hits`] where SSE is not there: the scalar test point by point.
#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn hits(q: &[f32; 3], r2: f32, ignore_query_point: bool, p: [&[f32; LANES]; 3]) -> u32 {
    (0..LANES).fold(0, |mask, k| {
        let hit = is_neighbour(q, r2, ignore_query_point, &[p[0][k], p[1][k], p[2][k]]);
        mask | (hit as u32) << k
    })
}

/// The neighbour test of one point (the module doc's).
#[inline(always)]
fn is_neighbour(q: &[f32; 3], r2: f32, ignore_query_point: bool, p: &[f32; 3]) -> bool {
    dist_sq(q, p) <= r2 && !(ignore_query_point && bit_equal(p, q))
}

/// The `LANES` values of `axis` from `base` on.
#[inline(always)]
fn lanes(axis: &[f32], base: usize) -> &[f32; LANES] {
    axis[base..base + LANES]
        .try_into()
        .expect("a group of LANES points")
}

/// Queries handled by one rayon task. Large enough to amortise the per-task
/// buffers, small enough to balance load across cores.
const QUERY_CHUNK: usize = 512;

/// Upper bound on grid cells per point. A handful of far-away particles (a splash
/// that left the box) would otherwise make a dense grid over a huge, empty bounding
/// box; past this bound the cells are enlarged instead, which stays correct because
/// the search only needs cells at least as large as R.
const MAX_CELLS_PER_POINT: usize = 8;

/// A uniform grid over one point set, counting-sorted by cell (x fastest). Build it
/// once for points that do not move (container walls) and query it every step.
#[derive(Clone, Debug, Default)]
pub struct PointGrid {
    origin: [f64; 3],
    inv_cell: f64,
    dims: [usize; 3],
    /// `cell_start[c]..cell_start[c + 1]` is the sorted range of cell `c`.
    cell_start: Vec<u32>,
    /// Original index of each sorted point.
    sorted_index: Vec<u32>,
    /// Sorted copy of the positions by axis (x, y, z): the inner loop reads
    /// memory linearly and tests [`LANES`] points with vector instructions.
    sorted: [Vec<f32>; 3],
    /// Scratch: cell of each input point.
    cell_of: Vec<u32>,
    /// The radius the grid was built for.
    radius: f32,
}

impl PointGrid {
    /// A grid over `points` for searches of radius up to `radius`.
    pub fn new(points: &[[f32; 3]], radius: f32) -> PointGrid {
        let mut g = PointGrid::default();
        g.build(points, radius);
        g
    }

    /// The search radius the grid was built for.
    pub fn radius(&self) -> f32 {
        self.radius
    }

    /// Number of points in the grid.
    pub fn len(&self) -> usize {
        self.sorted_index.len()
    }

    /// True when the grid holds no points.
    pub fn is_empty(&self) -> bool {
        self.sorted_index.is_empty()
    }

    /// Rebuilds the grid over `points` (reusing its buffers).
    pub fn build(&mut self, points: &[[f32; 3]], radius: f32) {
        assert_radius(radius);
        assert!(
            points.len() < u32::MAX as usize,
            "neighbour search supports fewer than 2^32 points, got {}",
            points.len()
        );
        self.radius = radius;
        let n = points.len();
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                let v = p[a] as f64;
                // NaN compares false and is left out of the bounds; such a point is
                // clamped into the grid and can never be within R of anything.
                if v < lo[a] {
                    lo[a] = v;
                }
                if v > hi[a] {
                    hi[a] = v;
                }
            }
        }
        if n == 0 || lo.iter().any(|v| !v.is_finite()) || hi.iter().any(|v| !v.is_finite()) {
            lo = [0.0; 3];
            hi = [0.0; 3];
        }
        // Slightly larger than R: f32 rounding in the distance test may accept a
        // pair whose exact distance exceeds R by an ulp, which must still fall in
        // the 3×3×3 block.
        let mut cell = radius as f64 * (1.0 + 1e-4);
        let max_cells = (MAX_CELLS_PER_POINT * n).max(4096);
        let dims = loop {
            // Capped before the cast: a point flung 1e20 m away must enlarge the
            // cells, not wrap the count to zero.
            let d = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / cell).floor().min(1e12) as usize + 1);
            if d[0].saturating_mul(d[1]).saturating_mul(d[2]) <= max_cells {
                break d;
            }
            cell *= 2.0;
        };
        self.origin = lo;
        self.inv_cell = 1.0 / cell;
        self.dims = dims;
        let num_cells = dims[0] * dims[1] * dims[2];

        let mut cell_of = std::mem::take(&mut self.cell_of);
        cell_of.clear();
        cell_of.resize(n, 0);
        cell_of
            .par_iter_mut()
            .zip(points.par_iter())
            .with_min_len(4096)
            .for_each(|(c, p)| *c = self.cell_index(p) as u32);
        self.cell_of = cell_of;

        self.cell_start.clear();
        self.cell_start.resize(num_cells + 1, 0);
        for &c in &self.cell_of {
            self.cell_start[c as usize + 1] += 1;
        }
        for c in 0..num_cells {
            self.cell_start[c + 1] += self.cell_start[c];
        }
        self.sorted_index.clear();
        self.sorted_index.resize(n, 0);
        for axis in &mut self.sorted {
            axis.clear();
            axis.resize(n, 0.0);
        }
        // Stable counting sort: points keep their input order within a cell.
        let mut next: Vec<u32> = self.cell_start[..num_cells].to_vec();
        for (i, &c) in self.cell_of.iter().enumerate() {
            let slot = next[c as usize] as usize;
            next[c as usize] += 1;
            self.sorted_index[slot] = i as u32;
            for (axis, &v) in self.sorted.iter_mut().zip(&points[i]) {
                axis[slot] = v;
            }
        }
    }

    #[inline(always)]
    fn axis_cell(&self, v: f32, a: usize) -> isize {
        ((v as f64 - self.origin[a]) * self.inv_cell).floor() as isize
    }

    #[inline(always)]
    fn cell_index(&self, p: &[f32; 3]) -> usize {
        let c =
            [0, 1, 2].map(|a| self.axis_cell(p[a], a).clamp(0, self.dims[a] as isize - 1) as usize);
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    /// Appends the neighbours of `q` to `idx`/`d2s`; returns how many were added.
    #[inline]
    fn query(
        &self,
        q: &[f32; 3],
        r2: f32,
        ignore_query_point: bool,
        idx: &mut Vec<u32>,
        d2s: &mut Vec<f32>,
    ) -> usize {
        let before = idx.len();
        self.visit(q, r2, ignore_query_point, |i, d2| {
            idx.push(i);
            d2s.push(d2);
        });
        idx.len() - before
    }

    /// Calls `f(index, squared distance)` for every neighbour of `q`, in the
    /// order of [`PointGrid::query_into`].
    fn visit(&self, q: &[f32; 3], r2: f32, ignore_query_point: bool, mut f: impl FnMut(u32, f32)) {
        self.for_each_run(q, |run| {
            self.for_each_group(q, r2, ignore_query_point, run, |s0, mut mask| {
                while mask != 0 {
                    let s = s0 + mask.trailing_zeros() as usize;
                    f(self.sorted_index[s], dist_sq(q, &self.sorted_point(s)));
                    mask &= mask - 1;
                }
            })
        });
    }

    /// The number of neighbours of `q` ([`PointGrid::visit`]'s calls).
    fn count(&self, q: &[f32; 3], r2: f32, ignore_query_point: bool) -> u32 {
        let mut n = 0;
        self.for_each_run(q, |run| {
            self.for_each_group(q, r2, ignore_query_point, run, |_, mask| {
                n += mask.count_ones()
            })
        });
        n
    }

    /// The runs of sorted points in the 3×3×3 cells around `q`: one per row
    /// of three cells along x.
    #[inline(always)]
    fn for_each_run(&self, q: &[f32; 3], mut run: impl FnMut(std::ops::Range<usize>)) {
        let [nx, ny, nz] = self.dims.map(|d| d as isize);
        let c = [0, 1, 2].map(|a| self.axis_cell(q[a], a));
        let x0 = (c[0] - 1).max(0);
        let x1 = (c[0] + 1).min(nx - 1);
        if x0 > x1 {
            return;
        }
        for z in (c[2] - 1).max(0)..=(c[2] + 1).min(nz - 1) {
            for y in (c[1] - 1).max(0)..=(c[1] + 1).min(ny - 1) {
                let row = (nx * (y + ny * z)) as usize;
                let start = self.cell_start[row + x0 as usize] as usize;
                let end = self.cell_start[row + x1 as usize + 1] as usize;
                run(start..end);
            }
        }
    }

    /// The sorted point `s`.
    #[inline(always)]
    fn sorted_point(&self, s: usize) -> [f32; 3] {
        [0, 1, 2].map(|a| self.sorted[a][s])
    }

    /// The neighbour test over the sorted points of `run`, [`LANES`] at a
    /// time without branches ([`hits`]): `group(s0, mask)` with bit k of
    /// `mask` set when point s0 + k is a neighbour, in ascending order.
    #[inline(always)]
    fn for_each_group(
        &self,
        q: &[f32; 3],
        r2: f32,
        ignore_query_point: bool,
        run: std::ops::Range<usize>,
        mut group: impl FnMut(usize, u32),
    ) {
        let [xs, ys, zs] = self.sorted.each_ref().map(|axis| &axis[run.clone()]);
        let full = xs.len() / LANES * LANES;
        for base in (0..full).step_by(LANES) {
            let points = [xs, ys, zs].map(|axis| lanes(axis, base));
            group(run.start + base, hits(q, r2, ignore_query_point, points));
        }
        let tail = (full..xs.len()).fold(0, |mask, s| {
            let hit = is_neighbour(q, r2, ignore_query_point, &[xs[s], ys[s], zs[s]]);
            mask | (hit as u32) << (s - full)
        });
        if tail != 0 {
            group(run.start + full, tail);
        }
    }

    /// R² of `params`, checked to be a positive radius the grid was built for.
    fn checked_r2(&self, params: SearchParams) -> f32 {
        assert_radius(params.radius);
        assert!(
            params.radius <= self.radius,
            "query radius {} exceeds the grid's radius {}",
            params.radius,
            self.radius
        );
        params.radius * params.radius
    }

    /// The number of neighbours of every query among the grid's points (the row
    /// lengths of [`PointGrid::query_into`], without building the lists).
    pub fn count_into(&self, queries: &[[f32; 3]], params: SearchParams) -> Vec<u32> {
        let r2 = self.checked_r2(params);
        let count = |q: &[f32; 3]| self.count(q, r2, params.ignore_query_point);
        if params.parallel {
            queries
                .par_iter()
                .with_min_len(QUERY_CHUNK)
                .map(count)
                .collect()
        } else {
            queries.iter().map(count).collect()
        }
    }
}

impl PointGrid {
    /// [`PointGrid::count_into`] with the grid's own points as the queries,
    /// asked in cell order: one query's cells are the next one's, still in
    /// cache (in input order each query fetches 27 cells afresh). Counts do not
    /// depend on the order, so they are [`PointGrid::count_into`]'s.
    fn count_own(&self, params: SearchParams) -> Vec<u32> {
        let own: Vec<[f32; 3]> = (0..self.len()).map(|s| self.sorted_point(s)).collect();
        let by_cell = self.count_into(&own, params);
        let mut out = vec![0u32; by_cell.len()];
        for (&i, c) in self.sorted_index.iter().zip(by_cell) {
            out[i as usize] = c;
        }
        out
    }

    /// Finds the neighbours of every query among the grid's points and writes them
    /// to `out` (previous contents replaced, allocations reused). `params.radius`
    /// must not exceed the radius the grid was built for.
    ///
    /// Within a query, neighbours are ordered by grid cell (z, y, x) and then by
    /// input index; the set equals [`search_naive`]'s.
    pub fn query_into(&self, queries: &[[f32; 3]], params: SearchParams, out: &mut NeighborList) {
        let r2 = self.checked_r2(params);
        out.clear();
        out.row_splits.reserve(queries.len() + 1);
        out.row_splits.push(0);
        let ignore = params.ignore_query_point;

        if !params.parallel || queries.len() <= QUERY_CHUNK {
            for q in queries {
                self.query(q, r2, ignore, &mut out.indices, &mut out.dist_sq);
                out.row_splits.push(out.indices.len());
            }
            return;
        }

        let chunks: Vec<(Vec<usize>, Vec<u32>, Vec<f32>)> = queries
            .par_chunks(QUERY_CHUNK)
            .map(|chunk| {
                let mut counts = Vec::with_capacity(chunk.len());
                let mut idx = Vec::with_capacity(chunk.len() * 48);
                let mut d2s = Vec::with_capacity(chunk.len() * 48);
                for q in chunk {
                    counts.push(self.query(q, r2, ignore, &mut idx, &mut d2s));
                }
                (counts, idx, d2s)
            })
            .collect();
        let total: usize = chunks.iter().map(|c| c.1.len()).sum();
        out.indices.reserve(total);
        out.dist_sq.reserve(total);
        for (counts, idx, d2s) in &chunks {
            for &c in counts {
                let last = *out.row_splits.last().unwrap_or(&0);
                out.row_splits.push(last + c);
            }
            out.indices.extend_from_slice(idx);
            out.dist_sq.extend_from_slice(d2s);
        }
    }
}

/// A reusable neighbour search: keeps the grid buffers between calls so that a
/// simulation step allocates nothing once the sizes have settled.
#[derive(Clone, Debug, Default)]
pub struct NeighborSearch {
    grid: PointGrid,
}

impl NeighborSearch {
    /// Builds a grid over `points` and finds the neighbours of every query among
    /// them (see [`PointGrid::query_into`]).
    pub fn search_into(
        &mut self,
        points: &[[f32; 3]],
        queries: &[[f32; 3]],
        params: SearchParams,
        out: &mut NeighborList,
    ) {
        self.grid.build(points, params.radius);
        self.grid.query_into(queries, params, out);
    }
}

/// Distance (m) from each query to its nearest point — the "ground truth to
/// closest prediction" distance of docs/cconv_spec.md §5.2 (see [`k_nearest`] for
/// `cell_size`); infinite for every query when `points` is empty.
pub fn nearest_distances(points: &[[f32; 3]], queries: &[[f32; 3]], cell_size: f32) -> Vec<f32> {
    k_nearest(points, queries, 1, cell_size)
        .iter()
        .map(|nb| nb.1)
        .collect()
}

/// Sentinel of [`k_nearest`] for a slot with no point (fewer than `k` points).
pub const NO_POINT: (u32, f32) = (u32::MAX, f32::INFINITY);

/// The `k` nearest points of each query (index, distance in m), nearest first
/// (ties by index): `k` slots per query, flat, query q at `q·k..(q+1)·k`, the
/// slots past the number of points holding [`NO_POINT`]; a non-finite query gets
/// no points. One grid of `cell_size` (about the distance to the k-th nearest
/// point) is searched ring by ring around each query until no unvisited cell can
/// hold a nearer point.
pub fn k_nearest(
    points: &[[f32; 3]],
    queries: &[[f32; 3]],
    k: usize,
    cell_size: f32,
) -> Vec<(u32, f32)> {
    let want = k.min(points.len());
    let mut out = vec![NO_POINT; queries.len() * k];
    if want == 0 {
        return out;
    }
    let grid = PointGrid::new(points, cell_size.max(1e-6));
    out.par_chunks_mut(k)
        .zip(queries.par_iter())
        .with_min_len(64)
        .for_each(|(slots, q)| {
            if !q.iter().all(|c| c.is_finite()) {
                return;
            }
            let best = &mut slots[..want];
            grid.nearest_into(q, best);
            if best.iter().any(|s| !s.1.is_finite()) {
                // Squared distances overflowed f32 (points flung ~1e19 m by an
                // exploding rollout): brute force in f64.
                let mut far = vec![(u32::MAX, f64::INFINITY); want];
                for (i, p) in points.iter().enumerate() {
                    let d: f64 = (0..3).map(|a| (p[a] as f64 - q[a] as f64).powi(2)).sum();
                    insert_nearest(&mut far, (i as u32, d.sqrt()));
                }
                for (slot, (i, d)) in best.iter_mut().zip(far) {
                    *slot = (i, d as f32);
                }
                return;
            }
            for slot in best.iter_mut() {
                slot.1 = slot.1.sqrt();
            }
        });
    out
}

impl PointGrid {
    /// A lower bound on the distance from `q` to any point in a cell outside the
    /// block of cells within Chebyshev distance `r` of cell `c` (q's cell,
    /// clamped into the grid): the nearest face of the block beyond which the
    /// grid has cells. A point outside the block lies past such a face along
    /// some axis (a point clamped into an edge cell lies further out still).
    /// Infinite when the block covers the grid.
    fn outside_distance(&self, q: &[f32; 3], c: [isize; 3], r: isize) -> f64 {
        let cell = 1.0 / self.inv_cell;
        (0..3)
            .map(|a| {
                let below = if c[a] - r > 0 {
                    q[a] as f64 - (self.origin[a] + (c[a] - r) as f64 * cell)
                } else {
                    f64::INFINITY
                };
                let above = if c[a] + r < self.dims[a] as isize - 1 {
                    self.origin[a] + (c[a] + r + 1) as f64 * cell - q[a] as f64
                } else {
                    f64::INFINITY
                };
                below.min(above)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The nearest grid points of `q` by f32 squared distance (ties by index)
    /// into `best`, which holds [`NO_POINT`]s on entry. Cells are visited in
    /// rings of growing Chebyshev distance r from q's cell (q clamped into the
    /// grid), and the search stops once the k-th candidate is nearer than any
    /// unvisited cell can be ([`PointGrid::outside_distance`]), with a margin for
    /// the f32 rounding of squared distances.
    fn nearest_into(&self, q: &[f32; 3], best: &mut [(u32, f32)]) {
        let dims = self.dims.map(|d| d as isize);
        let c: [isize; 3] = [0, 1, 2].map(|a| self.axis_cell(q[a], a).clamp(0, dims[a] - 1));
        let reach = (0..3)
            .map(|a| c[a].max(dims[a] - 1 - c[a]))
            .max()
            .unwrap_or(0);
        let visit = |best: &mut [(u32, f32)], row: usize, x0: isize, x1: isize| {
            let start = self.cell_start[row + x0 as usize] as usize;
            let end = self.cell_start[row + x1 as usize + 1] as usize;
            for s in start..end {
                insert_nearest(
                    best,
                    (self.sorted_index[s], dist_sq(q, &self.sorted_point(s))),
                );
            }
        };
        for r in 0..=reach {
            for z in (c[2] - r).max(0)..=(c[2] + r).min(dims[2] - 1) {
                for y in (c[1] - r).max(0)..=(c[1] + r).min(dims[1] - 1) {
                    let row = (dims[0] * (y + dims[1] * z)) as usize;
                    let (x0, x1) = ((c[0] - r).max(0), (c[0] + r).min(dims[0] - 1));
                    if (z - c[2]).abs() == r || (y - c[1]).abs() == r {
                        visit(best, row, x0, x1);
                    } else {
                        if c[0] - r >= 0 {
                            visit(best, row, x0, x0);
                        }
                        if c[0] + r < dims[0] {
                            visit(best, row, x1, x1);
                        }
                    }
                }
            }
            let last = best[best.len() - 1];
            let bound = self.outside_distance(q, c, r);
            if last.0 != NO_POINT.0 && (last.1 as f64) < bound * bound * (1.0 - 1e-4) {
                return;
            }
        }
    }
}

/// Inserts `c` into `best` (sorted by distance, then index; unfilled slots hold
/// an infinite distance) if it is nearer than the last entry.
fn insert_nearest<D: PartialOrd + Copy>(best: &mut [(u32, D)], c: (u32, D)) {
    let better = |a: (u32, D), b: (u32, D)| a.1 < b.1 || (a.1 == b.1 && a.0 < b.0);
    let Some(last) = best.last() else {
        return;
    };
    if !better(c, *last) {
        return;
    }
    let mut at = best.len() - 1;
    while at > 0 && better(c, best[at - 1]) {
        best[at] = best[at - 1];
        at -= 1;
    }
    best[at] = c;
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_point_flung_far_away_does_not_break_the_grid() {
        let mut points: Vec<[f32; 3]> = (0..100).map(|i| [0.01 * i as f32, 0.0, 0.0]).collect();
        points.push([1e20, -3e25, 0.0]);
        let got = search_within(&points, SearchParams::new(0.015));
        let want = search_naive(&points, &points, SearchParams::new(0.015));
        assert_eq!(got.row_splits, want.row_splits);
        assert_eq!(got.count(100), 0);
        let nearest = nearest_distances(&points[..100], &points[100..], 0.05);
        assert!(nearest[0] > 1e19);
        // Even where squared distances overflow f32.
        let far = k_nearest(&points[..100], &[[3e25, 0.0, 0.0]], 3, 0.05);
        assert!(far.iter().all(|x| x.0 < 100));
        assert!((far[0].1 / 3e25 - 1.0).abs() < 1e-6);
    }

    /// The k nearest of `points` to `q` by sorting every f32 squared distance
    /// (ties by index), distances rooted, padded with [`NO_POINT`].
    fn brute_k_nearest(points: &[[f32; 3]], q: &[f32; 3], k: usize) -> Vec<(u32, f32)> {
        let mut all: Vec<(u32, f32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| (i as u32, dist_sq(q, p)))
            .collect();
        all.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        (0..k)
            .map(|j| all.get(j).map_or(NO_POINT, |&(i, d2)| (i, d2.sqrt())))
            .collect()
    }

    #[test]
    fn k_nearest_matches_sorting_all_distances() {
        let points: Vec<[f32; 3]> = (0..200)
            .map(|i| {
                let t = i as f32 * 0.917;
                [t.sin(), (t * 0.41).cos(), (t * 1.3).sin() * 0.5]
            })
            .collect();
        let queries: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.1 - 2.5, 0.2, 0.0]).collect();
        let got = k_nearest(&points, &queries, 3, 0.05);
        for (q, g) in queries.iter().zip(got.chunks_exact(3)) {
            let want = brute_k_nearest(&points, q, 3);
            assert_eq!(
                g.iter().map(|x| x.0).collect::<Vec<_>>(),
                want.iter().map(|x| x.0).collect::<Vec<_>>()
            );
            for (x, w) in g.iter().zip(&want) {
                approx::assert_relative_eq!(x.1, w.1, max_relative = 1e-6);
            }
        }
        let two = k_nearest(&points[..2], &queries[..1], 3, 0.1);
        assert!(two[0].0 < 2 && two[1].0 < 2 && two[2] == NO_POINT);
    }

    #[test]
    fn nearest_distances_match_brute_force() {
        let points: Vec<[f32; 3]> = (0..500)
            .map(|i| {
                let t = i as f32 * 0.731;
                [t.sin() * 2.0, (t * 0.37).cos() * 3.0, (t * 1.7).sin()]
            })
            .collect();
        let queries: Vec<[f32; 3]> = (0..300)
            .map(|i| [i as f32 * 0.05 - 7.0, 1.0, -0.5])
            .collect();
        let fast = nearest_distances(&points, &queries, 0.05);
        for (q, d) in queries.iter().zip(&fast) {
            let brute = points
                .iter()
                .map(|p| dist_sq(q, p))
                .fold(f32::INFINITY, f32::min)
                .sqrt();
            assert_eq!(*d, brute);
        }
        assert!(
            nearest_distances(&[], &queries, 0.1)
                .iter()
                .all(|d| d.is_infinite())
        );
    }

    /// Sorts each row by index so lists from different searches compare as sets.
    fn canonical(list: &NeighborList) -> Vec<Vec<(u32, u32)>> {
        (0..list.num_queries())
            .map(|q| {
                let mut row: Vec<(u32, u32)> = list
                    .neighbors(q)
                    .iter()
                    .zip(list.distances_sq(q))
                    .map(|(&i, &d)| (i, d.to_bits()))
                    .collect();
                row.sort_unstable();
                row
            })
            .collect()
    }

    #[test]
    fn radius_is_inclusive_and_exact_at_the_boundary() {
        let r = 0.1125f32;
        let q = [0.0f32, 0.0, 0.0];
        let points = [
            [r * 0.9999, 0.0, 0.0],
            [r, 0.0, 0.0],
            [r * 1.0001, 0.0, 0.0],
            [0.0, -r, 0.0],
            [0.0, 0.0, r],
        ];
        let list = search(&points, &[q], SearchParams::new(r));
        let mut got = list.neighbors(0).to_vec();
        got.sort_unstable();
        assert_eq!(got, vec![0, 1, 3, 4]);
        assert_eq!(
            canonical(&list),
            canonical(&search_naive(&points, &[q], SearchParams::new(r)))
        );
    }

    #[test]
    fn four_at_a_time_decides_as_one_at_a_time() {
        // Points at, just inside and just outside the radius, the query itself,
        // a duplicate differing only in the sign of a zero, NaN and infinity, in
        // every lane position.
        let r = 0.1125f32;
        let q = [0.25f32, -0.5, 0.0];
        let at = |d: [f32; 3]| [q[0] + d[0], q[1] + d[1], q[2] + d[2]];
        let cases = [
            at([r, 0.0, 0.0]),
            at([0.0, r * 1.0001, 0.0]),
            at([0.0, 0.0, r * 0.9999]),
            q,
            [q[0], q[1], -0.0],
            [f32::NAN, q[1], q[2]],
            [f32::INFINITY, q[1], q[2]],
            at([0.05, -0.05, 0.05]),
            at([0.07, 0.07, 0.07]),
        ];
        // Exactly on the boundary: the radius² is the first case's distance².
        let r2 = dist_sq(&q, &cases[0]);
        for start in 0..cases.len() {
            let group: Vec<[f32; 3]> = (0..LANES)
                .map(|k| cases[(start + k) % cases.len()])
                .collect();
            let axes: [Vec<f32>; 3] = [0, 1, 2].map(|a| group.iter().map(|p| p[a]).collect());
            let lanes_of = axes.each_ref().map(|v| lanes(v, 0));
            for ignore in [false, true] {
                let want = (0..LANES).fold(0, |m, k| {
                    m | (is_neighbour(&q, r2, ignore, &group[k]) as u32) << k
                });
                assert_eq!(
                    hits(&q, r2, ignore, lanes_of),
                    want,
                    "group from case {start}, ignore {ignore}"
                );
            }
        }
    }

    #[test]
    fn ignore_query_point_drops_bit_equal_points_only() {
        let p = [0.2f32, 0.5, -0.1];
        let nudged = [p[0] + 6e-8, p[1] - 6e-8, p[2]];
        let points = [p, p, nudged, [0.25, 0.5, -0.1]];
        let ignoring = search(&points, &[p], SearchParams::new(0.1125));
        let mut got = ignoring.neighbors(0).to_vec();
        got.sort_unstable();
        // Both exact copies of the query go; the nudged point (not bit-equal) stays.
        assert_eq!(got, vec![2, 3]);
        let keeping = search(
            &points,
            &[p],
            SearchParams::new(0.1125).ignore_query_point(false),
        );
        assert_eq!(keeping.count(0), 4);
    }

    #[test]
    fn empty_inputs() {
        let none: [[f32; 3]; 0] = [];
        let list = search(&none, &[[0.0; 3]], SearchParams::new(0.1));
        assert_eq!(list.row_splits, vec![0, 0]);
        let list = search(&[[0.0; 3]], &none, SearchParams::new(0.1));
        assert_eq!(list.row_splits, vec![0]);
    }

    #[test]
    fn far_outlier_does_not_blow_up_the_grid() {
        let mut points: Vec<[f32; 3]> = (0..1000)
            .map(|i| {
                [
                    (i % 10) as f32 * 0.05,
                    (i / 100) as f32 * 0.05,
                    ((i / 10) % 10) as f32 * 0.05,
                ]
            })
            .collect();
        points.push([1.0e6, -1.0e6, 3.0e5]);
        let params = SearchParams::new(0.1125);
        let fast = search_within(&points, params);
        assert_eq!(
            canonical(&fast),
            canonical(&search_naive(&points, &points, params))
        );
    }

    #[test]
    fn nan_points_have_no_neighbours() {
        let points = [[0.0f32, 0.0, 0.0], [f32::NAN, 0.0, 0.0], [0.05, 0.0, 0.0]];
        let list = search_within(&points, SearchParams::new(0.1125));
        assert_eq!(list.count(1), 0);
        assert_eq!(list.neighbors(0), &[2]);
    }

    fn cloud(max_len: usize) -> impl Strategy<Value = Vec<[f32; 3]>> {
        // Coordinates on a coarse lattice plus jitter so that exact duplicates and
        // exact-radius pairs occur, not only generic positions.
        prop::collection::vec(
            (
                0i32..12,
                0i32..12,
                0i32..12,
                prop::bool::ANY,
                -0.02f32..0.02,
            )
                .prop_map(|(x, y, z, snap, j)| {
                    let s = 0.05625f32;
                    let base = [x as f32 * s, y as f32 * s, z as f32 * s];
                    if snap {
                        base
                    } else {
                        [base[0] + j, base[1] - j * 0.5, base[2] + j * 0.25]
                    }
                }),
            0..max_len,
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn grid_search_equals_brute_force(
            points in cloud(400),
            queries in cloud(300),
            radius in prop::sample::select(vec![0.05625f32, 0.1125, 0.2]),
            ignore in prop::bool::ANY,
            parallel in prop::bool::ANY,
        ) {
            let params = SearchParams { radius, ignore_query_point: ignore, parallel };
            let fast = search(&points, &queries, params);
            let naive = search_naive(&points, &queries, params);
            prop_assert_eq!(canonical(&fast), canonical(&naive));
        }

        #[test]
        fn k_nearest_equals_brute_force(
            points in cloud(300),
            queries in cloud(200),
            k in 1usize..6,
            cell in prop::sample::select(vec![0.01f32, 0.1, 0.7, 5.0]),
        ) {
            let got = k_nearest(&points, &queries, k, cell);
            for (q, g) in queries.iter().zip(got.chunks_exact(k)) {
                prop_assert_eq!(g, &brute_k_nearest(&points, q, k)[..]);
            }
        }

        #[test]
        fn within_search_equals_brute_force(points in cloud(1500)) {
            let params = SearchParams::new(0.1125);
            let fast = search_within(&points, params);
            let naive = search_naive(&points, &points, params);
            prop_assert_eq!(fast.row_splits.clone(), naive.row_splits.clone());
            prop_assert_eq!(canonical(&fast), canonical(&naive));
            let counts = count_within(&points, params);
            prop_assert_eq!(counts.len(), points.len());
            for (q, &c) in counts.iter().enumerate() {
                prop_assert_eq!(c as usize, naive.count(q));
            }
        }
    }

    #[test]
    fn workspace_reuse_gives_identical_results() {
        let a: Vec<[f32; 3]> = (0..3000)
            .map(|i| {
                let t = i as f32 * 0.618;
                [
                    t.sin() * 0.7,
                    (t * 1.3).cos() * 0.7 + 1.0,
                    (t * 0.7).sin() * 0.7,
                ]
            })
            .collect();
        let b: Vec<[f32; 3]> = a.iter().map(|p| [p[0] * 0.5, p[1], p[2] * 0.5]).collect();
        let mut ws = NeighborSearch::default();
        let mut out = NeighborList::default();
        ws.search_into(&a, &a, SearchParams::new(0.1125), &mut out);
        let first = out.clone();
        ws.search_into(&b, &a, SearchParams::new(0.1125), &mut out);
        ws.search_into(&a, &a, SearchParams::new(0.1125), &mut out);
        assert_eq!(first, out);
    }
}
