//! DeepLagrangianFluids scene files (docs/cconv_spec.md §1.6): static walls sampled from
//! meshes, and fluid bodies volume-sampled from meshes, each with a translation, an
//! initial velocity and an emitter schedule `range(start, stop, step)`.
//!
//! Mesh paths are resolved relative to the scene file; a path that does not exist
//! there falls back to a built-in mesh of the same file name (the DLF example scenes
//! point at `../datasets/models/Box.obj`, which is built in).

use crate::mesh::{self, MeshError, TriMesh};
use crate::sampling::{self, OrientedPoints};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// A scene could not be loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// The scene file could not be read.
    #[error("{path}: cannot read scene: {source}")]
    Io {
        /// The scene file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The scene file is not valid scene JSON.
    #[error("{path}: invalid scene JSON: {message}")]
    Json {
        /// The scene file.
        path: PathBuf,
        /// What is wrong (serde's message, with line and column).
        message: String,
    },
    /// A mesh named by the scene exists neither on disk nor built in.
    #[error(
        "{scene}: mesh {mesh:?} not found (looked for {tried}, and no built-in mesh has that name)"
    )]
    MissingMesh {
        /// The scene file.
        scene: PathBuf,
        /// The path as written in the scene.
        mesh: String,
        /// The resolved path that was tried.
        tried: PathBuf,
    },
    /// A mesh exists but could not be read.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// A value in the scene is out of range.
    #[error("{path}: {message}")]
    Invalid {
        /// The scene file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneJson {
    #[serde(default)]
    walls: Vec<WallJson>,
    #[serde(default)]
    fluids: Vec<FluidJson>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WallJson {
    path: String,
    #[serde(default)]
    translation: [f64; 3],
    #[serde(default)]
    invert_normals: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FluidJson {
    path: String,
    #[serde(default)]
    translation: [f64; 3],
    #[serde(default)]
    velocity: [f32; 3],
    #[serde(default)]
    start: u32,
    #[serde(default = "one")]
    stop: u32,
    #[serde(default = "one")]
    step: u32,
}

fn one() -> u32 {
    1
}

/// A wall: its mesh (translated) and sampled particles.
#[derive(Clone, Debug)]
pub struct Wall {
    /// The mesh as placed in the scene.
    pub mesh: TriMesh,
    /// Static particles with normals pointing into the fluid domain.
    pub particles: OrientedPoints,
}

/// A fluid source: particles added at every step of `start..stop` by `step`.
#[derive(Clone, Debug)]
pub struct FluidSource {
    /// Name of the mesh file, for logs.
    pub name: String,
    /// Particle positions as placed in the scene (m).
    pub pos: Vec<[f32; 3]>,
    /// Initial velocity of every particle (m/s).
    pub velocity: [f32; 3],
    /// First step at which the particles are added.
    pub start: u32,
    /// Steps at or after this add nothing.
    pub stop: u32,
    /// Steps between emissions (≥ 1).
    pub step: u32,
}

impl FluidSource {
    /// Whether this source adds its particles at `step` (Python's
    /// `step in range(start, stop, step)`).
    pub fn emits_at(&self, step: u32) -> bool {
        step >= self.start && step < self.stop && (step - self.start).is_multiple_of(self.step)
    }
}

/// A loaded scene: walls sampled into static particles, fluids sampled into
/// particles.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The walls in file order.
    pub walls: Vec<Wall>,
    /// The fluid sources in file order.
    pub fluids: Vec<FluidSource>,
}

/// Options for loading a scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneOptions {
    /// Particle radius r (m); walls are sampled with DLF's count rule at this radius
    /// and fluids on a lattice of spacing 2r. Default 0.025.
    pub radius: f64,
    /// Seed of the wall Poisson-disk sampling. Default 0.
    pub seed: u64,
}

impl Default for SceneOptions {
    fn default() -> Self {
        Self {
            radius: crate::PARTICLE_RADIUS as f64,
            seed: 0,
        }
    }
}

/// Finds a mesh named in a scene: relative to the scene's folder, else built in.
fn resolve_mesh(scene_path: &Path, name: &str) -> Result<TriMesh, SceneError> {
    let base = scene_path.parent().unwrap_or(Path::new("."));
    let candidate = base.join(name);
    if candidate.is_file() {
        return Ok(TriMesh::read_obj(&candidate)?);
    }
    let file_name = Path::new(name)
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or(name);
    mesh::builtin(file_name).ok_or_else(|| SceneError::MissingMesh {
        scene: scene_path.to_owned(),
        mesh: name.to_owned(),
        tried: candidate,
    })
}

impl Scene {
    /// Loads and samples a DeepLagrangianFluids scene file.
    pub fn load(path: &Path, opts: SceneOptions) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|source| SceneError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path, opts)
    }

    /// Parses scene JSON; `path` locates relative meshes and names errors.
    pub fn parse(text: &str, path: &Path, opts: SceneOptions) -> Result<Scene, SceneError> {
        let json: SceneJson = serde_json::from_str(text).map_err(|e| SceneError::Json {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        let invalid = |message: String| SceneError::Invalid {
            path: path.to_owned(),
            message,
        };
        if json.fluids.is_empty() {
            return Err(invalid("scene has no fluids".into()));
        }
        let mut rng = Pcg64::seed_from_u64(opts.seed);
        let mut walls = Vec::new();
        for (k, w) in json.walls.iter().enumerate() {
            let t = w.translation;
            let mesh = resolve_mesh(path, &w.path)?
                .map_vertices(|v| [v[0] + t[0], v[1] + t[1], v[2] + t[2]]);
            let mut particles = sampling::dlf_wall_particles(&mesh, opts.radius, &mut rng);
            if particles.is_empty() {
                return Err(invalid(format!(
                    "walls[{k}] ({}): the mesh samples to no wall particle (area {:.3e} m², degenerate)",
                    w.path,
                    mesh.surface_area()
                )));
            }
            if w.invert_normals {
                for n in &mut particles.normals {
                    *n = n.map(|c| -c);
                }
            }
            walls.push(Wall { mesh, particles });
        }
        let mut fluids = Vec::new();
        for (k, f) in json.fluids.iter().enumerate() {
            if f.step == 0 {
                return Err(invalid(format!("fluids[{k}]: step must be at least 1")));
            }
            if f.velocity.iter().any(|v| !v.is_finite()) {
                return Err(invalid(format!("fluids[{k}]: velocity must be finite")));
            }
            let mesh = resolve_mesh(path, &f.path)?;
            let dims = sampling::lattice_dims(&mesh, opts.radius);
            let points = dims.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
            let limit = sampling::max_lattice_points();
            if points.is_none_or(|p| p > limit) {
                return Err(invalid(format!(
                    "fluids[{k}] ({}): sampling it would test {dims:?} lattice points, over the limit of {limit} (--max-lattice-points)",
                    f.path
                )));
            }
            let t = f.translation;
            let pos: Vec<[f32; 3]> = sampling::sample_volume_lattice(&mesh, opts.radius)
                .into_iter()
                .map(|p| {
                    [
                        (p[0] as f64 + t[0]) as f32,
                        (p[1] as f64 + t[1]) as f32,
                        (p[2] as f64 + t[2]) as f32,
                    ]
                })
                .collect();
            if pos.is_empty() {
                return Err(invalid(format!(
                    "fluids[{k}]: mesh {:?} holds no lattice point at r = {}",
                    f.path, opts.radius
                )));
            }
            fluids.push(FluidSource {
                name: f.path.clone(),
                pos,
                velocity: f.velocity,
                start: f.start,
                stop: f.stop,
                step: f.step,
            });
        }
        Ok(Scene { walls, fluids })
    }

    /// The built-in default scene: DeepLagrangianFluids' `example_scene.json`
    /// (Box.obj walls; Fluid.obj raised by 1 m with v = (0.3, 0, 0.2) m/s, added at
    /// step 0). It fails only under limits lowered below its size
    /// ([`sampling::set_max_lattice_points`]).
    pub fn default_box(opts: SceneOptions) -> Result<Scene, SceneError> {
        let text = include_str!("../../../assets/geometry/example_scene.json");
        Self::parse(text, Path::new("example_scene.json"), opts)
    }

    /// All wall particles, concatenated in file order.
    pub fn boundary(&self) -> OrientedPoints {
        let mut out = OrientedPoints::default();
        for w in &self.walls {
            out.extend(&w.particles);
        }
        out
    }

    /// The fluid particles added at `step`, with their velocities.
    pub fn emitted_at(&self, step: u32) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let mut pos = Vec::new();
        let mut vel = Vec::new();
        for f in self.fluids.iter().filter(|f| f.emits_at(step)) {
            pos.extend_from_slice(&f.pos);
            vel.extend(std::iter::repeat_n(f.velocity, f.pos.len()));
        }
        (pos, vel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_scene_is_the_dlf_example() {
        let s = Scene::default_box(SceneOptions::default()).unwrap();
        assert_eq!(s.walls.len(), 1);
        assert_eq!(s.boundary().len(), 38706);
        let (pos, vel) = s.emitted_at(0);
        assert_eq!(pos.len(), 8000);
        assert!(vel.iter().all(|v| *v == [0.3, 0.0, 0.2]));
        // Fluid.obj spans [-0.5, 0.5]^3; translated by (0, 1, 0).
        assert!(pos.iter().all(|p| p[1] > 0.5 && p[1] < 1.5));
        assert!(s.emitted_at(1).0.is_empty());
    }

    #[test]
    fn emitter_schedule_is_python_range() {
        let f = FluidSource {
            name: String::new(),
            pos: vec![],
            velocity: [0.0; 3],
            start: 0,
            stop: 800,
            step: 4,
        };
        let steps: Vec<u32> = (0..20).filter(|&s| f.emits_at(s)).collect();
        assert_eq!(steps, vec![0, 4, 8, 12, 16]);
        assert!(!f.emits_at(800));
    }

    #[test]
    fn bad_scenes_are_one_line_errors() {
        let p = Path::new("/tmp/micelle-test-scene.json");
        let cases = [
            (
                r#"{"walls":[{"path":"nonexistent.obj"}],"fluids":[{"path":"Fluid.obj"}]}"#,
                "mesh \"nonexistent.obj\" not found",
            ),
            (
                r#"{"fluids":[{"path":"Fluid.obj","step":0}]}"#,
                "fluids[0]: step must be at least 1",
            ),
            (r#"{"walls":[]}"#, "scene has no fluids"),
            (
                r#"{"fluids":[{"path":"Fluid.obj"}],"extra":1}"#,
                "invalid scene JSON: unknown field `extra`",
            ),
            ("{", "invalid scene JSON: EOF while parsing"),
        ];
        for (text, expected) in cases {
            let e = Scene::parse(text, p, SceneOptions::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains(expected), "{e}");
            assert!(e.starts_with("/tmp/micelle-test-scene.json"), "{e}");
            assert!(!e.contains('\n'), "{e}");
        }
        let e = Scene::load(
            Path::new("/nonexistent/scene.json"),
            SceneOptions::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("/nonexistent/scene.json: cannot read scene"),
            "{e}"
        );
    }

    /// The error of parsing scene `text` beside one mesh file `name` with `obj`.
    fn error_with_mesh(tag: &str, name: &str, obj: &str, text: &str) -> String {
        let dir = std::env::temp_dir().join(format!("micelle-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), obj).unwrap();
        let e = Scene::parse(text, &dir.join("scene.json"), SceneOptions::default())
            .unwrap_err()
            .to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        e
    }

    #[test]
    fn a_degenerate_wall_mesh_is_an_error_not_an_empty_container() {
        // Three collinear vertices: a triangle of zero area.
        let e = error_with_mesh(
            "flat-wall",
            "flat.obj",
            "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
            r#"{"walls":[{"path":"flat.obj"}],"fluids":[{"path":"Fluid.obj"}]}"#,
        );
        assert!(
            e.contains("walls[0] (flat.obj)") && e.contains("no wall particle"),
            "{e}"
        );
    }

    #[test]
    fn a_fluid_too_large_to_sample_is_refused_before_allocating() {
        // A 200 m tetrahedron: 4000³ lattice points at r = 0.025 m.
        let e = error_with_mesh(
            "huge-fluid",
            "huge.obj",
            "v 0 0 0\nv 200 0 0\nv 0 200 0\nv 0 0 200\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
            r#"{"fluids":[{"path":"huge.obj"}]}"#,
        );
        assert!(
            e.contains("fluids[0] (huge.obj)") && e.contains("over the limit"),
            "{e}"
        );
    }
}
