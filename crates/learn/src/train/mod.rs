//! One trainer for both networks (docs/cconv_spec.md §3; docs/method.md §5): what a trainable step model provides ([`Trainable`]: a forward
//! step with its trace, its backward, the parameter layers), the generic 2-step
//! loss with gradients through the first step's output, and a run's state
//! ([`TrainState`]: weights, Adam, iterations).
//!
//! - [`loss`]: the position loss, the scale cross-entropy, the chain rule
//!   through step 2.
//! - [`sampler`]: training samples and the run's settings.
//! - [`optimizer`]: Adam and the learning-rate schedule.
//! - [`checkpoint`]: the checkpoint format, written and read in one place.
//! - [`log`]: the per-iteration loss log (CSV).
//!
//! Positions inside the convolutions get no gradient (Open3D's op); the explicit
//! paths do: step 2 starts from x1 with v1 = (x1 - x0)/dt, so
//! x*2 = 2 x1 - x0 + dt² g / 2 and v*2 = (x1 - x0)/dt + dt g.

pub mod checkpoint;
pub mod log;
pub mod loss;
pub mod optimizer;
pub mod sampler;

pub use log::{LossLog, LossRow};
pub use loss::{LossParts, cross_entropy, step_loss, through_step2};
pub use optimizer::{Adam, lr_factor};
pub use sampler::{Sample, TrainConfig, draw_sample};

use crate::bf16::Precision;
use crate::error::LearnError;
use crate::layers::{Layer, POSITION_SCALE};
use crate::profile::{self, Stage};
use crate::tensors::TensorFile;
use micelle_core::{GroundTruth, PointGrid, Walls};
use rayon::prelude::*;
use std::collections::BTreeMap;

/// One forward step as training sees it.
#[derive(Clone, Debug, Default)]
pub struct TrainStep<T> {
    /// x^{n+1}.
    pub pos: Vec<[f32; 3]>,
    /// v^{n+1}.
    pub vel: Vec<[f32; 3]>,
    /// Fluid neighbours of each particle at x* (the position loss weights).
    pub neighbour_counts: Vec<f32>,
    /// What the backward pass needs.
    pub trace: T,
}

/// A network the trainer optimises. Both architectures share the sampler, the
/// 2-step loss, Adam, the schedule and the checkpoints through it.
pub trait Trainable: Clone + Send + Sync {
    /// The `arch` metadata value of its model files.
    const ARCH: &'static str;
    /// What a forward step keeps for its backward pass.
    type Trace;

    /// Every parameter layer with its tensor-name prefix, in file order.
    fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)>;
    /// Time step of one network step (s).
    fn dt(&self) -> f32;
    /// Sets the arithmetic of its conv GEMMs.
    fn set_precision(&mut self, precision: Precision);
    /// Radius of the walls → fluid search (m).
    fn wall_radius(&self) -> f32;
    /// One network step from (x, v), keeping its trace. `prev` is the step
    /// before it in the unroll, if any: the Micelle net grids on its predicted
    /// scales as inference does (docs/method.md §5).
    fn forward_step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &Walls,
        grid: &PointGrid,
        prev: Option<&Self::Trace>,
    ) -> TrainStep<Self::Trace>;
    /// Weight of the extra loss term for a sample of `weight` (0: none).
    fn extra_loss_scale(&self, weight: f64) -> f64;
    /// The extra loss of a step against the ground-truth frame it predicts (the
    /// Micelle net's scale cross-entropy), unweighted, with its gradient wrt the
    /// step's extra outputs times `scale`.
    fn extra_loss(
        &self,
        trace: &Self::Trace,
        gt_pos: &[[f32; 3]],
        gt_vel: &[[f32; 3]],
        walls: &Walls,
        scale: f64,
    ) -> (f64, Vec<f32>);
    /// Backward of [`Trainable::forward_step`] for dL/dx^{n+1} and the extra
    /// outputs' gradient: accumulates into `grad`, returns dL/dv* (n × 3), or
    /// nothing unless `want_dv` (the first step's v* is data).
    fn backward_step(
        &self,
        trace: &Self::Trace,
        walls: &Walls,
        g_pos: &[[f32; 3]],
        g_extra: &[f32],
        grad: &mut Self,
        want_dv: bool,
    ) -> Vec<[f32; 3]>;
    /// Loads the parameters (and settings kept in metadata) of a model file.
    fn from_tensors(file: &TensorFile) -> Result<Self, LearnError>;
    /// Settings to keep in the model file's metadata besides the tensors.
    fn metadata(&self) -> BTreeMap<String, String>;

    /// Mutable views of every parameter tensor, in file order.
    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        self.layers_mut()
            .into_iter()
            .flat_map(|(_, l)| l.into_tensors().map(|t| &mut t.2[..]))
            .collect()
    }

    /// Every parameter tensor as (name, shape, values), in file order.
    fn named_params(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut copy = self.clone();
        copy.layers_mut()
            .into_iter()
            .flat_map(|(name, l)| {
                l.into_tensors()
                    .map(|(suffix, shape, v)| (format!("{name}.{suffix}"), shape, v.clone()))
            })
            .collect()
    }

    /// A copy with element `j` of the tensor `name` (as [`Trainable::named_params`]
    /// names it) moved by `delta`: a finite difference's probe.
    fn nudged(&self, name: &str, j: usize, delta: f32) -> Self {
        let mut n = self.clone();
        for (layer, l) in n.layers_mut() {
            for (suffix, _, v) in l.into_tensors() {
                if format!("{layer}.{suffix}") == name {
                    v[j] += delta;
                }
            }
        }
        n
    }

    /// The same shape with every parameter 0 (a gradient buffer).
    fn zeros_like(&self) -> Self {
        let mut z = self.clone();
        for p in z.params_mut() {
            p.fill(0.0);
        }
        z
    }

    /// Trainable parameter count.
    fn num_parameters(&self) -> usize {
        self.named_params().iter().map(|p| p.2.len()).sum()
    }

    /// Sets what the model takes from its training data before the first
    /// iteration (DPI-Nets' normaliser and graph radii); nothing by default.
    fn fit_data(&mut self, _files: &[GroundTruth]) {}

    /// Ground-truth frames after t a sample holds: 2 for the 2-step loss.
    fn unroll_frames(&self) -> usize {
        2
    }

    /// The loss of one sample and its gradient, accumulated into `grad`: the
    /// 2-step loss ([`two_step_loss`]) unless the network unrolls otherwise.
    fn sample_loss(&self, s: &Sample, weight: f64, grad: &mut Self) -> LossParts {
        two_step_loss(self, s, weight, grad)
    }
}

/// Forward + backward of the 2-step loss of one sample (both networks): the
/// loss is `weight · (128 · ½ (L1 + L2) + extra)` (weight = 1/batch in DLF's
/// training), where extra is the Micelle net's `λ · ½ (CE1 + CE2)`. Accumulates
/// gradients into `grad`.
pub fn two_step_loss<M: Trainable>(net: &M, s: &Sample, weight: f64, grad: &mut M) -> LossParts {
    let grid = s.walls.grid(net.wall_radius());
    let o1 = net.forward_step(&s.pos0, &s.vel0, &s.walls, &grid, None);
    let o2 = net.forward_step(&o1.pos, &o1.vel, &s.walls, &grid, Some(&o1.trace));
    let scale = weight * POSITION_SCALE as f64 * 0.5;
    let (l1, g1) = step_loss(&o1.pos, &s.pos1, &o1.neighbour_counts, scale);
    let (l2, g2) = step_loss(&o2.pos, &s.pos2, &o2.neighbour_counts, scale);
    let extra_scale = net.extra_loss_scale(weight);
    let (e1, ge1) = net.extra_loss(&o1.trace, &s.pos1, &s.vel1, &s.walls, extra_scale);
    let (e2, ge2) = net.extra_loss(&o2.trace, &s.pos2, &s.vel2, &s.walls, extra_scale);
    // Step 2: dL/dx*2 = dL/dx2, and dL/dv*2 from the features.
    let dv2 = net.backward_step(&o2.trace, &s.walls, &g2, &ge2, grad, true);
    let g1_total = through_step2(&g1, &g2, &dv2, net.dt());
    net.backward_step(&o1.trace, &s.walls, &g1_total, &ge1, grad, false);
    LossParts {
        position: scale * (l1 + l2),
        scale: extra_scale * (e1 + e2),
    }
}

/// A training run's state: weights, optimiser, completed iterations.
#[derive(Clone, Debug)]
pub struct TrainState<M: Trainable> {
    /// Current weights.
    pub net: M,
    /// Optimiser state.
    pub adam: Adam,
    /// Completed iterations.
    pub iteration: u64,
}

impl<M: Trainable> TrainState<M> {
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
    ///
    /// The samples run side by side on the thread pool (a sample's small
    /// micelle convs and serial glue leave cores idle), each into its own
    /// gradient; the gradients and losses are then added in sample order, so
    /// the result does not depend on the scheduling and a resumed run repeats
    /// an uninterrupted one bit for bit.
    pub fn iterate(&mut self, files: &[GroundTruth], cfg: &TrainConfig) -> LossParts {
        // The run's arithmetic is the config's, whatever the weights were loaded with.
        self.net.set_precision(cfg.precision);
        let batch = cfg.batch.max(1);
        let weight = 1.0 / batch as f64;
        let (net, it) = (&self.net, self.iteration);
        let session = profile::current();
        let per_sample: Vec<(LossParts, M)> = (0..batch)
            .into_par_iter()
            .map(|k| {
                profile::within(session.as_ref(), || {
                    profile::task(|| {
                        let frames = net.unroll_frames();
                        let s = profile::timed(Stage::Sample, || {
                            draw_sample(files, cfg, it, k, frames)
                        });
                        let mut grad = net.zeros_like();
                        let loss = net.sample_loss(&s, weight, &mut grad);
                        (loss, grad)
                    })
                })
            })
            .collect();
        let mut samples = per_sample.into_iter();
        let (mut loss, mut grad) = samples.next().expect("a batch has at least one sample");
        profile::timed(Stage::Optimizer, || {
            for (l, mut g) in samples {
                loss += l;
                for (total, x) in grad.params_mut().into_iter().zip(g.params_mut()) {
                    crate::layers::accumulate(total, x);
                }
            }
        });
        let lr = cfg.lr * lr_factor(self.iteration, cfg.iterations);
        profile::timed(Stage::Optimizer, || {
            self.adam.step(&mut self.net, &mut grad, lr)
        });
        self.iteration += 1;
        if cfg.bf16_moments_every > 0 && self.iteration.is_multiple_of(cfg.bf16_moments_every) {
            self.adam.round_moments_to_bf16();
        }
        loss
    }
}
