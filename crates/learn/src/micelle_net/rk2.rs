//! NN-RK2 (docs/method.md §7): the frame without a network call, in each of
//! its forms (the rollout driver that uses it is `micelle_sim::nn_rk2`; the
//! bundled net's training here uses it too).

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
