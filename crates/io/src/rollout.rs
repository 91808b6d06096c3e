//! A rollout as the commands see it: a sequence of particle frames plus, where
//! known, the container's wall particles. Loads from a record file, a folder of
//! record files (one scene, files in name order), a `.ply` frame, or a folder of
//! `.ply` frames.

use crate::IoError;
use crate::record::{self, Frame, Walls};
use micelle_core::GroundTruth;
use micelle_core::frames::bounding_box;
use std::path::{Path, PathBuf};

/// Frames of one rollout.
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    /// Where it was read from, for messages.
    pub source: PathBuf,
    /// Wall particles of the first record file, if any.
    pub boundary: Option<Walls>,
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
    pub fn load(path: &Path) -> Result<Rollout, IoError> {
        let mut r = Rollout {
            source: path.to_owned(),
            ..Rollout::default()
        };
        let is_ply = |p: &Path| p.extension().and_then(|e| e.to_str()) == Some("ply");
        if !path.exists() {
            // `DIR/sim_0001` names the scene whose files are DIR/sim_0001_NN.msgpack.zst.
            let dir = path
                .parent()
                .filter(|d| !d.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let stem = path.file_name().and_then(|s| s.to_str()).unwrap_or("");
            let files: Vec<PathBuf> = record::record_files(dir)
                .unwrap_or_default()
                .into_iter()
                .filter(|f| {
                    f.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with(&format!("{stem}_")))
                })
                .collect();
            if files.is_empty() {
                return Err(IoError::Rollout(format!(
                    "{}: no such file, folder or scene ({stem}_NN.msgpack.zst)",
                    path.display()
                )));
            }
            for f in files {
                r.push_record_frames(record::read_record(&f)?);
            }
            return Ok(r);
        }
        if path.is_dir() {
            let records = record::record_files(path)?;
            let scenes = scene_names(&records);
            if scenes.len() > 1 {
                return Err(IoError::Rollout(format!(
                    "{}: folder holds several scenes ({}); name one as {}/{}",
                    path.display(),
                    scenes.join(", "),
                    path.display(),
                    scenes[0]
                )));
            }
            if !records.is_empty() {
                for f in records {
                    r.push_record_frames(record::read_record(&f)?);
                }
                return Ok(r);
            }
            let mut plys: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| IoError::file(path, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_ply(p))
                .collect();
            plys.sort();
            if plys.is_empty() {
                return Err(IoError::Rollout(format!(
                    "{}: no record (.msgpack.zst) or .ply files in this folder",
                    path.display()
                )));
            }
            for (k, p) in plys.iter().enumerate() {
                r.push_ply(p, k as i64)?;
            }
            return Ok(r);
        }
        if is_ply(path) {
            r.push_ply(path, 0)?;
        } else {
            r.push_record_frames(record::read_record(path)?);
        }
        Ok(r)
    }

    /// The frames at the indices `keep`, in that order, with this rollout's
    /// source and walls.
    pub fn select(&self, keep: &[usize]) -> Rollout {
        Rollout {
            source: self.source.clone(),
            boundary: self.boundary.clone(),
            frame_ids: keep.iter().map(|&k| self.frame_ids[k]).collect(),
            pos: keep.iter().map(|&k| self.pos[k].clone()).collect(),
            vel: keep.iter().map(|&k| self.vel[k].clone()).collect(),
        }
    }

    fn push_ply(&mut self, path: &Path, id: i64) -> Result<(), IoError> {
        let (pos, vel) = crate::export::ply::read(path)?;
        self.frame_ids.push(id);
        self.pos.push(pos);
        self.vel.push(vel);
        Ok(())
    }

    /// Bounds of the container: of the wall particles if known, else of all
    /// finite particle positions of every frame.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let found = match &self.boundary {
            Some(b) if !b.pos.is_empty() => bounding_box(&b.pos),
            _ => bounding_box(self.pos.iter().flatten()),
        };
        found.unwrap_or(([-1.0; 3], [1.0; 3]))
    }
}

/// The scene a rollout input names (as [`Rollout::load`] reads it): the scene of
/// a record file or of a folder of one scene's records, the `DIR/<scene>` of a
/// scene's files, else the file or folder name without its extensions.
pub fn scene_name(path: &Path) -> String {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let records = if path.is_dir() {
        record::record_files(path).unwrap_or_default()
    } else if name.ends_with(".msgpack.zst") || name.ends_with(".msgpack") {
        vec![path.to_owned()]
    } else {
        Vec::new()
    };
    match scene_names(&records).as_slice() {
        [one] => one.clone(),
        _ => match name.split('.').next() {
            Some(stem) if !stem.is_empty() => stem.to_owned(),
            _ => "scene".to_owned(),
        },
    }
}

/// Scene names of record files `<scene>_NN.msgpack(.zst)`, sorted and unique.
pub fn scene_names(files: &[PathBuf]) -> Vec<String> {
    let mut names: Vec<String> = files
        .iter()
        .filter_map(|f| f.file_name().and_then(|n| n.to_str()))
        .map(|n| {
            let base = n.trim_end_matches(".zst").trim_end_matches(".msgpack");
            match base.rsplit_once('_') {
                Some((scene, idx)) if idx.chars().all(|c| c.is_ascii_digit()) => scene.to_owned(),
                _ => base.to_owned(),
            }
        })
        .collect();
    names.sort();
    names.dedup();
    names
}

pub use crate::record::INCOMPLETE_MARKER;

/// Mass of a DLF particle, `density0 · (2r)³` with density0 = 1000 kg/m³ (kg).
pub const DLF_MASS: f32 = 0.125;
/// Viscosity coefficient of the DLF water setting.
pub const DLF_VISCOSITY: f32 = 0.01;
/// Frames per record file, as in DeepLagrangianFluids' data.
pub const FRAMES_PER_FILE: usize = 50;

/// Writes a scene's frames as DLF record files while they are produced: file 0
/// holds frames 0..=`per_file`, every later file the next `per_file` frames (the
/// split of `shared/reference/dfsph`: 0–50, 51–100, ...). Each file is written
/// atomically as soon as it is complete, so an interrupted run keeps every
/// finished file.
#[derive(Debug)]
pub struct RecordWriter {
    dir: PathBuf,
    scene_id: String,
    boundary: Walls,
    per_file: usize,
    level: i32,
    pending: Vec<Frame>,
    file_index: usize,
    files: Vec<PathBuf>,
}

impl RecordWriter {
    /// A writer of `dir/<scene_id>_NN.msgpack.zst` with `boundary` in each file's
    /// first frame, `m` and `viscosity` filled with the DLF water values.
    pub fn new(
        dir: &Path,
        scene_id: &str,
        boundary: Walls,
        per_file: usize,
        level: i32,
    ) -> RecordWriter {
        RecordWriter {
            dir: dir.to_owned(),
            scene_id: scene_id.to_owned(),
            boundary,
            per_file: per_file.max(1),
            level,
            pending: Vec::new(),
            file_index: 0,
            files: Vec::new(),
        }
    }

    /// The file (0-based) that frame `frame_id` belongs to.
    pub fn file_of(&self, frame_id: i64) -> usize {
        if frame_id <= 0 {
            0
        } else {
            (frame_id as usize - 1) / self.per_file
        }
    }

    /// Adds a frame; writes the previous file when this frame starts a new one.
    pub fn push(
        &mut self,
        frame_id: i64,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
    ) -> Result<(), IoError> {
        if !self.pending.is_empty() && self.file_of(frame_id) != self.file_index {
            self.flush()?;
        }
        self.file_index = self.file_of(frame_id);
        self.pending.push(Frame {
            boundary: self.pending.is_empty().then(|| self.boundary.clone()),
            frame_id,
            scene_id: self.scene_id.clone(),
            pos: pos.to_vec(),
            vel: vel.to_vec(),
            mass: Some(vec![DLF_MASS; pos.len()]),
            viscosity: Some(vec![DLF_VISCOSITY; pos.len()]),
            extra: Vec::new(),
        });
        Ok(())
    }

    fn flush(&mut self) -> Result<(), IoError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let path = self.dir.join(format!(
            "{}_{:02}.msgpack.zst",
            self.scene_id, self.file_index
        ));
        record::write_record(&path, &self.pending, self.level)?;
        self.pending.clear();
        self.files.push(path);
        Ok(())
    }

    /// Writes the last (possibly partial) file and returns every file written.
    pub fn finish(mut self) -> Result<Vec<PathBuf>, IoError> {
        self.flush()?;
        Ok(self.files)
    }
}

impl Rollout {
    /// Writes the rollout as DLF records (see [`RecordWriter`]).
    pub fn write_records(
        &self,
        dir: &Path,
        scene_id: &str,
        frames_per_file: usize,
        level: i32,
    ) -> Result<Vec<PathBuf>, IoError> {
        let boundary = self.boundary.as_ref().ok_or_else(|| {
            IoError::Rollout(format!(
                "{}: records need the container's wall particles, and this rollout has none",
                self.source.display()
            ))
        })?;
        let mut w = RecordWriter::new(dir, scene_id, boundary.clone(), frames_per_file, level);
        for i in 0..self.len() {
            w.push(self.frame_ids[i], &self.pos[i], &self.vel[i])?;
        }
        w.finish()
    }

    /// Writes one file per frame in `format`, named by frame index, and their
    /// ParaView series `frame.<ext>.series` (times `frame / frame_rate` s).
    pub fn write_frames(
        &self,
        dir: &Path,
        format: crate::ExportFormat,
        frame_rate: f64,
    ) -> Result<Vec<PathBuf>, IoError> {
        let mut files = Vec::with_capacity(self.len() + 1);
        let mut listed = Vec::with_capacity(self.len());
        for i in 0..self.len() {
            let frame = self.frame_ids[i].max(0) as usize;
            let path = format.frame_path(dir, frame);
            format
                .write(&path, &self.pos[i], &self.vel[i])
                .map_err(|e| IoError::file(&path, e))?;
            listed.push((path.clone(), frame as f64 / frame_rate));
            files.push(path);
        }
        let series = crate::export::series::series_path(dir, "frame", format.extension());
        crate::export::series::write(&series, &listed)?;
        files.push(series);
        Ok(files)
    }
}

impl Rollout {
    /// The rollout as ground truth named `scene_id`: it must hold the walls and
    /// the same particles in every frame.
    pub fn ground_truth(self, scene_id: &str) -> Result<GroundTruth, IoError> {
        let bad = |why: &str| IoError::Rollout(format!("{}: {why}", self.source.display()));
        let Some(walls) = self.boundary.clone() else {
            return Err(bad("no box particles in the records"));
        };
        if self.pos.iter().any(|p| p.len() != self.pos[0].len()) {
            return Err(bad("the particle count changes between frames"));
        }
        Ok(GroundTruth {
            scene_id: scene_id.to_owned(),
            pos: self.pos,
            vel: self.vel,
            walls,
        })
    }
}

/// How [`load_ground_truth`] groups a folder's record files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Grouping {
    /// One sequence per scene (all its files): evaluation.
    Scene,
    /// One sequence per record file (windows never cross files): training, as
    /// DeepLagrangianFluids samples.
    File,
}

/// The ground-truth sequences of the record files in `dir`, in name order.
pub fn load_ground_truth(dir: &Path, grouping: Grouping) -> Result<Vec<GroundTruth>, IoError> {
    let files = record::record_files(dir)?;
    if files.is_empty() {
        return Err(IoError::Rollout(format!(
            "{}: no record files",
            dir.display()
        )));
    }
    match grouping {
        Grouping::Scene => scene_names(&files)
            .iter()
            .map(|name| load_scene(dir, name))
            .collect(),
        Grouping::File => files
            .iter()
            .map(|f| {
                let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("record");
                Rollout::load(f)?.ground_truth(name)
            })
            .collect(),
    }
}

/// The ground truth of scene `name` in `dir` (its files `name_NN.msgpack.zst`),
/// one scene at a time where a data set is too large to hold at once.
pub fn load_scene(dir: &Path, name: &str) -> Result<GroundTruth, IoError> {
    Rollout::load(&dir.join(name))?.ground_truth(name)
}

/// The `split` subfolder of a data folder (`train`, `valid`) if it has one, else
/// the folder itself.
pub fn split_dir(data: &Path, split: &str) -> PathBuf {
    let dir = data.join(split);
    if dir.is_dir() { dir } else { data.to_owned() }
}

#[cfg(test)]
mod tests {
    use super::scene_name;

    #[test]
    fn a_rollout_input_names_its_scene() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("sim_0003_00.msgpack.zst"), b"").unwrap();
        std::fs::write(d.join("sim_0003_01.msgpack.zst"), b"").unwrap();
        assert_eq!(scene_name(&d.join("sim_0003_01.msgpack.zst")), "sim_0003");
        assert_eq!(scene_name(d), "sim_0003");
        assert_eq!(scene_name(&d.join("sim_0003")), "sim_0003");
        assert_eq!(scene_name(&d.join("frame_000004.ply")), "frame_000004");
        // A folder of two scenes names neither: the folder's name.
        let two = d.join("two.scenes");
        std::fs::create_dir(&two).unwrap();
        std::fs::write(two.join("a_00.msgpack.zst"), b"").unwrap();
        std::fs::write(two.join("b_00.msgpack.zst"), b"").unwrap();
        assert_eq!(scene_name(&two), "two");
    }
}
