//! A PBF fluid at rest stays at rest, and a particle on a plane stays
//! `collisionDistance` off it (docs/pbf.md, "Tests").

use micelle_pbf::{PbfParams, PbfSolver, Plane, RestPacking};

/// A block of `cells` lattice cells a side at the rest spacing (the lattice
/// of `p.rest_packing`), resting on the floor, and the five planes of a box
/// that holds it.
fn packed_block(p: &PbfParams, cells: usize) -> (Vec<[f32; 3]>, Vec<Plane>) {
    let (a, basis): (f32, &[[f32; 3]]) = match p.rest_packing {
        RestPacking::Cubic => (p.fluid_rest_distance, &[[0.0; 3]]),
        RestPacking::ClosePacked => (
            std::f32::consts::SQRT_2 * p.fluid_rest_distance,
            &[
                [0.0, 0.0, 0.0],
                [0.5, 0.5, 0.0],
                [0.5, 0.0, 0.5],
                [0.0, 0.5, 0.5],
            ],
        ),
    };
    // Half a spacing from each plane: where the planes' solid pressure (a
    // half-space of fluid at rest beyond each) holds the outer layer.
    let d = 0.5 * p.fluid_rest_distance;
    let mut x = Vec::new();
    for i in 0..cells {
        for j in 0..cells {
            for k in 0..cells {
                for b in basis {
                    x.push([
                        d + (i as f32 + b[0]) * a,
                        d + (j as f32 + b[1]) * a,
                        d + (k as f32 + b[2]) * a,
                    ]);
                }
            }
        }
    }
    let extent = basis.iter().map(|b| b[0]).fold(0.0, f32::max);
    let side = 2.0 * d + (cells as f32 - 1.0 + extent) * a;
    (x, Plane::open_box([0.0; 3], [side, 0.0, side]))
}

/// Displacements of every particle between `a` and `b`, sorted.
fn displacements(a: &[[f32; 3]], b: &[[f32; 3]]) -> Vec<f32> {
    let mut d: Vec<f32> = a
        .iter()
        .zip(b)
        .map(|(a, b)| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        })
        .collect();
    d.sort_by(f32::total_cmp);
    d
}

#[test]
fn a_resting_block_stays_at_rest() {
    // A close-packed block settles in its box (its free surface sinks in
    // until cohesion holds it: docs/pbf.md, "Resting fluid"); once at rest
    // it stays so, at the rest density.
    for rest_packing in [RestPacking::Cubic, RestPacking::ClosePacked] {
        let p = PbfParams {
            rest_packing,
            ..PbfParams::default()
        };
        resting_block(
            &p,
            if rest_packing == RestPacking::Cubic {
                8
            } else {
                5
            },
        );
    }
}

/// Settles a block of `cells` cells a side for 5 s, then checks 1 s more.
fn resting_block(p: &PbfParams, cells: usize) {
    let (x0, planes) = packed_block(p, cells);
    let n = x0.len();
    let mut s = PbfSolver::new(x0, vec![[0.0; 3]; n], planes, *p).unwrap();
    for _ in 0..300 {
        s.frame(1.0 / 60.0).unwrap();
    }
    let settled = s.positions().to_vec();
    for _ in 0..60 {
        s.frame(1.0 / 60.0).unwrap();
    }
    let d = displacements(s.positions(), &settled);
    let mean = d.iter().sum::<f32>() / n as f32;
    let p99 = d[n * 99 / 100];
    let spacing = p.fluid_rest_distance;
    let what = format!("{:?}: mean {mean}, p99 {p99}", p.rest_packing);
    assert!(mean < 0.1 * spacing && p99 < 0.5 * spacing, "{what}");
    let e = s.interior_density_error();
    assert!(e.particles > 20, "{what} {e:?}");
    assert!(e.mean_abs < 0.01 && e.p99_abs < 0.05, "{what} {e:?}");
}

#[test]
fn a_particle_on_the_floor_stays_collision_distance_above_it() {
    let p = PbfParams::default();
    let floor = vec![Plane::through([0.0; 3], [0.0, 1.0, 0.0])];
    // One resting on the floor, one dropped from 0.5 m, one sliding.
    let x = vec![
        [0.0, p.collision_distance, 0.0],
        [1.0, 0.5, 0.0],
        [2.0, 0.05, 0.0],
    ];
    let v = vec![[0.0; 3], [0.0; 3], [1.0, 0.0, 0.0]];
    let mut s = PbfSolver::new(x, v, floor, p).unwrap();
    for _ in 0..120 {
        s.frame(1.0 / 60.0).unwrap();
    }
    for (i, x) in s.positions().iter().enumerate() {
        assert!(
            (x[1] - p.collision_distance).abs() < 1e-5,
            "particle {i} at {x:?}"
        );
    }
    // Friction has slowed the sliding one; nothing bounced.
    let v = s.velocities();
    assert!(v[2][0] < 1.0 && v[2][0] >= 0.0, "{v:?}");
    assert!(v.iter().all(|v| v[1].abs() < 1e-3), "{v:?}");
}

#[test]
fn bad_input_is_refused_in_one_line() {
    let p = PbfParams::default();
    let e = PbfSolver::new(vec![[f32::NAN, 0.0, 0.0]], vec![[0.0; 3]], vec![], p).unwrap_err();
    assert_eq!(
        e.to_string(),
        "PBF input: particle 0 has a non-finite position or velocity"
    );
    let e = PbfSolver::new(vec![[0.0; 3]], vec![], vec![], p).unwrap_err();
    assert_eq!(e.to_string(), "PBF input: 1 positions but 0 velocities");
    let bad = PbfParams {
        num_substeps: 0,
        ..p
    };
    let e = PbfSolver::new(vec![], vec![], vec![], bad).unwrap_err();
    assert!(e.to_string().contains("numSubsteps = 0"), "{e}");
    let tilted = vec![Plane {
        normal: [0.0, 2.0, 0.0],
        offset: 0.0,
    }];
    assert!(PbfSolver::new(vec![], vec![], tilted, p).is_err());
}
