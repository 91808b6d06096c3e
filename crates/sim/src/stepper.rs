//! A rollout that its caller steps one frame at a time (the Python binding's
//! `micelle.Simulator`): the solver, its start, the current state and frame,
//! with the rollout loop's emissions and blow-up check ([`checked_step`]), and a
//! failed step undone so that the caller keeps the last good frame.

use crate::plausibility::{FramePlausibility, Plausibility};
use crate::rollout::Quiet;
use crate::simulator::{State, StepFailure, checked_step};
use crate::{SimError, Simulator, SolverSpec, Start};

/// A solver stepping a state from a start, frame by frame.
pub struct Stepper {
    spec: SolverSpec,
    start: Start,
    sim: Box<dyn Simulator>,
    state: State,
    /// The state before the step under way, put back when it fails.
    before: State,
    frame: usize,
    gravity: Option<[f32; 3]>,
    measure: Plausibility,
}

/// Why [`Stepper::step`] made no frame: the frame, and the solver's error or
/// what was broken in the state it made.
#[derive(Debug)]
pub struct StepError {
    /// The frame that could not be made.
    pub frame: usize,
    /// Why.
    pub failure: StepFailure,
}

impl std::fmt::Display for StepError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "frame {}: {}", self.frame, self.failure)
    }
}

impl std::error::Error for StepError {}

/// Why a state handed to [`Stepper::set_state`] is refused, or `None`.
fn state_problem(state: &State) -> Option<String> {
    if state.pos.len() != state.vel.len() {
        return Some(format!(
            "{} positions but {} velocities",
            state.pos.len(),
            state.vel.len()
        ));
    }
    for (what, v) in [("position", &state.pos), ("velocity", &state.vel)] {
        if let Some(i) = v.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
            return Some(format!("particle {i}'s {what} is not finite: {:?}", v[i]));
        }
    }
    None
}

impl Stepper {
    /// `spec`'s solver at frame 0 of `start`. DFSPH's warnings go to stderr.
    pub fn new(spec: SolverSpec, start: Start) -> Result<Stepper, SimError> {
        let sim = spec.build(&start, &Quiet)?;
        Ok(Stepper {
            measure: Plausibility::new(&start.walls),
            state: start.state.clone(),
            before: State::default(),
            spec,
            start,
            sim,
            frame: 0,
            gravity: None,
        })
    }

    /// The current state.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Frames made since the start.
    pub fn frame(&self) -> usize {
        self.frame
    }

    /// The solver's name (`dfsph`, `micelle+rk2`, ...).
    pub fn label(&self) -> String {
        self.sim.label()
    }

    /// Where it started.
    pub fn start(&self) -> &Start {
        &self.start
    }

    /// Makes the next frame: the scene's emissions for it, then one step,
    /// checked. When the step fails the state and the solver are those of the
    /// last good frame again.
    pub fn step(&mut self) -> Result<(), StepError> {
        let k = self.frame + 1;
        self.before.clone_from(&self.state);
        if let Some(e) = self.start.emitted_at(k) {
            self.sim.emit(&mut self.state, &e.pos, &e.vel);
        }
        match checked_step(&mut self.sim, &mut self.state) {
            Ok(()) => {
                self.frame = k;
                Ok(())
            }
            Err(failure) => {
                let good = std::mem::take(&mut self.before);
                // The solver carries what the failed step made (DFSPH its own
                // particle arrays, NN-RK2 a due frame): it starts again from
                // the last good frame.
                if let Err(e) = self.restart_from(good) {
                    return Err(StepError {
                        frame: k,
                        failure: StepFailure::Solver(e),
                    });
                }
                Err(StepError { frame: k, failure })
            }
        }
    }

    /// Replaces the fluid (any number of particles) at the current frame; the
    /// solver starts afresh from it. Refused, with nothing changed, when
    /// [`state_problem`] finds one.
    pub fn set_state(&mut self, state: State) -> Result<(), SimError> {
        if let Some(why) = state_problem(&state) {
            return Err(SimError::Input(why));
        }
        self.restart_from(state)
    }

    /// Sets gravity (m/s²) for the following steps.
    pub fn set_gravity(&mut self, gravity: [f32; 3]) -> Result<(), SimError> {
        if !gravity.iter().all(|c| c.is_finite()) {
            return Err(SimError::Input(format!(
                "gravity must be three finite numbers, not {gravity:?}"
            )));
        }
        self.sim.set_gravity(gravity);
        self.gravity = Some(gravity);
        Ok(())
    }

    /// The plausibility numbers of the current frame (docs/method.md §8.2).
    pub fn plausibility(&mut self) -> FramePlausibility {
        self.measure
            .frame(self.frame as i64, &self.state.pos, &self.state.vel)
    }

    /// A new solver from `state` (each solver's arrays and carried frames are
    /// its own, so a new one is the one way to hand it a state), with the
    /// gravity set before.
    fn restart_from(&mut self, state: State) -> Result<(), SimError> {
        let mut start = self.start.clone();
        start.state = state;
        let mut sim = self.spec.build(&start, &Quiet)?;
        if let Some(g) = self.gravity {
            sim.set_gravity(g);
        }
        self.sim = sim;
        self.state = start.state;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dfsph::DfsphRun;

    fn dfsph_box() -> Stepper {
        let mut start = Start::default_box().unwrap();
        start.state.pos.truncate(200);
        start.state.vel.truncate(200);
        start.scene = None;
        Stepper::new(SolverSpec::Dfsph(DfsphRun::default()), start).unwrap()
    }

    #[test]
    fn steps_count_frames_and_a_refused_state_changes_nothing() {
        let mut s = dfsph_box();
        s.step().unwrap();
        assert_eq!(s.frame(), 1);
        let kept = s.state().clone();
        let mut bad = kept.clone();
        bad.pos[7][1] = f32::NAN;
        let e = s.set_state(bad).unwrap_err().to_string();
        assert!(e.contains("particle 7's position is not finite"), "{e}");
        let e = s
            .set_state(State::new(kept.pos.clone(), kept.vel[1..].to_vec()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("200 positions but 199 velocities"), "{e}");
        assert_eq!(s.state(), &kept);
        assert!(s.set_gravity([0.0, f32::INFINITY, 0.0]).is_err());
        // A state handed over is the one the solver steps on.
        let mut lifted = kept.clone();
        for p in &mut lifted.pos {
            p[1] += 0.1;
        }
        s.set_state(lifted.clone()).unwrap();
        assert_eq!(s.state(), &lifted);
        s.step().unwrap();
        assert_eq!(s.frame(), 2);
        let mean_y = |st: &State| st.pos.iter().map(|p| p[1] as f64).sum::<f64>() / 200.0;
        assert!(mean_y(s.state()) > mean_y(&kept) + 0.05);
    }

    #[test]
    fn a_failed_step_leaves_the_last_good_frame() {
        let mut s = dfsph_box();
        s.step().unwrap();
        let good = s.state().clone();
        // A particle thrown faster than the blow-up speed breaks the next frame.
        let mut thrown = good.clone();
        thrown.vel[3] = [0.0, 5e3, 0.0];
        s.set_state(thrown.clone()).unwrap();
        let e = s.step().unwrap_err();
        assert_eq!(e.frame, 2);
        assert!(e.to_string().starts_with("frame 2: "), "{e}");
        assert_eq!(s.state(), &thrown);
        assert_eq!(s.frame(), 1);
    }
}
