//! Per-frame exports for other tools: particles as `.ply` (Blender, Open3D, ParaView),
//! legacy `.vtk` (ParaView, VisIt) and `.bgeo` (Houdini; partio's classic format,
//! which SPlisHSPlasH also writes), every file with positions and velocities (the
//! VTK file also the speed); fluid surfaces as OBJ or PLY triangle meshes
//! ([`surface`]); and ParaView's `.series` of a frame sequence ([`series`]).
//! Files are written atomically.

pub mod bgeo;
pub mod ply;
pub mod series;
pub mod surface;
pub mod vtk;

use std::path::{Path, PathBuf};

/// A per-frame export format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ExportFormat {
    /// Binary little-endian PLY with `x y z vx vy vz` vertex properties.
    Ply,
    /// Legacy binary VTK unstructured grid of vertex cells, with `velocity` and
    /// `speed` point data.
    Vtk,
    /// Houdini classic BGEO (partio), gzip-compressed, with a `v` attribute.
    Bgeo,
}

impl ExportFormat {
    /// File extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            ExportFormat::Ply => "ply",
            ExportFormat::Vtk => "vtk",
            ExportFormat::Bgeo => "bgeo",
        }
    }

    /// Parses `ply`, `vtk` or `bgeo`.
    pub fn parse(name: &str) -> Option<ExportFormat> {
        match name.trim().to_ascii_lowercase().as_str() {
            "ply" => Some(ExportFormat::Ply),
            "vtk" => Some(ExportFormat::Vtk),
            "bgeo" => Some(ExportFormat::Bgeo),
            _ => None,
        }
    }

    /// The path of frame `frame` in `dir`: `frame_000042.<ext>`.
    pub fn frame_path(self, dir: &Path, frame: usize) -> PathBuf {
        dir.join(format!("frame_{frame:06}.{}", self.extension()))
    }

    /// Writes one frame in this format.
    pub fn write(self, path: &Path, pos: &[[f32; 3]], vel: &[[f32; 3]]) -> std::io::Result<()> {
        assert_eq!(
            pos.len(),
            vel.len(),
            "positions and velocities differ in length"
        );
        let bytes = match self {
            ExportFormat::Ply => ply::encode(pos, vel),
            ExportFormat::Vtk => vtk::encode(pos, vel),
            ExportFormat::Bgeo => bgeo::encode(pos, vel)?,
        };
        crate::record::write_atomic(path, &bytes).map_err(|e| match e {
            crate::RecordError::Io { source, .. } => source,
            other => std::io::Error::other(other.to_string()),
        })
    }
}
