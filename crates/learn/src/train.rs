//! Training of the CConv network (CCONV_SPEC §3): the 2-step unrolled loss with
//! gradients through the first step's output, the backward pass of a network
//! step written out layer by layer, and Adam.
//!
//! Forward (per step, §1.3) and the lines the backward pass inverts:
//!
//! ```text
//! h0 = [conv_obs(n_B) | conv0(f) | dense0(f)],  f = [1, v*]
//! h1 = conv1(relu h0) + dense1(relu h0)
//! h2 = conv2(relu h1) + dense2(relu h1) + h1
//! h3 = conv3(relu h2) + dense3(relu h2)
//! x_out = x* + h3 / 128
//! ```
//!
//! Positions inside the convolutions get no gradient (Open3D's op, §2.7); the
//! explicit paths do: step 2 starts from x1 with v1 = (x1 - x0)/dt, so
//! x*2 = 2 x1 - x0 + dt² g / 2 and v*2 = (x1 - x0)/dt + dt g.

use crate::cconv::geometry::ConvGeometry;
use crate::cconv::op::conv_backward;
use crate::gemm::sgemm;
use crate::net::{
    CConvNet, ConvLayer, DenseLayer, StepOutput, accumulate, relu, relu_backward, split_layer0,
};
use micelle_core::neighbors::PointGrid;
use rayon::prelude::*;

impl ConvLayer {
    /// The same shape with every parameter 0.
    pub fn zeros_like(&self) -> ConvLayer {
        ConvLayer {
            kernel: vec![0.0; self.kernel.len()],
            bias: vec![0.0; self.bias.len()],
            cin: self.cin,
            cout: self.cout,
        }
    }

    /// Backward of the conv `y = conv(x)` on `geom` for upstream `dy` (n_out ×
    /// cout): accumulates dkernel, dbias into `grad` and returns dx (n_in × cin),
    /// empty unless `want_feats`.
    pub fn backward(
        &self,
        geom: &ConvGeometry,
        x: &[f32],
        dy: &[f32],
        grad: &mut ConvLayer,
        want_feats: bool,
    ) -> Vec<f32> {
        let g = conv_backward(geom, x, self.cin, &self.kernel, self.cout, dy, want_feats);
        accumulate(&mut grad.kernel, &g.kernel);
        accumulate(&mut grad.bias, &g.bias);
        g.feats
    }
}

impl DenseLayer {
    /// The same shape with every parameter 0.
    pub fn zeros_like(&self) -> DenseLayer {
        DenseLayer {
            weight: vec![0.0; self.weight.len()],
            bias: vec![0.0; self.bias.len()],
            cin: self.cin,
            cout: self.cout,
        }
    }

    /// Backward of `y = x Wᵀ + b` for upstream `dy` (n × cout): accumulates dW, db
    /// into `grad` and returns dx (n × cin).
    pub fn backward(&self, x: &[f32], dy: &[f32], grad: &mut DenseLayer) -> Vec<f32> {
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
        let mut dx = vec![0f32; n * self.cin];
        const ROWS: usize = 256;
        dx.par_chunks_mut(ROWS * self.cin)
            .zip(dy.par_chunks(ROWS * self.cout))
            .for_each(|(o, d)| {
                sgemm(
                    d.len() / self.cout,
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
                );
            });
        dx
    }
}

impl CConvNet {
    /// A network of the same shape with every parameter 0 (a gradient buffer).
    pub fn zeros_like(&self) -> CConvNet {
        CConvNet {
            conv0_fluid: self.conv0_fluid.zeros_like(),
            conv0_obstacle: self.conv0_obstacle.zeros_like(),
            dense0_fluid: self.dense0_fluid.zeros_like(),
            convs: [
                self.convs[0].zeros_like(),
                self.convs[1].zeros_like(),
                self.convs[2].zeros_like(),
            ],
            denses: [
                self.denses[0].zeros_like(),
                self.denses[1].zeros_like(),
                self.denses[2].zeros_like(),
            ],
            ..self.clone()
        }
    }

    /// Every parameter tensor with its PyTorch name, in a fixed order.
    pub fn named_params(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        fn conv<'a>(name: &str, l: &'a ConvLayer, out: &mut Vec<(String, Vec<usize>, &'a [f32])>) {
            out.push((
                format!("{name}.kernel"),
                vec![4, 4, 4, l.cin, l.cout],
                &l.kernel[..],
            ));
            out.push((format!("{name}.bias"), vec![l.cout], &l.bias[..]));
        }
        let mut out: Vec<(String, Vec<usize>, &[f32])> = Vec::new();
        conv("conv0_fluid", &self.conv0_fluid, &mut out);
        conv("conv0_obstacle", &self.conv0_obstacle, &mut out);
        out.push((
            "dense0_fluid.weight".into(),
            vec![32, 4],
            &self.dense0_fluid.weight[..],
        ));
        out.push((
            "dense0_fluid.bias".into(),
            vec![32],
            &self.dense0_fluid.bias[..],
        ));
        for k in 0..3 {
            conv(&format!("conv{}", k + 1), &self.convs[k], &mut out);
            let d = &self.denses[k];
            out.push((
                format!("dense{}.weight", k + 1),
                vec![d.cout, d.cin],
                &d.weight[..],
            ));
            out.push((format!("dense{}.bias", k + 1), vec![d.cout], &d.bias[..]));
        }
        out
    }

    /// Mutable views of every parameter tensor, in [`CConvNet::named_params`] order.
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = vec![
            &mut self.conv0_fluid.kernel,
            &mut self.conv0_fluid.bias,
            &mut self.conv0_obstacle.kernel,
            &mut self.conv0_obstacle.bias,
            &mut self.dense0_fluid.weight,
            &mut self.dense0_fluid.bias,
        ];
        for (c, d) in self.convs.iter_mut().zip(self.denses.iter_mut()) {
            out.push(&mut c.kernel);
            out.push(&mut c.bias);
            out.push(&mut d.weight);
            out.push(&mut d.bias);
        }
        out
    }

    /// Backward pass of one step: given dL/dx_out (n × 3) accumulates the
    /// parameter gradients into `grad` and returns dL/dv* (n × 3) — the gradient
    /// wrt the velocity features. (dL/dx* equals dL/dx_out.)
    pub fn step_backward(
        &self,
        out: &StepOutput,
        box_normals: &[[f32; 3]],
        g_out: &[[f32; 3]],
        grad: &mut CConvNet,
    ) -> Vec<[f32; 3]> {
        let t = &out.trace;
        // x_out = x* + h3/128  →  dh3 = dx_out / 128
        let mut dh: Vec<f32> = g_out.iter().flat_map(|g| g.map(|c| c / 128.0)).collect();
        for k in (0..3).rev() {
            // h_{k+1} = conv(relu h_k) + dense(relu h_k) [+ h_k]
            let a = relu(&t.h[k]);
            let c = &self.convs[k];
            let dc = c.backward(&t.fluid_geometry, &a, &dh, &mut grad.convs[k], true);
            let mut da = self.denses[k].backward(&a, &dh, &mut grad.denses[k]);
            accumulate(&mut da, &dc);
            relu_backward(&mut da, &t.h[k]);
            if c.cout == c.cin {
                accumulate(&mut da, &dh);
            }
            dh = da;
        }
        // dh is now dL/dh0 (n × 96) = [d c_obs | d c_fl | d d_fl]
        let [d_obs, d_cfl, d_dfl] = split_layer0(&dh);
        let normals = box_normals.as_flattened();
        self.conv0_obstacle.backward(
            &t.wall_geometry,
            normals,
            &d_obs,
            &mut grad.conv0_obstacle,
            false,
        );
        let dc = self.conv0_fluid.backward(
            &t.fluid_geometry,
            &t.fluid_feats,
            &d_cfl,
            &mut grad.conv0_fluid,
            true,
        );
        let mut df = self
            .dense0_fluid
            .backward(&t.fluid_feats, &d_dfl, &mut grad.dense0_fluid);
        accumulate(&mut df, &dc);
        df.chunks_exact(4).map(|r| [r[1], r[2], r[3]]).collect()
    }
}

/// Loss of one step (§3.3): `mean_i exp(-n_i/40) (|P_i - Q_i|² + 1e-9)^¼` and its
/// gradient wrt P (scaled by `scale`).
pub fn step_loss(
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    counts: &[f32],
    scale: f64,
) -> (f64, Vec<[f32; 3]>) {
    let n = pred.len().max(1) as f64;
    let mut loss = 0.0;
    let grad = pred
        .iter()
        .zip(gt)
        .zip(counts)
        .map(|((p, q), &c)| {
            let d = [
                p[0] as f64 - q[0] as f64,
                p[1] as f64 - q[1] as f64,
                p[2] as f64 - q[2] as f64,
            ];
            let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 1e-9;
            let w = (-(c as f64) / 40.0).exp();
            loss += w * d2.powf(0.25);
            // d/dP (d2)^(1/4) = ¼ d2^(-3/4) · 2 d
            let s = scale * w / n * 0.5 * d2.powf(-0.75);
            d.map(|x| (s * x) as f32)
        })
        .collect();
    (loss / n, grad)
}

/// One training sample: three consecutive ground-truth frames and the walls.
#[derive(Clone, Debug, Default)]
pub struct Sample {
    /// Frame t positions and velocities.
    pub pos0: Vec<[f32; 3]>,
    /// Frame t velocities.
    pub vel0: Vec<[f32; 3]>,
    /// Frame t+1 positions.
    pub pos1: Vec<[f32; 3]>,
    /// Frame t+1 velocities (the Micelle net's scale labels).
    pub vel1: Vec<[f32; 3]>,
    /// Frame t+2 positions.
    pub pos2: Vec<[f32; 3]>,
    /// Frame t+2 velocities.
    pub vel2: Vec<[f32; 3]>,
    /// Wall particles.
    pub box_pos: Vec<[f32; 3]>,
    /// Wall normals.
    pub box_normals: Vec<[f32; 3]>,
}

/// A network the trainer optimises: named parameter tensors in a fixed order and
/// the loss of one training sample with its gradient. Both architectures share
/// the sampler, Adam, the schedule and the checkpoints through it.
pub trait Model: Clone {
    /// The `arch` metadata value of its model files.
    const ARCH: &'static str;
    /// Every parameter tensor with its name and shape, in a fixed order.
    fn named_params(&self) -> Vec<(String, Vec<usize>, &[f32])>;
    /// Mutable views in [`Model::named_params`] order.
    fn params_mut(&mut self) -> Vec<&mut [f32]>;
    /// The same shape with every parameter 0 (a gradient buffer).
    fn zeros_like(&self) -> Self;
    /// Loss of one sample times `weight`; accumulates its gradient into `grad`.
    fn sample_loss(&self, s: &Sample, weight: f64, grad: &mut Self) -> LossParts;
    /// Loads the parameters (and settings kept in metadata) of a model file.
    fn from_tensors(file: &crate::tensors::TensorFile) -> Result<Self, String>;
    /// Settings to keep in the model file's metadata besides the tensors.
    fn metadata(&self) -> std::collections::BTreeMap<String, String>;
}

/// A sample's (weighted) loss: the 2-step position loss and, for the Micelle
/// net, the scale cross-entropy.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    /// `weight · 128 · (½ L1 + ½ L2)`.
    pub position: f64,
    /// `weight · λ · (½ CE1 + ½ CE2)` (0 for CConv).
    pub scale: f64,
}

impl LossParts {
    /// Total loss.
    pub fn total(&self) -> f64 {
        self.position + self.scale
    }
}

impl std::ops::AddAssign for LossParts {
    fn add_assign(&mut self, o: LossParts) {
        self.position += o.position;
        self.scale += o.scale;
    }
}

impl Model for CConvNet {
    const ARCH: &'static str = "cconv";
    fn named_params(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        CConvNet::named_params(self)
    }
    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        CConvNet::params_mut(self)
    }
    fn zeros_like(&self) -> Self {
        CConvNet::zeros_like(self)
    }
    fn sample_loss(&self, s: &Sample, weight: f64, grad: &mut Self) -> LossParts {
        LossParts {
            position: two_step_loss(self, s, weight, grad),
            scale: 0.0,
        }
    }
    fn from_tensors(file: &crate::tensors::TensorFile) -> Result<Self, String> {
        CConvNet::from_tensors(file, "")
    }
    fn metadata(&self) -> std::collections::BTreeMap<String, String> {
        std::collections::BTreeMap::new()
    }
}

/// Forward + backward of the 2-step loss for one sample; the loss is
/// `weight · 128 · (½ L1 + ½ L2)` (weight = 1/batch in DLF's training).
/// Accumulates gradients into `grad` and returns the (weighted) loss.
pub fn two_step_loss(net: &CConvNet, s: &Sample, weight: f64, grad: &mut CConvNet) -> f64 {
    let walls = PointGrid::new(&s.box_pos, net.radius());
    let o1 = net.step(&s.pos0, &s.vel0, &s.box_pos, &s.box_normals, &walls);
    let o2 = net.step(&o1.pos, &o1.vel, &s.box_pos, &s.box_normals, &walls);
    let scale = weight * 128.0 * 0.5;
    let (l1, g1) = step_loss(&o1.pos, &s.pos1, &o1.trace.fluid_counts, scale);
    let (l2, g2) = step_loss(&o2.pos, &s.pos2, &o2.trace.fluid_counts, scale);
    // Step 2: dL/dx*2 = dL/dx2, and dL/dv*2 from the features.
    let dv2 = net.step_backward(&o2, &s.box_normals, &g2, grad);
    let g1_total = through_step2(&g1, &g2, &dv2, net.dt);
    let _ = net.step_backward(&o1, &s.box_normals, &g1_total, grad);
    scale * (l1 + l2)
}

/// dL/dx1 of the 2-step unroll: step 2 starts from x1 with v1 = (x1 - x0)/dt, so
/// x*2 = 2 x1 - x0 + c and v*2 = (x1 - x0)/dt + c, and
/// `dL/dx1 = g1 + 2 dL/dx*2 + dL/dv*2 / dt` (dL/dx*2 = dL/dx2).
pub fn through_step2(g1: &[[f32; 3]], g2: &[[f32; 3]], dv2: &[[f32; 3]], dt: f32) -> Vec<[f32; 3]> {
    let inv_dt = 1.0 / dt;
    g1.iter()
        .zip(g2)
        .zip(dv2)
        .map(|((a, b), c)| std::array::from_fn(|k| a[k] + 2.0 * b[k] + inv_dt * c[k]))
        .collect()
}

/// Adam (Kingma & Ba 2015) with PyTorch's conventions: `eps` outside the square
/// root, bias-corrected moments.
#[derive(Clone, Debug)]
pub struct Adam {
    /// First moments, one buffer per parameter tensor.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
    /// Steps taken.
    pub t: u64,
    /// β1. Default 0.9.
    pub beta1: f32,
    /// β2. Default 0.999.
    pub beta2: f32,
    /// ε. DLF: 1e-6.
    pub eps: f32,
}

impl Adam {
    /// Zero moments for the parameters of `net`.
    pub fn new<M: Model>(net: &M) -> Adam {
        let sizes: Vec<usize> = net.named_params().iter().map(|p| p.2.len()).collect();
        Adam {
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-6,
        }
    }

    /// One update of `net` with gradient `grad` and learning rate `lr`.
    pub fn step<M: Model>(&mut self, net: &mut M, grad: &M, lr: f32) {
        self.t += 1;
        let bc1 = 1.0 - (self.beta1 as f64).powi(self.t as i32);
        let bc2 = 1.0 - (self.beta2 as f64).powi(self.t as i32);
        let grads: Vec<Vec<f32>> = grad.named_params().iter().map(|p| p.2.to_vec()).collect();
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        for (((p, g), m), v) in net
            .params_mut()
            .into_iter()
            .zip(&grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            for i in 0..p.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let mh = m[i] as f64 / bc1;
                let vh = v[i] as f64 / bc2;
                p[i] -= (lr as f64 * mh / (vh.sqrt() + eps as f64)) as f32;
            }
        }
    }
}

/// DLF's piecewise-constant learning-rate factor (§3.4), with the milestones at
/// 50 %, 60 %, …, 90 % of `total` iterations (25k…45k of 50k).
pub fn lr_factor(iteration: u64, total: u64) -> f32 {
    let frac = iteration as f64 / total.max(1) as f64;
    let halvings = [0.5, 0.6, 0.7, 0.8, 0.9]
        .iter()
        .filter(|&&m| frac > m)
        .count();
    0.5f32.powi(halvings as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_gradient_matches_finite_differences() {
        let pred = vec![[0.1f32, 0.2, 0.3], [0.0, -0.1, 0.05]];
        let gt = vec![[0.11f32, 0.19, 0.31], [0.02, -0.12, 0.07]];
        let counts = vec![10.0, 30.0];
        let (_, g) = step_loss(&pred, &gt, &counts, 1.0);
        for i in 0..2 {
            for k in 0..3 {
                let mut p = pred.clone();
                let e = 1e-4f32;
                p[i][k] += e;
                let (lp, _) = step_loss(&p, &gt, &counts, 1.0);
                p[i][k] -= 2.0 * e;
                let (lm, _) = step_loss(&p, &gt, &counts, 1.0);
                approx::assert_relative_eq!(
                    g[i][k] as f64,
                    (lp - lm) / (2.0 * e as f64),
                    max_relative = 2e-2
                );
            }
        }
    }

    #[test]
    fn schedule_halves_like_dlf() {
        assert_eq!(lr_factor(25_000, 50_000), 1.0);
        assert_eq!(lr_factor(25_001, 50_000), 0.5);
        assert_eq!(lr_factor(49_999, 50_000), 0.03125);
    }
}

/// One ground-truth record file as training data: frames in order and its walls.
#[derive(Clone, Debug, Default)]
pub struct TrainFile {
    /// Positions per frame.
    pub pos: Vec<Vec<[f32; 3]>>,
    /// Velocities per frame.
    pub vel: Vec<Vec<[f32; 3]>>,
    /// Wall particles.
    pub box_pos: Vec<[f32; 3]>,
    /// Wall normals.
    pub box_normals: Vec<[f32; 3]>,
}

impl TrainFile {
    /// Windows (t, t+s, t+2s) inside this file for stride s.
    pub fn windows(&self, stride: usize) -> usize {
        self.pos.len().saturating_sub(2 * stride.max(1))
    }
}

/// Settings of a training run. `Default` follows CCONV_SPEC §3 (batch 16,
/// lr 1e-3, Adam ε 1e-6, halving schedule); the iteration count is the budget.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    /// Iterations (batches). DLF: 50,000.
    pub iterations: u64,
    /// Samples per batch. DLF: 16.
    pub batch: usize,
    /// Base learning rate. DLF: 1e-3.
    pub lr: f32,
    /// Seed of the sample draws and rotations.
    pub seed: u64,
    /// Rotate each sample about y by U[0, 2π) (DLF's 6k-box setting).
    pub random_rotation: bool,
    /// Frames between the three frames of a sample (1: consecutive; 2 trains a
    /// model with dt' = 2 dt, the "Euler 2Δt" of the paper's Table 3).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub stride: usize,
}

fn one() -> usize {
    1
}

fn is_one(s: &usize) -> bool {
    *s == 1
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            iterations: 50_000,
            batch: 16,
            lr: 1e-3,
            seed: 0,
            random_rotation: true,
            stride: 1,
        }
    }
}

fn rotate_y(p: &[[f32; 3]], c: f32, s: f32) -> Vec<[f32; 3]> {
    p.iter()
        .map(|p| [c * p[0] - s * p[2], p[1], s * p[0] + c * p[2]])
        .collect()
}

/// Draws sample `k` of iteration `it`: a uniformly random window of a uniformly
/// random file (with replacement — DLF shuffles files and windows per pass; a
/// draw per (seed, iteration, k) makes a resumed run continue the same stream).
pub fn draw_sample(files: &[TrainFile], cfg: &TrainConfig, it: u64, k: usize) -> Sample {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(
        cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (it << 16) ^ k as u64,
    );
    let st = cfg.stride.max(1);
    let total: usize = files.iter().map(|f| f.windows(st)).sum();
    let mut w = rng.random_range(0..total.max(1));
    let f = files.iter().find(|f| {
        if w < f.windows(st) {
            true
        } else {
            w -= f.windows(st);
            false
        }
    });
    let f = f.expect("at least one window");
    let (c, s) = if cfg.random_rotation {
        let th = rng.random_range(0.0..std::f32::consts::TAU);
        (th.cos(), th.sin())
    } else {
        (1.0, 0.0)
    };
    Sample {
        pos0: rotate_y(&f.pos[w], c, s),
        vel0: rotate_y(&f.vel[w], c, s),
        pos1: rotate_y(&f.pos[w + st], c, s),
        vel1: rotate_y(&f.vel[w + st], c, s),
        pos2: rotate_y(&f.pos[w + 2 * st], c, s),
        vel2: rotate_y(&f.vel[w + 2 * st], c, s),
        box_pos: rotate_y(&f.box_pos, c, s),
        box_normals: rotate_y(&f.box_normals, c, s),
    }
}

/// A training run's state: weights, optimiser, completed iterations.
#[derive(Clone, Debug)]
pub struct TrainState<M: Model> {
    /// Current weights.
    pub net: M,
    /// Optimiser state.
    pub adam: Adam,
    /// Completed iterations.
    pub iteration: u64,
}

impl<M: Model> TrainState<M> {
    /// Starts from `net`.
    pub fn new(net: M) -> TrainState<M> {
        let adam = Adam::new(&net);
        TrainState {
            net,
            adam,
            iteration: 0,
        }
    }

    /// Runs one iteration (a batch) and returns its loss, DLF's
    /// `128 · Σ_b (½ L1 + ½ L2) / B` (plus the scale term of the Micelle net).
    pub fn iterate(&mut self, files: &[TrainFile], cfg: &TrainConfig) -> LossParts {
        let mut grad = self.net.zeros_like();
        let mut loss = LossParts::default();
        let weight = 1.0 / cfg.batch.max(1) as f64;
        for k in 0..cfg.batch.max(1) {
            let s = draw_sample(files, cfg, self.iteration, k);
            loss += self.net.sample_loss(&s, weight, &mut grad);
        }
        let lr = cfg.lr * lr_factor(self.iteration, cfg.iterations);
        self.adam.step(&mut self.net, &grad, lr);
        self.iteration += 1;
        loss
    }

    /// The state as named tensors: `<param>`, `adam.m.<param>`, `adam.v.<param>`.
    pub fn tensors(&self, with_optimizer: bool) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out: Vec<(String, Vec<usize>, Vec<f32>)> = self
            .net
            .named_params()
            .into_iter()
            .map(|(n, s, d)| (n, s, d.to_vec()))
            .collect();
        if with_optimizer {
            let shapes: Vec<(String, Vec<usize>)> = self
                .net
                .named_params()
                .into_iter()
                .map(|(n, s, _)| (n, s))
                .collect();
            for ((n, s), (m, v)) in shapes.iter().zip(self.adam.m.iter().zip(&self.adam.v)) {
                out.push((format!("adam.m.{n}"), s.clone(), m.clone()));
                out.push((format!("adam.v.{n}"), s.clone(), v.clone()));
            }
        }
        out
    }

    /// Restores a state written by [`TrainState::tensors`] with optimizer moments
    /// and the metadata keys `iteration` and `adam_t`.
    pub fn from_checkpoint(file: &crate::tensors::TensorFile) -> Result<TrainState<M>, String> {
        let net = M::from_tensors(file)?;
        let mut st = TrainState::new(net);
        let names: Vec<String> = st.net.named_params().into_iter().map(|p| p.0).collect();
        for (i, n) in names.iter().enumerate() {
            st.adam.m[i] = file.any(&format!("adam.m.{n}"))?.data.clone();
            st.adam.v[i] = file.any(&format!("adam.v.{n}"))?.data.clone();
        }
        let num = |k: &str| {
            file.metadata
                .get(k)
                .and_then(|v| v.parse::<u64>().ok())
                .ok_or_else(|| format!("checkpoint metadata lacks {k}"))
        };
        st.iteration = num("iteration")?;
        st.adam.t = num("adam_t")?;
        Ok(st)
    }
}

impl CConvNet {
    /// A freshly initialised network (CCONV_SPEC §1.4): conv kernels U(-0.05, 0.05),
    /// dense weights Glorot-uniform, biases 0.
    pub fn init(seed: u64) -> CConvNet {
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let (c0f, c0o) = (
            ConvLayer::random(4, 32, &mut rng),
            ConvLayer::random(3, 32, &mut rng),
        );
        let convs = [
            ConvLayer::random(96, 64, &mut rng),
            ConvLayer::random(64, 64, &mut rng),
            ConvLayer::random(64, 3, &mut rng),
        ];
        let mut dense = |cin: usize, cout: usize| DenseLayer::glorot(cin, cout, &mut rng);
        CConvNet {
            conv0_fluid: c0f,
            conv0_obstacle: c0o,
            dense0_fluid: dense(4, 32),
            convs,
            denses: [dense(96, 64), dense(64, 64), dense(64, 3)],
            gravity: [0.0, -9.81, 0.0],
            dt: 0.02,
            extent: crate::cconv::geometry::DLF_EXTENT,
            config: crate::cconv::geometry::ConvConfig::default(),
            precision: crate::bf16::Precision::F32,
        }
    }
}
