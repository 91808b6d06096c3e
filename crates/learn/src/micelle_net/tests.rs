//! The Micelle net's tests: forward, backward against finite differences, NN-RK2,
//! the bundle, the model file.

use super::*;
use crate::train::Sample;

#[test]
fn forward_is_finite_and_uses_predicted_scales_after_the_first_frame() {
    let net = MicelleNet::init(1);
    let pos: Vec<[f32; 3]> = (0..2000)
        .map(|i| {
            let (x, z, y) = (i % 16, (i / 16) % 16, i / 256);
            [
                -0.4 + 0.05 * x as f32,
                0.1 + 0.05 * y as f32,
                -0.4 + 0.05 * z as f32,
            ]
        })
        .collect();
    let vel: Vec<[f32; 3]> = pos.iter().map(|p| [p[1], 0.0, -p[0]]).collect();
    let walls: Vec<[f32; 3]> = (0..400)
        .map(|i| {
            [
                -1.0 + 0.1 * (i % 20) as f32,
                0.0,
                -1.0 + 0.1 * (i / 20) as f32,
            ]
        })
        .collect();
    let normals = vec![[0.0, 1.0, 0.0]; walls.len()];
    let grid = PointGrid::new(&walls, 0.1125);
    let s1 = net.step(&pos, &vel, &walls, &normals, &grid, None);
    assert!(s1.pos.iter().flatten().all(|c| c.is_finite()));
    assert!(s1.micelles.len() > 10 && s1.micelles.len() < pos.len());
    assert!(s1.scales.iter().all(|&s| s <= net.gridding.max_depth));
    let s2 = net.step(&s1.pos, &s1.vel, &walls, &normals, &grid, Some(&s1.scales));
    assert_eq!(s2.pos.len(), pos.len());
    let (x3, v3) = nn_rk2(
        (&s1.pos, &s1.vel),
        &s2.pos,
        &s2.vel,
        Rk2Form::Paper,
        net.gravity,
        0.02,
    );
    for i in 0..pos.len() {
        for k in 0..3 {
            approx::assert_abs_diff_eq!(
                x3[i][k] - s2.pos[i][k],
                s2.pos[i][k] - s1.pos[i][k],
                epsilon = 1e-5
            );
        }
    }
    assert_eq!(v3, s2.vel);
}

/// Free flight under gravity: semi-implicit Euler frames n, n+1 and the
/// NN-RK2 frame n+2. With gravity the extrapolation is the next Euler frame;
/// the paper's form falls g dt² short and keeps the velocity.
#[test]
fn nn_rk2_with_gravity_continues_free_flight_and_the_paper_form_does_not() {
    let (g, dt) = ([0.0, -9.81, 0.0], 0.02f32);
    let euler = |x: [f32; 3], v: [f32; 3]| {
        let v1: [f32; 3] = std::array::from_fn(|k| v[k] + g[k] * dt);
        (std::array::from_fn::<f32, 3, _>(|k| x[k] + dt * v1[k]), v1)
    };
    let (x0, v0) = ([0.1, 2.0, -0.3], [0.5, 1.0, 0.0]);
    let (x1, v1) = euler(x0, v0);
    let (x2, v2) = euler(x1, v1);
    // The acceleration form reads the network's last acceleration: g here.
    for form in [Rk2Form::Gravity, Rk2Form::Acceleration] {
        let (x, v) = nn_rk2((&[x0], &[v0]), &[x1], &[v1], form, g, dt);
        for k in 0..3 {
            approx::assert_abs_diff_eq!(x[0][k], x2[k], epsilon = 1e-5);
            approx::assert_abs_diff_eq!(v[0][k], v2[k], epsilon = 1e-5);
        }
    }
    let (xp, vp) = nn_rk2((&[x0], &[v0]), &[x1], &[v1], Rk2Form::Paper, g, dt);
    approx::assert_abs_diff_eq!(x2[1] - xp[0][1], -9.81 * dt * dt, epsilon = 1e-6);
    assert_eq!(vp[0], v1);
    // At rest only the gravity form moves: it pushes the fluid down by g dt².
    let rest = [0.0, 0.05, 0.0];
    let (xg, _) = nn_rk2(
        (&[rest], &[[0.0; 3]]),
        &[rest],
        &[[0.0; 3]],
        Rk2Form::Gravity,
        g,
        dt,
    );
    approx::assert_abs_diff_eq!(xg[0][1] - rest[1], -9.81 * dt * dt, epsilon = 1e-6);
    for form in [Rk2Form::Paper, Rk2Form::Acceleration] {
        let (x, v) = nn_rk2((&[rest], &[[0.0; 3]]), &[rest], &[[0.0; 3]], form, g, dt);
        assert_eq!((x[0], v[0]), (rest, [0.0; 3]));
    }
}

/// A small block falling towards a floor, with walls in reach of its bottom.
fn falling_block() -> Sample {
    let pos: Vec<[f32; 3]> = (0..600)
        .map(|i| {
            let (x, z, y) = (i % 10, (i / 10) % 10, i / 100);
            [
                -0.25 + 0.05 * x as f32 + 0.003 * (i % 7) as f32,
                0.06 + 0.05 * y as f32,
                -0.25 + 0.05 * z as f32,
            ]
        })
        .collect();
    let vel: Vec<[f32; 3]> = pos
        .iter()
        .map(|p| [0.5 * p[2], -0.3 - p[1], -0.5 * p[0]])
        .collect();
    let step = |p: &[[f32; 3]], dy: f32| -> Vec<[f32; 3]> {
        p.iter().map(|q| [q[0], q[1] - dy, q[2]]).collect()
    };
    let box_pos: Vec<[f32; 3]> = (0..900)
        .map(|i| {
            [
                -0.6 + 0.04 * (i % 30) as f32,
                0.0,
                -0.6 + 0.04 * (i / 30) as f32,
            ]
        })
        .collect();
    Sample {
        pos1: step(&pos, 0.01),
        pos2: step(&pos, 0.025),
        vel1: vel.clone(),
        vel2: vel.clone(),
        later: [0.045, 0.07].map(|dy| (step(&pos, dy), vel.clone())).into(),
        pos0: pos,
        vel0: vel,
        walls: Walls {
            normals: vec![[0.0, 1.0, 0.0]; box_pos.len()],
            pos: box_pos,
        },
    }
}

/// The walls' grid and the network's step from the sample's first frame.
fn first_step(net: &MicelleNet, s: &Sample) -> (PointGrid, MicelleStep) {
    let grid = s.walls.grid(net.radius());
    let step = net.step(
        &s.pos0,
        &s.vel0,
        &s.walls.pos,
        &s.walls.normals,
        &grid,
        None,
    );
    (grid, step)
}

#[test]
fn layer_0s_radius_bounds_its_neighbours_and_cconvs_radius_is_the_default() {
    let mut net = MicelleNet::init(4);
    net.fluid_conv0 = FluidConv0::Particle;
    let s = falling_block();
    let (_, default) = first_step(&net, &s);
    net.fluid_conv0_radius = Some(net.radius());
    let (_, same) = first_step(&net, &s);
    assert_eq!((default.pos, default.vel), (same.pos, same.vel));
    let r0 = 0.06;
    net.fluid_conv0_radius = Some(r0);
    let (_, small) = first_step(&net, &s);
    let xs = &small.trace.pos_pred;
    let counts = small.trace.fluid_geometry.as_ref().unwrap().counts();
    for (i, c) in counts.iter().enumerate() {
        let brute = xs
            .iter()
            .filter(|y| {
                let d2: f32 = (0..3).map(|a| (y[a] - xs[i][a]).powi(2)).sum();
                d2 < r0 * r0
            })
            .count();
        // CConv's layer-0 fluid conv leaves the particle itself out.
        assert_eq!(*c as usize, brute - 1, "particle {i}");
    }
    let full = same.trace.fluid_geometry.as_ref().unwrap().counts();
    assert!(counts.iter().sum::<f32>() < 0.5 * full.iter().sum::<f32>());
}

#[test]
fn backward_matches_finite_differences_on_fixed_geometry() {
    backward_matches_finite_differences(FluidConv0::Micelle);
}

#[test]
fn backward_with_the_particle_level_fluid_conv_and_normalised_sums_matches_finite_differences() {
    backward_matches_finite_differences(FluidConv0::Particle);
}

/// The options `fluid_conv0` and, with the particle-level conv, normalised
/// micelle sums and a bundled second output (its head random, not zero).
fn backward_matches_finite_differences(fluid_conv0: FluidConv0) {
    let mut net = MicelleNet::init(3);
    if fluid_conv0 == FluidConv0::Particle {
        net = net.with_bundle(Rk2Form::Gravity);
        let b = net.bundle.as_mut().unwrap();
        b.head = net.layers[2].clone();
    }
    net.fluid_conv0 = fluid_conv0;
    net.normalize_micelles = fluid_conv0 == FluidConv0::Particle;
    net.gridding.max_pts = 40;
    // Positive biases keep most pre-activations away from the ReLU kink, so
    // central differences see the same linear pieces as the gradient.
    let names: Vec<String> = net.named_params().iter().map(|p| p.0.clone()).collect();
    for (name, p) in names.iter().zip(net.params_mut()) {
        if name.ends_with(".bias") {
            p.iter_mut()
                .enumerate()
                .for_each(|(i, b)| *b = 0.5 + 0.01 * (i % 5) as f32);
        }
    }
    // Two layers of the block: few particles, so few ReLU kinks within a step.
    let mut s = falling_block();
    s.pos0.truncate(200);
    s.vel0.truncate(200);
    let (_, step) = first_step(&net, &s);
    let t = &step.trace;
    assert_eq!(
        t.fluid_geometry.is_some(),
        fluid_conv0 == FluidConv0::Particle
    );
    let normals = s.walls.normals.as_flattened();
    let n = s.pos0.len();
    // Upstream gradients on every 10th particle only: a small loss keeps the
    // float rounding of the central differences small.
    let sparse = |i: usize, c: usize, v: f32| if (i / c).is_multiple_of(10) { v } else { 0.0 };
    let up: Vec<f32> = (0..n * 3)
        .map(|i| sparse(i, 3, ((i * 7919) % 13) as f32 / 6.0 - 1.0))
        .collect();
    let ul: Vec<f32> = (0..n * 11)
        .map(|i| sparse(i, 11, ((i * 104_729) % 17) as f32 / 8.0 - 1.0))
        .collect();
    let ub: Vec<f32> = match net.bundle {
        Some(_) => (0..n * 3)
            .map(|i| sparse(i, 3, ((i * 6151) % 11) as f32 / 5.0 - 1.0))
            .collect(),
        None => Vec::new(),
    };
    let loss = |m: &MicelleNet, f: &[f32]| -> f64 {
        let o = m.forward(
            &t.micelle_geometry,
            &t.wall_geometry,
            t.fluid_geometry.as_ref(),
            normals,
            f,
        );
        let dot = |x: &[f32], y: &[f32]| -> f64 {
            x.iter().zip(y).map(|(a, b)| *a as f64 * *b as f64).sum()
        };
        dot(&o.h3, &up) + dot(&o.logits, &ul) + dot(&o.h3b, &ub)
    };
    let mut grad = net.zeros_like();
    let df = net.backward(
        &t.micelle_geometry,
        (&t.wall_geometry, &t.wall_columns),
        t.fluid_geometry.as_ref().map(|g| (g, &t.fluid_columns)),
        normals,
        &t.fluid_feats,
        &t.h,
        (&up, &ub),
        &ul,
        &mut grad,
        true,
    );
    let grads: Vec<Vec<f32>> = grad.named_params().iter().map(|p| p.2.to_vec()).collect();
    let check = |what: &str, an: f64, fd: f64| {
        eprintln!("{what}: analytic {an:.5e}, finite difference {fd:.5e}");
        approx::assert_relative_eq!(an, fd, max_relative = 2e-2, epsilon = 1e-2);
    };
    // In every tensor, the entry with the largest gradient (so the finite
    // difference stands well above float noise).
    let e = 1e-3f32;
    for ti in 0..grads.len() {
        let idx = (0..grads[ti].len())
            .max_by(|&a, &b| grads[ti][a].abs().total_cmp(&grads[ti][b].abs()))
            .unwrap();
        let at = |d: f32| {
            let mut m = net.clone();
            m.params_mut()[ti][idx] += d;
            loss(&m, &t.fluid_feats)
        };
        check(
            &format!("{} [{idx}]", names[ti]),
            grads[ti][idx] as f64,
            (at(e) - at(-e)) / (2.0 * e as f64),
        );
    }
    // The velocity features (dL/dv*, which carries step 2's gradient to step 1).
    for idx in [1usize, 2, 43, 402, 603] {
        let at = |d: f32| {
            let mut f = t.fluid_feats.clone();
            f[idx] += d;
            loss(&net, &f)
        };
        check(
            &format!("f[{idx}]"),
            df[idx] as f64,
            (at(e) - at(-e)) / (2.0 * e as f64),
        );
    }
}

#[test]
fn skipping_the_input_gradient_changes_no_parameter_gradient() {
    // The trainer skips dL/dv* of the first unrolled step (its v* is data).
    let net = MicelleNet::init(5);
    let s = falling_block();
    let (_, o) = first_step(&net, &s);
    let g_out = vec![[0.1, -0.2, 0.3]; o.pos.len()];
    let g_logits = vec![0.01; o.trace.logits.len()];
    let (mut with, mut without) = (net.zeros_like(), net.zeros_like());
    let normals = &s.walls.normals;
    let dv = net.step_backward(&o, normals, &g_out, &[], &g_logits, &mut with, true);
    let none = net.step_backward(&o, normals, &g_out, &[], &g_logits, &mut without, false);
    assert_eq!((dv.len(), none.len()), (o.pos.len(), 0));
    assert!(dv.iter().flatten().any(|x| *x != 0.0));
    assert_eq!(with.named_params(), without.named_params());
}

#[test]
fn bundled_loss_is_finite_and_trains_the_second_output() {
    let net = MicelleNet::init(3).with_bundle(Rk2Form::Gravity);
    assert_eq!(net.unroll_frames(), 4);
    let s = falling_block();
    let mut grad = net.zeros_like();
    let l = net.sample_loss(&s, 1.0, &mut grad);
    assert!(l.position > 0.0 && l.scale > 0.0 && l.total().is_finite());
    let head = &grad.bundle.as_ref().unwrap().head;
    let norm = |v: &[f32]| v.iter().map(|g| (*g as f64).powi(2)).sum::<f64>();
    assert!(norm(&head.conv.kernel) > 0.0 && norm(&head.dense.bias) > 0.0);
    assert!(
        grad.named_params()
            .iter()
            .all(|p| p.2.iter().all(|g| g.is_finite()))
    );
}

#[test]
fn two_step_loss_is_finite_and_has_both_parts() {
    let net = MicelleNet::init(3);
    let s = falling_block();
    let mut grad = net.zeros_like();
    let l = crate::train::two_step_loss(&net, &s, 1.0, &mut grad);
    assert!(l.position > 0.0 && l.scale > 0.0 && l.total().is_finite());
    let norm: f64 = grad
        .named_params()
        .iter()
        .flat_map(|p| p.2.iter())
        .map(|g| (*g as f64).powi(2))
        .sum();
    assert!(norm > 0.0 && norm.is_finite());
}

#[test]
fn model_file_round_trips_with_its_settings() {
    let mut net = MicelleNet::init(5);
    net.gridding.criterion = micelle_core::gridding::Criterion::DensityOnly;
    net.scale_gridding.epsilon = 0.6;
    net.scale_gridding.mean_margin = 0.25;
    net.fluid_conv0 = FluidConv0::Particle;
    net.fluid_conv0_radius = Some(0.075);
    net.normalize_micelles = true;
    let mut net = net.with_bundle(Rk2Form::Acceleration);
    net.bundle.as_mut().unwrap().head.dense.bias = vec![0.1, -0.2, 0.3];
    // The defaults of the frame are not written: a run begun before they were
    // settings still matches its checkpoint's settings.
    let settings = &net.metadata()["micelle"];
    assert!(!settings.contains("frame_dt") && !settings.contains("gravity"));
    // The DamBreak's frame is.
    net.frame_dt = 1.0 / 60.0;
    net.dt = 1.0 / 60.0;
    net.gravity = [0.0, -8.918182, 0.0];
    let tensors = net.named_params();
    let dir = std::env::temp_dir().join(format!("micelle_rt_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    crate::tensors::write_f32(&path, &tensors, net.metadata()).unwrap();
    let back = MicelleNet::from_file(&TensorFile::read(&path).unwrap()).unwrap();
    assert_eq!(back, net);
    // A CConv file is not a Micelle file; it keeps its own frame.
    let mut c = CConvNet::init(1);
    c.dt = 1.0 / 60.0;
    c.gravity = [0.0, -8.918182, 0.0];
    let ct = c.named_params();
    crate::tensors::write_f32(&path, &ct, c.metadata()).unwrap();
    let cback = CConvNet::from_tensors(&TensorFile::read(&path).unwrap(), "").unwrap();
    assert_eq!((cback.dt, cback.gravity), (c.dt, c.gravity));
    let e = MicelleNet::from_file(&TensorFile::read(&path).unwrap()).unwrap_err();
    assert!(e.to_string().contains("micelle"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
