//! NN-RK2 (docs/method.md §7) and the Micelle net as a solver: the frame without a
//! network call, the state a rollout carries between frames, and its micelle
//! statistics.

use super::*;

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

/// The state a Micelle-net rollout carries between frames: the scale factors
/// predicted by the last network call and, with NN-RK2, the frame before it.
#[derive(Clone, Debug, Default)]
pub struct MicelleRollout {
    /// Scales predicted at the last network call (None before the first).
    pub scales: Option<Vec<u8>>,
    /// x^n and v^n of the last network call while its NN-RK2 frame is still
    /// due, with a bundled net's correction Δ₂ of that frame (docs/method.md
    /// §7; empty without a bundle).
    pub rk2_from: Option<(PosVel, Vec<[f32; 3]>)>,
    /// A model with dt = 2/50 s ("Euler 2Δt"): the frame its last call made,
    /// due after the interpolated frame in between.
    pub stride_next: Option<PosVel>,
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
            let (x, v) = bundle::skipped_frame(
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
