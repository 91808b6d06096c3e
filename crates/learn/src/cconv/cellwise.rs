//! The convolution of [`super::op`] in cell-major form, for geometries where many
//! (output point, cell) pairs are empty — M-CConv, where a micelle of a few
//! particles touches a few of the 64 filter cells (fill 0.26–0.38 on sim_2000's
//! splash frames 25 and 49): the columns GEMM would multiply zeros. Per filter
//! cell c, over the output points whose cell c has entries (docs/cconv_spec.md
//! §2.1 with the sum over cells outermost; docs/cconv.md, "Cell-major form"):
//!
//! ```text
//! A_c[p]  = Σ_{e ∈ (q_p, c)} coef_e · f_input(e)              (P_c × cin)
//! y_q    += (A_c · K_c)[p]          for the q = q_p            K_c: cin × cout
//! dK_c    = A_cᵀ · G_c,  G_c[p] = G_{q_p}                      (cin × cout)
//! df_i   += coef_e · (G_c · K_cᵀ)[p]   for the entries e of (q_p, c), input i
//! ```
//!
//! The same sums as the columns form, added in another order (cell by cell
//! instead of the GEMM's blocking): equal to rounding, not bit for bit.

use super::geometry::ConvGeometry;
use super::plan::{BlockPairs, CellPlan, block_rows};
use super::shared::{Accumulator, swap_axes};
use crate::bf16::Precision;
use crate::gemm::{PackedPanels, Panels, matmul_panels, sgemm};
use crate::pool::F32;
use rayon::prelude::*;

/// Inputs narrower than this stay in columns (the wall normals, [1, v*]): a
/// product per cell with k = cin = 3 or 4 does next to nothing per call.
const MIN_CHANNELS: usize = 16;

/// The plan to run the forward of a conv of `cin` input channels over `geom`
/// in cell-major form, or `None` where the columns are the faster: a full
/// geometry, narrow inputs, or bf16 (whose tile products want dense columns).
pub(super) fn forward_plan(
    geom: &ConvGeometry,
    cin: usize,
    precision: Precision,
) -> Option<&CellPlan> {
    backward_plan(geom, cin, precision).filter(|p| p.forward)
}

/// As [`forward_plan`], for the backward (which M-CConv runs cell-major at
/// every fill).
pub(super) fn backward_plan(
    geom: &ConvGeometry,
    cin: usize,
    precision: Precision,
) -> Option<&CellPlan> {
    if cin < MIN_CHANNELS || precision != Precision::F32 {
        return None;
    }
    geom.cell_plan()
}

/// Which passes of an f32 conv of `cin` channels over `geom` run cell-major:
/// (forward, backward).
pub fn picks_cell_major(geom: &ConvGeometry, cin: usize) -> (bool, bool) {
    (
        forward_plan(geom, cin, Precision::F32).is_some(),
        backward_plan(geom, cin, Precision::F32).is_some(),
    )
}

dispatch!(gather_pairs(geom: &ConvGeometry, feats: &[f32], cin: usize, block: &BlockPairs, a: &mut [f32]) => gather_pairs_body);

/// `A[p] = Σ coef · f_input` over the entries of every pair p of a block
/// (P × cin), read in the geometry's (point, cell) order and written to the
/// cell-major slots.
#[inline(always)]
fn gather_pairs_body(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    block: &BlockPairs,
    a: &mut [f32],
) {
    // Fixed channel counts, unrolled into vectors (as the columns' gather).
    match cin {
        32 => gather_pairs_of(geom, feats, 32, block, a),
        64 => gather_pairs_of(geom, feats, 64, block, a),
        96 => gather_pairs_of(geom, feats, 96, block, a),
        _ => gather_pairs_of(geom, feats, cin, block, a),
    }
}

#[inline(always)]
fn gather_pairs_of(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    block: &BlockPairs,
    a: &mut [f32],
) {
    let (input, coef) = (&geom.entry_input, &geom.entry_coef);
    let mut buf = Accumulator::new();
    let acc = buf.slice(cin);
    let mut slot = block.starts.clone();
    for q in block.q0..block.q1 {
        for (c, next) in slot.iter_mut().take(geom.cells).enumerate() {
            let entries = geom.cell_entries(q, c);
            if entries.is_empty() {
                continue;
            }
            acc.fill(0.0);
            for e in entries {
                let w = coef[e];
                let f = &feats[input[e] as usize * cin..][..cin];
                for (x, y) in acc.iter_mut().zip(f) {
                    *x = w.mul_add(*y, *x);
                }
            }
            a[*next * cin..][..cin].copy_from_slice(acc);
            *next += 1;
        }
    }
}

dispatch!(scatter_pairs(geom: &ConvGeometry, h: &[f32], cin: usize, block: &BlockPairs, df: &mut [f32]) => scatter_pairs_body);

/// `df_i += coef · H[p]` over the entries of every pair of a block (H: P × cin,
/// cell-major like A), in the geometry's order.
#[inline(always)]
fn scatter_pairs_body(
    geom: &ConvGeometry,
    h: &[f32],
    cin: usize,
    block: &BlockPairs,
    df: &mut [f32],
) {
    match cin {
        32 => scatter_pairs_of(geom, h, 32, block, df),
        64 => scatter_pairs_of(geom, h, 64, block, df),
        96 => scatter_pairs_of(geom, h, 96, block, df),
        _ => scatter_pairs_of(geom, h, cin, block, df),
    }
}

#[inline(always)]
fn scatter_pairs_of(
    geom: &ConvGeometry,
    h: &[f32],
    cin: usize,
    block: &BlockPairs,
    df: &mut [f32],
) {
    let mut slot = block.starts.clone();
    for q in block.q0..block.q1 {
        for (c, next) in slot.iter_mut().take(geom.cells).enumerate() {
            let entries = geom.cell_entries(q, c);
            if entries.is_empty() {
                continue;
            }
            let src = &h[*next * cin..][..cin];
            *next += 1;
            for e in entries {
                let w = geom.entry_coef[e];
                let dst = &mut df[geom.entry_input[e] as usize * cin..][..cin];
                for (d, x) in dst.iter_mut().zip(src) {
                    *d += w * x;
                }
            }
        }
    }
}

/// A copy of `geom` whose convs run cell-major (its plan built whatever its
/// fill) or in columns, for timing the two forms side by side (`micelle bench
/// --conv-forms`, how `plan::MAX_FILL` and the forward's rule were chosen).
pub fn in_form(geom: &ConvGeometry, cell_major: bool) -> ConvGeometry {
    let mut g = geom.clone();
    g.cell_plan = std::sync::OnceLock::from(cell_major.then(|| CellPlan::build(geom.plan_shape())));
    g
}

/// Forward over `plan` (of `geom`), `out` already holding the bias:
/// `out_q += Σ_c (A_c · K_c)[q]`.
pub(super) fn conv_forward_cellwise(
    geom: &ConvGeometry,
    plan: &CellPlan,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    cout: usize,
    out: &mut [f32],
) {
    let rows = block_rows(geom.n_out());
    // K_c is rows c·cin.. of the kernel packed once (whole panels of cout).
    let panels = PackedPanels::new(kernel, geom.cells * cin, cout, false);
    plan.blocks
        .par_iter()
        .zip(out.par_chunks_mut(rows * cout))
        .for_each(|(block, y)| {
            let p = block.pairs();
            let mut a = F32.matrix(p, cin, false);
            gather_pairs(geom, feats, cin, block, &mut a);
            let mut prod = F32.matrix(p, cout, false);
            for c in 0..geom.cells {
                let (s, rows) = block.cell(c);
                let n = rows.len();
                if n == 0 {
                    continue;
                }
                let t = &mut prod[s * cout..(s + n) * cout];
                let a_c = &a[s * cin..];
                match &panels {
                    Some(kp) => {
                        let k_c = kp.view().rows(c * cin..(c + 1) * cin);
                        matmul_panels(n, a_c, cin, 1, k_c, t, cout, false);
                    }
                    None => {
                        let k_c = &kernel[c * cin * cout..(c + 1) * cin * cout];
                        sgemm(n, cout, cin, a_c, cin, 1, k_c, cout, 1, t, cout, 1, false);
                    }
                }
            }
            // Each point's cells added in cell order.
            let mut slot = block.starts.clone();
            for (q, yq) in (block.q0..block.q1).zip(y.chunks_exact_mut(cout)) {
                for (c, next) in slot.iter_mut().take(geom.cells).enumerate() {
                    if geom.cell_entries(q, c).is_empty() {
                        continue;
                    }
                    for (o, v) in yq.iter_mut().zip(&prod[*next * cout..][..cout]) {
                        *o += v;
                    }
                    *next += 1;
                }
            }
        });
}

/// Backward over `plan` (of `geom`) for upstream `grad_out` (n_out × cout):
/// (dK, df), dL/dfeatures added into `df` (n_in × cin) when given, else empty.
#[allow(clippy::too_many_arguments)]
pub(super) fn conv_backward_cellwise(
    geom: &ConvGeometry,
    plan: &CellPlan,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    cout: usize,
    grad_out: &[f32],
    df: Option<Vec<f32>>,
) -> (Vec<f32>, Vec<f32>) {
    let cells = geom.cells;
    let want_feats = df.is_some();
    // The panel products where they run: dK_c against G_c in place, H_c
    // against Kᵀ packed once (cell c: columns c·cin.. of it, whole panels
    // when cin is).
    let kt_panels = (want_feats && PackedPanels::runs_here(cin))
        .then(|| PackedPanels::new(kernel, cout, cells * cin, true))
        .flatten();
    // Else K_cᵀ (cout × cin) of every cell: H_c is computed as its transpose
    // K_c · G_cᵀ with both operands and the result contiguous along the
    // GEMM's rows, which it reads and writes without packing (faster where the
    // GEMM would otherwise pack: docs/training/speed.md).
    let kt_rows = if want_feats && kt_panels.is_none() {
        cells * cout
    } else {
        0
    };
    let mut kt = F32.matrix(kt_rows, cin, false);
    for (k_c, kt_c) in kernel
        .chunks_exact(cin * cout)
        .zip(kt.chunks_exact_mut(cin * cout))
    {
        swap_axes(k_c, cin, cout, 1, kt_c);
    }
    // The blocks in one pass into one dK and df: the trainer runs the samples
    // of a batch side by side, which keeps the cores busy; chunks of blocks
    // with their own dK and df had those to zero and add (with the unzeroed
    // forward buffers, 1.2 % of a Micelle-net iteration on a Zen 3 EPYC).
    let most = plan.blocks.iter().map(BlockPairs::pairs).max().unwrap_or(0);
    let mut a = F32.matrix(most, cin, false);
    let mut g = F32.matrix(most, cout, false);
    let mut h = F32.matrix(if want_feats { most } else { 0 }, cin, false);
    let mut dk = F32.take(cells * cin * cout, true);
    let mut df = df.unwrap_or_default();
    assert!(
        !want_feats || df.len() == geom.n_in * cin,
        "df must be n_in × cin"
    );
    for block in &plan.blocks {
        gather_pairs(geom, feats, cin, block, &mut a);
        for (&q, gp) in block.rows.iter().zip(g.chunks_exact_mut(cout)) {
            gp.copy_from_slice(&grad_out[q as usize * cout..][..cout]);
        }
        for c in 0..cells {
            let (s, rows) = block.cell(c);
            let n = rows.len();
            if n == 0 {
                continue;
            }
            let (a_c, g_c) = (&a[s * cin..(s + n) * cin], &g[s * cout..(s + n) * cout]);
            // dK_c (cin × cout) += A_cᵀ · G_c
            let dk_c = &mut dk[c * cin * cout..(c + 1) * cin * cout];
            match Panels::in_place(g_c, n, cout, cout) {
                Some(gp) => matmul_panels(cin, a_c, 1, cin, gp, dk_c, cout, true),
                None => sgemm(cin, cout, n, a_c, 1, cin, g_c, cout, 1, dk_c, cout, 1, true),
            }
            if want_feats {
                // H_c (n × cin) = G_c · K_cᵀ
                let h_c = &mut h[s * cin..(s + n) * cin];
                match &kt_panels {
                    Some(kp) => {
                        let kt_c = kp.view().columns(c * cin..(c + 1) * cin);
                        matmul_panels(n, g_c, cout, 1, kt_c, h_c, cin, false);
                    }
                    // As H_cᵀ = (K_cᵀ)ᵀ · G_cᵀ.
                    None => {
                        let kt_c = &kt[c * cin * cout..(c + 1) * cin * cout];
                        sgemm(cin, n, cout, kt_c, 1, cin, g_c, 1, cout, h_c, 1, cin, false);
                    }
                }
            }
        }
        if want_feats {
            scatter_pairs(geom, &h, cin, block, &mut df);
        }
    }
    (dk, df)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cconv::geometry::{ConvConfig, Radius};
    use crate::cconv::op::tests::{data, naive_backward};
    use crate::cconv::op::{
        ConvWeights, conv_backward, conv_backward_with, conv_forward, conv_forward_naive,
    };

    /// 300 points in a 0.5 m box and 40 output points among them, at a radius
    /// that gives each output a few neighbours: most of its 64 cells empty.
    fn sparse() -> ConvGeometry {
        let pts = |n: usize, salt: f32| -> Vec<[f32; 3]> {
            (0..n)
                .map(|i| {
                    let t = i as f32 * 0.618_034 + salt;
                    [
                        0.5 * (t * 1.7).sin(),
                        0.5 * (t * 0.9).cos(),
                        0.5 * (t * 2.3).sin(),
                    ]
                })
                .collect()
        };
        ConvGeometry::build(
            &pts(300, 0.0),
            &pts(40, 0.3),
            Radius::Fixed(0.12),
            &ConvConfig::default(),
        )
    }

    fn assert_close(got: &[f32], want: impl Iterator<Item = f64>) {
        let want: Vec<f64> = want.collect();
        let scale = want.iter().fold(0f64, |m, x| m.max(x.abs()));
        assert!(scale > 0.0);
        for (k, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!((*g as f64 - w).abs() <= 1e-5 * scale, "{k}: {g} vs {w}");
        }
    }

    #[test]
    fn the_cell_major_form_computes_the_convolution_and_its_gradients() {
        let geom = sparse();
        // 8 outputs by the `gemm` crate, 16 (whole panels) by the panel
        // products where they run.
        for (cin, cout) in [(32, 8), (32, 16)] {
            let plan =
                forward_plan(&geom, cin, Precision::F32).expect("a sparse geometry gets a plan");
            assert!(plan.blocks.iter().map(BlockPairs::pairs).sum::<usize>() > 0);
            let feats = data(geom.n_in * cin, 1);
            let kernel = data(geom.cells * cin * cout, 2);
            let bias = data(cout, 3);
            let mut out = vec![0f32; geom.n_out() * cout];
            conv_forward(
                &geom,
                &feats,
                ConvWeights::new(&kernel, &bias, cin, cout),
                &mut out,
                Precision::F32,
            );
            let want =
                conv_forward_naive(&geom, &feats, ConvWeights::new(&kernel, &bias, cin, cout));
            assert_close(&out, want.iter().map(|&x| x as f64));
            let g = data(geom.n_out() * cout, 4);
            let grads = conv_backward(
                &geom,
                &feats,
                ConvWeights::new(&kernel, &[], cin, cout),
                &g,
                true,
                Precision::F32,
            );
            let (dk, df) = naive_backward(&geom, &feats, cin, &kernel, cout, &g);
            assert_close(&grads.kernel, dk.into_iter());
            assert_close(&grads.feats, df.into_iter());
            // Without the input gradient the kernel's is the same, bit for bit.
            let no_df = conv_backward(
                &geom,
                &feats,
                ConvWeights::new(&kernel, &[], cin, cout),
                &g,
                false,
                Precision::F32,
            );
            assert_eq!(no_df.kernel, grads.kernel);
            assert!(no_df.feats.is_empty());
            // Scattered into a given df: that df plus the input gradient.
            let base = data(geom.n_in * cin, 5);
            let added = conv_backward_with(
                &geom,
                &feats,
                ConvWeights::new(&kernel, &[], cin, cout),
                &g,
                true,
                Precision::F32,
                None,
                Some(base.clone()),
            );
            assert_eq!(added.kernel, grads.kernel);
            let (_, df) = naive_backward(&geom, &feats, cin, &kernel, cout, &g);
            assert_close(
                &added.feats,
                df.iter().zip(&base).map(|(d, b)| d + *b as f64),
            );
        }
    }

    #[test]
    fn full_particle_convs_narrow_inputs_and_bf16_keep_the_columns() {
        let geom = sparse();
        assert!(backward_plan(&geom, 3, Precision::F32).is_none());
        assert!(backward_plan(&geom, 32, Precision::Bf16).is_none());
        // A particle conv in a dense block of fluid: nearly every cell occupied.
        let block: Vec<[f32; 3]> = (0..12 * 12 * 12)
            .map(|i| {
                [
                    (i % 12) as f32 * 0.05,
                    (i / 12 % 12) as f32 * 0.05,
                    (i / 144) as f32 * 0.05,
                ]
            })
            .collect();
        let dense = ConvGeometry::build(
            &block,
            &block,
            Radius::Fixed(0.1125),
            &ConvConfig::default(),
        );
        assert_eq!(picks_cell_major(&dense, 32), (false, false));
        // The same points pooled into fewer outputs (M-CConv's shape) go cell-major.
        let pooled = ConvGeometry::build(
            &block,
            &block[..100],
            Radius::Fixed(0.1125),
            &ConvConfig::default(),
        );
        assert!(picks_cell_major(&pooled, 32).1);
    }
}
