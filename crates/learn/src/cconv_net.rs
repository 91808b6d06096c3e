//! The CConv fluid network of Ummenhofer et al. 2020 (docs/cconv_spec.md §1.2,
//! §1.3), forward and backward side by side: explicit gravity step, layer 0 =
//! obstacle conv | fluid conv | dense, three conv + dense layers with the
//! residual, Δx = h3/128, finite-difference velocity.
//!
//! ```text
//! h0 = [conv_obs(n_B) | conv0(f) | dense0(f)],  f = [1, v*]      (n × 96)
//! h1 = conv1(relu h0) + dense1(relu h0)                           (n × 64)
//! h2 = conv2(relu h1) + dense2(relu h1) + h1                      (n × 64)
//! h3 = conv3(relu h2) + dense3(relu h2)                           (n × 3)
//! x_out = x* + h3 / 128
//! ```
//!
//! Parameters use the PyTorch state-dict names and layouts of the published
//! weights: conv kernels [D,H,W,Cin,Cout] (first axis z; 4 × 4 × 4 published),
//! dense weights [out, in].

use crate::bf16::Precision;
use crate::cconv::KeptColumns;
use crate::cconv::geometry::{ConvConfig, ConvGeometry, radius_of_extent};
use crate::error::LearnError;
use crate::layers::{
    ConvLayer, DenseLayer, Layer, accumulate, accumulate_pooled, concat_layer0, corrected_step,
    correction_backward, explicit_step, position_correction, relu, relu_backward, split_layer0,
};
use crate::net_basis::NetBasis;
use crate::pcnn::{KernelMlp, PCNN_HIDDEN, coefficient_gradients};
use crate::pool::{F32, Pooled};
use crate::profile::{self, Stage};
use crate::tensors::TensorFile;
use micelle_core::neighbors::PointGrid;
use micelle_core::stages::Stages;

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
    /// Convolution settings (the model's: docs/cconv_spec.md §1.1).
    pub config: ConvConfig,
    /// The convolutions' filter basis: CConv's, or a Table 1 baseline's in
    /// its place (docs/baselines.md).
    pub basis: NetBasis,
    /// Arithmetic of the conv GEMMs (not stored in the file; default f32).
    pub precision: Precision,
}

/// The frame a CConv file micelle writes was trained for (its `cconv`
/// metadata): DLF's DamBreak configuration differs from the defaults in both.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CConvSettings {
    /// Gravity (m/s²) of the explicit step.
    pub gravity: [f32; 3],
    /// Time step (s): the interval of the frames it was trained on.
    pub dt: f32,
    /// The convolutions' basis (written only when not CConv's, so that CConv
    /// files stay as they were).
    #[serde(default, skip_serializing_if = "is_cube")]
    pub basis: NetBasis,
}

fn is_cube(b: &NetBasis) -> bool {
    *b == NetBasis::Cube
}

/// Everything a network step computes, kept for checks and for training.
#[derive(Clone, Debug, Default)]
pub struct StepTrace {
    /// x* = x + dt (v + v*)/2.
    pub pos_pred: Vec<[f32; 3]>,
    /// v* = v + dt g.
    pub vel_pred: Vec<[f32; 3]>,
    /// [1, v*] (n × 4).
    pub fluid_feats: Pooled<f32>,
    /// Layer 0 branches (n × 32 each).
    pub conv0_obstacle: Pooled<f32>,
    /// Fluid conv of layer 0.
    pub conv0_fluid: Pooled<f32>,
    /// Dense branch of layer 0.
    pub dense0_fluid: Pooled<f32>,
    /// h0 = [obstacle | fluid | dense] (n × 96), h1, h2 (n × 64), h3 (n × 3).
    pub h: [Pooled<f32>; 4],
    /// Δx = h3 / 128.
    pub pos_correction: Vec<[f32; 3]>,
    /// Fluid neighbours of each particle at x* (self excluded): the loss weights.
    pub fluid_counts: Vec<f32>,
    /// Wall neighbours of each particle at x*.
    pub wall_counts: Vec<f32>,
    /// Wall-clock seconds of the stages: `search_geometry` (neighbour search
    /// and conv geometry), `convs` (the five continuous convolutions), `dense`
    /// (the four dense layers), `other` (integration, activations,
    /// concatenation).
    pub seconds: Stages,
    /// Geometry of the fluid → fluid convs at x* (kept for the backward pass).
    pub fluid_geometry: ConvGeometry,
    /// Geometry of the walls → fluid conv at x*.
    pub wall_geometry: ConvGeometry,
    /// The walls conv's columns, for its kernel gradient.
    pub wall_columns: KeptColumns,
    /// Layer 0's fluid conv's columns (4 channels: gathering them cost about
    /// as much as their products), for its backward.
    pub fluid_columns: KeptColumns,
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

/// The conv layer `name` (`name.kernel` [4, 4, 4, cin, cout], `name.bias`) of
/// a model file.
pub(crate) fn conv_layer(
    file: &TensorFile,
    name: &str,
    cin: usize,
    cout: usize,
) -> Result<ConvLayer, LearnError> {
    conv_layer_of(file, name, cin, cout, ConvConfig::default().kernel_size)
}

/// [`conv_layer`] with `size` cells along (D, H, W).
fn conv_layer_of(
    file: &TensorFile,
    name: &str,
    cin: usize,
    cout: usize,
    size: [usize; 3],
) -> Result<ConvLayer, LearnError> {
    let k = file.get(
        &format!("{name}.kernel"),
        &[size[0], size[1], size[2], cin, cout],
    )?;
    let b = file.get(&format!("{name}.bias"), &[cout])?;
    Ok(ConvLayer {
        kernel: k.data.clone(),
        bias: b.data.clone(),
        size,
        cin,
        cout,
    })
}

/// The dense layer `name` (`name.weight` [cout, cin], `name.bias`) of a model
/// file.
pub(crate) fn dense_layer(
    file: &TensorFile,
    name: &str,
    cin: usize,
    cout: usize,
) -> Result<DenseLayer, LearnError> {
    let w = file.get(&format!("{name}.weight"), &[cout, cin])?;
    let b = file.get(&format!("{name}.bias"), &[cout])?;
    Ok(DenseLayer {
        weight: w.data.clone(),
        bias: b.data.clone(),
        cin,
        cout,
    })
}

impl CConvNet {
    /// Loads the network from tensors named `<prefix><torch name>` (the published
    /// weights use no prefix; the golden files use `param.`). Shapes are checked
    /// against the architecture (kernel cells from the default [`ConvConfig`]); a
    /// mismatch names the tensor.
    pub fn from_tensors(file: &TensorFile, prefix: &str) -> Result<CConvNet, LearnError> {
        // A file micelle trained names its frame and basis: the "cconv"
        // metadata wins over the buffer of DLF's state dict (which has no time
        // step).
        let settings: Option<CConvSettings> = file
            .metadata
            .get("cconv")
            .map(|m| serde_json::from_str(m))
            .transpose()
            .map_err(|e| LearnError::Metadata(format!("metadata \"cconv\": {e}")))?;
        let mut basis = settings
            .as_ref()
            .map_or(NetBasis::Cube, |s| s.basis.clone());
        if let NetBasis::Mlp { fluid, wall } = &mut basis {
            // PCNN's kernel MLPs are tensors of the file (see `layers_mut`).
            for (mlp, name) in [(fluid, "kernel_mlp_fluid"), (wall, "kernel_mlp_wall")] {
                let layer = |k: usize, cin| {
                    dense_layer(file, &format!("{prefix}{name}.{k}"), cin, PCNN_HIDDEN)
                };
                **mlp = KernelMlp {
                    first: layer(0, 3)?,
                    second: layer(1, PCNN_HIDDEN)?,
                };
            }
        }
        if let Some(why) = basis.problem() {
            return Err(LearnError::Metadata(format!("metadata \"cconv\": {why}")));
        }
        let config = basis.config(ConvConfig::default());
        let size = basis.kernel_size(config.kernel_size);
        let conv = |name: &str, cin, cout| {
            conv_layer_of(file, &format!("{prefix}{name}"), cin, cout, size)
        };
        let dense =
            |name: &str, cin, cout| dense_layer(file, &format!("{prefix}{name}"), cin, cout);
        let gravity = match file.tensors.get(&format!("{prefix}gravity")) {
            Some(g) if g.data.len() == 3 => [g.data[0], g.data[1], g.data[2]],
            Some(g) => {
                return Err(LearnError::Shape {
                    name: format!("{prefix}gravity"),
                    found: g.shape.clone(),
                    expected: vec![3],
                });
            }
            None => crate::DLF_GRAVITY,
        };
        let (gravity, dt) = settings.map_or((gravity, crate::FRAME_DT), |s| (s.gravity, s.dt));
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
            dt,
            extent: basis.extent(),
            config,
            basis,
            precision: Precision::F32,
        })
    }

    /// A freshly initialised network (docs/cconv_spec.md §1.4): conv
    /// kernels U(-0.05, 0.05), dense weights Glorot-uniform, biases 0.
    pub fn init(seed: u64) -> CConvNet {
        CConvNet::init_in(NetBasis::Cube, seed)
    }

    /// [`CConvNet::init`] with its convolutions in `basis` (the kernels sized
    /// to its cells, its settings and extent).
    pub fn init_in(basis: NetBasis, seed: u64) -> CConvNet {
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let config = basis.config(ConvConfig::default());
        let size = basis.kernel_size(config.kernel_size);
        let (c0f, c0o) = (
            ConvLayer::random(4, 32, size, &mut rng),
            ConvLayer::random(3, 32, size, &mut rng),
        );
        let convs = [
            ConvLayer::random(96, 64, size, &mut rng),
            ConvLayer::random(64, 64, size, &mut rng),
            ConvLayer::random(64, 3, size, &mut rng),
        ];
        let mut dense = |cin: usize, cout: usize| DenseLayer::glorot(cin, cout, &mut rng);
        CConvNet {
            conv0_fluid: c0f,
            conv0_obstacle: c0o,
            dense0_fluid: dense(4, 32),
            convs,
            denses: [dense(96, 64), dense(64, 64), dense(64, 3)],
            gravity: crate::DLF_GRAVITY,
            dt: crate::FRAME_DT,
            extent: basis.extent(),
            config,
            basis,
            precision: Precision::F32,
        }
    }

    /// Every parameter layer with its PyTorch name, in the published file's order.
    pub fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)> {
        let mut out = vec![
            ("conv0_fluid".to_owned(), Layer::Conv(&mut self.conv0_fluid)),
            (
                "conv0_obstacle".to_owned(),
                Layer::Conv(&mut self.conv0_obstacle),
            ),
            (
                "dense0_fluid".to_owned(),
                Layer::Dense(&mut self.dense0_fluid),
            ),
        ];
        for (k, (c, d)) in self.convs.iter_mut().zip(&mut self.denses).enumerate() {
            out.push((format!("conv{}", k + 1), Layer::Conv(c)));
            out.push((format!("dense{}", k + 1), Layer::Dense(d)));
        }
        if let NetBasis::Mlp { fluid, wall } = &mut self.basis {
            for (mlp, name) in [(fluid, "kernel_mlp_fluid"), (wall, "kernel_mlp_wall")] {
                out.push((format!("{name}.0"), Layer::Dense(&mut mlp.first)));
                out.push((format!("{name}.1"), Layer::Dense(&mut mlp.second)));
            }
        }
        out
    }

    /// Search radius R = extent / 2.
    pub fn radius(&self) -> f32 {
        radius_of_extent(self.extent)
    }

    /// One simulation step (docs/cconv_spec.md §1.2) from `(pos, vel)` with walls `box_pos` and their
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
        let (fluid_geom, wall_geom) = profile::timed(Stage::SearchGeometry, || {
            (
                self.basis
                    .geometry(false, None, &pos_pred, &pos_pred, r, &self.config),
                self.basis
                    .geometry(true, Some(walls), box_pos, &pos_pred, r, &self.config),
            )
        });
        let geometry_s = t_start.elapsed().as_secs_f64();
        let conv_time = std::cell::Cell::new(0.0f64);
        let dense_time = std::cell::Cell::new(0.0f64);
        let fluid_feats = F32.adopt(
            vel_pred
                .iter()
                .flat_map(|v| [1.0, v[0], v[1], v[2]])
                .collect(),
            4,
        );
        let normals = box_normals.as_flattened();

        let conv = |geom: &ConvGeometry, l: &ConvLayer, x: &[f32], keep| {
            let t = std::time::Instant::now();
            let y = l.forward_with(geom, x, self.precision, keep);
            conv_time.set(conv_time.get() + t.elapsed().as_secs_f64());
            y
        };
        let dense = |l: &DenseLayer, x: &[f32]| {
            let t = std::time::Instant::now();
            // The dense layer writes every row (bias first): no zeroing.
            let mut y = F32.take(n * l.cout, false);
            l.forward(x, &mut y);
            dense_time.set(dense_time.get() + t.elapsed().as_secs_f64());
            y
        };
        // Layer 0's particle convs keep their columns for the backward.
        let (mut wall_columns, mut fluid_columns) = Default::default();
        let c_obs = conv(
            &wall_geom,
            &self.conv0_obstacle,
            normals,
            Some(&mut wall_columns),
        );
        let c_fl = conv(
            &fluid_geom,
            &self.conv0_fluid,
            &fluid_feats,
            Some(&mut fluid_columns),
        );
        let d_fl = dense(&self.dense0_fluid, &fluid_feats);
        let mut h = [
            concat_layer0(&c_obs, &c_fl, &d_fl),
            Pooled::default(),
            Pooled::default(),
            Pooled::default(),
        ];
        for k in 0..3 {
            let x = relu(&h[k]);
            let mut y = conv(&fluid_geom, &self.convs[k], &x, None);
            accumulate(&mut y, &dense(&self.denses[k], &x));
            // The residual adds the pre-activation input where the widths match.
            if self.convs[k].cout == self.convs[k].cin {
                accumulate(&mut y, &h[k]);
            }
            h[k + 1] = F32.adopt(y, self.convs[k].cout);
        }
        let pos_correction = position_correction(&h[3]);
        let (new_pos, new_vel) = corrected_step(pos, &pos_pred, &h[3], dt);
        let (convs_s, dense_s) = (conv_time.get(), dense_time.get());
        let mut sec = Stages::default();
        sec.add("search_geometry", geometry_s);
        sec.add("convs", convs_s);
        sec.add("dense", dense_s);
        let rest = t_start.elapsed().as_secs_f64() - geometry_s - convs_s - dense_s;
        sec.add("other", rest.max(0.0));
        StepOutput {
            pos: new_pos,
            vel: new_vel,
            trace: StepTrace {
                fluid_counts: fluid_geom.counts(),
                wall_counts: wall_geom.counts(),
                pos_pred,
                vel_pred,
                fluid_feats,
                conv0_obstacle: F32.adopt(c_obs, 32),
                conv0_fluid: F32.adopt(c_fl, 32),
                dense0_fluid: F32.adopt(d_fl, 32),
                h,
                pos_correction,
                seconds: sec,
                fluid_geometry: fluid_geom,
                wall_geometry: wall_geom,
                wall_columns,
                fluid_columns,
            },
        }
    }

    /// A grid over the wall particles for [`CConvNet::step`].
    pub fn wall_grid(&self, box_pos: &[[f32; 3]]) -> PointGrid {
        PointGrid::new(box_pos, self.radius())
    }

    /// Backward of [`CConvNet::step`] (with its walls `box_pos`, `box_normals`):
    /// given dL/dx_out (n × 3) accumulates the parameter gradients into `grad`
    /// and returns dL/dv* (n × 3) — the gradient wrt the velocity features — or
    /// nothing unless `want_dv`, which skips the first conv's input gradient.
    /// (dL/dx* equals dL/dx_out.) A learnable basis (PCNN's) also gets the
    /// gradient through every conv's coefficients.
    pub fn step_backward(
        &self,
        out: &StepTrace,
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
        g_out: &[[f32; 3]],
        grad: &mut CConvNet,
        want_dv: bool,
    ) -> Vec<[f32; 3]> {
        let t = out;
        let learnable = matches!(self.basis, NetBasis::Mlp { .. });
        let entries = |g: &ConvGeometry| if learnable { g.entry_coef.len() } else { 0 };
        // dL/d(coefficient) of each geometry's entries, summed over its convs.
        let mut d_fluid_coef = vec![0.0f32; entries(&t.fluid_geometry)];
        let mut d_wall_coef = vec![0.0f32; entries(&t.wall_geometry)];
        let mut dh = correction_backward(g_out);
        for k in (0..3).rev() {
            // h_{k+1} = conv(relu h_k) + dense(relu h_k) [+ h_k]
            let a = relu(&t.h[k]);
            let c = &self.convs[k];
            if learnable {
                coefficient_gradients(&t.fluid_geometry, &a, c, &dh, &mut d_fluid_coef);
            }
            let dc = c.backward(
                &t.fluid_geometry,
                &a,
                &dh,
                &mut grad.convs[k],
                true,
                self.precision,
                None,
            );
            let mut da = self.denses[k].backward(&a, &dh, &mut grad.denses[k]);
            drop(a);
            accumulate_pooled(&mut da, dc);
            relu_backward(&mut da, &t.h[k]);
            if c.cout == c.cin {
                accumulate(&mut da, &dh);
            }
            F32.give_back([std::mem::replace(&mut dh, da)]);
        }
        // dh is now dL/dh0 (n × 96) = [d c_obs | d c_fl | d d_fl]
        let [d_obs, d_cfl, d_dfl] = split_layer0(&dh);
        let normals = box_normals.as_flattened();
        if let (
            NetBasis::Mlp { fluid, wall },
            NetBasis::Mlp {
                fluid: gf,
                wall: gw,
            },
        ) = (&self.basis, &mut grad.basis)
        {
            let (r, cfg) = (self.radius(), &self.config);
            coefficient_gradients(
                &t.wall_geometry,
                normals,
                &self.conv0_obstacle,
                &d_obs,
                &mut d_wall_coef,
            );
            coefficient_gradients(
                &t.fluid_geometry,
                &t.fluid_feats,
                &self.conv0_fluid,
                &d_cfl,
                &mut d_fluid_coef,
            );
            let x = &t.pos_pred;
            fluid.backward(&t.fluid_geometry, x, x, r, cfg, &d_fluid_coef, gf);
            wall.backward(&t.wall_geometry, box_pos, x, r, cfg, &d_wall_coef, gw);
        }
        self.conv0_obstacle.backward(
            &t.wall_geometry,
            normals,
            &d_obs,
            &mut grad.conv0_obstacle,
            false,
            self.precision,
            Some(&t.wall_columns),
        );
        let dc = self.conv0_fluid.backward(
            &t.fluid_geometry,
            &t.fluid_feats,
            &d_cfl,
            &mut grad.conv0_fluid,
            want_dv,
            self.precision,
            Some(&t.fluid_columns),
        );
        let mut df = self
            .dense0_fluid
            .backward(&t.fluid_feats, &d_dfl, &mut grad.dense0_fluid);
        F32.give_back([dh]);
        if !want_dv {
            F32.give_back([df]);
            return Vec::new();
        }
        accumulate_pooled(&mut df, dc);
        let dv = df.chunks_exact(4).map(|r| [r[1], r[2], r[3]]).collect();
        F32.give_back([df]);
        dv
    }
}

impl crate::train::Trainable for CConvNet {
    const ARCH: &'static str = "cconv";
    type Trace = StepTrace;

    fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)> {
        CConvNet::layers_mut(self)
    }

    fn set_precision(&mut self, precision: Precision) {
        self.precision = precision;
    }

    fn dt(&self) -> f32 {
        self.dt
    }

    fn wall_radius(&self) -> f32 {
        self.radius()
    }

    fn forward_step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &micelle_core::Walls,
        grid: &PointGrid,
        _: Option<&StepTrace>,
    ) -> crate::train::TrainStep<StepTrace> {
        let mut o = self.step(pos, vel, &walls.pos, &walls.normals, grid);
        crate::train::TrainStep {
            pos: o.pos,
            vel: o.vel,
            neighbour_counts: std::mem::take(&mut o.trace.fluid_counts),
            trace: o.trace,
        }
    }

    fn extra_loss_scale(&self, _: f64) -> f64 {
        0.0
    }

    fn extra_loss(
        &self,
        _: &StepTrace,
        _: &[[f32; 3]],
        _: &[[f32; 3]],
        _: &micelle_core::Walls,
        _: f64,
    ) -> (f64, Vec<f32>) {
        (0.0, Vec::new())
    }

    fn backward_step(
        &self,
        trace: &StepTrace,
        walls: &micelle_core::Walls,
        g_pos: &[[f32; 3]],
        _: &[f32],
        grad: &mut Self,
        want_dv: bool,
    ) -> Vec<[f32; 3]> {
        self.step_backward(trace, &walls.pos, &walls.normals, g_pos, grad, want_dv)
    }

    fn from_tensors(file: &TensorFile) -> Result<Self, LearnError> {
        CConvNet::from_tensors(file, "")
    }

    fn metadata(&self) -> std::collections::BTreeMap<String, String> {
        let s = CConvSettings {
            gravity: self.gravity,
            dt: self.dt,
            basis: self.basis.clone(),
        };
        let json = serde_json::to_string(&s).expect("plain numbers serialise");
        std::collections::BTreeMap::from([("cconv".to_owned(), json)])
    }
}
