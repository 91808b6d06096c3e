//! Stage timings on this machine, measured side by side in one run (the
//! library behind `micelle bench`): the fixed-radius neighbour search of one
//! CConv step — fluid→fluid (the search every fluid conv shares) and
//! walls→fluid (the obstacle conv) at the CConv radius in Box.obj — the DFSPH
//! ground-truth solver, the CConv network, the Micelle net with and without
//! NN-RK2, and one training iteration. Each function times one row; the rows are
//! typed, and every solver's stage breakdown is the [`Stages`] its solver fed,
//! printed as it comes.

use crate::SimError;
use crate::learned::{CConvSim, MicelleSim};
use crate::nn_rk2::{NnRk2, NnRk2Options};
use crate::simulator::{Simulator, State};
use micelle_core::neighbors::{NeighborList, NeighborSearch, SearchParams};
use micelle_core::random_scene::{self, RandomSceneParams};
use micelle_core::stages::Stages;
use micelle_core::{GroundTruth, Walls};
use micelle_learn::bf16::Precision;
use micelle_learn::cconv::cellwise;
use micelle_learn::cconv_net::CConvNet;
use micelle_learn::micelle_net::MicelleNet;
use micelle_learn::profile;
use micelle_learn::train::{TrainConfig, TrainState, Trainable};
use rand::SeedableRng;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

/// CConv search radius: half the filter extent 0.225 m, as f32 (docs/cconv_spec.md §1.1).
pub const CCONV_RADIUS: f32 = 0.5 * 0.225;

/// DFSPH time steps per 50 fps frame (1 ms steps).
const DFSPH_STEPS_PER_FRAME: f64 = 20.0;

/// Everything one `micelle bench` run measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// Rayon threads.
    pub threads: usize,
    /// Solver rows: DFSPH, then CConv and the Micelle net per size and precision.
    pub rows: Vec<SolverRow>,
    /// Neighbour-search rows per fluid size.
    pub neighbor_search: Vec<SearchRow>,
    /// f32 GEMM peak of the conv-sized product (when CConv rows ran).
    pub gemm_peak_gflops: Option<f64>,
    /// Training iterations of each architecture with their stage breakdown
    /// (when asked for).
    pub training: Vec<TrainingRow>,
    /// Surface reconstruction per fluid size.
    pub surface: Vec<SurfaceRow>,
    /// The conv op's two forms side by side (when asked for).
    pub conv_forms: Vec<ConvFormRow>,
}

/// One surface-reconstruction row: a frame meshed with the defaults of
/// `micelle surface`, on all threads.
#[derive(Clone, Debug, Serialize)]
pub struct SurfaceRow {
    /// Fluid particles.
    pub particles: usize,
    /// What the fluid is.
    pub fluid: &'static str,
    /// Median milliseconds per frame.
    pub ms_per_frame: f64,
    /// Triangles of the mesh.
    pub triangles: usize,
    /// Every edge shared by two triangles.
    pub closed: bool,
    /// Enclosed volume over the particles' N·(2r)³.
    pub volume_ratio: f64,
}

/// Times the surface reconstruction of `fluid` (multithreaded inside, as for a
/// single frame).
pub fn bench_surface(fluid: &Fluid, seconds: f64) -> Result<SurfaceRow, SimError> {
    let p = crate::surface::SurfaceParams::default();
    let mesh = crate::surface::reconstruct(&fluid.pos, &p, true)?;
    let ms = time_ms(seconds, || {
        let _ = crate::surface::reconstruct(&fluid.pos, &p, true);
    });
    let lattice = fluid.pos.len() as f64 * (2.0 * p.particle_radius as f64).powi(3);
    Ok(SurfaceRow {
        particles: fluid.pos.len(),
        fluid: fluid.kind,
        ms_per_frame: ms,
        triangles: mesh.triangles.len(),
        closed: mesh.edge_report().closed(),
        volume_ratio: mesh.volume() / lattice,
    })
}

/// One neighbour-search row (median milliseconds).
#[derive(Clone, Debug, Serialize)]
pub struct SearchRow {
    /// Fluid particles.
    pub particles: usize,
    /// Wall particles of Box.obj.
    pub wall_particles: usize,
    /// What the fluid is.
    pub fluid: &'static str,
    /// Fluid→fluid search.
    pub fluid_fluid_ms: f64,
    /// Walls→fluid search.
    pub walls_fluid_ms: f64,
    /// Both searches.
    pub total_ms: f64,
    /// Both searches on one thread.
    pub serial_total_ms: f64,
    /// Mean fluid neighbours per particle.
    pub mean_fluid_neighbors: f64,
    /// Mean wall neighbours per particle.
    pub mean_wall_neighbors: f64,
}

/// A solver row, tagged by `solver` in JSON.
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "solver", rename_all = "lowercase")]
pub enum SolverRow {
    /// The DFSPH ground-truth solver.
    Dfsph(DfsphRow),
    /// The PBF solver of the DamBreak data.
    Pbf(PbfRow),
    /// The CConv network.
    Cconv(CConvRow),
    /// The Micelle net.
    Micelle(MicelleRow),
    /// DPI-Nets, a Table 1 baseline.
    Dpi(DpiRow),
}

/// DPI-Nets on particles at rest.
#[derive(Clone, Debug, Serialize)]
pub struct DpiRow {
    /// Fluid particles.
    pub particles: usize,
    /// What the fluid is.
    pub fluid: &'static str,
    /// Relations of its graph (particle pairs, each particle with itself,
    /// and particle–wall).
    pub relations: usize,
    /// Milliseconds per frame (one step, graph included).
    pub ms_per_frame: f64,
}

/// Times DPI-Nets on `fluid` at rest in `walls` (mean of a few steps after
/// one warm-up, each from rest).
pub fn bench_dpi(net: &micelle_learn::dpi_net::DpiNet, walls: &Walls, fluid: &Fluid) -> DpiRow {
    use micelle_learn::dpi_net::WallPlanes;
    let planes = WallPlanes::of(walls);
    let rest = vec![[0.0f32; 3]; fluid.pos.len()];
    let relations = net.step(&fluid.pos, &rest, &planes).trace.graph.recv.len();
    let reps = if fluid.pos.len() > 50_000 { 1 } else { 3 };
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(net.step(&fluid.pos, &rest, &planes));
    }
    DpiRow {
        particles: fluid.pos.len(),
        fluid: fluid.kind,
        relations,
        ms_per_frame: t.elapsed().as_secs_f64() * 1e3 / reps as f64,
    }
}

/// DFSPH on a dam break.
#[derive(Clone, Debug, Serialize)]
pub struct DfsphRow {
    /// Always false (DFSPH has no NN-RK2).
    pub rk2: bool,
    /// Fluid particles.
    pub particles: usize,
    /// Milliseconds per 1 ms time step.
    pub ms_per_step: f64,
    /// Milliseconds per 50 fps frame (20 steps).
    pub ms_per_frame: f64,
    /// Mean pressure-solver iterations per step.
    pub mean_pressure_iterations: f64,
    /// Stage milliseconds per step.
    pub stages_ms_per_step: Stages,
    /// Stage milliseconds per frame.
    pub stages: Stages,
}

/// PBF on the same dam break as DFSPH's row (FleX units: the block and Box.obj
/// scaled by 1.1), DamBreak settings.
#[derive(Clone, Debug, Serialize)]
pub struct PbfRow {
    /// Always false.
    pub rk2: bool,
    /// Fluid particles.
    pub particles: usize,
    /// Milliseconds per FleX frame (1/60 s: `numSubsteps` substeps).
    pub ms_per_frame: f64,
    /// Milliseconds per simulated second, to set beside DFSPH's.
    pub ms_per_simulated_second: f64,
    /// Stage milliseconds per frame.
    pub stages: Stages,
}

/// The CConv network on particles at rest.
#[derive(Clone, Debug, Serialize)]
pub struct CConvRow {
    /// Its convolutions' basis: `cconv`, or a Table 1 baseline's in CConv's
    /// network (`micelle_learn::net_basis::NetBasis::name`).
    pub arch: &'static str,
    /// Always false.
    pub rk2: bool,
    /// GEMM arithmetic.
    pub precision: &'static str,
    /// Fluid particles.
    pub particles: usize,
    /// What the fluid is.
    pub fluid: &'static str,
    /// Milliseconds per frame (one network step).
    pub ms_per_frame: f64,
    /// Milliseconds per frame by stage (the network's: search_geometry, convs,
    /// dense, other).
    pub stages: Stages,
    /// Achieved GFLOP/s of the conv GEMMs.
    pub conv_gflops: f64,
}

/// The Micelle net rolled out from rest.
#[derive(Clone, Debug, Serialize)]
pub struct MicelleRow {
    /// `micelle`, `micelle+rk2`, `micelle+rk2+relax2` (the JSON's `solver` is
    /// the row's kind, `micelle`).
    pub label: String,
    /// NN-RK2 (every other frame without a network call).
    pub rk2: bool,
    /// Passes of pressure relaxation on each frame without a call.
    pub relax_passes: usize,
    /// GEMM arithmetic.
    pub precision: &'static str,
    /// Fluid particles.
    pub particles: usize,
    /// What the fluid is.
    pub fluid: &'static str,
    /// The weights timed.
    pub weights: String,
    /// Milliseconds per frame.
    pub ms_per_frame: f64,
    /// Frames timed.
    pub timed_frames: f64,
    /// Milliseconds per frame by stage (the network's: gridding,
    /// search_geometry, network with its obstacle conv and M-CConv layers; and
    /// `relax`, the pressure relaxation of the frames without a call, where
    /// relaxed: [`crate::relax`]).
    pub stages: Stages,
    /// Micelles of the last network call.
    pub micelles: usize,
    /// Mean particles per micelle of the last call.
    pub mean_particles_per_micelle: f64,
    /// Micelles per depth of the last call.
    pub depth_histogram: Vec<usize>,
}

/// Training iterations of one architecture, timed by stage
/// (`micelle_learn::profile`).
#[derive(Clone, Debug, Serialize)]
pub struct TrainingRow {
    /// `cconv` or `micelle`.
    pub arch: &'static str,
    /// Arithmetic of the conv GEMMs.
    pub precision: Precision,
    /// Samples per iteration.
    pub batch: usize,
    /// Mean fluid particles per sample.
    pub particles: usize,
    /// Where the samples come from.
    pub data: String,
    /// Iterations timed (after one untimed).
    pub iterations: usize,
    /// Seconds per iteration.
    pub seconds_per_iteration: f64,
    /// Iterations per hour.
    pub iterations_per_hour: f64,
    /// Thread-seconds per iteration: the samples' (which run side by side)
    /// and the optimizer's.
    pub thread_seconds_per_iteration: f64,
    /// Thread-seconds per iteration of each stage; `other` is the rest of the
    /// samples' time (activations, concatenation, integration, gradient
    /// bookkeeping).
    pub stages: BTreeMap<&'static str, f64>,
}

/// Box.obj and its wall particles as DeepLagrangianFluids samples them (seed 0).
pub fn box_walls() -> Walls {
    let container = micelle_core::mesh::builtin("Box.obj").expect("built-in Box.obj");
    let points = micelle_core::sampling::dlf_wall_particles(
        &container,
        micelle_core::PARTICLE_RADIUS as f64,
        &mut rand_pcg::Pcg64::seed_from_u64(0),
    );
    Walls {
        pos: points.pos,
        normals: points.normals,
    }
}

/// The fluid a bench row times.
#[derive(Clone, Debug)]
pub struct Fluid {
    /// Particle positions (at rest).
    pub pos: Vec<[f32; 3]>,
    /// What it is.
    pub kind: &'static str,
}

/// Fluid for `n` particles: a random 6K-box-style scene where one exists (up to
/// 6000), else a dam-break block on the 2r lattice filling the box from the floor.
pub fn fluid(n: usize) -> Fluid {
    if n <= 6000 {
        let params = RandomSceneParams {
            particles: n,
            ..RandomSceneParams::default()
        };
        if let Ok(s) = random_scene::generate(1, &params) {
            return Fluid {
                pos: s.pos,
                kind: "random 6K-box scene, seed 1",
            };
        }
    }
    let per_axis = 38;
    Fluid {
        pos: lattice_block(n, per_axis, [-0.925, 0.05, -0.925]),
        kind: "dam-break block on the 2r lattice",
    }
}

/// The fluids of one bench run by particle count, each made once (a random
/// scene takes about a second to make, and every row of a size times it).
#[derive(Debug, Default)]
pub struct Fluids(std::collections::HashMap<usize, Fluid>);

impl Fluids {
    /// The fluid of `n` particles.
    pub fn get(&mut self, n: usize) -> &Fluid {
        self.0.entry(n).or_insert_with(|| fluid(n))
    }
}

/// `n` particles on the 2r lattice, `side` per horizontal axis, filled from
/// `corner` up (x fastest, then z, then y).
fn lattice_block(n: usize, side: usize, corner: [f32; 3]) -> Vec<[f32; 3]> {
    let d = 2.0 * micelle_core::PARTICLE_RADIUS;
    (0..n)
        .map(|i| {
            let (x, z, y) = (i % side, (i / side) % side, i / (side * side));
            [
                corner[0] + x as f32 * d,
                corner[1] + y as f32 * d,
                corner[2] + z as f32 * d,
            ]
        })
        .collect()
}

/// A compact block of `n` particles on the 2r lattice standing on the floor of
/// Box.obj (a dam break: every stage of the solver is busy from the first step).
fn dam_block(n: usize) -> Vec<[f32; 3]> {
    let d = 2.0 * micelle_core::PARTICLE_RADIUS;
    let side = ((n as f64 / 0.75).cbrt().ceil() as usize).clamp(1, 38);
    let half = -0.5 * side as f32 * d;
    lattice_block(n, side, [half, 0.1, half])
}

/// Median wall-clock milliseconds of `f` over repetitions filling `seconds`
/// (at least 5, at most 200, after one warm-up call).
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

/// Times both neighbour searches of one CConv step for `n` fluid particles in
/// `walls`, on all threads and on one.
pub fn bench_search(walls: &Walls, fluid: &Fluid, seconds: f64) -> Result<SearchRow, SimError> {
    let (pos, n) = (&fluid.pos, fluid.pos.len());
    let mut ws = NeighborSearch::default();
    let mut fl = NeighborList::default();
    let mut ob = NeighborList::default();
    let params = SearchParams::new(CCONV_RADIUS);
    let ff = time_ms(seconds / 2.0, || ws.search_into(pos, pos, params, &mut fl));
    let wf = time_ms(seconds / 2.0, || {
        ws.search_into(&walls.pos, pos, params, &mut ob)
    });
    let serial_pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let serial = serial_pool.install(|| {
        time_ms(seconds / 2.0, || {
            ws.search_into(pos, pos, params, &mut fl);
            ws.search_into(&walls.pos, pos, params, &mut ob);
        })
    });
    Ok(SearchRow {
        particles: n,
        wall_particles: walls.len(),
        fluid: fluid.kind,
        fluid_fluid_ms: ff,
        walls_fluid_ms: wf,
        total_ms: ff + wf,
        serial_total_ms: serial,
        mean_fluid_neighbors: fl.mean_count(),
        mean_wall_neighbors: ob.mean_count(),
    })
}

/// Times DFSPH on a dam break of `n` particles in Box.obj: 20 warm-up steps,
/// then `steps`.
pub fn bench_dfsph(n: usize, steps: usize) -> Result<DfsphRow, SimError> {
    let container = micelle_core::mesh::builtin("Box.obj").expect("built-in Box.obj");
    let x = dam_block(n);
    let v = vec![[0.0f32; 3]; x.len()];
    let mut s =
        micelle_dfsph::DfsphSolver::new(&container, x, v, micelle_dfsph::DfsphParams::default(), 0);
    for _ in 0..20 {
        s.step()?;
    }
    s.times = Default::default();
    let steps = steps.max(1);
    let t = Instant::now();
    let mut iters = 0usize;
    for _ in 0..steps {
        iters += s.step()?.pressure_iterations;
    }
    let ms_step = t.elapsed().as_secs_f64() * 1e3 / steps as f64;
    let per_step = s.times.scaled(1e3 / steps as f64);
    Ok(DfsphRow {
        rk2: false,
        particles: n,
        ms_per_step: ms_step,
        ms_per_frame: DFSPH_STEPS_PER_FRAME * ms_step,
        mean_pressure_iterations: iters as f64 / steps as f64,
        stages: per_step.scaled(DFSPH_STEPS_PER_FRAME),
        stages_ms_per_step: per_step,
    })
}

/// Times PBF on the dam break of [`bench_dfsph`] (`n` particles in Box.obj,
/// both scaled to FleX units): 10 warm-up frames, then `frames`.
pub fn bench_pbf(n: usize, frames: usize) -> Result<PbfRow, SimError> {
    use crate::pbf::{FLEX_FPS, FLEX_UNIT};
    let (lo, hi) = micelle_core::mesh::builtin("Box.obj")
        .expect("built-in Box.obj")
        .bounds();
    let s = FLEX_UNIT as f64;
    let planes =
        micelle_pbf::Plane::open_box(lo.map(|c| (c * s) as f32), hi.map(|c| (c * s) as f32));
    let x = crate::pbf::to_flex(&dam_block(n));
    let v = vec![[0.0f32; 3]; x.len()];
    let params = micelle_pbf::PbfParams::default();
    let mut solver = micelle_pbf::PbfSolver::new(x, v, planes, params)?;
    let dt = (1.0 / FLEX_FPS) as f32;
    for _ in 0..10 {
        solver.frame(dt)?;
    }
    solver.times = Default::default();
    let frames = frames.max(1);
    let t = Instant::now();
    for _ in 0..frames {
        solver.frame(dt)?;
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / frames as f64;
    Ok(PbfRow {
        rk2: false,
        particles: n,
        ms_per_frame: ms,
        ms_per_simulated_second: ms * FLEX_FPS,
        stages: solver.times.scaled(1e3 / frames as f64),
    })
}

/// FLOPs of the five convolution GEMMs of one CConv step with `n` fluid
/// particles and `cells` kernel cells (2·n·cells·cin·cout each).
fn cconv_gemm_flops(n: usize, cells: usize) -> f64 {
    [(4, 32), (3, 32), (96, 64), (64, 64), (64, 3)]
        .iter()
        .map(|&(ci, co)| 2.0 * n as f64 * cells as f64 * ci as f64 * co as f64)
        .sum()
}

/// Achieved GFLOP/s of the conv-sized GEMM (6000 × 6144 · 6144 × 64) on all
/// threads: the peak the conv kernels can reach on this machine.
pub fn gemm_peak_gflops() -> f64 {
    let (m, k, n) = (6000usize, 6144usize, 64usize);
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0f32; m * n];
    let rows = m.div_ceil(rayon::current_num_threads().max(1));
    let run = |c: &mut Vec<f32>| {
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

/// Times the CConv network on `n` particles at rest in `walls` (mean of a few
/// steps after one warm-up).
pub fn bench_cconv(net: &CConvNet, walls: &Walls, fluid: &Fluid) -> Result<CConvRow, SimError> {
    let (pos, n) = (&fluid.pos, fluid.pos.len());
    let at_rest = || State::new(pos.clone(), vec![[0.0f32; 3]; pos.len()]);
    let mut sim = CConvSim::new(net.clone(), walls);
    sim.step(&mut at_rest())?;
    let reps = if n > 50_000 { 2 } else { 5 };
    let before = sim.stages().clone();
    let mut t = std::time::Duration::ZERO;
    for _ in 0..reps {
        // Every repetition times the same step: from rest.
        let mut state = at_rest();
        let t0 = Instant::now();
        sim.step(&mut state)?;
        t += t0.elapsed();
    }
    let st = sim.stages().since(&before);
    let ms = t.as_secs_f64() * 1e3 / reps as f64;
    let cells: usize = net.conv0_fluid.size.iter().product();
    Ok(CConvRow {
        arch: net.basis.name(),
        rk2: false,
        precision: net.precision.name(),
        particles: n,
        fluid: fluid.kind,
        ms_per_frame: ms,
        stages: st.scaled(1e3 / reps as f64),
        conv_gflops: cconv_gemm_flops(n, cells) / (st.get("convs") / reps as f64) / 1e9,
    })
}

/// Times a Micelle-net rollout of `n` particles at rest in `walls`, as
/// `simulate` runs it, without and with NN-RK2, and with NN-RK2 relaxed
/// ([`BENCH_RELAX_PASSES`] passes): the first frame gridded by
/// velocity entropy, later frames by the predicted scales. Frames 2..12 are
/// timed and the rollout restarted from rest until `seconds` have passed (at
/// least 3 times), so that every run times the same states. Stages are per
/// frame; micelle statistics of the last call.
pub fn bench_micelle(
    net: &MicelleNet,
    weights: &str,
    walls: &Walls,
    fluid: &Fluid,
    seconds: f64,
) -> Result<[MicelleRow; 3], SimError> {
    let (pos, n) = (&fluid.pos, fluid.pos.len());
    let (frames, min_runs) = if n > 50_000 { (4, 1) } else { (10, 3) };
    let rows = [(false, 0), (true, 0), (true, BENCH_RELAX_PASSES)].map(
        |(rk2, passes)| -> Result<MicelleRow, SimError> {
            let options = NnRk2Options {
                rk2,
                ..NnRk2Options::default()
            };
            let mut sim =
                MicelleSim::new(NnRk2::new(net.clone(), options), walls).relaxed(passes, walls);
            let mut st = Stages::default();
            let (mut timed, mut runs) = (0.0, 0);
            while runs < min_runs || timed < seconds {
                sim.restart();
                let mut state = State::new(pos.clone(), vec![[0.0f32; 3]; pos.len()]);
                for _ in 0..2 {
                    sim.step(&mut state)?;
                }
                let before = sim.stages().clone();
                let t = Instant::now();
                for _ in 0..frames {
                    sim.step(&mut state)?;
                }
                timed += t.elapsed().as_secs_f64();
                st += &sim.stages().since(&before);
                runs += 1;
            }
            let timed_frames = (frames * runs) as f64;
            let per = |x: f64| 1e3 * x / timed_frames;
            let m = sim.last_micelles();
            Ok(MicelleRow {
                label: match (rk2, passes) {
                    (false, _) => "micelle".to_owned(),
                    (true, 0) => "micelle+rk2".to_owned(),
                    (true, p) => format!("micelle+rk2+relax{p}"),
                },
                rk2,
                relax_passes: passes,
                precision: net.precision.name(),
                particles: n,
                fluid: fluid.kind,
                weights: weights.to_owned(),
                ms_per_frame: per(timed),
                timed_frames,
                stages: st.scaled(1e3 / timed_frames),
                micelles: m.len(),
                mean_particles_per_micelle: m.mean_size(),
                depth_histogram: m.depth_histogram(),
            })
        },
    );
    let [a, b, c] = rows;
    Ok([a?, b?, c?])
}

/// Passes of the relaxed NN-RK2 row of [`bench_micelle`].
pub const BENCH_RELAX_PASSES: usize = 2;

/// Three frames of a block of 6K particles falling in `walls`: training data
/// for timing when no data set is given (the loss value does not matter).
pub fn falling_block(walls: &Walls, fluid: &Fluid) -> GroundTruth {
    let pos = &fluid.pos;
    let shift = |dy: f32| {
        pos.iter()
            .map(|p| [p[0], p[1] - dy, p[2]])
            .collect::<Vec<_>>()
    };
    GroundTruth {
        scene_id: "falling block".into(),
        pos: vec![pos.clone(), shift(0.002), shift(0.008)],
        vel: vec![vec![[0.0, -0.1, 0.0]; pos.len()]; 3],
        walls: walls.clone(),
    }
}

/// Times `iterations` training iterations of `net` (after one untimed) with
/// `batch` samples from `files` (two-step unroll, forward + backward + Adam),
/// its conv GEMMs in `precision`, stage by stage.
pub fn bench_training<M: Trainable>(
    net: M,
    files: &[GroundTruth],
    data: &str,
    batch: usize,
    iterations: usize,
    precision: Precision,
) -> TrainingRow {
    let cfg = TrainConfig {
        iterations: 1000,
        batch,
        precision,
        ..Default::default()
    };
    let mut st = TrainState::new(net);
    st.iterate(files, &cfg);
    let iterations = iterations.max(1);
    profile::start();
    let t = Instant::now();
    for _ in 0..iterations {
        st.iterate(files, &cfg);
    }
    let secs = t.elapsed().as_secs_f64() / iterations as f64;
    let totals = profile::stop();
    let mut stages: BTreeMap<&'static str, f64> = profile::ALL
        .iter()
        .map(|&s| (s.name(), totals.get(s) / iterations as f64))
        .collect();
    let optimizer = totals.get(profile::Stage::Optimizer);
    let thread_seconds = (totals.tasks + optimizer) / iterations as f64;
    stages.insert(
        "other",
        ((totals.tasks - (totals.sum() - optimizer)) / iterations as f64).max(0.0),
    );
    let particles = files
        .iter()
        .map(|f| f.pos.first().map_or(0, Vec::len))
        .sum::<usize>()
        / files.len().max(1);
    TrainingRow {
        arch: M::ARCH,
        precision,
        batch,
        particles,
        data: data.to_owned(),
        iterations,
        seconds_per_iteration: secs,
        iterations_per_hour: 3600.0 / secs,
        thread_seconds_per_iteration: thread_seconds,
        stages,
    }
}

/// One conv timed in both forms (`micelle bench --conv-forms`).
#[derive(Clone, Debug, Serialize)]
pub struct ConvFormRow {
    /// `mcconv` (micelles of a velocity-entropy gridding) or `particle`.
    pub kind: &'static str,
    /// Output points (micelles, or particles).
    pub outputs: usize,
    /// Share of (output point, cell) pairs with entries.
    pub fill: f64,
    /// Input and output channels.
    pub channels: (usize, usize),
    /// Median milliseconds of a forward, [columns, cell-major].
    pub forward_ms: [f64; 2],
    /// The same of a backward with the input gradient.
    pub backward_ms: [f64; 2],
    /// The form the op picks for it (`backward cell-major`: the forward in columns).
    pub picked: &'static str,
}

/// Both forms of the conv op (docs/training/speed.md, "Cell-major micelle
/// convolutions") on a jittered 18³ lattice of fluid: its M-CConvs for six
/// griddings from fine (two particles a micelle) to coarse, and its particle
/// conv at four spacings from a pool (0.05 m) to a splash (0.08 m), each at 96 → 64
/// and 64 → 64 channels, each pass timed over `seconds`.
pub fn bench_conv_forms(seconds: f64) -> Vec<ConvFormRow> {
    use micelle_core::gridding::{GriddingParams, Root, grid_by_velocity_entropy};
    use micelle_learn::cconv::{
        ConvConfig, ConvGeometry, ConvWeights, Radius, conv_backward, conv_forward,
    };
    use micelle_learn::mcconv::MCConvGeometry;
    use rand::Rng;
    let lattice = |h: f32| -> Vec<[f32; 3]> {
        (0..18 * 18 * 18)
            .map(|i| {
                let t = i as f32;
                let (a, b, c) = ((i % 18) as f32, (i / 18 % 18) as f32, (i / 324) as f32);
                let j = 0.003;
                [
                    a * h + j * t.sin(),
                    b * h + j * (1.3 * t).cos(),
                    c * h + j * (0.7 * t).sin(),
                ]
            })
            .collect()
    };
    let cfg = ConvConfig::default();
    let mut geoms: Vec<(&'static str, ConvGeometry)> = Vec::new();
    let pos = lattice(0.05);
    let vel: Vec<[f32; 3]> = pos
        .iter()
        .map(|p| {
            [
                2.0 * (9.0 * p[1]).sin(),
                2.0 * (7.0 * p[0]).cos(),
                (11.0 * p[2]).sin(),
            ]
        })
        .collect();
    for (min_pts, max_pts, delta) in [
        (2, 8, 0.05),
        (4, 16, 0.1),
        (8, 32, 0.2),
        (16, 100, 0.5),
        (16, 100, 5.0),
        (32, 200, 50.0),
    ] {
        let params = GriddingParams {
            min_pts,
            max_pts,
            delta,
            ..GriddingParams::default()
        };
        let m = grid_by_velocity_entropy(&pos, &vel, &params, Root::Fluid);
        geoms.push(("mcconv", MCConvGeometry::build(&pos, &m, &cfg).conv));
    }
    for h in [0.05, 0.06, 0.07, 0.08] {
        let p = lattice(h);
        geoms.push((
            "particle",
            ConvGeometry::build(&p, &p, Radius::Fixed(CCONV_RADIUS), &cfg),
        ));
    }
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let mut values =
        |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let mut rows = Vec::new();
    for (kind, g) in &geoms {
        for (cin, cout) in [(96, 64), (64, 64)] {
            let feats = values(g.n_in * cin);
            let kernel: Vec<f32> = values(g.cells * cin * cout)
                .iter()
                .map(|k| 0.1 * k)
                .collect();
            let (bias, up) = (values(cout), values(g.n_out() * cout));
            let mut out = vec![0f32; g.n_out() * cout];
            let (mut forward_ms, mut backward_ms) = ([0.0; 2], [0.0; 2]);
            for (k, cell_major) in [false, true].into_iter().enumerate() {
                let f = cellwise::in_form(g, cell_major);
                forward_ms[k] = time_ms(seconds, || {
                    conv_forward(
                        &f,
                        &feats,
                        ConvWeights::new(&kernel, &bias, cin, cout),
                        &mut out,
                        Precision::F32,
                    )
                });
                backward_ms[k] = time_ms(seconds, || {
                    let grads = conv_backward(
                        &f,
                        &feats,
                        ConvWeights::new(&kernel, &[], cin, cout),
                        &up,
                        true,
                        Precision::F32,
                    );
                    std::hint::black_box(grads);
                });
            }
            rows.push(ConvFormRow {
                kind,
                outputs: g.n_out(),
                fill: g.fill(),
                channels: (cin, cout),
                forward_ms,
                backward_ms,
                picked: match cellwise::picks_cell_major(g, cin) {
                    (true, _) => "cell-major",
                    (false, true) => "backward cell-major",
                    (false, false) => "columns",
                },
            });
        }
    }
    rows
}

/// Each (size, precision) pair the learned solvers are timed at.
pub fn learned_runs(sizes: &[usize], precisions: &[Precision]) -> Vec<(usize, Precision)> {
    sizes
        .iter()
        .flat_map(|&n| precisions.iter().map(move |&p| (n, p)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dam_block_stands_on_the_floor_inside_the_box() {
        let b = dam_block(1000);
        assert_eq!(b.len(), 1000);
        let lo = b.iter().map(|p| p[1]).fold(f32::INFINITY, f32::min);
        assert!((lo - 0.1).abs() < 1e-6);
        assert!(b.iter().all(|p| p[0].abs() < 1.0 && p[2].abs() < 1.0));
    }

    #[test]
    fn pbf_row_times_frames_of_its_four_stages() {
        let row = bench_pbf(300, 2).unwrap();
        assert!(row.ms_per_frame > 0.0);
        assert!((row.ms_per_simulated_second - 60.0 * row.ms_per_frame).abs() < 1e-9);
        let json = serde_json::to_value(SolverRow::Pbf(row)).unwrap();
        assert_eq!(json["solver"], "pbf");
        for stage in ["predict", "neighbours", "density", "velocity"] {
            assert!(json["stages"][stage].is_f64(), "{stage}");
        }
    }

    #[test]
    fn dfsph_row_stages_per_frame_are_twenty_steps() {
        let row = bench_dfsph(200, 2).unwrap();
        for (k, ms) in row.stages.iter() {
            assert!((ms - 20.0 * row.stages_ms_per_step.get(k)).abs() < 1e-9);
        }
        let json = serde_json::to_value(SolverRow::Dfsph(row)).unwrap();
        assert_eq!(json["solver"], "dfsph");
        assert!(json["stages"]["viscosity"].is_f64());
    }
}
