//! A rollout as the commands see it: a sequence of particle frames plus, where
//! known, the container's wall particles. Loads from a record file, a folder of
//! record files (one scene, files in name order), a `.ply` frame, or a folder of
//! `.ply` frames.

use crate::record::{self, Boundary, Frame};
use std::path::{Path, PathBuf};

/// Frames of one rollout.
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    /// Where it was read from, for messages.
    pub source: PathBuf,
    /// Wall particles of the first record file, if any.
    pub boundary: Option<Boundary>,
    /// Frame index of each frame.
    pub frame_ids: Vec<i64>,
    /// Positions per frame (m).
    pub pos: Vec<Vec<[f32; 3]>>,
    /// Velocities per frame (m/s).
    pub vel: Vec<Vec<[f32; 3]>>,
}

impl Rollout {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Appends the frames of a record file.
    pub fn push_record_frames(&mut self, frames: Vec<Frame>) {
        for f in frames {
            if self.boundary.is_none() {
                self.boundary = f.boundary;
            }
            self.frame_ids.push(f.frame_id);
            self.pos.push(f.pos);
            self.vel.push(f.vel);
        }
    }

    /// Loads a rollout from `path` (see the module docs). Errors are one line and
    /// name the file at fault.
    pub fn load(path: &Path) -> Result<Rollout, String> {
        let mut r = Rollout {
            source: path.to_owned(),
            ..Rollout::default()
        };
        let is_ply = |p: &Path| p.extension().and_then(|e| e.to_str()) == Some("ply");
        if path.is_dir() {
            let records = record::record_files(path).map_err(|e| e.to_string())?;
            if !records.is_empty() {
                for f in records {
                    r.push_record_frames(record::read_record(&f).map_err(|e| e.to_string())?);
                }
                return Ok(r);
            }
            let mut plys: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| format!("{}: {e}", path.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_ply(p))
                .collect();
            plys.sort();
            if plys.is_empty() {
                return Err(format!(
                    "{}: no record (.msgpack.zst) or .ply files in this folder",
                    path.display()
                ));
            }
            for (k, p) in plys.iter().enumerate() {
                r.push_ply(p, k as i64)?;
            }
            return Ok(r);
        }
        if is_ply(path) {
            r.push_ply(path, 0)?;
        } else {
            r.push_record_frames(record::read_record(path).map_err(|e| e.to_string())?);
        }
        Ok(r)
    }

    fn push_ply(&mut self, path: &Path, id: i64) -> Result<(), String> {
        let (pos, vel) = crate::export::ply::read(path)?;
        self.frame_ids.push(id);
        self.pos.push(pos);
        self.vel.push(vel);
        Ok(())
    }

    /// Bounds of the container: of the wall particles if known, else of all
    /// finite particle positions of every frame.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut grow = |p: &[f32; 3]| {
            if p.iter().all(|c| c.is_finite()) {
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
        };
        match &self.boundary {
            Some(b) if !b.pos.is_empty() => b.pos.iter().for_each(&mut grow),
            _ => self.pos.iter().flatten().for_each(&mut grow),
        }
        if !lo[0].is_finite() {
            return ([-1.0; 3], [1.0; 3]);
        }
        (lo, hi)
    }
}

/// Mass of a DLF particle, `density0 · (2r)³` with density0 = 1000 kg/m³ (kg).
pub const DLF_MASS: f32 = 0.125;
/// Viscosity coefficient of the DLF water setting.
pub const DLF_VISCOSITY: f32 = 0.01;
/// Frames per record file, as in DeepLagrangianFluids' data.
pub const FRAMES_PER_FILE: usize = 50;

impl Rollout {
    /// Writes the rollout as DLF records `dir/<scene_id>_NN.msgpack.zst`, at most
    /// `frames_per_file` frames per file, the wall particles in each file's first
    /// frame, `m` and `viscosity` filled with the DLF water values.
    pub fn write_records(
        &self,
        dir: &Path,
        scene_id: &str,
        frames_per_file: usize,
        level: i32,
    ) -> Result<Vec<PathBuf>, String> {
        let boundary = self.boundary.as_ref().ok_or_else(|| {
            format!(
                "{}: records need the container's wall particles, and this rollout has none",
                self.source.display()
            )
        })?;
        let mut files = Vec::new();
        let per_file = frames_per_file.max(1);
        for (k, start) in (0..self.len()).step_by(per_file).enumerate() {
            let end = (start + per_file).min(self.len());
            let frames: Vec<Frame> = (start..end)
                .map(|i| Frame {
                    boundary: (i == start).then(|| boundary.clone()),
                    frame_id: self.frame_ids[i],
                    scene_id: scene_id.to_owned(),
                    pos: self.pos[i].clone(),
                    vel: self.vel[i].clone(),
                    mass: Some(vec![DLF_MASS; self.pos[i].len()]),
                    viscosity: Some(vec![DLF_VISCOSITY; self.pos[i].len()]),
                    extra: Vec::new(),
                })
                .collect();
            let path = dir.join(format!("{scene_id}_{k:02}.msgpack.zst"));
            record::write_record(&path, &frames, level).map_err(|e| e.to_string())?;
            files.push(path);
        }
        Ok(files)
    }

    /// Writes one file per frame in `format`, named by frame index.
    pub fn write_frames(
        &self,
        dir: &Path,
        format: crate::ExportFormat,
    ) -> Result<Vec<PathBuf>, String> {
        let mut files = Vec::with_capacity(self.len());
        for i in 0..self.len() {
            let path = format.frame_path(dir, self.frame_ids[i].max(0) as usize);
            format
                .write(&path, &self.pos[i], &self.vel[i])
                .map_err(|e| format!("{}: {e}", path.display()))?;
            files.push(path);
        }
        Ok(files)
    }
}
