//! The CConv fluid network of Ummenhofer et al. 2020 (CCONV_SPEC §1), inference:
//! explicit gravity step, layer 0 = obstacle conv | fluid conv | dense, three
//! conv + dense layers with the residual, Δx = h3/128, finite-difference velocity.
//!
//! Parameters use the PyTorch state-dict names and layouts of the published
//! weights: conv kernels [4,4,4,Cin,Cout] (first axis z), dense weights [out, in].

use crate::bf16::Precision;
use crate::cconv::geometry::{ConvConfig, ConvGeometry, DLF_EXTENT, Radius, radius_of_extent};
use crate::cconv::op::conv_forward;
use crate::gemm::sgemm;
use crate::tensors::TensorFile;
use micelle_core::neighbors::PointGrid;
use rayon::prelude::*;

/// A continuous convolution layer's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvLayer {
    /// Kernel, cells·cin × cout (= [D][H][W][Cin][Cout] flattened).
    pub kernel: Vec<f32>,
    /// Bias (cout).
    pub bias: Vec<f32>,
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
}

/// A dense layer's parameters, `y = x Wᵀ + b`.
#[derive(Clone, Debug, PartialEq)]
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

impl ConvLayer {
    /// A kernel uniform in [-0.05, 0.05] and a zero bias (CCONV_SPEC §1.4).
    pub fn random(cin: usize, cout: usize, rng: &mut impl rand::Rng) -> ConvLayer {
        ConvLayer {
            kernel: (0..64 * cin * cout)
                .map(|_| rng.random_range(-0.05..0.05))
                .collect(),
            bias: vec![0.0; cout],
            cin,
            cout,
        }
    }
}

/// The explicit gravity step of §1.2: `v* = v + dt g`, `x* = x + dt (v + v*)/2`.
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

impl DenseLayer {
    /// Glorot-uniform weights and a zero bias (CCONV_SPEC §1.4).
    pub fn glorot(cin: usize, cout: usize, rng: &mut impl rand::Rng) -> DenseLayer {
        let a = (6.0 / (cin + cout) as f32).sqrt();
        DenseLayer {
            weight: (0..cin * cout).map(|_| rng.random_range(-a..a)).collect(),
            bias: vec![0.0; cout],
            cin,
            cout,
        }
    }

    /// `out (n × cout) = x (n × cin) Wᵀ + b`.
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        let n = x.len() / self.cin;
        assert_eq!(out.len(), n * self.cout, "dense output must be n × cout");
        const ROWS: usize = 256;
        out.par_chunks_mut(ROWS * self.cout)
            .zip(x.par_chunks(ROWS * self.cin))
            .for_each(|(o, xi)| {
                let rows = xi.len() / self.cin;
                for r in o.chunks_exact_mut(self.cout) {
                    r.copy_from_slice(&self.bias);
                }
                sgemm(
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
                );
            });
    }
}

/// The CConv network.
#[derive(Clone, Debug, PartialEq)]
pub struct CConvNet {
    /// Fluid → fluid conv of layer 0 (features [1, v*], 4 → 32).
    pub conv0_fluid: ConvLayer,
    /// Walls → fluid conv of layer 0 (wall normals, 3 → 32).
    pub conv0_obstacle: ConvLayer,
    /// Dense branch of layer 0 (4 → 32).
    pub dense0_fluid: DenseLayer,
    /// conv1..conv3.
    pub convs: [ConvLayer; 3],
    /// dense1..dense3.
    pub denses: [DenseLayer; 3],
    /// Gravity (m/s²), the `gravity` buffer. Default (0, -9.81, 0).
    pub gravity: [f32; 3],
    /// Time step (s). Default 1/50.
    pub dt: f32,
    /// Filter extent (m). Default 0.225.
    pub extent: f32,
    /// Convolution settings (the model's: §1.1).
    pub config: ConvConfig,
    /// Arithmetic of the conv GEMMs (not stored in the file; default f32).
    pub precision: Precision,
}

/// Everything a network step computes, kept for checks and for training.
#[derive(Clone, Debug, Default)]
pub struct StepTrace {
    /// x* = x + dt (v + v*)/2.
    pub pos_pred: Vec<[f32; 3]>,
    /// v* = v + dt g.
    pub vel_pred: Vec<[f32; 3]>,
    /// [1, v*] (n × 4).
    pub fluid_feats: Vec<f32>,
    /// Layer 0 branches (n × 32 each).
    pub conv0_obstacle: Vec<f32>,
    /// Fluid conv of layer 0.
    pub conv0_fluid: Vec<f32>,
    /// Dense branch of layer 0.
    pub dense0_fluid: Vec<f32>,
    /// h0 = [obstacle | fluid | dense] (n × 96), h1, h2 (n × 64), h3 (n × 3).
    pub h: [Vec<f32>; 4],
    /// Δx = h3 / 128.
    pub pos_correction: Vec<[f32; 3]>,
    /// Fluid neighbours of each particle at x* (self excluded): the loss weights.
    pub fluid_counts: Vec<f32>,
    /// Wall neighbours of each particle at x*.
    pub wall_counts: Vec<f32>,
    /// Wall-clock seconds of the stages: neighbour search + geometry, convs,
    /// dense layers and the rest.
    pub seconds: StageSeconds,
    /// Geometry of the fluid → fluid convs at x* (kept for the backward pass).
    pub fluid_geometry: ConvGeometry,
    /// Geometry of the walls → fluid conv at x*.
    pub wall_geometry: ConvGeometry,
}

/// Where a step's time goes.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageSeconds {
    /// Neighbour search and conv geometry (both point-set pairs).
    pub geometry: f64,
    /// The five continuous convolutions.
    pub convs: f64,
    /// The four dense layers.
    pub dense: f64,
    /// Integration, activations, concatenation.
    pub other: f64,
}

impl std::ops::AddAssign for StageSeconds {
    fn add_assign(&mut self, o: StageSeconds) {
        self.geometry += o.geometry;
        self.convs += o.convs;
        self.dense += o.dense;
        self.other += o.other;
    }
}

/// Output of one step.
#[derive(Clone, Debug, Default)]
pub struct StepOutput {
    /// x^{n+1} = x* + Δx.
    pub pos: Vec<[f32; 3]>,
    /// v^{n+1} = (x^{n+1} - x^n) / dt.
    pub vel: Vec<[f32; 3]>,
    /// Intermediates.
    pub trace: StepTrace,
}

/// Layer 0's output `[obstacle | fluid | dense]` (n × 96) from three n × 32 blocks.
pub(crate) fn concat_layer0(c_obs: &[f32], c_fl: &[f32], d_fl: &[f32]) -> Vec<f32> {
    let mut h0 = vec![0f32; 3 * c_obs.len()];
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

/// The inverse of [`concat_layer0`]: dL/dh0 (n × 96) split into its three n × 32
/// blocks [obstacle, fluid conv, dense].
pub(crate) fn split_layer0(dh0: &[f32]) -> [Vec<f32>; 3] {
    [0, 32, 64].map(|lo| {
        dh0.chunks_exact(96)
            .flat_map(|r| r[lo..lo + 32].iter().copied())
            .collect()
    })
}

/// `a += b`, elementwise.
pub(crate) fn accumulate(a: &mut [f32], b: &[f32]) {
    a.par_iter_mut()
        .zip(b)
        .with_min_len(16384)
        .for_each(|(x, y)| *x += y);
}

/// Backward of `relu`: zeroes the gradient `d` where the pre-activation `h` ≤ 0.
pub(crate) fn relu_backward(d: &mut [f32], h: &[f32]) {
    d.iter_mut().zip(h).for_each(|(g, h)| {
        if *h <= 0.0 {
            *g = 0.0
        }
    })
}

/// The end of a step (§1.2): `x^{n+1} = x* + h3/128`, `v^{n+1} = (x^{n+1} - x^n)/dt`.
pub(crate) fn corrected_step(
    pos: &[[f32; 3]],
    pos_pred: &[[f32; 3]],
    h3: &[f32],
    dt: f32,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let new_pos: Vec<[f32; 3]> = pos_pred
        .iter()
        .zip(h3.chunks_exact(3))
        .map(|(p, d)| std::array::from_fn(|k| p[k] + d[k] / 128.0))
        .collect();
    let new_vel = new_pos
        .iter()
        .zip(pos)
        .map(|(x1, x0)| std::array::from_fn(|k| (x1[k] - x0[k]) / dt))
        .collect();
    (new_pos, new_vel)
}

pub(crate) fn relu(x: &[f32]) -> Vec<f32> {
    x.par_iter()
        .with_min_len(4096)
        .map(|v| v.max(0.0))
        .collect()
}

impl CConvNet {
    /// Loads the network from tensors named `<prefix><torch name>` (the published
    /// weights use no prefix; the golden files use `param.`). Shapes are checked
    /// against the architecture; a mismatch names the tensor.
    pub fn from_tensors(file: &TensorFile, prefix: &str) -> Result<CConvNet, String> {
        let conv = |name: &str, cin: usize, cout: usize| -> Result<ConvLayer, String> {
            let k = file.get(&format!("{prefix}{name}.kernel"), &[4, 4, 4, cin, cout])?;
            let b = file.get(&format!("{prefix}{name}.bias"), &[cout])?;
            Ok(ConvLayer {
                kernel: k.data.clone(),
                bias: b.data.clone(),
                cin,
                cout,
            })
        };
        let dense = |name: &str, cin: usize, cout: usize| -> Result<DenseLayer, String> {
            let w = file.get(&format!("{prefix}{name}.weight"), &[cout, cin])?;
            let b = file.get(&format!("{prefix}{name}.bias"), &[cout])?;
            Ok(DenseLayer {
                weight: w.data.clone(),
                bias: b.data.clone(),
                cin,
                cout,
            })
        };
        let gravity = match file.tensors.get(&format!("{prefix}gravity")) {
            Some(g) if g.data.len() == 3 => [g.data[0], g.data[1], g.data[2]],
            Some(g) => {
                return Err(format!(
                    "tensor {prefix}gravity has shape {:?}, expected [3]",
                    g.shape
                ));
            }
            None => [0.0, -9.81, 0.0],
        };
        Ok(CConvNet {
            conv0_fluid: conv("conv0_fluid", 4, 32)?,
            conv0_obstacle: conv("conv0_obstacle", 3, 32)?,
            dense0_fluid: dense("dense0_fluid", 4, 32)?,
            convs: [
                conv("conv1", 96, 64)?,
                conv("conv2", 64, 64)?,
                conv("conv3", 64, 3)?,
            ],
            denses: [
                dense("dense1", 96, 64)?,
                dense("dense2", 64, 64)?,
                dense("dense3", 64, 3)?,
            ],
            gravity,
            dt: 0.02,
            extent: DLF_EXTENT,
            config: ConvConfig::default(),
            precision: Precision::F32,
        })
    }

    /// Search radius R = extent / 2.
    pub fn radius(&self) -> f32 {
        radius_of_extent(self.extent)
    }

    /// Trainable parameter count (692,902 for the published architecture).
    pub fn num_parameters(&self) -> usize {
        let c = |l: &ConvLayer| l.kernel.len() + l.bias.len();
        let d = |l: &DenseLayer| l.weight.len() + l.bias.len();
        c(&self.conv0_fluid)
            + c(&self.conv0_obstacle)
            + d(&self.dense0_fluid)
            + self.convs.iter().map(c).sum::<usize>()
            + self.denses.iter().map(d).sum::<usize>()
    }

    /// One simulation step (§1.2) from `(pos, vel)` with walls `box_pos` and their
    /// normals. `walls` is a grid over `box_pos` built for radius ≥ R (build it
    /// once per scene with [`CConvNet::wall_grid`]).
    pub fn step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
        walls: &PointGrid,
    ) -> StepOutput {
        assert_eq!(
            pos.len(),
            vel.len(),
            "positions and velocities differ in length"
        );
        let n = pos.len();
        let dt = self.dt;
        let g = self.gravity;
        let (pos_pred, vel_pred) = explicit_step(pos, vel, dt, g);
        let t_start = std::time::Instant::now();
        let r = self.radius();
        let fluid_geom = ConvGeometry::build(&pos_pred, &pos_pred, Radius::Fixed(r), &self.config);
        let wall_geom =
            ConvGeometry::from_grid(walls, box_pos, &pos_pred, Radius::Fixed(r), &self.config);
        let mut sec = StageSeconds {
            geometry: t_start.elapsed().as_secs_f64(),
            ..StageSeconds::default()
        };
        let conv_time = std::cell::Cell::new(0.0f64);
        let dense_time = std::cell::Cell::new(0.0f64);
        let fluid_feats: Vec<f32> = vel_pred
            .iter()
            .flat_map(|v| [1.0, v[0], v[1], v[2]])
            .collect();
        let normals = box_normals.as_flattened();

        let conv = |geom: &ConvGeometry, l: &ConvLayer, x: &[f32]| {
            let t = std::time::Instant::now();
            let mut y = vec![0f32; n * l.cout];
            conv_forward(
                geom,
                x,
                l.cin,
                &l.kernel,
                &l.bias,
                l.cout,
                &mut y,
                self.precision,
            );
            conv_time.set(conv_time.get() + t.elapsed().as_secs_f64());
            y
        };
        let dense = |l: &DenseLayer, x: &[f32]| {
            let t = std::time::Instant::now();
            let mut y = vec![0f32; n * l.cout];
            l.forward(x, &mut y);
            dense_time.set(dense_time.get() + t.elapsed().as_secs_f64());
            y
        };
        let c_obs = conv(&wall_geom, &self.conv0_obstacle, normals);
        let c_fl = conv(&fluid_geom, &self.conv0_fluid, &fluid_feats);
        let d_fl = dense(&self.dense0_fluid, &fluid_feats);
        let mut h = [
            concat_layer0(&c_obs, &c_fl, &d_fl),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        ];
        for k in 0..3 {
            let x = relu(&h[k]);
            let mut y = conv(&fluid_geom, &self.convs[k], &x);
            accumulate(&mut y, &dense(&self.denses[k], &x));
            // The residual adds the pre-activation input where the widths match.
            if self.convs[k].cout == self.convs[k].cin {
                accumulate(&mut y, &h[k]);
            }
            h[k + 1] = y;
        }
        let pos_correction: Vec<[f32; 3]> = h[3]
            .chunks_exact(3)
            .map(|c| [c[0] / 128.0, c[1] / 128.0, c[2] / 128.0])
            .collect();
        let (new_pos, new_vel) = corrected_step(pos, &pos_pred, &h[3], dt);
        sec.convs = conv_time.get();
        sec.dense = dense_time.get();
        sec.other =
            (t_start.elapsed().as_secs_f64() - sec.geometry - sec.convs - sec.dense).max(0.0);
        StepOutput {
            pos: new_pos,
            vel: new_vel,
            trace: StepTrace {
                fluid_counts: fluid_geom.counts(),
                wall_counts: wall_geom.counts(),
                pos_pred,
                vel_pred,
                fluid_feats,
                conv0_obstacle: c_obs,
                conv0_fluid: c_fl,
                dense0_fluid: d_fl,
                h,
                pos_correction,
                seconds: sec,
                fluid_geometry: fluid_geom,
                wall_geometry: wall_geom,
            },
        }
    }

    /// A grid over the wall particles for [`CConvNet::step`].
    pub fn wall_grid(&self, box_pos: &[[f32; 3]]) -> PointGrid {
        PointGrid::new(box_pos, self.radius())
    }
}
