//! Optional projection of a learned rollout back inside its container. CConv-type
//! networks can let particles tunnel through walls; this keeps every particle
//! centre at least one particle radius inside the walls' bounding box, and stops
//! the velocity along each axis where it had to be clamped (an inelastic wall).
//! It assumes an axis-aligned box container (Box.obj: the default and 6K-box
//! scenes); for other shapes it only bounds the fluid by the walls' box.

use crate::learned::LearnedReport;
use crate::obstacle::Obstacle;
use crate::simulator::{SolverReport, State};
use crate::{SimError, Simulator};
use micelle_core::Walls;

/// A simulator whose every output frame is projected into the container box.
#[derive(Clone, Debug)]
pub struct Projected<S> {
    /// The learned simulator.
    pub inner: S,
    lo: [f32; 3],
    hi: [f32; 3],
    moved: usize,
}

impl<S> Projected<S> {
    /// Projection into the box of `walls`, shrunk by the particle radius.
    pub fn new(inner: S, walls: &Walls) -> Projected<S> {
        let (lo, hi) = walls.inner_bounds(micelle_core::PARTICLE_RADIUS);
        Projected {
            inner,
            lo,
            hi,
            moved: 0,
        }
    }
}

/// Particles not inside `[lo, hi]` (on every axis).
pub fn count_outside(pos: &[[f32; 3]], lo: [f32; 3], hi: [f32; 3]) -> usize {
    pos.iter()
        .filter(|p| !(0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]))
        .count()
}

/// Clamps each particle into `[lo, hi]`; zeroes the velocity along a clamped
/// axis. Returns how many particles were moved.
pub fn project_into(
    pos: &mut [[f32; 3]],
    vel: &mut [[f32; 3]],
    lo: [f32; 3],
    hi: [f32; 3],
) -> usize {
    let mut moved = 0;
    for (p, v) in pos.iter_mut().zip(vel.iter_mut()) {
        let mut hit = false;
        for a in 0..3 {
            if lo[a] > hi[a] || !p[a].is_finite() {
                continue;
            }
            if p[a] < lo[a] || p[a] > hi[a] {
                p[a] = p[a].clamp(lo[a], hi[a]);
                v[a] = 0.0;
                hit = true;
            }
        }
        moved += hit as usize;
    }
    moved
}

impl<S: Simulator> Simulator for Projected<S> {
    fn label(&self) -> String {
        self.inner.label()
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        self.inner.step(state)?;
        self.moved += project_into(&mut state.pos, &mut state.vel, self.lo, self.hi);
        Ok(())
    }

    fn emit(&mut self, state: &mut State, pos: &[[f32; 3]], vel: &[[f32; 3]]) {
        self.inner.emit(state, pos, vel)
    }

    fn set_gravity(&mut self, gravity: [f32; 3]) {
        self.inner.set_gravity(gravity)
    }

    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        self.inner.set_obstacle(obstacle)
    }

    fn restart(&mut self) {
        self.inner.restart()
    }

    fn report(&self) -> Box<dyn SolverReport> {
        let mut report = self.inner.report();
        if let Some(r) = report.downcast_mut::<LearnedReport>() {
            r.project = true;
            r.projected_particle_frames += self.moved;
        }
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn particles_outside_are_clamped_and_stopped_along_that_axis_only() {
        let walls = Walls {
            pos: vec![[-1.0, 0.0, -1.0], [1.0, 2.0, 1.0]],
            normals: vec![[0.0, 1.0, 0.0]; 2],
        };
        let (lo, hi) = walls.inner_bounds(0.025);
        let mut x = vec![[0.0, 1.0, 0.0], [1.2, -0.5, 0.3]];
        let mut v = vec![[1.0, 1.0, 1.0], [2.0, -3.0, 0.5]];
        assert_eq!(project_into(&mut x, &mut v, lo, hi), 1);
        assert_eq!(x[0], [0.0, 1.0, 0.0]);
        assert_eq!(v[0], [1.0, 1.0, 1.0]);
        assert_eq!(x[1], [0.975, 0.025, 0.3]);
        assert_eq!(v[1], [0.0, 0.0, 0.5]);
    }
}
