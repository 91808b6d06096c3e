//! Record files against fixtures written by Python (msgpack + msgpack-numpy +
//! zstandard): reading, byte-identical re-encoding, and bad inputs.

use micelle_io::record::{
    self, Frame, decode_frames, decompress, encode_frames, read_record, write_record,
};
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name)
}

/// Re-encoding what was read reproduces the file's msgpack payload byte for byte.
fn assert_reencodes_identically(path: &Path) -> Vec<Frame> {
    let bytes = std::fs::read(path).unwrap();
    let payload = decompress(path, &bytes).unwrap();
    let frames = decode_frames(&payload).unwrap();
    assert!(
        encode_frames(&frames) == payload,
        "{}: re-encoded payload differs",
        path.display()
    );
    frames
}

#[test]
fn golden_format_fixture_reads_and_reencodes() {
    for name in [
        "fixture_sim_0000_00.msgpack.zst",
        "fixture_sim_0000_00.msgpack",
    ] {
        let frames = assert_reencodes_identically(&fixture(name));
        assert_eq!(frames.len(), 3);
        let b = frames[0].boundary.as_ref().expect("box in frame 0");
        assert_eq!((b.pos.len(), b.normals.len()), (200, 200));
        assert!(frames[1].boundary.is_none() && frames[2].boundary.is_none());
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.frame_id, k as i64);
            assert_eq!(f.pos.len(), 40);
            assert_eq!(f.vel.len(), 40);
        }
    }
    // The .zst and the plain file hold the same document.
    assert_eq!(
        read_record(&fixture("fixture_sim_0000_00.msgpack.zst")).unwrap(),
        read_record(&fixture("fixture_sim_0000_00.msgpack")).unwrap()
    );
}

#[test]
fn a_plain_record_is_written_back_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let plain = fixture("fixture_sim_0000_00.msgpack");
    let frames = read_record(&plain).unwrap();
    let out = dir.path().join("again.msgpack");
    record::write_record_file(&out, &frames, 3).unwrap();
    assert!(std::fs::read(&out).unwrap() == std::fs::read(&plain).unwrap());
    // Any other name is compressed, and reads back as the same frames.
    let zst = dir.path().join("again.msgpack.zst");
    record::write_record_file(&zst, &frames, 3).unwrap();
    assert!(
        std::fs::read(&zst)
            .unwrap()
            .starts_with(&[0x28, 0xb5, 0x2f, 0xfd])
    );
    assert_eq!(read_record(&zst).unwrap(), frames);
}

#[test]
fn reference_dfsph_excerpt_matches_python() {
    // The first three frames of shared/reference/dfsph/sim_0001_00, re-packed by
    // Python; the sums were computed there in float64.
    let frames = assert_reencodes_identically(&fixture("sim_0001_00_first3.msgpack.zst"));
    assert_eq!(frames.len(), 3);
    let f0 = &frames[0];
    assert_eq!(f0.scene_id, "sim_0001");
    let b = f0.boundary.as_ref().unwrap();
    assert_eq!(b.pos.len(), 38706);
    let sum = |v: &[[f32; 3]]| v.iter().flatten().map(|&c| c as f64).sum::<f64>();
    approx::assert_relative_eq!(sum(&b.pos), 77448.84806675927, max_relative = 1e-12);
    approx::assert_relative_eq!(sum(&b.normals), -62.0, max_relative = 1e-12);
    approx::assert_relative_eq!(sum(&frames[2].pos), 6914.998669093779, max_relative = 1e-12);
    approx::assert_relative_eq!(
        sum(&frames[2].vel),
        -4407.570719718933,
        max_relative = 1e-12
    );
    assert_eq!(f0.mass.as_deref().unwrap()[..3], [0.125; 3]);
    assert_eq!(f0.viscosity.as_deref().unwrap()[..3], [0.01; 3]);
    assert_eq!(
        frames.iter().map(|f| f.frame_id).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
}

#[test]
fn write_then_read_gives_the_same_frames_and_bytes() {
    let src = fixture("sim_0001_00_first3.msgpack.zst");
    let frames = read_record(&src).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("copy_00.msgpack.zst");
    write_record(&out, &frames, 3).unwrap();
    assert_eq!(read_record(&out).unwrap(), frames);
    let a = decompress(&src, &std::fs::read(&src).unwrap()).unwrap();
    let b = decompress(&out, &std::fs::read(&out).unwrap()).unwrap();
    assert!(a == b, "payload of the rewritten file differs");
    // No temporary file is left beside the record.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("copy_00.msgpack.zst")]);
}

#[test]
fn every_shared_reference_record_reencodes_identically() {
    // shared/ lies beside the checkout in development and in CI; a bare clone
    // without it still tests the excerpt above.
    let dirs = [
        "../../../shared/reference/dfsph",
        "../../../shared/reference/cconv_golden",
    ];
    let mut seen = 0;
    for d in dirs {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(d);
        if !dir.is_dir() {
            eprintln!("skipping {}: not present", dir.display());
            continue;
        }
        for f in record::record_files(&dir).unwrap() {
            let frames = assert_reencodes_identically(&f);
            assert!(frames[0].boundary.is_some(), "{}", f.display());
            seen += 1;
        }
    }
    eprintln!("re-encoded {seen} shared reference files byte-identically");
}

fn write_bytes(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn one_line_error(path: &Path) -> String {
    let e = match read_record(path) {
        Ok(frames) => panic!(
            "{}: read {} frames, expected an error",
            path.display(),
            frames.len()
        ),
        Err(e) => e.to_string(),
    };
    assert!(!e.contains('\n'), "{e}");
    assert!(
        e.starts_with(&path.display().to_string()),
        "error does not name the file: {e}"
    );
    e
}

#[test]
fn bad_records_are_one_line_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(fixture("fixture_sim_0000_00.msgpack.zst")).unwrap();

    let e = one_line_error(&write_bytes(dir.path(), "empty.msgpack.zst", b""));
    assert!(e.ends_with("empty file"), "{e}");

    for cut in [8, good.len() / 2, good.len() - 1] {
        let e = one_line_error(&write_bytes(dir.path(), "cut.msgpack.zst", &good[..cut]));
        assert!(e.contains("not a valid zstd stream"), "cut at {cut}: {e}");
    }

    // Flipped bytes in a file we wrote: its checksum catches them. (DLF's own files
    // carry no checksum, so corruption inside their raw data blocks is undetectable;
    // only the structure is checked there.)
    let frames = read_record(&fixture("fixture_sim_0000_00.msgpack.zst")).unwrap();
    let ours = dir.path().join("ours.msgpack.zst");
    write_record(&ours, &frames, 3).unwrap();
    let mut corrupt = std::fs::read(&ours).unwrap();
    let mid = corrupt.len() / 2;
    for b in &mut corrupt[mid..mid + 16] {
        *b ^= 0x5a;
    }
    let e = one_line_error(&write_bytes(dir.path(), "corrupt.msgpack.zst", &corrupt));
    assert!(e.contains("not a valid zstd stream"), "{e}");

    // A record whose second frame lacks `pos`.
    let mut payload = encode_frames(&frames);
    // Rename the key: "pos" → "pox" in the second frame's map.
    let needle = b"\xa3pos";
    let second = payload
        .windows(4)
        .enumerate()
        .filter(|(_, w)| w == needle)
        .nth(1)
        .unwrap()
        .0;
    payload[second + 3] = b'x';
    let zst = zstd::bulk::compress(&payload, 1).unwrap();
    let e = one_line_error(&write_bytes(dir.path(), "nopos.msgpack.zst", &zst));
    assert!(e.ends_with("frame 1: missing key 'pos'"), "{e}");

    let e = one_line_error(&write_bytes(dir.path(), "text.msgpack", b"hello"));
    assert!(e.contains("msgpack") || e.contains("array"), "{e}");

    let e = read_record(&dir.path().join("missing.msgpack.zst"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing.msgpack.zst") && e.contains("No such file"),
        "{e}"
    );
}

#[test]
fn a_failed_write_keeps_the_previous_file() {
    let dir = tempfile::tempdir().unwrap();
    let frames = read_record(&fixture("fixture_sim_0000_00.msgpack.zst")).unwrap();
    let target = dir.path().join("scene_00.msgpack.zst");
    write_record(&target, &frames, 1).unwrap();
    let before = std::fs::read(&target).unwrap();
    // Writing into a folder that does not exist fails before touching the target.
    let bad = dir.path().join("no/such/dir/scene_00.msgpack.zst");
    assert!(write_record(&bad, &frames, 1).is_err());
    assert_eq!(std::fs::read(&target).unwrap(), before);
}
