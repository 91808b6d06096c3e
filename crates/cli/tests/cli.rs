//! End-to-end tests of the `micelle` binary: every command on real inputs, and the
//! one-line errors on bad ones.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn micelle(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_micelle"))
        .args(args)
        .output()
        .expect("runs")
}

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name)
}

/// `micelle train --arch ARCH --data DATA --out OUT` and then `extra`.
fn train(arch: &str, data: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--arch",
        arch,
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    micelle(&args)
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

/// Fails with exactly one line on stderr, which contains every `needle`.
fn fails_with(out: &Output, needles: &[&str]) {
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    for n in needles {
        assert!(err.contains(n), "{n:?} not in {err}");
    }
}

#[test]
fn help_lists_exactly_the_commands_that_exist() {
    let help = ok(&micelle(&["--help"]));
    let commands: Vec<&str> = help
        .lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| !l.is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    assert_eq!(
        commands,
        [
            "demo",
            "scene",
            "generate",
            "onpolicy",
            "simulate",
            "train",
            "eval",
            "compare",
            "export",
            "render",
            "surface",
            "serve",
            "check-reference",
            "bench",
            "grid-stats",
            "sweep",
            "plot-loss",
            "help"
        ]
    );
}

#[test]
fn demo_simulates_and_writes_records_ply_pngs_and_a_gif() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let text = ok(&micelle(&[
        "demo",
        "--solver",
        "dfsph",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "2",
        "--picture-every",
        "1",
        "--mesh-every",
        "2",
    ]));
    assert!(
        text.contains("8000 fluid particles, DFSPH ground truth"),
        "{text}"
    );
    assert!(text.contains("2 surface meshes"), "{text}");
    let r = micelle_io::Rollout::load(&out.join("default_box")).unwrap();
    assert_eq!(r.frame_ids, vec![0, 1, 2]);
    assert_eq!(r.pos[2].len(), 8000);
    assert_eq!(r.boundary.as_ref().unwrap().pos.len(), 38706);
    // The fluid fell under gravity: frame 2 is 0.02 s of free fall below frame 0.
    let mean_y = |p: &[[f32; 3]]| p.iter().map(|q| q[1] as f64).sum::<f64>() / p.len() as f64;
    assert!((mean_y(&r.pos[0]) - mean_y(&r.pos[2]) - 0.5 * 9.81 * 0.04 * 0.04).abs() < 1e-3);
    for f in [
        "frame_000002.ply",
        "frame.ply.series",
        "surface/default_box_000002.obj",
        "surface/default_box.obj.series",
        "png/frame_000002.png",
        "demo.gif",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
}

/// The series file's (name, time) entries.
fn series(path: &Path) -> Vec<(String, f64)> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(v["file-series-version"], "1.0");
    v["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e["name"].as_str().unwrap().to_owned(),
                e["time"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// One closed mesh per frame named `<scene>_<frame>.obj`, a series listing
/// each with its time; a rerun keeps them, other settings are refused, a frame
/// range and PLY work, bad parameters write nothing; `render --surface` draws one.
#[test]
fn surface_meshes_every_frame_resumably_with_a_series() {
    let (dir, data, _) = three_frame_data();
    let rec = data.join("sim_0001_00.msgpack.zst");
    let r = rec.to_str().unwrap();
    let out = dir.path().join("surf");
    let o = out.to_str().unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec!["surface", r, "--out", o, "--json"];
        args.extend_from_slice(extra);
        micelle(&args)
    };
    let v: serde_json::Value = serde_json::from_str(&ok(&run(&["--normals"]))).unwrap();
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 3);
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f["frame"], k as i64);
        assert_eq!(f["reused"], false);
        assert!(f["triangles"].as_u64().unwrap() > 1000);
        assert_eq!(
            (
                f["boundary_edges"].as_u64(),
                f["non_manifold_edges"].as_u64()
            ),
            (Some(0), Some(0))
        );
        let ratio = f["volume_m3"].as_f64().unwrap() / f["particle_volume_m3"].as_f64().unwrap();
        assert!((ratio - 1.0).abs() < 0.1, "volume {ratio} N (2r)³");
        let obj = std::fs::read_to_string(out.join(format!("sim_0001_{k:06}.obj"))).unwrap();
        assert!(obj.contains("\nvn ") && obj.contains("//"));
    }
    assert_eq!(
        series(&out.join("sim_0001.obj.series")),
        (0..3)
            .map(|k| (format!("sim_0001_{k:06}.obj"), k as f64 / 50.0))
            .collect::<Vec<_>>()
    );
    let again: serde_json::Value = serde_json::from_str(&ok(&run(&["--normals"]))).unwrap();
    assert!(
        again["frames"]
            .as_array()
            .unwrap()
            .iter()
            .all(|f| f["reused"] == true)
    );
    fails_with(
        &run(&["--cube-size", "1"]),
        &["other settings", "--overwrite"],
    );
    // --overwrite replaces the old meshes, never mixes them with new ones; a
    // later run of other frames with the same settings adds to the series.
    ok(&run(&["--cube-size", "1", "--overwrite", "--frames", "0"]));
    assert!(!out.join("sim_0001_000002.obj").exists());
    assert_eq!(series(&out.join("sim_0001.obj.series")).len(), 1);
    ok(&run(&["--cube-size", "1", "--frames", "1.."]));
    assert_eq!(series(&out.join("sim_0001.obj.series")).len(), 3);
    let ply = dir.path().join("ply");
    ok(&micelle(&[
        "surface",
        r,
        "--out",
        ply.to_str().unwrap(),
        "--frames",
        "1..2",
        "--format",
        "ply",
    ]));
    let files: Vec<String> = std::fs::read_dir(&ply)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| !n.ends_with(".json"))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(files, ["sim_0001.ply.series", "sim_0001_000001.ply"]);
    let none = dir.path().join("none");
    for (flag, value, why) in [
        ("--radius", "0", "particle radius must be positive"),
        ("--iso", "nan", "iso value must be positive"),
        ("--frames", "7", "no frame in --frames 7"),
    ] {
        let out = micelle(&["surface", r, "--out", none.to_str().unwrap(), flag, value]);
        fails_with(&out, &[why]);
    }
    assert!(!none.exists());
    let png = dir.path().join("s.png");
    ok(&micelle(&[
        "render",
        r,
        "--out",
        png.to_str().unwrap(),
        "--surface",
    ]));
    assert!(png.is_file());
}

#[test]
fn demo_rolls_out_the_shipped_micelle_net_with_rk2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "demo",
        "--out",
        out.to_str().unwrap(),
        "--frames",
        "6",
        "--compare-frames",
        "1",
        "--rk2",
        "--json",
    ])))
    .unwrap();
    assert_eq!(v["solver"], "micelle+rk2");
    assert_eq!(v["project"], false);
    assert!(v["ms_per_frame"].as_f64().unwrap() > 0.0);
    assert!(v["speedup_vs_cconv"].as_f64().unwrap() > 0.0);
    let r = micelle_io::Rollout::load(&out.join("default_box")).unwrap();
    assert_eq!(r.len(), 7);
    assert!(r.pos.iter().flatten().flatten().all(|c| c.is_finite()));
    for f in ["frame_000006.ply", "png/frame_000004.png", "demo.gif"] {
        assert!(out.join(f).is_file(), "{f}");
    }
}

#[test]
fn random_scene_in_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let json = ok(&micelle(&[
        "scene",
        "--random",
        "4",
        "--out",
        d,
        "--format",
        "records,ply,vtk,bgeo",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["fluid_particles"], 6000);
    assert_eq!(v["wall_particles"], 38706);
    // A record, three frames and each frame format's ParaView series.
    assert_eq!(v["files"].as_array().unwrap().len(), 7);
    for f in [
        "sim_0004_00.msgpack.zst",
        "frame_000000.ply",
        "frame_000000.vtk",
        "frame_000000.bgeo",
        "frame.bgeo.series",
        "sim_0004.info.json",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    assert_eq!(
        series(&dir.path().join("frame.vtk.series")),
        [("frame_000000.vtk".to_owned(), 0.0)]
    );
    let info: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("sim_0004.info.json")).unwrap(),
    )
    .unwrap();
    let n: u64 = info["bodies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["n_particles"].as_u64().unwrap())
        .sum();
    assert_eq!(n, 6000);
}

#[test]
fn render_a_record_to_gif_and_pngs_and_export_it() {
    let dir = tempfile::tempdir().unwrap();
    let gif_path = dir.path().join("x.gif");
    let pngs = dir.path().join("png");
    let rec = fixture("sim_0001_00_first3.msgpack.zst");
    ok(&micelle(&[
        "render",
        rec.to_str().unwrap(),
        "--out",
        gif_path.to_str().unwrap(),
        "--png-dir",
        pngs.to_str().unwrap(),
    ]));
    let mut decoder = gif::DecodeOptions::new()
        .read_info(std::fs::File::open(&gif_path).unwrap())
        .unwrap();
    let mut n = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        n += 1;
    }
    assert_eq!(n, 3);
    assert!(pngs.join("frame_000002.png").is_file());
    let plys = dir.path().join("ply");
    ok(&micelle(&[
        "export",
        rec.to_str().unwrap(),
        "--out",
        plys.to_str().unwrap(),
        "--format",
        "ply,bgeo",
    ]));
    assert!(plys.join("frame_000002.ply").is_file() && plys.join("frame_000002.bgeo").is_file());
    // Micelle gravity centres drawn over the fluid, into a folder made for it.
    let marked = dir.path().join("new/folder/micelles.png");
    let text = ok(&micelle(&[
        "render",
        rec.to_str().unwrap(),
        "--out",
        marked.to_str().unwrap(),
        "--micelles",
    ]));
    assert!(marked.is_file(), "{text}");
    // The exported frames render too.
    let one = dir.path().join("one.png");
    ok(&micelle(&[
        "render",
        plys.to_str().unwrap(),
        "--out",
        one.to_str().unwrap(),
    ]));
    assert!(one.is_file());
}

#[test]
fn bench_prints_json_rows() {
    let json = ok(&micelle(&[
        "bench",
        "--sizes",
        "1000",
        "--seconds",
        "0.05",
        "--dfsph-sizes",
        "500",
        "--dfsph-steps",
        "5",
        "--pbf-sizes",
        "400",
        "--pbf-frames",
        "2",
        "--cconv-sizes",
        "300",
        "--train-batch",
        "1",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let row = &v["neighbor_search"][0];
    assert_eq!(row["particles"], 1000);
    assert_eq!(row["wall_particles"], 38706);
    assert!(row["total_ms"].as_f64().unwrap() > 0.0);
    assert!(row["mean_fluid_neighbors"].as_f64().unwrap() > 10.0);
    let dfsph = &v["rows"][0];
    assert_eq!(
        (dfsph["solver"].as_str(), dfsph["particles"].as_u64()),
        (Some("dfsph"), Some(500))
    );
    assert!(dfsph["ms_per_frame"].as_f64().unwrap() > 0.0);
    assert!(dfsph["stages"]["viscosity"].as_f64().is_some());
    let pbf = &v["rows"][1];
    assert_eq!(
        (pbf["solver"].as_str(), pbf["particles"].as_u64()),
        (Some("pbf"), Some(400))
    );
    assert!(pbf["ms_per_simulated_second"].as_f64().unwrap() > 0.0);
    assert!(pbf["stages"]["density"].as_f64().is_some());
    let cconv = &v["rows"][2];
    assert_eq!(
        (cconv["solver"].as_str(), cconv["particles"].as_u64()),
        (Some("cconv"), Some(300))
    );
    assert!(
        cconv["ms_per_frame"].as_f64().unwrap() > 0.0
            && v["gemm_peak_gflops"].as_f64().unwrap() > 1.0
    );
    assert_eq!(
        (
            cconv["precision"].as_str(),
            v["rows"][3]["precision"].as_str()
        ),
        (Some("f32"), Some("bf16"))
    );
    // Then the Table 1 baselines in CConv's network, f32.
    let archs: Vec<(&str, &str)> = v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|r| r["solver"] == "cconv")
        .map(|r| {
            (
                r["arch"].as_str().unwrap(),
                r["precision"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        archs,
        [
            ("cconv", "f32"),
            ("cconv", "bf16"),
            ("splinecnn", "f32"),
            ("splinecnn3", "f32"),
            ("kpconv", "f32"),
            ("convsp", "f32"),
            ("pcnn", "f32")
        ]
    );
    let dpi = v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["solver"] == "dpi")
        .expect("a DPI-Nets row");
    assert_eq!(dpi["particles"], 300);
    assert!(
        dpi["relations"].as_u64().unwrap() > 300 && dpi["ms_per_frame"].as_f64().unwrap() > 0.0
    );
    // Training rows: each architecture in each precision, the stages within
    // the thread-seconds of the samples and the optimizer.
    let rows: Vec<(&str, &str)> = v["training"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["arch"].as_str().unwrap(),
                r["precision"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        rows,
        [
            ("cconv", "f32"),
            ("micelle", "f32"),
            ("cconv", "bf16"),
            ("micelle", "bf16")
        ]
    );
    for r in v["training"].as_array().unwrap() {
        let total = r["thread_seconds_per_iteration"].as_f64().unwrap();
        let stages: f64 = r["stages"]
            .as_object()
            .unwrap()
            .values()
            .map(|x| x.as_f64().unwrap())
            .sum();
        assert!(
            total > 0.0 && (stages - total).abs() < 1e-6 * total.max(1.0) + 1e-9,
            "{r}"
        );
    }
    // On a scene the learned rows time its fluid in its walls.
    let json = ok(&micelle(&[
        "bench",
        "--scene",
        "dambreak:2",
        "--model",
        fixture("../../models/cconv-dlf.safetensors")
            .to_str()
            .unwrap(),
        "--micelle-model",
        fixture("../../models/micelle-6k.safetensors")
            .to_str()
            .unwrap(),
        "--sizes",
        "",
        "--dfsph-sizes",
        "",
        "--pbf-sizes",
        "",
        "--surface-sizes",
        "",
        "--precisions",
        "f32",
        "--train-batch",
        "0",
        "--baselines",
        "pcnn",
        "--seconds",
        "0.05",
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["rows"][1]["arch"], "pcnn");
    let solvers: Vec<(&str, u64)> = v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["solver"].as_str().unwrap(),
                r["particles"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        solvers,
        [
            ("cconv", 3456),
            ("cconv", 3456),
            ("micelle", 3456),
            ("micelle", 3456),
            ("micelle", 3456)
        ]
    );
    for (list, says) in [
        ("kpconv,splines", "--baselines: splines is not a baseline"),
        ("cconv", "--baselines: cconv is timed in the CConv rows"),
    ] {
        fails_with(&micelle(&["bench", "--baselines", list]), &[says]);
    }
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let out = dir.path().join("o.gif");
    let o = out.to_str().unwrap();

    let empty = write("empty.msgpack.zst", b"");
    fails_with(
        &micelle(&["render", empty.to_str().unwrap(), "--out", o]),
        &["empty.msgpack.zst", "empty file"],
    );

    let full = std::fs::read(fixture("fixture_sim_0000_00.msgpack.zst")).unwrap();
    let cut = write("cut.msgpack.zst", &full[..full.len() / 2]);
    fails_with(
        &micelle(&["render", cut.to_str().unwrap(), "--out", o]),
        &["cut.msgpack.zst", "zstd"],
    );

    let bad_obj = write("bad.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n");
    let scene = write(
        "s.json",
        br#"{"walls":[{"path":"bad.obj"}],"fluids":[{"path":"Fluid.obj"}]}"#,
    );
    fails_with(
        &micelle(&[
            "scene",
            "--scene",
            scene.to_str().unwrap(),
            "--out",
            dir.path().to_str().unwrap(),
        ]),
        &["bad.obj:4", "face index 9 out of range"],
    );
    assert!(bad_obj.is_file());

    let missing = write(
        "m.json",
        br#"{"walls":[{"path":"gone.obj"}],"fluids":[{"path":"Fluid.obj"}]}"#,
    );
    fails_with(
        &micelle(&[
            "scene",
            "--scene",
            missing.to_str().unwrap(),
            "--out",
            dir.path().to_str().unwrap(),
        ]),
        &["m.json", "\"gone.obj\" not found"],
    );

    fails_with(
        &micelle(&[
            "scene",
            "--out",
            dir.path().to_str().unwrap(),
            "--format",
            "xyz",
        ]),
        &["unknown format \"xyz\""],
    );
    fails_with(
        &micelle(&["render", "/nonexistent/dir/x.msgpack.zst", "--out", o]),
        &["/nonexistent/dir/x.msgpack.zst"],
    );
    assert!(!out.exists(), "nothing is written on failure");
}

#[test]
fn generate_writes_resumable_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let args = [
        "generate",
        "--out",
        d,
        "--scenes",
        "1",
        "--valid",
        "1",
        "--frames",
        "50",
        "--particles",
        "300",
        "--seed",
        "7",
        "--json",
    ];
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(
        (v["made"].as_u64(), v["skipped"].as_u64()),
        (Some(2), Some(0))
    );
    for (split, seed) in [("train", 7), ("valid", 8)] {
        let info_path = dir
            .path()
            .join(split)
            .join(format!("sim_{seed:04}.info.json"));
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
        assert_eq!(info["complete"], true);
        assert_eq!(info["seed"], seed);
        assert!(
            info["solver"]["max_density_error_percent"]
                .as_f64()
                .unwrap()
                <= 0.0101
        );
        let rollout = micelle_io::Rollout::load(&dir.path().join(split)).unwrap();
        assert_eq!(rollout.frame_ids, (0..=50).collect::<Vec<i64>>());
        assert!(rollout.pos.iter().all(|p| p.len() == 300));
        assert_eq!(rollout.boundary.as_ref().unwrap().pos.len(), 38706);
    }
    // A finished set is skipped; a half-written scene (a record file lost) is redone.
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(
        (v["made"].as_u64(), v["skipped"].as_u64()),
        (Some(0), Some(2))
    );
    std::fs::remove_file(dir.path().join("valid/sim_0008_00.msgpack.zst")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(
        (v["made"].as_u64(), v["skipped"].as_u64()),
        (Some(1), Some(1))
    );
    assert!(dir.path().join("valid/sim_0008_00.msgpack.zst").is_file());
    // A truncated record beside its info is not counted complete: the scene is
    // made again, with a warning saying why.
    let rec = dir.path().join("train/sim_0007_00.msgpack.zst");
    let bytes = std::fs::read(&rec).unwrap();
    std::fs::write(&rec, &bytes[..bytes.len() / 2]).unwrap();
    let out = micelle(&args);
    let v: serde_json::Value = serde_json::from_str(&ok(&out)).unwrap();
    assert_eq!(
        (v["made"].as_u64(), v["skipped"].as_u64()),
        (Some(1), Some(1))
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("sim_0007: made again"), "{err}");
    assert_eq!(std::fs::read(&rec).unwrap(), bytes);
    // Asked for other frames, the set is refused with the reason, not "complete".
    let mut other = args;
    other[8] = "60";
    fails_with(
        &micelle(&other),
        &["sim_0007.info.json", "--frames 50", "60"],
    );
}

#[test]
fn a_record_with_a_nan_position_is_bad_input_naming_file_and_frame() {
    let dir = tempfile::tempdir().unwrap();
    let rec = fixture("sim_0001_00_first3.msgpack.zst");
    let mut frames = micelle_io::read_record(&rec).unwrap();
    frames[2].pos[17][1] = f32::NAN;
    let bad = dir.path().join("nan_00.msgpack.zst");
    micelle_io::write_record(&bad, &frames, 1).unwrap();
    let id = frames[2].frame_id.to_string();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/cconv-dlf.safetensors");
    let w = dir.path().join("w.safetensors");
    let d = dir.path().to_str().unwrap();
    for args in [
        vec!["compare", rec.to_str().unwrap(), bad.to_str().unwrap()],
        vec!["grid-stats", d],
        vec!["surface", d, "--out", w.to_str().unwrap()],
        // eval blamed the model ("the rollout exploded at frame 1") and exited 0.
        vec!["eval", "--model", model.to_str().unwrap(), "--data", d],
        vec![
            "train",
            "--data",
            d,
            "--out",
            w.to_str().unwrap(),
            "--iterations",
            "1",
        ],
    ] {
        fails_with(
            &micelle(&args),
            &[
                "nan_00.msgpack.zst",
                &format!("frame_id {id}"),
                "particle 17",
                "not finite",
            ],
        );
    }
    assert!(!w.exists());
}

#[test]
fn a_reused_output_folder_is_refused_replaced_whole_and_never_holds_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p");
    let rec = fixture("sim_0001_00_first3.msgpack.zst");
    let sim = |frames: &str, extra: &[&str]| {
        let mut args = vec![
            "simulate",
            "--solver",
            "micelle",
            "--init",
            rec.to_str().unwrap(),
            "--frames",
            frames,
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        micelle(&args)
    };
    // An empty folder made beforehand is no other run's: it is used.
    std::fs::create_dir(&out).unwrap();
    ok(&sim("60", &[]));
    assert_eq!(micelle_io::Rollout::load(&out).unwrap().len(), 61);
    // A second run into the same folder is refused, and the first stays whole.
    fails_with(&sim("5", &[]), &["p", "another run", "--overwrite"]);
    assert_eq!(micelle_io::Rollout::load(&out).unwrap().len(), 61);
    // With --overwrite the folder holds the new run only: no file of the old one.
    ok(&sim("5", &["--overwrite"]));
    assert_eq!(micelle_io::Rollout::load(&out).unwrap().len(), 6);
    assert!(!out.join("sim_0001_01.msgpack.zst").exists());
    // --out may not hold the --init record, even with --overwrite.
    let own = out.join("own_00.msgpack.zst");
    std::fs::copy(&rec, &own).unwrap();
    let before = std::fs::read(&own).unwrap();
    fails_with(
        &micelle(&[
            "simulate",
            "--solver",
            "micelle",
            "--init",
            own.to_str().unwrap(),
            "--frames",
            "2",
            "--out",
            out.to_str().unwrap(),
            "--overwrite",
        ]),
        &["holds the input", "own_00.msgpack.zst"],
    );
    assert_eq!(std::fs::read(&own).unwrap(), before);
}

#[test]
fn flags_that_would_be_ignored_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = fixture("sim_0001_00_first3.msgpack.zst");
    let out = dir.path().join("o");
    let sim = |extra: &[&str]| {
        let mut args = vec![
            "simulate",
            "--init",
            rec.to_str().unwrap(),
            "--frames",
            "1",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        micelle(&args)
    };
    for (extra, needles) in [
        (
            &["--solver", "micelle", "--fps", "0"][..],
            &["--fps", "micelle"][..],
        ),
        (
            &["--solver", "cconv", "--fps", "1e9", "--dt", "0.002"],
            &["--fps, --dt", "cconv"],
        ),
        (&["--solver", "cconv", "--rk2"], &["--rk2", "cconv"]),
        (&["--solver", "dfsph", "--project"], &["--project", "dfsph"]),
        (&["--solver", "dfsph", "--dt", "nan"], &["--dt", "finite"]),
    ] {
        fails_with(&sim(extra), needles);
    }
    assert!(!out.exists());
    fails_with(
        &micelle(&[
            "scene",
            "--random",
            "3",
            "--particles",
            "0",
            "--out",
            out.to_str().unwrap(),
        ]),
        &["--particles"],
    );
    // eval and demo refuse what their model or solver would ignore.
    let cconv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/cconv-dlf.safetensors");
    fails_with(
        &micelle(&[
            "eval",
            "--model",
            cconv.to_str().unwrap(),
            "--data",
            rec.to_str().unwrap(),
            "--rk2",
        ]),
        &["CConv model", "--rk2"],
    );
    fails_with(
        &micelle(&[
            "demo",
            "--solver",
            "cconv",
            "--rk2",
            "--rk2-paper",
            "--out",
            out.to_str().unwrap(),
        ]),
        &["--rk2-paper", "micelle"],
    );
    // train refuses the Micelle-only flags for CConv (they were silently
    // ignored), sweep a depth or count it would have rounded or clamped.
    let data = rec.parent().unwrap();
    let model = dir.path().join("m.safetensors");
    for flags in [
        &["--split", "density-only"][..],
        &["--root", "fluid", "--train-micelles", "exact"],
    ] {
        fails_with(
            &train("cconv", data, &model, flags),
            &[flags[0], "--arch micelle"],
        );
    }
    assert!(!model.exists());
    let micelle_model =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/micelle-6k.safetensors");
    for (flag, value) in [
        ("--max-depth", "4.5"),
        ("--max-depth", "300"),
        ("--max-pts", "2.5"),
    ] {
        fails_with(
            &micelle(&[
                "sweep",
                "--model",
                micelle_model.to_str().unwrap(),
                "--data",
                rec.to_str().unwrap(),
                "--out",
                dir.path().join("sw").to_str().unwrap(),
                flag,
                value,
            ]),
            &[flag, value],
        );
    }
    // An image too large to hold is refused before anything is allocated.
    let gif = dir.path().join("x.gif");
    fails_with(
        &micelle(&[
            "render",
            rec.to_str().unwrap(),
            "--out",
            gif.to_str().unwrap(),
            "--width",
            "100000",
            "--height",
            "100000",
        ]),
        &["at most 8192"],
    );
    // Every limit is a flag: lowered, each refuses what the default accepts.
    let small = dir.path().join("small.gif");
    fails_with(
        &micelle(&[
            "render",
            rec.to_str().unwrap(),
            "--out",
            small.to_str().unwrap(),
            "--width",
            "200",
            "--max-side",
            "100",
        ]),
        &["at most 100", "--max-side"],
    );
    let export = |extra: &[&str]| {
        let o = dir.path().join("exp");
        let mut args = vec![
            "export",
            rec.to_str().unwrap(),
            "--out",
            o.to_str().unwrap(),
            "--overwrite",
        ];
        args.extend_from_slice(extra);
        micelle(&args)
    };
    fails_with(
        &export(&["--max-record-bytes", "1000"]),
        &["sim_0001_00_first3", "--max-record-bytes"],
    );
    ok(&export(&[]));
    let scene_out = dir.path().join("sc");
    fails_with(
        &micelle(&[
            "scene",
            "--max-lattice-points",
            "1000",
            "--out",
            scene_out.to_str().unwrap(),
        ]),
        &["lattice points", "--max-lattice-points"],
    );
    // --resume without a checkpoint does not start afresh unnoticed.
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    std::fs::copy(&rec, data.join("sim_0001_00.msgpack.zst")).unwrap();
    let w = dir.path().join("w.safetensors");
    fails_with(
        &micelle(&[
            "train",
            "--data",
            data.to_str().unwrap(),
            "--out",
            w.to_str().unwrap(),
            "--iterations",
            "1",
            "--batch",
            "1",
            "--resume",
        ]),
        &["no checkpoint", "--resume"],
    );
}

#[test]
fn simulate_and_compare_a_record() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sim");
    let rec = fixture("sim_0001_00_first3.msgpack.zst");
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "simulate",
        "--solver",
        "dfsph",
        "--init",
        rec.to_str().unwrap(),
        "--frames",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--format",
        "records,ply",
        "--json",
    ])))
    .unwrap();
    assert_eq!(v["frames"], 2);
    assert_eq!(v["steps"], 40);
    // Plausibility of every frame, named so a reader finds it.
    let p = &v["plausibility"];
    assert_eq!(p["frames"].as_array().unwrap().len(), 3);
    for key in [
        "kinetic_energy_max",
        "height_final_m",
        "compression_mean_pct",
        "outside_max",
    ] {
        assert!(p["summary"][key].is_number(), "{key} in {p}");
    }
    assert!(out.join("frame_000002.ply").is_file());
    let listing = |d: &Path| {
        let mut v: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        v.sort();
        v
    };
    let before = (listing(&out), listing(dir.path()));
    // Frames 1 and 2 of the reference are ballistic (the body is in the air), so
    // the solver reproduces them to float rounding.
    let c: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "compare",
        rec.to_str().unwrap(),
        out.to_str().unwrap(),
        "--energy-from",
        "1",
        "--json",
    ])))
    .unwrap();
    assert_eq!(c["frames"], serde_json::json!([0, 1, 2]));
    let ke = &c["kinetic_energy_mean"];
    let (ka, kb) = (
        ke["reference"].as_f64().unwrap(),
        ke["candidate"].as_f64().unwrap(),
    );
    assert!(ka > 0.0 && (ka - kb).abs() < 1e-4 * ka, "{c}");
    assert!(c["mean_mm"].as_f64().unwrap() < 0.01, "{c}");
    assert!(c["com_max_dev_mm"].as_f64().unwrap() < 0.01);
    // The same frames measured the same way: identical plausibility.
    let (pr, pc) = (
        &c["plausibility"]["reference"]["frames"],
        &c["plausibility"]["candidate"]["frames"],
    );
    assert_eq!(pr.as_array().unwrap().len(), 3);
    let h = |p: &serde_json::Value| p[0]["height_m"].as_f64().unwrap();
    assert_eq!(h(pr), h(pc));
    assert_eq!(pr[0]["outside"], 0);
    // Without --plot nothing was written: the inputs may be read-only data.
    assert_eq!((listing(&out), listing(dir.path())), before);
    let plot = dir.path().join("plots/c.png");
    let said = ok(&micelle(&[
        "compare",
        rec.to_str().unwrap(),
        out.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ]));
    assert!(plot.is_file() && said.contains("c.png"), "{said}");
    // A broken init record is a one-line error naming the file.
    let bad = dir.path().join("bad.msgpack.zst");
    std::fs::write(&bad, b"\x28\xb5\x2f\xfd").unwrap();
    fails_with(
        &micelle(&[
            "simulate",
            "--init",
            bad.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]),
        &["bad.msgpack.zst"],
    );
}

#[test]
fn check_reference_eval_and_cconv_rollout() {
    let (dir, data, model) = three_frame_data();
    // The golden files pass; a folder without them is an error.
    let fixtures = fixture("");
    let golden = dir.path().join("golden");
    std::fs::create_dir(&golden).unwrap();
    for f in ["cconv_layer.safetensors", "network_step.safetensors"] {
        std::fs::copy(fixtures.join(f), golden.join(f)).unwrap();
    }
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "check-reference",
        golden.to_str().unwrap(),
        "--json",
    ])))
    .unwrap();
    assert_eq!(v["failed"], 0);
    assert!(v["cases"].as_array().unwrap().len() >= 20);
    fails_with(
        &micelle(&["check-reference", dir.path().join("none").to_str().unwrap()]),
        &["none"],
    );
    // Evaluate the published model on the three-frame reference excerpt.
    let eval = |extra: &[&str]| {
        let args = [
            "eval",
            "--model",
            model.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--json",
        ];
        micelle(&[&args[..], extra].concat())
    };
    let e: serde_json::Value = serde_json::from_str(&ok(&eval(&[]))).unwrap();
    assert_eq!(e["scenes"], 1);
    // The body is in free fall in these frames: the model's n+1 error is small.
    let n1 = e["err_n1_mm"].as_f64().unwrap();
    assert!(n1 > 0.0 && n1 < 5.0, "{e}");
    // bf16 conv inputs move the n+1 error by far less than 1 %.
    let eval_bf16 = |precision: &str| eval(&["--precision", precision]);
    let b: serde_json::Value = serde_json::from_str(&ok(&eval_bf16("bf16"))).unwrap();
    assert_eq!(b["precision"], "bf16");
    let n1_bf16 = b["err_n1_mm"].as_f64().unwrap();
    assert!((n1_bf16 - n1).abs() < 0.01 * n1, "{n1_bf16} vs {n1}");
    let bad_precision = eval_bf16("f16");
    assert!(!bad_precision.status.success());
    assert!(String::from_utf8_lossy(&bad_precision.stderr).contains("unknown precision \"f16\""));
    // Roll out the same state with the network.
    let out = dir.path().join("roll");
    let s: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "simulate",
        "--solver",
        "cconv",
        "--model",
        model.to_str().unwrap(),
        "--init",
        data.join("sim_0001_00.msgpack.zst").to_str().unwrap(),
        "--frames",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ])))
    .unwrap();
    assert_eq!(s["frames"], 3);
    assert_eq!(micelle_io::Rollout::load(&out).unwrap().len(), 4);
    // A model file of the wrong shape is a one-line error.
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"not a model").unwrap();
    fails_with(
        &micelle(&[
            "eval",
            "--model",
            bad.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
        ]),
        &["bad.safetensors"],
    );
}

#[test]
fn train_cconv_checkpoints_and_resumes_exactly() {
    train_resumes_exactly("cconv");
}

#[test]
fn moments_kept_in_bf16_make_a_smaller_checkpoint_that_resumes_exactly() {
    let (dir, _) =
        train_resumes_exactly_on("cconv", three_frame_data(), &["--bf16-moments-every", "2"]);
    // The safetensors header: its length (u64, little-endian), then JSON.
    let bytes = std::fs::read(dir.path().join("b.ckpt.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let dtype = |k: &str| header[k]["dtype"].as_str().unwrap().to_owned();
    let names: Vec<&String> = header.as_object().unwrap().keys().collect();
    let moments: Vec<&&String> = names.iter().filter(|k| k.starts_with("adam.")).collect();
    assert!(!moments.is_empty());
    for k in moments {
        assert_eq!(dtype(k), "BF16", "{k}");
    }
    // The weights stay f32 (any exactly representable tensor, e.g. zero,
    // may be stored compactly too).
    let weights: Vec<String> = names
        .iter()
        .filter(|k| !k.starts_with("adam.") && **k != "__metadata__")
        .map(|k| dtype(k))
        .collect();
    assert!(weights.iter().any(|d| d == "F32"));
}

#[test]
fn bf16_training_without_amx_says_it_is_the_slower_choice() {
    let (dir, data, model) = three_frame_data();
    let stderr = |precision: &str| {
        let out = dir.path().join(format!("{precision}.safetensors"));
        let model = model.to_str().unwrap();
        let run = train(
            "cconv",
            &data,
            &out,
            &[
                "--iterations",
                "1",
                "--batch",
                "1",
                "--init",
                model,
                "--precision",
                precision,
                "--json",
            ],
        );
        ok(&run);
        String::from_utf8(run.stderr).unwrap()
    };
    let warned = |stderr: &str| stderr.contains("warning: --precision bf16 without AMX");
    assert!(!warned(&stderr("f32")));
    assert_eq!(
        warned(&stderr("bf16")),
        !micelle_learn::bf16::uses_amx(),
        "the warning appears exactly where bf16 has no tile unit"
    );
}

#[test]
fn train_micelle_resumes_exactly_and_rolls_out_with_rk2() {
    let (dir, model) = train_resumes_exactly("micelle");
    let f = micelle_learn::tensors::TensorFile::read(&model).unwrap();
    let settings: serde_json::Value = serde_json::from_str(&f.metadata["micelle"]).unwrap();
    assert_eq!(settings["k_nearest"], 3);
    assert_eq!(settings["lambda"], 1.0);
    // A new model grids from the container's cube and trains step 2 on its
    // own predicted micelles (docs/method.md §2, §5).
    assert_eq!(settings["root"], "Container");
    assert_eq!(settings["train_micelles"], "Predicted");
    let data = dir.path().join("data");
    let e: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "eval",
        "--model",
        model.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--rk2",
        "--json",
    ])))
    .unwrap();
    assert_eq!(
        (e["arch"].as_str(), e["rk2"].as_bool()),
        (Some("micelle"), Some(true))
    );
    assert!(e["err_n1_mm"].as_f64().unwrap().is_finite());
    let init = data.join("sim_0001_00.msgpack.zst");
    let roll = |out: &Path, extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "simulate",
            "--solver",
            "micelle",
            "--model",
            model.to_str().unwrap(),
            "--init",
            init.to_str().unwrap(),
            "--frames",
            "4",
            "--out",
            out.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(&ok(&micelle(&args))).unwrap()
    };
    let out = dir.path().join("roll");
    let s = roll(&out, &["--rk2"]);
    assert_eq!(
        (s["frames"].as_u64(), s["solver"].as_str()),
        (Some(4), Some("micelle+rk2"))
    );
    // NN-RK2: frame 2 = 2 x1 - x0 + g dt² and frame 4 = 2 x3 - x2 + g dt² (no
    // network call); the paper's form drops g dt².
    let paper = dir.path().join("paper");
    roll(&paper, &["--rk2", "--rk2-paper"]);
    for (folder, g) in [(&out, -9.81f32), (&paper, 0.0)] {
        let r = micelle_io::Rollout::load(folder).unwrap();
        for (a, b, c) in [(0, 1, 2), (2, 3, 4)] {
            for (i, p) in r.pos[c].iter().enumerate() {
                for k in 0..3 {
                    let gk = if k == 1 { g } else { 0.0 };
                    assert_eq!(
                        p[k],
                        2.0 * r.pos[b][i][k] - r.pos[a][i][k] + gk * 0.02 * 0.02
                    );
                }
            }
        }
    }
    // With the projection every particle stays inside the box (inset by r).
    let projected = dir.path().join("projected");
    roll(&projected, &["--project"]);
    let r = micelle_io::Rollout::load(&projected).unwrap();
    let (lo, hi) = r.boundary.as_ref().unwrap().inner_bounds(0.025);
    assert!(
        r.pos
            .iter()
            .flatten()
            .all(|p| (0..3).all(|k| p[k] >= lo[k] && p[k] <= hi[k]))
    );
    // The Figure 5 sweep: one row per value, a table and plots.
    let sweep = dir.path().join("sweep");
    ok(&micelle(&[
        "sweep",
        "--model",
        model.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        sweep.to_str().unwrap(),
        "--epsilon",
        "0.4,0.8",
        "--max-depth",
        "6",
        "--max-pts",
        "",
    ]));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sweep.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(v["rows"].as_array().unwrap().len(), 3);
    for f in ["sweep.md", "epsilon_error.png", "max_depth_ms.png"] {
        assert!(sweep.join(f).is_file(), "{f}");
    }
    // A CConv file is refused by --solver micelle, with the file named.
    let cconv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/cconv-dlf.safetensors");
    fails_with(
        &micelle(&[
            "simulate",
            "--solver",
            "micelle",
            "--model",
            cconv.to_str().unwrap(),
            "--init",
            init.to_str().unwrap(),
            "--frames",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]),
        &["cconv-dlf.safetensors"],
    );
}

/// A bundled Micelle net (its second output correcting NN-RK2's skipped frame)
/// trains in the two-frames-per-call loop on five-frame windows, resumes to the
/// bit, records its form, rolls out with --rk2 and refuses another form.
#[test]
fn a_bundled_micelle_net_trains_resumes_exactly_and_keeps_its_form() {
    let (dir, three, model) = three_frame_data();
    // Five frames of ground truth: DFSPH continues the fixture's first frame.
    let data = dir.path().join("five");
    ok(&micelle(&[
        "simulate",
        "--init",
        three.join("sim_0001_00.msgpack.zst").to_str().unwrap(),
        "--frames",
        "4",
        "--out",
        data.to_str().unwrap(),
    ]));
    // Three frames are too few for two calls of two frames.
    fails_with(
        &train(
            "micelle",
            &three,
            &dir.path().join("x.safetensors"),
            &["--bundle", "gravity"],
        ),
        &["t+4"],
    );
    // A small rate: four steps of Adam at 1e-3 on one window wreck any model
    // (the plain one lets particles out too), and move the fresh head's every
    // weight by the rate at once.
    let flags = ["--bundle", "gravity", "--lr", "1e-5"];
    let (dir, m) = train_resumes_exactly_on("micelle", (dir, data.clone(), model), &flags);
    let f = micelle_learn::tensors::TensorFile::read(&m).unwrap();
    let settings: serde_json::Value = serde_json::from_str(&f.metadata["micelle"]).unwrap();
    assert_eq!(settings["bundle"], "gravity");
    assert!(f.tensors.contains_key("bundle_conv.kernel"));
    let head = &f.tensors["bundle_dense.bias"].data;
    assert!(
        head.iter().any(|b| *b != 0.0),
        "the second output did not train: {head:?}"
    );
    let out = dir.path().join("roll");
    let init = data.join("sim_0001_00.msgpack.zst");
    let mut args = vec![
        "simulate",
        "--solver",
        "micelle",
        "--model",
        m.to_str().unwrap(),
        "--init",
        init.to_str().unwrap(),
        "--frames",
        "4",
        "--rk2",
        "--out",
        out.to_str().unwrap(),
    ];
    ok(&micelle(&args));
    // Its skipped frames are no longer the plain extrapolation.
    let r = micelle_io::Rollout::load(&out).unwrap();
    let plain = |i: usize, k: usize| {
        2.0 * r.pos[1][i][k] - r.pos[0][i][k] + if k == 1 { -9.81 * 4e-4 } else { 0.0 }
    };
    assert!((0..r.pos[2].len()).any(|i| (0..3).any(|k| r.pos[2][i][k] != plain(i, k))));
    args.extend_from_slice(&["--rk2-paper", "--overwrite"]);
    fails_with(
        &micelle(&args),
        &[
            m.file_name().unwrap().to_str().unwrap(),
            "Gravity",
            "--rk2-paper",
        ],
    );
}

/// A temporary folder with `data/`, three ground-truth frames of a 6K scene,
/// and the published model's path.
fn three_frame_data() -> (tempfile::TempDir, PathBuf, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    std::fs::copy(
        fixture("sim_0001_00_first3.msgpack.zst"),
        data.join("sim_0001_00.msgpack.zst"),
    )
    .unwrap();
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/cconv-dlf.safetensors");
    (dir, data, model)
}

/// A student's states labelled by a teacher (one record per start, resumable),
/// then a Micelle net with the particle-level fluid conv trained on them beside
/// the ground truth: the recipe names the extra data and its weight, the model
/// file its layer-0 setting.
#[test]
fn onpolicy_data_trains_beside_the_ground_truth() {
    let (dir, data, model) = three_frame_data();
    let (m, d) = (model.to_str().unwrap(), data.to_str().unwrap());
    let op = dir.path().join("op");
    let o = op.to_str().unwrap();
    let args = [
        "onpolicy",
        "--student",
        m,
        "--teacher",
        m,
        "--data",
        d,
        "--out",
        o,
        "--frames",
        "2",
        "--every",
        "1",
        "--label-frames",
        "2",
        "--json",
    ];
    let r: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(
        (r["starts"].as_u64(), r["windows"].as_u64()),
        (Some(2), Some(2))
    );
    assert!(op.join("train/sim_0001-op0002_00.msgpack.zst").is_file());
    let again: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(again["skipped"], 1);
    let out = dir.path().join("m.safetensors");
    ok(&micelle(&[
        "train",
        "--arch",
        "micelle",
        "--data",
        d,
        "--extra-data",
        o,
        "--extra-repeat",
        "3",
        "--fluid-conv0",
        "particle",
        "--out",
        out.to_str().unwrap(),
        "--iterations",
        "2",
        "--batch",
        "1",
        "--init",
        m,
        "--json",
    ]));
    let f = micelle_learn::tensors::TensorFile::read(&out).unwrap();
    let recipe: serde_json::Value = serde_json::from_str(&f.metadata["recipe"]).unwrap();
    assert_eq!(recipe["extra_data"][0], o);
    assert_eq!(recipe["extra_repeat"], 3);
    // 1 ground-truth window and 2 on-policy windows listed 3 times.
    assert_eq!(recipe["windows"], 7);
    let settings: serde_json::Value = serde_json::from_str(&f.metadata["micelle"]).unwrap();
    assert_eq!(settings["fluid_conv0"], "Particle");
}

/// Trains 4 iterations (two samples side by side in each) in one go and 2 + 2
/// with a resume; both must agree to the bit. Returns the folder and the
/// finished model.
fn train_resumes_exactly(arch: &str) -> (tempfile::TempDir, PathBuf) {
    train_resumes_exactly_on(arch, three_frame_data(), &[])
}

/// [`train_resumes_exactly`] on `(folder, data, init model)` with `flags`.
fn train_resumes_exactly_on(
    arch: &str,
    (dir, data, model): (tempfile::TempDir, PathBuf, PathBuf),
    flags: &[&str],
) -> (tempfile::TempDir, PathBuf) {
    let mut schedule = vec![
        "--iterations",
        "4",
        "--batch",
        "2",
        "--checkpoint-every",
        "2",
    ];
    schedule.extend_from_slice(flags);
    let run = |out: &Path, extra: &[&str]| {
        let mut args = schedule.clone();
        args.extend_from_slice(&["--init", model.to_str().unwrap(), "--json"]);
        args.extend_from_slice(extra);
        ok(&train(arch, &data, out, &args))
    };
    let a = dir.path().join("a.safetensors");
    let b = dir.path().join("b.safetensors");
    run(&a, &[]);
    let stopped: serde_json::Value =
        serde_json::from_str(&run(&b, &["--stop-after", "2"])).unwrap();
    assert_eq!(stopped["iteration"], 2);
    // Without --resume an existing checkpoint is refused, not overwritten.
    fails_with(
        &train(arch, &data, &b, &schedule),
        &["b.ckpt.safetensors", "--resume"],
    );
    run(&b, &["--resume"]);
    let weights = |p: &Path| {
        let f = micelle_learn::tensors::TensorFile::read(p).unwrap();
        f.tensors
            .into_iter()
            .map(|(k, t)| (k, t.data))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        weights(&a),
        weights(&b),
        "resumed training differs from the uninterrupted run"
    );
    let loss = |p: &Path| {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| l.split(',').take(2).collect::<Vec<_>>().join(","))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        loss(&dir.path().join("a.loss.csv")),
        loss(&dir.path().join("b.loss.csv"))
    );
    assert!(dir.path().join("a.loss.png").is_file());
    // The model records its recipe and loads for evaluation.
    let f = micelle_learn::tensors::TensorFile::read(&a).unwrap();
    assert_eq!(f.metadata["arch"], arch);
    assert_eq!(
        f.metadata["format"],
        micelle_sim::model::MODEL_FORMAT.to_string()
    );
    let recipe: serde_json::Value = serde_json::from_str(&f.metadata["recipe"]).unwrap();
    assert_eq!(
        (recipe["iterations"].as_u64(), recipe["batch"].as_u64()),
        (Some(4), Some(2))
    );
    ok(&micelle(&[
        "eval",
        "--model",
        a.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
    ]));
    (dir, a)
}

#[test]
fn plot_loss_draws_runs_side_by_side_and_names_a_bad_log() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, bad) = (
        dir.path().join("a.loss.csv"),
        dir.path().join("b.loss.csv"),
        dir.path().join("bad.loss.csv"),
    );
    let header = "iteration,loss,lr,seconds,scale_loss\n";
    std::fs::write(
        &a,
        format!("{header}1,5.0,0.001,1.0,0\n2,4.0,0.001,2.0,0\n"),
    )
    .unwrap();
    std::fs::write(
        &b,
        format!("{header}1,5.5,0.001,1.0,0\n2,4.2,0.001,2.0,0\n"),
    )
    .unwrap();
    std::fs::write(&bad, format!("{header}1,five,0.001,1.0,0\n")).unwrap();
    let png = dir.path().join("both.png");
    let (a, b, bad, png_s) = (
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        bad.to_str().unwrap(),
        png.to_str().unwrap(),
    );
    ok(&micelle(&[
        "plot-loss",
        a,
        b,
        "--labels",
        "f32,bf16",
        "--out",
        png_s,
    ]));
    let bytes = std::fs::read(&png).unwrap();
    assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 1000);
    fails_with(
        &micelle(&["plot-loss", a, bad, "--out", png_s]),
        &["bad.loss.csv", "line 2"],
    );
    fails_with(
        &micelle(&["plot-loss", a, b, "--labels", "f32", "--out", png_s]),
        &["--labels"],
    );
}

#[test]
fn generate_dpi_dambreak_resumes_byte_for_byte_and_refuses_another_recipe() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let args = [
        "generate",
        "--dataset",
        "dpi-dambreak",
        "--out",
        d,
        "--scenes",
        "1",
        "--frames",
        "12",
        "--seed",
        "3",
        "--json",
    ];
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(v["made"].as_u64(), Some(1));
    let train = dir.path().join("train");
    let rec = train.join("sim_0003_00.msgpack.zst");
    let info = train.join("sim_0003.info.json");
    let bytes = std::fs::read(&rec).unwrap();
    let frames = micelle_io::read_record(&rec).unwrap();
    assert_eq!(frames.len(), 13);
    // The 12 x 24 x 12 block in the records' units (FleX's / 1.1), at rest,
    // and the velocities the backward differences of the positions at 60 fps.
    assert!(frames.iter().all(|f| f.pos.len() == 3456));
    assert!(frames[0].vel.iter().all(|v| *v == [0.0; 3]));
    let top = frames[0].pos.iter().map(|p| p[1]).fold(0.0f32, f32::max);
    assert!((top - 1.265 / 1.1).abs() < 0.006, "{top}");
    for (a, b) in frames.windows(2).map(|w| (&w[0], &w[1])) {
        for k in [0, 1000, 3455] {
            let fd = (b.pos[k][1] - a.pos[k][1]) * 60.0;
            assert!((b.vel[k][1] - fd).abs() < 1e-3, "{} {fd}", b.vel[k][1]);
        }
    }
    let walls = frames[0].boundary.as_ref().unwrap();
    assert!(walls.pos.len() > 6000 && walls.pos.len() == walls.normals.len());
    let text = std::fs::read_to_string(&info).unwrap();
    let meta: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(meta["recipe"]["fps"], 60.0);
    assert_eq!(meta["recipe"]["pbf"]["numIterations"], 4);
    assert!(
        meta["origin"]["walls"]
            .as_str()
            .unwrap()
            .contains("regular grid")
    );
    // Lost, the record is made again byte for byte; so is a scene whose info
    // was never written (interrupted).
    std::fs::remove_file(&rec).unwrap();
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(v["made"].as_u64(), Some(1));
    assert_eq!(std::fs::read(&rec).unwrap(), bytes);
    std::fs::remove_file(&info).unwrap();
    ok(&micelle(&args));
    assert_eq!(std::fs::read(&rec).unwrap(), bytes);
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&args))).unwrap();
    assert_eq!(v["skipped"].as_u64(), Some(1));
    // Another data set, another length or a particle count: refused in one line.
    let mut six = args;
    six[2] = "6k";
    fails_with(
        &micelle(&six),
        &["sim_0003.info.json", "--dataset dpi-dambreak"],
    );
    let mut longer = args;
    longer[8] = "13";
    fails_with(&micelle(&longer), &["--frames 12", "13"]);
    let mut with_n = args.to_vec();
    with_n.extend(["--particles", "100"]);
    fails_with(
        &micelle(&with_n),
        &["--particles has no effect on --dataset dpi-dambreak"],
    );
    let out = micelle(&["generate", "--dataset", "dam", "--out", d, "--scenes", "1"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("'dam': the data sets are 6k and dpi-dambreak"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&rec).unwrap(),
        bytes,
        "a refused run writes nothing"
    );
}

#[test]
fn simulate_pbf_refuses_bad_parameters_and_other_solvers_flags() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("pbf.json");
    std::fs::write(&cfg, r#"{"numIterations": 0}"#).unwrap();
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    let c = cfg.to_str().unwrap();
    let base = [
        "simulate",
        "--solver",
        "pbf",
        "--scene",
        "dambreak:1",
        "--frames",
        "2",
        "--out",
        o,
    ];
    let mut bad = base.to_vec();
    bad.extend(["--pbf-config", c]);
    fails_with(&micelle(&bad), &["pbf.json", "numIterations = 0"]);
    std::fs::write(&cfg, r#"{"viscosty": 1}"#).unwrap();
    fails_with(&micelle(&bad), &["pbf.json", "viscosty"]);
    let mut dt = base.to_vec();
    dt.extend(["--dt", "0.002"]);
    fails_with(&micelle(&dt), &["--dt", "no effect on --solver pbf"]);
    let mut cc = vec![
        "simulate", "--solver", "cconv", "--scene", "dambreak", "--frames", "1",
    ];
    cc.extend(["--out", o, "--pbf-config", c]);
    fails_with(
        &micelle(&cc),
        &["--pbf-config", "no effect on --solver cconv"],
    );
    fails_with(
        &micelle(&[
            "simulate",
            "--solver",
            "pbf",
            "--scene",
            "dambreak:x",
            "--out",
            o,
        ]),
        &["dambreak:x", "whole number"],
    );
    assert!(!out.exists(), "nothing is written on failure");
    fails_with(
        &micelle(&["demo", "--solver", "pbf", "--out", o]),
        &["--solver pbf", "demo --solver pbf --scene dambreak"],
    );
    std::fs::write(&cfg, r#"{"viscosity": 1.0}"#).unwrap();
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&{
        let mut a = bad.clone();
        a.push("--json");
        a
    })))
    .unwrap();
    assert_eq!(v["run"]["params"]["viscosity"], 1.0);
    assert_eq!(v["frames"], 2);
    assert_eq!(v["plausibility"]["summary"]["outside_final"], 0);
    // The demo of the DamBreak: the shipped DamBreak models at 60 fps, and PBF.
    let demo = |solver: &str| -> serde_json::Value {
        let d = dir.path().join(format!("demo_{solver}"));
        serde_json::from_str(&ok(&micelle(&[
            "demo",
            "--scene",
            "dambreak:1",
            "--solver",
            solver,
            "--frames",
            "3",
            "--compare-frames",
            "1",
            "--mesh-every",
            "0",
            "--picture-every",
            "1",
            "--out",
            d.to_str().unwrap(),
            "--json",
        ])))
        .unwrap()
    };
    let m = demo("micelle");
    assert_eq!(m["fluid_particles"], 3456);
    assert!(
        m["model"]
            .as_str()
            .unwrap()
            .ends_with("micelle-dambreak.safetensors")
    );
    assert!(m["cconv_ms_per_frame"].as_f64().unwrap() > 0.0);
    assert_eq!(m["pngs"], 4);
    assert_eq!(demo("pbf")["solver"], "pbf");
}

/// A model file's metadata entry `key`, parsed.
fn model_metadata(path: &Path, key: &str) -> serde_json::Value {
    let f = micelle_learn::tensors::TensorFile::read(path).unwrap();
    serde_json::from_str(&f.metadata[key]).unwrap()
}

#[test]
fn models_train_and_evaluate_at_the_dambreak_frame_rate_and_scale() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("data");
    let ds = d.to_str().unwrap();
    ok(&micelle(&[
        "generate",
        "--dataset",
        "dpi-dambreak",
        "--out",
        ds,
        "--scenes",
        "1",
        "--valid",
        "1",
        "--frames",
        "8",
        "--seed",
        "5",
    ]));
    let dlf = [
        "--iterations",
        "2",
        "--batch",
        "2",
        "--gravity",
        "0,-8.91818181818182,0",
        "--no-random-rotation",
    ];
    let cconv = dir.path().join("c.safetensors");
    ok(&train("cconv", &d, &cconv, &dlf));
    // The data's 60 fps and DLF's gravity are the model's, and its recipe's.
    let meta = model_metadata(&cconv, "cconv");
    assert!((meta["dt"].as_f64().unwrap() - 1.0 / 60.0).abs() < 1e-7);
    assert!((meta["gravity"][1].as_f64().unwrap() + 8.918182).abs() < 1e-5);
    let config = model_metadata(&cconv, "config");
    assert_eq!(config["random_rotation"], false);
    assert!((config["frame_dt"].as_f64().unwrap() - 1.0 / 60.0).abs() < 1e-7);
    let mut at50 = dlf.to_vec();
    at50.extend(["--fps", "50"]);
    fails_with(
        &train("cconv", &d, &dir.path().join("x.safetensors"), &at50),
        &["train", "60 fps", "--fps 50"],
    );
    let micelle_net = dir.path().join("m.safetensors");
    let mut small = dlf.to_vec();
    small.extend(["--max-pts", "64"]);
    ok(&train("micelle", &d, &micelle_net, &small));
    let settings = model_metadata(&micelle_net, "micelle");
    assert_eq!(settings["gridding"]["max_pts"], 64);
    assert_eq!(settings["scale_gridding"]["max_pts"], 64);
    assert!((settings["frame_dt"].as_f64().unwrap() - 1.0 / 60.0).abs() < 1e-7);
    fails_with(
        &train("cconv", &d, &dir.path().join("x.safetensors"), &small),
        &["--max-pts", "--arch micelle"],
    );
    // Evaluated in FleX's units (x 1.1) by default, the splash 2 s at 60 fps.
    let eval = |model: &Path, extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "eval",
            "--model",
            model.to_str().unwrap(),
            "--data",
            ds,
            "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str(&ok(&micelle(&args))).unwrap()
    };
    for m in [&cconv, &micelle_net] {
        let (dlf_units, metres) = (eval(m, &[]), eval(m, &["--scale", "1"]));
        assert_eq!(dlf_units["scale"], 1.1);
        assert_eq!(dlf_units["fps"], 60.0);
        let ratio =
            dlf_units["err_n1_mm"].as_f64().unwrap() / metres["err_n1_mm"].as_f64().unwrap();
        assert!((ratio - 1.1).abs() < 1e-9, "{ratio}");
    }
    // A model of 50 fps frames is not scored on 60 fps records, nor labels a
    // 60 fps student's on-policy states.
    let published = fixture("../../models/cconv-dlf.safetensors");
    fails_with(
        &micelle(&[
            "onpolicy",
            "--student",
            micelle_net.to_str().unwrap(),
            "--teacher",
            published.to_str().unwrap(),
            "--data",
            ds,
            "--out",
            dir.path().join("op").to_str().unwrap(),
        ]),
        &["cconv-dlf.safetensors", "50.000 fps", "60.000"],
    );
    // The DamBreak's own solver labels the student's states instead: its
    // frames are PBF's continuation, inside the box.
    let op = dir.path().join("op_pbf");
    let v: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
        "onpolicy",
        "--student",
        micelle_net.to_str().unwrap(),
        "--teacher",
        "pbf",
        "--data",
        ds,
        "--out",
        op.to_str().unwrap(),
        "--frames",
        "4",
        "--every",
        "2",
        "--label-frames",
        "2",
        "--max-outside",
        "1",
        "--json",
    ])))
    .unwrap();
    assert_eq!(
        (v["starts"].as_u64(), v["windows"].as_u64()),
        (Some(2), Some(2))
    );
    let rec = micelle_io::read_record(&op.join("train/sim_0005-op0002_00.msgpack.zst")).unwrap();
    let walls = rec[0].boundary.as_ref().unwrap();
    let lo = walls.pos.iter().fold(f32::INFINITY, |m, p| m.min(p[0]));
    assert_eq!(rec.len(), 3);
    assert!(rec[2].pos.iter().all(|p| p[0] >= lo && p[1] >= 0.0));
    fails_with(
        &micelle(&["eval", "--model", published.to_str().unwrap(), "--data", ds]),
        &["cconv-dlf.safetensors", "50.000 fps", "60 fps"],
    );
}

/// CConv's network with a Table 1 baseline's convolutions, and DPI-Nets
/// (docs/baselines.md): each trains from scratch, its file names its
/// architecture, and it evaluates and rolls out under that name; a file of
/// another basis is refused as --init.
#[test]
fn the_baselines_convolutions_train_evaluate_and_roll_out() {
    let (dir, data, cconv) = three_frame_data();
    for arch in ["splinecnn", "splinecnn3", "kpconv", "convsp", "pcnn", "dpi"] {
        let out = dir.path().join(format!("{arch}.safetensors"));
        let run = train(
            arch,
            &data,
            &out,
            &["--iterations", "2", "--batch", "1", "--seed", "4", "--json"],
        );
        let t = ok(&run);
        let loss = t
            .split("\"final_loss_mean_last10\":")
            .nth(1)
            .and_then(|r| r.split([',', '}']).next())
            .and_then(|v| v.parse::<f64>().ok());
        assert!(loss.is_some_and(f64::is_finite), "{arch}: {t}");
        let e: serde_json::Value = serde_json::from_str(&ok(&micelle(&[
            "eval",
            "--model",
            out.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--json",
        ])))
        .unwrap();
        assert_eq!(e["arch"], arch);
        assert!(e["err_n1_mm"].as_f64().unwrap() > 0.0, "{arch}: {e}");
        let roll = dir.path().join(format!("{arch}-roll"));
        let s = ok(&micelle(&[
            "simulate",
            "--solver",
            if arch == "dpi" { "dpi" } else { "cconv" },
            "--model",
            out.to_str().unwrap(),
            "--init",
            fixture("sim_0001_00_first3.msgpack.zst").to_str().unwrap(),
            "--frames",
            "2",
            "--out",
            roll.to_str().unwrap(),
        ]));
        assert!(s.starts_with(&format!("{arch}: ")), "{s}");
    }
    // DPI-Nets, which ships no model, is a demo's solver with one.
    let demo = ok(&micelle(&[
        "demo",
        "--solver",
        "dpi",
        "--model",
        dir.path().join("dpi.safetensors").to_str().unwrap(),
        "--frames",
        "1",
        "--compare-frames",
        "0",
        "--mesh-every",
        "0",
        "--out",
        dir.path().join("demo-dpi").to_str().unwrap(),
    ]));
    assert!(demo.contains("dpi"), "{demo}");
    // --init of another basis is refused, naming the file and both names.
    let out = dir.path().join("x.safetensors");
    fails_with(
        &train(
            "kpconv",
            &data,
            &out,
            &["--iterations", "1", "--init", cconv.to_str().unwrap()],
        ),
        &[
            "cconv-dlf.safetensors",
            "a cconv network, not --arch kpconv",
        ],
    );
    fails_with(
        &train(
            "dpi",
            &data,
            &out,
            &["--iterations", "1", "--init", cconv.to_str().unwrap()],
        ),
        &["cconv-dlf.safetensors", "a cconv network, not --arch dpi"],
    );
    fails_with(
        &train(
            "dpi",
            &data,
            &out,
            &["--iterations", "1", "--gravity", "0,-9,0"],
        ),
        &["--gravity has no effect on --arch dpi"],
    );
    // No DPI-Nets model ships: --solver dpi needs one.
    fails_with(
        &micelle(&[
            "simulate",
            "--solver",
            "dpi",
            "--init",
            fixture("sim_0001_00_first3.msgpack.zst").to_str().unwrap(),
            "--frames",
            "1",
            "--out",
            dir.path().join("none").to_str().unwrap(),
        ]),
        &["--solver dpi: no model ships with it; give --model"],
    );
    fails_with(
        &train(
            "micelle",
            &data,
            &out,
            &[
                "--iterations",
                "1",
                "--init",
                dir.path().join("kpconv.safetensors").to_str().unwrap(),
            ],
        ),
        &["a kpconv network; the Micelle net starts from CConv's layers only"],
    );
}
