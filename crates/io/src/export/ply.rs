//! PLY (Turk 1994) point clouds: binary little-endian, one `vertex` element with
//! float properties `x y z vx vy vz`. Also a reader for the vertex positions and
//! velocities of any ascii or binary PLY, so rollouts exported as frames can be
//! rendered again.

use std::path::Path;

/// The bytes of a binary PLY file with positions and velocities.
pub fn encode(pos: &[[f32; 3]], vel: &[[f32; 3]]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment micelle particles (m, m/s)\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float vx\nproperty float vy\nproperty float vz\nend_header\n",
        pos.len()
    );
    let mut out = Vec::with_capacity(header.len() + pos.len() * 24);
    out.extend_from_slice(header.as_bytes());
    for (p, v) in pos.iter().zip(vel) {
        for c in p.iter().chain(v) {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

#[derive(Clone, Copy)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().expect("sized");
                (if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

/// Positions (m) and velocities (m/s) of the particles of one frame.
pub type Particles = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// A PLY element: name, count, and its properties (`None` type for lists).
type Element = (String, usize, Vec<(String, Option<Scalar>)>);

/// Reads vertex positions and, where present (`vx vy vz`), velocities from a PLY
/// file. Velocities are zero when absent. Errors are one line naming the file.
pub fn read(path: &Path) -> Result<Particles, crate::IoError> {
    let bytes = std::fs::read(path).map_err(|e| crate::IoError::file(path, e))?;
    parse(&bytes).map_err(|e| e.in_file(path))
}

/// Parses PLY bytes; see [`read`].
pub fn parse(bytes: &[u8]) -> Result<Particles, crate::IoError> {
    parse_message(bytes).map_err(crate::IoError::Format)
}

/// [`parse`] with the cause as a message.
fn parse_message(bytes: &[u8]) -> Result<Particles, String> {
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .ok_or("not a PLY file (no end_header)")?;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| "PLY header is not text")?;
    let body = &bytes[end + 11..];
    let mut lines = header.lines();
    if lines.next() != Some("ply") {
        return Err("not a PLY file (no 'ply' magic)".into());
    }
    let mut format = "";
    // Elements before `vertex` must be skipped; only fixed-size ones can be.
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["format", f, _] => format = f,
            ["element", name, n] => elements.push((
                name.to_string(),
                n.parse().map_err(|_| format!("bad element count {n:?}"))?,
                vec![],
            )),
            ["property", "list", ..] => {
                let e = elements.last_mut().ok_or("property before element")?;
                e.2.push(("list".into(), None));
            }
            ["property", t, name] => {
                let e = elements.last_mut().ok_or("property before element")?;
                e.2.push((
                    name.to_string(),
                    Some(Scalar::parse(t).ok_or(format!("unknown PLY type {t:?}"))?),
                ));
            }
            _ => {}
        }
    }
    let (vi, (_, n, props)) = elements
        .iter()
        .enumerate()
        .find(|(_, e)| e.0 == "vertex")
        .ok_or("PLY file has no vertex element")?;
    let col = |name: &str| props.iter().position(|p| p.0 == name);
    let (ix, iy, iz) = match (col("x"), col("y"), col("z")) {
        (Some(x), Some(y), Some(z)) => (x, y, z),
        _ => return Err("PLY vertices lack x, y, z".into()),
    };
    let vcols = match (col("vx"), col("vy"), col("vz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    // The header's count is not trusted for the allocation: a row takes a byte.
    let mut rows: Vec<Vec<f64>> = Vec::with_capacity((*n).min(body.len()));
    match format {
        "ascii" => {
            let text = std::str::from_utf8(body).map_err(|_| "ascii PLY body is not text")?;
            let mut lines = text.lines();
            for (k, (_, count, _)) in elements.iter().enumerate().take(vi + 1) {
                for _ in 0..*count {
                    let line = lines.next().ok_or("PLY body ends early")?;
                    if k == vi {
                        let vals: Result<Vec<f64>, _> =
                            line.split_whitespace().map(str::parse::<f64>).collect();
                        let vals = vals.map_err(|_| format!("bad PLY vertex line {line:?}"))?;
                        if vals.len() < props.len() {
                            return Err(format!(
                                "PLY vertex line has {} values, expected {}",
                                vals.len(),
                                props.len()
                            ));
                        }
                        rows.push(vals);
                    }
                }
            }
        }
        "binary_little_endian" | "binary_big_endian" => {
            let big = format == "binary_big_endian";
            let mut off = 0usize;
            for (k, (_, count, eprops)) in elements.iter().enumerate().take(vi + 1) {
                let types: Vec<Scalar> = eprops
                    .iter()
                    .map(|p| {
                        p.1.ok_or("list properties before the vertices are not supported")
                    })
                    .collect::<Result<_, _>>()?;
                let stride: usize = types.iter().map(|t| t.size()).sum();
                let need = stride
                    .checked_mul(*count)
                    .and_then(|b| b.checked_add(off))
                    .ok_or_else(|| format!("PLY element count {count} is too large"))?;
                if body.len() < need {
                    return Err(format!(
                        "PLY body is truncated ({} bytes, need {need})",
                        body.len()
                    ));
                }
                if k == vi {
                    for r in 0..*count {
                        let mut o = off + r * stride;
                        let mut row = Vec::with_capacity(types.len());
                        for t in &types {
                            row.push(t.read(&body[o..], big));
                            o += t.size();
                        }
                        rows.push(row);
                    }
                }
                off = need;
            }
        }
        f => return Err(format!("unknown PLY format {f:?}")),
    }
    let pos: Vec<[f32; 3]> = rows
        .iter()
        .map(|r| [r[ix] as f32, r[iy] as f32, r[iz] as f32])
        .collect();
    let vel: Vec<[f32; 3]> = match vcols {
        Some([a, b, c]) => rows
            .iter()
            .map(|r| [r[a] as f32, r[b] as f32, r[c] as f32])
            .collect(),
        None => vec![[0.0; 3]; rows.len()],
    };
    for (what, rows) in [("position", &pos), ("velocity", &vel)] {
        if let Some(i) = rows.iter().position(|r| !r.iter().all(|c| c.is_finite())) {
            return Err(format!("vertex {i}: {what} {:?} is not finite", rows[i]));
        }
    }
    Ok((pos, vel))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_vertices_and_impossible_counts_are_errors() {
        let nan = encode(&[[0.0, f32::NAN, 0.0]], &[[0.0; 3]]);
        let e = parse(&nan).unwrap_err().to_string();
        assert!(
            e.contains("vertex 0: position") && e.contains("not finite"),
            "{e}"
        );
        let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 18446744073709551615\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        let e = parse(huge).unwrap_err().to_string();
        assert!(e.contains("too large") || e.contains("truncated"), "{e}");
    }

    #[test]
    fn binary_round_trip() {
        let pos = vec![[1.0, -2.0, 3.5], [0.25, 0.0, -1e-3]];
        let vel = vec![[0.5, 0.25, -4.0], [0.0, 9.0, 1.0]];
        let (p, v) = parse(&encode(&pos, &vel)).unwrap();
        assert_eq!((p, v), (pos, vel));
    }

    #[test]
    fn ascii_with_other_elements_and_no_velocity() {
        let text = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n1 2 3 255\n4 5 6 0\n";
        let (p, v) = parse(text).unwrap();
        assert_eq!(p, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(v, vec![[0.0; 3]; 2]);
    }

    #[test]
    fn truncated_binary_is_an_error() {
        let bytes = encode(&[[0.0; 3]; 10], &[[0.0; 3]; 10]);
        let e = parse(&bytes[..bytes.len() - 5]).unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}
