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
use crate::cconv::KeptColumns;
use crate::cconv::geometry::{ConvConfig, ConvGeometry, DLF_EXTENT, Radius, radius_of_extent};
use crate::cconv_net::{CConvNet, conv_layer, dense_layer};
use crate::error::LearnError;
use crate::layers::{
    ConvLayer, DenseLayer, Layer, accumulate, accumulate_pooled, concat_layer0, corrected_step,
    correction_backward, explicit_step, position_correction, relu, relu_backward, split_layer0,
};
use crate::mcconv::{
    K_NEAREST, MCConv, MCConvGeometry, micelle_features, micelle_features_backward,
};
use crate::pool::{F32, Pooled};
use crate::profile::{self, Stage};
use crate::tensors::TensorFile;
use crate::train::{LossParts, Sample, TrainStep, Trainable, cross_entropy};
use micelle_core::Walls;
use micelle_core::gridding::{
    GriddingParams, Micelles, Root, RootKind, ScaleGriddingParams, grid_by_scales,
    grid_by_velocity_entropy,
};
use micelle_core::neighbors::{PointGrid, SearchParams, count_within};
use micelle_core::stages::Stages;
use std::collections::BTreeMap;
use std::time::Instant;

pub mod bundle;
mod rk2;
mod stats;
mod step;
#[cfg(test)]
mod tests;
mod train;

pub use crate::{FRAME_DT, PosVel};
pub use rk2::{Rk2Form, nn_rk2};
pub use stats::MicelleStats;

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
    /// Time step (s) of one network step.
    pub dt: f32,
    /// Interval (s) of the frames the net was trained on: a network step spans
    /// `dt / frame_dt` of them (1/50 s for the 6K data, 1/60 s for the DamBreak).
    pub frame_dt: f32,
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

fn default_gravity() -> [f32; 3] {
    crate::DLF_GRAVITY
}

fn is_default_gravity(g: &[f32; 3]) -> bool {
    *g == crate::DLF_GRAVITY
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
    #[serde(default = "crate::default_frame_dt")]
    pub dt: f32,
    /// Interval of the training frames (s; files without it: 1/50). Written
    /// only where it is not the default, so that the settings of a run begun
    /// before it existed still match its checkpoint's.
    #[serde(
        default = "crate::default_frame_dt",
        skip_serializing_if = "crate::is_default_frame_dt"
    )]
    pub frame_dt: f32,
    /// Gravity (m/s²; files without it: DLF's default; written as `frame_dt`).
    #[serde(
        default = "default_gravity",
        skip_serializing_if = "is_default_gravity"
    )]
    pub gravity: [f32; 3],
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

/// What a step keeps for its backward pass.
#[derive(Clone, Debug, Default)]
pub struct MicelleTrace {
    /// x* of the explicit step.
    pub pos_pred: Vec<[f32; 3]>,
    /// [1, v*] (n × 4).
    pub fluid_feats: Pooled<f32>,
    /// h0 (n × 96), h1, h2 (n × 64).
    pub h: [Pooled<f32>; 3],
    /// Scale logits (n × classes).
    pub logits: Pooled<f32>,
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

/// What [`MicelleNet::forward`] computes: h0, h1, h2, h3 (= 128 Δx), logits.
#[derive(Clone, Debug, Default)]
pub struct MicelleForward {
    /// h0 (n × 96), h1, h2 (n × 64).
    pub h: [Pooled<f32>; 3],
    /// Position head (n × 3).
    pub h3: Vec<f32>,
    /// The bundled second output, 128 Δ₂ (n × 3; empty without a bundle).
    pub h3b: Pooled<f32>,
    /// Scale logits (n × classes).
    pub logits: Pooled<f32>,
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
    /// Wall-clock seconds of the stages: `gridding` (into micelles),
    /// `search_geometry` (wall search, conv and interpolation geometry),
    /// `network` (convolutions and dense layers), and of the network
    /// `network.obstacle_conv` (the particle-level walls → fluid conv) and
    /// `network.micelle_layers` (the M-CConv layers).
    pub seconds: Stages,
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
            frame_dt: c.dt,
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

    /// Training frames one network step spans: 1, or 2 for a model
    /// trained with `--stride 2` (dt = 0.04 s).
    pub fn frames_per_step(&self) -> usize {
        ((self.dt / self.frame_dt).round() as usize).max(1)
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
            frame_dt: self.frame_dt,
            gravity: self.gravity,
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
        net.frame_dt = settings.frame_dt;
        net.gravity = settings.gravity;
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
}
