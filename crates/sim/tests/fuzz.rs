//! Bounded fuzzing of every reader of user files (runs in CI): valid record
//! payloads, compressed records, PLY frames, scene files, OBJ meshes and
//! safetensors models, mutated by random byte flips, cuts and insertions, must
//! give `Ok` or an `Err`, never a panic or an allocation beyond the limits.
//! Each target prints its case count and time.

use micelle_core::TriMesh;
use micelle_core::scene::{Scene, SceneOptions};
use micelle_io::export::ply;
use micelle_io::record::{decode_frames, decompress, read_record, write_record};
use micelle_learn::tensors::TensorFile;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use std::cell::Cell;
use std::path::Path;
use std::time::Instant;

/// A mutation of `bytes`: flip, cut or insert at random offsets.
fn mutated(bytes: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = bytes.len().max(1);
    prop::collection::vec((0..3u8, 0..n, any::<u8>()), 1..8).prop_map(move |edits| {
        let mut b = bytes.clone();
        for (kind, at, v) in edits {
            let at = at.min(b.len().saturating_sub(1));
            match kind {
                0 if !b.is_empty() => b[at] ^= v | 1,
                1 => b.truncate(at),
                _ => b.insert(at.min(b.len()), v),
            }
        }
        b
    })
}

/// Runs `f` on `cases` draws of `strategy`; `f` says whether the input read.
fn run(
    name: &str,
    cases: u32,
    strategy: impl Strategy<Value = Vec<u8>>,
    f: impl Fn(&[u8]) -> bool,
) {
    let t = Instant::now();
    let mut runner = TestRunner::new(Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    });
    let (ran, failed) = (Cell::new(0u32), Cell::new(0u32));
    runner
        .run(&strategy, |b| {
            ran.set(ran.get() + 1);
            failed.set(failed.get() + !f(&b) as u32);
            Ok(())
        })
        .unwrap();
    assert_eq!(ran.get(), cases);
    println!(
        "fuzz {name}: {cases} cases in {:.3} s ({} read as errors), no panic",
        t.elapsed().as_secs_f64(),
        failed.get()
    );
}

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name)
}

#[test]
fn mutated_scenes_meshes_and_models_are_errors_not_panics() {
    let scene =
        br#"{"fluids":[{"path":"Fluid.obj","translation":[0,1,0],"velocity":[0.3,0,0.2]}]}"#;
    let path = Path::new("fuzz_scene.json");
    let base = Scene::parse(
        std::str::from_utf8(scene).unwrap(),
        path,
        SceneOptions::default(),
    );
    assert!(base.is_ok(), "{:?}", base.err());
    run("scene JSON", 300, mutated(scene.to_vec()), |b| {
        std::str::from_utf8(b)
            .is_ok_and(|text| Scene::parse(text, path, SceneOptions::default()).is_ok())
    });
    let obj = "v -1 0 -1\nv 1 0 -1\nv 1 0 1\nv -1 0 1\nv 0 1 0\nvn 0 1 0\nf 1//1 2//1 3//1\nf 1 3 4\nf 1 2 5\nf 2 3 5\n";
    run("OBJ mesh", 2000, mutated(obj.as_bytes().to_vec()), |b| {
        std::str::from_utf8(b)
            .is_ok_and(|text| TriMesh::parse_obj(text, Path::new("fuzz.obj")).is_ok())
    });
    let model = std::fs::read(fixture("cconv_layer.safetensors")).unwrap();
    assert!(TensorFile::parse(&model).is_ok());
    run("safetensors", 2000, mutated(model), |b| {
        TensorFile::parse(b).is_ok()
    });
}

#[test]
fn mutated_records_and_ply_files_are_errors_not_panics() {
    let payload = std::fs::read(fixture("fixture_sim_0000_00.msgpack")).unwrap();
    assert!(decode_frames(&payload).is_ok());
    run("record payload", 4000, mutated(payload.clone()), |b| {
        decode_frames(b).is_ok()
    });
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("r_00.msgpack.zst");
    let frames = decode_frames(&payload).unwrap();
    write_record(&rec, &frames, 3).unwrap();
    run(
        "zstd record",
        1000,
        mutated(std::fs::read(&rec).unwrap()),
        |b| decompress(Path::new("fuzz.msgpack.zst"), b).is_ok_and(|p| decode_frames(&p).is_ok()),
    );
    let frames = read_record(&rec).unwrap();
    let bytes = ply::encode(&frames[0].pos, &frames[0].vel);
    run("binary PLY", 2000, mutated(bytes), |b| {
        ply::parse(b).is_ok()
    });
}
