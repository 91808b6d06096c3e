//! The continuous convolution, forward and backward (docs/cconv_spec.md §2.1, §2.7),
//! over a prebuilt [`ConvGeometry`]:
//!
//! forward  `y_q = b + Σ_{i∈N(q)} Σ_j c_{qij} f_i K[cell_{qij}]`, `c = a · w_j / ψ`;
//! backward `dK = Σ_q Σ_j c_{qij} f_iᵀ G_q` per cell, `df_i = Σ_{q: i∈N(q)} Σ_j
//! c_{qij} G_q K[cell]ᵀ`, `db = Σ_q G_q`.
//!
//! Shapes: features (n_in × Cin), kernel (cells·Cin × Cout) = Open3D's
//! [D][H][W][Cin][Cout] flattened, output (n_out × Cout).
//!
//! Three forms compute these sums, each a file with its forward beside its
//! backward: [`super::columns`] (dense geometries), [`super::cellwise`] (sparse
//! ones: M-CConv, a splash) and [`super::transform_first`] (narrow outputs).
//! [`Form::of`] chooses among them, here only.

use super::cellwise;
use super::columns::{self, KeptColumns};
use super::geometry::ConvGeometry;
use super::plan::CellPlan;
pub use super::shared::ConvWeights;
use super::transform_first;
use crate::bf16::Precision;

/// The form a pass runs in.
enum Form<'g> {
    /// Multiply by the kernel first, then gather or scatter cout values.
    TransformFirst,
    /// Per filter cell over the geometry's cell-major plan.
    CellMajor(&'g CellPlan),
    /// Gathered columns times the kernel, per tile of output points.
    Columns,
}

impl<'g> Form<'g> {
    /// The form of a forward (`forward`) or backward pass of `w` over `geom`.
    fn of(
        geom: &'g ConvGeometry,
        w: &ConvWeights<'_>,
        precision: Precision,
        forward: bool,
    ) -> Form<'g> {
        if transform_first(geom, w.cin, w.cout) {
            return Form::TransformFirst;
        }
        let plan = if forward {
            cellwise::forward_plan(geom, w.cin, precision)
        } else {
            cellwise::backward_plan(geom, w.cin, precision)
        };
        plan.map_or(Form::Columns, Form::CellMajor)
    }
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

/// Forward pass: `out (n_out × cout) = conv(feats (n_in × cin))` with `w`, its
/// GEMMs in `precision`.
pub fn conv_forward(
    geom: &ConvGeometry,
    feats: &[f32],
    w: ConvWeights<'_>,
    out: &mut [f32],
    precision: Precision,
) {
    conv_forward_with(geom, feats, w, out, precision, None);
}

/// [`conv_forward`], its f32 columns kept in `keep` when given (the columns
/// form only), for [`conv_backward_with`].
pub(crate) fn conv_forward_with(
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
    w.check(geom, feats);
    assert_eq!(bias.len(), cout, "bias must have cout entries");
    assert_eq!(
        out.len(),
        geom.n_out() * cout,
        "output must be n_out × cout"
    );
    match Form::of(geom, &w, precision, true) {
        Form::TransformFirst => transform_first::forward(geom, feats, w, out, precision),
        Form::CellMajor(plan) => {
            for row in out.chunks_exact_mut(cout) {
                row.copy_from_slice(bias);
            }
            cellwise::conv_forward_cellwise(geom, plan, feats, cin, kernel, cout, out);
        }
        Form::Columns => columns::forward(geom, feats, w, out, precision, keep),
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

/// Backward pass for upstream gradient `grad_out` (n_out × cout), its GEMMs in
/// `precision` (bf16: the columns, the upstream gradient and the kernel rounded,
/// f32 sums). Positions and the window get no gradient (Open3D's op,
/// docs/cconv_spec.md §2.7). `want_feats = false` skips dL/dfeatures (for
/// inputs that are data, like the wall normals).
pub fn conv_backward(
    geom: &ConvGeometry,
    feats: &[f32],
    w: ConvWeights<'_>,
    grad_out: &[f32],
    want_feats: bool,
    precision: Precision,
) -> ConvGrads {
    conv_backward_with(geom, feats, w, grad_out, want_feats, precision, None, None)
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
    w: ConvWeights<'_>,
    grad_out: &[f32],
    want_feats: bool,
    precision: Precision,
    kept: Option<&KeptColumns>,
    df_base: Option<Vec<f32>>,
) -> ConvGrads {
    let ConvWeights {
        kernel, cin, cout, ..
    } = w;
    assert_eq!(
        grad_out.len(),
        geom.n_out() * cout,
        "upstream gradient must be n_out × cout"
    );
    w.check(geom, feats);
    let (kernel, feats) = match Form::of(geom, &w, precision, false) {
        Form::TransformFirst => {
            transform_first::backward(geom, feats, w, grad_out, want_feats, df_base)
        }
        Form::CellMajor(plan) => {
            let df = want_feats
                .then(|| df_base.unwrap_or_else(|| crate::pool::F32.take(geom.n_in * cin, true)));
            cellwise::conv_backward_cellwise(geom, plan, feats, cin, kernel, cout, grad_out, df)
        }
        Form::Columns => columns::backward(
            geom, feats, w, grad_out, want_feats, precision, kept, df_base,
        ),
    };
    ConvGrads {
        feats,
        kernel,
        bias: bias_gradient(grad_out, cout),
    }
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

/// Reference forward pass: the double sum of docs/cconv_spec.md §2.1 written out, no tiles, no GEMM.
pub fn conv_forward_naive(geom: &ConvGeometry, feats: &[f32], w: ConvWeights<'_>) -> Vec<f32> {
    let ConvWeights {
        kernel,
        bias,
        cin,
        cout,
    } = w;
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

    pub(crate) fn scene(n: usize, seed: u32) -> Vec<[f32; 3]> {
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
            conv_forward(
                &g,
                &feats,
                ConvWeights::new(&k, &b, cin, cout),
                &mut y,
                Precision::F32,
            );
            let want = conv_forward_naive(&g, &feats, ConvWeights::new(&k, &b, cin, cout));
            for (a, w) in y.iter().zip(&want) {
                approx::assert_abs_diff_eq!(a, w, epsilon = 2e-4);
            }
            // bf16 inputs: each term off by ≲ 2⁻⁸ relative, so the sum by at most
            // 2⁻⁸ of the sum of absolute terms.
            let abs_sum = conv_forward_naive(
                &g,
                &feats.iter().map(|x| x.abs()).collect::<Vec<_>>(),
                ConvWeights::new(
                    &k.iter().map(|x| x.abs()).collect::<Vec<_>>(),
                    &b.iter().map(|x| x.abs()).collect::<Vec<_>>(),
                    cin,
                    cout,
                ),
            );
            let mut yb = vec![0.0; out.len() * cout];
            conv_forward(
                &g,
                &feats,
                ConvWeights::new(&k, &b, cin, cout),
                &mut yb,
                Precision::Bf16,
            );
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
        let grads = conv_backward(
            &g,
            &feats,
            ConvWeights::new(&k, &[], cin, cout),
            &up,
            true,
            Precision::F32,
        );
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
            conv_backward(
                &g,
                &feats,
                ConvWeights::new(&k, &[], cin, cout),
                &up,
                true,
                Precision::F32
            ),
            grads
        );
        // From the columns the forward kept: the same sums, with and without
        // the input gradient.
        let bias = data(cout, 8);
        let (mut y, mut y_kept) = (vec![0f32; out.len() * cout], vec![1f32; out.len() * cout]);
        conv_forward(
            &g,
            &feats,
            ConvWeights::new(&k, &bias, cin, cout),
            &mut y,
            Precision::F32,
        );
        let mut kept = KeptColumns::default();
        conv_forward_with(
            &g,
            &feats,
            ConvWeights::new(&k, &bias, cin, cout),
            &mut y_kept,
            Precision::F32,
            Some(&mut kept),
        );
        assert_eq!(y, y_kept);
        let columns_form = !transform_first(&g, cin, cout)
            && cellwise::forward_plan(&g, cin, Precision::F32).is_none();
        assert_eq!(!kept.is_empty(), columns_form);
        // Added into a given df: that df plus the input gradient.
        let base = data(inp.len() * cin, 9);
        let f32 = Precision::F32;
        let added = conv_backward_with(
            &g,
            &feats,
            ConvWeights::new(&k, &[], cin, cout),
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
                ConvWeights::new(&k, &[], cin, cout),
                &up,
                want_feats,
                f32,
                Some(&kept),
                None,
            );
            let gathered = conv_backward(
                &g,
                &feats,
                ConvWeights::new(&k, &[], cin, cout),
                &up,
                want_feats,
                Precision::F32,
            );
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
        let exact = conv_backward(
            &g,
            &feats,
            ConvWeights::new(&k, &[], cin, cout),
            &up,
            true,
            Precision::F32,
        );
        let rounded = conv_backward(
            &g,
            &feats,
            ConvWeights::new(&k, &[], cin, cout),
            &up,
            true,
            Precision::Bf16,
        );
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
        let grads = conv_backward(
            &g,
            &feats,
            ConvWeights::new(&k, &[], cin, cout),
            &up,
            true,
            Precision::F32,
        );
        let loss = |f: &[f32], k: &[f32], b: &[f32]| -> f64 {
            conv_forward_naive(&g, f, ConvWeights::new(k, b, cin, cout))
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
