//! Where a simulation starts: the container (its mesh for DFSPH, its wall
//! particles for the networks), the frame-0 fluid, and the emitters that add
//! fluid later — from a scene file, the built-in default scene, frame 0 of a
//! record, or a random 6K-box seed.

use crate::SimError;
use crate::simulator::State;
use micelle_core::dambreak::{self, DamBreak};
use micelle_core::mesh::{self, TriMesh};
use micelle_core::random_scene::{self, Body, RandomSceneParams};
use micelle_core::scene::{Scene, SceneOptions};
use micelle_core::{OrientedPoints, Walls};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Where a start came from, for summaries.
#[derive(Clone, Debug, Serialize)]
#[serde(untagged)]
pub enum Origin {
    /// A scene file or the built-in default scene.
    SceneFile {
        /// The file ("built-in default scene" for the default).
        source: PathBuf,
        /// Wall meshes.
        walls: usize,
        /// The fluid sources.
        fluid_sources: Vec<FluidSourceInfo>,
    },
    /// Frame `frame_id` of a record file.
    Record {
        /// The file.
        source: PathBuf,
        /// The frame started from.
        frame_id: i64,
    },
    /// The DPI DamBreak scene (docs/pbf.md).
    DamBreak {
        /// Its seed.
        seed: u64,
        /// The block's (x, z) offset (FleX units).
        offset: [f32; 2],
        /// How the walls were sampled.
        walls: String,
    },
    /// A random 6K-box scene.
    Random {
        /// Its seed.
        seed: u64,
        /// Container mesh.
        container: String,
        /// The fluid bodies placed.
        bodies: Vec<Body>,
        /// The generator's log.
        generation_log: Vec<String>,
    },
}

/// A scene file's fluid source, as summaries list it.
#[derive(Clone, Debug, Serialize)]
pub struct FluidSourceInfo {
    /// Mesh name.
    pub mesh: String,
    /// Particles per emission.
    pub particles: usize,
    /// Initial velocity (m/s).
    pub velocity: [f32; 3],
    /// First emission step.
    pub start: u32,
    /// Last emission step.
    pub stop: u32,
    /// Steps between emissions.
    pub step: u32,
}

/// The start of a simulation.
#[derive(Clone, Debug)]
pub struct Start {
    /// Scene name (record files are `<scene_id>_NN.msgpack.zst`).
    pub scene_id: String,
    /// Container mesh (all walls), for DFSPH.
    pub container: TriMesh,
    /// The networks' wall particles (DLF sampling), written into records.
    pub walls: Walls,
    /// Frame 0.
    pub state: State,
    /// Scene file with emitters, if any (particles added at later frames).
    pub scene: Option<Scene>,
    /// Where it came from.
    pub origin: Origin,
}

fn walls_of(points: OrientedPoints) -> Walls {
    Walls {
        pos: points.pos,
        normals: points.normals,
    }
}

impl Start {
    /// Frame 0 of a loaded scene: its walls as one mesh, their DLF wall particles,
    /// the fluid emitted at step 0, and the scene kept for later emissions.
    pub fn from_scene(scene_id: String, s: Scene, source: PathBuf) -> Start {
        let (pos, vel) = s.emitted_at(0);
        let mut container = TriMesh::default();
        for w in &s.walls {
            let base = container.vertices.len() as u32;
            container.vertices.extend_from_slice(&w.mesh.vertices);
            container
                .triangles
                .extend(w.mesh.triangles.iter().map(|t| t.map(|i| i + base)));
        }
        let origin = Origin::SceneFile {
            source,
            walls: s.walls.len(),
            fluid_sources: s
                .fluids
                .iter()
                .map(|f| FluidSourceInfo {
                    mesh: f.name.clone(),
                    particles: f.pos.len(),
                    velocity: f.velocity,
                    start: f.start,
                    stop: f.stop,
                    step: f.step,
                })
                .collect(),
        };
        Start {
            scene_id,
            container,
            walls: walls_of(s.boundary()),
            state: State::new(pos, vel),
            scene: Some(s),
            origin,
        }
    }

    /// DeepLagrangianFluids' example scene, built in (`default_box`).
    pub fn default_box() -> Result<Start, SimError> {
        Ok(Start::from_scene(
            "default_box".into(),
            Scene::default_box(SceneOptions::default())?,
            "built-in default scene".into(),
        ))
    }

    /// A scene file; named after the file unless `scene_id` is given.
    pub fn from_scene_file(path: &Path, scene_id: Option<&str>) -> Result<Start, SimError> {
        let s = Scene::load(path, SceneOptions::default())?;
        if s.walls.is_empty() {
            return Err(SimError::Input(format!(
                "{}: scene has no walls to contain the fluid",
                path.display()
            )));
        }
        let name = scene_id.map(str::to_owned).unwrap_or_else(|| {
            path.file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("scene")
                .to_owned()
        });
        Ok(Start::from_scene(name, s, path.to_owned()))
    }

    /// The scene a `--scene` value names: the built-in DamBreak scene for
    /// `dambreak` (seed 0) or `dambreak:SEED` unless a file of that name
    /// exists, else a scene file.
    pub fn from_scene_arg(path: &Path, scene_id: Option<&str>) -> Result<Start, SimError> {
        let name = path.to_string_lossy();
        if !path.exists() {
            if name == "dambreak" {
                return Ok(Start::dambreak(0));
            }
            if let Some(seed) = name.strip_prefix("dambreak:") {
                let seed = seed.parse().map_err(|_| {
                    SimError::Input(format!(
                        "--scene {name}: the seed after 'dambreak:' must be a whole number"
                    ))
                })?;
                return Ok(Start::dambreak(seed));
            }
        }
        Start::from_scene_file(path, scene_id)
    }

    /// The first frame of a record file (its fluid and wall particles) in the
    /// container `container` (a mesh file or a built-in name).
    pub fn from_record(
        path: &Path,
        container: &str,
        scene_id: Option<&str>,
    ) -> Result<Start, SimError> {
        let frames = micelle_io::read_record(path)?;
        let f0 = frames
            .into_iter()
            .next()
            .ok_or_else(|| SimError::Input(format!("{}: record has no frames", path.display())))?;
        let walls = f0.boundary.ok_or_else(|| {
            SimError::Input(format!(
                "{}: first frame has no 'box' (wall particles)",
                path.display()
            ))
        })?;
        let container = match mesh::builtin(container) {
            Some(m) => m,
            None => TriMesh::read_obj(Path::new(container))?,
        };
        Ok(Start {
            scene_id: scene_id.map(str::to_owned).unwrap_or(f0.scene_id),
            container,
            walls,
            state: State::new(f0.pos, f0.vel),
            scene: None,
            origin: Origin::Record {
                source: path.to_owned(),
                frame_id: f0.frame_id,
            },
        })
    }

    /// The random 6K-box scene of `seed` (docs/cconv_spec.md §4.4), `sim_<seed>`.
    pub fn random(seed: u64, params: &RandomSceneParams) -> Result<Start, SimError> {
        let s = random_scene::generate(seed, params)?;
        Ok(Start {
            scene_id: format!("sim_{seed:04}"),
            container: s.container,
            walls: walls_of(s.boundary),
            state: State::new(s.pos, s.vel),
            scene: None,
            origin: Origin::Random {
                seed,
                container: s.container_name,
                bodies: s.bodies,
                generation_log: s.log,
            },
        })
    }

    /// The DPI DamBreak scene of `seed` (docs/pbf.md) in the records' units,
    /// `sim_<seed>`: the jittered block at rest, the box's planes sampled as
    /// wall particles for the networks, a closed box for DFSPH.
    pub fn dambreak(seed: u64) -> Start {
        let s = DamBreak::new(seed, micelle_pbf::PbfParams::default().collision_distance);
        let fluid = s.fluid_dlf();
        let n = fluid.len();
        Start {
            scene_id: format!("sim_{seed:04}"),
            container: s.container(),
            walls: walls_of(s.walls(micelle_core::PARTICLE_RADIUS)),
            state: State::new(fluid, vec![[0.0; 3]; n]),
            scene: None,
            origin: Origin::DamBreak {
                seed,
                offset: s.offset,
                walls: format!(
                    "the floor and four walls of the box up to y = {} (records' units), each a regular grid of spacing r sqrt(pi/1.9) with points at the cell centres, normals inside; DFSPH gets a closed box {} high whose floor and walls are {} m outside the planes (its fluid keeps about r from its walls, PBF's collisionDistance)",
                    dambreak::WALL_HEIGHT_DLF,
                    dambreak::DFSPH_BOX_HEIGHT_DLF,
                    dambreak::DFSPH_WALL_OFFSET_DLF
                ),
            },
        }
    }

    /// The particles the scene's emitters add at frame `k` (none without a scene).
    pub fn emitted_at(&self, k: usize) -> Option<State> {
        let s = self.scene.as_ref()?;
        let (pos, vel) = s.emitted_at(k as u32);
        (!pos.is_empty()).then_some(State { pos, vel })
    }
}
