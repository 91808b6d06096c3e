//! One step against SPlisHSPlasH 2.19 itself.
//!
//! The fixture holds frame 40 of the public reference scene `sim_0001` (a splash
//! after the impact) and the state pysplishsplash 2.19 reached from it after one
//! 1 ms step with the reference settings (`scripts/splishsplash_run.py --frames 1
//! --steps-per-frame 1`). Far from the walls nothing depends on either solver's
//! random wall sampling, so there the two steps must agree to rounding. These
//! particles are splash: most have fewer than 20 neighbours, which is where the
//! divergence solve's deficiency rule matters.

use micelle_core::mesh;
use micelle_dfsph::{DfsphParams, DfsphSolver};
use std::path::Path;

/// Distance from `x` to the nearest face of the box `lo`..`hi`.
fn wall_distance(x: [f32; 3], (lo, hi): ([f64; 3], [f64; 3])) -> f32 {
    (0..3)
        .flat_map(|a| [x[a] as f64 - lo[a], hi[a] - x[a] as f64])
        .fold(f64::INFINITY, f64::min) as f32
}

#[test]
fn one_step_far_from_the_walls_matches_splishsplash() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/splishsplash_sim_0001_frame40_one_step.msgpack.zst");
    let frames = micelle_io::record::read_record(&path).unwrap();
    let (start, theirs) = (&frames[0], &frames[1]);
    let walls = mesh::builtin("Box.obj").unwrap();
    let bounds = walls.bounds();
    let mut s = DfsphSolver::new(
        &walls,
        start.pos.clone(),
        start.vel.clone(),
        DfsphParams::default(),
        0,
    );
    s.step().unwrap();
    let (_, v) = s.state();
    let (mut count, mut worst, mut moved) = (0, 0f32, 0f32);
    for i in 0..v.len() {
        if wall_distance(start.pos[i], bounds) <= 0.3 {
            continue;
        }
        count += 1;
        let diff = (0..3)
            .map(|a| (v[i][a] - theirs.vel[i][a]).powi(2))
            .sum::<f32>();
        let change = (0..3)
            .map(|a| (theirs.vel[i][a] - start.vel[i][a]).powi(2))
            .sum::<f32>();
        worst = worst.max(diff.sqrt());
        moved = moved.max(change.sqrt());
    }
    assert!(count > 300, "{count} particles far from the walls");
    // The step changes these velocities by up to ~0.12 m/s.
    assert!(moved > 0.05, "largest velocity change {moved} m/s");
    assert!(worst < 1e-4, "largest velocity difference {worst} m/s");
}
