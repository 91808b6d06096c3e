//! Triangle meshes: Wavefront .obj reading and the geometry the samplers need.
//!
//! Only what the scene files use is read: `v` (vertex positions) and `f` (faces,
//! `i`, `i/t`, `i//n`, `i/t/n`, negative indices counted from the end); polygons are
//! fan-triangulated. Everything else (normals, texture coordinates, groups,
//! materials) is skipped — normals are recomputed from the winding.

use std::path::{Path, PathBuf};

/// A mesh could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// The file could not be opened or read.
    #[error("{path}: cannot read mesh: {source}")]
    Io {
        /// The mesh file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The mesh file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The file holds no triangle.
    #[error("{path}: mesh has no faces")]
    Empty {
        /// The mesh file.
        path: PathBuf,
    },
}

/// A triangle mesh with f64 vertices (sampling and inside tests are done in f64 so
/// that f32 rounding never decides which lattice point is inside).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions in metres.
    pub vertices: Vec<[f64; 3]>,
    /// Triangles as vertex indices, counter-clockwise seen from the outside for the
    /// DeepLagrangianFluids meshes.
    pub triangles: Vec<[u32; 3]>,
}

/// The meshes of `shared/reference/geometry`, compiled into the binary so that scenes
/// and the 6K-box generator work from any directory.
const BUILTIN: &[(&str, &str)] = &[
    ("Box.obj", include_str!("../../../assets/geometry/Box.obj")),
    (
        "Box_001.obj",
        include_str!("../../../assets/geometry/Box_001.obj"),
    ),
    (
        "Box_002.obj",
        include_str!("../../../assets/geometry/Box_002.obj"),
    ),
    (
        "Box_003.obj",
        include_str!("../../../assets/geometry/Box_003.obj"),
    ),
    (
        "Box_004.obj",
        include_str!("../../../assets/geometry/Box_004.obj"),
    ),
    (
        "Box_005.obj",
        include_str!("../../../assets/geometry/Box_005.obj"),
    ),
    (
        "Box_006.obj",
        include_str!("../../../assets/geometry/Box_006.obj"),
    ),
    (
        "Box_007.obj",
        include_str!("../../../assets/geometry/Box_007.obj"),
    ),
    (
        "Box_008.obj",
        include_str!("../../../assets/geometry/Box_008.obj"),
    ),
    (
        "Box_009.obj",
        include_str!("../../../assets/geometry/Box_009.obj"),
    ),
    (
        "Fluid.obj",
        include_str!("../../../assets/geometry/Fluid.obj"),
    ),
    (
        "Fluid_001.obj",
        include_str!("../../../assets/geometry/Fluid_001.obj"),
    ),
    (
        "Fluid_002.obj",
        include_str!("../../../assets/geometry/Fluid_002.obj"),
    ),
    (
        "Fluid_003.obj",
        include_str!("../../../assets/geometry/Fluid_003.obj"),
    ),
    (
        "Fluid_004.obj",
        include_str!("../../../assets/geometry/Fluid_004.obj"),
    ),
    (
        "canyon_emitter.obj",
        include_str!("../../../assets/geometry/canyon_emitter.obj"),
    ),
];

/// Names of the built-in meshes.
pub fn builtin_names() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(n, _)| *n)
}

/// A built-in mesh by file name (`"Box.obj"`, `"Fluid_002.obj"`, ...).
pub fn builtin(name: &str) -> Option<TriMesh> {
    let (_, text) = BUILTIN.iter().find(|(n, _)| *n == name)?;
    // The built-in files are tested to parse; a failure here is a build defect.
    Some(TriMesh::parse_obj(text, Path::new(name)).expect("built-in mesh parses"))
}

impl TriMesh {
    /// Reads a Wavefront .obj file.
    pub fn read_obj(path: &Path) -> Result<TriMesh, MeshError> {
        let text = std::fs::read_to_string(path).map_err(|source| MeshError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse_obj(&text, path)
    }

    /// Parses .obj text; `path` only names the source in errors.
    pub fn parse_obj(text: &str, path: &Path) -> Result<TriMesh, MeshError> {
        let err = |line: usize, message: String| MeshError::Parse {
            path: path.to_owned(),
            line,
            message,
        };
        let mut mesh = TriMesh::default();
        // Faces are resolved after all vertices are known, so files that list faces
        // before some vertices still index correctly.
        let mut faces: Vec<(usize, Vec<i64>)> = Vec::new();
        for (ln, raw) in text.lines().enumerate() {
            let line_no = ln + 1;
            let line = raw.split('#').next().unwrap_or("").trim();
            let mut words = line.split_whitespace();
            match words.next() {
                Some("v") => {
                    let mut v = [0.0f64; 3];
                    for (a, slot) in v.iter_mut().enumerate() {
                        let w = words.next().ok_or_else(|| {
                            err(line_no, format!("vertex has {a} coordinates, expected 3"))
                        })?;
                        *slot = w
                            .parse::<f64>()
                            .map_err(|_| err(line_no, format!("bad vertex coordinate {w:?}")))?;
                        if !slot.is_finite() {
                            return Err(err(
                                line_no,
                                format!("non-finite vertex coordinate {w:?}"),
                            ));
                        }
                    }
                    mesh.vertices.push(v);
                }
                Some("f") => {
                    let mut idx = Vec::with_capacity(4);
                    for w in words {
                        let first = w.split('/').next().unwrap_or("");
                        let i = first
                            .parse::<i64>()
                            .map_err(|_| err(line_no, format!("bad face index {w:?}")))?;
                        idx.push(i);
                    }
                    if idx.len() < 3 {
                        return Err(err(
                            line_no,
                            format!("face has {} vertices, expected at least 3", idx.len()),
                        ));
                    }
                    faces.push((line_no, idx));
                }
                _ => {}
            }
        }
        let nv = mesh.vertices.len() as i64;
        for (line_no, idx) in faces {
            let resolved = idx
                .iter()
                .map(|&i| {
                    let r = if i > 0 { i - 1 } else { nv + i };
                    if i == 0 || r < 0 || r >= nv {
                        Err(err(
                            line_no,
                            format!("face index {i} out of range (mesh has {nv} vertices)"),
                        ))
                    } else {
                        Ok(r as u32)
                    }
                })
                .collect::<Result<Vec<u32>, _>>()?;
            for k in 1..resolved.len() - 1 {
                mesh.triangles
                    .push([resolved[0], resolved[k], resolved[k + 1]]);
            }
        }
        if mesh.triangles.is_empty() {
            return Err(MeshError::Empty {
                path: path.to_owned(),
            });
        }
        Ok(mesh)
    }

    /// The three corners of triangle `t`.
    pub fn corners(&self, t: usize) -> [[f64; 3]; 3] {
        self.triangles[t].map(|i| self.vertices[i as usize])
    }

    /// Unnormalised normal (b - a) × (c - a) of triangle `t`: twice its area, pointing
    /// outward for counter-clockwise winding.
    pub fn area_normal(&self, t: usize) -> [f64; 3] {
        let [a, b, c] = self.corners(t);
        cross(sub(b, a), sub(c, a))
    }

    /// Area of triangle `t` (m²).
    pub fn triangle_area(&self, t: usize) -> f64 {
        0.5 * norm(self.area_normal(t))
    }

    /// Total surface area (m²). Box.obj: 40.
    pub fn surface_area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| self.triangle_area(t))
            .sum()
    }

    /// Axis-aligned bounds (min, max) of the vertices.
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for v in &self.vertices {
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
        (lo, hi)
    }

    /// The mesh with every vertex mapped by `f`.
    pub fn map_vertices(&self, f: impl Fn([f64; 3]) -> [f64; 3]) -> TriMesh {
        TriMesh {
            vertices: self.vertices.iter().map(|&v| f(v)).collect(),
            triangles: self.triangles.clone(),
        }
    }

    /// Unique undirected edges, for drawing wireframes.
    pub fn edges(&self) -> Vec<[u32; 2]> {
        let mut e: Vec<[u32; 2]> = self
            .triangles
            .iter()
            .flat_map(|t| [[t[0], t[1]], [t[1], t[2]], [t[2], t[0]]])
            .map(|[a, b]| if a < b { [a, b] } else { [b, a] })
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }
}

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub(crate) fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_mesh_parses() {
        for name in builtin_names() {
            let m = builtin(name).unwrap();
            assert!(m.triangles.len() >= 12, "{name}");
        }
    }

    #[test]
    fn box_obj_is_the_documented_container() {
        let m = builtin("Box.obj").unwrap();
        assert_eq!(m.triangles.len(), 12);
        approx::assert_relative_eq!(m.surface_area(), 40.0, epsilon = 1e-9);
        assert_eq!(m.bounds(), ([-1.0, 0.0, -1.0], [1.0, 4.0, 1.0]));
        // Outward winding: each face normal points away from the centre.
        for t in 0..12 {
            let c = m.corners(t);
            let centroid = [0, 1, 2].map(|a| (c[0][a] + c[1][a] + c[2][a]) / 3.0);
            assert!(dot(m.area_normal(t), sub(centroid, [0.0, 2.0, 0.0])) > 0.0);
        }
        assert_eq!(m.edges().len(), 18);
    }

    #[test]
    fn faces_quads_and_negative_indices() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\nf 1/1/1 2/2/2 3/3/3\n";
        let m = TriMesh::parse_obj(text, Path::new("quad.obj")).unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
    }

    #[test]
    fn bad_inputs_are_one_line_errors_naming_the_file_and_line() {
        let cases = [
            (
                "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
                "bad.obj:4: face index 4 out of range (mesh has 3 vertices)",
            ),
            (
                "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n",
                "bad.obj:4: face index 0 out of range (mesh has 3 vertices)",
            ),
            ("v 0 0\n", "bad.obj:1: vertex has 2 coordinates, expected 3"),
            ("v 0 0 x\n", "bad.obj:1: bad vertex coordinate \"x\""),
            (
                "v 0 0 0\nf 1 1\n",
                "bad.obj:2: face has 2 vertices, expected at least 3",
            ),
            ("", "bad.obj: mesh has no faces"),
        ];
        for (text, expected) in cases {
            let e = TriMesh::parse_obj(text, Path::new("bad.obj"))
                .unwrap_err()
                .to_string();
            assert_eq!(e, expected);
            assert!(!e.contains('\n'));
        }
        let e = TriMesh::read_obj(Path::new("/nonexistent/mesh.obj"))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("/nonexistent/mesh.obj: cannot read mesh"),
            "{e}"
        );
    }
}
