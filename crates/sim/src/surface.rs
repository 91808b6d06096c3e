//! Surface reconstruction: a triangle mesh of the fluid per frame, by
//! `splashsurf_lib` (Löschner et al.; the field's Rust library, marching cubes
//! over an SPH colour field), so that animators render a surface instead of
//! spheres. [`reconstruct`] makes one frame's mesh; [`surface_frames`] a
//! rollout's, in parallel, resumably, with a ParaView `.series` beside them.

use crate::{Progress, SimError};
use micelle_io::export::series;
pub use micelle_io::export::surface::{EdgeReport, MeshFormat, SurfaceMesh};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use splashsurf_lib::nalgebra::Vector3;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Reconstruction parameters, lengths relative to the particle radius as in
/// splashsurf's command line.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SurfaceParams {
    /// Particle radius r (m); a particle's rest volume is that of its sphere.
    pub particle_radius: f32,
    /// Smoothing length in multiples of r; the kernel's compact support is twice it.
    pub smoothing_length: f32,
    /// Edge of the marching-cubes grid in multiples of r.
    pub cube_size: f32,
    /// Iso value of the colour field (in multiples of the rest density).
    pub iso: f32,
    /// Area-weighted vertex normals in the mesh.
    pub normals: bool,
}

impl Default for SurfaceParams {
    /// r = 0.025 m (DeepLagrangianFluids), smoothing length 2 r, cubes of 0.5 r,
    /// iso 0.6: the values of splashsurf's README examples (its iso default).
    fn default() -> Self {
        SurfaceParams {
            particle_radius: micelle_core::PARTICLE_RADIUS,
            smoothing_length: 2.0,
            cube_size: 0.5,
            iso: 0.6,
            normals: false,
        }
    }
}

impl SurfaceParams {
    /// Every parameter positive and finite.
    pub fn check(&self) -> Result<(), SimError> {
        for (name, v) in [
            ("particle radius", self.particle_radius),
            ("smoothing length", self.smoothing_length),
            ("cube size", self.cube_size),
            ("iso value", self.iso),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Input(format!(
                    "surface: the {name} must be positive and finite, not {v}"
                )));
            }
        }
        Ok(())
    }
}

/// The surface mesh of the fluid particles at `pos`; `multithreaded` lets
/// splashsurf use the thread pool inside the frame (off when frames run in
/// parallel). An empty frame or a non-finite position is an error, not an empty
/// mesh.
pub fn reconstruct(
    pos: &[[f32; 3]],
    p: &SurfaceParams,
    multithreaded: bool,
) -> Result<SurfaceMesh, SimError> {
    p.check()?;
    if pos.is_empty() {
        return Err(SimError::Input(
            "surface: the frame has no particle".to_owned(),
        ));
    }
    if let Some(i) = pos.iter().position(|x| !x.iter().all(|c| c.is_finite())) {
        return Err(SimError::Input(format!(
            "surface: particle {i} is not finite: {:?}",
            pos[i]
        )));
    }
    let r = p.particle_radius;
    let mut params =
        splashsurf_lib::Parameters::new(r, 2.0 * p.smoothing_length * r, p.cube_size * r);
    params.iso_surface_threshold = p.iso;
    params.enable_multi_threading = multithreaded;
    let points: Vec<Vector3<f32>> = pos.iter().map(|x| Vector3::new(x[0], x[1], x[2])).collect();
    let rec = splashsurf_lib::reconstruct_surface::<i64, f32>(&points, &params)
        .map_err(|e| SimError::Input(format!("surface reconstruction failed: {e:#}")))?;
    let m = &rec.mesh;
    let normals = if p.normals {
        m.par_vertex_normals()
            .iter()
            .map(|n| [n.x, n.y, n.z])
            .collect()
    } else {
        Vec::new()
    };
    Ok(SurfaceMesh {
        vertices: m.vertices.iter().map(|v| [v.x, v.y, v.z]).collect(),
        triangles: m.triangles.iter().map(|t| t.map(|i| i as u32)).collect(),
        normals,
    })
}

/// One frame's mesh, as [`surface_frames`] reports it.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct FrameSurface {
    /// Frame id.
    pub frame: i64,
    /// The mesh file.
    pub file: PathBuf,
    /// Written by an earlier run with the same settings, not made again.
    pub reused: bool,
    /// Fluid particles.
    pub particles: usize,
    /// Mesh vertices and triangles (0 when reused).
    pub vertices: usize,
    /// Triangles.
    pub triangles: usize,
    /// Edges of one triangle only / of more than two.
    pub boundary_edges: usize,
    /// Edges of more than two triangles.
    pub non_manifold_edges: usize,
    /// Enclosed volume (m³).
    pub volume_m3: f64,
    /// The particles' lattice volume N·(2r)³ (m³), for scale.
    pub particle_volume_m3: f64,
    /// Seconds of the reconstruction.
    pub seconds: f64,
}

/// What [`surface_frames`] did.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SurfaceSummary {
    /// Per frame, in frame order.
    pub frames: Vec<FrameSurface>,
    /// The ParaView series file.
    pub series: PathBuf,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// The settings file of a surface folder: a rerun with the same ones reuses
/// the meshes already written; other ones are refused.
pub const SETTINGS_FILE: &str = "surface.json";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
struct Settings {
    input: PathBuf,
    scene: String,
    format: String,
    params: SurfaceParams,
}

/// The mesh file of `frame` of `scene`: `<scene>_<frame, 6 digits>.<ext>`, the
/// numbered sequence Blender's and Houdini's sequence loaders expect.
pub fn mesh_path(dir: &Path, scene: &str, frame: i64, format: MeshFormat) -> PathBuf {
    dir.join(format!(
        "{scene}_{:06}.{}",
        frame.max(0),
        format.extension()
    ))
}

/// The mesh files `<scene>_<6 digits>.<ext>` in `dir` with their frames, in
/// frame order.
fn meshes_in(dir: &Path, scene: &str, ext: &str) -> Result<Vec<(i64, PathBuf)>, SimError> {
    let mut found: Vec<(i64, PathBuf)> = std::fs::read_dir(dir)
        .map_err(|e| SimError::file(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| {
            let name = p.file_name()?.to_str()?;
            let digits = name.strip_prefix(scene)?.strip_prefix('_')?;
            let digits = digits.strip_suffix(ext)?.strip_suffix('.')?;
            if digits.len() != 6 || !digits.bytes().all(|b| b.is_ascii_digit()) {
                return None;
            }
            Some((digits.parse().ok()?, p.clone()))
        })
        .collect();
    found.sort();
    Ok(found)
}

/// Removes the meshes of `scene` in format `ext` and their series from `dir`.
fn clear_meshes(dir: &Path, scene: &str, ext: &str) -> Result<(), SimError> {
    let series = series::series_path(dir, scene, ext);
    let files = meshes_in(dir, scene, ext)?.into_iter().map(|(_, p)| p);
    for p in files.chain(series.exists().then_some(series)) {
        std::fs::remove_file(&p).map_err(|e| SimError::file(&p, e))?;
    }
    Ok(())
}

/// Meshes every frame of `rollout` into `dir` (created if missing) as
/// `<scene>_<frame>.<ext>`, frames in parallel, each written atomically, and the
/// series `<scene>.<ext>.series` of every mesh in the folder (times `frame /
/// frame_rate`). A folder made with other settings is refused (unless
/// `overwrite`, which removes the old meshes and makes every one again); with
/// the same ones, meshes already there are kept, so an interrupted run resumes.
#[allow(clippy::too_many_arguments)]
pub fn surface_frames(
    rollout: &micelle_io::Rollout,
    scene: &str,
    dir: &Path,
    format: MeshFormat,
    params: &SurfaceParams,
    frame_rate: f64,
    overwrite: bool,
    progress: &(dyn Progress + Sync),
) -> Result<SurfaceSummary, SimError> {
    params.check()?;
    if rollout.is_empty() {
        return Err(SimError::Input(format!(
            "{}: no frame to mesh",
            rollout.source.display()
        )));
    }
    let t0 = Instant::now();
    std::fs::create_dir_all(dir).map_err(|e| SimError::file(dir, e))?;
    let settings = Settings {
        input: rollout.source.clone(),
        scene: scene.to_owned(),
        format: format.extension().to_owned(),
        params: *params,
    };
    let settings_path = dir.join(SETTINGS_FILE);
    let reuse = match std::fs::read_to_string(&settings_path) {
        Ok(text) => {
            let old: Settings = serde_json::from_str(&text)
                .map_err(|e| SimError::Input(format!("{}: {e}", settings_path.display())))?;
            if old != settings && !overwrite {
                return Err(SimError::Input(format!(
                    "{}: made with other settings ({}); use --overwrite to make them again",
                    dir.display(),
                    text.split_whitespace().collect::<Vec<_>>().join(" ")
                )));
            }
            if overwrite {
                // Meshes of other settings never stay beside the new ones.
                clear_meshes(dir, &old.scene, &old.format)?;
            }
            old == settings && !overwrite
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if std::fs::read_dir(dir)
                .map_err(|e| SimError::file(dir, e))?
                .next()
                .is_some()
                && !overwrite
            {
                return Err(SimError::Input(format!(
                    "{}: holds other files; choose an empty folder or use --overwrite",
                    dir.display()
                )));
            }
            false
        }
        Err(e) => return Err(SimError::file(&settings_path, e)),
    };
    let json =
        serde_json::to_string_pretty(&settings).map_err(|e| SimError::Input(e.to_string()))?;
    micelle_io::record::write_atomic(&settings_path, (json + "\n").as_bytes())?;
    progress.length(rollout.len() as u64);
    // Frames in parallel, one thread each, when there are enough of them;
    // a single frame uses the pool inside the reconstruction.
    let inner_threads = rollout.len() < rayon::current_num_threads();
    let frames: Vec<FrameSurface> = (0..rollout.len())
        .into_par_iter()
        .map(|k| {
            let frame = rollout.frame_ids[k];
            let pos = &rollout.pos[k];
            let file = mesh_path(dir, scene, frame, format);
            let r = params.particle_radius as f64;
            let mut done = FrameSurface {
                frame,
                file: file.clone(),
                reused: false,
                particles: pos.len(),
                vertices: 0,
                triangles: 0,
                boundary_edges: 0,
                non_manifold_edges: 0,
                volume_m3: 0.0,
                particle_volume_m3: pos.len() as f64 * (2.0 * r).powi(3),
                seconds: 0.0,
            };
            if reuse && file.exists() {
                done.reused = true;
                progress.advance(1);
                return Ok(done);
            }
            let t = Instant::now();
            let mesh = reconstruct(pos, params, inner_threads).map_err(|e| {
                SimError::Input(format!("{}: frame {frame}: {e}", rollout.source.display()))
            })?;
            done.seconds = t.elapsed().as_secs_f64();
            format.write(&file, &mesh)?;
            let edges = mesh.edge_report();
            done.vertices = mesh.vertices.len();
            done.triangles = mesh.triangles.len();
            done.boundary_edges = edges.boundary;
            done.non_manifold_edges = edges.non_manifold;
            done.volume_m3 = mesh.volume();
            progress.advance(1);
            Ok(done)
        })
        .collect::<Result<_, SimError>>()?;
    // Every mesh in the folder (all made with these settings): a run over
    // more frames adds to the series of an earlier one.
    let series_path = series::series_path(dir, scene, format.extension());
    let listed: Vec<(PathBuf, f64)> = meshes_in(dir, scene, format.extension())?
        .into_iter()
        .map(|(frame, file)| (file, frame as f64 / frame_rate))
        .collect();
    series::write(&series_path, &listed)?;
    Ok(SurfaceSummary {
        frames,
        series: series_path,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lattice points of spacing 2r inside a sphere of `radius` (m).
    fn sphere(radius: f32) -> Vec<[f32; 3]> {
        let r = micelle_core::PARTICLE_RADIUS;
        let n = (radius / (2.0 * r)).ceil() as i32;
        let mut pos = Vec::new();
        for i in -n..=n {
            for j in -n..=n {
                for k in -n..=n {
                    let p = [i, j, k].map(|c| c as f32 * 2.0 * r);
                    if p.iter().map(|c| c * c).sum::<f32>() <= radius * radius {
                        pos.push([p[0], p[1] + 1.0, p[2]]);
                    }
                }
            }
        }
        pos
    }

    #[test]
    fn a_sphere_of_particles_gives_a_closed_mesh_of_its_volume() {
        let pos = sphere(0.3);
        let p = SurfaceParams {
            normals: true,
            ..SurfaceParams::default()
        };
        let mesh = reconstruct(&pos, &p, true).unwrap();
        let edges = mesh.edge_report();
        assert!(edges.closed(), "{edges:?}");
        let lattice = pos.len() as f64 * (2.0 * p.particle_radius as f64).powi(3);
        let v = mesh.volume();
        assert!(
            (v / lattice - 1.0).abs() < 0.1,
            "volume {v} m³ against N (2r)³ = {lattice} m³"
        );
        // Normals point out: away from the sphere's centre.
        assert_eq!(mesh.normals.len(), mesh.vertices.len());
        for (x, n) in mesh.vertices.iter().zip(&mesh.normals) {
            let d = [x[0], x[1] - 1.0, x[2]];
            assert!(d[0] * n[0] + d[1] * n[1] + d[2] * n[2] > 0.0);
        }
    }

    #[test]
    fn bad_frames_and_parameters_are_refused() {
        let p = SurfaceParams::default();
        let err = |pos: &[[f32; 3]], p: &SurfaceParams| {
            reconstruct(pos, p, false).unwrap_err().to_string()
        };
        assert!(err(&[], &p).contains("no particle"));
        let mut pos = sphere(0.1);
        pos[3][1] = f32::NAN;
        assert!(err(&pos, &p).contains("particle 3 is not finite"));
        let zero = SurfaceParams {
            particle_radius: 0.0,
            ..p
        };
        assert!(err(&sphere(0.1), &zero).contains("particle radius must be positive"));
    }
}
