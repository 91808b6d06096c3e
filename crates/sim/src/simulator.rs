//! The one interface every solver has here: a [`Simulator`] advances a shared
//! [`State`] in place, one output frame (1/50 s) at a time.

use crate::SimError;
use crate::obstacle::Obstacle;
use serde::Serialize;

/// Positions and velocities of the fluid particles of one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct State {
    /// Positions (m).
    pub pos: Vec<[f32; 3]>,
    /// Velocities (m/s).
    pub vel: Vec<[f32; 3]>,
}

impl State {
    /// A state of the given particles.
    pub fn new(pos: Vec<[f32; 3]>, vel: Vec<[f32; 3]>) -> State {
        State { pos, vel }
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Appends particles (an emitter).
    pub fn extend(&mut self, pos: &[[f32; 3]], vel: &[[f32; 3]]) {
        self.pos.extend_from_slice(pos);
        self.vel.extend_from_slice(vel);
    }

    /// Keeps the particles whose position passes `keep` (in order); returns how
    /// many were taken out.
    pub fn retain(&mut self, keep: impl Fn(&[f32; 3]) -> bool) -> usize {
        let kept: Vec<bool> = self.pos.iter().map(keep).collect();
        let mut k = kept.iter();
        self.vel.retain(|_| *k.next().unwrap_or(&true));
        let mut k = kept.iter();
        self.pos.retain(|_| *k.next().unwrap_or(&true));
        kept.iter().filter(|&&k| !k).count()
    }
}

/// A rollout with a particle faster than this (m/s) has exploded.
pub const EXPLODED_SPEED: f32 = 1000.0;

/// Why a rolled-out state is broken, naming the first bad particle: a non-finite
/// position or velocity, or a speed over [`EXPLODED_SPEED`].
pub fn blowup(state: &State) -> Option<String> {
    let (x, v) = (&state.pos, &state.vel);
    if let Some(i) = x
        .iter()
        .chain(v)
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Some(format!(
            "particle {} has a non-finite position or velocity",
            i % x.len().max(1)
        ));
    }
    v.iter()
        .position(|v| v[0] * v[0] + v[1] * v[1] + v[2] * v[2] > EXPLODED_SPEED * EXPLODED_SPEED)
        .map(|i| {
            format!("the rollout exploded (particle {i} moves faster than {EXPLODED_SPEED} m/s)")
        })
}

/// A solver of the fluid in its container: DFSPH, the CConv network, the Micelle
/// net, or any of them projected back into the container
/// ([`crate::projection::Projected`]). It owns its walls and whatever it carries
/// from frame to frame.
pub trait Simulator {
    /// Its name in summaries: `dfsph`, `cconv`, `micelle`, `micelle+rk2`.
    fn label(&self) -> String;

    /// Advances `state` by one output frame (1/50 s).
    fn step(&mut self, state: &mut State) -> Result<(), SimError>;

    /// Adds emitted particles to `state` (and to the solver's own arrays).
    fn emit(&mut self, state: &mut State, pos: &[[f32; 3]], vel: &[[f32; 3]]) {
        state.extend(pos, vel);
    }

    /// Sets gravity (m/s²) for the following steps: the container tilted or
    /// shaken (`micelle serve`). The networks apply it in their explicit step
    /// (docs/cconv_spec.md §1.2), DFSPH as its body force.
    fn set_gravity(&mut self, gravity: [f32; 3]);

    /// Puts a moving obstacle into the container for the following steps, or
    /// takes it out (`None`): its particles join the container's walls.
    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>);

    /// Forgets what it carries between frames (predicted scales, a due NN-RK2
    /// frame), so that the next step starts afresh from any state.
    fn restart(&mut self) {}

    /// What the solver did so far, for the rollout's summary.
    fn report(&self) -> SolverReport;
}

impl<S: Simulator + ?Sized> Simulator for Box<S> {
    fn label(&self) -> String {
        (**self).label()
    }
    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        (**self).step(state)
    }
    fn emit(&mut self, state: &mut State, pos: &[[f32; 3]], vel: &[[f32; 3]]) {
        (**self).emit(state, pos, vel)
    }
    fn set_gravity(&mut self, gravity: [f32; 3]) {
        (**self).set_gravity(gravity)
    }
    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        (**self).set_obstacle(obstacle)
    }
    fn restart(&mut self) {
        (**self).restart()
    }
    fn report(&self) -> SolverReport {
        (**self).report()
    }
}

/// Solver-specific facts of a rollout.
#[derive(Clone, Debug, Serialize, PartialEq)]
#[serde(untagged)]
pub enum SolverReport {
    /// DFSPH's steps, iterations and density errors.
    Dfsph(Box<crate::dfsph::DfsphReport>),
    /// A learned solver's projection and micelles.
    Learned(LearnedReport),
}

/// What a learned rollout reports besides its timings.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct LearnedReport {
    /// Particles were projected back into the container after every frame.
    pub project: bool,
    /// Particle-frames that the projection moved.
    pub projected_particle_frames: usize,
    /// The Micelle net's micelles over its network calls.
    pub micelle_stats: Option<micelle_learn::micelle_net::MicelleStats>,
}
