//! Optional projection of a learned rollout back inside its container. CConv-type
//! networks can let particles tunnel through walls; this keeps every particle
//! centre at least one particle radius inside the walls' bounding box, and stops
//! the velocity along each axis where it had to be clamped (an inelastic wall).
//! It assumes an axis-aligned box container (Box.obj: the default and 6K-box
//! scenes); for other shapes it only bounds the fluid by the walls' box.

use crate::eval::Simulator;

/// A simulator whose every output frame is projected into the container box.
#[derive(Clone, Debug)]
pub struct Projected<S> {
    /// The learned simulator.
    pub inner: S,
    /// Distance kept from the walls (m); the particle radius by default.
    pub margin: f32,
}

impl<S> Projected<S> {
    /// Projection with the particle radius as margin.
    pub fn new(inner: S) -> Projected<S> {
        Projected {
            inner,
            margin: micelle_core::PARTICLE_RADIUS,
        }
    }
}

/// The walls' bounding box shrunk by `margin` on every side.
pub fn inner_bounds(box_pos: &[[f32; 3]], margin: f32) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in box_pos {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo.map(|l| l + margin), hi.map(|h| h - margin))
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
    type SceneState = (S::SceneState, [f32; 3], [f32; 3]);
    type RolloutState = S::RolloutState;

    fn prepare(&self, box_pos: &[[f32; 3]]) -> Self::SceneState {
        let (lo, hi) = inner_bounds(box_pos, self.margin);
        (self.inner.prepare(box_pos), lo, hi)
    }

    fn step(
        &self,
        scene: &Self::SceneState,
        rollout: &mut Self::RolloutState,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (mut x, mut v) = self
            .inner
            .step(&scene.0, rollout, pos, vel, box_pos, box_normals);
        project_into(&mut x, &mut v, scene.1, scene.2);
        (x, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn particles_outside_are_clamped_and_stopped_along_that_axis_only() {
        let walls = [[-1.0, 0.0, -1.0], [1.0, 2.0, 1.0]];
        let (lo, hi) = inner_bounds(&walls, 0.025);
        let mut x = vec![[0.0, 1.0, 0.0], [1.2, -0.5, 0.3]];
        let mut v = vec![[1.0, 1.0, 1.0], [2.0, -3.0, 0.5]];
        assert_eq!(project_into(&mut x, &mut v, lo, hi), 1);
        assert_eq!(x[0], [0.0, 1.0, 0.0]);
        assert_eq!(v[0], [1.0, 1.0, 1.0]);
        assert_eq!(x[1], [0.975, 0.025, 0.3]);
        assert_eq!(v[1], [0.0, 0.0, 0.5]);
    }
}
