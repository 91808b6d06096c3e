//! PCNN's parametric continuous convolution (Wang et al., CVPR 2018) as a
//! learnable filter basis (docs/baselines.md, "PCNN"). PCNN's kernel is an MLP
//! of the offset, g(z) → Cin × Cout. With its last layer linear,
//! g(z) = Σ_h A_h σ_h(z) + a, so the convolution is a basis convolution with
//! the basis functions φ = [σ_1 … σ_H, 1] (the MLP's last hidden layer and a
//! constant) and the kernel cells K_h = A_h — the same gather and GEMM as
//! CConv's, with H + 1 taps per pair. Here the hidden part is
//! z = d / R → ReLU(W₁ z + b₁) → ReLU(W₂ · + b₂), of width [`PCNN_HIDDEN`].
//!
//! Unlike a fixed basis, φ has parameters: the backward goes through the
//! geometry's coefficients ([`coefficient_gradients`]: dL/d(a φ_c / ψ) of every
//! entry, from a conv's input, kernel and output gradient) and then through the
//! MLP, pair by pair ([`KernelMlp::backward`]). A geometry is built from the
//! current weights every step, so it always follows the optimiser.

use crate::cconv::FilterBasis;
use crate::cconv::geometry::{ConvConfig, ConvGeometry, window};
use crate::gemm::sgemm;
use crate::layers::{ConvLayer, DenseLayer};
use rayon::prelude::*;

/// Width of the kernel MLP's hidden layers (docs/baselines.md's choice).
pub const PCNN_HIDDEN: usize = 32;

/// Kernel cells of a PCNN conv: the hidden units and the constant.
pub const PCNN_CELLS: usize = PCNN_HIDDEN + 1;

/// Output points per parallel task of the backward passes.
const ROWS: usize = 64;

const H: usize = PCNN_HIDDEN;

/// The hidden layers of a PCNN kernel MLP: 3 → H → H, ReLU after each.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct KernelMlp {
    /// 3 → H.
    pub first: DenseLayer,
    /// H → H.
    pub second: DenseLayer,
}

impl KernelMlp {
    /// Glorot-uniform weights, zero biases (as the dense layers').
    pub fn glorot(rng: &mut impl rand::Rng) -> KernelMlp {
        KernelMlp {
            first: DenseLayer::glorot(3, H, rng),
            second: DenseLayer::glorot(H, H, rng),
        }
    }

    /// Its shape is PCNN's: 3 → H → H.
    pub fn has_shape(&self) -> bool {
        let shaped = |l: &DenseLayer, cin: usize| {
            l.cin == cin && l.cout == H && l.weight.len() == cin * H && l.bias.len() == H
        };
        shaped(&self.first, 3) && shaped(&self.second, H)
    }

    /// The basis these weights define (their transposes, laid out for the
    /// per-pair loops).
    pub fn basis(&self) -> MlpBasis {
        assert!(self.has_shape(), "a PCNN kernel MLP is 3 → {H} → {H}");
        let mut b = MlpBasis {
            w1t: [[0.0; H]; 3],
            b1: [0.0; H],
            w2t: [[0.0; H]; H],
            w2: [[0.0; H]; H],
            b2: [0.0; H],
        };
        for j in 0..H {
            for i in 0..3 {
                b.w1t[i][j] = self.first.weight[j * 3 + i];
            }
            for i in 0..H {
                b.w2t[i][j] = self.second.weight[j * H + i];
                b.w2[j][i] = self.second.weight[j * H + i];
            }
        }
        b.b1.copy_from_slice(&self.first.bias);
        b.b2.copy_from_slice(&self.second.bias);
        b
    }

    /// Backward through the basis: given dL/dc of every entry of `geom` (the
    /// coefficients `a φ_c(d) / ψ` that [`ConvGeometry::from_neighbors_in`]
    /// built from these weights for `inp → out`, radius `r`, settings `cfg`;
    /// laid out as `geom.entry_coef`), accumulates dL/dθ into `grad`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        geom: &ConvGeometry,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        r: f32,
        cfg: &ConvConfig,
        dcoef: &[f32],
        grad: &mut KernelMlp,
    ) {
        let basis = self.basis();
        let nb = &geom.neighbors;
        assert_eq!(
            dcoef.len(),
            PCNN_CELLS * nb.num_pairs(),
            "one gradient per entry"
        );
        let rows = RowsIn {
            geom,
            inp,
            out,
            r,
            cfg,
        };
        // Fixed blocks, summed in order: the same gradient on any thread count.
        let blocks: Vec<usize> = (0..out.len()).step_by(ROWS).collect();
        let parts: Vec<KernelMlp> = blocks
            .into_par_iter()
            .map(|r0| {
                let mut g = KernelMlp {
                    first: zeros(&self.first),
                    second: zeros(&self.second),
                };
                mlp_block_backward(&basis, &rows, r0..(r0 + ROWS).min(out.len()), dcoef, &mut g);
                g
            })
            .collect();
        for part in parts {
            for (to, from) in [
                (&mut grad.first, part.first),
                (&mut grad.second, part.second),
            ] {
                crate::layers::accumulate(&mut to.weight, &from.weight);
                crate::layers::accumulate(&mut to.bias, &from.bias);
            }
        }
    }
}

/// The pairs a [`KernelMlp::backward`] goes through: a geometry and what it
/// was built from.
struct RowsIn<'a> {
    geom: &'a ConvGeometry,
    inp: &'a [[f32; 3]],
    out: &'a [[f32; 3]],
    r: f32,
    cfg: &'a ConvConfig,
}

dispatch!(mlp_block_backward(basis: &MlpBasis, rows: &RowsIn<'_>, block: std::ops::Range<usize>, dcoef: &[f32], g: &mut KernelMlp) => mlp_block_backward_body);

/// The MLP gradient of output points `block`: dL/dφ of each pair from its
/// entries' dL/dc = dL/d(a φ / ψ), then back through the hidden layers.
#[inline(always)]
fn mlp_block_backward_body(
    basis: &MlpBasis,
    rows: &RowsIn<'_>,
    block: std::ops::Range<usize>,
    dcoef: &[f32],
    g: &mut KernelMlp,
) {
    let RowsIn {
        geom,
        inp,
        out,
        r,
        cfg,
    } = *rows;
    let nb = &geom.neighbors;
    let (inv_r, inv_r2) = (1.0 / r, 1.0 / (r * r));
    for q in block {
        let (s0, s1) = (nb.row_splits[q], nb.row_splits[q + 1]);
        let m = s1 - s0;
        let window_of = |d2: f32| if cfg.window { window(d2 * inv_r2) } else { 1.0 };
        let psi: f32 = nb.dist_sq[s0..s1].iter().map(|&d2| window_of(d2)).sum();
        let scale = if cfg.normalize && psi != 0.0 {
            1.0 / psi
        } else {
            1.0
        };
        let row = &dcoef[PCNN_CELLS * s0..PCNN_CELLS * s1];
        for (k, (&i, &d2)) in nb.indices[s0..s1]
            .iter()
            .zip(&nb.dist_sq[s0..s1])
            .enumerate()
        {
            let (p, o) = (inp[i as usize], out[q]);
            let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
            let a = window_of(d2) * scale;
            let mut dphi = [0.0f32; H];
            for (h, dp) in dphi.iter_mut().enumerate() {
                *dp = row[h * m + k] * a;
            }
            basis.pair_backward(d, inv_r, &dphi, g);
        }
    }
}

fn zeros(l: &DenseLayer) -> DenseLayer {
    DenseLayer {
        weight: vec![0.0; l.weight.len()],
        bias: vec![0.0; l.bias.len()],
        cin: l.cin,
        cout: l.cout,
    }
}

/// A [`KernelMlp`] as a filter basis: every pair taps all [`PCNN_CELLS`]
/// cells, cell h < H with the hidden unit σ_h(d / R), cell H with 1.
#[derive(Clone, Debug)]
pub struct MlpBasis {
    /// W₁ᵀ (3 × H).
    w1t: [[f32; H]; 3],
    b1: [f32; H],
    /// W₂ᵀ (H × H).
    w2t: [[f32; H]; H],
    /// W₂ (H × H, row j = output j), for the backward's W₂ᵀ dz₂.
    w2: [[f32; H]; H],
    b2: [f32; H],
}

impl MlpBasis {
    /// The two hidden layers' activations at z = d / R.
    #[inline(always)]
    fn hidden(&self, d: [f32; 3], inv_radius: f32) -> ([f32; H], [f32; H]) {
        let mut h1 = self.b1;
        for (i, row) in self.w1t.iter().enumerate() {
            let z = d[i] * inv_radius;
            for (h, w) in h1.iter_mut().zip(row) {
                *h += z * w;
            }
        }
        for h in &mut h1 {
            *h = h.max(0.0);
        }
        let mut h2 = self.b2;
        for (x, row) in h1.iter().zip(&self.w2t) {
            for (h, w) in h2.iter_mut().zip(row) {
                *h += x * w;
            }
        }
        for h in &mut h2 {
            *h = h.max(0.0);
        }
        (h1, h2)
    }

    /// Accumulates into `g` the gradient of one pair's basis values given
    /// dL/dφ_h (h < H; the constant has no parameter).
    #[inline(always)]
    fn pair_backward(&self, d: [f32; 3], inv_radius: f32, dphi: &[f32; H], g: &mut KernelMlp) {
        let (h1, h2) = self.hidden(d, inv_radius);
        // Through the second ReLU: dz₂ = dφ ⊙ [h₂ > 0].
        let mut dz2 = [0.0f32; H];
        for ((dz, &dp), &h) in dz2.iter_mut().zip(dphi).zip(&h2) {
            *dz = if h > 0.0 { dp } else { 0.0 };
        }
        // dW₂ (H × H, row j = output) += dz₂ ⊗ h₁; dh₁ = W₂ᵀ dz₂ (from W₂ᵀ's rows).
        let mut dh1 = [0.0f32; H];
        for (j, &dz) in dz2.iter().enumerate() {
            g.second.bias[j] += dz;
            for (w, &x) in g.second.weight[j * H..(j + 1) * H].iter_mut().zip(&h1) {
                *w += dz * x;
            }
        }
        for (row, &dz) in self.w2.iter().zip(&dz2) {
            for (d, w) in dh1.iter_mut().zip(row) {
                *d += dz * w;
            }
        }
        for (d, &h) in dh1.iter_mut().zip(&h1) {
            if h <= 0.0 {
                *d = 0.0;
            }
        }
        let z = [d[0] * inv_radius, d[1] * inv_radius, d[2] * inv_radius];
        for (j, &dz) in dh1.iter().enumerate() {
            g.first.bias[j] += dz;
            for (w, &x) in g.first.weight[j * 3..(j + 1) * 3].iter_mut().zip(&z) {
                *w += dz * x;
            }
        }
    }
}

impl FilterBasis for MlpBasis {
    const TAPS: usize = PCNN_CELLS;

    fn cells(&self) -> usize {
        PCNN_CELLS
    }

    #[inline(always)]
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]) {
        let (_, h2) = self.hidden(d, inv_radius);
        weights[..H].copy_from_slice(&h2);
        weights[H] = 1.0;
        for (h, c) in cells.iter_mut().enumerate() {
            *c = h as u16;
        }
    }
}

/// Adds into `dcoef` (laid out as `geom.entry_coef`) dL/dc of every entry of
/// a conv `y = conv(x)` on `geom` with `layer`'s kernel, given dL/dy
/// (n_out × cout): entry (q, cell c, input i) gets x_i · (K_c dy_q). For a
/// basis whose every pair taps every cell once (PCNN's; also KPConv's and
/// ConvSP's), so that output point q's entries are a (cells × m) matrix
/// — its m neighbours in order along each cell — which one GEMM per point
/// fills: (K dy_q) (cells × cin) · X_qᵀ (cin × m).
pub fn coefficient_gradients(
    geom: &ConvGeometry,
    x: &[f32],
    layer: &ConvLayer,
    dy: &[f32],
    dcoef: &mut [f32],
) {
    let (cin, cout, cells) = (layer.cin, layer.cout, geom.cells);
    assert_eq!(
        layer.kernel.len(),
        cells * cin * cout,
        "kernel of the geometry's cells"
    );
    assert_eq!(dy.len(), geom.n_out() * cout, "dy is n_out × cout");
    assert_eq!(x.len(), geom.n_in * cin, "x is n_in × cin");
    let nb = &geom.neighbors;
    assert_eq!(
        geom.entry_coef.len(),
        cells * nb.num_pairs(),
        "a basis that taps every cell of every pair"
    );
    nb.row_blocks_mut(dcoef, cells, ROWS)
        .into_par_iter()
        .for_each(|(r0, r1, block)| {
            // T (rows × cells·cin) = dy_rows (rows × cout) · Kᵀ, K = (cells·cin × cout).
            let mut t = vec![0.0f32; (r1 - r0) * cells * cin];
            sgemm(
                r1 - r0,
                cells * cin,
                cout,
                &dy[r0 * cout..r1 * cout],
                cout,
                1,
                &layer.kernel,
                1,
                cout,
                &mut t,
                cells * cin,
                1,
                false,
            );
            let mut xq = Vec::new();
            let at = cells * nb.row_splits[r0];
            for q in r0..r1 {
                let (s0, s1) = (nb.row_splits[q], nb.row_splits[q + 1]);
                let m = s1 - s0;
                if m == 0 {
                    continue;
                }
                debug_assert!((0..cells).all(|c| geom.cell_entries(q, c).len() == m));
                xq.clear();
                for &i in &nb.indices[s0..s1] {
                    xq.extend_from_slice(&x[i as usize * cin..][..cin]);
                }
                // D (cells × m) += T_q (cells × cin) · X_qᵀ, X_q (m × cin).
                let out = &mut block[cells * s0 - at..][..cells * m];
                sgemm(
                    cells,
                    m,
                    cin,
                    &t[(q - r0) * cells * cin..][..cells * cin],
                    cin,
                    1,
                    &xq,
                    1,
                    cin,
                    out,
                    m,
                    1,
                    true,
                );
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cconv::geometry::Radius;
    use rand::{Rng, SeedableRng};

    fn jittered(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let c = [i % 6, (i / 6) % 6, i / 36].map(|k| 0.05 * k as f32);
                c.map(|x| x + rng.random_range(-0.01..0.01))
            })
            .collect()
    }

    /// L(θ) = Σ_e G_e c_e(θ) over the entries of the geometry the MLP builds.
    fn loss(
        mlp: &KernelMlp,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        cfg: &ConvConfig,
        g: &[f32],
    ) -> f64 {
        let geom = ConvGeometry::build_in(&mlp.basis(), inp, out, Radius::Fixed(0.1125), cfg);
        geom.entry_coef
            .iter()
            .zip(g)
            .map(|(c, g)| *c as f64 * *g as f64)
            .sum()
    }

    #[test]
    fn the_kernel_mlps_gradient_matches_finite_differences() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut mlp = KernelMlp::glorot(&mut rng);
        // Biases away from 0, so that the ReLUs are not all at their kinks.
        for b in mlp.first.bias.iter_mut().chain(&mut mlp.second.bias) {
            *b = rng.random_range(-0.3..0.3);
        }
        let (inp, out) = (jittered(150, 1), jittered(40, 2));
        for cfg in [
            ConvConfig::default(),
            ConvConfig {
                window: false,
                normalize: true,
                ..ConvConfig::default()
            },
        ] {
            let geom =
                ConvGeometry::build_in(&mlp.basis(), &inp, &out, Radius::Fixed(0.1125), &cfg);
            assert!(geom.neighbors.num_pairs() > 300);
            let g: Vec<f32> = (0..geom.entry_coef.len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let mut grad = KernelMlp {
                first: zeros(&mlp.first),
                second: zeros(&mlp.second),
            };
            mlp.backward(&geom, &inp, &out, 0.1125, &cfg, &g, &mut grad);
            let analytic: Vec<f32> = [&grad.first, &grad.second]
                .into_iter()
                .flat_map(|l| l.weight.iter().chain(&l.bias).copied())
                .collect();
            let biggest = analytic.iter().fold(0f32, |m, x| m.max(x.abs())) as f64;
            let mut k = 0;
            let mut checked = 0;
            for layer in 0..2 {
                for bias in [false, true] {
                    let len = {
                        let l = if layer == 0 { &mlp.first } else { &mlp.second };
                        if bias { l.bias.len() } else { l.weight.len() }
                    };
                    for j in 0..len {
                        let at = |delta: f32| {
                            let mut m = mlp.clone();
                            let l = if layer == 0 {
                                &mut m.first
                            } else {
                                &mut m.second
                            };
                            let v = if bias { &mut l.bias } else { &mut l.weight };
                            v[j] += delta;
                            loss(&m, &inp, &out, &cfg, &g)
                        };
                        // L is piecewise smooth: a step that crosses some
                        // pair's ReLU kink is retried smaller.
                        let a = analytic[k] as f64;
                        let close = |fd: f64| (fd - a).abs() <= 0.02 * a.abs() + 2e-3 * biggest;
                        let fd = [1e-3f32, 1e-4, 1e-5]
                            .map(|eps| (at(eps) - at(-eps)) / (2.0 * eps as f64));
                        assert!(
                            fd.into_iter().any(close),
                            "layer {layer} {} {j}: finite differences {fd:?}, backward {a}",
                            if bias { "bias" } else { "weight" }
                        );
                        checked += 1;
                        k += 1;
                    }
                }
            }
            assert_eq!(checked, 3 * H + H + H * H + H);
        }
    }

    #[test]
    fn each_entrys_coefficient_gradient_is_its_input_times_the_kernel_times_dy() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mlp = KernelMlp::glorot(&mut rng);
        let (inp, out) = (jittered(120, 3), jittered(30, 4));
        let cfg = ConvConfig::default();
        let geom = ConvGeometry::build_in(&mlp.basis(), &inp, &out, Radius::Fixed(0.1125), &cfg);
        let (cin, cout) = (5, 7);
        let layer = ConvLayer::random(cin, cout, [1, 1, PCNN_CELLS], &mut rng);
        let x: Vec<f32> = (0..inp.len() * cin)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let dy: Vec<f32> = (0..out.len() * cout)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut dcoef = vec![0.5f32; geom.entry_coef.len()];
        coefficient_gradients(&geom, &x, &layer, &dy, &mut dcoef);
        for q in 0..out.len() {
            for c in 0..PCNN_CELLS {
                for e in geom.cell_entries(q, c) {
                    let i = geom.entry_input[e] as usize;
                    let mut want = 0.5f64;
                    for ci in 0..cin {
                        for co in 0..cout {
                            want += x[i * cin + ci] as f64
                                * layer.kernel[(c * cin + ci) * cout + co] as f64
                                * dy[q * cout + co] as f64;
                        }
                    }
                    assert!(
                        (dcoef[e] as f64 - want).abs() < 1e-5 * (1.0 + want.abs()),
                        "entry {e}"
                    );
                }
            }
        }
    }
}
