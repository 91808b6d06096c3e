//! `micelle bench`: stage timings on this machine, measured side by side in one
//! run by `micelle_sim::bench`; this file parses the lists and prints the rows.

use super::print_json;
use anyhow::{Result, bail};
use micelle_learn::bf16::Precision;
use micelle_sim::SolverKind;
use micelle_sim::bench::{self, BenchReport, CCONV_RADIUS, SolverRow};

#[derive(clap::Args)]
pub struct Args {
    /// Comma-separated fluid particle counts
    #[arg(long, default_value = "1000,6000,20000,100000")]
    sizes: String,
    /// Minimum measuring time per configuration (seconds)
    #[arg(long, default_value_t = 1.0)]
    seconds: f64,
    /// Fluid particle counts for the DFSPH rows (comma-separated; empty for none)
    #[arg(long, default_value = "6000")]
    dfsph_sizes: String,
    /// Fluid particle counts for the PBF rows (the same dam break in FleX units;
    /// comma-separated; empty for none)
    #[arg(long, default_value = "3456")]
    pbf_sizes: String,
    /// PBF frames timed per size (1/60 s each)
    #[arg(long, default_value_t = 30)]
    pbf_frames: usize,
    /// Fluid particle counts for the surface-reconstruction rows (comma-separated; empty for none)
    #[arg(long, default_value = "6000,100000")]
    surface_sizes: String,
    /// DFSPH steps timed per size (1 ms each; 20 make a frame)
    #[arg(long, default_value_t = 100)]
    dfsph_steps: usize,
    /// Fluid particle counts for the CConv and Micelle rows, at rest in Box.obj
    /// (comma-separated; empty for none) [default: 1000,6000,20000,100000]
    #[arg(long)]
    cconv_sizes: Option<String>,
    /// Time the CConv and Micelle rows on this scene's fluid at rest in its
    /// walls instead: a scene file or `dambreak[:SEED]` (the DamBreak block,
    /// with the DamBreak models by default)
    #[arg(long, conflicts_with = "cconv_sizes")]
    scene: Option<std::path::PathBuf>,
    /// CConv model [default: the scene's shipped one, models/cconv-dlf.safetensors
    /// for Box.obj]
    #[arg(long)]
    model: Option<std::path::PathBuf>,
    /// Micelle model (untrained weights time the architecture when the file is
    /// missing) [default: the scene's shipped one, models/micelle-6k.safetensors
    /// for Box.obj]
    #[arg(long)]
    micelle_model: Option<std::path::PathBuf>,
    /// Table 1's baselines timed beside CConv, f32, at the CConv rows' sizes:
    /// CConv's network in each one's convolutions, and DPI-Nets
    /// (comma-separated `--arch` names; empty for none; untrained weights,
    /// whose cost is a trained model's)
    #[arg(long, default_value = "splinecnn,splinecnn3,kpconv,convsp,pcnn,dpi")]
    baselines: String,
    /// Arithmetic of the learned solvers' conv GEMMs, each timed (comma-separated:
    /// f32 = exact, bf16 = bfloat16 inputs with f32 sums, on AMX where present)
    #[arg(long, default_value = "f32,bf16")]
    precisions: String,
    /// Batch of the training rows, CConv and the Micelle net (0 for none)
    #[arg(long, default_value_t = 16)]
    train_batch: usize,
    /// Training iterations timed per architecture (after one untimed)
    #[arg(long, default_value_t = 1)]
    train_iterations: usize,
    /// Ground truth the training rows sample from (its train/ subfolder if there
    /// is one); default: three frames of a falling 6K block
    #[arg(long)]
    train_data: Option<std::path::PathBuf>,
    /// Also time the conv op's two forms (columns, cell-major) on M-CConv and
    /// particle geometries of several fills, each pass over a fifth of --seconds
    #[arg(long)]
    conv_forms: bool,
    /// Print one JSON object instead of the table
    #[arg(long)]
    json: bool,
}

fn parse_precisions(list: &str) -> Result<Vec<Precision>> {
    list.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            s.trim()
                .parse()
                .map_err(|e: micelle_learn::LearnError| anyhow::anyhow!("--precisions: {e}"))
        })
        .collect()
}

/// `--baselines`: the bases of the Table 1 baselines named (KPConv's points
/// from seed 37, as the trained models'), and whether DPI-Nets is one.
fn parse_baselines(list: &str) -> Result<(Vec<micelle_learn::net_basis::NetBasis>, bool)> {
    use micelle_learn::net_basis::NetBasis;
    let names: Vec<&str> = list
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect();
    let bases = names
        .iter()
        .filter(|&&name| name != "dpi")
        .map(|&name| match NetBasis::of_arch(name, 37) {
            Some(NetBasis::Cube) => bail!("--baselines: cconv is timed in the CConv rows"),
            Some(b) => Ok(b),
            None => bail!(
                "--baselines: {name} is not a baseline (splinecnn, splinecnn3, kpconv, convsp, pcnn, dpi)"
            ),
        })
        .collect::<Result<_>>()?;
    Ok((bases, names.contains(&"dpi")))
}

fn parse_sizes(list: &str, what: &str) -> Result<Vec<usize>> {
    let sizes: Vec<usize> = list
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
    if sizes.contains(&0) {
        bail!("{what} needs positive particle counts");
    }
    Ok(sizes)
}

/// The Micelle net to time: the model file, or untrained weights (the
/// architecture's cost) when it is missing.
fn micelle_net(path: &std::path::Path) -> Result<(micelle_learn::micelle_net::MicelleNet, String)> {
    if !micelle_sim::model::resolve(path).is_file() {
        return Ok((
            micelle_learn::micelle_net::MicelleNet::init(0),
            "untrained (architecture timing)".to_owned(),
        ));
    }
    match micelle_sim::Model::load(path)? {
        micelle_sim::Model::Micelle(m) => Ok((m, path.display().to_string())),
        other => bail!(
            "{}: a {} model, not a Micelle model",
            path.display(),
            other.family()
        ),
    }
}

pub fn run(a: Args) -> Result<()> {
    let sizes = parse_sizes(&a.sizes, "--sizes")?;
    let dfsph_sizes = parse_sizes(&a.dfsph_sizes, "--dfsph-sizes")?;
    let pbf_sizes = parse_sizes(&a.pbf_sizes, "--pbf-sizes")?;
    let cconv_sizes = parse_sizes(
        a.cconv_sizes.as_deref().unwrap_or("1000,6000,20000,100000"),
        "--cconv-sizes",
    )?;
    let scene = a
        .scene
        .as_deref()
        .map(|s| micelle_sim::Start::from_scene_arg(s, None))
        .transpose()?;
    let shipped = |kind: SolverKind| -> std::path::PathBuf {
        match &scene {
            Some(st) => kind.shipped_model(st),
            None => kind.default_model(),
        }
        .expect("a learned solver ships a model")
        .to_owned()
    };
    let model = a
        .model
        .clone()
        .unwrap_or_else(|| shipped(SolverKind::Cconv));
    let micelle_model = a
        .micelle_model
        .clone()
        .unwrap_or_else(|| shipped(SolverKind::Micelle));
    let surface_sizes = parse_sizes(&a.surface_sizes, "--surface-sizes")?;
    let precisions = parse_precisions(&a.precisions)?;
    let (baselines, dpi) = parse_baselines(&a.baselines)?;
    let walls = bench::box_walls();
    let mut fluids = bench::Fluids::default();
    let threads = rayon::current_num_threads();
    let table = !a.json;
    let mut report = BenchReport {
        threads,
        rows: Vec::new(),
        neighbor_search: Vec::new(),
        gemm_peak_gflops: None,
        training: Vec::new(),
        surface: Vec::new(),
        conv_forms: Vec::new(),
    };
    if table && !sizes.is_empty() {
        println!(
            "neighbour search, R = {CCONV_RADIUS} m, Box.obj walls = {} particles, {threads} threads (median ms)",
            walls.len()
        );
        println!(
            "{:>8}  {:>12} {:>12} {:>10} {:>10}  {:>14}  {:>8}",
            "fluid",
            "fluid->fluid",
            "walls->fluid",
            "total",
            "1 thread",
            "fluid nbrs/pt",
            "speedup"
        );
    }
    for &n in &sizes {
        let r = bench::bench_search(&walls, fluids.get(n), a.seconds)?;
        if table {
            println!(
                "{n:>8}  {:>12.3} {:>12.3} {:>10.3} {:>10.3}  {:>14.1}  {:>7.2}x",
                r.fluid_fluid_ms,
                r.walls_fluid_ms,
                r.total_ms,
                r.serial_total_ms,
                r.mean_fluid_neighbors,
                r.serial_total_ms / r.total_ms
            );
        }
        report.neighbor_search.push(r);
    }
    if table && !surface_sizes.is_empty() {
        println!();
        println!(
            "surface reconstruction (splashsurf_lib, `micelle surface` defaults, {threads} threads; median ms per frame)"
        );
    }
    for &n in &surface_sizes {
        let r = bench::bench_surface(fluids.get(n), a.seconds)?;
        if table {
            println!(
                "{n:>8}  {:>8.1} ms  {:>8} triangles, {}, volume {:.3} N (2r)³  ({})",
                r.ms_per_frame,
                r.triangles,
                if r.closed { "closed" } else { "not closed" },
                r.volume_ratio,
                r.fluid
            );
        }
        report.surface.push(r);
    }
    if table && !dfsph_sizes.is_empty() {
        println!();
        println!(
            "dfsph (dam break in Box.obj, 1 ms steps, {} timed steps after 20 warm-up; ms per step)",
            a.dfsph_steps
        );
    }
    for &n in &dfsph_sizes {
        let r = bench::bench_dfsph(n, a.dfsph_steps)?;
        if table {
            let st = stage_list(&r.stages_ms_per_step, 2);
            println!(
                "{n:>8}  {:.2} ms/step = {:.3} s per 50 fps frame (pressure iterations {:.2}): {st}",
                r.ms_per_step,
                r.ms_per_frame / 1e3,
                r.mean_pressure_iterations
            );
        }
        report.rows.push(SolverRow::Dfsph(r));
    }
    if table && !pbf_sizes.is_empty() {
        println!();
        println!(
            "pbf (the same dam break in FleX units, DamBreak settings: 1/60 s frames of 2 substeps x 4 iterations, {} timed after 10 warm-up)",
            a.pbf_frames
        );
    }
    for &n in &pbf_sizes {
        let r = bench::bench_pbf(n, a.pbf_frames)?;
        if table {
            let st = stage_list(&r.stages, 2);
            println!(
                "{n:>8}  {:.2} ms/frame = {:.3} s per simulated second: {st}",
                r.ms_per_frame,
                r.ms_per_simulated_second / 1e3
            );
        }
        report.rows.push(SolverRow::Pbf(r));
    }
    // The learned rows' walls and fluid: Box.obj's at the sizes asked for, or
    // the scene's.
    let learned_walls = scene.as_ref().map_or(&walls, |st| &st.walls);
    let scene_fluid = scene.as_ref().map(|st| bench::Fluid {
        pos: st.state.pos.clone(),
        kind: "the --scene fluid at rest",
    });
    let learned_sizes = match &scene_fluid {
        Some(f) => vec![f.pos.len()],
        None => cconv_sizes,
    };
    let runs = bench::learned_runs(&learned_sizes, &precisions);
    if !learned_sizes.is_empty() {
        let mut net = micelle_sim::Model::load_cconv(&model)?;
        let gp = bench::gemm_peak_gflops();
        report.gemm_peak_gflops = Some(gp);
        if table {
            println!();
            println!(
                "cconv ({}; {}; f32 GEMM peak on {threads} threads: {gp:.0} GFLOP/s; bf16 on {})",
                model.display(),
                match &a.scene {
                    Some(s) => format!("the fluid and walls of --scene {}", s.display()),
                    None => "Box.obj walls".to_owned(),
                },
                if micelle_learn::bf16::uses_amx() {
                    "AMX tiles"
                } else {
                    "the f32 GEMM (no AMX)"
                }
            );
            println!(
                "{:>8} {:>5} {:>10} {:>14}  stages (ms per frame)",
                "fluid", "prec", "ms/frame", "conv GFLOP/s"
            );
        }
        for &(n, precision) in &runs {
            net.precision = precision;
            let fluid = match &scene_fluid {
                Some(f) => f,
                None => fluids.get(n),
            };
            let r = bench::bench_cconv(&net, learned_walls, fluid)?;
            if table {
                println!(
                    "{n:>8} {:>5} {:>10.1} {:>14.1}  {}",
                    r.precision,
                    r.ms_per_frame,
                    r.conv_gflops,
                    stage_list(&r.stages, 1)
                );
            }
            report.rows.push(SolverRow::Cconv(r));
        }
        for basis in &baselines {
            let name = basis.name();
            let baseline = micelle_learn::CConvNet {
                gravity: net.gravity,
                dt: net.dt,
                ..micelle_learn::CConvNet::init_in(basis.clone(), 0)
            };
            for &n in &learned_sizes {
                let fluid = match &scene_fluid {
                    Some(f) => f,
                    None => fluids.get(n),
                };
                let r = bench::bench_cconv(&baseline, learned_walls, fluid)?;
                if table {
                    println!(
                        "{n:>8} {:>5} {:>10.1} {:>14.1}  {} (CConv's network in {name}'s convolutions, untrained)",
                        r.precision,
                        r.ms_per_frame,
                        r.conv_gflops,
                        stage_list(&r.stages, 1)
                    );
                }
                report.rows.push(SolverRow::Cconv(r));
            }
        }
        if dpi {
            use micelle_learn::dpi_net::{DpiNet, DpiSettings};
            for &n in &learned_sizes {
                let fluid = match &scene_fluid {
                    Some(f) => f,
                    None => fluids.get(n),
                };
                // Its radii from the fluid's spacing, as training sets them.
                let spacing = DpiNet::spacing(&fluid.pos).unwrap_or(0.05);
                let dpi_net = DpiNet::init(0, DpiSettings::new(spacing, net.dt));
                let r = bench::bench_dpi(&dpi_net, learned_walls, fluid);
                if table {
                    println!(
                        "{n:>8} {:>5} {:>10.1} {:>14}  {} relations (DPI-Nets, untrained)",
                        "f32", r.ms_per_frame, "", r.relations
                    );
                }
                report.rows.push(SolverRow::Dpi(r));
            }
        }
        let (mut micelle_net, weights) = micelle_net(&micelle_model)?;
        if table {
            println!();
            println!(
                "micelle net ({weights}; first frame by velocity entropy, then by predicted scales)"
            );
            println!(
                "{:>8} {:>5} {:>19} {:>10} {:>10} {:>12}  stages (ms per frame; network.* are within network)",
                "fluid", "prec", "solver", "ms/frame", "micelles", "per micelle"
            );
        }
        for &(n, precision) in &runs {
            micelle_net.precision = precision;
            let fluid = match &scene_fluid {
                Some(f) => f,
                None => fluids.get(n),
            };
            for r in bench::bench_micelle(&micelle_net, &weights, learned_walls, fluid, a.seconds)?
            {
                if table {
                    println!(
                        "{n:>8} {:>5} {:>19} {:>10.1} {:>10} {:>12.1}  {}",
                        r.precision,
                        r.label,
                        r.ms_per_frame,
                        r.micelles,
                        r.mean_particles_per_micelle,
                        stage_list(&r.stages, 1)
                    );
                }
                report.rows.push(SolverRow::Micelle(r));
            }
        }
    }
    if a.train_batch > 0 {
        let (files, data) = match &a.train_data {
            Some(d) => (
                micelle_sim::training::load_train_files(d, 1, 2)?,
                d.display().to_string(),
            ),
            None => (
                vec![bench::falling_block(&walls, fluids.get(6000))],
                "three frames of a falling 6K block".to_owned(),
            ),
        };
        let cconv = micelle_sim::Model::load_cconv(&model)?;
        let micelle = micelle_learn::MicelleNet::from_cconv(&cconv, 0);
        let mut rows = Vec::new();
        for &p in &precisions {
            let (b, it) = (a.train_batch, a.train_iterations);
            rows.push(bench::bench_training(
                cconv.clone(),
                &files,
                &data,
                b,
                it,
                p,
            ));
            rows.push(bench::bench_training(
                micelle.clone(),
                &files,
                &data,
                b,
                it,
                p,
            ));
        }
        for r in rows {
            if table {
                println!();
                println!(
                    "training {} ({}): {:.2} s per iteration of batch {} ({} particles, {}; 2-step unroll, forward + backward + Adam) = {:.0} iterations/hour = {:.2} % of the paper's 50,000",
                    r.arch,
                    r.precision.name(),
                    r.seconds_per_iteration,
                    r.batch,
                    r.particles,
                    r.data,
                    r.iterations_per_hour,
                    100.0 * r.iterations_per_hour / 50_000.0
                );
                let st: Vec<String> = r
                    .stages
                    .iter()
                    .map(|(k, s)| {
                        format!(
                            "{k} {s:.3} s ({:.0} %)",
                            100.0 * s / r.thread_seconds_per_iteration
                        )
                    })
                    .collect();
                println!(
                    "  per iteration, {:.2} thread-seconds (samples side by side): {}",
                    r.thread_seconds_per_iteration,
                    st.join(", ")
                );
            }
            report.training.push(r);
        }
    }
    if a.conv_forms {
        report.conv_forms = bench::bench_conv_forms(a.seconds / 5.0);
        if table {
            println!();
            println!(
                "conv op forms, median ms: forward columns / cell-major, backward columns / cell-major"
            );
            for r in &report.conv_forms {
                let (f, b) = (r.forward_ms, r.backward_ms);
                println!(
                    "  {:>8} {:>5} outputs  fill {:.3}  {:>2} -> {}: forward {:>6.2} / {:>6.2} ({:.2}x), backward {:>6.2} / {:>6.2} ({:.2}x)  picked: {}",
                    r.kind,
                    r.outputs,
                    r.fill,
                    r.channels.0,
                    r.channels.1,
                    f[0],
                    f[1],
                    f[0] / f[1],
                    b[0],
                    b[1],
                    b[0] / b[1],
                    r.picked
                );
            }
        }
    }
    if a.json {
        print_json(&report);
    }
    Ok(())
}

/// A solver's stages as one table cell: `name ms, name ms, …` with `digits`
/// decimals.
fn stage_list(stages: &micelle_core::stages::Stages, digits: usize) -> String {
    stages
        .iter()
        .map(|(name, ms)| format!("{name} {ms:.digits$}"))
        .collect::<Vec<_>>()
        .join(", ")
}
