//! Micelle-CConv (Liu et al., AAAI 2023, §3.2; docs/method.md §3): a continuous
//! convolution evaluated once per micelle, at its gravity centre g_h, over exactly
//! its members (no neighbour search), with radius R_h = the half-diagonal of its
//! cell; the micelle features are brought back to the particles by inverse-distance
//! weights over the k = 3 nearest gravity centres, and a dense stream is added:
//!
//! ```text
//! F_h   = b + Σ_{i∈h} Σ_j c_{hij} f_i K[cell]          (the CConv sum, docs/cconv_spec.md §2.1)
//! f'_i  = Σ_{h∈kNN(x_i)} w_ih F_h,   w_ih ∝ 1 / (|x_i - g_h| + 1e-6)
//! out_i = f'_i + f_i Wᵀ + b_d
//! ```
//!
//! It reuses the CConv geometry and tiled kernels ([`crate::cconv`]).

use crate::bf16::Precision;
use crate::cconv::geometry::{ConvConfig, ConvGeometry, Radius};
use crate::cconv::op::conv_forward;
use crate::layers::{ConvLayer, DenseLayer};
use crate::pool::{F32, Pooled};
use crate::profile::{self, Stage};
use micelle_core::gridding::Micelles;
use micelle_core::neighbors::{NO_POINT, NeighborList, k_nearest};
use rayon::prelude::*;

/// Gravity centres interpolated per particle (docs/method.md §3, **(choice)** k = 3).
pub const K_NEAREST: usize = 3;

/// Geometry of one M-CConv configuration: the per-micelle convolution and the
/// interpolation weights back to the particles.
#[derive(Clone, Debug, Default)]
pub struct MCConvGeometry {
    /// Convolution geometry, one output row per micelle.
    pub conv: ConvGeometry,
    /// For each particle its `K_NEAREST` nearest gravity centres and weights
    /// (sum 1), flat: particle i at `i·K..(i+1)·K`; with fewer centres than K the
    /// spare slots are centre 0 at weight 0.
    pub interp: Vec<(u32, f32)>,
}

impl MCConvGeometry {
    /// Builds the geometry for particles at `pos` grouped into `micelles`.
    pub fn build(pos: &[[f32; 3]], micelles: &Micelles, cfg: &ConvConfig) -> MCConvGeometry {
        let mut list = NeighborList::default();
        list.row_splits.push(0);
        let centres = &micelles.gravity_center;
        for h in 0..micelles.len() {
            let g = centres[h];
            for &i in micelles.get(h).members {
                let p = pos[i as usize];
                let d = [p[0] - g[0], p[1] - g[1], p[2] - g[2]];
                list.indices.push(i);
                list.dist_sq.push((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2]);
            }
            list.row_splits.push(list.indices.len());
        }
        // R_h = half-diagonal of the cell (√3 · half size), so every member is
        // inside the filter ball.
        let radii: Vec<f32> = micelles
            .cell_half
            .iter()
            .map(|&h| (3f32.sqrt() * h).max(1e-6))
            .collect();
        let conv = ConvGeometry::from_neighbors(pos, centres, list, Radius::PerPoint(&radii), cfg);
        let mut interp = k_nearest(centres, pos, K_NEAREST, interpolation_cell(micelles));
        for nb in interp.chunks_exact_mut(K_NEAREST) {
            let w: [f32; K_NEAREST] = std::array::from_fn(|k| match nb[k] {
                (h, _) if h == NO_POINT.0 => 0.0,
                (_, d) => 1.0 / (d + 1e-6),
            });
            let s: f32 = w.iter().sum();
            for (slot, wk) in nb.iter_mut().zip(w) {
                *slot = if slot.0 == NO_POINT.0 {
                    (0, 0.0)
                } else {
                    (slot.0, wk / s)
                };
            }
        }
        MCConvGeometry { conv, interp }
    }

    /// Number of particles.
    pub fn n_particles(&self) -> usize {
        self.interp.len() / K_NEAREST
    }
}

/// Grid cell for the k-nearest-centre search: the geometric mean of the micelles'
/// cell sides, about the spacing of their gravity centres, so that a query's first
/// ring of cells holds a few centres whatever the predicted scales (a fixed 0.1 m
/// cell was 20 % slower on the bench scene's 1,588 micelles of side ~0.08 m). The
/// result does not depend on the cell: ties are broken by index.
fn interpolation_cell(micelles: &Micelles) -> f32 {
    let n = micelles.cell_half.len().max(1) as f64;
    let log_mean = micelles
        .cell_half
        .iter()
        .map(|&h| (2.0 * h.max(1e-4) as f64).ln())
        .sum::<f64>()
        / n;
    (log_mean.exp() as f32).clamp(0.02, 1.0)
}

/// One M-CConv layer: the micelle convolution and the dense stream.
#[derive(Clone, Debug, PartialEq)]
pub struct MCConv {
    /// Convolution kernel and bias (cells·cin × cout).
    pub conv: ConvLayer,
    /// Dense stream.
    pub dense: DenseLayer,
}

/// The micelle part of an M-CConv without the dense stream: F (micelles × cout),
/// the conv at the gravity centres, interpolated to the particles as f' (n × cout).
pub fn micelle_features(
    conv: &ConvLayer,
    g: &MCConvGeometry,
    f: &[f32],
    precision: Precision,
) -> Vec<f32> {
    let mut out = F32.take(g.n_particles() * conv.cout, true);
    add_micelle_features(conv, g, f, precision, &mut out);
    out
}

/// `out += f'`, the [`micelle_features`] of `f`.
fn add_micelle_features(
    conv: &ConvLayer,
    g: &MCConvGeometry,
    f: &[f32],
    precision: Precision,
    out: &mut [f32],
) {
    profile::timed(Stage::ForwardConvs, || {
        let cout = conv.cout;
        // conv_forward writes every row (bias first): no zeroing.
        let mut big = F32.matrix(g.conv.n_out(), cout, false);
        conv_forward(&g.conv, f, conv.weights(), &mut big, precision);
        out.par_chunks_mut(cout)
            .zip(g.interp.par_chunks(K_NEAREST))
            .with_min_len(256)
            .for_each(|(o, nb)| {
                for &(h, w) in nb {
                    for (x, y) in o.iter_mut().zip(&big[h as usize * cout..][..cout]) {
                        *x += w * y;
                    }
                }
            });
    })
}

impl MCConv {
    /// Forward: `out (n × cout)` for particle features `f (n × cin)`.
    pub fn forward(&self, g: &MCConvGeometry, f: &[f32], precision: Precision) -> Vec<f32> {
        // The dense layer writes every row (bias first): no zeroing.
        let mut out = F32.take(g.n_particles() * self.conv.cout, false);
        self.dense.forward(f, &mut out);
        add_micelle_features(&self.conv, g, f, precision, &mut out);
        out
    }

    /// Backward for upstream `dout (n × cout)`, the conv's GEMMs in
    /// `precision`: accumulates the parameter gradients into `grad` and returns
    /// dL/df (n × cin).
    pub fn backward(
        &self,
        g: &MCConvGeometry,
        f: &[f32],
        dout: &[f32],
        grad: &mut MCConv,
        precision: Precision,
    ) -> Vec<f32> {
        let feats = self.dense.backward(f, dout, &mut grad.dense);
        // The micelle part's input gradient is scattered into the dense stream's.
        profile::timed(Stage::BackwardConvs, || {
            let dbig = micelle_gradients(g, dout, self.conv.cout);
            self.conv
                .backward_adding(&g.conv, f, &dbig, &mut grad.conv, precision, feats)
        })
    }
}

/// Backward of [`micelle_features`] for upstream `dout (n × cout)`: the
/// interpolation transposed (`dF_h = Σ_i w_ih dout_i`), then the conv backward.
/// Accumulates dkernel, dbias into `grad`; returns dL/df (n × cin), empty
/// unless `want_feats`.
pub fn micelle_features_backward(
    conv: &ConvLayer,
    g: &MCConvGeometry,
    f: &[f32],
    dout: &[f32],
    grad: &mut ConvLayer,
    want_feats: bool,
    precision: Precision,
) -> Vec<f32> {
    profile::timed(Stage::BackwardConvs, || {
        let dbig = micelle_gradients(g, dout, conv.cout);
        conv.backward(&g.conv, f, &dbig, grad, want_feats, precision, None)
    })
}

/// The interpolation transposed: `dF_h = Σ_i w_ih dout_i` (micelles × cout).
fn micelle_gradients(g: &MCConvGeometry, dout: &[f32], cout: usize) -> Pooled<f32> {
    let mut dbig = F32.matrix(g.conv.n_out(), cout, true);
    for (i, nb) in g.interp.chunks_exact(K_NEAREST).enumerate() {
        let d = &dout[i * cout..(i + 1) * cout];
        for &(h, w) in nb {
            for (x, y) in dbig[h as usize * cout..(h as usize + 1) * cout]
                .iter_mut()
                .zip(d)
            {
                *x += w * y;
            }
        }
    }
    dbig
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cconv::op::tests::data;
    use micelle_core::gridding::{GriddingParams, Root, grid_by_velocity_entropy};

    fn setup() -> (Vec<[f32; 3]>, MCConvGeometry, MCConv) {
        let pos: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                let t = i as f32 * 0.6180339;
                [
                    0.4 * (t * 1.1).sin(),
                    0.3 * (t * 0.7).cos() + 0.3,
                    0.4 * (t * 1.9).sin(),
                ]
            })
            .collect();
        let vel: Vec<[f32; 3]> = pos
            .iter()
            .map(|p| [3.0 * p[1], -2.0 * p[0], p[2]])
            .collect();
        let micelles = grid_by_velocity_entropy(
            &pos,
            &vel,
            &GriddingParams {
                max_pts: 40,
                ..GriddingParams::default()
            },
            Root::Fluid,
        );
        assert!(micelles.len() > 5);
        let g = MCConvGeometry::build(&pos, &micelles, &ConvConfig::default());
        let (cin, cout) = (5, 4);
        let layer = MCConv {
            conv: ConvLayer {
                kernel: data(64 * cin * cout, 1).iter().map(|v| 0.1 * v).collect(),
                bias: data(cout, 2),
                size: [4, 4, 4],
                cin,
                cout,
            },
            dense: DenseLayer {
                weight: data(cin * cout, 3),
                bias: data(cout, 4),
                cin,
                cout,
            },
        };
        (pos, g, layer)
    }

    #[test]
    fn every_member_is_inside_its_filter_and_weights_sum_to_one() {
        let (_, g, _) = setup();
        for q in 0..g.conv.n_out() {
            assert!(g.conv.neighbors.count(q) > 0);
        }
        for nb in g.interp.chunks_exact(K_NEAREST) {
            approx::assert_relative_eq!(
                nb.iter().map(|x| x.1).sum::<f32>(),
                1.0,
                max_relative = 1e-5
            );
        }
    }

    #[test]
    fn interpolation_uses_the_nearest_centres_whatever_the_cell() {
        let (pos, _, _) = setup();
        // At rest the octree splits on count only: larger micelles than setup()'s.
        let vel = vec![[0.0; 3]; pos.len()];
        let micelles =
            grid_by_velocity_entropy(&pos, &vel, &GriddingParams::default(), Root::Fluid);
        let cell = interpolation_cell(&micelles);
        assert!(cell > 0.02 && cell < 1.0, "{cell}");
        let centres = &micelles.gravity_center;
        let g = MCConvGeometry::build(&pos, &micelles, &ConvConfig::default());
        for (p, nb) in pos.iter().zip(g.interp.chunks_exact(K_NEAREST)) {
            let d = |h: usize| {
                let c = centres[h];
                (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f32>()
            };
            let mut all: Vec<usize> = (0..centres.len()).collect();
            all.sort_by(|&a, &b| d(a).total_cmp(&d(b)).then(a.cmp(&b)));
            let got: Vec<usize> = nb.iter().map(|x| x.0 as usize).collect();
            assert_eq!(got, all[..K_NEAREST]);
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let (pos, g, layer) = setup();
        let (cin, cout) = (layer.conv.cin, layer.conv.cout);
        let f = data(pos.len() * cin, 9);
        let up = data(pos.len() * cout, 10);
        let loss = |l: &MCConv, f: &[f32]| -> f64 {
            l.forward(&g, f, Precision::F32)
                .iter()
                .zip(&up)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum()
        };
        let mut grads = layer.clone();
        for p in [
            &mut grads.conv.kernel,
            &mut grads.conv.bias,
            &mut grads.dense.weight,
            &mut grads.dense.bias,
        ] {
            p.fill(0.0);
        }
        let feats = layer.backward(&g, &f, &up, &mut grads, Precision::F32);
        let e = 1e-2f32;
        for idx in [0usize, 7, 333, 1000, 1999] {
            let (mut fp, mut fm) = (f.clone(), f.clone());
            fp[idx] += e;
            fm[idx] -= e;
            let fd = (loss(&layer, &fp) - loss(&layer, &fm)) / (2.0 * e as f64);
            approx::assert_relative_eq!(feats[idx] as f64, fd, max_relative = 2e-3, epsilon = 2e-3);
        }
        for idx in [0usize, 19, 640, 1279] {
            let (mut lp, mut lm) = (layer.clone(), layer.clone());
            lp.conv.kernel[idx] += e;
            lm.conv.kernel[idx] -= e;
            let fd = (loss(&lp, &f) - loss(&lm, &f)) / (2.0 * e as f64);
            approx::assert_relative_eq!(
                grads.conv.kernel[idx] as f64,
                fd,
                max_relative = 2e-3,
                epsilon = 2e-3
            );
        }
        for idx in [0usize, 5, 19] {
            let (mut lp, mut lm) = (layer.clone(), layer.clone());
            lp.dense.weight[idx] += e;
            lm.dense.weight[idx] -= e;
            let fd = (loss(&lp, &f) - loss(&lm, &f)) / (2.0 * e as f64);
            approx::assert_relative_eq!(
                grads.dense.weight[idx] as f64,
                fd,
                max_relative = 2e-3,
                epsilon = 2e-3
            );
        }
        for idx in 0..cout {
            let (mut lp, mut lm) = (layer.clone(), layer.clone());
            lp.conv.bias[idx] += e;
            lm.conv.bias[idx] -= e;
            let fd = (loss(&lp, &f) - loss(&lm, &f)) / (2.0 * e as f64);
            approx::assert_relative_eq!(
                grads.conv.bias[idx] as f64,
                fd,
                max_relative = 2e-3,
                epsilon = 2e-3
            );
        }
    }
}
