//! The one interface every solver has here: a [`Simulator`] advances a shared
//! [`State`] in place, one output frame (1/50 s) at a time.

use crate::SimError;
use crate::obstacle::Obstacle;
use serde::Serialize;
use std::any::Any;
use std::fmt;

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
fn blowup(state: &State) -> Option<String> {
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

/// Why a frame could not be had: the solver failed, or the state it made is
/// broken ([`blowup`]).
#[derive(Debug)]
pub enum StepFailure {
    /// The solver's own error.
    Solver(SimError),
    /// The state after the step is broken.
    Broken(String),
}

impl fmt::Display for StepFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StepFailure::Solver(e) => e.fmt(f),
            StepFailure::Broken(why) => f.write_str(why),
        }
    }
}

/// Steps `sim` one frame and checks what it made: the one blow-up check of every
/// rollout (the rollout loop, evaluation, on-policy data, `serve`).
pub fn checked_step<S: Simulator + ?Sized>(
    sim: &mut S,
    state: &mut State,
) -> Result<(), StepFailure> {
    sim.step(state).map_err(StepFailure::Solver)?;
    blowup(state).map_or(Ok(()), |why| Err(StepFailure::Broken(why)))
}

/// A solver of the fluid in its container: DFSPH, the CConv network, the Micelle
/// net, or any of them projected back into the container
/// ([`crate::projection::Projected`]). It owns its walls and whatever it carries
/// from frame to frame.
/// `Send`, so that it can step on a thread without Python's lock (`micelle.Simulator`
/// releases it while Rust works).
pub trait Simulator: Send {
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
    fn report(&self) -> Box<dyn SolverReport>;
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
    fn report(&self) -> Box<dyn SolverReport> {
        (**self).report()
    }
}

/// What a solver did over a rollout, beside the rollout's own figures: each
/// solver's typed report, which serialises into the summary's JSON and prints its
/// own lines (`Display`), so that this module names no solver. Every
/// `Serialize + Display` type of the solvers is one; a caller that knows the
/// solver reads the fields through [`downcast_ref`](dyn SolverReport::downcast_ref).
pub trait SolverReport: Any + fmt::Debug + fmt::Display + Send + Sync {
    /// The report's fields, as the summary's JSON holds them.
    fn to_json(&self) -> serde_json::Value;
    /// A copy, for summaries that are cloned.
    fn clone_report(&self) -> Box<dyn SolverReport>;
}

impl<T> SolverReport for T
where
    T: Serialize + Clone + fmt::Debug + fmt::Display + Send + Sync + 'static,
{
    fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("a solver report serialises")
    }
    fn clone_report(&self) -> Box<dyn SolverReport> {
        Box::new(self.clone())
    }
}

impl dyn SolverReport {
    /// The report as the solver's own type, if it is one.
    pub fn downcast_ref<T: SolverReport>(&self) -> Option<&T> {
        (self as &dyn Any).downcast_ref()
    }

    /// The report as the solver's own type, to change, if it is one.
    pub fn downcast_mut<T: SolverReport>(&mut self) -> Option<&mut T> {
        (self as &mut dyn Any).downcast_mut()
    }
}

impl Clone for Box<dyn SolverReport> {
    fn clone(&self) -> Self {
        // On the report inside: the box is itself `Serialize + Clone + Display`,
        // so `self.clone_report()` would box the box, forever.
        (**self).clone_report()
    }
}

impl Serialize for Box<dyn SolverReport> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        (**self).to_json().serialize(s)
    }
}
