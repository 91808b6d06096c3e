//! The layers both networks are made of, each with its forward and backward side
//! by side (docs/cconv_spec.md §1.2): the continuous convolution layer
//! ([`ConvLayer`]), the dense layer ([`DenseLayer`]), ReLU, layer 0's
//! concatenation, and the explicit step and correction that wrap a network step.
//! Shapes in comments are (rows × channels), rows = particles unless said.

use crate::bf16::Precision;
use crate::cconv::KeptColumns;
use crate::cconv::geometry::ConvGeometry;
use crate::cconv::op::{ConvGrads, ConvWeights, conv_backward_with, conv_forward_with};
use crate::gemm::{PackedPanels, Panels, matmul_panels, sgemm};
use crate::pool::{F32, Pooled};
use crate::profile::{self, Stage};
use rayon::prelude::*;

/// The network's position output is `128 Δx` (docs/cconv_spec.md §1.2):
/// `x^{n+1} = x* + h3 / POSITION_SCALE`, and the loss is taken times this scale.
pub const POSITION_SCALE: f32 = 128.0;

/// Rows per parallel chunk of the dense layers.
const ROWS: usize = 256;

/// A continuous convolution layer's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvLayer {
    /// Kernel, cells·cin × cout (= [D][H][W][Cin][Cout] flattened).
    pub kernel: Vec<f32>,
    /// Bias (cout).
    pub bias: Vec<f32>,
    /// Kernel cells along each axis (D, H, W); the published model: 4 × 4 × 4.
    pub size: [usize; 3],
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
}

impl ConvLayer {
    /// A kernel uniform in [-0.05, 0.05] and a zero bias (docs/cconv.md,
    /// "Initialisation").
    pub fn random(
        cin: usize,
        cout: usize,
        size: [usize; 3],
        rng: &mut impl rand::Rng,
    ) -> ConvLayer {
        let cells: usize = size.iter().product();
        ConvLayer {
            kernel: (0..cells * cin * cout)
                .map(|_| rng.random_range(-0.05..0.05))
                .collect(),
            bias: vec![0.0; cout],
            size,
            cin,
            cout,
        }
    }

    /// The kernel's tensor shape `[D, H, W, Cin, Cout]`.
    pub fn kernel_shape(&self) -> Vec<usize> {
        vec![
            self.size[0],
            self.size[1],
            self.size[2],
            self.cin,
            self.cout,
        ]
    }

    /// The parameters as the convolution passes read them.
    pub fn weights(&self) -> ConvWeights<'_> {
        ConvWeights::new(&self.kernel, &self.bias, self.cin, self.cout)
    }

    /// Forward: `y (n_out × cout) = conv(x (n_in × cin))` on `geom`.
    pub fn forward(&self, geom: &ConvGeometry, x: &[f32], precision: Precision) -> Vec<f32> {
        self.forward_with(geom, x, precision, None)
    }

    /// [`ConvLayer::forward`], its columns kept in `keep` when given, for
    /// [`ConvLayer::backward`] (layer 0's particle convs: gathering their few
    /// channels again cost as much as their products).
    pub fn forward_with(
        &self,
        geom: &ConvGeometry,
        x: &[f32],
        precision: Precision,
        keep: Option<&mut KeptColumns>,
    ) -> Vec<f32> {
        profile::timed(Stage::ForwardConvs, || {
            // conv_forward writes every row (bias first): no zeroing.
            let mut y = F32.take(geom.n_out() * self.cout, false);
            conv_forward_with(geom, x, self.weights(), &mut y, precision, keep);
            y
        })
    }

    /// Backward of [`ConvLayer::forward`] for upstream `dy` (n_out × cout), its
    /// GEMMs in `precision`: accumulates dkernel, dbias into `grad` and returns
    /// dx (n_in × cin), empty unless `want_feats`; with the columns its forward
    /// kept ([`ConvLayer::forward_with`]) where there are any. Positions
    /// get no gradient (docs/cconv_spec.md §2.7).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        geom: &ConvGeometry,
        x: &[f32],
        dy: &[f32],
        grad: &mut ConvLayer,
        want_feats: bool,
        precision: Precision,
        kept: Option<&KeptColumns>,
    ) -> Vec<f32> {
        profile::timed(Stage::BackwardConvs, || {
            let g = conv_backward_with(
                geom,
                x,
                self.weights(),
                dy,
                want_feats,
                precision,
                kept,
                None,
            );
            Self::add_parameter_gradients(g, grad)
        })
    }

    /// [`ConvLayer::backward`] with dx added into `dx` (n_in × cin), which it
    /// returns.
    pub fn backward_adding(
        &self,
        geom: &ConvGeometry,
        x: &[f32],
        dy: &[f32],
        grad: &mut ConvLayer,
        precision: Precision,
        dx: Vec<f32>,
    ) -> Vec<f32> {
        profile::timed(Stage::BackwardConvs, || {
            let g =
                conv_backward_with(geom, x, self.weights(), dy, true, precision, None, Some(dx));
            Self::add_parameter_gradients(g, grad)
        })
    }

    /// Adds a backward's dkernel and dbias into `grad`; returns its dx.
    fn add_parameter_gradients(g: ConvGrads, grad: &mut ConvLayer) -> Vec<f32> {
        accumulate(&mut grad.kernel, &g.kernel);
        accumulate(&mut grad.bias, &g.bias);
        F32.give_back([g.kernel]);
        g.feats
    }
}

/// A dense layer's parameters, `y = x Wᵀ + b`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DenseLayer {
    /// Weight, cout × cin (PyTorch's Linear layout).
    pub weight: Vec<f32>,
    /// Bias (cout).
    pub bias: Vec<f32>,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
}

impl DenseLayer {
    /// Glorot-uniform weights and a zero bias (docs/cconv_spec.md §1.4).
    pub fn glorot(cin: usize, cout: usize, rng: &mut impl rand::Rng) -> DenseLayer {
        let a = (6.0 / (cin + cout) as f32).sqrt();
        DenseLayer {
            weight: (0..cin * cout).map(|_| rng.random_range(-a..a)).collect(),
            bias: vec![0.0; cout],
            cin,
            cout,
        }
    }

    /// Forward: `out (n × cout) = x (n × cin) Wᵀ + b`.
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        profile::timed(Stage::ForwardDense, || {
            let n = x.len() / self.cin;
            assert_eq!(out.len(), n * self.cout, "dense output must be n × cout");
            // Wᵀ in panels where the microkernel runs (the `gemm` crate packs
            // it again for every chunk of rows).
            let wt = PackedPanels::new(&self.weight, self.cin, self.cout, true);
            out.par_chunks_mut(ROWS * self.cout)
                .zip(x.par_chunks(ROWS * self.cin))
                .for_each(|(o, xi)| {
                    let rows = xi.len() / self.cin;
                    for r in o.chunks_exact_mut(self.cout) {
                        r.copy_from_slice(&self.bias);
                    }
                    match &wt {
                        Some(wt) => {
                            matmul_panels(rows, xi, self.cin, 1, wt.view(), o, self.cout, true)
                        }
                        None => sgemm(
                            rows,
                            self.cout,
                            self.cin,
                            xi,
                            self.cin,
                            1,
                            &self.weight,
                            1,
                            self.cin,
                            o,
                            self.cout,
                            1,
                            true,
                        ),
                    }
                });
        })
    }

    /// Backward of [`DenseLayer::forward`] for upstream `dy` (n × cout):
    /// accumulates dW, db into `grad` and returns dx (n × cin), a buffer of
    /// the pool (give it back).
    pub fn backward(&self, x: &[f32], dy: &[f32], grad: &mut DenseLayer) -> Vec<f32> {
        profile::timed(Stage::BackwardDense, || {
            let n = x.len() / self.cin;
            // dW (cout × cin) += dyᵀ · x
            sgemm(
                self.cout,
                self.cin,
                n,
                dy,
                1,
                self.cout,
                x,
                self.cin,
                1,
                &mut grad.weight,
                self.cin,
                1,
                true,
            );
            for row in dy.chunks_exact(self.cout) {
                for (b, g) in grad.bias.iter_mut().zip(row) {
                    *b += g;
                }
            }
            // dx (n × cin) = dy · W
            // (Every element is written: the products do not read dx.)
            let mut dx = F32.take(n * self.cin, false);
            let w = Panels::in_place(&self.weight, self.cout, self.cin, self.cin);
            dx.par_chunks_mut(ROWS * self.cin)
                .zip(dy.par_chunks(ROWS * self.cout))
                .for_each(|(o, d)| {
                    let rows = d.len() / self.cout;
                    match w {
                        Some(w) => matmul_panels(rows, d, self.cout, 1, w, o, self.cin, false),
                        None => sgemm(
                            rows,
                            self.cin,
                            self.cout,
                            d,
                            self.cout,
                            1,
                            &self.weight,
                            self.cin,
                            1,
                            o,
                            self.cin,
                            1,
                            false,
                        ),
                    }
                });
            dx
        })
    }
}

/// A parameter layer of either kind, for listing a network's tensors.
pub enum Layer<'a> {
    /// A continuous convolution (tensors `.kernel`, `.bias`).
    Conv(&'a mut ConvLayer),
    /// A dense layer (tensors `.weight`, `.bias`).
    Dense(&'a mut DenseLayer),
}

impl<'a> Layer<'a> {
    /// The layer's tensors as (suffix, shape, values), in file order.
    pub fn into_tensors(self) -> [(&'static str, Vec<usize>, &'a mut Vec<f32>); 2] {
        match self {
            Layer::Conv(l) => {
                let shape = l.kernel_shape();
                let cout = l.cout;
                [
                    ("kernel", shape, &mut l.kernel),
                    ("bias", vec![cout], &mut l.bias),
                ]
            }
            Layer::Dense(l) => {
                let (cin, cout) = (l.cin, l.cout);
                [
                    ("weight", vec![cout, cin], &mut l.weight),
                    ("bias", vec![cout], &mut l.bias),
                ]
            }
        }
    }
}

/// Layer 0's output `[obstacle | fluid | dense]` (n × 96) from three n × 32 blocks.
pub(crate) fn concat_layer0(c_obs: &[f32], c_fl: &[f32], d_fl: &[f32]) -> Pooled<f32> {
    // Every row is written whole: a pooled buffer needs no zeroing.
    let mut h0 = F32.matrix(c_obs.len() / 32, 96, false);
    h0.par_chunks_mut(96)
        .zip(c_obs.par_chunks(32))
        .zip(c_fl.par_chunks(32))
        .zip(d_fl.par_chunks(32))
        .with_min_len(256)
        .for_each(|(((row, a), b), c)| {
            row[..32].copy_from_slice(a);
            row[32..64].copy_from_slice(b);
            row[64..].copy_from_slice(c);
        });
    h0
}

/// Backward of [`concat_layer0`]: dL/dh0 (n × 96) split into its three n × 32
/// blocks [obstacle, fluid conv, dense].
pub(crate) fn split_layer0(dh0: &[f32]) -> [Pooled<f32>; 3] {
    [0, 32, 64].map(|lo| {
        let mut part = F32.matrix(dh0.len() / 96, 32, false);
        part.par_chunks_mut(32)
            .zip(dh0.par_chunks(96))
            .with_min_len(256)
            .for_each(|(p, r)| p.copy_from_slice(&r[lo..lo + 32]));
        part
    })
}

/// `a += b`, elementwise.
pub(crate) fn accumulate(a: &mut [f32], b: &[f32]) {
    a.par_iter_mut()
        .zip(b)
        .with_min_len(16384)
        .for_each(|(x, y)| *x += y);
}

/// `a += b`, then `b` goes back to the buffer pool: for the input gradients a
/// conv backward hands out, one buffer of several megabytes a call.
pub(crate) fn accumulate_pooled(a: &mut [f32], b: Vec<f32>) {
    accumulate(a, &b);
    F32.give_back([b]);
}

/// `max(x, 0)`, elementwise, in a buffer of the pool: a fresh activation of a
/// few megabytes a layer cost more in page faults than the maximum itself.
pub(crate) fn relu(x: &[f32]) -> Pooled<f32> {
    let mut out = F32.buffer(x.len(), false);
    out.par_iter_mut()
        .zip(x)
        .with_min_len(16384)
        .for_each(|(o, v)| *o = v.max(0.0));
    out
}

/// Backward of [`relu`]: zeroes the gradient `d` where the pre-activation `h` ≤ 0.
pub(crate) fn relu_backward(d: &mut [f32], h: &[f32]) {
    d.par_iter_mut()
        .zip(h)
        .with_min_len(16384)
        // A select, not a branch: the sign of h is a coin toss the branch
        // predictor lost half the time.
        .for_each(|(g, h)| *g = if *h <= 0.0 { 0.0 } else { *g })
}

/// The explicit gravity step (docs/cconv_spec.md §1.2): `v* = v + dt g`,
/// `x* = x + dt (v + v*)/2`.
pub fn explicit_step(
    pos: &[[f32; 3]],
    vel: &[[f32; 3]],
    dt: f32,
    g: [f32; 3],
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let vs: Vec<[f32; 3]> = vel
        .iter()
        .map(|v| [v[0] + dt * g[0], v[1] + dt * g[1], v[2] + dt * g[2]])
        .collect();
    let xs = pos
        .iter()
        .zip(vel.iter().zip(&vs))
        .map(|(x, (v, w))| {
            [
                x[0] + dt * (v[0] + w[0]) / 2.0,
                x[1] + dt * (v[1] + w[1]) / 2.0,
                x[2] + dt * (v[2] + w[2]) / 2.0,
            ]
        })
        .collect();
    (xs, vs)
}

/// The network's position correction `Δx = h3 / 128` (n × 3).
pub(crate) fn position_correction(h3: &[f32]) -> Vec<[f32; 3]> {
    h3.chunks_exact(3)
        .map(|c| std::array::from_fn(|k| c[k] / POSITION_SCALE))
        .collect()
}

/// The end of a step (docs/cconv_spec.md §1.2): `x^{n+1} = x* + Δx`,
/// `v^{n+1} = (x^{n+1} - x^n)/dt`.
pub(crate) fn corrected_step(
    pos: &[[f32; 3]],
    pos_pred: &[[f32; 3]],
    h3: &[f32],
    dt: f32,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let new_pos: Vec<[f32; 3]> = pos_pred
        .iter()
        .zip(h3.chunks_exact(3))
        .map(|(p, d)| std::array::from_fn(|k| p[k] + d[k] / POSITION_SCALE))
        .collect();
    let new_vel = new_pos
        .iter()
        .zip(pos)
        .map(|(x1, x0)| std::array::from_fn(|k| (x1[k] - x0[k]) / dt))
        .collect();
    (new_pos, new_vel)
}

/// Backward of the correction: `dL/dh3 = dL/dx^{n+1} / 128` (n × 3, flat).
pub(crate) fn correction_backward(g_out: &[[f32; 3]]) -> Vec<f32> {
    g_out
        .iter()
        .flat_map(|g| g.map(|c| c / POSITION_SCALE))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cconv::op::tests::data;

    /// The dense layer's three products against the plain sums, at shapes of
    /// both kinds: whole 16-column panels (the microkernel, where it runs) and
    /// not (the `gemm` crate), over more rows than one chunk.
    #[test]
    fn dense_forward_and_backward_match_the_plain_sums() {
        let n = ROWS + 37;
        for (cin, cout) in [(64, 32), (96, 64), (4, 32), (64, 3)] {
            let layer = DenseLayer {
                weight: data(cout * cin, 1),
                bias: data(cout, 2),
                cin,
                cout,
            };
            let (x, dy) = (data(n * cin, 3), data(n * cout, 4));
            let mut y = vec![f32::NAN; n * cout];
            layer.forward(&x, &mut y);
            let mut grad = DenseLayer {
                weight: vec![0.5; cout * cin],
                bias: vec![0.0; cout],
                cin,
                cout,
            };
            let dx = layer.backward(&x, &dy, &mut grad);
            for i in 0..n {
                for o in 0..cout {
                    let want: f32 = layer.bias[o]
                        + (0..cin)
                            .map(|c| x[i * cin + c] * layer.weight[o * cin + c])
                            .sum::<f32>();
                    approx::assert_abs_diff_eq!(y[i * cout + o], want, epsilon = 1e-4);
                }
                for c in 0..cin {
                    let want: f32 = (0..cout)
                        .map(|o| dy[i * cout + o] * layer.weight[o * cin + c])
                        .sum();
                    approx::assert_abs_diff_eq!(dx[i * cin + c], want, epsilon = 1e-4);
                }
            }
            for o in 0..cout {
                for c in 0..cin {
                    let want: f32 = 0.5
                        + (0..n)
                            .map(|i| dy[i * cout + o] * x[i * cin + c])
                            .sum::<f32>();
                    approx::assert_abs_diff_eq!(grad.weight[o * cin + c], want, epsilon = 1e-2);
                }
            }
        }
    }
}
