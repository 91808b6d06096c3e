//! A pool that DFSPH has settled stays settled when the shipped Micelle net rolls it
//! out two frames per network call (`--rk2`): the skipped frame must not push resting
//! fluid into the floor or out of the box (issue 34). The fixture and the command that
//! made it: tests/fixtures/settled_pool/README.md.

use micelle_sim::metrics::mean_displacement;
use micelle_sim::plausibility::Plausibility;
use micelle_sim::{LearnedOptions, Model, Start};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
#[ignore = "issue 34: no model meets it yet (docs/results/settled_pool/README.md); run with --ignored"]
fn a_pool_settled_by_dfsph_stays_settled_under_rk2_with_the_shipped_model() {
    let r = root();
    let start = Start::from_record(
        &r.join("tests/fixtures/settled_pool/pool.msgpack.zst"),
        "Box.obj",
        None,
    )
    .unwrap();
    let model = Model::load(&r.join("models/micelle-6k.safetensors")).unwrap();
    let options = LearnedOptions {
        rk2: true,
        ..LearnedOptions::default()
    };
    let mut sim = options.simulator(&model, &start.walls);
    let plausibility = Plausibility::new(&start.walls);
    assert_eq!(plausibility.outside(&start.state.pos), 0, "the fixture");
    let mut state = start.state.clone();
    for frame in 1..=100 {
        sim.step(&mut state).unwrap();
        let out = plausibility.outside(&state.pos);
        assert_eq!(out, 0, "frame {frame}: {out} particles out of the box");
    }
    let d = mean_displacement(&start.state.pos, &state.pos).unwrap();
    assert!(
        d < 1e-3,
        "mean displacement over 100 frames {:.2} mm (at most 1 mm)",
        d * 1e3
    );
}
