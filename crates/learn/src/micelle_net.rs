//! The Micelle network (docs/method.md §4): particle-level obstacle conv, M-CConv layers
//! on the micelles of the step, a position head and a scale head — forward and
//! backward side by side, and its training loss (docs/method.md §5).
//!
//! ```text
//! h0 = [CConv_obs(n_B) | MConv0([1, v*]) | Dense0([1, v*])]      (96)
//! h1 = MCConv1(relu h0)                                           (64)
//! h2 = MCConv2(relu h1) + h1                                      (64)
//! Δx = MCConv3(relu h2) / 128,   scale logits = Dense(relu h2)    (3, C)
//! Δ₂ = Bundle(relu h2) / 128   (a bundled net only: the skipped frame's correction, 3)
//! ```
//!
//! Micelles come from the velocity-entropy gridding on the first frame and from the
//! scale factors predicted at the previous step afterwards (docs/method.md §6); with NN-RK2
//! (§7) one network step gives two frames. Tensor names follow the CConv model's
//! (`conv0_fluid`, `dense1`, …) plus `scale_head`, so CConv weights can start a
//! Micelle net.

use crate::bf16::Precision;
use crate::cconv::geometry::{ConvConfig, ConvGeometry, DLF_EXTENT, Radius, radius_of_extent};
use crate::cconv::op::KeptColumns;
use crate::cconv_net::{CConvNet, conv_layer, dense_layer};
use crate::error::LearnError;
use crate::layers::{
    ConvLayer, DenseLayer, Layer, accumulate, accumulate_pooled, concat_layer0, corrected_step,
    correction_backward, explicit_step, position_correction, relu, relu_backward, split_layer0,
};
use crate::mcconv::{
    K_NEAREST, MCConv, MCConvGeometry, micelle_features, micelle_features_backward,
};
use crate::pool::F32;
use crate::profile::{self, Stage};
use crate::tensors::TensorFile;
use crate::train::{LossParts, Sample, TrainStep, Trainable, cross_entropy};
use micelle_core::Walls;
use micelle_core::gridding::{
    GriddingParams, Micelles, Root, RootKind, ScaleGriddingParams, grid_by_scales,
    grid_by_velocity_entropy,
};
use micelle_core::neighbors::{PointGrid, SearchParams, count_within};
use std::collections::BTreeMap;
use std::time::Instant;

/// The Micelle network's parameters and settings.
#[derive(Clone, Debug, PartialEq)]
pub struct MicelleNet {
    /// Walls → fluid conv, particle level (3 → 32).
    pub conv0_obstacle: ConvLayer,
    /// Micelle conv of layer 0 on [1, v*] (4 → 32; its dense stream is `dense0`).
    pub conv0_fluid: ConvLayer,
    /// Dense branch of layer 0 (4 → 32).
    pub dense0: DenseLayer,
    /// M-CConv 1 (96 → 64), 2 (64 → 64), 3 (64 → 3).
    pub layers: [MCConv; 3],
    /// Scale head (64 → max_depth + 1), **(choice)** a dense layer.
    pub scale_head: DenseLayer,
    /// Gravity (m/s²).
    pub gravity: [f32; 3],
    /// Time step (s).
    pub dt: f32,
    /// Weight λ of the scale cross-entropy in the loss (docs/method.md §5, **(choice)** 1).
    pub lambda: f32,
    /// Gridding of the first frame and of training steps and labels.
    pub gridding: GriddingParams,
    /// Gridding from predicted scales.
    pub scale_gridding: ScaleGriddingParams,
    /// The octree's root: the container's cube or the fluid's (docs/method.md §2).
    pub root: RootKind,
    /// Micelles of the second training step (docs/method.md §5).
    pub train_micelles: TrainMicelles,
    /// Where layer 0's fluid conv runs (docs/method.md §4).
    pub fluid_conv0: FluidConv0,
    /// **(choice)** Filter radius (m) of layer 0's particle-level fluid conv; None:
    /// CConv's (docs/method.md §4). Compression is a near-neighbour effect, and the
    /// pairs, so the search and the geometry, grow with the radius cubed.
    pub fluid_conv0_radius: Option<f32>,
    /// Divide each micelle's conv sum by its members' total window weight
    /// (docs/method.md §3, **(choice)**; off: the paper's and CConv's plain sum,
    /// which grows with the member count).
    pub normalize_micelles: bool,
    /// Arithmetic of the conv GEMMs (not stored in the file; default f32).
    pub precision: Precision,
    /// **(choice)** The correction of NN-RK2's skipped frame, a second position
    /// output (docs/method.md §7, "Bundled"); None: NN-RK2 as it is.
    pub bundle: Option<Box<Bundle>>,
}

/// The second position output of a bundled net (docs/method.md §7): Δ₂ =
/// `head(relu h2) / 128` is added to the frame NN-RK2 extrapolates in `form`,
/// so that one call answers both frames. A zero head is NN-RK2 exactly.
#[derive(Clone, Debug, PartialEq)]
pub struct Bundle {
    /// M-CConv 64 → 3 on relu h2, beside the position head (tensors
    /// `bundle_conv`, `bundle_dense`).
    pub head: MCConv,
    /// The extrapolation it corrects.
    pub form: Rk2Form,
}

/// The frame interval of the data (50 fps).
pub const FRAME_DT: f32 = 0.02;

fn frame_dt() -> f32 {
    FRAME_DT
}

/// Model files from before the root was a setting gridded from the fluid's cube.
fn fluid_root() -> RootKind {
    RootKind::Fluid
}

/// Which micelles the second step of the training unroll runs on
/// (docs/method.md §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum TrainMicelles {
    /// The inference gridding from the scales step 1 predicted, as a rollout
    /// grids every frame after the first (the default).
    #[default]
    Predicted,
    /// The exact velocity-entropy gridding of each step (what models before the
    /// setting were trained with).
    Exact,
}

fn exact_training_micelles() -> TrainMicelles {
    TrainMicelles::Exact
}

/// Where the fluid conv of layer 0 (`conv0_fluid`, on [1, v*]) is evaluated
/// (docs/method.md §4).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum FluidConv0 {
    /// At the micelles' gravity centres, as every M-CConv layer (the paper's form).
    #[default]
    Micelle,
    /// At every particle over its fluid neighbours, as CConv's `conv0_fluid`
    /// (**(choice)**): the micelle layers see nothing of how the particles of one
    /// micelle sit relative to each other, so without it no feature tells a
    /// particle that its neighbours are too close (docs/training/compression.md).
    Particle,
}

/// The settings of a Micelle net kept in its model file's `micelle` metadata.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MicelleSettings {
    /// Exact gridding (docs/method.md §2).
    pub gridding: GriddingParams,
    /// Inference gridding (docs/method.md §6).
    pub scale_gridding: ScaleGriddingParams,
    /// Scale-loss weight λ.
    pub lambda: f32,
    /// Gravity centres interpolated per particle.
    pub k_nearest: usize,
    /// Filter radius of a micelle.
    pub micelle_radius: String,
    /// Kind of scale head.
    pub scale_head: String,
    /// Micelles used in training steps, in words.
    pub training_micelles: String,
    /// Micelles of the second training step.
    #[serde(default = "exact_training_micelles")]
    pub train_micelles: TrainMicelles,
    /// Time step of one network step (s): 0.02, or 0.04 for a stride-2 model.
    #[serde(default = "frame_dt")]
    pub dt: f32,
    /// Where layer 0's fluid conv runs (files from before the setting: at the
    /// micelles).
    #[serde(default)]
    pub fluid_conv0: FluidConv0,
    /// Radius of layer 0's particle-level fluid conv (m; files without it: CConv's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fluid_conv0_radius: Option<f32>,
    /// Micelle sums normalised by their window weight (files from before the
    /// setting: plain sums).
    #[serde(default)]
    pub normalize_micelles: bool,
    /// The octree's root.
    #[serde(default = "fluid_root")]
    pub root: RootKind,
    /// The NN-RK2 form a bundled net's second output corrects (files without
    /// it: no second output).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bundle: Option<Rk2Form>,
}

/// Where a step's time goes (s).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MicelleStageSeconds {
    /// Gridding into micelles.
    pub gridding: f64,
    /// Wall search, conv and interpolation geometry.
    pub geometry: f64,
    /// Convolutions and dense layers (the two parts below and the rest: dense
    /// branch of layer 0, scale head, corrected step).
    pub network: f64,
    /// Of `network`: the particle-level walls → fluid conv.
    pub obstacle_conv: f64,
    /// Of `network`: the four M-CConv layers (conv at the centres,
    /// interpolation, dense stream).
    pub micelle_layers: f64,
}

impl std::ops::AddAssign for MicelleStageSeconds {
    fn add_assign(&mut self, o: MicelleStageSeconds) {
        self.gridding += o.gridding;
        self.geometry += o.geometry;
        self.network += o.network;
        self.obstacle_conv += o.obstacle_conv;
        self.micelle_layers += o.micelle_layers;
    }
}

/// What a step keeps for its backward pass.
#[derive(Clone, Debug, Default)]
pub struct MicelleTrace {
    /// x* of the explicit step.
    pub pos_pred: Vec<[f32; 3]>,
    /// [1, v*] (n × 4).
    pub fluid_feats: Vec<f32>,
    /// h0 (n × 96), h1, h2 (n × 64).
    pub h: [Vec<f32>; 3],
    /// Scale logits (n × classes).
    pub logits: Vec<f32>,
    /// Micelle conv geometry.
    pub micelle_geometry: MCConvGeometry,
    /// Fluid → fluid conv geometry of layer 0 ([`FluidConv0::Particle`] only).
    pub fluid_geometry: Option<ConvGeometry>,
    /// Walls → fluid conv geometry.
    pub wall_geometry: ConvGeometry,
    /// The walls conv's columns, for its kernel gradient.
    pub wall_columns: KeptColumns,
    /// Layer 0's fluid conv's columns ([`FluidConv0::Particle`]; else empty).
    pub fluid_columns: KeptColumns,
}

/// A step's activations go back to the pool for the next step's (megabytes
/// each: fresh ones cost page faults and the kernel's zeroing).
impl Drop for MicelleTrace {
    fn drop(&mut self) {
        use std::mem::take;
        let [h0, h1, h2] = take(&mut self.h);
        F32.give_back([
            take(&mut self.fluid_feats),
            take(&mut self.logits),
            h0,
            h1,
            h2,
        ]);
    }
}

/// What [`MicelleNet::forward`] computes: h0, h1, h2, h3 (= 128 Δx), logits.
#[derive(Clone, Debug, Default)]
pub struct MicelleForward {
    /// h0 (n × 96), h1, h2 (n × 64).
    pub h: [Vec<f32>; 3],
    /// Position head (n × 3).
    pub h3: Vec<f32>,
    /// The bundled second output, 128 Δ₂ (n × 3; empty without a bundle).
    pub h3b: Vec<f32>,
    /// Scale logits (n × classes).
    pub logits: Vec<f32>,
    /// The walls conv's columns, for its kernel gradient.
    pub wall_columns: KeptColumns,
    /// Layer 0's fluid conv's columns ([`FluidConv0::Particle`]; else empty).
    pub fluid_columns: KeptColumns,
    /// Seconds in the obstacle conv and in the M-CConv layers.
    pub seconds: (f64, f64),
}

/// Output of one Micelle-net step.
#[derive(Clone, Debug, Default)]
pub struct MicelleStep {
    /// x^{n+1}.
    pub pos: Vec<[f32; 3]>,
    /// v^{n+1}.
    pub vel: Vec<[f32; 3]>,
    /// A bundled net's correction Δ₂ of the skipped frame n+2 (empty without).
    pub delta2: Vec<[f32; 3]>,
    /// Predicted scale factor of each particle (argmax of the scale logits).
    pub scales: Vec<u8>,
    /// The micelles used.
    pub micelles: Micelles,
    /// Stage timings.
    pub seconds: MicelleStageSeconds,
    /// Intermediates for training.
    pub trace: MicelleTrace,
}

impl MicelleNet {
    /// Random weights (docs/cconv_spec.md §1.4's initialisation) with the defaults of docs/method.md.
    pub fn init(seed: u64) -> MicelleNet {
        MicelleNet::from_cconv(&CConvNet::init(seed), seed)
    }

    /// A Micelle net whose shared layers start from a CConv network's weights (the
    /// shapes agree layer by layer) and whose scale head is Glorot-initialised.
    pub fn from_cconv(c: &CConvNet, seed: u64) -> MicelleNet {
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x5CA1E);
        let gridding = GriddingParams::default();
        let layer = |k: usize| MCConv {
            conv: c.convs[k].clone(),
            dense: c.denses[k].clone(),
        };
        MicelleNet {
            conv0_obstacle: c.conv0_obstacle.clone(),
            conv0_fluid: c.conv0_fluid.clone(),
            dense0: c.dense0_fluid.clone(),
            layers: [layer(0), layer(1), layer(2)],
            scale_head: DenseLayer::glorot(64, gridding.max_depth as usize + 1, &mut rng),
            gravity: c.gravity,
            dt: c.dt,
            lambda: 1.0,
            gridding,
            scale_gridding: ScaleGriddingParams::default(),
            root: RootKind::default(),
            train_micelles: TrainMicelles::default(),
            fluid_conv0: FluidConv0::default(),
            fluid_conv0_radius: None,
            normalize_micelles: false,
            precision: Precision::F32,
            bundle: None,
        }
    }

    /// The same net with a zero second output correcting NN-RK2 in `form`: it
    /// makes NN-RK2's frames bit for bit until training moves it.
    pub fn with_bundle(mut self, form: Rk2Form) -> MicelleNet {
        // The position head's shapes (64 → 3), every parameter 0.
        let mut head = self.layers[2].clone();
        for p in [
            &mut head.conv.kernel,
            &mut head.conv.bias,
            &mut head.dense.weight,
            &mut head.dense.bias,
        ] {
            p.fill(0.0);
        }
        self.bundle = Some(Box::new(Bundle { head, form }));
        self
    }

    /// Radius of the walls → fluid search (m): CConv's, as the obstacle conv is
    /// CConv's.
    pub fn radius(&self) -> f32 {
        radius_of_extent(DLF_EXTENT)
    }

    /// Output frames (1/50 s) one network step spans: 1, or 2 for a model
    /// trained with `--stride 2` (dt = 0.04 s).
    pub fn frames_per_step(&self) -> usize {
        ((self.dt / FRAME_DT).round() as usize).max(1)
    }

    /// The settings recorded in a model file.
    pub fn settings(&self) -> MicelleSettings {
        MicelleSettings {
            gridding: self.gridding,
            scale_gridding: self.scale_gridding,
            lambda: self.lambda,
            k_nearest: K_NEAREST,
            micelle_radius: "half-diagonal of the micelle's cell".into(),
            scale_head: "dense 64 -> max_depth + 1".into(),
            training_micelles: match self.train_micelles {
                TrainMicelles::Exact => "velocity-entropy gridding of each step's (x*, v*); labels from the ground truth of the predicted frame",
                TrainMicelles::Predicted => "step 1: velocity-entropy gridding of its (x*, v*); step 2: the gridding of step 1's predicted scales; labels from the ground truth of the predicted frame",
            }
            .into(),
            train_micelles: self.train_micelles,
            dt: self.dt,
            root: self.root,
            fluid_conv0: self.fluid_conv0,
            fluid_conv0_radius: self.fluid_conv0_radius,
            normalize_micelles: self.normalize_micelles,
            bundle: self.bundle.as_ref().map(|b| b.form),
        }
    }

    /// Loads a Micelle model file: the CConv-named layers, `scale_head`, and the
    /// settings in its `micelle` metadata.
    pub fn from_file(file: &TensorFile) -> Result<MicelleNet, LearnError> {
        let settings: MicelleSettings = match file.metadata.get("micelle") {
            Some(m) => serde_json::from_str(m)
                .map_err(|e| LearnError::Metadata(format!("metadata \"micelle\": {e}")))?,
            None => {
                return Err(LearnError::Metadata(
                    "no \"micelle\" metadata: not a Micelle model file".into(),
                ));
            }
        };
        let base = CConvNet::from_tensors(file, "")?;
        let classes = settings.gridding.max_depth as usize + 1;
        let w = file.get("scale_head.weight", &[classes, 64])?;
        let b = file.get("scale_head.bias", &[classes])?;
        let mut net = MicelleNet::from_cconv(&base, 0);
        net.scale_head = DenseLayer {
            weight: w.data.clone(),
            bias: b.data.clone(),
            cin: 64,
            cout: classes,
        };
        net.lambda = settings.lambda;
        net.dt = settings.dt;
        net.gridding = settings.gridding;
        net.scale_gridding = settings.scale_gridding;
        net.root = settings.root;
        net.train_micelles = settings.train_micelles;
        net.fluid_conv0 = settings.fluid_conv0;
        net.fluid_conv0_radius = settings.fluid_conv0_radius;
        net.normalize_micelles = settings.normalize_micelles;
        if let Some(form) = settings.bundle {
            net.bundle = Some(Box::new(Bundle {
                head: MCConv {
                    conv: conv_layer(file, "bundle_conv", 64, 3)?,
                    dense: dense_layer(file, "bundle_dense", 64, 3)?,
                },
                form,
            }));
        }
        Ok(net)
    }

    /// One step from (x, v); `scales` are the previous step's predictions (None on
    /// the first frame and in training: exact velocity-entropy gridding of (x*, v*)).
    pub fn step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
        walls: &PointGrid,
        scales: Option<&[u8]>,
    ) -> MicelleStep {
        let (dt, g) = (self.dt, self.gravity);
        let (xs, vs) = explicit_step(pos, vel, dt, g);
        let t0 = Instant::now();
        let micelles = self.grid(&xs, &vs, box_pos, scales);
        let t1 = Instant::now();
        let cfg = ConvConfig::default();
        let r = self.radius();
        let (mg, wall_geom, fluid_geom) = profile::timed(Stage::SearchGeometry, || {
            (
                MCConvGeometry::build(
                    &xs,
                    &micelles,
                    &ConvConfig {
                        normalize: self.normalize_micelles,
                        ..cfg
                    },
                ),
                ConvGeometry::from_grid(walls, box_pos, &xs, Radius::Fixed(r), &cfg),
                (self.fluid_conv0 == FluidConv0::Particle).then(|| {
                    let r0 = self.fluid_conv0_radius.unwrap_or(r);
                    ConvGeometry::build(&xs, &xs, Radius::Fixed(r0), &cfg)
                }),
            )
        });
        let t2 = Instant::now();
        let f: Vec<f32> = vs.iter().flat_map(|v| [1.0, v[0], v[1], v[2]]).collect();
        let normals = box_normals.as_flattened();
        let fw = self.forward(&mg, &wall_geom, fluid_geom.as_ref(), normals, &f);
        let classes = self.scale_head.cout;
        let scales: Vec<u8> = fw.logits.chunks_exact(classes).map(argmax).collect();
        let (new_pos, new_vel) = corrected_step(pos, &xs, &fw.h3, dt);
        let delta2 = position_correction(&fw.h3b);
        F32.give_back([fw.h3b]);
        let t3 = Instant::now();
        MicelleStep {
            pos: new_pos,
            vel: new_vel,
            delta2,
            scales,
            micelles,
            seconds: MicelleStageSeconds {
                gridding: (t1 - t0).as_secs_f64(),
                geometry: (t2 - t1).as_secs_f64(),
                network: (t3 - t2).as_secs_f64(),
                obstacle_conv: fw.seconds.0,
                micelle_layers: fw.seconds.1,
            },
            trace: MicelleTrace {
                pos_pred: xs,
                fluid_feats: f,
                h: fw.h,
                logits: fw.logits,
                micelle_geometry: mg,
                wall_geometry: wall_geom,
                fluid_geometry: fluid_geom,
                wall_columns: fw.wall_columns,
                fluid_columns: fw.fluid_columns,
            },
        }
    }

    /// The network on fixed geometry: layer 0 from the wall normals and the
    /// fluid features `f` = [1, v*] (n × 4) — its fluid conv at the particles
    /// over `fluid_geom` when given, else at the micelles — the three M-CConv
    /// layers, both heads.
    pub fn forward(
        &self,
        mg: &MCConvGeometry,
        wall_geom: &ConvGeometry,
        fluid_geom: Option<&ConvGeometry>,
        normals: &[f32],
        f: &[f32],
    ) -> MicelleForward {
        let n = mg.n_particles();
        let t0 = Instant::now();
        let mut wall_columns = KeptColumns::default();
        let c_obs = self.conv0_obstacle.forward_with(
            wall_geom,
            normals,
            self.precision,
            Some(&mut wall_columns),
        );
        let t1 = Instant::now();
        let mut fluid_columns = KeptColumns::default();
        let c_fl = match fluid_geom {
            Some(g) => {
                let keep = Some(&mut fluid_columns);
                self.conv0_fluid.forward_with(g, f, self.precision, keep)
            }
            None => micelle_features(&self.conv0_fluid, mg, f, self.precision),
        };
        let t2 = Instant::now();
        let mut d_fl = F32.take(n * 32, false);
        self.dense0.forward(f, &mut d_fl);
        let h0 = concat_layer0(&c_obs, &c_fl, &d_fl);
        F32.give_back([c_obs, c_fl, d_fl]);
        let t3 = Instant::now();
        let a0 = relu(&h0);
        let h1 = self.layers[0].forward(mg, &a0, self.precision);
        let a1 = relu(&h1);
        let mut h2 = self.layers[1].forward(mg, &a1, self.precision);
        accumulate(&mut h2, &h1);
        let a2 = relu(&h2);
        let h3 = self.layers[2].forward(mg, &a2, self.precision);
        let h3b = match &self.bundle {
            Some(b) => b.head.forward(mg, &a2, self.precision),
            None => Vec::new(),
        };
        let t4 = Instant::now();
        let mut logits = F32.take(n * self.scale_head.cout, false);
        self.scale_head.forward(&a2, &mut logits);
        F32.give_back([a0, a1, a2]);
        MicelleForward {
            h: [h0, h1, h2],
            h3,
            h3b,
            logits,
            wall_columns,
            fluid_columns,
            seconds: ((t1 - t0).as_secs_f64(), (t2 - t1 + (t4 - t3)).as_secs_f64()),
        }
    }

    /// Backward of [`MicelleNet::forward`] for upstream dL/dh3 (n × 3), a
    /// bundled net's dL/dh3b (n × 3; empty: none) and dL/dlogits (n ×
    /// classes): accumulates the parameter gradients into `grad`
    /// and returns dL/df (n × 4), or nothing unless `want_df`; the particle
    /// convs of layer 0 from the columns their forward kept. Positions inside the convolutions
    /// and the micelles get no gradient, as in CConv (docs/cconv_spec.md §2.7).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        mg: &MCConvGeometry,
        (wall_geom, wall_columns): (&ConvGeometry, &KeptColumns),
        fluid: Option<(&ConvGeometry, &KeptColumns)>,
        normals: &[f32],
        f: &[f32],
        h: &[Vec<f32>; 3],
        (dh3, dh3b): (&[f32], &[f32]),
        g_logits: &[f32],
        grad: &mut MicelleNet,
        want_df: bool,
    ) -> Vec<f32> {
        // Heads: h3 = MCConv3(a2), h3b = Bundle(a2), logits = Dense(a2), a2 = relu h2.
        let a2 = relu(&h[2]);
        let p = self.precision;
        let mut dh2 = self.layers[2].backward(mg, &a2, dh3, &mut grad.layers[2], p);
        if let (Some(b), Some(gb)) = (&self.bundle, &mut grad.bundle)
            && !dh3b.is_empty()
        {
            let d = b.head.backward(mg, &a2, dh3b, &mut gb.head, p);
            accumulate_pooled(&mut dh2, d);
        }
        let dl = self
            .scale_head
            .backward(&a2, g_logits, &mut grad.scale_head);
        accumulate_pooled(&mut dh2, dl);
        relu_backward(&mut dh2, &h[2]);
        // h2 = MCConv2(relu h1) + h1
        let a1 = relu(&h[1]);
        let mut dh1 = self.layers[1].backward(mg, &a1, &dh2, &mut grad.layers[1], p);
        relu_backward(&mut dh1, &h[1]);
        accumulate(&mut dh1, &dh2);
        // h1 = MCConv1(relu h0)
        let a0 = relu(&h[0]);
        let mut dh0 = self.layers[0].backward(mg, &a0, &dh1, &mut grad.layers[0], p);
        relu_backward(&mut dh0, &h[0]);
        let [d_obs, d_cfl, d_dfl] = split_layer0(&dh0);
        F32.give_back([a0, a1, a2, dh0, dh1, dh2]);
        self.conv0_obstacle.backward(
            wall_geom,
            normals,
            &d_obs,
            &mut grad.conv0_obstacle,
            false,
            p,
            Some(wall_columns),
        );
        let cfl = &mut grad.conv0_fluid;
        let mut df = match fluid {
            Some((g, kept)) => self
                .conv0_fluid
                .backward(g, f, &d_cfl, cfl, want_df, p, Some(kept)),
            None => micelle_features_backward(&self.conv0_fluid, mg, f, &d_cfl, cfl, want_df, p),
        };
        let d_dense = self.dense0.backward(f, &d_dfl, &mut grad.dense0);
        if want_df {
            accumulate(&mut df, &d_dense);
        }
        F32.give_back([d_dense]);
        df
    }

    /// Backward pass of one step: given dL/dx_out (n × 3), a bundled net's
    /// dL/dΔ₂ (n × 3; empty: none) and dL/dlogits accumulates the parameter
    /// gradients into `grad` and returns dL/dv* (n × 3) (nothing unless
    /// `want_dv`).
    #[allow(clippy::too_many_arguments)]
    pub fn step_backward(
        &self,
        out: &MicelleStep,
        box_normals: &[[f32; 3]],
        g_out: &[[f32; 3]],
        g_delta2: &[[f32; 3]],
        g_logits: &[f32],
        grad: &mut MicelleNet,
        want_dv: bool,
    ) -> Vec<[f32; 3]> {
        let t = &out.trace;
        let dh3 = correction_backward(g_out);
        let dh3b = correction_backward(g_delta2);
        let normals = box_normals.as_flattened();
        let df = self.backward(
            &t.micelle_geometry,
            (&t.wall_geometry, &t.wall_columns),
            t.fluid_geometry.as_ref().map(|g| (g, &t.fluid_columns)),
            normals,
            &t.fluid_feats,
            &t.h,
            (&dh3, &dh3b),
            g_logits,
            grad,
            want_dv,
        );
        let dv = df.chunks_exact(4).map(|r| [r[1], r[2], r[3]]).collect();
        F32.give_back([df]);
        dv
    }

    /// The loss weights of docs/cconv_spec.md §3.3: fluid neighbours of each particle at x*
    /// within the CConv radius (self excluded), by the ordinary radius search —
    /// only training needs it (docs/method.md §4).
    fn fluid_counts(pos_pred: &[[f32; 3]]) -> Vec<f32> {
        profile::timed(Stage::SearchGeometry, || {
            count_within(
                pos_pred,
                SearchParams::new(radius_of_extent(DLF_EXTENT)).ignore_query_point(true),
            )
            .into_iter()
            .map(|c| c as f32)
            .collect()
        })
    }

    /// The micelles of a step's (x*, v*) in the container of wall particles
    /// `walls`: by `scales` (docs/method.md §6) or, without, by velocity entropy
    /// (§2).
    fn grid(
        &self,
        xs: &[[f32; 3]],
        vs: &[[f32; 3]],
        walls: &[[f32; 3]],
        scales: Option<&[u8]>,
    ) -> Micelles {
        let root = Root::new(self.root, walls);
        profile::timed(Stage::Gridding, || match scales {
            Some(s) => grid_by_scales(xs, s, &self.scale_gridding, root),
            None => grid_by_velocity_entropy(xs, vs, &self.gridding, root),
        })
    }

    /// The micelles a step from (x, v) runs on: [`MicelleNet::grid`] of its
    /// explicit step.
    pub fn micelles(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &[[f32; 3]],
        scales: Option<&[u8]>,
    ) -> Micelles {
        let (xs, vs) = explicit_step(pos, vel, self.dt, self.gravity);
        self.grid(&xs, &vs, walls, scales)
    }

    /// Scale labels of a ground-truth frame in a container with wall particles
    /// `walls`: the leaf depths of the exact gridding of its own (x*, v*)
    /// (docs/method.md §5).
    pub fn labels(&self, pos: &[[f32; 3]], vel: &[[f32; 3]], walls: &[[f32; 3]]) -> Vec<u8> {
        self.micelles(pos, vel, walls, None).label
    }
}

impl Trainable for MicelleNet {
    const ARCH: &'static str = "micelle";
    type Trace = MicelleStep;

    fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)> {
        let mut out = vec![
            ("conv0_fluid".to_owned(), Layer::Conv(&mut self.conv0_fluid)),
            (
                "conv0_obstacle".to_owned(),
                Layer::Conv(&mut self.conv0_obstacle),
            ),
            ("dense0_fluid".to_owned(), Layer::Dense(&mut self.dense0)),
        ];
        for (k, l) in self.layers.iter_mut().enumerate() {
            out.push((format!("conv{}", k + 1), Layer::Conv(&mut l.conv)));
            out.push((format!("dense{}", k + 1), Layer::Dense(&mut l.dense)));
        }
        out.push(("scale_head".to_owned(), Layer::Dense(&mut self.scale_head)));
        if let Some(b) = &mut self.bundle {
            out.push(("bundle_conv".to_owned(), Layer::Conv(&mut b.head.conv)));
            out.push(("bundle_dense".to_owned(), Layer::Dense(&mut b.head.dense)));
        }
        out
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

    /// A step on the exact gridding of its own (x*, v*), or after a first step
    /// on the gridding of that step's predicted scales (docs/method.md §5); the
    /// loss weights by the ordinary radius search.
    fn forward_step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &Walls,
        grid: &PointGrid,
        prev: Option<&MicelleStep>,
    ) -> TrainStep<MicelleStep> {
        let scales = match (self.train_micelles, prev) {
            (TrainMicelles::Predicted, Some(p)) => Some(&p.scales[..]),
            _ => None,
        };
        let mut o = self.step(pos, vel, &walls.pos, &walls.normals, grid, scales);
        TrainStep {
            pos: std::mem::take(&mut o.pos),
            vel: std::mem::take(&mut o.vel),
            neighbour_counts: Self::fluid_counts(&o.trace.pos_pred),
            trace: o,
        }
    }

    fn extra_loss_scale(&self, weight: f64) -> f64 {
        weight * self.lambda as f64 * 0.5
    }

    /// Four frames for a bundled net (two calls of two frames), else two.
    fn unroll_frames(&self) -> usize {
        if self.bundle.is_some() { 4 } else { 2 }
    }

    /// A bundled net trains in the loop it runs in ([`crate::bundle::bundled_loss`]).
    fn sample_loss(&self, s: &Sample, weight: f64, grad: &mut Self) -> LossParts {
        match self.bundle {
            Some(_) => crate::bundle::bundled_loss(self, s, weight, grad),
            None => crate::train::two_step_loss(self, s, weight, grad),
        }
    }

    /// The scale cross-entropy against the labels of the predicted frame's
    /// ground truth (docs/method.md §5).
    fn extra_loss(
        &self,
        trace: &MicelleStep,
        gt_pos: &[[f32; 3]],
        gt_vel: &[[f32; 3]],
        walls: &Walls,
        scale: f64,
    ) -> (f64, Vec<f32>) {
        cross_entropy(
            &trace.trace.logits,
            &self.labels(gt_pos, gt_vel, &walls.pos),
            self.scale_head.cout,
            scale,
        )
    }

    fn backward_step(
        &self,
        trace: &MicelleStep,
        walls: &Walls,
        g_pos: &[[f32; 3]],
        g_extra: &[f32],
        grad: &mut Self,
        want_dv: bool,
    ) -> Vec<[f32; 3]> {
        self.step_backward(trace, &walls.normals, g_pos, &[], g_extra, grad, want_dv)
    }

    fn from_tensors(file: &TensorFile) -> Result<Self, LearnError> {
        MicelleNet::from_file(file)
    }

    fn metadata(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert(
            "micelle".to_owned(),
            serde_json::to_string(&self.settings()).unwrap_or_default(),
        );
        m
    }
}

fn argmax(l: &[f32]) -> u8 {
    l.iter()
        .enumerate()
        .fold((0usize, f32::NEG_INFINITY), |b, (k, &v)| {
            if v > b.1 { (k, v) } else { b }
        })
        .0 as u8
}

/// How NN-RK2 makes the frame without a network call (docs/method.md §7).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Rk2Form {
    /// `x^{n+2} = 2 x^{n+1} − x^n + g dt²`, `v^{n+2} = v^{n+1} + g dt`: the
    /// known external acceleration is not dropped, so free flight is exact
    /// (the default).
    #[default]
    Gravity,
    /// The paper's `x^{n+2} = 2 x^{n+1} − x^n`, `v^{n+2} = v^{n+1}`: every
    /// skipped frame loses g dt² and g dt (free fall at about g/2).
    Paper,
    /// **(choice)** The network's own last acceleration, `a = (v^{n+1} − v^n) /
    /// dt`: `v^{n+2} = v^{n+1} + a dt`, `x^{n+2} = x^{n+1} + v^{n+2} dt`. In free
    /// flight `a = g` (the gravity form's frame); at rest `a = 0`, where the
    /// gravity form pushes the fluid down by g dt² with no pressure to answer it.
    Acceleration,
}

/// NN-RK2 (docs/method.md §7): from frames n (`prev`: positions, `prev_vel`:
/// velocities) and n+1 (`pos`, `vel`), the frame n+2 without a network call,
/// in `form`, with gravity `g` and frame interval `dt`.
pub fn nn_rk2(
    (prev, prev_vel): (&[[f32; 3]], &[[f32; 3]]),
    pos: &[[f32; 3]],
    vel: &[[f32; 3]],
    form: Rk2Form,
    g: [f32; 3],
    dt: f32,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let g = match form {
        Rk2Form::Gravity => g,
        Rk2Form::Paper => [0.0; 3],
        Rk2Form::Acceleration => {
            let v2: Vec<[f32; 3]> = vel
                .iter()
                .zip(prev_vel)
                .map(|(v1, v0)| std::array::from_fn(|k| 2.0 * v1[k] - v0[k]))
                .collect();
            let x2 = pos
                .iter()
                .zip(&v2)
                .map(|(x1, v)| std::array::from_fn(|k| x1[k] + dt * v[k]))
                .collect();
            return (x2, v2);
        }
    };
    (
        pos.iter()
            .zip(prev)
            .map(|(x1, x0)| std::array::from_fn(|k| 2.0 * x1[k] - x0[k] + g[k] * dt * dt))
            .collect(),
        vel.iter()
            .map(|v| std::array::from_fn(|k| v[k] + g[k] * dt))
            .collect(),
    )
}

/// Positions and velocities of one frame.
pub type Frame = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// The state a Micelle-net rollout carries between frames: the scale factors
/// predicted by the last network call and, with NN-RK2, the frame before it.
#[derive(Clone, Debug, Default)]
pub struct MicelleRollout {
    /// Scales predicted at the last network call (None before the first).
    pub scales: Option<Vec<u8>>,
    /// x^n and v^n of the last network call while its NN-RK2 frame is still
    /// due, with a bundled net's correction Δ₂ of that frame (docs/method.md
    /// §7; empty without a bundle).
    pub rk2_from: Option<(Frame, Vec<[f32; 3]>)>,
    /// A model with dt = 2/50 s ("Euler 2Δt"): the frame its last call made,
    /// due after the interpolated frame in between.
    pub stride_next: Option<Frame>,
}

/// A Micelle net used as a simulator, with or without NN-RK2.
#[derive(Debug)]
pub struct MicelleSolver {
    /// The network.
    pub net: MicelleNet,
    /// Two frames per network call (docs/method.md §7).
    pub rk2: bool,
    /// The extrapolation of the frame without a call.
    pub rk2_form: Rk2Form,
    /// Grid every network call by velocity entropy (docs/method.md §2) instead of by the
    /// predicted scales (docs/method.md §6): slower, and what the network saw in training.
    pub exact_gridding: bool,
    /// Statistics of the micelles of every network call so far.
    pub stats: std::sync::Mutex<MicelleStats>,
}

/// Micelle statistics over network calls (docs/method.md §8).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct MicelleStats {
    /// Network calls.
    pub calls: usize,
    /// Micelles summed over calls.
    pub micelles: usize,
    /// Particles summed over calls.
    pub particles: usize,
    /// Micelles per depth summed over calls.
    pub depth_histogram: Vec<usize>,
}

impl MicelleStats {
    /// Adds one call's micelles.
    pub fn add(&mut self, m: &Micelles) {
        self.calls += 1;
        self.micelles += m.len();
        self.particles += m.order.len();
        let h = m.depth_histogram();
        if self.depth_histogram.len() < h.len() {
            self.depth_histogram.resize(h.len(), 0);
        }
        for (a, b) in self.depth_histogram.iter_mut().zip(&h) {
            *a += b;
        }
    }

    /// Adds the calls of `other` (statistics of several rollouts).
    pub fn merge(&mut self, other: &MicelleStats) {
        self.calls += other.calls;
        self.micelles += other.micelles;
        self.particles += other.particles;
        if self.depth_histogram.len() < other.depth_histogram.len() {
            self.depth_histogram.resize(other.depth_histogram.len(), 0);
        }
        for (a, b) in self.depth_histogram.iter_mut().zip(&other.depth_histogram) {
            *a += b;
        }
    }

    /// Mean micelles per call.
    pub fn mean_micelles(&self) -> f64 {
        self.micelles as f64 / self.calls.max(1) as f64
    }

    /// Mean particles per micelle.
    pub fn mean_size(&self) -> f64 {
        self.particles as f64 / self.micelles.max(1) as f64
    }
}

impl MicelleSolver {
    /// The extrapolation of the frame without a call: a bundled net's own form
    /// (its second output corrects that one), else `rk2_form`.
    pub fn rk2_form(&self) -> Rk2Form {
        self.net.bundle.as_ref().map_or(self.rk2_form, |b| b.form)
    }

    /// A solver with empty statistics.
    pub fn new(net: MicelleNet, rk2: bool) -> MicelleSolver {
        MicelleSolver {
            net,
            rk2,
            rk2_form: Rk2Form::default(),
            exact_gridding: false,
            stats: Default::default(),
        }
    }

    /// Advances one 1/50 s frame: a network step, or with NN-RK2 every other frame
    /// the extrapolation [`nn_rk2`]. Returns the new state and,
    /// when the network ran, its step (micelles, scales, timings).
    #[allow(clippy::too_many_arguments)]
    pub fn advance(
        &self,
        walls: &PointGrid,
        state: &mut MicelleRollout,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Option<MicelleStep>) {
        // Particles emitted since the last network call void the carried state:
        // then the network runs, on the exact gridding.
        if let Some(((x0, v0), delta2)) = state.rk2_from.take()
            && x0.len() == pos.len()
        {
            let (x, v) = crate::bundle::skipped_frame(
                (&x0, &v0),
                (pos, vel),
                &delta2,
                self.rk2_form(),
                self.net.gravity,
                FRAME_DT,
            );
            return (x, v, None);
        }
        if let Some((x2, v2)) = state.stride_next.take()
            && x2.len() == pos.len()
        {
            return (x2, v2, None);
        }
        let scales = state
            .scales
            .as_deref()
            .filter(|s| s.len() == pos.len() && !self.exact_gridding);
        let mut out = self.net.step(pos, vel, box_pos, box_normals, walls, scales);
        state.scales = Some(std::mem::take(&mut out.scales));
        if let Ok(mut st) = self.stats.lock() {
            st.add(&out.micelles);
        }
        if self.rk2 {
            let delta2 = std::mem::take(&mut out.delta2);
            state.rk2_from = Some(((pos.to_vec(), vel.to_vec()), delta2));
        }
        let (x, v) = (std::mem::take(&mut out.pos), std::mem::take(&mut out.vel));
        if self.net.frames_per_step() == 2 {
            // The call made frame n+2; frame n+1 is the midpoint, moving at the
            // call's velocity.
            let mid: Vec<[f32; 3]> = pos
                .iter()
                .zip(&x)
                .map(|(a, b)| std::array::from_fn(|k| 0.5 * (a[k] + b[k])))
                .collect();
            state.stride_next = Some((x, v.clone()));
            return (mid, v, Some(out));
        }
        (x, v, Some(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::Sample;

    #[test]
    fn forward_is_finite_and_uses_predicted_scales_after_the_first_frame() {
        let net = MicelleNet::init(1);
        let pos: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                let (x, z, y) = (i % 16, (i / 16) % 16, i / 256);
                [
                    -0.4 + 0.05 * x as f32,
                    0.1 + 0.05 * y as f32,
                    -0.4 + 0.05 * z as f32,
                ]
            })
            .collect();
        let vel: Vec<[f32; 3]> = pos.iter().map(|p| [p[1], 0.0, -p[0]]).collect();
        let walls: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                [
                    -1.0 + 0.1 * (i % 20) as f32,
                    0.0,
                    -1.0 + 0.1 * (i / 20) as f32,
                ]
            })
            .collect();
        let normals = vec![[0.0, 1.0, 0.0]; walls.len()];
        let grid = PointGrid::new(&walls, 0.1125);
        let s1 = net.step(&pos, &vel, &walls, &normals, &grid, None);
        assert!(s1.pos.iter().flatten().all(|c| c.is_finite()));
        assert!(s1.micelles.len() > 10 && s1.micelles.len() < pos.len());
        assert!(s1.scales.iter().all(|&s| s <= net.gridding.max_depth));
        let s2 = net.step(&s1.pos, &s1.vel, &walls, &normals, &grid, Some(&s1.scales));
        assert_eq!(s2.pos.len(), pos.len());
        let (x3, v3) = nn_rk2(
            (&s1.pos, &s1.vel),
            &s2.pos,
            &s2.vel,
            Rk2Form::Paper,
            net.gravity,
            0.02,
        );
        for i in 0..pos.len() {
            for k in 0..3 {
                approx::assert_abs_diff_eq!(
                    x3[i][k] - s2.pos[i][k],
                    s2.pos[i][k] - s1.pos[i][k],
                    epsilon = 1e-5
                );
            }
        }
        assert_eq!(v3, s2.vel);
    }

    /// Free flight under gravity: semi-implicit Euler frames n, n+1 and the
    /// NN-RK2 frame n+2. With gravity the extrapolation is the next Euler frame;
    /// the paper's form falls g dt² short and keeps the velocity.
    #[test]
    fn nn_rk2_with_gravity_continues_free_flight_and_the_paper_form_does_not() {
        let (g, dt) = ([0.0, -9.81, 0.0], 0.02f32);
        let euler = |x: [f32; 3], v: [f32; 3]| {
            let v1: [f32; 3] = std::array::from_fn(|k| v[k] + g[k] * dt);
            (std::array::from_fn::<f32, 3, _>(|k| x[k] + dt * v1[k]), v1)
        };
        let (x0, v0) = ([0.1, 2.0, -0.3], [0.5, 1.0, 0.0]);
        let (x1, v1) = euler(x0, v0);
        let (x2, v2) = euler(x1, v1);
        // The acceleration form reads the network's last acceleration: g here.
        for form in [Rk2Form::Gravity, Rk2Form::Acceleration] {
            let (x, v) = nn_rk2((&[x0], &[v0]), &[x1], &[v1], form, g, dt);
            for k in 0..3 {
                approx::assert_abs_diff_eq!(x[0][k], x2[k], epsilon = 1e-5);
                approx::assert_abs_diff_eq!(v[0][k], v2[k], epsilon = 1e-5);
            }
        }
        let (xp, vp) = nn_rk2((&[x0], &[v0]), &[x1], &[v1], Rk2Form::Paper, g, dt);
        approx::assert_abs_diff_eq!(x2[1] - xp[0][1], -9.81 * dt * dt, epsilon = 1e-6);
        assert_eq!(vp[0], v1);
        // At rest only the gravity form moves: it pushes the fluid down by g dt².
        let rest = [0.0, 0.05, 0.0];
        let (xg, _) = nn_rk2(
            (&[rest], &[[0.0; 3]]),
            &[rest],
            &[[0.0; 3]],
            Rk2Form::Gravity,
            g,
            dt,
        );
        approx::assert_abs_diff_eq!(xg[0][1] - rest[1], -9.81 * dt * dt, epsilon = 1e-6);
        for form in [Rk2Form::Paper, Rk2Form::Acceleration] {
            let (x, v) = nn_rk2((&[rest], &[[0.0; 3]]), &[rest], &[[0.0; 3]], form, g, dt);
            assert_eq!((x[0], v[0]), (rest, [0.0; 3]));
        }
    }

    /// A small block falling towards a floor, with walls in reach of its bottom.
    fn falling_block() -> Sample {
        let pos: Vec<[f32; 3]> = (0..600)
            .map(|i| {
                let (x, z, y) = (i % 10, (i / 10) % 10, i / 100);
                [
                    -0.25 + 0.05 * x as f32 + 0.003 * (i % 7) as f32,
                    0.06 + 0.05 * y as f32,
                    -0.25 + 0.05 * z as f32,
                ]
            })
            .collect();
        let vel: Vec<[f32; 3]> = pos
            .iter()
            .map(|p| [0.5 * p[2], -0.3 - p[1], -0.5 * p[0]])
            .collect();
        let step = |p: &[[f32; 3]], dy: f32| -> Vec<[f32; 3]> {
            p.iter().map(|q| [q[0], q[1] - dy, q[2]]).collect()
        };
        let box_pos: Vec<[f32; 3]> = (0..900)
            .map(|i| {
                [
                    -0.6 + 0.04 * (i % 30) as f32,
                    0.0,
                    -0.6 + 0.04 * (i / 30) as f32,
                ]
            })
            .collect();
        Sample {
            pos1: step(&pos, 0.01),
            pos2: step(&pos, 0.025),
            vel1: vel.clone(),
            vel2: vel.clone(),
            later: [0.045, 0.07].map(|dy| (step(&pos, dy), vel.clone())).into(),
            pos0: pos,
            vel0: vel,
            walls: Walls {
                normals: vec![[0.0, 1.0, 0.0]; box_pos.len()],
                pos: box_pos,
            },
        }
    }

    /// The walls' grid and the network's step from the sample's first frame.
    fn first_step(net: &MicelleNet, s: &Sample) -> (PointGrid, MicelleStep) {
        let grid = s.walls.grid(net.radius());
        let step = net.step(
            &s.pos0,
            &s.vel0,
            &s.walls.pos,
            &s.walls.normals,
            &grid,
            None,
        );
        (grid, step)
    }

    #[test]
    fn layer_0s_radius_bounds_its_neighbours_and_cconvs_radius_is_the_default() {
        let mut net = MicelleNet::init(4);
        net.fluid_conv0 = FluidConv0::Particle;
        let s = falling_block();
        let (_, default) = first_step(&net, &s);
        net.fluid_conv0_radius = Some(net.radius());
        let (_, same) = first_step(&net, &s);
        assert_eq!((default.pos, default.vel), (same.pos, same.vel));
        let r0 = 0.06;
        net.fluid_conv0_radius = Some(r0);
        let (_, small) = first_step(&net, &s);
        let xs = &small.trace.pos_pred;
        let counts = small.trace.fluid_geometry.as_ref().unwrap().counts();
        for (i, c) in counts.iter().enumerate() {
            let brute = xs
                .iter()
                .filter(|y| {
                    let d2: f32 = (0..3).map(|a| (y[a] - xs[i][a]).powi(2)).sum();
                    d2 < r0 * r0
                })
                .count();
            // CConv's layer-0 fluid conv leaves the particle itself out.
            assert_eq!(*c as usize, brute - 1, "particle {i}");
        }
        let full = same.trace.fluid_geometry.as_ref().unwrap().counts();
        assert!(counts.iter().sum::<f32>() < 0.5 * full.iter().sum::<f32>());
    }

    #[test]
    fn backward_matches_finite_differences_on_fixed_geometry() {
        backward_matches_finite_differences(FluidConv0::Micelle);
    }

    #[test]
    fn backward_with_the_particle_level_fluid_conv_and_normalised_sums_matches_finite_differences()
    {
        backward_matches_finite_differences(FluidConv0::Particle);
    }

    /// The options `fluid_conv0` and, with the particle-level conv, normalised
    /// micelle sums and a bundled second output (its head random, not zero).
    fn backward_matches_finite_differences(fluid_conv0: FluidConv0) {
        let mut net = MicelleNet::init(3);
        if fluid_conv0 == FluidConv0::Particle {
            net = net.with_bundle(Rk2Form::Gravity);
            let b = net.bundle.as_mut().unwrap();
            b.head = net.layers[2].clone();
        }
        net.fluid_conv0 = fluid_conv0;
        net.normalize_micelles = fluid_conv0 == FluidConv0::Particle;
        net.gridding.max_pts = 40;
        // Positive biases keep most pre-activations away from the ReLU kink, so
        // central differences see the same linear pieces as the gradient.
        let names: Vec<String> = net.named_params().iter().map(|p| p.0.clone()).collect();
        for (name, p) in names.iter().zip(net.params_mut()) {
            if name.ends_with(".bias") {
                p.iter_mut()
                    .enumerate()
                    .for_each(|(i, b)| *b = 0.5 + 0.01 * (i % 5) as f32);
            }
        }
        // Two layers of the block: few particles, so few ReLU kinks within a step.
        let mut s = falling_block();
        s.pos0.truncate(200);
        s.vel0.truncate(200);
        let (_, step) = first_step(&net, &s);
        let t = &step.trace;
        assert_eq!(
            t.fluid_geometry.is_some(),
            fluid_conv0 == FluidConv0::Particle
        );
        let normals = s.walls.normals.as_flattened();
        let n = s.pos0.len();
        // Upstream gradients on every 10th particle only: a small loss keeps the
        // float rounding of the central differences small.
        let sparse = |i: usize, c: usize, v: f32| if (i / c).is_multiple_of(10) { v } else { 0.0 };
        let up: Vec<f32> = (0..n * 3)
            .map(|i| sparse(i, 3, ((i * 7919) % 13) as f32 / 6.0 - 1.0))
            .collect();
        let ul: Vec<f32> = (0..n * 11)
            .map(|i| sparse(i, 11, ((i * 104_729) % 17) as f32 / 8.0 - 1.0))
            .collect();
        let ub: Vec<f32> = match net.bundle {
            Some(_) => (0..n * 3)
                .map(|i| sparse(i, 3, ((i * 6151) % 11) as f32 / 5.0 - 1.0))
                .collect(),
            None => Vec::new(),
        };
        let loss = |m: &MicelleNet, f: &[f32]| -> f64 {
            let o = m.forward(
                &t.micelle_geometry,
                &t.wall_geometry,
                t.fluid_geometry.as_ref(),
                normals,
                f,
            );
            let dot = |x: &[f32], y: &[f32]| -> f64 {
                x.iter().zip(y).map(|(a, b)| *a as f64 * *b as f64).sum()
            };
            dot(&o.h3, &up) + dot(&o.logits, &ul) + dot(&o.h3b, &ub)
        };
        let mut grad = net.zeros_like();
        let df = net.backward(
            &t.micelle_geometry,
            (&t.wall_geometry, &t.wall_columns),
            t.fluid_geometry.as_ref().map(|g| (g, &t.fluid_columns)),
            normals,
            &t.fluid_feats,
            &t.h,
            (&up, &ub),
            &ul,
            &mut grad,
            true,
        );
        let grads: Vec<Vec<f32>> = grad.named_params().iter().map(|p| p.2.to_vec()).collect();
        let check = |what: &str, an: f64, fd: f64| {
            eprintln!("{what}: analytic {an:.5e}, finite difference {fd:.5e}");
            approx::assert_relative_eq!(an, fd, max_relative = 2e-2, epsilon = 1e-2);
        };
        // In every tensor, the entry with the largest gradient (so the finite
        // difference stands well above float noise).
        let e = 1e-3f32;
        for ti in 0..grads.len() {
            let idx = (0..grads[ti].len())
                .max_by(|&a, &b| grads[ti][a].abs().total_cmp(&grads[ti][b].abs()))
                .unwrap();
            let at = |d: f32| {
                let mut m = net.clone();
                m.params_mut()[ti][idx] += d;
                loss(&m, &t.fluid_feats)
            };
            check(
                &format!("{} [{idx}]", names[ti]),
                grads[ti][idx] as f64,
                (at(e) - at(-e)) / (2.0 * e as f64),
            );
        }
        // The velocity features (dL/dv*, which carries step 2's gradient to step 1).
        for idx in [1usize, 2, 43, 402, 603] {
            let at = |d: f32| {
                let mut f = t.fluid_feats.clone();
                f[idx] += d;
                loss(&net, &f)
            };
            check(
                &format!("f[{idx}]"),
                df[idx] as f64,
                (at(e) - at(-e)) / (2.0 * e as f64),
            );
        }
    }

    #[test]
    fn skipping_the_input_gradient_changes_no_parameter_gradient() {
        // The trainer skips dL/dv* of the first unrolled step (its v* is data).
        let net = MicelleNet::init(5);
        let s = falling_block();
        let (_, o) = first_step(&net, &s);
        let g_out = vec![[0.1, -0.2, 0.3]; o.pos.len()];
        let g_logits = vec![0.01; o.trace.logits.len()];
        let (mut with, mut without) = (net.zeros_like(), net.zeros_like());
        let normals = &s.walls.normals;
        let dv = net.step_backward(&o, normals, &g_out, &[], &g_logits, &mut with, true);
        let none = net.step_backward(&o, normals, &g_out, &[], &g_logits, &mut without, false);
        assert_eq!((dv.len(), none.len()), (o.pos.len(), 0));
        assert!(dv.iter().flatten().any(|x| *x != 0.0));
        assert_eq!(with.named_params(), without.named_params());
    }

    #[test]
    fn a_zero_bundle_rolls_out_nn_rk2_bit_for_bit_and_a_trained_one_moves_the_skipped_frame() {
        let s = falling_block();
        let walls = s.walls.grid(MicelleNet::init(4).radius());
        let rollout = |net: MicelleNet, form: Rk2Form| {
            let mut sim = MicelleSolver::new(net, true);
            sim.rk2_form = form;
            let mut ro = MicelleRollout::default();
            let (mut x, mut v) = (s.pos0.clone(), s.vel0.clone());
            let mut frames = Vec::new();
            for _ in 0..5 {
                (x, v, _) = sim.advance(&walls, &mut ro, &x, &v, &s.walls.pos, &s.walls.normals);
                frames.push((x.clone(), v.clone()));
            }
            frames
        };
        let bits = |f: &[Frame]| -> Vec<u32> {
            f.iter()
                .flat_map(|(x, v)| x.iter().chain(v).flatten().map(|c| c.to_bits()))
                .collect()
        };
        for form in [Rk2Form::Gravity, Rk2Form::Paper, Rk2Form::Acceleration] {
            let plain = rollout(MicelleNet::init(4), form);
            let zero = rollout(MicelleNet::init(4).with_bundle(form), Rk2Form::default());
            assert_eq!(bits(&zero), bits(&plain), "{form:?}");
            // A head that answers: the skipped frames move, the called ones
            // stay until a call starts from a moved frame.
            let mut net = MicelleNet::init(4).with_bundle(form);
            net.bundle.as_mut().unwrap().head.dense.bias = vec![0.0, 1.28, 0.0];
            let moved = rollout(net, Rk2Form::default());
            assert_eq!(bits(&moved[..1]), bits(&plain[..1]));
            let dy = moved[1].0[7][1] - plain[1].0[7][1];
            approx::assert_abs_diff_eq!(dy, 0.01, epsilon = 1e-5);
        }
    }

    #[test]
    fn bundled_loss_is_finite_and_trains_the_second_output() {
        let net = MicelleNet::init(3).with_bundle(Rk2Form::Gravity);
        assert_eq!(net.unroll_frames(), 4);
        let s = falling_block();
        let mut grad = net.zeros_like();
        let l = net.sample_loss(&s, 1.0, &mut grad);
        assert!(l.position > 0.0 && l.scale > 0.0 && l.total().is_finite());
        let head = &grad.bundle.as_ref().unwrap().head;
        let norm = |v: &[f32]| v.iter().map(|g| (*g as f64).powi(2)).sum::<f64>();
        assert!(norm(&head.conv.kernel) > 0.0 && norm(&head.dense.bias) > 0.0);
        assert!(
            grad.named_params()
                .iter()
                .all(|p| p.2.iter().all(|g| g.is_finite()))
        );
    }

    #[test]
    fn two_step_loss_is_finite_and_has_both_parts() {
        let net = MicelleNet::init(3);
        let s = falling_block();
        let mut grad = net.zeros_like();
        let l = crate::train::two_step_loss(&net, &s, 1.0, &mut grad);
        assert!(l.position > 0.0 && l.scale > 0.0 && l.total().is_finite());
        let norm: f64 = grad
            .named_params()
            .iter()
            .flat_map(|p| p.2.iter())
            .map(|g| (*g as f64).powi(2))
            .sum();
        assert!(norm > 0.0 && norm.is_finite());
    }

    #[test]
    fn model_file_round_trips_with_its_settings() {
        let mut net = MicelleNet::init(5);
        net.gridding.criterion = micelle_core::gridding::Criterion::DensityOnly;
        net.scale_gridding.epsilon = 0.6;
        net.scale_gridding.mean_margin = 0.25;
        net.fluid_conv0 = FluidConv0::Particle;
        net.fluid_conv0_radius = Some(0.075);
        net.normalize_micelles = true;
        let mut net = net.with_bundle(Rk2Form::Acceleration);
        net.bundle.as_mut().unwrap().head.dense.bias = vec![0.1, -0.2, 0.3];
        let tensors = net.named_params();
        let dir = std::env::temp_dir().join(format!("micelle_rt_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.safetensors");
        crate::tensors::write_f32(&path, &tensors, net.metadata()).unwrap();
        let back = MicelleNet::from_file(&TensorFile::read(&path).unwrap()).unwrap();
        assert_eq!(back, net);
        // A CConv file is not a Micelle file.
        let c = CConvNet::init(1);
        let ct = c.named_params();
        crate::tensors::write_f32(&path, &ct, BTreeMap::new()).unwrap();
        let e = MicelleNet::from_file(&TensorFile::read(&path).unwrap()).unwrap_err();
        assert!(e.to_string().contains("micelle"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_stride_two_model_makes_the_midpoint_then_its_own_frame() {
        let mut net = MicelleNet::init(2);
        net.dt = 2.0 * FRAME_DT;
        assert_eq!(net.frames_per_step(), 2);
        let s = falling_block();
        let (walls, direct) = first_step(&net, &s);
        let sim = MicelleSolver::new(net, false);
        let mut ro = MicelleRollout::default();
        let (x1, _, o1) = sim.advance(
            &walls,
            &mut ro,
            &s.pos0,
            &s.vel0,
            &s.walls.pos,
            &s.walls.normals,
        );
        let (x2, v2, o2) = sim.advance(
            &walls,
            &mut ro,
            &x1,
            &s.vel0,
            &s.walls.pos,
            &s.walls.normals,
        );
        assert!(o1.is_some() && o2.is_none());
        assert_eq!(x2, direct.pos);
        assert_eq!(v2, direct.vel);
        for i in 0..x1.len() {
            for k in 0..3 {
                approx::assert_abs_diff_eq!(
                    x1[i][k],
                    0.5 * (s.pos0[i][k] + x2[i][k]),
                    epsilon = 1e-6
                );
            }
        }
        assert_eq!(sim.stats.lock().unwrap().calls, 1);
    }
}
