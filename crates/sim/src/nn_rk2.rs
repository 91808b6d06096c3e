//! The Micelle net's rollout driver (docs/method.md §6–7): a network call per
//! frame, or with NN-RK2 two frames per call — the second extrapolated by
//! [`micelle_learn::micelle_net::nn_rk2`] (and corrected by a bundled net's
//! second output) — and a stride-two model's midpoint frames. Between frames it
//! carries the scales the last call predicted, from which the next call grids
//! its micelles (docs/method.md §6), and the frames NN-RK2 extrapolates from.

use micelle_core::PointGrid;
use micelle_learn::micelle_net::{MicelleNet, MicelleStats, MicelleStep, PosVel, Rk2Form, bundle};

/// How a Micelle-net rollout makes its frames.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NnRk2Options {
    /// Two frames per network call (docs/method.md §7).
    pub rk2: bool,
    /// The extrapolation of the frame without a call (a bundled net uses its own).
    pub form: Rk2Form,
    /// Grid every network call by velocity entropy (docs/method.md §2) instead of
    /// by the predicted scales (docs/method.md §6): slower, and what the network
    /// saw in training.
    pub exact_gridding: bool,
}

/// What a rollout carries from one frame to the next.
#[derive(Clone, Debug, Default)]
struct Carried {
    /// Scales predicted at the last network call (None before the first).
    scales: Option<Vec<u8>>,
    /// x^n and v^n of the last network call while its NN-RK2 frame is still
    /// due, with a bundled net's correction Δ₂ of that frame (empty without a
    /// bundle).
    rk2_from: Option<(PosVel, Vec<[f32; 3]>)>,
    /// A model with dt = 2/50 s ("Euler 2Δt"): the frame its last call made,
    /// due after the midpoint frame.
    stride_next: Option<PosVel>,
}

/// The Micelle net stepping frames: its options, the carried state, and the
/// micelle statistics of its network calls so far.
#[derive(Debug)]
pub struct NnRk2 {
    /// The network.
    pub net: MicelleNet,
    /// How frames are made.
    pub options: NnRk2Options,
    carried: Carried,
    /// Micelles of every network call so far.
    pub stats: MicelleStats,
}

impl NnRk2 {
    /// `net` making frames as `options` say, with nothing carried yet.
    pub fn new(net: MicelleNet, options: NnRk2Options) -> NnRk2 {
        NnRk2 {
            net,
            options,
            carried: Carried::default(),
            stats: MicelleStats::default(),
        }
    }

    /// The extrapolation of the frame without a call: a bundled net's own form
    /// (its second output corrects that one), else the options'.
    pub fn form(&self) -> Rk2Form {
        self.net
            .bundle
            .as_ref()
            .map_or(self.options.form, |b| b.form)
    }

    /// Forgets the carried state: the next frame is a network call gridded by
    /// velocity entropy (a new start).
    pub fn restart(&mut self) {
        self.carried = Carried::default();
    }

    /// Advances one frame (the net's `frame_dt`) from (`pos`, `vel`) in the container whose wall
    /// particles are `box_pos`/`box_normals` (searched through `walls`): a
    /// network call, or the frame a previous call left due. Returns the new
    /// positions and velocities, and the network call's step (micelles, scales,
    /// stage times, trace) when there was one.
    pub fn advance(
        &mut self,
        walls: &PointGrid,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Option<MicelleStep>) {
        // Particles emitted since the last network call void the carried state:
        // then the network runs, on the exact gridding.
        if let Some(((x0, v0), delta2)) = self.carried.rk2_from.take()
            && x0.len() == pos.len()
        {
            let (x, v) = bundle::skipped_frame(
                (&x0, &v0),
                (pos, vel),
                &delta2,
                self.form(),
                self.net.gravity,
                self.net.frame_dt,
            );
            return (x, v, None);
        }
        if let Some((x2, v2)) = self.carried.stride_next.take()
            && x2.len() == pos.len()
        {
            return (x2, v2, None);
        }
        let scales = self
            .carried
            .scales
            .as_deref()
            .filter(|s| s.len() == pos.len() && !self.options.exact_gridding);
        let mut out = self.net.step(pos, vel, box_pos, box_normals, walls, scales);
        self.carried.scales = Some(std::mem::take(&mut out.scales));
        self.stats.add(&out.micelles);
        if self.options.rk2 {
            let delta2 = std::mem::take(&mut out.delta2);
            self.carried.rk2_from = Some(((pos.to_vec(), vel.to_vec()), delta2));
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
            self.carried.stride_next = Some((x, v.clone()));
            return (mid, v, Some(out));
        }
        (x, v, Some(out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use micelle_core::Walls;
    use micelle_learn::FRAME_DT;

    /// 600 particles falling and turning above a floor of 900 wall particles.
    fn falling_block() -> (Vec<[f32; 3]>, Vec<[f32; 3]>, Walls) {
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
        let vel = pos
            .iter()
            .map(|p| [0.5 * p[2], -0.3 - p[1], -0.5 * p[0]])
            .collect();
        let floor: Vec<[f32; 3]> = (0..900)
            .map(|i| {
                [
                    -0.6 + 0.04 * (i % 30) as f32,
                    0.0,
                    -0.6 + 0.04 * (i / 30) as f32,
                ]
            })
            .collect();
        let walls = Walls {
            normals: vec![[0.0, 1.0, 0.0]; floor.len()],
            pos: floor,
        };
        (pos, vel, walls)
    }

    /// Five frames of `net` from the falling block.
    fn frames(net: MicelleNet, options: NnRk2Options) -> (Vec<PosVel>, Vec<bool>) {
        let (mut x, mut v, walls) = falling_block();
        let grid = walls.grid(net.radius());
        let mut driver = NnRk2::new(net, options);
        let (mut out, mut calls) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            let call;
            (x, v, call) = driver.advance(&grid, &x, &v, &walls.pos, &walls.normals);
            out.push((x.clone(), v.clone()));
            calls.push(call.is_some());
        }
        (out, calls)
    }

    fn bits(f: &[PosVel]) -> Vec<u32> {
        f.iter()
            .flat_map(|(x, v)| x.iter().chain(v).flatten().map(|c| c.to_bits()))
            .collect()
    }

    #[test]
    fn a_zero_bundle_rolls_out_nn_rk2_bit_for_bit_and_a_trained_one_moves_the_skipped_frame() {
        for form in [Rk2Form::Gravity, Rk2Form::Paper, Rk2Form::Acceleration] {
            let rk2 = NnRk2Options {
                rk2: true,
                form,
                ..Default::default()
            };
            let (plain, calls) = frames(MicelleNet::init(4), rk2);
            assert_eq!(
                calls,
                [true, false, true, false, true],
                "two frames per call"
            );
            let bundled = NnRk2Options {
                form: Rk2Form::default(),
                ..rk2
            };
            let (zero, _) = frames(MicelleNet::init(4).with_bundle(form), bundled);
            assert_eq!(bits(&zero), bits(&plain), "{form:?}");
            // A head that answers: the skipped frames move, the called ones
            // stay until a call starts from a moved frame.
            let mut net = MicelleNet::init(4).with_bundle(form);
            net.bundle.as_mut().unwrap().head.dense.bias = vec![0.0, 1.28, 0.0];
            let (moved, _) = frames(net, bundled);
            assert_eq!(bits(&moved[..1]), bits(&plain[..1]));
            let dy = moved[1].0[7][1] - plain[1].0[7][1];
            assert!((dy - 0.01).abs() < 1e-5, "{form:?}: {dy}");
        }
    }

    #[test]
    fn a_stride_two_model_makes_the_midpoint_then_its_own_frame() {
        let mut net = MicelleNet::init(2);
        net.dt = 2.0 * FRAME_DT;
        assert_eq!(net.frames_per_step(), 2);
        let (pos0, vel0, walls) = falling_block();
        let grid = walls.grid(net.radius());
        let direct = net.step(&pos0, &vel0, &walls.pos, &walls.normals, &grid, None);
        let mut driver = NnRk2::new(net, NnRk2Options::default());
        let (x1, _, first) = driver.advance(&grid, &pos0, &vel0, &walls.pos, &walls.normals);
        let (x2, v2, second) = driver.advance(&grid, &x1, &vel0, &walls.pos, &walls.normals);
        assert!(first.is_some() && second.is_none());
        assert_eq!((x2.clone(), v2), (direct.pos, direct.vel));
        for (i, p) in x1.iter().enumerate() {
            for k in 0..3 {
                let mid = 0.5 * (pos0[i][k] + x2[i][k]);
                assert!((p[k] - mid).abs() < 1e-6, "particle {i}");
            }
        }
        assert_eq!(driver.stats.calls, 1);
    }
}
