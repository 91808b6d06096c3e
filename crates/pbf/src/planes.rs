//! Collision planes as FleX has them, and a sphere (`NvFlexParams::planes`, `n·x + d ≥ 0` is
//! inside): a particle is pushed back to `collisionDistance` from each plane,
//! and its tangential motion over the substep is reduced by Coulomb friction
//! proportional to the push (`dynamicFriction`, position-based friction of
//! Macklin et al. 2014; docs/pbf.md, "Collisions").

use serde::{Deserialize, Serialize};

/// A plane `normal · x + offset = 0` whose inside is `normal · x + offset ≥ 0`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    /// Unit normal, pointing inside (into the fluid's domain).
    pub normal: [f32; 3],
    /// Offset d (m).
    pub offset: f32,
}

impl Plane {
    /// The plane through `point` with inward unit normal `normal`.
    pub fn through(point: [f32; 3], normal: [f32; 3]) -> Plane {
        Plane {
            normal,
            offset: -dot(normal, point),
        }
    }

    /// Signed distance of `x` (m), positive inside.
    #[inline(always)]
    pub fn distance(&self, x: [f32; 3]) -> f32 {
        dot(self.normal, x) + self.offset
    }

    /// FleX's five planes of an open-topped box `[lower, upper]` (the floor
    /// at `lower.y`, walls at its x and z faces, no ceiling).
    pub fn open_box(lower: [f32; 3], upper: [f32; 3]) -> Vec<Plane> {
        vec![
            Plane::through(lower, [0.0, 1.0, 0.0]),
            Plane::through(lower, [0.0, 0.0, 1.0]),
            Plane::through(lower, [1.0, 0.0, 0.0]),
            Plane::through(upper, [-1.0, 0.0, 0.0]),
            Plane::through(upper, [0.0, 0.0, -1.0]),
        ]
    }
}

/// A solid sphere the fluid flows around (`micelle serve`'s pushing sphere).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sphere {
    /// Centre (m).
    pub centre: [f32; 3],
    /// Radius (m).
    pub radius: f32,
}

/// Pushes `x` (this substep's predicted position; `prev` where it was at the
/// substep's start) out of every plane, and out of `sphere`, to `distance`
/// from it, with friction `mu`. Returns whether it touched one.
#[inline]
pub fn collide(
    planes: &[Plane],
    sphere: Option<&Sphere>,
    x: &mut [f32; 3],
    prev: [f32; 3],
    distance: f32,
    mu: f32,
) -> bool {
    let mut touched = false;
    for p in planes {
        let depth = distance - p.distance(*x);
        if depth > 0.0 {
            touched = true;
            push(x, prev, p.normal, depth, mu);
        }
    }
    if let Some(s) = sphere {
        let d = sub(*x, s.centre);
        let r = dot(d, d).sqrt();
        let depth = s.radius + distance - r;
        if depth > 0.0 && r > 0.0 {
            touched = true;
            push(x, prev, d.map(|c| c / r), depth, mu);
        }
    }
    touched
}

/// Moves `x` by `depth` along the unit normal `n`, then takes `mu · depth` off
/// its motion along the surface since `prev` (all of it when that is less:
/// static friction at zero).
#[inline(always)]
fn push(x: &mut [f32; 3], prev: [f32; 3], n: [f32; 3], depth: f32, mu: f32) {
    for c in 0..3 {
        x[c] += depth * n[c];
    }
    if mu > 0.0 {
        let d = sub(*x, prev);
        let dn = dot(d, n);
        let t = [d[0] - dn * n[0], d[1] - dn * n[1], d[2] - dn * n[2]];
        let len = dot(t, t).sqrt();
        if len > 0.0 {
            let f = (mu * depth / len).min(1.0);
            for c in 0..3 {
                x[c] -= f * t[c];
            }
        }
    }
}

#[inline(always)]
pub(crate) fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub(crate) fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_particle_below_the_floor_ends_collision_distance_above_it() {
        let planes = Plane::open_box([0.0; 3], [1.0, 0.0, 1.0]);
        let mut x = [0.5, -0.02, 0.5];
        assert!(collide(&planes, None, &mut x, [0.5, 0.05, 0.5], 0.01, 0.0));
        assert!((x[1] - 0.01).abs() < 1e-7, "{x:?}");
        // Inside and far from every plane: untouched.
        let mut y = [0.5, 0.3, 0.5];
        let y0 = y;
        assert!(!collide(&planes, None, &mut y, y0, 0.01, 0.5));
        assert_eq!(y, [0.5, 0.3, 0.5]);
        // A corner: both walls.
        let mut z = [-0.1, 0.2, -0.1];
        collide(&planes, None, &mut z, [0.1, 0.2, 0.1], 0.01, 0.0);
        assert!(
            (z[0] - 0.01).abs() < 1e-7 && (z[2] - 0.01).abs() < 1e-7,
            "{z:?}"
        );
        // Inside a sphere: out to its radius plus the distance.
        let ball = Sphere {
            centre: [0.5, 0.5, 0.5],
            radius: 0.1,
        };
        let mut w = [0.55, 0.5, 0.5];
        let w0 = w;
        assert!(collide(&planes, Some(&ball), &mut w, w0, 0.01, 0.0));
        assert!((w[0] - 0.61).abs() < 1e-6, "{w:?}");
    }

    #[test]
    fn friction_slows_sliding_in_proportion_to_the_push() {
        let floor = [Plane::through([0.0; 3], [0.0, 1.0, 0.0])];
        let prev = [0.0, 0.01, 0.0];
        let mut free = [0.1, -0.01, 0.0];
        collide(&floor, None, &mut free, prev, 0.01, 0.0);
        let mut rough = [0.1, -0.01, 0.0];
        collide(&floor, None, &mut rough, prev, 0.01, 0.5);
        assert!((free[0] - 0.1).abs() < 1e-7);
        // Depth 0.02, μ 0.5: 0.01 of the 0.1 slide is taken off.
        assert!((rough[0] - 0.09).abs() < 1e-6, "{rough:?}");
        let mut stuck = [0.001, -0.01, 0.0];
        collide(&floor, None, &mut stuck, prev, 0.01, 0.5);
        assert!(stuck[0].abs() < 1e-7, "{stuck:?}");
    }
}
