//! Test helpers: fixture paths and a reader for NumPy `.npz` archives (stored,
//! uncompressed zip entries of `.npy` arrays, as `np.savez` writes them).

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(name)
}

pub fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models")
        .join(name)
}

/// An array from an `.npy` entry, as f64 (f32/f64/i64/i32 sources).
#[derive(Clone, Debug)]
pub struct Npy {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Npy {
    pub fn f32(&self) -> Vec<f32> {
        self.data.iter().map(|&v| v as f32).collect()
    }
    pub fn vec3(&self) -> Vec<[f32; 3]> {
        self.data
            .chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect()
    }
}

fn u16le(b: &[u8], o: usize) -> usize {
    u16::from_le_bytes([b[o], b[o + 1]]) as usize
}
fn u32le(b: &[u8], o: usize) -> usize {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]) as usize
}

fn parse_npy(b: &[u8]) -> Npy {
    assert_eq!(&b[..6], b"\x93NUMPY", "not an .npy entry");
    let (hlen, start) = if b[6] == 1 {
        (u16le(b, 8), 10)
    } else {
        (u32le(b, 8), 12)
    };
    let header = std::str::from_utf8(&b[start..start + hlen]).unwrap();
    let descr = header
        .split("'descr':")
        .nth(1)
        .unwrap()
        .split('\'')
        .nth(1)
        .unwrap()
        .to_owned();
    assert!(
        header.contains("'fortran_order': False"),
        "fortran order unsupported"
    );
    let shape_txt = header
        .split("'shape':")
        .nth(1)
        .unwrap()
        .split('(')
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap();
    let shape: Vec<usize> = shape_txt
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let body = &b[start + hlen..];
    let data: Vec<f64> = match descr.as_str() {
        "<f4" => body
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
            .collect(),
        "<f8" => body
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        "<i8" => body
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        "<i4" => body
            .chunks_exact(4)
            .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
            .collect(),
        d => panic!("unsupported dtype {d}"),
    };
    let n: usize = shape.iter().product();
    Npy {
        shape,
        data: data[..n].to_vec(),
    }
}

/// Reads every array of an `.npz` file, keyed by name without `.npy`.
pub fn read_npz(path: &Path) -> BTreeMap<String, Npy> {
    let b = std::fs::read(path).unwrap();
    // End of central directory record: signature 0x06054b50.
    let eocd = (0..b.len() - 21)
        .rev()
        .find(|&i| b[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])
        .expect("zip end record");
    let entries = u16le(&b, eocd + 10);
    let mut off = u32le(&b, eocd + 16);
    let mut out = BTreeMap::new();
    for _ in 0..entries {
        assert_eq!(
            b[off..off + 4],
            [0x50, 0x4b, 0x01, 0x02],
            "central directory entry"
        );
        assert_eq!(u16le(&b, off + 10), 0, "only stored entries");
        let mut size = u32le(&b, off + 20);
        let (nlen, elen, clen) = (
            u16le(&b, off + 28),
            u16le(&b, off + 30),
            u16le(&b, off + 32),
        );
        let mut local = u32le(&b, off + 42);
        let name = std::str::from_utf8(&b[off + 46..off + 46 + nlen])
            .unwrap()
            .to_owned();
        // ZIP64 extra field (id 1) holds the sizes/offset that did not fit.
        let mut e = off + 46 + nlen;
        let end = e + elen;
        while e + 4 <= end {
            let (id, len) = (u16le(&b, e), u16le(&b, e + 2));
            if id == 1 {
                let mut p = e + 4;
                if u32le(&b, off + 24) == 0xffff_ffff {
                    p += 8;
                }
                if size == 0xffff_ffff {
                    size = u64::from_le_bytes(b[p..p + 8].try_into().unwrap()) as usize;
                    p += 8;
                }
                if local == 0xffff_ffff {
                    local = u64::from_le_bytes(b[p..p + 8].try_into().unwrap()) as usize;
                }
            }
            e += 4 + len;
        }
        let data_start = local + 30 + u16le(&b, local + 26) + u16le(&b, local + 28);
        out.insert(
            name.trim_end_matches(".npy").to_owned(),
            parse_npy(&b[data_start..data_start + size]),
        );
        off += 46 + nlen + elen + clen;
    }
    out
}
