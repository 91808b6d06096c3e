//! The skipped frame that the network answers (docs/method.md §7, "Bundled";
//! temporal bundling as in Brandstetter et al. 2022): one call of a bundled
//! Micelle net at frame n gives n+1 as before and n+2 as NN-RK2's
//! extrapolation plus the call's second output Δ₂; the next call starts from
//! that n+2. Training runs the loop the model runs in: two calls, four frames,
//! the position loss on each.
//!
//! ```text
//! a call from (a, u):  y  = x*(a, u) + Δx,   w  = (y − a) / dt
//!                      ŷ, ŵ = E_form((a, u), (y, w))            (nn_rk2)
//!                      y₂ = ŷ + Δ₂,          w₂ = ŵ + Δ₂ / dt   (= (y₂ − y) / dt)
//! E_gravity: ŷ = 2y − a + g dt²,  ŵ = w + g dt      E_paper: the same without g
//! E_accel:   ŵ = 2w − u,          ŷ = y + dt ŵ
//! ```

use super::{MicelleNet, PosVel, Rk2Form, nn_rk2};
use crate::layers::POSITION_SCALE;
use crate::train::{LossParts, Sample, Trainable, step_loss};

/// NN-RK2's frame n+2 (docs/method.md §7) from a call's input `from` and its
/// output `(pos, vel)`, corrected by the call's `delta2` (empty: none). Where
/// Δ₂ is 0 the frame is NN-RK2's bit for bit (a −0.0 stays −0.0).
pub fn skipped_frame(
    from: (&[[f32; 3]], &[[f32; 3]]),
    (pos, vel): (&[[f32; 3]], &[[f32; 3]]),
    delta2: &[[f32; 3]],
    form: Rk2Form,
    g: [f32; 3],
    dt: f32,
) -> PosVel {
    let (mut x, mut v) = nn_rk2(from, pos, vel, form, g, dt);
    for ((x, v), d) in x.iter_mut().zip(v.iter_mut()).zip(delta2) {
        for k in 0..3 {
            if d[k] != 0.0 {
                x[k] += d[k];
                v[k] += d[k] / dt;
            }
        }
    }
    (x, v)
}

/// The gradients a bundled call's two frames send back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CallGradients {
    /// dL/dy, the call's frame n+1, by every path (its own loss, the
    /// extrapolation, w = (y − a)/dt): what the network's backward takes.
    pub pos: Vec<[f32; 3]>,
    /// dL/dΔ₂.
    pub delta2: Vec<[f32; 3]>,
    /// dL/da and dL/du through the extrapolation and w only; the network's
    /// own paths (x* = a + dt u + ½ dt² g, v* = u + dt g) the caller adds.
    pub from_pos: Vec<[f32; 3]>,
    /// See `from_pos`.
    pub from_vel: Vec<[f32; 3]>,
}

/// Backward of a bundled call's frames for dL/dy (`g1`), dL/dy₂ (`g2`) and
/// dL/dw₂ (`gv2`; None: no loss on it).
pub fn call_backward(
    form: Rk2Form,
    dt: f32,
    g1: &[[f32; 3]],
    g2: &[[f32; 3]],
    gv2: Option<&[[f32; 3]]>,
) -> CallGradients {
    let n = g1.len();
    let mut out = CallGradients {
        pos: Vec::with_capacity(n),
        delta2: Vec::with_capacity(n),
        from_pos: Vec::with_capacity(n),
        from_vel: Vec::with_capacity(n),
    };
    for i in 0..n {
        let gw2 = gv2.map_or([0.0; 3], |g| g[i]);
        let (mut y, mut d, mut a, mut u) = ([0f32; 3], [0f32; 3], [0f32; 3], [0f32; 3]);
        for k in 0..3 {
            let (gy2, gw2) = (g2[i][k], gw2[k]);
            d[k] = gy2 + gw2 / dt;
            // Through E_form onto y, w, a, u.
            let (gy, gw, ga, gu) = match form {
                Rk2Form::Gravity | Rk2Form::Paper => (2.0 * gy2, gw2, -gy2, 0.0),
                Rk2Form::Acceleration => {
                    let gw_hat = gw2 + dt * gy2;
                    (gy2, 2.0 * gw_hat, 0.0, -gw_hat)
                }
            };
            // w = (y − a) / dt.
            y[k] = g1[i][k] + gy + gw / dt;
            a[k] = ga - gw / dt;
            u[k] = gu;
        }
        out.pos.push(y);
        out.delta2.push(d);
        out.from_pos.push(a);
        out.from_vel.push(u);
    }
    out
}

/// The loss of a bundled net on one sample (frames t … t+4) in the loop it runs
/// in: call 1 at frame t gives t+1 and t+2, call 2 from that t+2 (on the
/// micelles of call 1's scales) gives t+3 and t+4. The loss is `weight · (128 ·
/// ¼ Σ L_k + λ · ½ (CE_1 + CE_2))`: the position loss of each frame (weighted by
/// the fluid neighbours at its call's x*) and each call's scale cross-entropy
/// against the frame the next call grids on (t+2, t+4). Accumulates the
/// gradients into `grad`.
pub fn bundled_loss(net: &MicelleNet, s: &Sample, weight: f64, grad: &mut MicelleNet) -> LossParts {
    let form = net
        .bundle
        .as_ref()
        .expect("bundled_loss takes a bundled net")
        .form;
    let [(pos3, _), (pos4, vel4)] = &s.later[..] else {
        panic!("a bundled net's sample holds frames t+3 and t+4");
    };
    let (g, dt) = (net.gravity, net.dt);
    let grid = s.walls.grid(net.wall_radius());
    let c1 = net.forward_step(&s.pos0, &s.vel0, &s.walls, &grid, None);
    let (x2, v2) = skipped_frame(
        (&s.pos0, &s.vel0),
        (&c1.pos, &c1.vel),
        &c1.trace.delta2,
        form,
        g,
        dt,
    );
    let c2 = net.forward_step(&x2, &v2, &s.walls, &grid, Some(&c1.trace));
    let (x4, _) = skipped_frame(
        (&x2, &v2),
        (&c2.pos, &c2.vel),
        &c2.trace.delta2,
        form,
        g,
        dt,
    );
    let scale = weight * POSITION_SCALE as f64 * 0.25;
    let (l1, g1) = step_loss(&c1.pos, &s.pos1, &c1.neighbour_counts, scale);
    let (l2, g2) = step_loss(&x2, &s.pos2, &c1.neighbour_counts, scale);
    let (l3, g3) = step_loss(&c2.pos, pos3, &c2.neighbour_counts, scale);
    let (l4, g4) = step_loss(&x4, pos4, &c2.neighbour_counts, scale);
    let es = net.extra_loss_scale(weight);
    let (e1, ge1) = net.extra_loss(&c1.trace, &s.pos2, &s.vel2, &s.walls, es);
    let (e2, ge2) = net.extra_loss(&c2.trace, pos4, vel4, &s.walls, es);
    let normals = &s.walls.normals;
    // Call 2, then what reaches its input (x2, v2): through its frames, its
    // x* = x2 + dt v2 + c (positions in the convs get no gradient) and v* = v2 + dt g.
    let b2 = call_backward(form, dt, &g3, &g4, None);
    let dv_star = net.step_backward(&c2.trace, normals, &b2.pos, &b2.delta2, &ge2, grad, true);
    let mut gx2 = g2;
    let mut gv2 = b2.from_vel;
    for i in 0..gx2.len() {
        for k in 0..3 {
            gx2[i][k] += b2.from_pos[i][k] + b2.pos[i][k];
            gv2[i][k] += dt * b2.pos[i][k] + dv_star[i][k];
        }
    }
    // Call 1: its frame t+2 is call 2's input; its input is data.
    let b1 = call_backward(form, dt, &g1, &gx2, Some(&gv2));
    net.step_backward(&c1.trace, normals, &b1.pos, &b1.delta2, &ge1, grad, false);
    LossParts {
        position: scale * (l1 + l2 + l3 + l4),
        scale: es * (e1 + e2),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scalar of every output of a call's two frames, for finite differences.
    fn frames_loss(
        form: Rk2Form,
        dt: f32,
        (a, u): ([f32; 3], [f32; 3]),
        y: [f32; 3],
        d: [f32; 3],
        (c1, c2, c3): ([f64; 3], [f64; 3], [f64; 3]),
    ) -> f64 {
        let w: [f32; 3] = std::array::from_fn(|k| (y[k] - a[k]) / dt);
        let (x2, v2) = skipped_frame(
            (&[a], &[u]),
            (&[y], &[w]),
            &[d],
            form,
            [0.0, -9.81, 0.0],
            dt,
        );
        (0..3)
            .map(|k| c1[k] * y[k] as f64 + c2[k] * x2[0][k] as f64 + c3[k] * v2[0][k] as f64)
            .sum()
    }

    #[test]
    fn the_skipped_frames_gradients_match_finite_differences_in_every_form() {
        let (dt, e) = (0.02f32, 1e-3f32);
        let (a, u) = ([0.1f32, 0.5, -0.2], [0.3f32, -1.0, 0.2]);
        let (y, d) = ([0.105f32, 0.48, -0.195], [0.002f32, -0.001, 0.0005]);
        let c = ([0.3, -0.7, 1.1], [1.3, 0.4, -0.9], [0.05, -0.02, 0.03]);
        for form in [Rk2Form::Gravity, Rk2Form::Paper, Rk2Form::Acceleration] {
            let f32s = |v: [f64; 3]| v.map(|x| x as f32);
            let b = call_backward(form, dt, &[f32s(c.0)], &[f32s(c.1)], Some(&[f32s(c.2)]));
            let fd = |bump: &dyn Fn(f32) -> f64| (bump(e) - bump(-e)) / (2.0 * e as f64);
            for k in 0..3 {
                let at = |arr: [f32; 3], h: f32| {
                    let mut v = arr;
                    v[k] += h;
                    v
                };
                let checks = [
                    (
                        "y",
                        b.pos[0][k],
                        fd(&|h| frames_loss(form, dt, (a, u), at(y, h), d, c)),
                    ),
                    (
                        "d",
                        b.delta2[0][k],
                        fd(&|h| frames_loss(form, dt, (a, u), y, at(d, h), c)),
                    ),
                    // y's own loss term c1 is the caller's; a and u enter only
                    // through w and the extrapolation here.
                    (
                        "a",
                        b.from_pos[0][k],
                        fd(&|h| frames_loss(form, dt, (at(a, h), u), y, d, c)),
                    ),
                    (
                        "u",
                        b.from_vel[0][k],
                        fd(&|h| frames_loss(form, dt, (a, at(u, h)), y, d, c)),
                    ),
                ];
                for (what, an, fd) in checks {
                    approx::assert_relative_eq!(an as f64, fd, max_relative = 2e-2, epsilon = 2e-2);
                    let _ = what;
                }
            }
        }
    }

    #[test]
    fn a_zero_correction_is_nn_rk2_bit_for_bit() {
        let a = vec![[0.1f32, -0.0, 0.3], [0.0, 0.2, -0.1]];
        let u = vec![[0.0f32, -0.0, 1.0], [0.5, 0.0, 0.0]];
        let y = vec![[0.11f32, -0.0, 0.32], [0.01, 0.19, -0.1]];
        let w = vec![[0.5f32, -0.0, 1.0], [0.5, -0.5, 0.0]];
        for form in [Rk2Form::Gravity, Rk2Form::Paper, Rk2Form::Acceleration] {
            let (x, v) = nn_rk2((&a, &u), &y, &w, form, [0.0, 0.0, 0.0], 0.02);
            let zero = vec![[0.0f32; 3]; 2];
            let (bx, bv) = skipped_frame((&a, &u), (&y, &w), &zero, form, [0.0; 3], 0.02);
            let bits = |f: &[[f32; 3]]| f.iter().flatten().map(|c| c.to_bits()).collect::<Vec<_>>();
            assert_eq!((bits(&bx), bits(&bv)), (bits(&x), bits(&v)), "{form:?}");
            let (cx, _) = skipped_frame((&a, &u), (&y, &w), &[], form, [0.0; 3], 0.02);
            assert_eq!(bits(&cx), bits(&x));
        }
    }
}
