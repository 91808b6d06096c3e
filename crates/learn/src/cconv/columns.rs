//! The columns form of the convolution (docs/cconv_spec.md §2.1, §2.7; the
//! dense geometries: CConv's particle convs): each tile of output points gathers
//! its neighbours' features, weighted by the geometry's coefficients, into a
//! (T × cells·Cin) columns buffer, and one GEMM with the kernel gives the tile's
//! outputs; the backward multiplies the same columns by the upstream gradient.

use super::geometry::ConvGeometry;
use super::shared::{Accumulator, CHUNKS, ConvWeights, sum_in_order, swap_axes};
use crate::bf16::{PackedB, Precision, Scratch, matmul_bf16, matmul_bf16_rounded, padded, to_bf16};
use crate::gemm::{PackedPanels, Panels, matmul, matmul_panels, sgemm};
use crate::pool::{F32, Pooled};
use rayon::prelude::*;

/// Output points per tile: large enough for an efficient GEMM, small enough that
/// the columns buffer (T × cells·Cin) stays in cache.
pub const TILE: usize = 32;

dispatch!(gather_columns(geom: &ConvGeometry, feats: &[f32], cin: usize, rows: &[u32], cols: &mut [f32], stride: usize) => gather_columns_body::<F32Columns>);

// bf16 columns: rounded by VCVTNEPS2BF16 where the CPU has AVX512-BF16 (one
// instruction per 16 sums instead of the bit arithmetic of `to_bf16`; the same
// round-to-nearest-even, except that the instruction flushes subnormals, below
// 1.2e-38, to zero).
dispatch!(gather_columns_bf16(geom: &ConvGeometry, feats: &[f32], cin: usize, rows: &[u32], cols: &mut [u16], stride: usize)
    => avx512bf16: gather_columns_body::<NativeBf16Columns>, else gather_columns_bf16_portable: gather_columns_body::<Bf16Columns>);

/// What a columns buffer holds and how a row of f32 sums is stored into it.
trait Columns {
    type Elem: Copy;
    const ZERO: Self::Elem;
    fn store(dst: &mut [Self::Elem], acc: &[f32]);
}

/// The sums as they are.
struct F32Columns;

impl Columns for F32Columns {
    type Elem = f32;
    const ZERO: f32 = 0.0;
    #[inline(always)]
    fn store(dst: &mut [f32], acc: &[f32]) {
        dst.copy_from_slice(acc);
    }
}

/// The bf16 bits the AMX product reads, rounded by [`to_bf16`] (vectorised by
/// the compiler).
struct Bf16Columns;

impl Columns for Bf16Columns {
    type Elem = u16;
    const ZERO: u16 = 0;
    #[inline(always)]
    fn store(dst: &mut [u16], acc: &[f32]) {
        for (d, a) in dst.iter_mut().zip(acc) {
            *d = to_bf16(*a);
        }
    }
}

/// The same bits, sixteen sums at a time through VCVTNEPS2BF16; only
/// instantiated in `gather_columns_bf16`'s AVX512-BF16 tier.
#[cfg(target_arch = "x86_64")]
struct NativeBf16Columns;

#[cfg(target_arch = "x86_64")]
impl Columns for NativeBf16Columns {
    type Elem = u16;
    const ZERO: u16 = 0;
    #[inline(always)]
    fn store(dst: &mut [u16], acc: &[f32]) {
        use std::arch::x86_64::*;
        let len = dst.len().min(acc.len());
        for k in (0..len).step_by(16) {
            let mask = if len - k >= 16 {
                0xFFFF
            } else {
                (1u16 << (len - k)) - 1
            };
            // SAFETY: inlined only into the AVX512-BF16 tier of
            // `gather_columns_bf16` (AVX-512F/VL/BW and BF16, checked at run time
            // before it is called); the masked load and store touch only the
            // `len - k` lanes that lie inside `acc` and `dst`.
            unsafe {
                let v = _mm512_maskz_loadu_ps(mask, acc.as_ptr().add(k));
                let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
                _mm256_mask_storeu_epi16(dst.as_mut_ptr().add(k) as *mut i16, mask, h);
            }
        }
    }
}

dispatch!(scatter_rows(geom: &ConvGeometry, h: &[f32], cin: usize, rows: &[u32], df: &mut [f32], stride: usize) => scatter_rows_body);

/// Gathers `cols[k][cell·cin + c] = Σ_entries coef · f_input[c]` for the
/// output points `rows[k]` of a tile, rows `stride` apart (anything past
/// cells·cin in a row is set to zero). Each (point, cell) is summed in
/// registers and stored once; the common channel counts get loops of fixed
/// length, unrolled into vectors.
#[inline(always)]
fn gather_columns_body<C: Columns>(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    rows: &[u32],
    cols: &mut [C::Elem],
    stride: usize,
) {
    // Each arm passes its channel count as a constant into the inlined loop, so
    // the compiler unrolls the channel loop into vectors for these widths.
    match cin {
        3 => gather_rows::<C>(geom, feats, 3, rows, cols, stride),
        4 => gather_rows::<C>(geom, feats, 4, rows, cols, stride),
        32 => gather_rows::<C>(geom, feats, 32, rows, cols, stride),
        64 => gather_rows::<C>(geom, feats, 64, rows, cols, stride),
        96 => gather_rows::<C>(geom, feats, 96, rows, cols, stride),
        _ => gather_rows::<C>(geom, feats, cin, rows, cols, stride),
    }
}

#[inline(always)]
fn gather_rows<C: Columns>(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    rows: &[u32],
    cols: &mut [C::Elem],
    stride: usize,
) {
    let width = geom.cells * cin;
    let (input, coef) = (&geom.entry_input, &geom.entry_coef);
    let mut buf = Accumulator::new();
    let acc = buf.slice(cin);
    assert!(
        cols.len() >= rows.len() * stride,
        "columns too short for the tile"
    );
    for (row, &q) in cols.chunks_exact_mut(stride).zip(rows) {
        let q = q as usize;
        let (row, pad) = row.split_at_mut(width);
        pad.fill(C::ZERO);
        for (cell, dst) in row.chunks_exact_mut(cin).enumerate() {
            acc.fill(0.0);
            for e in geom.cell_entries(q, cell) {
                let c = coef[e];
                let f = &feats[input[e] as usize * cin..][..cin];
                for (a, x) in acc.iter_mut().zip(f) {
                    *a = c.mul_add(*x, *a);
                }
            }
            C::store(dst, acc);
        }
    }
}

/// Scatters `df_i += Σ_j c_j H[k][cell_j]` for the output points q = `rows[k]`
/// of a tile, H being `G · Kᵀ` (rows × cells·cin). The common channel counts
/// get loops of fixed length, as in the gather (a tenth of a CConv iteration
/// went to this loop with its length unknown).
#[inline(always)]
fn scatter_rows_body(
    geom: &ConvGeometry,
    h: &[f32],
    cin: usize,
    rows: &[u32],
    df: &mut [f32],
    stride: usize,
) {
    match cin {
        32 => scatter_rows_of(geom, h, 32, rows, df, stride),
        64 => scatter_rows_of(geom, h, 64, rows, df, stride),
        96 => scatter_rows_of(geom, h, 96, rows, df, stride),
        _ => scatter_rows_of(geom, h, cin, rows, df, stride),
    }
}

#[inline(always)]
fn scatter_rows_of(
    geom: &ConvGeometry,
    h: &[f32],
    cin: usize,
    rows: &[u32],
    df: &mut [f32],
    stride: usize,
) {
    let width = geom.cells * cin;
    for (k, &q) in rows.iter().enumerate() {
        let (hq, q) = (&h[k * stride..][..width], q as usize);
        for (cell, src) in hq.chunks_exact(cin).enumerate() {
            for e in geom.cell_entries(q, cell) {
                let c = geom.entry_coef[e];
                let dst = &mut df[geom.entry_input[e] as usize * cin..][..cin];
                for (d, x) in dst.iter_mut().zip(src) {
                    *d += c * x;
                }
            }
        }
    }
}

/// The f32 columns of a forward pass in the columns form, one row of cells·cin
/// per output point with neighbours, kept for the backward's dK
/// ([`super::op::conv_backward_with`]): the walls conv, whose normals are data, had half
/// its time in gathering the same columns twice. Empty where the forward took
/// another form (the backward then gathers).
#[derive(Clone, Debug, Default)]
pub struct KeptColumns {
    cols: Pooled<f32>,
}

impl KeptColumns {
    /// Whether no columns were kept (the forward took another form).
    pub(crate) fn is_empty(&self) -> bool {
        self.cols.is_empty()
    }
}

/// A worker's buffers, kept across tiles, layers and steps: a fresh columns
/// buffer per tile costs more in page faults than the gather itself.
#[derive(Default)]
struct TileBuffers {
    cols: Vec<f32>,
    cols_bf16: Vec<u16>,
    scratch: Scratch,
}

thread_local! {
    static TILE_BUFFERS: std::cell::RefCell<TileBuffers> = Default::default();
}

/// The first `len` elements of `buf`, growing it (with `fill`) when shorter.
fn grown<T: Copy>(buf: &mut Vec<T>, len: usize, fill: T) -> &mut [T] {
    if buf.len() < len {
        buf.resize(len, fill);
    }
    &mut buf[..len]
}

/// Output rows per GEMM of the backward: the two products (dK and H) are
/// shaped by the rows, and 128 amortise their packing where 32 (the forward's
/// tile, in cache for its single product) spend a third of H's time on it.
const BACKWARD_TILE: usize = 128;

/// Floats a columns tile's rows are padded by for the panel products: one
/// cache line.
const ROW_PAD: usize = 16;

/// The columns form's forward (docs/cconv_spec.md §2.1): per tile of output
/// points `Y_tile = cols_tile · K`, where `cols[q][cell][:] = Σ c f_i` gathers
/// the tile's neighbour features into a (T × cells·Cin) buffer; `out` is
/// written whole (bias first), the f32 columns kept in `keep` when given.
pub(super) fn forward(
    geom: &ConvGeometry,
    feats: &[f32],
    w: ConvWeights<'_>,
    out: &mut [f32],
    precision: Precision,
    keep: Option<&mut KeptColumns>,
) {
    let ConvWeights {
        kernel,
        bias,
        cin,
        cout,
    } = w;
    let n_out = geom.n_out();
    let width = geom.cells * cin;
    let packed = (precision == Precision::Bf16).then(|| PackedB::new(kernel, width, cout));
    let panels = match precision {
        Precision::F32 => PackedPanels::new(kernel, width, cout, false),
        Precision::Bf16 => None,
    };
    // Tiles of the points with neighbours only; the others are their bias. Where
    // some are left out (the walls conv: half the particles are away from the
    // walls) the tiles' rows are summed apart and then put in their places.
    let active = geom.rows_with_pairs();
    let all = active.len() == n_out;
    let mut apart = F32.matrix(if all { 0 } else { active.len() }, cout, false);
    let y = if all { &mut *out } else { &mut apart[..] };
    // Kept columns (f32 only): each tile gathers into its rows of them instead
    // of the worker's buffer.
    let keep = keep.filter(|_| packed.is_none());
    let tile_body = |out_tile: &mut [f32], tile: &[u32], kept: Option<&mut [f32]>| {
        TILE_BUFFERS.with_borrow_mut(|bufs| {
            let rows = tile.len();
            for row in out_tile.chunks_exact_mut(cout) {
                row.copy_from_slice(bias);
            }
            match &packed {
                None => {
                    let cols = match kept {
                        Some(k) => k,
                        None => grown(&mut bufs.cols, rows * width, 0.0),
                    };
                    gather_columns(geom, feats, cin, tile, cols, width);
                    match &panels {
                        Some(kp) => {
                            matmul_panels(rows, cols, width, 1, kp.view(), out_tile, cout, true)
                        }
                        None => matmul(rows, cout, width, cols, kernel, out_tile, true),
                    }
                }
                Some(kb) => {
                    let (m_pad, k_pad) = padded(rows, width);
                    let cols = grown(&mut bufs.cols_bf16, m_pad * k_pad, 0);
                    gather_columns_bf16(geom, feats, cin, tile, cols, k_pad);
                    cols[rows * k_pad..].fill(0);
                    matmul_bf16_rounded(rows, cols, kb, out_tile, true, &mut bufs.scratch);
                }
            }
        })
    };
    let tiles = y.par_chunks_mut(TILE * cout).zip(active.par_chunks(TILE));
    match keep {
        Some(kept) => {
            kept.cols = F32.matrix(active.len(), width, false);
            tiles
                .zip(kept.cols.par_chunks_mut(TILE * width))
                .for_each(|((o, t), k)| tile_body(o, t, Some(k)));
        }
        None => tiles.for_each(|(o, t)| tile_body(o, t, None)),
    }
    if !all {
        for row in out.chunks_exact_mut(cout) {
            row.copy_from_slice(bias);
        }
        for (&q, y) in active.iter().zip(apart.chunks_exact(cout)) {
            out[q as usize * cout..][..cout].copy_from_slice(y);
        }
    }
}

/// The columns form's backward: `dK = Σ_tiles cols_tileᵀ · G_tile`, and
/// `df_i = Σ_{q: i∈N(q)} Σ_j c_{qij} (G_q K[cell]ᵀ)` as `H_tile = G_tile · Kᵀ`
/// scattered through the geometry into per-chunk accumulators (no atomics).
/// Returns (dK, df); df is empty unless `want_feats`, and starts from `df_base`
/// when given.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward(
    geom: &ConvGeometry,
    feats: &[f32],
    w: ConvWeights<'_>,
    grad_out: &[f32],
    want_feats: bool,
    precision: Precision,
    kept: Option<&KeptColumns>,
    df_base: Option<Vec<f32>>,
) -> (Vec<f32>, Vec<f32>) {
    let ConvWeights {
        kernel, cin, cout, ..
    } = w;
    let n_in = geom.n_in;
    let width = geom.cells * cin;
    // Kᵀ (cout × width): H = G · Kᵀ is computed as Hᵀ = (Kᵀ)ᵀ · Gᵀ, both operands
    // and the result contiguous along the long dimension, which the GEMM
    // streams without packing.
    let bf16 = precision == Precision::Bf16;
    // f32 where the panel microkernel runs: H against Kᵀ in panels, and dK
    // (width × cout) summed directly as colsᵀ · G.
    let kt_panels = (!bf16 && want_feats)
        .then(|| PackedPanels::new(kernel, cout, width, true))
        .flatten();
    let dk_direct = !bf16 && PackedPanels::runs_here(cout);
    // The panel products read the columns tile down its columns (dK) and write
    // it row by row (H): rows of cells·cin floats, multiples of 4 KB, would put
    // a column's elements in one L1 set; a cache line more per row does not
    // (docs/training/speed.md). Kept columns are
    // unpadded: rows of the walls conv's 192 floats do not meet that.
    let kept = kept.filter(|k| !bf16 && !k.is_empty());
    let stride = if dk_direct && kept.is_none() {
        width + ROW_PAD
    } else {
        width
    };
    let kt_rows = if want_feats && kt_panels.is_none() {
        cout
    } else {
        0
    };
    let mut kt = F32.matrix(kt_rows, width, false);
    if !kt.is_empty() {
        swap_axes(kernel, width, cout, 1, &mut kt);
    }
    let kt_packed = (bf16 && want_feats).then(|| PackedB::new(&kt, cout, width));
    // Tiles of the points with neighbours only (the others add nothing), their
    // upstream rows copied together.
    let active = geom.rows_with_pairs();
    if let Some(k) = kept {
        assert_eq!(
            k.cols.len(),
            active.len() * width,
            "kept columns of another geometry or channel count"
        );
    }
    let n_tiles = active.len().div_ceil(BACKWARD_TILE);
    // Chunks of consecutive tiles, each folded into its own dK and df, then added
    // in chunk order: no two tasks write the same place, and the sums do not
    // depend on thread scheduling (bit-identical runs, exact training resumes).
    // The first chunk's df starts from `df_base` where one is given.
    let per_chunk = n_tiles.div_ceil(CHUNKS).max(1);
    let mut bases: Vec<Option<Vec<f32>>> = vec![None; n_tiles.div_ceil(per_chunk).max(1)];
    bases[0] = df_base.filter(|_| want_feats);
    let partials: Vec<(Vec<f32>, Vec<f32>)> = bases
        .into_par_iter()
        .enumerate()
        .map(|(c, base)| {
            let mut buf = F32.matrix(BACKWARD_TILE, stride, false);
            let mut g = F32.matrix(BACKWARD_TILE, cout, false);
            let mut df =
                base.unwrap_or_else(|| F32.take(if want_feats { n_in * cin } else { 0 }, true));
            // dK (width × cout) when `dk_direct` (the panel product), else
            // summed as dKᵀ (cout × width) and transposed once at the end: the
            // `gemm` crate's microkernel writes its output tiles down columns,
            // and a row-major dK made it store element by element
            // (docs/training/speed.md). bf16: dKᵀ = Gᵀ · cols, the
            // columns as the packed right-hand side (the tile unit's layout).
            let mut dk_sum = if dk_direct {
                F32.matrix(width, cout, true)
            } else {
                F32.matrix(cout, width, true)
            };
            let mut gt = Vec::new();
            let mut packed = PackedB::default();
            let mut scratch = Scratch::default();
            for t in c * per_chunk..((c + 1) * per_chunk).min(n_tiles) {
                let tile = &active[t * BACKWARD_TILE..((t + 1) * BACKWARD_TILE).min(active.len())];
                let rows = tile.len();
                for (gq, &q) in g.chunks_exact_mut(cout).zip(tile) {
                    gq.copy_from_slice(&grad_out[q as usize * cout..][..cout]);
                }
                let g = &g[..rows * cout];
                // dK += colsᵀ · G   (the forward line was Y = cols · K)
                let cols: &[f32] = match kept {
                    Some(k) => &k.cols[t * BACKWARD_TILE * width..][..rows * width],
                    None => {
                        gather_columns(geom, feats, cin, tile, &mut buf, stride);
                        &buf[..rows * stride]
                    }
                };
                if bf16 {
                    gt.resize(cout * rows, 0.0);
                    swap_axes(g, rows, cout, 1, &mut gt);
                    packed.pack(cols, rows, width);
                    matmul_bf16(cout, &gt, &packed, &mut dk_sum, true, &mut scratch);
                } else if dk_direct {
                    let gp = Panels::in_place(g, rows, cout, cout)
                        .expect("dk_direct: cout is whole panels on a CPU that runs them");
                    matmul_panels(width, cols, 1, stride, gp, &mut dk_sum, cout, true);
                } else {
                    sgemm(
                        width,
                        cout,
                        rows,
                        cols,
                        1,
                        stride,
                        g,
                        cout,
                        1,
                        &mut dk_sum,
                        1,
                        width,
                        true,
                    );
                }
                if want_feats {
                    // H = G · Kᵀ (rows × cells·cin) over the gathered columns,
                    // then df_i += Σ_j c_j H[q][cell_j]
                    let h = &mut buf[..rows * stride];
                    match (&kt_panels, &kt_packed) {
                        (Some(kp), _) => {
                            matmul_panels(rows, g, cout, 1, kp.view(), h, stride, false)
                        }
                        (None, Some(kb)) => matmul_bf16(rows, g, kb, h, false, &mut scratch),
                        (None, None) => sgemm(
                            width, rows, cout, &kt, 1, width, g, 1, cout, h, 1, stride, false,
                        ),
                    }
                    scatter_rows(geom, h, cin, tile, &mut df, stride);
                }
            }
            if dk_direct {
                return (dk_sum.into_vec(), df);
            }
            let mut dk = F32.take(width * cout, false);
            swap_axes(&dk_sum, cout, width, 1, &mut dk);
            (dk, df)
        })
        .collect();
    let (dks, dfs): (Vec<_>, Vec<_>) = partials.into_iter().unzip();
    (
        sum_in_order(dks, width * cout),
        sum_in_order(dfs, if want_feats { n_in * cin } else { 0 }),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cconv::geometry::{ConvConfig, Radius};
    use crate::cconv::op::tests::{data, scene};

    #[test]
    fn native_bf16_rounding_equals_the_portable_one() {
        let inp = scene(300, 3);
        let g = ConvGeometry::build(&inp, &inp, Radius::Fixed(0.1125), &ConvConfig::default());
        for cin in [3, 4, 64, 96, 5] {
            let mut feats = data(inp.len() * cin, 9);
            feats[1] = 3.0e30;
            let width = 64 * cin;
            let (mut native, mut portable) = (vec![7u16; TILE * width], vec![9u16; TILE * width]);
            let all: Vec<u32> = (0..g.n_out() as u32).collect();
            for tile in all.chunks(TILE) {
                gather_columns_bf16(&g, &feats, cin, tile, &mut native, width);
                gather_columns_bf16_portable(&g, &feats, cin, tile, &mut portable, width);
                assert_eq!(native, portable, "cin {cin}, rows from {}", tile[0]);
            }
        }
    }
}
