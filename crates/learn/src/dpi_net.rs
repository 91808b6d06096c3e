//! DPI-Nets (Li et al., ICLR 2019) for a boxed fluid, as DPI-Net's code runs
//! its FluidShake scene (docs/baselines.md, "DPI-Nets"): a graph of the fluid
//! particles and one node per wall plane, encoders of particles and relations,
//! two propagation steps, a velocity predictor; forward and backward side by
//! side. Shapes are (rows × channels); R relations, N particles, W walls.
//!
//! ```text
//! s = [(x − μx)/σx, (v − μv)/σv]                        node states (N+W × 6)
//! e_r = MLP_rel([a_recv, a_send, s_recv, s_send, 1])    (R × 300), ReLU ×3
//! p_i = MLP_par([a_i, s_i])                             (N × 200), ReLU ×2
//! for k in 0..2:  (h⁰ = 0)
//!   f_r = ReLU(W_e e_r + W_r h_recv + W_s h_send + b)  (R × 200)
//!   h_i = ReLU(W_p [p_i, Σ_{recv r = i} f_r] + b + h_i) (N × 200; walls keep 0)
//! v̂ = MLP_pred(h)                                      (N × 3), ReLU, ReLU, linear
//! v = v̂ σv + μv,  x⁺ = x + v dt
//! ```
//!
//! DPI's attributes also carry a rigid body's centre offset, zero for fluid
//! and walls; it is left out here (its weights would multiply zeros). Its loss
//! is the mean squared error of v̂ against the ground truth's normalised
//! velocity (x^{n+1} − x^n)/dt, one step ([`DpiNet::loss`]).

use crate::error::LearnError;
use crate::gemm::sgemm;
use crate::layers::{DenseLayer, Layer, accumulate, relu_backward};
use crate::tensors::TensorFile;
use crate::train::Trainable;
use micelle_core::neighbors::{NeighborList, PointGrid, SearchParams};
use micelle_core::{GroundTruth, Walls};
use rayon::prelude::*;

/// Node attributes: fluid, then the five walls (one-hot).
pub const ATTR: usize = 6;
/// Node state [x, v], normalised.
pub const STATE: usize = 6;
/// Relation encoder input: both ends' attributes and states, and the
/// relation's attribute (1).
pub const RELATION_IN: usize = 2 * ATTR + 2 * STATE + 1;
/// Relation encoding width (DPI's `nf_relation`).
pub const NF_RELATION: usize = 300;
/// Particle encoding and effect width (`nf_particle`, `nf_effect`).
pub const NF_EFFECT: usize = 200;
/// Propagation steps (`pstep`).
pub const PSTEPS: usize = 2;
/// Wall nodes of an open box: the floor and four sides.
pub const WALLS: usize = 5;

/// Rows per parallel task of the relation products.
const ROWS: usize = 2048;

/// What a DPI model file keeps besides its weights: the graph's radii, the
/// frame and the data set's normaliser.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DpiSettings {
    /// Particle–particle relations within this distance (m; DPI's
    /// `neighbor_radius`, 1.6 particle spacings).
    pub neighbor_radius: f32,
    /// Particle–wall relations nearer the plane than this (m; DPI's 0.1 = 2
    /// spacings).
    pub wall_radius: f32,
    /// Frame interval (s).
    pub dt: f32,
    /// Mean and standard deviation of the positions, per axis (m).
    pub pos_mean: [f32; 3],
    /// Standard deviation of the positions.
    pub pos_std: [f32; 3],
    /// Mean of the velocities (m/s).
    pub vel_mean: [f32; 3],
    /// Standard deviation of the velocities.
    pub vel_std: [f32; 3],
}

impl DpiSettings {
    /// DPI's radii for particles `spacing` apart (m) at frame interval `dt`,
    /// with a unit normaliser (set it with [`DpiNet::fit_normaliser`]).
    pub fn new(spacing: f32, dt: f32) -> DpiSettings {
        DpiSettings {
            neighbor_radius: 1.6 * spacing,
            wall_radius: 2.0 * spacing,
            dt,
            pos_mean: [0.0; 3],
            pos_std: [1.0; 3],
            vel_mean: [0.0; 3],
            vel_std: [1.0; 3],
        }
    }
}

/// The DPI-Nets model.
#[derive(Clone, Debug, PartialEq)]
pub struct DpiNet {
    /// RELATION_IN → 300 → 300 → 300.
    pub relation_encoder: [DenseLayer; 3],
    /// ATTR + STATE → 200 → 200.
    pub particle_encoder: [DenseLayer; 2],
    /// [e (300), h_recv (200), h_send (200)] → 200.
    pub relation_propagator: DenseLayer,
    /// [p (200), Σ f (200)] → 200.
    pub particle_propagator: DenseLayer,
    /// 200 → 200 → 200 → 3.
    pub predictor: [DenseLayer; 3],
    /// Radii, frame, normaliser.
    pub settings: DpiSettings,
}

/// The wall planes of a box of wall particles: the floor and up to four
/// sides, found from the particles' normals (so that a box rotated about y, as
/// the trainer's samples are, keeps its planes), each with its innermost
/// layer's offset max(p · n) and its face's centre (a wall node's position).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WallPlanes {
    /// (inward normal, offset, centre) of each plane: the floor, then the
    /// sides by the angle of their normals about y.
    pub planes: Vec<([f32; 3], f32, [f32; 3])>,
}

impl WallPlanes {
    /// The planes of `walls`: the normals shared (within about 18°) by at
    /// least a twentieth as many particles as the commonest one, facing up
    /// (the floor) or sideways. Edge and corner particles' diagonal normals
    /// fall below that count.
    pub fn of(walls: &Walls) -> WallPlanes {
        let mut dirs: Vec<([f32; 3], usize)> = Vec::new();
        for m in &walls.normals {
            match dirs.iter_mut().find(|(d, _)| dot(*d, *m) > 0.95) {
                Some(d) => d.1 += 1,
                None => dirs.push((*m, 1)),
            }
        }
        let most = dirs.iter().map(|d| d.1).max().unwrap_or(0);
        let mut floor = Vec::new();
        let mut sides = Vec::new();
        for (d, count) in dirs {
            if 20 * count < most {
                continue;
            }
            if d[1] > 0.9 {
                floor.push((d, count));
            } else if d[1].abs() < 0.1 {
                sides.push((d, count));
            }
        }
        floor.sort_by_key(|d| std::cmp::Reverse(d.1));
        floor.truncate(1);
        sides.sort_by_key(|d| std::cmp::Reverse(d.1));
        sides.truncate(WALLS - 1);
        sides.sort_by(|a, b| a.0[2].atan2(a.0[0]).total_cmp(&b.0[2].atan2(b.0[0])));
        let planes = floor
            .into_iter()
            .chain(sides)
            .map(|(n, _)| {
                let mut offset = f32::NEG_INFINITY;
                let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
                for (p, m) in walls.pos.iter().zip(&walls.normals) {
                    if dot(*m, n) > 0.95 {
                        offset = offset.max(dot(*p, n));
                        for a in 0..3 {
                            lo[a] = lo[a].min(p[a]);
                            hi[a] = hi[a].max(p[a]);
                        }
                    }
                }
                let mut c: [f32; 3] = std::array::from_fn(|a| 0.5 * (lo[a] + hi[a]));
                let off = offset - dot(c, n);
                for a in 0..3 {
                    c[a] += off * n[a];
                }
                (n, offset, c)
            })
            .collect();
        WallPlanes { planes }
    }
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The graph of one frame: relations (receiver particle, sender node), nodes
/// 0..N the particles, N.. the walls.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    /// Particles.
    pub n: usize,
    /// Receiver (a particle) of each relation.
    pub recv: Vec<u32>,
    /// Sender (a particle or a wall node) of each relation.
    pub send: Vec<u32>,
    /// Wall nodes' positions.
    pub wall_pos: Vec<[f32; 3]>,
}

/// What a step keeps for its backward pass.
#[derive(Clone, Debug, Default)]
pub struct DpiTrace {
    /// The graph.
    pub graph: Graph,
    /// Relation encoder input and its layers' outputs (R × 25, R × 300 ×3).
    rel_in: Vec<f32>,
    rel_h: Vec<Vec<f32>>,
    /// Particle encoder input and outputs (N × 12, N × 200 ×2).
    par_in: Vec<f32>,
    par_h: Vec<Vec<f32>>,
    /// Node effects before each propagation step ((N+W) × 200), and after the last.
    effects: Vec<Vec<f32>>,
    /// Relation effects of each step (R × 200, after ReLU).
    rel_effects: Vec<Vec<f32>>,
    /// Each step's particle propagator input [p, Σ f] (N × 400).
    prop_in: Vec<Vec<f32>>,
    /// Predictor layers' outputs (N × 200 ×2, then v̂: N × 3).
    pred_h: Vec<Vec<f32>>,
}

impl DpiTrace {
    /// v̂, the normalised velocity the step predicted (N × 3).
    pub fn v_norm(&self) -> &[f32] {
        &self.pred_h[2]
    }
}

/// One step's output.
#[derive(Clone, Debug, Default)]
pub struct DpiStep {
    /// x^{n+1}.
    pub pos: Vec<[f32; 3]>,
    /// v^{n+1}.
    pub vel: Vec<[f32; 3]>,
    /// Intermediates.
    pub trace: DpiTrace,
}

fn relu_in_place(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// `out (rows × cout) = [out +] x (rows × cin) · W[:, c0..c0+cin]ᵀ` for a
/// dense layer's weight W (cout × W.cin), parallel over rows.
fn product(x: &[f32], cin: usize, w: &DenseLayer, c0: usize, out: &mut [f32], add: bool) {
    let (cout, ld) = (w.cout, w.cin);
    out.par_chunks_mut(ROWS * cout)
        .zip(x.par_chunks(ROWS * cin))
        .for_each(|(o, xi)| {
            let rows = xi.len() / cin;
            sgemm(
                rows,
                cout,
                cin,
                xi,
                cin,
                1,
                &w.weight[c0..],
                1,
                ld,
                o,
                cout,
                1,
                add,
            );
        });
}

/// `dx (rows × cin) = [dx +] dy (rows × cout) · W[:, c0..c0+cin]`.
fn product_back(dy: &[f32], w: &DenseLayer, c0: usize, cin: usize, dx: &mut [f32], add: bool) {
    let (cout, ld) = (w.cout, w.cin);
    dx.par_chunks_mut(ROWS * cin)
        .zip(dy.par_chunks(ROWS * cout))
        .for_each(|(o, d)| {
            let rows = d.len() / cout;
            sgemm(
                rows,
                cin,
                cout,
                d,
                cout,
                1,
                &w.weight[c0..],
                ld,
                1,
                o,
                cin,
                1,
                add,
            );
        });
}

/// `dW[:, c0..c0+cin] += dyᵀ · x` (rows in fixed chunks summed in order).
fn weight_grad(dy: &[f32], x: &[f32], cin: usize, grad: &mut DenseLayer, c0: usize) {
    let (cout, ld) = (grad.cout, grad.cin);
    let parts: Vec<Vec<f32>> = dy
        .par_chunks(8 * ROWS * cout)
        .zip(x.par_chunks(8 * ROWS * cin))
        .map(|(d, xi)| {
            let rows = d.len() / cout;
            let mut g = vec![0.0f32; cout * cin];
            sgemm(
                cout, cin, rows, d, 1, cout, xi, cin, 1, &mut g, cin, 1, false,
            );
            g
        })
        .collect();
    for g in parts {
        for (r, row) in g.chunks_exact(cin).enumerate() {
            accumulate(&mut grad.weight[r * ld + c0..r * ld + c0 + cin], row);
        }
    }
}

/// An MLP's forward over the rows of `x`: each layer's output, ReLU after
/// every layer but a `linear` last one.
fn mlp(layers: &[DenseLayer], x: &[f32], linear_last: bool) -> Vec<Vec<f32>> {
    let mut outs: Vec<Vec<f32>> = Vec::with_capacity(layers.len());
    for (k, l) in layers.iter().enumerate() {
        let input = outs.last().map_or(x, |h| h.as_slice());
        let mut y = vec![0.0f32; input.len() / l.cin * l.cout];
        l.forward(input, &mut y);
        if !(linear_last && k + 1 == layers.len()) {
            relu_in_place(&mut y);
        }
        outs.push(y);
    }
    outs
}

/// Backward of [`mlp`] given dL/d(its last output) `d` (before that layer's
/// ReLU, if it has one, is undone here): adds every layer's dW, db into
/// `grads` and returns dL/dx.
fn mlp_back(
    layers: &[DenseLayer],
    grads: &mut [DenseLayer],
    x: &[f32],
    outs: &[Vec<f32>],
    mut d: Vec<f32>,
    linear_last: bool,
) -> Vec<f32> {
    for k in (0..layers.len()).rev() {
        if !(linear_last && k + 1 == layers.len()) {
            relu_backward(&mut d, &outs[k]);
        }
        let input = if k == 0 { x } else { &outs[k - 1] };
        d = layers[k].backward(input, &d, &mut grads[k]);
    }
    d
}

impl DpiNet {
    /// DPI's layers, Glorot-uniform weights and zero biases, with `settings`.
    pub fn init(seed: u64, settings: DpiSettings) -> DpiNet {
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let mut l = |cin, cout| DenseLayer::glorot(cin, cout, &mut rng);
        DpiNet {
            relation_encoder: [
                l(RELATION_IN, NF_RELATION),
                l(NF_RELATION, NF_RELATION),
                l(NF_RELATION, NF_RELATION),
            ],
            particle_encoder: [l(ATTR + STATE, NF_EFFECT), l(NF_EFFECT, NF_EFFECT)],
            relation_propagator: l(NF_RELATION + 2 * NF_EFFECT, NF_EFFECT),
            particle_propagator: l(2 * NF_EFFECT, NF_EFFECT),
            predictor: [
                l(NF_EFFECT, NF_EFFECT),
                l(NF_EFFECT, NF_EFFECT),
                l(NF_EFFECT, 3),
            ],
            settings,
        }
    }

    /// The median distance of a particle of `pos` to its nearest neighbour
    /// (up to 0.2 m; `None` when none has one that near).
    pub fn spacing(pos: &[[f32; 3]]) -> Option<f32> {
        let grid = PointGrid::new(pos, 0.2);
        let mut nb = NeighborList::default();
        grid.query_into(pos, SearchParams::new(0.2), &mut nb);
        let mut nearest: Vec<f32> = (0..pos.len())
            .filter_map(|q| nb.distances_sq(q).iter().copied().reduce(f32::min))
            .collect();
        if nearest.is_empty() {
            return None;
        }
        let mid = nearest.len() / 2;
        let (_, m, _) = nearest.select_nth_unstable_by(mid, f32::total_cmp);
        Some(m.sqrt())
    }

    /// Sets the normaliser to the mean and standard deviation of the
    /// positions and velocities of every frame of `files` (DPI's `stat`).
    pub fn fit_normaliser(&mut self, files: &[GroundTruth]) {
        let mut sum = [[0f64; 3]; 2];
        let mut sq = [[0f64; 3]; 2];
        let mut count = 0f64;
        for f in files {
            for (pos, vel) in f.pos.iter().zip(&f.vel) {
                for (p, v) in pos.iter().zip(vel) {
                    for a in 0..3 {
                        sum[0][a] += p[a] as f64;
                        sq[0][a] += p[a] as f64 * p[a] as f64;
                        sum[1][a] += v[a] as f64;
                        sq[1][a] += v[a] as f64 * v[a] as f64;
                    }
                }
                count += pos.len() as f64;
            }
        }
        if count == 0.0 {
            return;
        }
        let stat = |k: usize| -> ([f32; 3], [f32; 3]) {
            let mean: [f64; 3] = std::array::from_fn(|a| sum[k][a] / count);
            let std: [f32; 3] = std::array::from_fn(|a| {
                let s = (sq[k][a] / count - mean[a] * mean[a]).max(0.0).sqrt() as f32;
                // A constant component (DPI sets its std to 1).
                if s > 1e-6 { s } else { 1.0 }
            });
            (mean.map(|m| m as f32), std)
        };
        (self.settings.pos_mean, self.settings.pos_std) = stat(0);
        (self.settings.vel_mean, self.settings.vel_std) = stat(1);
    }

    /// The relations of particles `pos` among themselves (each with itself,
    /// as DPI's ball query) and with the walls' planes.
    pub fn graph(&self, pos: &[[f32; 3]], planes: &WallPlanes) -> Graph {
        let r = self.settings.neighbor_radius;
        let grid = PointGrid::new(pos, r);
        let mut nb = NeighborList::default();
        grid.query_into(pos, SearchParams::new(r).ignore_query_point(false), &mut nb);
        let n = pos.len();
        let mut g = Graph {
            n,
            recv: Vec::with_capacity(nb.num_pairs()),
            send: nb.indices.clone(),
            ..Graph::default()
        };
        for q in 0..n {
            g.recv
                .extend(std::iter::repeat_n(q as u32, nb.neighbors(q).len()));
        }
        for (k, &(normal, offset, centre)) in planes.planes.iter().take(WALLS).enumerate() {
            let node = (n + k) as u32;
            g.wall_pos.push(centre);
            for (i, p) in pos.iter().enumerate() {
                if dot(*p, normal) - offset < self.settings.wall_radius {
                    g.recv.push(i as u32);
                    g.send.push(node);
                }
            }
        }
        g
    }

    /// One step from (x, v) among the walls' `planes`.
    pub fn step(&self, pos: &[[f32; 3]], vel: &[[f32; 3]], planes: &WallPlanes) -> DpiStep {
        assert_eq!(
            pos.len(),
            vel.len(),
            "positions and velocities differ in length"
        );
        let st = &self.settings;
        let graph = self.graph(pos, planes);
        let (n, w) = (graph.n, graph.wall_pos.len());
        let nodes = n + w;
        // Node attributes and states.
        let mut attr = vec![0.0f32; nodes * ATTR];
        let mut state = vec![0.0f32; nodes * STATE];
        for i in 0..nodes {
            let (x, v) = if i < n {
                attr[i * ATTR] = 1.0;
                (pos[i], vel[i])
            } else {
                attr[i * ATTR + 1 + (i - n)] = 1.0;
                (graph.wall_pos[i - n], [0.0; 3])
            };
            for a in 0..3 {
                state[i * STATE + a] = (x[a] - st.pos_mean[a]) / st.pos_std[a];
                state[i * STATE + 3 + a] = (v[a] - st.vel_mean[a]) / st.vel_std[a];
            }
        }
        // Relation encoder.
        let rels = graph.recv.len();
        let mut rel_in = vec![0.0f32; rels * RELATION_IN];
        rel_in
            .par_chunks_mut(RELATION_IN)
            .zip(graph.recv.par_iter().zip(&graph.send))
            .for_each(|(row, (&r, &s))| {
                let (r, s) = (r as usize, s as usize);
                row[..ATTR].copy_from_slice(&attr[r * ATTR..][..ATTR]);
                row[ATTR..2 * ATTR].copy_from_slice(&attr[s * ATTR..][..ATTR]);
                row[2 * ATTR..2 * ATTR + STATE].copy_from_slice(&state[r * STATE..][..STATE]);
                row[2 * ATTR + STATE..2 * ATTR + 2 * STATE]
                    .copy_from_slice(&state[s * STATE..][..STATE]);
                row[RELATION_IN - 1] = 1.0;
            });
        let rel_h = mlp(&self.relation_encoder, &rel_in, false);
        let e3 = &rel_h[2];
        // Particle encoder.
        let mut par_in = vec![0.0f32; n * (ATTR + STATE)];
        for i in 0..n {
            par_in[i * 12..i * 12 + ATTR].copy_from_slice(&attr[i * ATTR..][..ATTR]);
            par_in[i * 12 + ATTR..(i + 1) * 12].copy_from_slice(&state[i * STATE..][..STATE]);
        }
        let par_h = mlp(&self.particle_encoder, &par_in, false);
        let p2 = &par_h[1];
        // Propagation.
        let mut effects = vec![vec![0.0f32; nodes * NF_EFFECT]];
        let (mut rel_effects, mut prop_in) = (Vec::new(), Vec::new());
        let rp = &self.relation_propagator;
        for _ in 0..PSTEPS {
            let h = effects.last().expect("the initial effects");
            // Per-node projections of the receiver and sender parts.
            let mut hr = vec![0.0f32; nodes * NF_EFFECT];
            let mut hs = vec![0.0f32; nodes * NF_EFFECT];
            product(h, NF_EFFECT, rp, NF_RELATION, &mut hr, false);
            product(h, NF_EFFECT, rp, NF_RELATION + NF_EFFECT, &mut hs, false);
            let mut f = vec![0.0f32; rels * NF_EFFECT];
            product(e3, NF_RELATION, rp, 0, &mut f, false);
            f.par_chunks_mut(NF_EFFECT)
                .zip(graph.recv.par_iter().zip(&graph.send))
                .for_each(|(row, (&r, &s))| {
                    let (a, b) = (&hr[r as usize * NF_EFFECT..], &hs[s as usize * NF_EFFECT..]);
                    for (k, v) in row.iter_mut().enumerate() {
                        *v = (*v + a[k] + b[k] + rp.bias[k]).max(0.0);
                    }
                });
            // [p, Σ f] of each particle (the receivers are in order).
            let mut pin = vec![0.0f32; n * 2 * NF_EFFECT];
            for (i, row) in pin.chunks_exact_mut(2 * NF_EFFECT).enumerate() {
                row[..NF_EFFECT].copy_from_slice(&p2[i * NF_EFFECT..][..NF_EFFECT]);
            }
            for (row, &r) in f.chunks_exact(NF_EFFECT).zip(&graph.recv) {
                accumulate(
                    &mut pin[r as usize * 2 * NF_EFFECT + NF_EFFECT..][..NF_EFFECT],
                    row,
                );
            }
            let mut next = vec![0.0f32; nodes * NF_EFFECT];
            self.particle_propagator
                .forward(&pin, &mut next[..n * NF_EFFECT]);
            for (v, &res) in next[..n * NF_EFFECT].iter_mut().zip(&h[..n * NF_EFFECT]) {
                *v = (*v + res).max(0.0);
            }
            rel_effects.push(f);
            prop_in.push(pin);
            effects.push(next);
        }
        let h = &effects[PSTEPS][..n * NF_EFFECT];
        let pred_h = mlp(&self.predictor, h, true);
        let v_norm = &pred_h[2];
        let (mut new_pos, mut new_vel) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for (i, x) in pos.iter().enumerate() {
            let v: [f32; 3] =
                std::array::from_fn(|a| v_norm[i * 3 + a] * st.vel_std[a] + st.vel_mean[a]);
            new_pos.push(std::array::from_fn(|a| x[a] + v[a] * st.dt));
            new_vel.push(v);
        }
        DpiStep {
            pos: new_pos,
            vel: new_vel,
            trace: DpiTrace {
                graph,
                rel_in,
                rel_h,
                par_in,
                par_h,
                effects,
                rel_effects,
                prop_in,
                pred_h,
            },
        }
    }

    /// Backward of [`DpiNet::step`] given dL/dv̂ (N × 3): accumulates every
    /// parameter's gradient into `grad`. (The states are data: no gradient
    /// to the inputs.)
    pub fn step_backward(&self, t: &DpiTrace, d_vnorm: &[f32], grad: &mut DpiNet) {
        let g = &t.graph;
        let (n, rels) = (g.n, g.recv.len());
        let nodes = n + g.wall_pos.len();
        let h_last = &t.effects[PSTEPS][..n * NF_EFFECT];
        let d_h = mlp_back(
            &self.predictor,
            &mut grad.predictor,
            h_last,
            &t.pred_h,
            d_vnorm.to_vec(),
            true,
        );
        // dL/dh of the nodes after the current step (walls: none).
        let mut d_eff = vec![0.0f32; nodes * NF_EFFECT];
        d_eff[..n * NF_EFFECT].copy_from_slice(&d_h);
        let mut d_p2 = vec![0.0f32; n * NF_EFFECT];
        let mut d_e3 = vec![0.0f32; rels * NF_RELATION];
        let rp = &self.relation_propagator;
        for k in (0..PSTEPS).rev() {
            let out = &t.effects[k + 1][..n * NF_EFFECT];
            let h_prev = &t.effects[k];
            // h' = ReLU(W_p [p, Σ f] + b + h): through the ReLU, then the residual.
            let mut d_pre = d_eff[..n * NF_EFFECT].to_vec();
            relu_backward(&mut d_pre, out);
            let d_pin = self.particle_propagator.backward(
                &t.prop_in[k],
                &d_pre,
                &mut grad.particle_propagator,
            );
            let mut d_prev = vec![0.0f32; nodes * NF_EFFECT];
            d_prev[..n * NF_EFFECT].copy_from_slice(&d_pre);
            // d p, d (Σ f) → every relation's f.
            let mut d_f = vec![0.0f32; rels * NF_EFFECT];
            for (i, row) in d_pin.chunks_exact(2 * NF_EFFECT).enumerate() {
                accumulate(&mut d_p2[i * NF_EFFECT..][..NF_EFFECT], &row[..NF_EFFECT]);
            }
            d_f.par_chunks_mut(NF_EFFECT)
                .zip(&g.recv)
                .for_each(|(row, &r)| {
                    row.copy_from_slice(
                        &d_pin[r as usize * 2 * NF_EFFECT + NF_EFFECT..][..NF_EFFECT],
                    );
                });
            relu_backward(&mut d_f, &t.rel_effects[k]);
            // f = ReLU(W_e e + W_r h_recv + W_s h_send + b).
            for row in d_f.chunks_exact(NF_EFFECT) {
                accumulate(&mut grad.relation_propagator.bias, row);
            }
            weight_grad(
                &d_f,
                &t.rel_h[2],
                NF_RELATION,
                &mut grad.relation_propagator,
                0,
            );
            product_back(&d_f, rp, 0, NF_RELATION, &mut d_e3, true);
            // Σ over each node's relations of dL/d(W_r h_recv) and dL/d(W_s h_send).
            let mut d_hr = vec![0.0f32; nodes * NF_EFFECT];
            let mut d_hs = vec![0.0f32; nodes * NF_EFFECT];
            for ((row, &r), &s) in d_f.chunks_exact(NF_EFFECT).zip(&g.recv).zip(&g.send) {
                accumulate(&mut d_hr[r as usize * NF_EFFECT..][..NF_EFFECT], row);
                accumulate(&mut d_hs[s as usize * NF_EFFECT..][..NF_EFFECT], row);
            }
            weight_grad(
                &d_hr,
                h_prev,
                NF_EFFECT,
                &mut grad.relation_propagator,
                NF_RELATION,
            );
            weight_grad(
                &d_hs,
                h_prev,
                NF_EFFECT,
                &mut grad.relation_propagator,
                NF_RELATION + NF_EFFECT,
            );
            product_back(&d_hr, rp, NF_RELATION, NF_EFFECT, &mut d_prev, true);
            product_back(
                &d_hs,
                rp,
                NF_RELATION + NF_EFFECT,
                NF_EFFECT,
                &mut d_prev,
                true,
            );
            d_eff = d_prev;
        }
        // The initial effects are constants; back through the encoders.
        let p = (&self.particle_encoder, &mut grad.particle_encoder);
        mlp_back(p.0, p.1, &t.par_in, &t.par_h, d_p2, false);
        let e = (&self.relation_encoder, &mut grad.relation_encoder);
        mlp_back(e.0, e.1, &t.rel_in, &t.rel_h, d_e3, false);
    }

    /// DPI's loss of a step from frame 0 to frame 1, `weight · mean (v̂ − v̄)²`
    /// over the particles' components, v̄ = ((x1 − x0)/dt − μv)/σv, and its
    /// gradient wrt v̂.
    pub fn loss(
        &self,
        x0: &[[f32; 3]],
        x1: &[[f32; 3]],
        v_norm: &[f32],
        weight: f64,
    ) -> (f64, Vec<f32>) {
        let st = &self.settings;
        let count = (3 * x0.len()).max(1) as f64;
        let mut loss = 0.0f64;
        let mut grad = vec![0.0f32; v_norm.len()];
        for (i, (a, b)) in x0.iter().zip(x1).enumerate() {
            for k in 0..3 {
                let target = ((b[k] - a[k]) / st.dt - st.vel_mean[k]) / st.vel_std[k];
                let e = (v_norm[i * 3 + k] - target) as f64;
                loss += e * e;
                grad[i * 3 + k] = (weight * 2.0 * e / count) as f32;
            }
        }
        (weight * loss / count, grad)
    }

    /// Every parameter layer with its tensor-name prefix, in file order.
    pub fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)> {
        let mut out = Vec::new();
        for (k, l) in self.relation_encoder.iter_mut().enumerate() {
            out.push((format!("relation_encoder.{k}"), Layer::Dense(l)));
        }
        for (k, l) in self.particle_encoder.iter_mut().enumerate() {
            out.push((format!("particle_encoder.{k}"), Layer::Dense(l)));
        }
        out.push((
            "relation_propagator".to_owned(),
            Layer::Dense(&mut self.relation_propagator),
        ));
        out.push((
            "particle_propagator".to_owned(),
            Layer::Dense(&mut self.particle_propagator),
        ));
        for (k, l) in self.predictor.iter_mut().enumerate() {
            out.push((format!("predictor.{k}"), Layer::Dense(l)));
        }
        out
    }

    /// Loads a model file (its `dpi` metadata and tensors, shapes checked).
    pub fn from_tensors(file: &TensorFile) -> Result<DpiNet, LearnError> {
        let settings: DpiSettings = file
            .metadata
            .get("dpi")
            .ok_or_else(|| {
                LearnError::Metadata("no \"dpi\" metadata: not a DPI-Nets file".to_owned())
            })
            .and_then(|m| {
                serde_json::from_str(m)
                    .map_err(|e| LearnError::Metadata(format!("metadata \"dpi\": {e}")))
            })?;
        let mut net = DpiNet::init(0, settings);
        for (name, l) in net.layers_mut() {
            let Layer::Dense(l) = l else {
                unreachable!("DPI-Nets has dense layers only")
            };
            *l = crate::cconv_net::dense_layer(file, &name, l.cin, l.cout)?;
        }
        Ok(net)
    }
}

impl Trainable for DpiNet {
    const ARCH: &'static str = "dpi";
    type Trace = DpiTrace;

    fn layers_mut(&mut self) -> Vec<(String, Layer<'_>)> {
        DpiNet::layers_mut(self)
    }

    fn dt(&self) -> f32 {
        self.settings.dt
    }

    fn set_precision(&mut self, _: crate::bf16::Precision) {}

    fn wall_radius(&self) -> f32 {
        self.settings.wall_radius
    }

    fn unroll_frames(&self) -> usize {
        1
    }

    /// The normaliser of `files`, and the graph's radii from the particle
    /// spacing of the first file's first frame.
    fn fit_data(&mut self, files: &[GroundTruth]) {
        self.fit_normaliser(files);
        if let Some(s) = files
            .first()
            .and_then(|f| f.pos.first())
            .and_then(|p| DpiNet::spacing(p))
        {
            let dt = self.settings.dt;
            let fitted = DpiSettings::new(s, dt);
            self.settings.neighbor_radius = fitted.neighbor_radius;
            self.settings.wall_radius = fitted.wall_radius;
        }
    }

    fn forward_step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        walls: &Walls,
        _: &PointGrid,
        _: Option<&DpiTrace>,
    ) -> crate::train::TrainStep<DpiTrace> {
        let o = self.step(pos, vel, &WallPlanes::of(walls));
        crate::train::TrainStep {
            pos: o.pos,
            vel: o.vel,
            neighbour_counts: Vec::new(),
            trace: o.trace,
        }
    }

    fn extra_loss_scale(&self, _: f64) -> f64 {
        0.0
    }

    fn extra_loss(
        &self,
        _: &DpiTrace,
        _: &[[f32; 3]],
        _: &[[f32; 3]],
        _: &Walls,
        _: f64,
    ) -> (f64, Vec<f32>) {
        (0.0, Vec::new())
    }

    /// The states are data (no input gradient is returned, `want_dv` or
    /// not): DPI's own loss is one step ([`Trainable::sample_loss`] below).
    fn backward_step(
        &self,
        trace: &DpiTrace,
        _: &Walls,
        g_pos: &[[f32; 3]],
        _: &[f32],
        grad: &mut Self,
        _: bool,
    ) -> Vec<[f32; 3]> {
        // dL/dv̂ from dL/dx⁺: x⁺ = x + (v̂ σv + μv) dt.
        let st = &self.settings;
        let d: Vec<f32> = g_pos
            .iter()
            .flat_map(|g| std::array::from_fn::<f32, 3, _>(|a| g[a] * st.vel_std[a] * st.dt))
            .collect();
        self.step_backward(trace, &d, grad);
        Vec::new()
    }

    fn sample_loss(
        &self,
        s: &crate::train::Sample,
        weight: f64,
        grad: &mut Self,
    ) -> crate::train::LossParts {
        let o = self.step(&s.pos0, &s.vel0, &WallPlanes::of(&s.walls));
        let (loss, d) = self.loss(&s.pos0, &s.pos1, o.trace.v_norm(), weight);
        self.step_backward(&o.trace, &d, grad);
        crate::train::LossParts {
            position: loss,
            scale: 0.0,
        }
    }

    fn from_tensors(file: &TensorFile) -> Result<Self, LearnError> {
        DpiNet::from_tensors(file)
    }

    fn metadata(&self) -> std::collections::BTreeMap<String, String> {
        let json = serde_json::to_string(&self.settings).expect("plain numbers serialise");
        std::collections::BTreeMap::from([("dpi".to_owned(), json)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::{Adam, LossParts, Sample};

    /// An open box of wall particles (two layers, inward normals) around
    /// [0, 0.4]² × [0, 0.4] with a floor at y = 0.
    fn open_box() -> Walls {
        let (mut pos, mut normals) = (Vec::new(), Vec::new());
        let s = 0.05;
        for layer in 0..2 {
            let d = -(layer as f32) * s;
            for i in -2..=10 {
                for j in -2..=10 {
                    let (a, b) = (i as f32 * s, j as f32 * s);
                    pos.push([a, d, b]);
                    normals.push([0.0, 1.0, 0.0]);
                    if (0..=8).contains(&j) {
                        for (p, n) in [
                            ([d, b, a], [1.0, 0.0, 0.0]),
                            ([0.4 - d, b, a], [-1.0, 0.0, 0.0]),
                            ([a, b, d], [0.0, 0.0, 1.0]),
                            ([a, b, 0.4 - d], [0.0, 0.0, -1.0]),
                        ] {
                            pos.push(p);
                            normals.push(n);
                        }
                    }
                }
            }
        }
        Walls { pos, normals }
    }

    fn block(n_side: usize) -> Vec<[f32; 3]> {
        let mut p = Vec::new();
        for i in 0..n_side {
            for j in 0..n_side {
                for k in 0..n_side {
                    let jit = ((i * 7 + j * 3 + k) % 5) as f32 * 0.002;
                    p.push([
                        0.03 + 0.05 * i as f32 + jit,
                        0.03 + 0.05 * j as f32,
                        0.03 + 0.05 * k as f32 - jit,
                    ]);
                }
            }
        }
        p
    }

    #[test]
    fn a_box_has_a_floor_and_four_sides_rotated_or_not() {
        let walls = open_box();
        let planes = WallPlanes::of(&walls);
        assert_eq!(planes.planes.len(), 5);
        assert_eq!(planes.planes[0].0, [0.0, 1.0, 0.0]);
        approx::assert_abs_diff_eq!(planes.planes[0].1, 0.0);
        // The innermost layer of each side: x = 0 faces +x, x = 0.4 faces −x.
        let plus_x = planes
            .planes
            .iter()
            .find(|p| p.0 == [1.0, 0.0, 0.0])
            .unwrap();
        approx::assert_abs_diff_eq!(plus_x.1, 0.0);
        let minus_x = planes
            .planes
            .iter()
            .find(|p| p.0 == [-1.0, 0.0, 0.0])
            .unwrap();
        approx::assert_abs_diff_eq!(minus_x.1, -0.4, epsilon = 1e-6);
        // A wall node lies on its plane.
        for (n, off, c) in &planes.planes {
            approx::assert_abs_diff_eq!(dot(*n, *c), *off, epsilon = 1e-5);
        }
        // Rotated about y, the same five planes, rotated.
        let (sn, cs) = 0.4f32.sin_cos();
        let rot = |p: [f32; 3]| [cs * p[0] + sn * p[2], p[1], -sn * p[0] + cs * p[2]];
        let turned = Walls {
            pos: walls.pos.iter().map(|p| rot(*p)).collect(),
            normals: walls.normals.iter().map(|p| rot(*p)).collect(),
        };
        let t = WallPlanes::of(&turned);
        assert_eq!(t.planes.len(), 5);
        for (n, off, _) in &planes.planes {
            let m = rot(*n);
            let found = t
                .planes
                .iter()
                .find(|p| dot(p.0, m) > 0.999)
                .expect("each plane turned");
            approx::assert_abs_diff_eq!(found.1, *off, epsilon = 1e-5);
        }
    }

    #[test]
    fn the_graph_relates_neighbours_each_with_itself_and_the_near_walls() {
        let net = DpiNet::init(1, DpiSettings::new(0.05, 1.0 / 50.0));
        let pos = block(3);
        let g = net.graph(&pos, &WallPlanes::of(&open_box()));
        assert_eq!(g.wall_pos.len(), 5);
        // Self-relations, and neighbours 0.05 apart (within 0.08).
        assert!(
            (0..pos.len() as u32).all(|i| g
                .recv
                .iter()
                .zip(&g.send)
                .any(|(&r, &s)| r == i && s == i))
        );
        // Particle 0 at (0.03, 0.03, 0.03) is 0.03 from the floor and two sides:
        // three wall relations; the block's far corner from none of them.
        let walls_of = |i: u32| {
            g.recv
                .iter()
                .zip(&g.send)
                .filter(|(r, s)| **r == i && **s as usize >= pos.len())
                .count()
        };
        assert_eq!(walls_of(0), 3);
        assert_eq!(walls_of(pos.len() as u32 - 1), 0);
    }

    #[test]
    fn the_backward_matches_finite_differences_of_the_loss() {
        let mut net = DpiNet::init(3, DpiSettings::new(0.05, 1.0 / 50.0));
        net.settings.vel_std = [0.5, 0.7, 0.5];
        net.settings.pos_mean = [0.2, 0.1, 0.2];
        net.settings.pos_std = [0.1, 0.1, 0.1];
        // Biases away from 0 so that few units sit at their kinks.
        let mut k = 0u32;
        for (_, l) in net.layers_mut() {
            if let Layer::Dense(l) = l {
                for b in &mut l.bias {
                    k = k.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                    *b = ((k >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 0.2;
                }
            }
        }
        let planes = WallPlanes::of(&open_box());
        let x0 = block(2);
        let v0: Vec<[f32; 3]> = (0..x0.len())
            .map(|i| [0.1 * i as f32, -0.3, 0.05])
            .collect();
        let x1: Vec<[f32; 3]> = x0
            .iter()
            .map(|p| [p[0] + 0.002, p[1] - 0.004, p[2]])
            .collect();
        let loss = |n: &DpiNet| {
            let o = n.step(&x0, &v0, &planes);
            n.loss(&x0, &x1, o.trace.v_norm(), 1.0).0
        };
        let o = net.step(&x0, &v0, &planes);
        let (_, d) = net.loss(&x0, &x1, o.trace.v_norm(), 1.0);
        let mut grad = net.zeros_like();
        net.step_backward(&o.trace, &d, &mut grad);
        let analytic: Vec<(String, usize, f64)> = grad
            .named_params()
            .into_iter()
            .flat_map(|(name, _, v)| {
                v.into_iter()
                    .enumerate()
                    .map(move |(j, x)| (name.clone(), j, x as f64))
            })
            .collect();
        let biggest = analytic.iter().fold(0f64, |m, a| m.max(a.2.abs()));
        assert!(biggest > 0.0);
        let mut checked = std::collections::BTreeSet::new();
        for (name, j, a) in analytic.iter().step_by(97) {
            let at = |delta: f32| loss(&net.nudged(name, *j, delta));
            let fd = [1e-2f32, 1e-3, 1e-4].map(|eps| (at(eps) - at(-eps)) / (2.0 * eps as f64));
            assert!(
                fd.iter()
                    .any(|f| (f - a).abs() <= 0.05 * a.abs() + 2e-3 * biggest),
                "{name}[{j}]: finite differences {fd:?}, backward {a}"
            );
            checked.insert(
                name.rsplit_once('.')
                    .map_or(name.as_str(), |n| n.0)
                    .to_owned(),
            );
        }
        // Every layer was probed.
        assert_eq!(checked.len(), 10, "{checked:?}");
    }

    #[test]
    fn its_one_step_loss_decreases_on_a_tiny_set() {
        let walls = open_box();
        let x0 = block(3);
        let v0 = vec![[0.0f32; 3]; x0.len()];
        // A block falling at 0.2 m/s.
        let x1: Vec<[f32; 3]> = x0.iter().map(|p| [p[0], p[1] - 0.004, p[2]]).collect();
        let mut net = DpiNet::init(7, DpiSettings::new(0.05, 1.0 / 50.0));
        net.fit_normaliser(&[GroundTruth {
            scene_id: "fall".into(),
            pos: vec![x0.clone(), x1.clone()],
            vel: vec![v0.clone(), vec![[0.0, -0.2, 0.0]; x0.len()]],
            walls: walls.clone(),
        }]);
        let sample = Sample {
            pos0: x0.clone(),
            vel0: v0.clone(),
            pos1: x1.clone(),
            vel1: v0.clone(),
            pos2: Vec::new(),
            vel2: Vec::new(),
            later: Vec::new(),
            walls,
        };
        let mut adam = Adam::new(&net);
        let mut losses = Vec::new();
        for _ in 0..30 {
            let mut grad = net.zeros_like();
            let l: LossParts = net.sample_loss(&sample, 1.0, &mut grad);
            losses.push(l.total());
            adam.step(&mut net, &mut grad, 1e-3);
        }
        assert!(losses[29] < 0.1 * losses[0], "{losses:?}");
    }
}
