//! Physical checks of the DFSPH solver on small scenes in Box.obj.

use micelle_core::mesh;
use micelle_dfsph::{DfsphError, DfsphParams, DfsphSolver};

/// A block of `nx·ny·nz` particles on the 2r lattice with its lowest corner at `lo`.
fn block(lo: [f32; 3], n: [usize; 3], v: [f32; 3]) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let d = 0.05;
    let mut x = Vec::new();
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                x.push([
                    lo[0] + i as f32 * d,
                    lo[1] + j as f32 * d,
                    lo[2] + k as f32 * d,
                ]);
            }
        }
    }
    let v = vec![v; x.len()];
    (x, v)
}

#[test]
fn free_fall_is_ballistic_and_internal_forces_conserve_momentum() {
    let walls = mesh::builtin("Box.obj").unwrap();
    // Far from every wall, with relative motion so that pressure and viscosity act.
    let (x, mut v) = block([-0.2, 2.5, -0.2], [8, 8, 8], [0.0; 3]);
    for (i, vi) in v.iter_mut().enumerate() {
        let t = i as f32 * 0.37;
        *vi = [0.3 * t.sin(), 0.2 * t.cos(), -0.25 * (1.3 * t).sin()];
    }
    let n = x.len() as f64;
    let p0: [f64; 3] = std::array::from_fn(|a| v.iter().map(|v| v[a] as f64).sum::<f64>() / n);
    let mut s = DfsphSolver::new(&walls, x, v, DfsphParams::default(), 0);
    let steps = 100;
    let mut iterations = 0;
    for _ in 0..steps {
        iterations += s.step().unwrap().pressure_iterations;
    }
    assert!(iterations >= 2 * steps, "the density solve ran");
    let (_, v) = s.state();
    let p1: [f64; 3] = std::array::from_fn(|a| v.iter().map(|v| v[a] as f64).sum::<f64>() / n);
    let t = steps as f64 * 0.001;
    approx::assert_abs_diff_eq!(p1[0], p0[0], epsilon = 2e-4);
    approx::assert_abs_diff_eq!(p1[1], p0[1] - 9.81 * t, epsilon = 2e-4);
    approx::assert_abs_diff_eq!(p1[2], p0[2], epsilon = 2e-4);
}

#[test]
fn dam_break_stays_in_the_box_and_incompressible() {
    let walls = mesh::builtin("Box.obj").unwrap();
    let (x, v) = block([-0.9, 0.1, -0.9], [12, 16, 12], [0.0; 3]);
    let n = x.len();
    let params = DfsphParams::default();
    let mut s = DfsphSolver::new(&walls, x, v, params, 1);
    let (mut max_err, mut sum_err) = (0f32, 0f64);
    let steps = 400;
    for _ in 0..steps {
        let st = s.step().unwrap();
        max_err = max_err.max(st.density_error_percent);
        sum_err += st.density_error_percent as f64;
    }
    assert!(
        max_err <= params.max_error_percent * 1.0001,
        "density error {max_err} % after the solve"
    );
    assert!(sum_err / steps as f64 <= params.max_error_percent as f64);
    let (x, _) = s.state();
    assert_eq!(x.len(), n);
    assert!(
        x.iter()
            .all(|p| p[0].abs() < 1.0 && p[2].abs() < 1.0 && p[1] > 0.0 && p[1] < 4.0)
    );
    // The column has collapsed toward the floor and spread along x and z.
    let mean_y = x.iter().map(|p| p[1] as f64).sum::<f64>() / n as f64;
    assert!(mean_y < 0.35, "mean height {mean_y}");
    // Compression is corrected: no interior particle is much denser than ρ0.
    let max_density = s.densities().iter().copied().fold(0.0, f32::max);
    assert!(
        max_density < 1.02 * params.density0,
        "max density {max_density}"
    );
}

#[test]
fn a_particle_outside_the_container_is_reported_with_its_step() {
    let walls = mesh::builtin("Box.obj").unwrap();
    let (mut x, v) = block([-0.2, 1.0, -0.2], [4, 4, 4], [0.0; 3]);
    x[5] = [0.0, -0.5, 0.0];
    let mut s = DfsphSolver::new(&walls, x, v, DfsphParams::default(), 0);
    match s.step() {
        Err(DfsphError::LeftContainer {
            step: 0,
            particle: 5,
            ..
        }) => {}
        other => panic!("expected LeftContainer at step 0, got {other:?}"),
    }
    let (x, mut v) = block([-0.2, 1.0, -0.2], [4, 4, 4], [0.0; 3]);
    v[3] = [f32::NAN, 0.0, 0.0];
    let mut s = DfsphSolver::new(&walls, x, v, DfsphParams::default(), 0);
    let e = s.step().unwrap_err();
    assert!(matches!(e, DfsphError::NonFinite { step: 0, .. }), "{e}");
    assert!(e.to_string().starts_with("step 0: particle"), "{e}");
}

#[test]
fn with_remove_escaped_a_particle_outside_is_taken_out_and_the_others_keep_their_order() {
    let walls = mesh::builtin("Box.obj").unwrap();
    let (mut x, v) = block([-0.2, 1.0, -0.2], [4, 4, 4], [0.0; 3]);
    x[5] = [0.0, -0.5, 0.0];
    x[40] = [3.0, 1.0, 0.0];
    let params = DfsphParams {
        remove_escaped: true,
        zsort_interval: 1,
        ..DfsphParams::default()
    };
    let mut s = DfsphSolver::new(&walls, x.clone(), v, params, 0);
    s.step().unwrap();
    assert_eq!(s.escaped(), 2);
    let (y, _) = s.state();
    assert_eq!(y.len(), x.len() - 2);
    // Input order without 5 and 40: each kept particle is where one step of
    // free fall takes it (nothing else near enough to push it much).
    let kept: Vec<[f32; 3]> = (0..x.len())
        .filter(|&i| i != 5 && i != 40)
        .map(|i| x[i])
        .collect();
    for (a, b) in y.iter().zip(&kept) {
        assert!(
            (a[0] - b[0]).abs() < 1e-3 && (a[2] - b[2]).abs() < 1e-3,
            "{a:?} vs {b:?}"
        );
    }
    s.step().unwrap();
    assert_eq!(s.escaped(), 2);
}

#[test]
fn particles_stacked_at_one_point_are_an_unsolvable_state_not_a_slow_success() {
    let walls = mesh::builtin("Box.obj").unwrap();
    // 2,000 particles within a millimetre: every one has ~2,000 neighbours.
    let x: Vec<[f32; 3]> = (0..2000)
        .map(|i| {
            [
                1e-3 * (i % 10) as f32 / 10.0,
                0.5,
                1e-3 * (i / 10 % 10) as f32 / 10.0,
            ]
        })
        .collect();
    let v = vec![[0.0; 3]; x.len()];
    let mut s = DfsphSolver::new(&walls, x, v, DfsphParams::default(), 0);
    let e = s.step().unwrap_err();
    assert!(matches!(e, DfsphError::Overlapping { step: 0, .. }), "{e}");
    assert!(e.to_string().contains("cannot be solved"), "{e}");
}

#[test]
fn runs_are_deterministic() {
    let walls = mesh::builtin("Box.obj").unwrap();
    let run = || {
        let (x, v) = block([-0.5, 0.3, -0.5], [8, 6, 8], [0.5, -1.0, 0.2]);
        let mut s = DfsphSolver::new(&walls, x, v, DfsphParams::default(), 3);
        for _ in 0..60 {
            s.step().unwrap();
        }
        s.state()
    };
    assert_eq!(run(), run());
}
