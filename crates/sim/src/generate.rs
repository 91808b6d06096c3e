//! Ground-truth data sets, written as DeepLagrangianFluids records under
//! `OUT/train` and `OUT/valid`, one scene per seed: random 6K-box scenes
//! (docs/cconv_spec.md §4.4) simulated with DFSPH, or DPI DamBreak scenes
//! (docs/pbf.md) simulated with PBF.
//!
//! A scene is finished when its `<scene>.info.json` says `"complete": true` and
//! every file it lists exists; re-running skips finished scenes and redoes any
//! other (half-written or failed) one from scratch.

use crate::SimError;
use crate::dfsph::DfsphRun;
use crate::pbf::PbfRun;
use crate::rollout::{FileSink, Progress, RolloutSummary, rollout};
use crate::solver::SolverSpec;
use crate::start::{Origin, Start};
use micelle_core::random_scene::RandomSceneParams;
use micelle_pbf::PbfParams;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which scenes a data set holds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Dataset {
    /// Random 6K-box scenes with DFSPH, 50 fps (DeepLagrangianFluids' data).
    #[default]
    #[serde(rename = "6k")]
    SixK,
    /// The DPI DamBreak block with PBF, 60 fps, 3,456 particles.
    #[serde(rename = "dpi-dambreak")]
    DpiDamBreak,
}

impl Dataset {
    /// Every data set, in the order the CLI lists them.
    pub const ALL: [Dataset; 2] = [Dataset::SixK, Dataset::DpiDamBreak];

    /// The data set named `name`, if there is one.
    pub fn parse(name: &str) -> Option<Dataset> {
        Dataset::ALL.into_iter().find(|d| d.name() == name)
    }

    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Dataset::SixK => "6k",
            Dataset::DpiDamBreak => "dpi-dambreak",
        }
    }

    /// What its distances are multiplied by in an evaluation: 1.1 for the
    /// DamBreak, whose records are FleX's metres / 1.1, so that its errors are
    /// FleX's metres as DLF reports them (its `evaluation.scale`); 1 for the 6K.
    pub fn eval_scale(self) -> f64 {
        match self {
            Dataset::SixK => 1.0,
            Dataset::DpiDamBreak => 1.1,
        }
    }

    /// Frames per scene after frame 0 unless asked otherwise: 800 for the 6K
    /// box (16 s, DeepLagrangianFluids' length, with the splash and the calm
    /// phase), 420 for the DamBreak (7 s at 60 fps; docs/pbf.md).
    pub fn default_frames(self) -> usize {
        match self {
            Dataset::SixK => 800,
            Dataset::DpiDamBreak => 420,
        }
    }

    /// Fluid particles per scene unless asked otherwise (the DamBreak's block
    /// has no other count).
    pub fn default_particles(self) -> usize {
        match self {
            Dataset::SixK => 6000,
            Dataset::DpiDamBreak => micelle_core::dambreak::BLOCK.iter().product(),
        }
    }

    /// Frames per second of its records.
    pub fn fps(self) -> f64 {
        match self {
            Dataset::SixK => DfsphRun::default().fps,
            Dataset::DpiDamBreak => PbfRun::default().fps,
        }
    }
}

/// What a data set holds.
#[derive(Clone, Debug, PartialEq)]
pub struct DataSpec {
    /// Which scenes.
    pub dataset: Dataset,
    /// Output folder (train/ and valid/ are made inside).
    pub out: PathBuf,
    /// Training scenes.
    pub scenes: usize,
    /// Validation scenes (seeds after the training ones).
    pub valid: usize,
    /// Seed of the first scene; scene k uses seed + k.
    pub seed: u64,
    /// Frames per scene after frame 0.
    pub frames: usize,
    /// Fluid particles per scene (exact; 3,456 for the DamBreak).
    pub particles: usize,
}

/// How a scene was made (its `info.json` "recipe").
#[derive(Clone, Debug, Serialize)]
pub struct SceneRecipe {
    /// Which scenes.
    pub dataset: Dataset,
    /// Fluid particles.
    pub particles: usize,
    /// Frames after frame 0.
    pub frames: usize,
    /// Frame rate.
    pub fps: f64,
    /// The random-scene parameters (6K box).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<RandomSceneParams>,
    /// The PBF parameters (DamBreak).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pbf: Option<PbfParams>,
}

/// A scene's `<scene>.info.json`.
#[derive(Clone, Debug, Serialize)]
pub struct SceneInfo {
    /// Scene name.
    pub scene_id: String,
    /// Its seed.
    pub seed: u64,
    /// All its frames are written.
    pub complete: bool,
    /// Why it failed, if it did.
    pub error: Option<String>,
    /// The program that made it.
    pub generator: String,
    /// How it was made.
    pub recipe: SceneRecipe,
    /// The random scene (bodies, generation log).
    pub origin: Origin,
    /// Wall particles of the records.
    pub n_box_particles: usize,
    /// The solver's rollout.
    pub solver: RolloutSummary,
    /// Seconds to make the random scene.
    pub scene_s: f64,
    /// Its record files (names in the folder).
    pub files: Vec<String>,
}

/// What the resume check reads of an info file.
#[derive(Deserialize)]
struct InfoHead {
    complete: bool,
    files: Vec<String>,
    recipe: RecipeHead,
}

/// The parameters of a recipe the resume check compares (a 6K set made
/// before the DamBreak existed names no data set).
#[derive(Deserialize)]
struct RecipeHead {
    #[serde(default)]
    dataset: Dataset,
    particles: usize,
    frames: usize,
    #[serde(default)]
    pbf: Option<PbfParams>,
}

/// What a scene's files on disk are, for a data set's spec.
#[derive(Debug, PartialEq)]
enum SceneState {
    /// Finished, every record present and whole, as the spec asks.
    Complete,
    /// To be made (again): never started, interrupted, failed or damaged (why).
    Redo(Option<String>),
}

/// The seed an info file records.
#[derive(Deserialize)]
struct InfoSeed {
    seed: u64,
}

/// The state of scene `seed` in `dir`: complete only if its info says so, it
/// was made with the spec's particles and frames (another recipe is an error,
/// not something to overwrite), and every record it lists decodes (zstd
/// checksum, msgpack layout) with the scene's frames 0..=frames in order.
fn scene_state(dir: &Path, seed: u64, spec: &DataSpec) -> Result<SceneState, SimError> {
    let info = dir.join(format!("sim_{seed:04}.info.json"));
    let Ok(text) = std::fs::read_to_string(&info) else {
        return Ok(SceneState::Redo(None));
    };
    let Ok(h) = serde_json::from_str::<InfoHead>(&text) else {
        return Ok(SceneState::Redo(Some(
            "its info file does not parse".into(),
        )));
    };
    let r = &h.recipe;
    if (r.dataset, r.particles, r.frames) != (spec.dataset, spec.particles, spec.frames) {
        return Err(SimError::Input(format!(
            "{}: made with --dataset {} --particles {} --frames {}, not the {}, {} and {} asked for; use another --out or remove the data set",
            info.display(),
            r.dataset.name(),
            r.particles,
            r.frames,
            spec.dataset.name(),
            spec.particles,
            spec.frames
        )));
    }
    if spec.dataset == Dataset::DpiDamBreak && r.pbf != Some(PbfRun::default().params) {
        return Err(SimError::Input(format!(
            "{}: made with other PBF parameters than this program's ({:?}); use another --out or remove the data set",
            info.display(),
            r.pbf
        )));
    }
    if !h.complete || h.files.is_empty() {
        return Ok(SceneState::Redo(None));
    }
    let mut next = 0i64;
    for f in &h.files {
        let frames = match micelle_io::read_record(&dir.join(f)) {
            Ok(frames) => frames,
            Err(e) => return Ok(SceneState::Redo(Some(e.to_string()))),
        };
        for fr in frames {
            if fr.frame_id != next || fr.pos.len() != spec.particles {
                return Ok(SceneState::Redo(Some(format!(
                    "{f}: frame {} of {} particles where frame {next} of {} was due",
                    fr.frame_id,
                    fr.pos.len(),
                    spec.particles
                ))));
            }
            next += 1;
        }
    }
    if next != spec.frames as i64 + 1 {
        return Ok(SceneState::Redo(Some(format!(
            "its records hold {next} frames, not {}",
            spec.frames + 1
        ))));
    }
    Ok(SceneState::Complete)
}

/// What a data folder's info files say of the whole set.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
pub struct DataRecipe {
    /// Which scenes (sets made before the DamBreak name none: the 6K box).
    #[serde(default)]
    pub dataset: Dataset,
    /// Frame rate of the records.
    pub fps: f64,
}

#[derive(Deserialize)]
struct InfoRecipe {
    recipe: DataRecipe,
}

/// The data set and frame rate the info files of a data folder record; None
/// where none records them (records made elsewhere, e.g. SPlisHSPlasH's); an
/// error that names the file where two disagree.
pub fn data_recipe(dir: &Path) -> Result<Option<DataRecipe>, SimError> {
    let mut found: Option<(DataRecipe, PathBuf)> = None;
    let entries = std::fs::read_dir(dir).map_err(|e| SimError::file(dir, e))?;
    for e in entries.flatten() {
        let path = e.path();
        if !path.to_string_lossy().ends_with(".info.json") {
            continue;
        }
        let Some(recipe) = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str::<InfoRecipe>(&t).ok())
            .map(|i| i.recipe)
        else {
            continue;
        };
        match &found {
            Some((r, first)) if *r != recipe => {
                return Err(SimError::Input(format!(
                    "{}: {} records at {} fps beside {}'s {} at {}: one data set has one recipe",
                    path.display(),
                    recipe.dataset.name(),
                    recipe.fps,
                    first.display(),
                    r.dataset.name(),
                    r.fps
                )));
            }
            Some(_) => {}
            None => found = Some((recipe, path)),
        }
    }
    Ok(found.map(|f| f.0))
}

/// Scene seeds of a generated data folder (from its `<scene>.info.json` files),
/// sorted.
pub fn data_seeds(dir: &Path) -> Vec<u64> {
    let mut seeds: Vec<u64> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".info.json"))
        .filter_map(|e| std::fs::read_to_string(e.path()).ok())
        .filter_map(|t| serde_json::from_str::<InfoSeed>(&t).ok())
        .map(|i| i.seed)
        .collect();
    seeds.sort_unstable();
    seeds
}

/// Removes every file of `scene_id` in `dir` (records, temporaries, info).
fn clear_scene(dir: &Path, scene_id: &str) -> Result<(), SimError> {
    for e in std::fs::read_dir(dir).map_err(|e| SimError::file(dir, e))? {
        let p = e.map_err(|e| SimError::file(dir, e))?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with(&format!("{scene_id}_"))
            || name.starts_with(&format!(".{scene_id}_"))
            || name == format!("{scene_id}.info.json")
        {
            std::fs::remove_file(&p).map_err(|e| SimError::file(&p, e))?;
        }
    }
    Ok(())
}

/// Makes one scene in `dir`; returns its info (with `complete` false and an
/// `error` if the solver failed; the scene's records are then removed).
pub fn make_scene(
    dir: &Path,
    seed: u64,
    spec: &DataSpec,
    progress: &dyn Progress,
) -> Result<SceneInfo, SimError> {
    let t0 = Instant::now();
    let (start, solver, scene, pbf) = match spec.dataset {
        Dataset::SixK => {
            let params = RandomSceneParams {
                particles: spec.particles,
                ..RandomSceneParams::default()
            };
            let run = DfsphRun {
                seed,
                ..DfsphRun::default()
            };
            let start = Start::random(seed, &params)?;
            (start, SolverSpec::Dfsph(run), Some(params), None)
        }
        Dataset::DpiDamBreak => {
            let run = PbfRun::default();
            let start = Start::dambreak(seed);
            (start, SolverSpec::Pbf(run), None, Some(run.params))
        }
    };
    let t_scene = t0.elapsed().as_secs_f64();
    let mut sim = solver.build(&start, progress)?;
    let mut sink = FileSink::new(
        dir,
        &start.scene_id,
        &start.walls,
        true,
        &[],
        spec.dataset.fps(),
    );
    let mut summary = rollout(&mut sim, &start, spec.frames, &mut sink, progress)?;
    let failed = summary.error.is_some();
    if failed {
        clear_scene(dir, &start.scene_id)?;
        summary.files.clear();
    }
    let files = summary
        .files
        .iter()
        .filter_map(|p| p.file_name().and_then(|n| n.to_str()).map(str::to_owned))
        .collect();
    let info = SceneInfo {
        scene_id: start.scene_id.clone(),
        seed,
        complete: !failed,
        error: summary.error.clone(),
        generator: format!("micelle {} generate", env!("CARGO_PKG_VERSION")),
        recipe: SceneRecipe {
            dataset: spec.dataset,
            particles: spec.particles,
            frames: spec.frames,
            fps: spec.dataset.fps(),
            scene,
            pbf,
        },
        origin: start.origin.clone(),
        n_box_particles: start.walls.len(),
        solver: summary,
        scene_s: t_scene,
        files,
    };
    let path = dir.join(format!("{}.info.json", info.scene_id));
    let text = serde_json::to_string_pretty(&info).expect("an info serialises") + "\n";
    micelle_io::record::write_atomic(&path, text.as_bytes())?;
    Ok(info)
}

/// What [`generate`] did.
#[derive(Clone, Debug, Serialize)]
pub struct GenerateSummary {
    /// Output folder.
    pub out: PathBuf,
    /// Scenes in the data set.
    pub scenes: usize,
    /// Made by this run.
    pub made: usize,
    /// Already complete.
    pub skipped: usize,
    /// Failed scenes, with why.
    pub failed: Vec<String>,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Makes every scene of `spec` that is not complete yet (resumable).
pub fn generate(spec: &DataSpec, progress: &dyn Progress) -> Result<GenerateSummary, SimError> {
    if spec.scenes + spec.valid == 0 || spec.frames == 0 || spec.particles == 0 {
        return Err(SimError::Input(
            "--scenes (or --valid), --frames and --particles must be positive".into(),
        ));
    }
    let block: usize = micelle_core::dambreak::BLOCK.iter().product();
    if spec.dataset == Dataset::DpiDamBreak && spec.particles != block {
        return Err(SimError::Input(format!(
            "--dataset dpi-dambreak has {block} particles (its 12 x 24 x 12 block), not {}",
            spec.particles
        )));
    }
    let jobs = jobs(spec);
    for (dir, _) in &jobs {
        std::fs::create_dir_all(dir).map_err(|e| SimError::file(dir, e))?;
    }
    let mut todo: Vec<&(PathBuf, u64)> = Vec::new();
    for job in &jobs {
        match scene_state(&job.0, job.1, spec)? {
            SceneState::Complete => {}
            SceneState::Redo(why) => {
                if let Some(why) = why {
                    progress.warn(&format!("sim_{:04}: made again: {why}", job.1));
                }
                todo.push(job);
            }
        }
    }
    progress.length((todo.len() * spec.frames) as u64);
    let t0 = Instant::now();
    let mut failed = Vec::new();
    for (dir, seed) in &todo {
        clear_scene(dir, &format!("sim_{seed:04}"))?;
        progress.message(&format!("sim_{seed:04}"));
        let info = make_scene(dir, *seed, spec, progress)?;
        if let Some(e) = &info.error {
            progress.warn(&format!("sim_{seed:04}: {e}"));
            failed.push(format!("sim_{seed:04} ({e})"));
        }
    }
    Ok(GenerateSummary {
        out: spec.out.clone(),
        scenes: jobs.len(),
        made: todo.len() - failed.len(),
        skipped: jobs.len() - todo.len(),
        failed,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Every scene of `spec`: its folder and seed.
fn jobs(spec: &DataSpec) -> Vec<(PathBuf, u64)> {
    (0..spec.scenes as u64)
        .map(|k| (spec.out.join("train"), spec.seed + k))
        .chain(
            (0..spec.valid as u64)
                .map(|k| (spec.out.join("valid"), spec.seed + spec.scenes as u64 + k)),
        )
        .collect()
}
