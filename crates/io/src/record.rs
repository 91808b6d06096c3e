//! DeepLagrangianFluids record files (docs/cconv_spec.md §4.2): one zstd frame holding one
//! msgpack array of frame maps, NumPy arrays encoded the msgpack-numpy (0.4.x) way.
//!
//! Each frame map has, in this order: `box`, `box_normals` (first frame of a file
//! only), `frame_id` (NumPy int64 scalar), `scene_id` (str), `pos`, `vel` (float32
//! N×3), `m`, `viscosity` (float32 N). An array is the map
//! `{b"nd": true, b"type": "<f4", b"kind": b"", b"shape": [..], b"data": <bin>}`,
//! a scalar `{b"nd": false, b"type": "<i8", b"data": <bin>}`, keys as bin.
//!
//! [`encode_frames`] produces exactly the bytes msgpack-python + msgpack-numpy
//! produce for the same data (smallest integer and length encodings, the key order
//! above), so a file read and written again has an identical msgpack payload. The
//! reader accepts str or bin for every key and string value.

use rmpv::Value;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The file that marks a folder whose run has not finished; no reader accepts
/// such a folder.
pub const INCOMPLETE_MARKER: &str = "INCOMPLETE";
/// A record file could not be read or written. Every message names the file, and
/// the frame where one is at fault.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// Opening, reading or writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The record file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The zstd stream is not valid (truncated, corrupt, or not zstd).
    #[error("{path}: not a valid zstd stream ({message})")]
    Zstd {
        /// The record file.
        path: PathBuf,
        /// What zstd reported.
        message: String,
    },
    /// The msgpack document is malformed or has the wrong layout.
    #[error("{path}: {message}")]
    Format {
        /// The record file.
        path: PathBuf,
        /// What is wrong, naming the frame and key.
        message: String,
    },
}

/// A record payload that does not decode: what is wrong, naming the frame and
/// the key (the file is added by [`read_record`], as [`RecordError::Format`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);

/// A NumPy array as stored in a record: dtype descriptor, shape and raw bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// The NumPy dtype string, e.g. `"<f4"`.
    pub dtype: String,
    /// The shape.
    pub shape: Vec<usize>,
    /// Raw C-order bytes.
    pub data: Vec<u8>,
}

/// The static particles of a file's first frame (`box` and `box_normals`).
pub use micelle_core::Walls;

/// One frame of a record.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Frame {
    /// `box`/`box_normals`: present in a file's first frame.
    pub boundary: Option<Walls>,
    /// Frame index within the scene (0-based, continues across files).
    pub frame_id: i64,
    /// Scene name, e.g. `"sim_0001"`.
    pub scene_id: String,
    /// Positions (m).
    pub pos: Vec<[f32; 3]>,
    /// Velocities (m/s).
    pub vel: Vec<[f32; 3]>,
    /// `m`: particle masses (kg), if stored.
    pub mass: Option<Vec<f32>>,
    /// `viscosity`: per-particle viscosity coefficient, if stored.
    pub viscosity: Option<Vec<f32>>,
    /// Any other arrays, written after the known keys in this order.
    pub extra: Vec<(String, NdArray)>,
}

/// zstd level of DeepLagrangianFluids' records.
pub const DLF_ZSTD_LEVEL: i32 = 22;

fn format_err(path: &Path, message: String) -> RecordError {
    RecordError::Format {
        path: path.to_owned(),
        message,
    }
}

/// Reads a `.msgpack.zst` record (or a plain `.msgpack` document, recognised by the
/// missing zstd magic).
pub fn read_record(path: &Path) -> Result<Vec<Frame>, RecordError> {
    let bytes = std::fs::read(path).map_err(|source| RecordError::Io {
        path: path.to_owned(),
        source,
    })?;
    let payload = decompress(path, &bytes)?;
    decode_frames(&payload).map_err(|e| format_err(path, e.0))
}

/// The largest msgpack payload a record may inflate to: 4 GiB unless
/// [`set_max_record_bytes`] (the CLI's `--max-record-bytes`) or the
/// `MICELLE_MAX_RECORD_BYTES` environment variable says otherwise. A
/// DeepLagrangianFluids record of 50 frames × 6,000 particles is about 8 MB; the
/// limit stops a corrupt or hostile file ("zstd bomb") before it exhausts memory.
pub fn max_record_bytes() -> u64 {
    match MAX_RECORD_BYTES.load(std::sync::atomic::Ordering::Relaxed) {
        0 => std::env::var("MICELLE_MAX_RECORD_BYTES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(4 << 30),
        set => set,
    }
}

/// The limit [`set_max_record_bytes`] set (0: none set).
static MAX_RECORD_BYTES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Sets the process's record payload limit (bytes, at least 1).
pub fn set_max_record_bytes(limit: u64) {
    MAX_RECORD_BYTES.store(limit.max(1), std::sync::atomic::Ordering::Relaxed);
}

/// The msgpack payload of a record file's bytes.
pub fn decompress(path: &Path, bytes: &[u8]) -> Result<Vec<u8>, RecordError> {
    decompress_within(path, bytes, max_record_bytes())
}

/// [`decompress`] with the payload limited to `limit` bytes.
fn decompress_within(path: &Path, bytes: &[u8], limit: u64) -> Result<Vec<u8>, RecordError> {
    const ZSTD_MAGIC: [u8; 4] = [0x28, 0xb5, 0x2f, 0xfd];
    if bytes.is_empty() {
        return Err(format_err(path, "empty file".into()));
    }
    if !bytes.starts_with(&ZSTD_MAGIC) {
        return Ok(bytes.to_vec());
    }
    let zerr = |message: String| RecordError::Zstd {
        path: path.to_owned(),
        message,
    };
    let too_big = |n: u64| {
        zerr(format!(
            "inflates to {n} bytes or more, over the limit of {limit} (--max-record-bytes)"
        ))
    };
    if let Ok(Some(size)) = zstd::zstd_safe::get_frame_content_size(bytes)
        && size > limit
    {
        return Err(too_big(size));
    }
    let mut out = Vec::new();
    let decoder = zstd::stream::read::Decoder::new(bytes).map_err(|e| zerr(e.to_string()))?;
    std::io::copy(&mut std::io::Read::take(decoder, limit + 1), &mut out)
        .map_err(|e| zerr(e.to_string()))?;
    if out.len() as u64 > limit {
        return Err(too_big(out.len() as u64));
    }
    // A stream cut at a block boundary can decode "successfully" to a prefix; the
    // frame header's content size (written by DLF and by us) catches that.
    if let Ok(Some(size)) = zstd::zstd_safe::get_frame_content_size(bytes)
        && size != out.len() as u64
    {
        return Err(zerr(format!(
            "truncated: header says {size} bytes, decoded {}",
            out.len()
        )));
    }
    Ok(out)
}

/// Writes frames as a zstd-compressed record, atomically: the data goes to a
/// temporary file beside `path` that is renamed over it only when complete, so an
/// interrupted write never leaves a half file under the final name.
///
/// The zstd frame carries its content size (as DLF's) and, unlike DLF's, a content
/// checksum, so corruption of our own files is detected on reading; both are
/// standard zstd that Python's `zstandard` reads.
pub fn write_record(path: &Path, frames: &[Frame], level: i32) -> Result<(), RecordError> {
    let payload = encode_frames(frames);
    let io = |source| RecordError::Io {
        path: path.to_owned(),
        source,
    };
    let mut compressor = zstd::bulk::Compressor::new(level).map_err(io)?;
    compressor.include_checksum(true).map_err(io)?;
    compressor.include_contentsize(true).map_err(io)?;
    let compressed = compressor.compress(&payload).map_err(io)?;
    write_atomic(path, &compressed)
}

/// Writes frames as [`write_record`] does, or, when the file name ends in
/// `.msgpack`, as the plain msgpack document (the bytes msgpack-python writes)
/// that [`read_record`] also reads.
pub fn write_record_file(path: &Path, frames: &[Frame], level: i32) -> Result<(), RecordError> {
    if path.extension().is_some_and(|e| e == "msgpack") {
        write_atomic(path, &encode_frames(frames))
    } else {
        write_record(path, frames, level)
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RecordError> {
    let io = |source| RecordError::Io {
        path: path.to_owned(),
        source,
    };
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("record");
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

// ---------------------------------------------------------------------------------
// Encoding

fn put_key(buf: &mut Vec<u8>, key: &str) {
    rmp::encode::write_str(buf, key).expect("writing to a Vec cannot fail");
}

fn put_bin_key(buf: &mut Vec<u8>, key: &[u8]) {
    rmp::encode::write_bin(buf, key).expect("writing to a Vec cannot fail");
}

fn put_ndarray(buf: &mut Vec<u8>, dtype: &str, shape: &[usize], data: &[u8]) {
    rmp::encode::write_map_len(buf, 5).expect("vec");
    put_bin_key(buf, b"nd");
    rmp::encode::write_bool(buf, true).expect("vec");
    put_bin_key(buf, b"type");
    rmp::encode::write_str(buf, dtype).expect("vec");
    put_bin_key(buf, b"kind");
    rmp::encode::write_bin(buf, b"").expect("vec");
    put_bin_key(buf, b"shape");
    rmp::encode::write_array_len(buf, shape.len() as u32).expect("vec");
    for &s in shape {
        rmp::encode::write_uint(buf, s as u64).expect("vec");
    }
    put_bin_key(buf, b"data");
    rmp::encode::write_bin(buf, data).expect("vec");
}

fn f32_bytes(values: impl Iterator<Item = f32>) -> Vec<u8> {
    values.flat_map(|v| v.to_le_bytes()).collect()
}

fn put_vec3(buf: &mut Vec<u8>, key: &str, v: &[[f32; 3]]) {
    put_key(buf, key);
    put_ndarray(
        buf,
        "<f4",
        &[v.len(), 3],
        &f32_bytes(v.iter().flatten().copied()),
    );
}

fn put_scalars(buf: &mut Vec<u8>, key: &str, v: &[f32]) {
    put_key(buf, key);
    put_ndarray(buf, "<f4", &[v.len()], &f32_bytes(v.iter().copied()));
}

/// The msgpack document for `frames`, byte-identical to msgpack-numpy's.
pub fn encode_frames(frames: &[Frame]) -> Vec<u8> {
    let mut buf = Vec::new();
    rmp::encode::write_array_len(&mut buf, frames.len() as u32).expect("vec");
    for f in frames {
        let n_keys = 4
            + 2 * f.boundary.is_some() as u32
            + f.mass.is_some() as u32
            + f.viscosity.is_some() as u32
            + f.extra.len() as u32;
        rmp::encode::write_map_len(&mut buf, n_keys).expect("vec");
        if let Some(b) = &f.boundary {
            put_vec3(&mut buf, "box", &b.pos);
            put_vec3(&mut buf, "box_normals", &b.normals);
        }
        put_key(&mut buf, "frame_id");
        rmp::encode::write_map_len(&mut buf, 3).expect("vec");
        put_bin_key(&mut buf, b"nd");
        rmp::encode::write_bool(&mut buf, false).expect("vec");
        put_bin_key(&mut buf, b"type");
        rmp::encode::write_str(&mut buf, "<i8").expect("vec");
        put_bin_key(&mut buf, b"data");
        rmp::encode::write_bin(&mut buf, &f.frame_id.to_le_bytes()).expect("vec");
        put_key(&mut buf, "scene_id");
        rmp::encode::write_str(&mut buf, &f.scene_id).expect("vec");
        put_vec3(&mut buf, "pos", &f.pos);
        put_vec3(&mut buf, "vel", &f.vel);
        if let Some(m) = &f.mass {
            put_scalars(&mut buf, "m", m);
        }
        if let Some(v) = &f.viscosity {
            put_scalars(&mut buf, "viscosity", v);
        }
        for (k, a) in &f.extra {
            put_key(&mut buf, k);
            put_ndarray(&mut buf, &a.dtype, &a.shape, &a.data);
        }
    }
    buf
}

// ---------------------------------------------------------------------------------
// Decoding

fn as_text(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn as_bytes(v: &Value) -> Option<&[u8]> {
    match v {
        Value::String(s) => Some(s.as_bytes()),
        Value::Binary(b) => Some(b),
        _ => None,
    }
}

fn lookup<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| as_text(k) == Some(key))
        .map(|(_, v)| v)
}

/// Decodes a msgpack-numpy array map.
fn decode_ndarray(v: &Value) -> Result<NdArray, String> {
    let Value::Map(m) = v else {
        return Err("is not a msgpack-numpy array".into());
    };
    let nd = lookup(m, "nd")
        .and_then(Value::as_bool)
        .ok_or("has no 'nd' flag")?;
    let dtype = lookup(m, "type")
        .and_then(as_text)
        .ok_or("has no dtype")?
        .to_owned();
    let data = lookup(m, "data")
        .and_then(as_bytes)
        .ok_or("has no data")?
        .to_vec();
    let shape = if nd {
        let Some(Value::Array(s)) = lookup(m, "shape") else {
            return Err("has no shape".into());
        };
        s.iter()
            .map(|d| {
                d.as_u64()
                    .map(|d| d as usize)
                    .ok_or("has a non-integer shape")
            })
            .collect::<Result<Vec<_>, _>>()?
    } else {
        Vec::new()
    };
    let item = dtype_size(&dtype).ok_or_else(|| format!("has unsupported dtype {dtype:?}"))?;
    let expected = shape
        .iter()
        .try_fold(item, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| format!("has shape {shape:?}, too large to address"))?;
    if data.len() != expected {
        return Err(format!(
            "has {} data bytes, shape {shape:?} of {dtype} needs {expected}",
            data.len()
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

fn dtype_size(dtype: &str) -> Option<usize> {
    match dtype {
        "<f4" | "<i4" | "<u4" => Some(4),
        "<f8" | "<i8" | "<u8" => Some(8),
        "|u1" | "|i1" | "|b1" => Some(1),
        "<f2" | "<i2" | "<u2" => Some(2),
        _ => None,
    }
}

impl NdArray {
    /// The values as f32 (from `<f4` or `<f8`).
    pub fn to_f32(&self) -> Result<Vec<f32>, DecodeError> {
        match self.dtype.as_str() {
            "<f4" => Ok(self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()),
            "<f8" => Ok(self
                .data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
                .collect()),
            d => Err(DecodeError(format!("has dtype {d}, expected float32"))),
        }
    }
}

fn decode_vec3(map: &[(Value, Value)], key: &str) -> Result<Option<Vec<[f32; 3]>>, String> {
    let Some(v) = lookup(map, key) else {
        return Ok(None);
    };
    let a = decode_ndarray(v).map_err(|e| format!("'{key}' {e}"))?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(format!("'{key}' has shape {:?}, expected [N, 3]", a.shape));
    }
    let flat = a.to_f32().map_err(|e| format!("'{key}' {e}"))?;
    Ok(Some(
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    ))
}

fn decode_scalars(map: &[(Value, Value)], key: &str, n: usize) -> Result<Option<Vec<f32>>, String> {
    let Some(v) = lookup(map, key) else {
        return Ok(None);
    };
    let a = decode_ndarray(v).map_err(|e| format!("'{key}' {e}"))?;
    if a.shape != [n] {
        return Err(format!("'{key}' has shape {:?}, expected [{n}]", a.shape));
    }
    Ok(Some(a.to_f32().map_err(|e| format!("'{key}' {e}"))?))
}

fn decode_frame_id(v: &Value) -> Result<i64, String> {
    if let Some(i) = v.as_i64() {
        return Ok(i);
    }
    let a = decode_ndarray(v).map_err(|e| format!("'frame_id' {e}"))?;
    match (a.dtype.as_str(), a.data.len()) {
        ("<i8", 8) => Ok(i64::from_le_bytes(a.data[..8].try_into().expect("8 bytes"))),
        ("<i4", 4) => Ok(i32::from_le_bytes(a.data[..4].try_into().expect("4 bytes")) as i64),
        (d, _) => Err(format!(
            "'frame_id' has dtype {d}, expected an integer scalar"
        )),
    }
}

/// The keys of a frame that the format names, in the order they are written;
/// any other key is an extra array ([`Frame::extra`]).
pub const KNOWN_KEYS: [&str; 8] = [
    "box",
    "box_normals",
    "frame_id",
    "scene_id",
    "pos",
    "vel",
    "m",
    "viscosity",
];

/// Decodes a record's msgpack document. Errors name the frame and the key.
pub fn decode_frames(payload: &[u8]) -> Result<Vec<Frame>, DecodeError> {
    decode_document(payload).map_err(DecodeError)
}

fn decode_document(payload: &[u8]) -> Result<Vec<Frame>, String> {
    let mut cursor = payload;
    let doc =
        rmpv::decode::read_value(&mut cursor).map_err(|e| format!("malformed msgpack ({e})"))?;
    if !cursor.is_empty() {
        return Err(format!(
            "{} trailing bytes after the msgpack document",
            cursor.len()
        ));
    }
    let Value::Array(items) = doc else {
        return Err("document is not an array of frames".into());
    };
    if items.is_empty() {
        return Err("record holds no frames".into());
    }
    items
        .iter()
        .enumerate()
        .map(|(k, item)| decode_frame(item).map_err(|e| format!("frame {k}: {e}")))
        .collect()
}

fn decode_frame(item: &Value) -> Result<Frame, String> {
    let Value::Map(map) = item else {
        return Err("is not a map".into());
    };
    let pos = decode_vec3(map, "pos")?.ok_or("missing key 'pos'")?;
    let vel = decode_vec3(map, "vel")?.ok_or("missing key 'vel'")?;
    if vel.len() != pos.len() {
        return Err(format!(
            "'vel' has {} rows, 'pos' has {}",
            vel.len(),
            pos.len()
        ));
    }
    let boundary = match (decode_vec3(map, "box")?, decode_vec3(map, "box_normals")?) {
        (Some(pos), Some(normals)) if pos.len() == normals.len() => Some(Walls { pos, normals }),
        (Some(b), Some(n)) => {
            return Err(format!(
                "'box' has {} rows, 'box_normals' has {}",
                b.len(),
                n.len()
            ));
        }
        (None, None) => None,
        _ => return Err("'box' and 'box_normals' must come together".into()),
    };
    let frame_id = decode_frame_id(lookup(map, "frame_id").ok_or("missing key 'frame_id'")?)?;
    // A NaN or infinite particle is bad input, reported here rather than
    // averaged into an error or a plot downstream.
    for (key, rows) in [("pos", &pos), ("vel", &vel)] {
        if let Some(i) = rows.iter().position(|r| !r.iter().all(|c| c.is_finite())) {
            return Err(format!(
                "(frame_id {frame_id}) '{key}' of particle {i} is not finite: {:?}",
                rows[i]
            ));
        }
    }
    let scene_id = match lookup(map, "scene_id") {
        Some(v) => as_text(v).ok_or("'scene_id' is not a string")?.to_owned(),
        None => return Err("missing key 'scene_id'".into()),
    };
    let mass = decode_scalars(map, "m", pos.len())?;
    let viscosity = decode_scalars(map, "viscosity", pos.len())?;
    let mut extra = Vec::new();
    for (k, v) in map {
        let key = as_text(k).ok_or("has a non-string key")?;
        if !KNOWN_KEYS.contains(&key) {
            extra.push((
                key.to_owned(),
                decode_ndarray(v).map_err(|e| format!("'{key}' {e}"))?,
            ));
        }
    }
    Ok(Frame {
        boundary,
        frame_id,
        scene_id,
        pos,
        vel,
        mass,
        viscosity,
        extra,
    })
}

/// Record files of a folder (`*.msgpack.zst` and `*.msgpack`), sorted by name so
/// that a scene's files come in time order.
pub fn record_files(dir: &Path) -> Result<Vec<PathBuf>, RecordError> {
    let io = |source| RecordError::Io {
        path: dir.to_owned(),
        source,
    };
    if dir.join(INCOMPLETE_MARKER).exists() {
        return Err(format_err(
            dir,
            format!(
                "the output of a run that did not finish ({} marker); run it again",
                INCOMPLETE_MARKER
            ),
        ));
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            !n.starts_with('.') && (n.ends_with(".msgpack.zst") || n.ends_with(".msgpack"))
        })
        .collect();
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_record_inflating_past_the_limit_is_refused_before_it_fills_memory() {
        // 64 MiB of zeros compress to a few KB; a 1 MiB limit stops them.
        let payload = vec![0u8; 64 << 20];
        let bomb = zstd::bulk::compress(&payload, 3).unwrap();
        assert!(bomb.len() < 100_000);
        let e = decompress_within(Path::new("bomb.msgpack.zst"), &bomb, 1 << 20)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("bomb.msgpack.zst") && e.contains("over the limit"),
            "{e}"
        );
    }

    use super::*;

    fn sample_frames() -> Vec<Frame> {
        let pos: Vec<[f32; 3]> = (0..130)
            .map(|i| [i as f32 * 0.01, -0.5, 1e-3 * i as f32])
            .collect();
        vec![
            Frame {
                boundary: Some(Walls {
                    pos: vec![[1.0, 2.0, 3.0]; 70_000],
                    normals: vec![[0.0, 1.0, 0.0]; 70_000],
                }),
                frame_id: 0,
                scene_id: "sim_0042".into(),
                vel: vec![[0.1, 0.2, 0.3]; pos.len()],
                mass: Some(vec![0.125; pos.len()]),
                viscosity: Some(vec![0.01; pos.len()]),
                pos: pos.clone(),
                extra: vec![],
            },
            Frame {
                boundary: None,
                frame_id: 300,
                scene_id: "sim_0042".into(),
                vel: vec![[0.0; 3]; pos.len()],
                pos,
                mass: None,
                viscosity: None,
                extra: vec![(
                    "density".into(),
                    NdArray {
                        dtype: "<f4".into(),
                        shape: vec![130],
                        data: vec![0; 520],
                    },
                )],
            },
        ]
    }

    #[test]
    fn encode_decode_round_trip() {
        let frames = sample_frames();
        let bytes = encode_frames(&frames);
        assert_eq!(decode_frames(&bytes).unwrap(), frames);
        // Re-encoding a decoded document reproduces it byte for byte.
        assert_eq!(encode_frames(&decode_frames(&bytes).unwrap()), bytes);
    }

    #[test]
    fn layout_matches_msgpack_numpy() {
        let f = Frame {
            frame_id: 7,
            scene_id: "s".into(),
            pos: vec![[1.0, 2.0, 3.0]],
            vel: vec![[0.0; 3]],
            ..Frame::default()
        };
        let b = encode_frames(&[f]);
        // fixarray(1), fixmap(4), "frame_id" fixstr, {b"nd": False, b"type": "<i8", b"data": bin8(8)}
        let mut expected = vec![0x91, 0x84, 0xa8];
        expected.extend(b"frame_id");
        expected.extend([
            0x83, 0xc4, 2, b'n', b'd', 0xc2, 0xc4, 4, b't', b'y', b'p', b'e', 0xa3, b'<', b'i',
            b'8',
        ]);
        expected.extend([
            0xc4, 4, b'd', b'a', b't', b'a', 0xc4, 8, 7, 0, 0, 0, 0, 0, 0, 0,
        ]);
        assert_eq!(&b[..expected.len()], &expected[..]);
    }

    #[test]
    fn layout_errors_name_frame_and_key() {
        let mut frames = sample_frames();
        frames[1].extra.push((
            "bad".into(),
            NdArray {
                dtype: "<f4".into(),
                shape: vec![3],
                data: vec![0; 4],
            },
        ));
        let e = decode_frames(&encode_frames(&frames)).unwrap_err().0;
        assert_eq!(
            e,
            "frame 1: 'bad' has 4 data bytes, shape [3] of <f4 needs 12"
        );
        // A shape whose byte count overflows is refused, not wrapped to 0 rows.
        frames[1].extra[0].1.shape = vec![1 << 62, 3];
        frames[1].extra[0].1.data.clear();
        let e = decode_frames(&encode_frames(&frames)).unwrap_err().0;
        assert!(e.contains("too large to address"), "{e}");
        assert_eq!(
            decode_frames(&[0x90]).unwrap_err().0,
            "record holds no frames"
        );
        assert!(
            decode_frames(&[0x91, 0x80])
                .unwrap_err()
                .0
                .contains("frame 0: missing key 'pos'")
        );
        let mut nan = frames.clone();
        nan[1].extra.clear();
        nan[1].pos[1][2] = f32::NAN;
        assert_eq!(
            decode_frames(&encode_frames(&nan)).unwrap_err().0,
            "frame 1: (frame_id 300) 'pos' of particle 1 is not finite: [0.01, -0.5, NaN]"
        );
        assert!(
            decode_frames(&[0x92, 0x80])
                .unwrap_err()
                .0
                .starts_with("malformed msgpack")
        );
    }
}
