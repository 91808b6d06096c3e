//! Geometry of a continuous convolution (docs/cconv_spec.md §2): for every (output point,
//! neighbour) pair the 8 filter cells it interpolates and their coefficients
//! `imp · a · w_j / ψ` — window a, trilinear weight w_j, normalisation ψ. It
//! depends only on positions, so a network step builds it once per point-set pair
//! and every layer, forward and backward, reuses it (docs/cconv.md, "Speed").

use super::cellwise::CellPlan;
use crate::pool::{F32, U32};
use micelle_core::neighbors::{NeighborList, PointGrid, SearchParams};
use rayon::prelude::*;
use std::sync::OnceLock;

/// How a relative position in the ball of radius R maps to the filter cube
/// (docs/cconv_spec.md §2.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum CoordinateMapping {
    /// `q = d / E`: no ball-to-cube mapping.
    Identity,
    /// Radial stretch of the sphere onto the cube surface.
    BallToCubeRadial,
    /// Volume-preserving map (sphere → cylinder → cube); the model's choice.
    BallToCubeVolumePreserving,
}

impl CoordinateMapping {
    /// Parses Open3D's names (`identity`, `ball_to_cube_radial`,
    /// `ball_to_cube_volume_preserving`).
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "identity" => Some(Self::Identity),
            "ball_to_cube_radial" => Some(Self::BallToCubeRadial),
            "ball_to_cube_volume_preserving" => Some(Self::BallToCubeVolumePreserving),
            _ => None,
        }
    }
}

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
}

/// The model's filter extent `radius_scale · 6 · r` = 0.225 m, as f32 (docs/cconv_spec.md §1.1).
pub const DLF_EXTENT: f32 = 0.225;

/// Search radius of an extent: `0.5 · extent` in f32 (Open3D's `extent / 2`).
pub const fn radius_of_extent(extent: f32) -> f32 {
    0.5 * extent
}

/// Volume-preserving ball → cube map of p ∈ unit ball, result in [-1, 1]³
/// (before the ½ scaling), docs/cconv_spec.md §2.3 (a)+(b); f32 like Open3D's CPU op.
/// Both branches of each case are computed and one is selected, so that loops
/// over many points vectorise; the selected value is the same expression.
#[inline(always)]
fn ball_to_cube_volume_preserving(p: [f32; 3]) -> [f32; 3] {
    let [px, py, pz] = p;
    let n2 = px * px + py * py + pz * pz;
    let n = n2.sqrt();
    let xy2 = px * px + py * py;
    // (a) sphere → cylinder with axis z: the caps, or the side.
    let cap = 1.25 * pz * pz > xy2;
    let s = if cap {
        (3.0 * n / (n + pz.abs())).sqrt()
    } else {
        n / xy2.sqrt()
    };
    let (x, y) = (s * px, s * py);
    let z = if cap { n.copysign(pz) } else { 1.5 * pz };
    // (b) cylinder → cube in x, y: the axis |x| or |y| is the larger.
    let t = (x * x + y * y).sqrt();
    let four_over_pi = 4.0 / std::f32::consts::PI;
    let x_major = y.abs() <= x.abs();
    let (major, minor) = if x_major { (x, y) } else { (y, x) };
    let c_major = t.copysign(major);
    let c_minor = c_major * four_over_pi * atan_unit(minor / major);
    let (cx, cy) = if x_major {
        (c_major, c_minor)
    } else {
        (c_minor, c_major)
    };
    if n2 < 1e-12 {
        [0.0; 3]
    } else if x * x + y * y < 1e-12 {
        [0.0, 0.0, z]
    } else {
        [cx, cy, z]
    }
}

/// atan(r) for |r| ≤ 1 (the minor/major ratio above), branch-free: Cephes'
/// single-precision reduction at tan(π/8) and its degree-9 polynomial, within
/// 3 ulp of the C library's `atanf` (tested over [-1, 1]).
#[inline(always)]
fn atan_unit(r: f32) -> f32 {
    let a = r.abs();
    let reduce = a > 0.414_213_57;
    let x = if reduce { (a - 1.0) / (a + 1.0) } else { a };
    let base = if reduce {
        std::f32::consts::FRAC_PI_4
    } else {
        0.0
    };
    let z = x * x;
    let poly =
        (((8.053_744e-2 * z - 1.387_768_6e-1) * z + 1.997_771_1e-1) * z - 3.333_295e-1) * z * x + x;
    (base + poly).copysign(r)
}

/// Filter-cube coordinate q ∈ [-½, ½]³ of the relative position d = x_i - x for
/// a ball of radius R.
#[inline(always)]
pub fn map_to_cube(mapping: CoordinateMapping, d: [f32; 3], inv_radius: f32) -> [f32; 3] {
    let p = d.map(|c| c * inv_radius);
    match mapping {
        CoordinateMapping::Identity => p.map(|c| 0.5 * c),
        CoordinateMapping::BallToCubeRadial => {
            let rho = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            let m = p[0].abs().max(p[1].abs()).max(p[2].abs());
            if m < 1e-8 {
                [0.0; 3]
            } else {
                p.map(|c| 0.5 * c * rho / m)
            }
        }
        CoordinateMapping::BallToCubeVolumePreserving => {
            ball_to_cube_volume_preserving(p).map(|c| 0.5 * c)
        }
    }
}

/// The 8 trilinear corners (cell index, weight) of q for `cfg` (docs/cconv_spec.md §2.4–2.5,
/// linear interpolation with clamping). Corner j = cx + 2 cy + 4 cz.
#[inline(always)]
pub fn trilinear(cfg: &ConvConfig, q: [f32; 3]) -> ([u16; 8], [f32; 8]) {
    let [kd, kh, kw] = cfg.kernel_size;
    // Axis a of q (x, y, z) uses the kernel extent W, H, D.
    let sizes = [kw, kh, kd];
    let mut i0 = [0usize; 3];
    let mut i1 = [0usize; 3];
    let mut f = [0f32; 3];
    for a in 0..3 {
        let k = sizes[a];
        let u = if cfg.align_corners {
            (q[a] + 0.5) * (k as f32 - 1.0)
        } else {
            let mut u = q[a] * k as f32 + cfg.offset[a] + (k / 2) as f32;
            if k % 2 == 0 {
                u -= 0.5;
            }
            u
        };
        let lo = (u as i64).clamp(0, k as i64 - 1) as usize;
        i0[a] = lo;
        i1[a] = (lo + 1).min(k - 1);
        f[a] = (u - lo as f32).clamp(0.0, 1.0);
    }
    let mut cells = [0u16; 8];
    let mut w = [0f32; 8];
    for j in 0..8 {
        let (cx, cy, cz) = (j & 1, (j >> 1) & 1, (j >> 2) & 1);
        let ix = if cx == 1 { i1[0] } else { i0[0] };
        let iy = if cy == 1 { i1[1] } else { i0[1] };
        let iz = if cz == 1 { i1[2] } else { i0[2] };
        cells[j] = (iz * kh * kw + iy * kw + ix) as u16;
        let wx = if cx == 1 { f[0] } else { 1.0 - f[0] };
        let wy = if cy == 1 { f[1] } else { 1.0 - f[1] };
        let wz = if cz == 1 { f[2] } else { 1.0 - f[2] };
        w[j] = wx * wy * wz;
    }
    (cells, w)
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
    pub cell_splits: Vec<u32>,
    /// Input point of each entry.
    pub entry_input: Vec<u32>,
    /// Coefficient `a · w_j / ψ` of each entry.
    pub entry_coef: Vec<f32>,
    /// The cell-major plan, built on first use (none where the columns are the
    /// faster).
    pub(crate) cell_plan: OnceLock<Option<CellPlan>>,
}

impl ConvGeometry {
    /// Number of output points.
    pub fn n_out(&self) -> usize {
        self.neighbors.num_queries()
    }

    /// The output points with a neighbour, ascending: a buffer of the pool
    /// (give it back). The others are their bias in a conv's forward pass and
    /// add nothing in the backward one (the walls → fluid conv: about half the
    /// particles are away from the walls).
    pub(crate) fn rows_with_pairs(&self) -> Vec<u32> {
        let mut rows = U32.take(0, false);
        let splits = &self.neighbors.row_splits;
        rows.extend(
            (0..self.n_out() as u32).filter(|&q| splits[q as usize + 1] > splits[q as usize]),
        );
        rows
    }

    /// The share of (output point, cell) pairs with entries.
    pub fn fill(&self) -> f64 {
        let slots = self.n_out() * self.cells;
        if slots == 0 {
            return 0.0;
        }
        let occupied = self.cell_splits[..=slots]
            .windows(2)
            .filter(|w| w[1] > w[0])
            .count();
        occupied as f64 / slots as f64
    }

    /// The cell-major plan of this geometry, `None` when it is too full for it
    /// (built on the first call).
    pub(crate) fn cell_plan(&self) -> Option<&CellPlan> {
        self.cell_plan.get_or_init(|| CellPlan::new(self)).as_ref()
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
        let max_r = match &radius {
            Radius::Fixed(r) => *r,
            Radius::PerPoint(rs) => rs.iter().copied().fold(1e-6f32, f32::max),
        };
        let grid = PointGrid::new(inp, max_r);
        Self::from_grid(&grid, inp, out, radius, cfg)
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
        assert!(
            cfg.cells() <= u16::MAX as usize + 1,
            "kernel has too many cells"
        );
        let params = |r: f32| SearchParams::new(r).ignore_query_point(cfg.ignore_query_point);
        let neighbors = match &radius {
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
        };
        Self::from_neighbors(inp, out, neighbors, radius, cfg)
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
        assert_eq!(
            neighbors.num_queries(),
            out.len(),
            "one neighbour row per output point"
        );
        let n_pairs = neighbors.num_pairs();
        let cells = cfg.cells();
        let n_out = out.len();
        assert!(
            8 * n_pairs < u32::MAX as usize,
            "too many neighbour pairs for one convolution"
        );
        // Every entry and offset is written below: reused buffers need no zeroing.
        let mut entry_input = U32.take(8 * n_pairs, false);
        let mut entry_coef = F32.take(8 * n_pairs, false);
        let mut cell_splits = U32.take(n_out * cells + 1, false);
        const ROWS: usize = 128;
        let blocks = neighbors
            .row_blocks_mut(entry_input.as_chunks_mut::<8>().0, ROWS)
            .into_iter()
            .zip(neighbors.row_blocks_mut(entry_coef.as_chunks_mut::<8>().0, ROWS))
            .zip(cell_splits[..n_out * cells].chunks_mut(ROWS * cells));
        blocks.collect::<Vec<_>>().into_par_iter().for_each_init(
            BlockScratch::default,
            |tmp, (((r0, r1, ei), (_, _, ec)), splits)| {
                let block = Block {
                    rows: r0..r1,
                    input: ei.as_flattened_mut(),
                    coef: ec.as_flattened_mut(),
                    splits,
                };
                fill_block(&neighbors, inp, out, &radius, cfg, block, tmp);
            },
        );
        cell_splits[n_out * cells] = (8 * n_pairs) as u32;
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

/// A geometry's entries go back to the pools for the next step's (the largest
/// buffers a step makes: 8 entries per neighbour pair).
impl Drop for ConvGeometry {
    fn drop(&mut self) {
        U32.give_back([
            std::mem::take(&mut self.entry_input),
            std::mem::take(&mut self.cell_splits),
        ]);
        F32.give_back([std::mem::take(&mut self.entry_coef)]);
    }
}

/// The part of the geometry that one task fills: rows `rows`, their entries
/// (from entry 8·row_splits[rows.start]) and their cell offsets.
struct Block<'a> {
    rows: std::ops::Range<usize>,
    input: &'a mut [u32],
    coef: &'a mut [f32],
    splits: &'a mut [u32],
}

/// A task's reusable buffers: per pair of the current row, the cube coordinate
/// and window value, then the 8 corners.
#[derive(Default)]
struct BlockScratch {
    rel: Vec<[f32; 3]>,
    cube: Vec<[f32; 3]>,
    window: Vec<f32>,
    corners: Vec<([u16; 8], [f32; 8])>,
    cursor: Vec<u32>,
}

dispatch!(fill_block(nb: &NeighborList, inp: &[[f32; 3]], out: &[[f32; 3]], radius: &Radius<'_>, cfg: &ConvConfig, block: Block<'_>, tmp: &mut BlockScratch) => fill_block_body);

/// Coefficients of the rows of one block (docs/cconv_spec.md §2.3–2.6), sorted by cell per row.
#[inline(always)]
fn fill_block_body(
    nb: &NeighborList,
    inp: &[[f32; 3]],
    out: &[[f32; 3]],
    radius: &Radius<'_>,
    cfg: &ConvConfig,
    block: Block<'_>,
    tmp: &mut BlockScratch,
) {
    let cells = cfg.cells();
    let Block {
        rows,
        input: ei,
        coef: ec,
        splits,
    } = block;
    let r0 = rows.start;
    let block_base = 8 * nb.row_splits[r0];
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
        // Pass 1: relative positions (a gather, bounds-checked), then the cube
        // map and the window as plain loops over contiguous arrays, which the
        // compiler vectorises (no closures: they would not inherit the target
        // features of this function).
        let m = s1 - s0;
        tmp.rel.resize(m, [0.0; 3]);
        tmp.cube.resize(m, [0.0; 3]);
        tmp.window.resize(m, 0.0);
        tmp.corners.resize(m, ([0; 8], [0.0; 8]));
        for k in 0..m {
            let p = inp[nb.indices[s0 + k] as usize];
            tmp.rel[k] = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        }
        // The networks' mapping as a constant, so that its loop has no match.
        match cfg.mapping {
            CoordinateMapping::BallToCubeVolumePreserving => {
                for (c, d) in tmp.cube.iter_mut().zip(&tmp.rel) {
                    *c = map_to_cube(CoordinateMapping::BallToCubeVolumePreserving, *d, inv_r);
                }
            }
            mapping => {
                for (c, d) in tmp.cube.iter_mut().zip(&tmp.rel) {
                    *c = map_to_cube(mapping, *d, inv_r);
                }
            }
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
        // Pass 2: corners, then a counting sort of the row's entries by cell.
        for k in 0..m {
            let (cells8, w) = trilinear(cfg, tmp.cube[k]);
            let a = tmp.window[k];
            let mut coef = [0f32; 8];
            for j in 0..8 {
                coef[j] = a * w[j] * scale;
            }
            tmp.corners[k] = (cells8, coef);
        }
        let starts = &mut splits[(q - r0) * cells..][..cells];
        starts.fill(0);
        for (c8, _) in &tmp.corners {
            for &c in c8 {
                starts[c as usize] += 1;
            }
        }
        let mut at = (8 * s0) as u32;
        for (st, cur) in starts.iter_mut().zip(tmp.cursor.iter_mut()) {
            let count = *st;
            *st = at;
            *cur = at;
            at += count;
        }
        for (&i, (c8, w8)) in nb.indices[s0..s1].iter().zip(&tmp.corners) {
            for j in 0..8 {
                let slot = &mut tmp.cursor[c8[j] as usize];
                let e = *slot as usize - block_base;
                *slot += 1;
                ei[e] = i;
                ec[e] = w8[j];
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn ball_maps_into_the_cube(x in -1.0f32..1.0, y in -1.0f32..1.0, z in -1.0f32..1.0) {
            let n = (x * x + y * y + z * z).sqrt();
            prop_assume!(n <= 1.0);
            for m in [CoordinateMapping::Identity, CoordinateMapping::BallToCubeRadial, CoordinateMapping::BallToCubeVolumePreserving] {
                let q = map_to_cube(m, [x, y, z], 1.0);
                prop_assert!(q.iter().all(|c| c.abs() <= 0.5 + 1e-5), "{m:?} {q:?}");
            }
        }
    }

    #[test]
    fn branch_free_atan_is_within_three_ulp() {
        let ulp = |x: f32| f32::from_bits(x.abs().to_bits() + 1) - x.abs();
        let mut worst = 0f32;
        for k in -100_000..=100_000 {
            let r = k as f32 / 100_000.0;
            let (ours, libm) = (atan_unit(r), r.atan());
            worst = worst.max((ours - libm).abs() / ulp(libm).max(f32::MIN_POSITIVE));
        }
        assert!(worst <= 3.0, "{worst} ulp");
    }

    #[test]
    fn volume_preserving_map_fixes_axes_and_fills_the_cube() {
        // The z axis is the cylinder axis: (0, 0, 1) maps to the cube face centre.
        let q = map_to_cube(
            CoordinateMapping::BallToCubeVolumePreserving,
            [0.0, 0.0, 1.0],
            1.0,
        );
        approx::assert_abs_diff_eq!(q[2], 0.5, epsilon = 1e-6);
        // Volume preserving: uniform samples of the ball land uniformly in the cube,
        // so each octant-shell count is balanced; check the mean |q| coordinate.
        let mut sum = 0.0f64;
        let mut n = 0;
        let k = 40;
        for i in 0..k {
            for j in 0..k {
                for l in 0..k {
                    let p = [
                        (i as f32 + 0.5) / k as f32 * 2.0 - 1.0,
                        (j as f32 + 0.5) / k as f32 * 2.0 - 1.0,
                        (l as f32 + 0.5) / k as f32 * 2.0 - 1.0,
                    ];
                    if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= 1.0 {
                        let q = map_to_cube(CoordinateMapping::BallToCubeVolumePreserving, p, 1.0);
                        sum += q[0].abs() as f64;
                        n += 1;
                    }
                }
            }
        }
        // Uniform on [-0.5, 0.5]: E|q_x| = 0.25.
        approx::assert_abs_diff_eq!(sum / n as f64, 0.25, epsilon = 0.01);
    }

    #[test]
    fn trilinear_weights_sum_to_one_and_hit_the_right_cells() {
        let cfg = ConvConfig::default();
        let (cells, w) = trilinear(&cfg, [0.5, 0.5, 0.5]);
        // u = 3 on every axis: all corners in the last cell (3, 3, 3) = 63.
        assert!(cells.iter().all(|&c| c == 63));
        approx::assert_abs_diff_eq!(w.iter().sum::<f32>(), 1.0, epsilon = 1e-6);
        let (cells, w) = trilinear(&cfg, [-0.5, -0.5, -0.5]);
        assert_eq!(cells[0], 0);
        approx::assert_abs_diff_eq!(w[0], 1.0, epsilon = 1e-6);
        // A 3×4×5 kernel: x uses 5 cells, z uses 3.
        let cfg = ConvConfig {
            kernel_size: [3, 4, 5],
            ..ConvConfig::default()
        };
        let (cells, _) = trilinear(&cfg, [0.5, -0.5, 0.5]);
        // (ix, iy, iz) = (4, 0, 2): iz·H·W + iy·W + ix
        assert_eq!(cells[0], 2 * 4 * 5 + 4);
    }
}
