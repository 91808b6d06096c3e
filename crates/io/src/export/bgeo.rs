//! Houdini's classic binary geometry, as partio reads and writes it ("Bgeo" magic,
//! version 5, big-endian), gzip-compressed like SPlisHSPlasH's exports: points only,
//! with the point attribute `v` (vector, 3 floats). Houdini, partio and splashsurf
//! read it.

use flate2::Compression;
use flate2::write::GzEncoder;
use std::io::Write;

/// The bytes of a gzip-compressed classic BGEO file with positions and velocities.
pub fn encode(pos: &[[f32; 3]], vel: &[[f32; 3]]) -> std::io::Result<Vec<u8>> {
    let n = pos.len() as i32;
    let mut raw = Vec::with_capacity(pos.len() * 28 + 128);
    raw.extend_from_slice(b"Bgeo");
    raw.push(b'V');
    // version, points, prims, point groups, prim groups, point attributes (besides
    // P), vertex attributes, prim attributes, detail attributes
    for v in [5i32, n, 0, 0, 0, 1, 0, 0, 0] {
        raw.extend_from_slice(&v.to_be_bytes());
    }
    // Attribute `v`: name length, name, component count, type 5 (vector), defaults.
    raw.extend_from_slice(&1u16.to_be_bytes());
    raw.push(b'v');
    raw.extend_from_slice(&3u16.to_be_bytes());
    raw.extend_from_slice(&5i32.to_be_bytes());
    for _ in 0..3 {
        raw.extend_from_slice(&0f32.to_be_bytes());
    }
    // Per point: P as homogeneous (x, y, z, w = 1), then v.
    for (p, v) in pos.iter().zip(vel) {
        for c in p.iter().chain(&[1.0]).chain(v) {
            raw.extend_from_slice(&c.to_be_bytes());
        }
    }
    // The empty detail section ends with partio's "beginExtra"/"endExtra" bytes.
    raw.extend_from_slice(&[0x00, 0xff]);
    let mut gz = GzEncoder::new(Vec::with_capacity(raw.len() / 2), Compression::fast());
    gz.write_all(&raw)?;
    gz.finish()
}
