//! Triangle surface meshes of a fluid (one per frame), their checks, and their
//! files: Wavefront OBJ (Blender, Houdini, every tool) and binary PLY (Blender,
//! ParaView), with optional per-vertex normals. Files are written atomically.

use std::collections::HashMap;
use std::path::Path;

/// A triangle mesh in metres, triangles counter-clockwise seen from outside.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SurfaceMesh {
    /// Vertex positions.
    pub vertices: Vec<[f32; 3]>,
    /// Triangles as indices into `vertices`.
    pub triangles: Vec<[u32; 3]>,
    /// Unit normal per vertex, pointing out of the fluid; empty when not computed.
    pub normals: Vec<[f32; 3]>,
}

/// How the edges of a mesh are shared by its triangles.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EdgeReport {
    /// Distinct edges.
    pub edges: usize,
    /// Edges of one triangle only (a hole's rim).
    pub boundary: usize,
    /// Edges of more than two triangles.
    pub non_manifold: usize,
}

impl EdgeReport {
    /// Every edge shared by exactly two triangles: the mesh encloses a volume.
    pub fn closed(&self) -> bool {
        self.boundary == 0 && self.non_manifold == 0
    }
}

impl SurfaceMesh {
    /// Counts, for every undirected edge, the triangles that have it.
    pub fn edge_report(&self) -> EdgeReport {
        let mut count: HashMap<(u32, u32), u32> = HashMap::with_capacity(self.triangles.len() * 2);
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *count.entry((a.min(b), a.max(b))).or_default() += 1;
            }
        }
        EdgeReport {
            edges: count.len(),
            boundary: count.values().filter(|&&c| c == 1).count(),
            non_manifold: count.values().filter(|&&c| c > 2).count(),
        }
    }

    /// Unit vertex normals as the area-weighted sum of the adjacent triangles'
    /// normals (zero for a vertex of no triangle).
    pub fn area_weighted_normals(&self) -> Vec<[f32; 3]> {
        let mut n = vec![[0f32; 3]; self.vertices.len()];
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| self.vertices[i as usize]);
            let (u, v) = (
                [0, 1, 2].map(|k| b[k] - a[k]),
                [0, 1, 2].map(|k| c[k] - a[k]),
            );
            // |u × v| is twice the area: the sum weights by area.
            let f = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            for &i in t {
                for k in 0..3 {
                    n[i as usize][k] += f[k];
                }
            }
        }
        for v in &mut n {
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            if l > 0.0 {
                *v = v.map(|x| x / l);
            }
        }
        n
    }

    /// Enclosed volume (m³) by the divergence theorem, Σ (a · (b × c)) / 6 over the
    /// triangles: exact for a closed mesh, positive when the triangles face out.
    pub fn volume(&self) -> f64 {
        let v = |i: u32| self.vertices[i as usize].map(f64::from);
        self.triangles
            .iter()
            .map(|t| {
                let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
                let bc = [
                    b[1] * c[2] - b[2] * c[1],
                    b[2] * c[0] - b[0] * c[2],
                    b[0] * c[1] - b[1] * c[0],
                ];
                a[0] * bc[0] + a[1] * bc[1] + a[2] * bc[2]
            })
            .sum::<f64>()
            / 6.0
    }
}

/// A mesh file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    /// Wavefront OBJ (text): `v`, `vn`, `f a//a b//b c//c`.
    Obj,
    /// Binary little-endian PLY: vertex `x y z [nx ny nz]`, face `vertex_indices`.
    Ply,
}

impl MeshFormat {
    /// File extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            MeshFormat::Obj => "obj",
            MeshFormat::Ply => "ply",
        }
    }

    /// Parses `obj` or `ply`.
    pub fn parse(name: &str) -> Option<MeshFormat> {
        match name.trim().to_ascii_lowercase().as_str() {
            "obj" => Some(MeshFormat::Obj),
            "ply" => Some(MeshFormat::Ply),
            _ => None,
        }
    }

    /// The bytes of `mesh` in this format.
    pub fn encode(self, mesh: &SurfaceMesh) -> Vec<u8> {
        match self {
            MeshFormat::Obj => encode_obj(mesh),
            MeshFormat::Ply => encode_ply(mesh),
        }
    }

    /// Writes `mesh` to `path` atomically (temporary file + rename).
    pub fn write(self, path: &Path, mesh: &SurfaceMesh) -> Result<(), crate::IoError> {
        crate::record::write_atomic(path, &self.encode(mesh)).map_err(crate::IoError::from)
    }
}

fn encode_obj(mesh: &SurfaceMesh) -> Vec<u8> {
    use std::fmt::Write;
    let mut s = String::with_capacity(mesh.vertices.len() * 60 + mesh.triangles.len() * 30);
    s.push_str("# micelle fluid surface (m)\n");
    for v in &mesh.vertices {
        let _ = writeln!(s, "v {} {} {}", v[0], v[1], v[2]);
    }
    for n in &mesh.normals {
        let _ = writeln!(s, "vn {} {} {}", n[0], n[1], n[2]);
    }
    let with_normals = !mesh.normals.is_empty();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i + 1);
        let _ = if with_normals {
            writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}")
        } else {
            writeln!(s, "f {a} {b} {c}")
        };
    }
    s.into_bytes()
}

fn encode_ply(mesh: &SurfaceMesh) -> Vec<u8> {
    let with_normals = !mesh.normals.is_empty();
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment micelle fluid surface (m)\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n",
        mesh.vertices.len()
    );
    if with_normals {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    header.push_str(&format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.triangles.len()
    ));
    let per_vertex = if with_normals { 24 } else { 12 };
    let mut out = Vec::with_capacity(
        header.len() + mesh.vertices.len() * per_vertex + mesh.triangles.len() * 13,
    );
    out.extend_from_slice(header.as_bytes());
    for (i, v) in mesh.vertices.iter().enumerate() {
        for c in v {
            out.extend_from_slice(&c.to_le_bytes());
        }
        if with_normals {
            for c in mesh.normals[i] {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    for t in &mesh.triangles {
        out.push(3);
        for &i in t {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit cube's surface, 12 triangles facing out.
    pub(crate) fn cube() -> SurfaceMesh {
        let vertices = (0..8)
            .map(|k| [0, 1, 2].map(|a| (k >> a & 1) as f32))
            .collect();
        // Faces as quads of corner indices (bit a = axis a), counter-clockwise from outside.
        let quads = [
            [0, 2, 3, 1], // z = 0
            [4, 5, 7, 6], // z = 1
            [0, 1, 5, 4], // y = 0
            [2, 6, 7, 3], // y = 1
            [0, 4, 6, 2], // x = 0
            [1, 3, 7, 5], // x = 1
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        SurfaceMesh {
            vertices,
            triangles,
            normals: Vec::new(),
        }
    }

    #[test]
    fn the_cube_is_closed_and_holds_its_volume() {
        let m = cube();
        let r = m.edge_report();
        assert_eq!(
            r,
            EdgeReport {
                edges: 18,
                boundary: 0,
                non_manifold: 0
            }
        );
        assert!(r.closed());
        approx::assert_relative_eq!(m.volume(), 1.0, max_relative = 1e-12);
        let mut open = m.clone();
        open.triangles.pop();
        let r = open.edge_report();
        assert_eq!(r.boundary, 3);
        assert!(!r.closed());
    }

    #[test]
    fn obj_and_ply_hold_every_vertex_and_face() {
        let mut m = cube();
        m.normals = m
            .vertices
            .iter()
            .map(|v| {
                let c = v.map(|x| x - 0.5);
                let l = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
                c.map(|x| x / l)
            })
            .collect();
        let obj = String::from_utf8(MeshFormat::Obj.encode(&m)).unwrap();
        assert_eq!(obj.lines().filter(|l| l.starts_with("v ")).count(), 8);
        assert_eq!(obj.lines().filter(|l| l.starts_with("vn ")).count(), 8);
        assert!(obj.contains("\nf 1//1 3//3 4//4\n"));
        let ply = MeshFormat::Ply.encode(&m);
        let end = ply.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let header = std::str::from_utf8(&ply[..end]).unwrap();
        assert!(header.contains("element vertex 8\n") && header.contains("element face 12\n"));
        assert!(header.contains("property float nz\n"));
        assert_eq!(ply.len() - end, 8 * 24 + 12 * 13);
        m.normals.clear();
        let obj = String::from_utf8(MeshFormat::Obj.encode(&m)).unwrap();
        assert!(obj.contains("\nf 1 3 4\n") && !obj.contains("vn "));
    }
}
