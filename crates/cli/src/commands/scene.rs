//! `micelle scene`: a scene's initial state (frame 0), from a scene file, the
//! built-in default scene, or a random 6K-box seed.

use super::{OutFormat, create_dir, parse_formats, print_json};
use anyhow::{Context, Result};
use micelle_core::random_scene::{self, RandomSceneParams};
use micelle_core::scene::{Scene, SceneOptions};
use micelle_io::{Boundary, Rollout, record::DLF_ZSTD_LEVEL, rollout::FRAMES_PER_FILE};
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// A DeepLagrangianFluids scene file (walls, fluids); default: the built-in box scene
    #[arg(long, conflicts_with = "random")]
    scene: Option<PathBuf>,
    /// Make the random 6K-box scene of this seed instead (CCONV_SPEC §4.4)
    #[arg(long)]
    random: Option<u64>,
    /// Fluid particles of a random scene (exact count)
    #[arg(long, default_value_t = 6000, requires = "random")]
    particles: usize,
    /// Output folder
    #[arg(long)]
    out: PathBuf,
    /// Comma-separated output formats: records, ply, vtk, bgeo
    #[arg(long, default_value = "records,ply")]
    format: String,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// The initial state of a scene, with a name and a description for logs.
pub struct InitialState {
    /// Scene name used for record files.
    pub scene_id: String,
    /// Frame 0 with the wall particles.
    pub rollout: Rollout,
    /// Extra facts for the summary (bodies of a random scene, sources of a file).
    pub info: serde_json::Value,
}

/// Builds frame 0 of a scene file (or the built-in default scene for `None`).
pub fn from_scene_file(path: Option<&Path>) -> Result<InitialState> {
    let opts = SceneOptions::default();
    let (scene, name) = match path {
        Some(p) => (
            Scene::load(p, opts)?,
            p.file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("scene")
                .to_owned(),
        ),
        None => (Scene::default_box(opts), "default_box".to_owned()),
    };
    let (pos, vel) = scene.emitted_at(0);
    let b = scene.boundary();
    let info = json!({
        "walls": scene.walls.len(),
        "fluid_sources": scene.fluids.iter().map(|f| json!({
            "mesh": f.name, "particles": f.pos.len(), "velocity": f.velocity,
            "start": f.start, "stop": f.stop, "step": f.step,
        })).collect::<Vec<_>>(),
    });
    Ok(InitialState {
        scene_id: name,
        rollout: Rollout {
            source: path
                .map(Path::to_owned)
                .unwrap_or_else(|| "built-in default scene".into()),
            boundary: Some(Boundary {
                pos: b.pos,
                normals: b.normals,
            }),
            frame_ids: vec![0],
            pos: vec![pos],
            vel: vec![vel],
        },
        info,
    })
}

/// Builds frame 0 of the random 6K-box scene of `seed`.
pub fn from_seed(seed: u64, particles: usize) -> Result<InitialState> {
    let params = RandomSceneParams {
        particles,
        ..RandomSceneParams::default()
    };
    let s = random_scene::generate(seed, &params)?;
    let info = json!({
        "seed": seed,
        "container": s.container_name,
        "bodies": s.bodies,
        "generation_log": s.log,
    });
    Ok(InitialState {
        scene_id: format!("sim_{seed:04}"),
        rollout: Rollout {
            source: format!("random scene {seed}").into(),
            boundary: Some(Boundary {
                pos: s.boundary.pos,
                normals: s.boundary.normals,
            }),
            frame_ids: vec![0],
            pos: vec![s.pos],
            vel: vec![s.vel],
        },
        info,
    })
}

/// Writes a rollout in every requested format; returns the files written.
pub fn write_all(
    rollout: &Rollout,
    scene_id: &str,
    out: &Path,
    formats: &[OutFormat],
) -> Result<Vec<PathBuf>> {
    create_dir(out)?;
    let mut files = Vec::new();
    for f in formats {
        let written = match f {
            OutFormat::Records => {
                rollout.write_records(out, scene_id, FRAMES_PER_FILE, DLF_ZSTD_LEVEL)
            }
            OutFormat::Frame(e) => rollout.write_frames(out, *e),
        };
        files.extend(written.map_err(anyhow::Error::msg)?);
    }
    Ok(files)
}

pub fn run(a: Args) -> Result<()> {
    let formats = parse_formats(&a.format)?;
    let state = match a.random {
        Some(seed) => from_seed(seed, a.particles)?,
        None => from_scene_file(a.scene.as_deref())?,
    };
    let files = write_all(&state.rollout, &state.scene_id, &a.out, &formats)?;
    let info_path = a.out.join(format!("{}.info.json", state.scene_id));
    std::fs::write(
        &info_path,
        serde_json::to_string_pretty(&state.info)? + "\n",
    )
    .with_context(|| format!("{}: cannot write", info_path.display()))?;
    let n = state.rollout.pos[0].len();
    let nb = state.rollout.boundary.as_ref().map_or(0, |b| b.pos.len());
    if a.json {
        print_json(&json!({
            "scene_id": state.scene_id, "fluid_particles": n, "wall_particles": nb,
            "files": files, "info": state.info,
        }));
    } else {
        println!(
            "{}: {n} fluid particles, {nb} wall particles",
            state.scene_id
        );
        for f in &files {
            println!("  wrote {}", f.display());
        }
        println!("  wrote {}", info_path.display());
    }
    Ok(())
}
