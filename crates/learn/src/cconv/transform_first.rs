//! The transform-first form of the convolution, for narrow outputs (cout ≪ cin,
//! e.g. the 64 → 3 last layer): the features are multiplied by the kernel
//! first, and only cout values per neighbour tap are gathered (forward) or
//! scattered (backward). The same sums as the columns form, associated
//! otherwise.

use super::geometry::ConvGeometry;
use super::shared::{Accumulator, CHUNKS, ConvWeights, sum_in_order, swap_axes};
use crate::bf16::{PackedB, Precision, Scratch, matmul_bf16};
use crate::gemm::{matmul, sgemm};
use crate::pool::F32;
use rayon::prelude::*;

/// K' (cin × cells·cout), `K'[ci][cell·cout + co] = K[(cell·cin + ci)·cout + co]`:
/// the kernel as the transform-first products use it.
fn kernel_by_input_channel(kernel: &[f32], cells: usize, cin: usize, cout: usize) -> Vec<f32> {
    let mut kt = vec![0f32; kernel.len()];
    swap_axes(kernel, cells, cin, cout, &mut kt);
    kt
}

/// Forward pass for narrow outputs (cout ≪ cin, e.g. the 64 → 3 last layer):
/// first `P = F · K'` with K' the kernel as cin × (cells·cout), then
/// `y_q = b + Σ c_j P[i][cell_j]` gathers only cout values per corner. Same sum,
/// other association: cheaper when the GEMM's n = cout would be tiny.
pub(super) fn forward(
    geom: &ConvGeometry,
    feats: &[f32],
    w: ConvWeights<'_>,
    out: &mut [f32],
    precision: Precision,
) {
    let ConvWeights {
        kernel,
        bias,
        cin,
        cout,
    } = w;
    let (cells, n_in) = (geom.cells, geom.n_in);
    let wide = cells * cout;
    let kt = kernel_by_input_channel(kernel, cells, cin, cout);
    // Every element is written by the products.
    let mut p = F32.matrix(n_in, wide, false);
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
}

dispatch!(gather_transformed(geom: &ConvGeometry, p: &[f32], cout: usize, q0: usize, y: &mut [f32]) => gather_transformed_body);

/// `y_q += Σ_cells Σ_entries c · P[input][cell]` for the rows of `y` (from q0),
/// P holding cells·cout values per input point. Each cell is summed apart and
/// then added, so consecutive cells are independent chains of additions.
#[inline(always)]
fn gather_transformed_body(geom: &ConvGeometry, p: &[f32], cout: usize, q0: usize, y: &mut [f32]) {
    // The 64 → 3 layer's width as a constant, unrolled (see the columns form's gather).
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

/// Backward of [`forward`], its adjoint: the upstream
/// gradient scattered to the inputs per cell, `Z_i[cell·cout + co] = Σ c ·
/// G_q[co]` over the entries (q, cell) of input i (n_in × cells·cout), then
/// `dK' = Fᵀ · Z` and `df = Z · K'ᵀ` (K' as the forward's; added into
/// `df_base` when given). Cout values move per neighbour where the column form
/// moves cin. The products are small (f32 in either precision). Returns (dK, df).
pub(super) fn backward(
    geom: &ConvGeometry,
    feats: &[f32],
    w: ConvWeights<'_>,
    grad_out: &[f32],
    want_feats: bool,
    df_base: Option<Vec<f32>>,
) -> (Vec<f32>, Vec<f32>) {
    let ConvWeights {
        kernel, cin, cout, ..
    } = w;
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
    let z = F32.adopt(sum_in_order(partials, n_in * wide), wide);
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
    (dk, dx)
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
    // The 64 → 3 layer's width as a constant, unrolled (see the columns form's gather).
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
