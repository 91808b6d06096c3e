//! `micelle eval --model W --data DIR`: n+1, n+2 and whole-sequence errors of a
//! learned model on ground-truth records (CCONV_SPEC §5), and its speed.

use super::print_json;
use crate::progress;
use anyhow::{Context, Result, bail};
use micelle_io::Rollout;
use micelle_io::rollout::scene_names;
use micelle_learn::bf16::Precision;
use micelle_learn::eval::{EvalReport, GtScene, Simulator, evaluate};
use micelle_learn::micelle_net::{MicelleNet, MicelleSolver, MicelleStats};
use micelle_learn::net::CConvNet;
use micelle_learn::projection::Projected;
use micelle_learn::tensors::TensorFile;
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// Model (.safetensors; DeepLagrangianFluids tensor names load as CConv)
    #[arg(long)]
    model: PathBuf,
    /// Folder of ground-truth records (its valid/ subfolder if there is one)
    #[arg(long)]
    data: PathBuf,
    /// Every k-th frame starts an n+1/n+2 window and is compared in the rollout
    #[arg(long, default_value_t = 5)]
    frame_skip: usize,
    #[command(flatten)]
    micelle: RolloutOptions,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// `path` itself if it exists; a relative path that does not is also looked up
/// in the checkout micelle was built from (so `models/...` works from any folder
/// of a development checkout).
pub fn resolve(path: &Path) -> PathBuf {
    if path.exists() || path.is_absolute() {
        return path.to_owned();
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path);
    if repo.exists() { repo } else { path.to_owned() }
}

/// Options of a learned rollout (the Micelle ones are ignored for CConv).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct RolloutOptions {
    /// Project particles back inside the container box after every frame
    #[arg(long)]
    pub project: bool,
    /// Micelle net: NN-RK2, two frames per network call
    #[arg(long)]
    pub rk2: bool,
    /// Micelle net: grid every frame by velocity entropy, not by the predicted scales
    #[arg(long)]
    pub exact_gridding: bool,
    /// Micelle net: variance threshold ε of the inference gridding (model's if unset)
    #[arg(long)]
    pub epsilon: Option<f32>,
    /// Micelle net: deepest octree level at inference (model's if unset)
    #[arg(long)]
    pub max_depth: Option<u8>,
    /// Micelle net: most particles per micelle at inference (model's if unset)
    #[arg(long)]
    pub max_pts: Option<usize>,
    /// Micelle net: fewest particles a cell needs to split at inference (model's
    /// if unset); larger values make fewer, bigger micelles
    #[arg(long)]
    pub min_pts: Option<usize>,
    /// Micelle net: the paper's Algorithm 1 as printed (particles inserted one by
    /// one) instead of the top-down form of the inference gridding
    #[arg(long)]
    pub insertion_order: bool,
    /// Arithmetic of the conv layers: f32 (the same numbers as Open3D) or bf16
    /// (inputs rounded to bfloat16, f32 sums; on AMX tiles where the CPU has them)
    #[arg(long, default_value = "f32")]
    pub precision: Precision,
}

impl RolloutOptions {
    /// `net` with these options' precision.
    pub fn cconv(&self, mut net: CConvNet) -> CConvNet {
        net.precision = self.precision;
        net
    }

    /// The solver for `net` with these options applied to both griddings.
    pub fn solver(&self, mut net: MicelleNet) -> MicelleSolver {
        if let Some(e) = self.epsilon {
            net.scale_gridding.epsilon = e;
        }
        if let Some(d) = self.max_depth {
            net.scale_gridding.max_depth = d;
            net.gridding.max_depth = d;
        }
        if let Some(m) = self.max_pts {
            net.scale_gridding.max_pts = m;
            net.gridding.max_pts = m;
        }
        if let Some(m) = self.min_pts {
            net.scale_gridding.min_pts = m;
            net.gridding.min_pts = m;
        }
        if self.insertion_order {
            net.scale_gridding.form = micelle_core::gridding::ScaleGriddingForm::InsertionOrder;
        }
        net.precision = self.precision;
        let mut s = MicelleSolver::new(net, self.rk2);
        s.exact_gridding = self.exact_gridding;
        s
    }
}

/// A model file of either architecture.
pub enum LoadedModel {
    /// CConv (the published weights or `micelle train --arch cconv`).
    Cconv(CConvNet),
    /// Micelle net (`micelle train --arch micelle`).
    Micelle(MicelleNet),
}

/// Loads a model file; its `arch` metadata picks the architecture (none: CConv,
/// as in DeepLagrangianFluids' files).
pub fn load_model(path: &Path) -> Result<LoadedModel> {
    let path = &resolve(path);
    let file = TensorFile::read(path).map_err(anyhow::Error::msg)?;
    let err = |e: String| anyhow::anyhow!("{}: {e}", path.display());
    match file.metadata.get("arch").map(String::as_str) {
        None | Some("cconv") => Ok(LoadedModel::Cconv(
            CConvNet::from_tensors(&file, "").map_err(err)?,
        )),
        Some("micelle") => Ok(LoadedModel::Micelle(
            MicelleNet::from_file(&file).map_err(err)?,
        )),
        Some(other) => bail!(
            "{}: unknown architecture {other:?} (cconv or micelle)",
            path.display()
        ),
    }
}

/// Loads a model file that must be a CConv network.
pub fn load_cconv(path: &Path) -> Result<CConvNet> {
    match load_model(path)? {
        LoadedModel::Cconv(c) => Ok(c),
        LoadedModel::Micelle(_) => bail!(
            "{}: a Micelle model where a CConv model is needed",
            resolve(path).display()
        ),
    }
}

/// Evaluates a model file of either architecture; for a Micelle net also the
/// statistics of the micelles of all its network calls.
pub fn evaluate_model(
    model: &LoadedModel,
    opts: &RolloutOptions,
    scenes: &[GtScene],
    frame_skip: usize,
) -> (EvalReport, Option<MicelleStats>) {
    fn run<S: Simulator>(sim: &S, project: bool, scenes: &[GtScene], skip: usize) -> EvalReport {
        if project {
            evaluate(&Projected::new(sim), scenes, skip)
        } else {
            evaluate(sim, scenes, skip)
        }
    }
    match model {
        LoadedModel::Cconv(net) => (
            run(&opts.cconv(net.clone()), opts.project, scenes, frame_skip),
            None,
        ),
        LoadedModel::Micelle(net) => {
            let sim = opts.solver(net.clone());
            let r = run(&sim, opts.project, scenes, frame_skip);
            (r, sim.stats.lock().ok().map(|s| s.clone()))
        }
    }
}

/// Ground-truth scenes of a data folder, one per scene name.
pub fn load_scenes(data: &Path) -> Result<Vec<GtScene>> {
    let dir = if data.join("valid").is_dir() {
        data.join("valid")
    } else {
        data.to_owned()
    };
    let files = micelle_io::record::record_files(&dir).map_err(anyhow::Error::msg)?;
    let names = scene_names(&files);
    if names.is_empty() {
        bail!("{}: no record files", dir.display());
    }
    names
        .iter()
        .map(|name| {
            let r = Rollout::load(&dir.join(name)).map_err(anyhow::Error::msg)?;
            let b = r.boundary.with_context(|| {
                format!("{}/{name}: no box particles in the records", dir.display())
            })?;
            if r.pos.iter().any(|p| p.len() != r.pos[0].len()) {
                bail!(
                    "{}/{name}: the particle count changes between frames",
                    dir.display()
                );
            }
            Ok(GtScene {
                scene_id: name.clone(),
                pos: r.pos,
                vel: r.vel,
                box_pos: b.pos,
                box_normals: b.normals,
            })
        })
        .collect()
}

pub fn run(a: Args) -> Result<()> {
    let model = load_model(&a.model)?;
    let scenes = load_scenes(&a.data)?;
    let bar = progress::bar(0, "eval", true);
    let (report, stats) = evaluate_model(&model, &a.micelle, &scenes, a.frame_skip);
    bar.finish_and_clear();
    let r = &report.all;
    if a.json {
        print_json(&json!({
            "model": a.model, "data": a.data, "scenes": scenes.len(), "frames": r.frames,
            "err_n1_mm": r.err_n1_mm, "err_n2_mm": r.err_n2_mm, "whole_seq_mm": r.whole_seq_mm,
            "whole_seq_dlf_mm": r.whole_seq_dlf_mm, "ms_per_frame": r.ms_per_frame, "left_box_frac": r.left_box_frac,
            "frame_skip": a.frame_skip, "per_scene": report.per_scene, "exploded": r.exploded,
            "arch": match model { LoadedModel::Cconv(_) => "cconv", LoadedModel::Micelle(_) => "micelle" },
            "micelle_stats": stats.as_ref().map(|s| json!({
                "network_calls": s.calls, "mean_micelles": s.mean_micelles(),
                "mean_particles_per_micelle": s.mean_size(), "depth_histogram": s.depth_histogram,
            })),
            "rk2": a.micelle.rk2, "exact_gridding": a.micelle.exact_gridding, "project": a.micelle.project, "epsilon": a.micelle.epsilon, "max_depth": a.micelle.max_depth, "max_pts": a.micelle.max_pts, "min_pts": a.micelle.min_pts, "insertion_order": a.micelle.insertion_order, "precision": a.micelle.precision.name(),
        }));
    } else {
        println!(
            "{:<12} {:>10} {:>10} {:>14} {:>14} {:>10}",
            "scene", "n+1 mm", "n+2 mm", "whole-seq mm", "DLF-var mm", "left box"
        );
        for p in report.per_scene.iter().chain([r]) {
            println!(
                "{:<12} {:>10.3} {:>10.3} {:>14.2} {:>14.2} {:>10.4}",
                p.scene,
                p.err_n1_mm,
                p.err_n2_mm,
                p.whole_seq_mm,
                p.whole_seq_dlf_mm,
                p.left_box_frac
            );
        }
        println!(
            "{} scenes, {} frames, {:.1} ms per model step",
            scenes.len(),
            r.frames,
            r.ms_per_frame
        );
        for (scene, k) in &r.exploded {
            println!(
                "{scene}: the rollout exploded at frame {k}; its whole-sequence error covers the frames before"
            );
        }
        if let Some(st) = &stats {
            println!(
                "micelles: {:.0} per network call, {:.1} particles per micelle, micelles per depth {:?} (over {} calls)",
                st.mean_micelles(),
                st.mean_size(),
                st.depth_histogram,
                st.calls
            );
        }
    }
    Ok(())
}
