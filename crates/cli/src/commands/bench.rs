//! `micelle bench`: stage timings on this machine, measured side by side in one
//! run: the fixed-radius neighbour search of one CConv step — fluid→fluid (the
//! search every fluid conv shares) and walls→fluid (the obstacle conv), at the
//! CConv radius R = 0.1125 m in Box.obj with its 38,706 wall particles — and the
//! DFSPH ground-truth solver (seconds per 50 fps frame, stage breakdown).

use super::print_json;
use anyhow::{Result, bail};
use micelle_core::neighbors::{NeighborList, NeighborSearch, SearchParams};
use micelle_core::random_scene::{self, RandomSceneParams};
use micelle_core::sampling::{self, PoissonDiskParams};
use rand::SeedableRng;
use serde_json::json;
use std::time::Instant;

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
    /// DFSPH steps timed per size (1 ms each; 20 make a frame)
    #[arg(long, default_value_t = 100)]
    dfsph_steps: usize,
    /// Fluid particle counts for the CConv rows (comma-separated; empty for none)
    #[arg(long, default_value = "1000,6000,20000,100000")]
    cconv_sizes: String,
    /// CConv model
    #[arg(long, default_value = "models/cconv-dlf.safetensors")]
    model: std::path::PathBuf,
    /// Micelle model (untrained weights time the architecture when the file is missing)
    #[arg(long, default_value = "models/micelle-6k.safetensors")]
    micelle_model: std::path::PathBuf,
    /// Arithmetic of the learned solvers' conv GEMMs, each timed (comma-separated:
    /// f32 = exact, bf16 = bfloat16 inputs with f32 sums, on AMX where present)
    #[arg(long, default_value = "f32,bf16")]
    precisions: String,
    /// Batch of the training-throughput row (6K-particle samples; 0 for none)
    #[arg(long, default_value_t = 16)]
    train_batch: usize,
    /// Print one JSON object instead of the table
    #[arg(long)]
    json: bool,
}

/// CConv search radius: half the filter extent 0.225 m, as f32 (docs/cconv_spec.md §1.1).
const CCONV_RADIUS: f32 = 0.5 * 0.225;

/// Fluid for `n` particles: a random 6K-box-style scene where one exists (up to
/// 6000), else a dam-break block on the 2r lattice filling the box from the floor.
fn fluid(n: usize) -> (Vec<[f32; 3]>, &'static str) {
    if n <= 6000 {
        let params = RandomSceneParams {
            particles: n,
            ..RandomSceneParams::default()
        };
        if let Ok(s) = random_scene::generate(1, &params) {
            return (s.pos, "random 6K-box scene, seed 1");
        }
    }
    let d = 2.0 * micelle_core::PARTICLE_RADIUS;
    let per_axis = 38;
    let pos = (0..n)
        .map(|i| {
            let (x, z, y) = (
                i % per_axis,
                (i / per_axis) % per_axis,
                i / (per_axis * per_axis),
            );
            [
                -0.925 + x as f32 * d,
                0.05 + y as f32 * d,
                -0.925 + z as f32 * d,
            ]
        })
        .collect();
    (pos, "dam-break block on the 2r lattice")
}

/// Median wall-clock milliseconds of `f` over repetitions filling `seconds`.
fn parse_precisions(list: &str) -> Result<Vec<micelle_learn::bf16::Precision>> {
    list.split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            s.trim()
                .parse()
                .map_err(|e: micelle_learn::LearnError| anyhow::anyhow!("--precisions: {e}"))
        })
        .collect()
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

/// A compact block of `n` particles on the 2r lattice standing on the floor of
/// Box.obj (a dam break: every stage of the solver is busy from the first step).
fn dam_block(n: usize) -> Vec<[f32; 3]> {
    let d = 2.0 * micelle_core::PARTICLE_RADIUS;
    let side = ((n as f64 / 0.75).cbrt().ceil() as usize).clamp(1, 38);
    (0..n)
        .map(|i| {
            let (x, z, y) = (i % side, (i / side) % side, i / (side * side));
            [
                -0.5 * side as f32 * d + x as f32 * d,
                0.1 + y as f32 * d,
                -0.5 * side as f32 * d + z as f32 * d,
            ]
        })
        .collect()
}

/// Times DFSPH on a dam break of `n` particles: 20 warm-up steps, then `steps`.
fn bench_dfsph(n: usize, steps: usize) -> Result<serde_json::Value> {
    let walls = micelle_core::mesh::builtin("Box.obj").expect("built-in Box.obj");
    let x = dam_block(n);
    let v = vec![[0.0f32; 3]; x.len()];
    let mut s =
        micelle_dfsph::DfsphSolver::new(&walls, x, v, micelle_dfsph::DfsphParams::default(), 0);
    for _ in 0..20 {
        s.step()?;
    }
    s.times = Default::default();
    let t = Instant::now();
    let mut iters = 0usize;
    for _ in 0..steps {
        iters += s.step()?.pressure_iterations;
    }
    let ms_step = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
    let stages: serde_json::Map<String, serde_json::Value> = s
        .times
        .named()
        .iter()
        .map(|(k, secs)| (k.to_string(), json!(secs * 1e3 / steps as f64)))
        .collect();
    Ok(json!({
        "solver": "dfsph", "rk2": false, "particles": n, "ms_per_step": ms_step, "ms_per_frame": 20.0 * ms_step,
        "mean_pressure_iterations": iters as f64 / steps as f64, "stages_ms_per_step": stages,
        "stages": s.times.named().iter().map(|(k, secs)| (k.to_string(), json!(20.0 * secs * 1e3 / steps as f64))).collect::<serde_json::Map<_, _>>(),
    }))
}

/// FLOPs of the five convolution GEMMs of one CConv step with `n` fluid particles
/// (2·n·cells·cin·cout each).
fn cconv_gemm_flops(n: usize) -> f64 {
    [(4, 32), (3, 32), (96, 64), (64, 64), (64, 3)]
        .iter()
        .map(|&(ci, co)| 2.0 * n as f64 * 64.0 * ci as f64 * co as f64)
        .sum()
}

/// Achieved GFLOP/s of the conv-sized GEMM (6000 × 6144 · 6144 × 64) on all
/// threads: the peak the conv kernels can reach on this machine.
fn gemm_peak_gflops() -> f64 {
    let (m, k, n) = (6000usize, 6144usize, 64usize);
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0f32; m * n];
    let rows = m.div_ceil(rayon::current_num_threads().max(1));
    let run = |c: &mut Vec<f32>| {
        use rayon::prelude::*;
        c.par_chunks_mut(rows * n)
            .zip(a.par_chunks(rows * k))
            .for_each(|(cc, aa)| {
                micelle_learn::gemm::matmul(aa.len() / k, n, k, aa, &b, cc, false);
            });
    };
    run(&mut c);
    let t = Instant::now();
    for _ in 0..3 {
        run(&mut c);
    }
    3.0 * 2.0 * (m * k * n) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// Times a Micelle-net rollout of `n` particles at rest in Box.obj, as
/// `simulate` runs it: the first frame gridded by velocity entropy, later frames
/// by the predicted scales; with NN-RK2 every other frame costs no network call.
/// Frames 2..12 of the rollout are timed, and the rollout is restarted from rest
/// until `seconds` have passed (at least 3 times), so that every run times the
/// same states, as the CConv rows time the same resting state. Stages are per
/// frame; micelle statistics of the last call.
fn bench_micelle(
    net: &micelle_learn::micelle_net::MicelleNet,
    weights: &str,
    walls: &[[f32; 3]],
    normals: &[[f32; 3]],
    n: usize,
    seconds: f64,
) -> Vec<serde_json::Value> {
    use micelle_learn::micelle_net::{MicelleRollout, MicelleSolver, MicelleStageSeconds};
    let (pos, kind) = fluid(n);
    let grid = micelle_core::neighbors::PointGrid::new(walls, CCONV_RADIUS);
    let (frames, min_runs) = if n > 50_000 { (4, 1) } else { (10, 3) };
    [false, true]
        .iter()
        .map(|&rk2| {
            let sim = MicelleSolver::new(net.clone(), rk2);
            let mut st = MicelleStageSeconds::default();
            let mut last = None;
            let (mut timed, mut runs) = (0.0, 0);
            while runs < min_runs || timed < seconds {
                let mut ro = MicelleRollout::default();
                let (mut x, mut v) = (pos.clone(), vec![[0.0f32; 3]; pos.len()]);
                let mut advance = |x: &mut Vec<[f32; 3]>, v: &mut Vec<[f32; 3]>| {
                    let (x1, v1, o) = sim.advance(&grid, &mut ro, x, v, walls, normals);
                    *x = x1;
                    *v = v1;
                    o
                };
                for _ in 0..2 {
                    advance(&mut x, &mut v);
                }
                let t = Instant::now();
                for _ in 0..frames {
                    if let Some(o) = advance(&mut x, &mut v) {
                        st += o.seconds;
                        last = Some(o.micelles);
                    }
                }
                timed += t.elapsed().as_secs_f64();
                runs += 1;
            }
            let timed_frames = (frames * runs) as f64;
            let per = |x: f64| 1e3 * x / timed_frames;
            let m = last.unwrap_or_default();
            json!({
                "solver": "micelle", "rk2": rk2, "precision": net.precision.name(), "particles": n, "fluid": kind, "weights": weights,
                "ms_per_frame": per(timed), "timed_frames": timed_frames,
                "stages": {"gridding": per(st.gridding), "search_geometry": per(st.geometry), "network": per(st.network),
                    "network_obstacle_conv": per(st.obstacle_conv), "network_micelle_layers": per(st.micelle_layers)},
                "micelles": m.len(), "mean_particles_per_micelle": m.mean_size(), "depth_histogram": m.depth_histogram(),
            })
        })
        .collect()
}

/// Times the CConv network on `n` particles in Box.obj (mean of a few steps).
fn bench_cconv(
    net: &micelle_learn::cconv_net::CConvNet,
    walls: &[[f32; 3]],
    normals: &[[f32; 3]],
    n: usize,
) -> serde_json::Value {
    let (pos, kind) = fluid(n);
    let vel = vec![[0.0f32; 3]; pos.len()];
    let grid = net.wall_grid(walls);
    let _ = net.step(&pos, &vel, walls, normals, &grid);
    let reps = if n > 50_000 { 2 } else { 5 };
    let mut st = micelle_learn::cconv_net::StageSeconds::default();
    let t = Instant::now();
    for _ in 0..reps {
        st += net.step(&pos, &vel, walls, normals, &grid).trace.seconds;
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
    let per = |x: f64| 1e3 * x / reps as f64;
    json!({
        "solver": "cconv", "rk2": false, "precision": net.precision.name(), "particles": n, "fluid": kind, "ms_per_frame": ms,
        "stages": {"search_geometry": per(st.geometry), "convs": per(st.convs), "dense": per(st.dense), "other": per(st.other)},
        "conv_gflops": cconv_gemm_flops(n) / (st.convs / reps as f64) / 1e9,
    })
}

fn time_ms(seconds: f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut samples = Vec::new();
    let start = Instant::now();
    while samples.len() < 5 || (start.elapsed().as_secs_f64() < seconds && samples.len() < 200) {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64() * 1e3);
    }
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

pub fn run(a: Args) -> Result<()> {
    let sizes = parse_sizes(&a.sizes, "--sizes")?;
    let dfsph_sizes = parse_sizes(&a.dfsph_sizes, "--dfsph-sizes")?;
    let cconv_sizes = parse_sizes(&a.cconv_sizes, "--cconv-sizes")?;
    let precisions = parse_precisions(&a.precisions)?;
    let container = micelle_core::mesh::builtin("Box.obj").expect("built-in Box.obj");
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let count = sampling::dlf_surface_count(
        container.surface_area(),
        micelle_core::PARTICLE_RADIUS as f64,
    );
    let wall_points =
        sampling::sample_surface_poisson(&container, count, PoissonDiskParams::default(), &mut rng);
    let (walls, normals) = (wall_points.pos, wall_points.normals);
    let threads = rayon::current_num_threads();
    let serial_pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut rows = Vec::new();
    if !a.json {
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
        let (pos, kind) = fluid(n);
        let mut ws = NeighborSearch::default();
        let mut fl = NeighborList::default();
        let mut ob = NeighborList::default();
        let params = SearchParams::new(CCONV_RADIUS);
        let ff = time_ms(a.seconds / 2.0, || {
            ws.search_into(&pos, &pos, params, &mut fl)
        });
        let wf = time_ms(a.seconds / 2.0, || {
            ws.search_into(&walls, &pos, params, &mut ob)
        });
        let serial = serial_pool.install(|| {
            time_ms(a.seconds / 2.0, || {
                ws.search_into(&pos, &pos, params, &mut fl);
                ws.search_into(&walls, &pos, params, &mut ob);
            })
        });
        let total = ff + wf;
        rows.push(json!({
            "particles": n, "wall_particles": walls.len(), "fluid": kind,
            "fluid_fluid_ms": ff, "walls_fluid_ms": wf, "total_ms": total, "serial_total_ms": serial,
            "mean_fluid_neighbors": fl.mean_count(), "mean_wall_neighbors": ob.mean_count(),
        }));
        if !a.json {
            println!(
                "{n:>8}  {ff:>12.3} {wf:>12.3} {total:>10.3} {serial:>10.3}  {:>14.1}  {:>7.2}x",
                fl.mean_count(),
                serial / total
            );
        }
    }
    let mut solver_rows = Vec::new();
    if !a.json && !dfsph_sizes.is_empty() {
        println!();
        println!(
            "dfsph (dam break in Box.obj, 1 ms steps, {} timed steps after 20 warm-up; ms per step)",
            a.dfsph_steps
        );
    }
    for &n in &dfsph_sizes {
        let row = bench_dfsph(n, a.dfsph_steps.max(1))?;
        if !a.json {
            let st = row["stages_ms_per_step"]
                .as_object()
                .map(|m| {
                    m.iter()
                        .map(|(k, v)| format!("{k} {:.2}", v.as_f64().unwrap_or(0.0)))
                        .collect::<Vec<_>>()
                        .join(", ")
                })
                .unwrap_or_default();
            println!(
                "{n:>8}  {:.2} ms/step = {:.3} s per 50 fps frame (pressure iterations {:.2}): {st}",
                row["ms_per_step"].as_f64().unwrap_or(0.0),
                row["ms_per_frame"].as_f64().unwrap_or(0.0) / 1e3,
                row["mean_pressure_iterations"].as_f64().unwrap_or(0.0)
            );
        }
        solver_rows.push(row);
    }
    let mut peak = None;
    // Each learned solver is timed at every (size, precision).
    let runs: Vec<(usize, micelle_learn::bf16::Precision)> = cconv_sizes
        .iter()
        .flat_map(|&n| precisions.iter().map(move |&p| (n, p)))
        .collect();
    if !cconv_sizes.is_empty() {
        let mut net = micelle_sim::Model::load_cconv(&a.model)?;
        let gp = gemm_peak_gflops();
        peak = Some(gp);
        if !a.json {
            println!();
            println!(
                "cconv ({}; Box.obj walls; f32 GEMM peak on {threads} threads: {gp:.0} GFLOP/s; bf16 on {})",
                a.model.display(),
                if micelle_learn::bf16::uses_amx() {
                    "AMX tiles"
                } else {
                    "the f32 GEMM (no AMX)"
                }
            );
            println!(
                "{:>8} {:>5} {:>10} {:>10} {:>10} {:>10} {:>10} {:>14}",
                "fluid", "prec", "ms/frame", "geometry", "convs", "dense", "other", "conv GFLOP/s"
            );
        }
        for &(n, precision) in &runs {
            net.precision = precision;
            let row = bench_cconv(&net, &walls, &normals, n);
            if !a.json {
                let s = &row["stages"];
                let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
                println!(
                    "{n:>8} {:>5} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>14.1}",
                    precision.name(),
                    f(&row["ms_per_frame"]),
                    f(&s["search_geometry"]),
                    f(&s["convs"]),
                    f(&s["dense"]),
                    f(&s["other"]),
                    f(&row["conv_gflops"])
                );
            }
            solver_rows.push(row);
        }
        let (mut micelle_net, weights) = if micelle_sim::model::resolve(&a.micelle_model).is_file()
        {
            match micelle_sim::Model::load(&a.micelle_model)? {
                micelle_sim::Model::Micelle(m) => (m, a.micelle_model.display().to_string()),
                micelle_sim::Model::Cconv(_) => {
                    bail!("{}: not a Micelle model", a.micelle_model.display())
                }
            }
        } else {
            (
                micelle_learn::micelle_net::MicelleNet::init(0),
                "untrained (architecture timing)".to_owned(),
            )
        };
        if !a.json {
            println!();
            println!(
                "micelle net ({weights}; first frame by velocity entropy, then by predicted scales)"
            );
            println!(
                "{:>8} {:>5} {:>6} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12}",
                "fluid",
                "prec",
                "rk2",
                "ms/frame",
                "gridding",
                "geometry",
                "network",
                "(obstacle",
                "M-CConvs)",
                "micelles",
                "per micelle"
            );
        }
        for &(n, precision) in &runs {
            micelle_net.precision = precision;
            for row in bench_micelle(&micelle_net, &weights, &walls, &normals, n, a.seconds) {
                if !a.json {
                    let s = &row["stages"];
                    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(0.0);
                    println!(
                        "{n:>8} {:>5} {:>6} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10.1} {:>10} {:>12.1}",
                        precision.name(),
                        row["rk2"],
                        f(&row["ms_per_frame"]),
                        f(&s["gridding"]),
                        f(&s["search_geometry"]),
                        f(&s["network"]),
                        f(&s["network_obstacle_conv"]),
                        f(&s["network_micelle_layers"]),
                        row["micelles"],
                        f(&row["mean_particles_per_micelle"])
                    );
                }
                solver_rows.push(row);
            }
        }
    }
    let mut training = None;
    if a.train_batch > 0 {
        let net = micelle_sim::Model::load_cconv(&a.model)?;
        let (pos, _) = fluid(6000);
        // Three frames of a falling block: the loss value does not matter here.
        let shift = |dy: f32| {
            pos.iter()
                .map(|p| [p[0], p[1] - dy, p[2]])
                .collect::<Vec<_>>()
        };
        let file = micelle_core::GroundTruth {
            scene_id: "falling block".into(),
            pos: vec![pos.clone(), shift(0.002), shift(0.008)],
            vel: vec![vec![[0.0, -0.1, 0.0]; pos.len()]; 3],
            walls: micelle_core::Walls {
                pos: walls.clone(),
                normals,
            },
        };
        let cfg = micelle_learn::train::TrainConfig {
            iterations: 1000,
            batch: a.train_batch,
            ..Default::default()
        };
        let mut st = micelle_learn::train::TrainState::new(net);
        let t = Instant::now();
        st.iterate(std::slice::from_ref(&file), &cfg);
        let secs = t.elapsed().as_secs_f64();
        let per_hour = 3600.0 / secs;
        if !a.json {
            println!();
            println!(
                "training: {secs:.2} s per iteration of batch {} (6K particles, 2-step unroll, forward + backward + Adam) = {per_hour:.0} iterations/hour = {:.2} % of the paper's 50,000",
                a.train_batch,
                100.0 * per_hour / 50_000.0
            );
        }
        training = Some(
            json!({ "batch": a.train_batch, "particles": pos.len(), "seconds_per_iteration": secs, "iterations_per_hour": per_hour }),
        );
    }
    if a.json {
        print_json(&json!({
            "threads": threads,
            "rows": solver_rows,
            "neighbor_search": rows,
            "gemm_peak_gflops": peak,
            "training": training,
        }));
    }
    Ok(())
}
