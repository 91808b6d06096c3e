//! The continuous convolution, forward and backward (docs/cconv_spec.md §2.1, §2.7), as
//! tiled kernels over a prebuilt [`ConvGeometry`]:
//!
//! forward  `y_q = b + Σ_{i∈N(q)} Σ_j c_{qij} f_i K[cell_{qij}]`
//! with `c = a · w_j / ψ`, computed per tile of output points as
//! `Y_tile = cols_tile · K`, where `cols[q][cell][:] = Σ c f_i` gathers the
//! tile's neighbour features into a (T × cells·Cin) buffer;
//!
//! backward `dK = Σ_tiles cols_tileᵀ · G_tile`,
//! `df_i = Σ_{q: i∈N(q)} Σ_j c_{qij} (G_q K[cell]ᵀ)`, computed as
//! `H_tile = G_tile · Kᵀ` and scattered through the same geometry into
//! per-thread accumulators (no atomics), `db = Σ_q G_q`.
//!
//! Shapes: features (n_in × Cin), kernel (cells·Cin × Cout) = Open3D's
//! [D][H][W][Cin][Cout] flattened, output (n_out × Cout).
//!
//! Sparse geometries (M-CConv, a splash) run the same sums per filter cell
//! instead ([`super::cellwise`]); narrow outputs multiply first
//! ([`transform_first`]).

use super::cellwise;
use super::geometry::ConvGeometry;
use crate::bf16::{PackedB, Precision, Scratch, matmul_bf16, matmul_bf16_rounded, padded, to_bf16};
use crate::gemm::{PackedPanels, Panels, matmul, matmul_panels, sgemm};
use crate::pool::{F32, U32};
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
/// ([`conv_backward_with`]): the walls conv, whose normals are data, had half
/// its time in gathering the same columns twice. Empty where the forward took
/// another form (the backward then gathers).
#[derive(Clone, Debug, Default)]
pub struct KeptColumns {
    cols: Vec<f32>,
}

impl Drop for KeptColumns {
    fn drop(&mut self) {
        F32.give_back([std::mem::take(&mut self.cols)]);
    }
}

/// Forward pass: `out (n_out × cout) = conv(feats (n_in × cin))` with `kernel`
/// (cells·cin × cout) and `bias` (cout), its GEMMs in `precision`.
#[allow(clippy::too_many_arguments)]
pub fn conv_forward(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
    out: &mut [f32],
    precision: Precision,
) {
    conv_forward_with(geom, feats, cin, kernel, bias, cout, out, precision, None);
}

/// [`conv_forward`], its f32 columns kept in `keep` when given, for
/// [`conv_backward_with`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_forward_with(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
    out: &mut [f32],
    precision: Precision,
    keep: Option<&mut KeptColumns>,
) {
    let n_out = geom.n_out();
    assert_eq!(feats.len(), geom.n_in * cin, "features must be n_in × cin");
    assert_eq!(
        kernel.len(),
        geom.cells * cin * cout,
        "kernel must be cells·cin × cout"
    );
    assert_eq!(bias.len(), cout, "bias must have cout entries");
    assert_eq!(out.len(), n_out * cout, "output must be n_out × cout");
    if transform_first(geom, cin, cout) {
        return conv_forward_transform_first(geom, feats, cin, kernel, bias, cout, out, precision);
    }
    if let Some(plan) = cellwise::forward_plan(geom, cin, precision) {
        for row in out.chunks_exact_mut(cout) {
            row.copy_from_slice(bias);
        }
        return cellwise::conv_forward_cellwise(geom, plan, feats, cin, kernel, cout, out);
    }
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
    let mut apart = F32.take(if all { 0 } else { active.len() * cout }, false);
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
            kept.cols = F32.take(active.len() * width, false);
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
    F32.give_back([apart]);
    U32.give_back([active]);
}

/// Whether a conv multiplies by the kernel before gathering (forward) and
/// scatters before multiplying (backward): for narrow outputs (CConv's 64 → 3),
/// where that moves cout values per neighbour instead of cin. It multiplies
/// every input point where the columns multiply every output point, so only
/// when the outputs are not fewer (not M-CConv, with several particles per
/// micelle).
fn transform_first(geom: &ConvGeometry, cin: usize, cout: usize) -> bool {
    4 * cout <= cin && geom.n_in <= geom.n_out()
}

/// K' (cin × cells·cout), `K'[ci][cell·cout + co] = K[(cell·cin + ci)·cout + co]`:
/// the kernel as the transform-first products use it.
fn kernel_by_input_channel(kernel: &[f32], cells: usize, cin: usize, cout: usize) -> Vec<f32> {
    let mut kt = vec![0f32; kernel.len()];
    swap_axes(kernel, cells, cin, cout, &mut kt);
    kt
}

/// `dst[j][i][..] = src[i][j][..]` for `src` laid out as a × b blocks of `inner`
/// values: a transpose (inner = 1), or the swap of a kernel's cell and channel
/// axes (inner = cout).
pub(super) fn swap_axes(src: &[f32], a: usize, b: usize, inner: usize, dst: &mut [f32]) {
    assert!(src.len() >= a * b * inner && dst.len() >= a * b * inner);
    if inner == 1 {
        return transpose(&src[..a * b], a, b, &mut dst[..a * b]);
    }
    for i in 0..a {
        for j in 0..b {
            dst[(j * a + i) * inner..][..inner]
                .copy_from_slice(&src[(i * b + j) * inner..][..inner]);
        }
    }
}

/// `dst (b × a) = srcᵀ` for `src` a × b, in square blocks: element by element
/// the writes stride a whole row apart and every one misses the cache (a
/// kernel's transpose was 6 % of a Micelle net training iteration); within a
/// block the rows read and written stay cached.
fn transpose(src: &[f32], a: usize, b: usize, dst: &mut [f32]) {
    const BLOCK: usize = 16;
    for i0 in (0..a).step_by(BLOCK) {
        let i1 = (i0 + BLOCK).min(a);
        for j0 in (0..b).step_by(BLOCK) {
            let j1 = (j0 + BLOCK).min(b);
            for i in i0..i1 {
                let row = &src[i * b + j0..i * b + j1];
                for (j, &v) in (j0..j1).zip(row) {
                    dst[j * a + i] = v;
                }
            }
        }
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

/// Forward pass for narrow outputs (cout ≪ cin, e.g. the 64 → 3 last layer):
/// first `P = F · K'` with K' the kernel as cin × (cells·cout), then
/// `y_q = b + Σ c_j P[i][cell_j]` gathers only cout values per corner. Same sum,
/// other association: cheaper when the GEMM's n = cout would be tiny.
fn conv_forward_transform_first(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
    out: &mut [f32],
    precision: Precision,
) {
    let (cells, n_in) = (geom.cells, geom.n_in);
    let wide = cells * cout;
    let kt = kernel_by_input_channel(kernel, cells, cin, cout);
    // Every element is written by the products.
    let mut p = F32.take(n_in * wide, false);
    const ROWS: usize = 256;
    let packed = (precision == Precision::Bf16).then(|| PackedB::new(&kt, cin, wide));
    p.par_chunks_mut(ROWS * wide)
        .zip(feats.par_chunks(ROWS * cin))
        .for_each_init(Scratch::default, |scratch, (pc, fc)| {
            let rows = fc.len() / cin;
            match &packed {
                None => matmul(rows, wide, cin, fc, &kt, pc, false),
                Some(kb) => matmul_bf16(rows, fc, kb, pc, false, scratch),
            }
        });
    const ROWS_PER_TASK: usize = 64;
    out.par_chunks_mut(ROWS_PER_TASK * cout)
        .enumerate()
        .for_each(|(t, y)| {
            for row in y.chunks_exact_mut(cout) {
                row.copy_from_slice(bias);
            }
            gather_transformed(geom, &p, cout, t * ROWS_PER_TASK, y);
        });
    F32.give_back([p]);
}

dispatch!(gather_transformed(geom: &ConvGeometry, p: &[f32], cout: usize, q0: usize, y: &mut [f32]) => gather_transformed_body);

/// `y_q += Σ_cells Σ_entries c · P[input][cell]` for the rows of `y` (from q0),
/// P holding cells·cout values per input point. Each cell is summed apart and
/// then added, so consecutive cells are independent chains of additions.
#[inline(always)]
fn gather_transformed_body(geom: &ConvGeometry, p: &[f32], cout: usize, q0: usize, y: &mut [f32]) {
    // The 64 → 3 layer's width as a constant, unrolled (see gather_columns_body).
    match cout {
        3 => gather_transformed_rows(geom, p, 3, q0, y),
        _ => gather_transformed_rows(geom, p, cout, q0, y),
    }
}

#[inline(always)]
fn gather_transformed_rows(geom: &ConvGeometry, p: &[f32], cout: usize, q0: usize, y: &mut [f32]) {
    let wide = geom.cells * cout;
    let mut buf = Accumulator::new();
    let (total, acc) = buf.slice(2 * cout).split_at_mut(cout);
    for (k, yq) in y.chunks_exact_mut(cout).enumerate() {
        total.fill(0.0);
        for cell in 0..geom.cells {
            acc.fill(0.0);
            for e in geom.cell_entries(q0 + k, cell) {
                let c = geom.entry_coef[e];
                let src = &p[geom.entry_input[e] as usize * wide + cell * cout..][..cout];
                for (a, x) in acc.iter_mut().zip(src) {
                    *a = c.mul_add(*x, *a);
                }
            }
            for (t, a) in total.iter_mut().zip(acc.iter()) {
                *t += a;
            }
        }
        for (d, t) in yq.iter_mut().zip(total.iter()) {
            *d += t;
        }
    }
}

/// f32 accumulators for one row of sums: on the stack for the channel counts of
/// the networks, on the heap beyond. (A plain buffer, not a closure: a closure
/// body would not inherit the instruction set of the dispatched kernel.)
pub(super) struct Accumulator {
    stack: [f32; 128],
    heap: Vec<f32>,
}

impl Accumulator {
    #[inline(always)]
    pub(super) fn new() -> Accumulator {
        Accumulator {
            stack: [0.0; 128],
            heap: Vec::new(),
        }
    }

    #[inline(always)]
    pub(super) fn slice(&mut self, len: usize) -> &mut [f32] {
        if len <= self.stack.len() {
            &mut self.stack[..len]
        } else {
            self.heap.resize(len, 0.0);
            &mut self.heap
        }
    }
}

/// Gradients of a convolution.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvGrads {
    /// dL/dfeatures (n_in × cin); empty when not requested.
    pub feats: Vec<f32>,
    /// dL/dkernel (cells·cin × cout).
    pub kernel: Vec<f32>,
    /// dL/dbias (cout).
    pub bias: Vec<f32>,
}

/// Chunks a conv backward splits its output rows into, each with its own dK and
/// df: two fill the two cores of the machines this runs on, and the trainer
/// runs two samples side by side besides; more chunks only add df buffers to
/// zero and add up.
const CHUNKS: usize = 2;

/// Output rows per GEMM of the backward: the two products (dK and H) are
/// shaped by the rows, and 128 amortise their packing where 32 (the forward's
/// tile, in cache for its single product) spend a third of H's time on it.
const BACKWARD_TILE: usize = 128;

/// Floats a columns tile's rows are padded by for the panel products: one
/// cache line.
const ROW_PAD: usize = 16;

/// Backward pass for upstream gradient `grad_out` (n_out × cout), its GEMMs in
/// `precision` (bf16: the columns, the upstream gradient and the kernel rounded,
/// f32 sums). Positions and the window get no gradient (Open3D's op,
/// docs/cconv_spec.md §2.7). `want_feats = false` skips dL/dfeatures (for
/// inputs that are data, like the wall normals).
#[allow(clippy::too_many_arguments)]
pub fn conv_backward(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    cout: usize,
    grad_out: &[f32],
    want_feats: bool,
    precision: Precision,
) -> ConvGrads {
    conv_backward_with(
        geom, feats, cin, kernel, cout, grad_out, want_feats, precision, None, None,
    )
}

/// [`conv_backward`], reading the columns its forward kept (`kept`, of
/// [`conv_forward_with`] on the same geometry, features and `cin`) where it
/// kept any instead of gathering them again, and adding dL/dfeatures into
/// `df_base` (n_in × cin) when given, returned as the grads' `feats`: the
/// cell-major form scatters into it directly, the columns form's first chunk
/// starts from it (an M-CConv's input gradient is added to its dense stream's,
/// which was a zeroed buffer and a pass more).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv_backward_with(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    cout: usize,
    grad_out: &[f32],
    want_feats: bool,
    precision: Precision,
    kept: Option<&KeptColumns>,
    df_base: Option<Vec<f32>>,
) -> ConvGrads {
    assert_eq!(
        grad_out.len(),
        geom.n_out() * cout,
        "upstream gradient must be n_out × cout"
    );
    assert_eq!(feats.len(), geom.n_in * cin, "features must be n_in × cin");
    assert_eq!(
        kernel.len(),
        geom.cells * cin * cout,
        "kernel must be cells·cin × cout"
    );
    let n_in = geom.n_in;
    if transform_first(geom, cin, cout) {
        return conv_backward_transform_first(
            geom, feats, cin, kernel, cout, grad_out, want_feats, df_base,
        );
    }
    if let Some(plan) = cellwise::backward_plan(geom, cin, precision) {
        let df = want_feats.then(|| df_base.unwrap_or_else(|| F32.take(n_in * cin, true)));
        let (kernel, feats) =
            cellwise::conv_backward_cellwise(geom, plan, feats, cin, kernel, cout, grad_out, df);
        return ConvGrads {
            feats,
            kernel,
            bias: bias_gradient(grad_out, cout),
        };
    }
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
    let kept = kept.filter(|k| !bf16 && !k.cols.is_empty());
    let stride = if dk_direct && kept.is_none() {
        width + ROW_PAD
    } else {
        width
    };
    let mut kt = F32.take(
        if want_feats && kt_panels.is_none() {
            cout * width
        } else {
            0
        },
        false,
    );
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
            let mut buf = F32.take(BACKWARD_TILE * stride, false);
            let mut g = F32.take(BACKWARD_TILE * cout, false);
            let mut df =
                base.unwrap_or_else(|| F32.take(if want_feats { n_in * cin } else { 0 }, true));
            // dK (width × cout) when `dk_direct` (the panel product), else
            // summed as dKᵀ (cout × width) and transposed once at the end: the
            // `gemm` crate's microkernel writes its output tiles down columns,
            // and a row-major dK made it store element by element
            // (docs/training/speed.md). bf16: dKᵀ = Gᵀ · cols, the
            // columns as the packed right-hand side (the tile unit's layout).
            let mut dk_sum = F32.take(cout * width, true);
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
                F32.give_back([buf, g]);
                return (dk_sum, df);
            }
            let mut dk = F32.take(width * cout, false);
            swap_axes(&dk_sum, cout, width, 1, &mut dk);
            F32.give_back([buf, g, dk_sum]);
            (dk, df)
        })
        .collect();
    F32.give_back([kt]);
    U32.give_back([active]);
    let (dks, dfs): (Vec<_>, Vec<_>) = partials.into_iter().unzip();
    ConvGrads {
        feats: sum_in_order(dfs, if want_feats { n_in * cin } else { 0 }),
        kernel: sum_in_order(dks, width * cout),
        bias: bias_gradient(grad_out, cout),
    }
}

/// The chunks' partial sums added in chunk order (none: `len` zeros); the
/// added buffers go back to the pool.
pub(super) fn sum_in_order(parts: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut parts = parts.into_iter();
    let Some(mut total) = parts.next() else {
        return vec![0f32; len];
    };
    for p in parts {
        for (x, y) in total.iter_mut().zip(&p) {
            *x += y;
        }
        F32.give_back([p]);
    }
    total
}

/// `db = Σ_q G_q`.
fn bias_gradient(grad_out: &[f32], cout: usize) -> Vec<f32> {
    let mut bias = vec![0f32; cout];
    for row in grad_out.chunks_exact(cout) {
        for (b, g) in bias.iter_mut().zip(row) {
            *b += g;
        }
    }
    bias
}

/// Backward of [`conv_forward_transform_first`], its adjoint: the upstream
/// gradient scattered to the inputs per cell, `Z_i[cell·cout + co] = Σ c ·
/// G_q[co]` over the entries (q, cell) of input i (n_in × cells·cout), then
/// `dK' = Fᵀ · Z` and `df = Z · K'ᵀ` (K' as the forward's; added into
/// `df_base` when given). Cout values move per neighbour where the column form
/// moves cin. The products are small (f32 in either precision).
#[allow(clippy::too_many_arguments)]
fn conv_backward_transform_first(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    cout: usize,
    grad_out: &[f32],
    want_feats: bool,
    df_base: Option<Vec<f32>>,
) -> ConvGrads {
    let (cells, n_in, n_out) = (geom.cells, geom.n_in, geom.n_out());
    let wide = cells * cout;
    // Chunks of output rows, each into its own Z, added in chunk order
    // (deterministic, as the column form's partials).
    let per_chunk = n_out.div_ceil(CHUNKS).max(1);
    let partials: Vec<Vec<f32>> = (0..n_out.div_ceil(per_chunk))
        .into_par_iter()
        .map(|c| {
            let mut z = F32.take(n_in * wide, true);
            let (q0, q1) = (c * per_chunk, ((c + 1) * per_chunk).min(n_out));
            scatter_transformed(geom, grad_out, cout, q0, q1, &mut z);
            z
        })
        .collect();
    let z = sum_in_order(partials, n_in * wide);
    // dK' (cin × wide) = Fᵀ · Z, rearranged into dK's (cell·cin + ci) rows.
    let mut dkt = vec![0f32; cin * wide];
    sgemm(
        cin, wide, n_in, feats, 1, cin, &z, wide, 1, &mut dkt, wide, 1, false,
    );
    let mut dk = vec![0f32; cells * cin * cout];
    swap_axes(&dkt, cin, cells, cout, &mut dk);
    // df = [df_base +] Z · K'ᵀ: added into the given base, else overwriting a
    // buffer.
    let mut dx = Vec::new();
    if want_feats {
        let kt = kernel_by_input_channel(kernel, cells, cin, cout);
        let adding = df_base.is_some();
        dx = df_base.unwrap_or_else(|| F32.take(n_in * cin, false));
        const ROWS: usize = 256;
        dx.par_chunks_mut(ROWS * cin)
            .zip(z.par_chunks(ROWS * wide))
            .for_each(|(d, zc)| {
                let rows = zc.len() / wide;
                sgemm(
                    rows, cin, wide, zc, wide, 1, &kt, 1, wide, d, cin, 1, adding,
                );
            });
    }
    F32.give_back([z]);
    ConvGrads {
        feats: dx,
        kernel: dk,
        bias: bias_gradient(grad_out, cout),
    }
}

dispatch!(scatter_transformed(geom: &ConvGeometry, g: &[f32], cout: usize, q0: usize, q1: usize, z: &mut [f32]) => scatter_transformed_body);

/// `Z[input][cell·cout..] += c · G_q` for the entries of the rows q0..q1.
#[inline(always)]
fn scatter_transformed_body(
    geom: &ConvGeometry,
    g: &[f32],
    cout: usize,
    q0: usize,
    q1: usize,
    z: &mut [f32],
) {
    // The 64 → 3 layer's width as a constant, unrolled (see gather_columns_body).
    match cout {
        3 => scatter_transformed_rows(geom, g, 3, q0, q1, z),
        _ => scatter_transformed_rows(geom, g, cout, q0, q1, z),
    }
}

#[inline(always)]
fn scatter_transformed_rows(
    geom: &ConvGeometry,
    g: &[f32],
    cout: usize,
    q0: usize,
    q1: usize,
    z: &mut [f32],
) {
    let wide = geom.cells * cout;
    for q in q0..q1 {
        let gq = &g[q * cout..][..cout];
        for cell in 0..geom.cells {
            for e in geom.cell_entries(q, cell) {
                let c = geom.entry_coef[e];
                let dst = &mut z[geom.entry_input[e] as usize * wide + cell * cout..][..cout];
                for (d, x) in dst.iter_mut().zip(gq) {
                    *d = c.mul_add(*x, *d);
                }
            }
        }
    }
}

/// Reference forward pass: the double sum of docs/cconv_spec.md §2.1 written out, no tiles, no GEMM.
pub fn conv_forward_naive(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
) -> Vec<f32> {
    let mut out = vec![0f32; geom.n_out() * cout];
    for q in 0..geom.n_out() {
        let y = &mut out[q * cout..(q + 1) * cout];
        y.copy_from_slice(bias);
        for cell in 0..geom.cells {
            for e in geom.cell_entries(q, cell) {
                let i = geom.entry_input[e] as usize;
                for ci in 0..cin {
                    let x = geom.entry_coef[e] * feats[i * cin + ci];
                    for co in 0..cout {
                        y[co] += x * kernel[(cell * cin + ci) * cout + co];
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cconv::geometry::{ConvConfig, Radius};

    fn scene(n: usize, seed: u32) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let t = (i as f32 + seed as f32 * 0.1) * 0.7548;
                [
                    0.2 * (t * 1.3).sin(),
                    0.2 * (t * 0.77).cos(),
                    0.2 * (t * 2.1).sin() * (t * 0.3).cos(),
                ]
            })
            .collect()
    }

    /// `points` with the first `count` moved 10 m away along x (outputs without
    /// neighbours).
    fn moved_away(mut points: Vec<[f32; 3]>, count: usize) -> Vec<[f32; 3]> {
        for p in points.iter_mut().take(count) {
            p[0] += 10.0;
        }
        points
    }

    /// `points` with every third moved 10 m away: outputs without neighbours
    /// between those with, in every tile.
    fn every_third_away(mut points: Vec<[f32; 3]>) -> Vec<[f32; 3]> {
        for p in points.iter_mut().step_by(3) {
            p[0] += 10.0;
        }
        points
    }

    /// Deterministic test values in [-1, 1].
    pub(crate) fn data(len: usize, salt: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                (((i as u32).wrapping_mul(2654435761).wrapping_add(salt) >> 8) % 2001) as f32
                    / 1000.0
                    - 1.0
            })
            .collect()
    }

    #[test]
    fn the_blocked_transpose_is_the_transpose() {
        for (a, b) in [(1, 1), (3, 5), (16, 16), (17, 33), (64, 4096 / 64 + 7)] {
            let src: Vec<f32> = (0..a * b).map(|k| k as f32).collect();
            let mut dst = vec![f32::NAN; a * b];
            swap_axes(&src, a, b, 1, &mut dst);
            for i in 0..a {
                for j in 0..b {
                    assert_eq!(dst[j * a + i], src[i * b + j], "{a} × {b} at {i}, {j}");
                }
            }
        }
    }
    #[test]
    fn tiled_forward_equals_the_naive_sum() {
        // Both paths: columns (5 → 7, and 16 → 3 onto fewer outputs than inputs,
        // as M-CConv has) and transform-first (16 → 3 onto as many or more); and
        // outputs whose first tiles have no neighbours (moved 10 m away).
        let (a, b) = (scene(300, 1), scene(140, 2));
        let far = moved_away(b.clone(), 70);
        let gaps = every_third_away(b.clone());
        let cases = [
            (&a, &b, 5, 7),
            (&a, &b, 16, 3),
            (&b, &a, 16, 3),
            (&a, &far, 5, 7),
            // Output widths of whole 16-column panels (the panel product on
            // AVX2-only CPUs).
            (&a, &b, 5, 16),
            (&a, &far, 4, 32),
            (&a, &gaps, 3, 32),
            (&a, &gaps, 5, 7),
        ];
        for (cfg, (inp, out, cin, cout)) in [
            ConvConfig::default(),
            ConvConfig {
                normalize: true,
                window: false,
                ..ConvConfig::default()
            },
        ]
        .into_iter()
        .flat_map(|cfg| cases.map(|c| (cfg, c)))
        {
            let g = ConvGeometry::build(inp, out, Radius::Fixed(0.1125), &cfg);
            let feats = data(inp.len() * cin, 3);
            let k = data(64 * cin * cout, 4);
            let b = data(cout, 5);
            let mut y = vec![0.0; out.len() * cout];
            conv_forward(&g, &feats, cin, &k, &b, cout, &mut y, Precision::F32);
            let want = conv_forward_naive(&g, &feats, cin, &k, &b, cout);
            for (a, w) in y.iter().zip(&want) {
                approx::assert_abs_diff_eq!(a, w, epsilon = 2e-4);
            }
            // bf16 inputs: each term off by ≲ 2⁻⁸ relative, so the sum by at most
            // 2⁻⁸ of the sum of absolute terms.
            let abs_sum = conv_forward_naive(
                &g,
                &feats.iter().map(|x| x.abs()).collect::<Vec<_>>(),
                cin,
                &k.iter().map(|x| x.abs()).collect::<Vec<_>>(),
                &b.iter().map(|x| x.abs()).collect::<Vec<_>>(),
                cout,
            );
            let mut yb = vec![0.0; out.len() * cout];
            conv_forward(&g, &feats, cin, &k, &b, cout, &mut yb, Precision::Bf16);
            let mut worst = 0f32;
            for ((a, w), s) in yb.iter().zip(&want).zip(&abs_sum) {
                assert!(
                    (a - w).abs() <= s / 256.0 + 1e-5,
                    "bf16 {a} vs {w} (Σ|·| {s})"
                );
                worst = worst.max((a - w).abs());
            }
            assert!(worst > 0.0, "the bf16 path must round");
        }
    }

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

    /// (dK, df) of the double sum of docs/cconv_spec.md §2.1 written out, in f64,
    /// for upstream `g` (n_out × cout).
    pub(crate) fn naive_backward(
        geom: &ConvGeometry,
        feats: &[f32],
        cin: usize,
        kernel: &[f32],
        cout: usize,
        g: &[f32],
    ) -> (Vec<f64>, Vec<f64>) {
        let mut dk = vec![0f64; kernel.len()];
        let mut df = vec![0f64; feats.len()];
        for q in 0..geom.n_out() {
            for cell in 0..geom.cells {
                for e in geom.cell_entries(q, cell) {
                    let (i, w) = (geom.entry_input[e] as usize, geom.entry_coef[e] as f64);
                    for ci in 0..cin {
                        for co in 0..cout {
                            let k = (cell * cin + ci) * cout + co;
                            let gq = g[q * cout + co] as f64;
                            dk[k] += w * feats[i * cin + ci] as f64 * gq;
                            df[i * cin + ci] += w * kernel[k] as f64 * gq;
                        }
                    }
                }
            }
        }
        (dk, df)
    }

    /// The conv backward of `n_in → n_out` points against the adjoint of the
    /// naive sum, in f64; the first 140 outputs moved away (no neighbours), and
    /// with `gaps` every third too.
    fn backward_is_the_adjoint(n_in: usize, n_out: usize, cin: usize, cout: usize, gaps: bool) {
        let inp = scene(n_in, 3);
        let out = moved_away(scene(n_out, 4), 140);
        let out = if gaps { every_third_away(out) } else { out };
        let g = ConvGeometry::build(&inp, &out, Radius::Fixed(0.15), &ConvConfig::default());
        let feats = data(inp.len() * cin, 5);
        let k = data(64 * cin * cout, 6);
        let up = data(out.len() * cout, 7);
        let grads = conv_backward(&g, &feats, cin, &k, cout, &up, true, Precision::F32);
        let (dk, df) = naive_backward(&g, &feats, cin, &k, cout, &up);
        assert_eq!(
            (grads.feats.len(), grads.kernel.len()),
            (df.len(), dk.len())
        );
        for (got, want) in grads
            .feats
            .iter()
            .zip(&df)
            .chain(grads.kernel.iter().zip(&dk))
        {
            approx::assert_abs_diff_eq!(*got as f64, want, epsilon = 1e-4 * (1.0 + want.abs()));
        }
        // Again: the pooled buffers of the first pass change nothing.
        assert_eq!(
            conv_backward(&g, &feats, cin, &k, cout, &up, true, Precision::F32),
            grads
        );
        // From the columns the forward kept: the same sums, with and without
        // the input gradient.
        let bias = data(cout, 8);
        let (mut y, mut y_kept) = (vec![0f32; out.len() * cout], vec![1f32; out.len() * cout]);
        conv_forward(&g, &feats, cin, &k, &bias, cout, &mut y, Precision::F32);
        let mut kept = KeptColumns::default();
        conv_forward_with(
            &g,
            &feats,
            cin,
            &k,
            &bias,
            cout,
            &mut y_kept,
            Precision::F32,
            Some(&mut kept),
        );
        assert_eq!(y, y_kept);
        let columns_form = !transform_first(&g, cin, cout)
            && cellwise::forward_plan(&g, cin, Precision::F32).is_none();
        assert_eq!(!kept.cols.is_empty(), columns_form);
        // Added into a given df: that df plus the input gradient.
        let base = data(inp.len() * cin, 9);
        let f32 = Precision::F32;
        let added = conv_backward_with(
            &g,
            &feats,
            cin,
            &k,
            cout,
            &up,
            true,
            f32,
            None,
            Some(base.clone()),
        );
        assert_eq!(added.kernel, grads.kernel);
        for ((a, b), want) in added.feats.iter().zip(&base).zip(&df) {
            let want = *b as f64 + want;
            approx::assert_abs_diff_eq!(*a as f64, want, epsilon = 1e-4 * (1.0 + want.abs()));
        }
        for want_feats in [true, false] {
            let from_kept = conv_backward_with(
                &g,
                &feats,
                cin,
                &k,
                cout,
                &up,
                want_feats,
                f32,
                Some(&kept),
                None,
            );
            let gathered =
                conv_backward(&g, &feats, cin, &k, cout, &up, want_feats, Precision::F32);
            assert_eq!(from_kept, gathered, "want_feats {want_feats}");
        }
    }

    #[test]
    fn backward_equals_the_adjoint_in_both_forms() {
        // Columns: three backward tiles in two chunks, widths without a
        // special case and in panels; transform-first: 16 → 3 onto more outputs than inputs.
        backward_is_the_adjoint(260, 300, 5, 7, false);
        backward_is_the_adjoint(200, 300, 16, 3, false);
        // Whole 16-column panels: dK and H by the panel product where it runs.
        backward_is_the_adjoint(260, 300, 5, 16, false);
        // The walls conv's shape, with outputs without neighbours in every tile
        // (three tiles of the others).
        backward_is_the_adjoint(260, 600, 3, 32, true);
    }

    #[test]
    fn bf16_backward_is_the_f32_backward_to_bf16_rounding() {
        // Both products (dK and H) and both layouts: 64 → 64 channels as the
        // networks have, 300 outputs over three tiles.
        let inp = scene(260, 11);
        let out = scene(300, 12);
        let (cin, cout) = (64, 64);
        let g = ConvGeometry::build(&inp, &out, Radius::Fixed(0.15), &ConvConfig::default());
        let feats = data(inp.len() * cin, 8);
        let k = data(64 * cin * cout, 9);
        let up = data(out.len() * cout, 10);
        let exact = conv_backward(&g, &feats, cin, &k, cout, &up, true, Precision::F32);
        let rounded = conv_backward(&g, &feats, cin, &k, cout, &up, true, Precision::Bf16);
        let rel = |a: &[f32], b: &[f32]| {
            let d: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
            let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
            (d / n).sqrt()
        };
        // Inputs rounded to 8 significant bits: about 2⁻⁹ relative per product.
        for (a, b) in [
            (&rounded.feats, &exact.feats),
            (&rounded.kernel, &exact.kernel),
        ] {
            let e = rel(a, b);
            assert!(e < 8e-3 && e > 0.0, "{e}");
        }
        assert_eq!(rounded.bias, exact.bias);
    }

    #[test]
    fn backward_matches_finite_differences() {
        // L = Σ G ⊙ conv(f): check dL/df, dL/dK, dL/db against central
        // differences of the (linear) forward pass, in f64 on the naive sum.
        let inp = scene(120, 7);
        let out = scene(60, 8);
        let (cin, cout) = (3, 4);
        let cfg = ConvConfig::default();
        let g = ConvGeometry::build(&inp, &out, Radius::Fixed(0.15), &cfg);
        let feats = data(inp.len() * cin, 1);
        let k = data(64 * cin * cout, 2);
        let b = data(cout, 3);
        let up = data(out.len() * cout, 4);
        let grads = conv_backward(&g, &feats, cin, &k, cout, &up, true, Precision::F32);
        let loss = |f: &[f32], k: &[f32], b: &[f32]| -> f64 {
            conv_forward_naive(&g, f, cin, k, b, cout)
                .iter()
                .zip(&up)
                .map(|(y, u)| *y as f64 * *u as f64)
                .sum()
        };
        let eps = 1e-2f32;
        for idx in [0usize, 17, 101, 250, 359] {
            let (mut fp, mut fm) = (feats.clone(), feats.clone());
            fp[idx] += eps;
            fm[idx] -= eps;
            let fd = (loss(&fp, &k, &b) - loss(&fm, &k, &b)) / (2.0 * eps as f64);
            approx::assert_relative_eq!(
                grads.feats[idx] as f64,
                fd,
                max_relative = 1e-3,
                epsilon = 1e-4
            );
        }
        for idx in [0usize, 5, 333, 500, 767] {
            let (mut kp, mut km) = (k.clone(), k.clone());
            kp[idx] += eps;
            km[idx] -= eps;
            let fd = (loss(&feats, &kp, &b) - loss(&feats, &km, &b)) / (2.0 * eps as f64);
            approx::assert_relative_eq!(
                grads.kernel[idx] as f64,
                fd,
                max_relative = 1e-3,
                epsilon = 1e-4
            );
        }
        for idx in 0..cout {
            let (mut bp, mut bm) = (b.clone(), b.clone());
            bp[idx] += eps;
            bm[idx] -= eps;
            let fd = (loss(&feats, &k, &bp) - loss(&feats, &k, &bm)) / (2.0 * eps as f64);
            approx::assert_relative_eq!(
                grads.bias[idx] as f64,
                fd,
                max_relative = 1e-3,
                epsilon = 1e-4
            );
        }
    }
}
