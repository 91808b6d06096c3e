//! `micelle`: learned Lagrangian fluid simulation with dynamic multi-scale gridding.
//! Every command prints a human summary, or one JSON object with `--json`, and exits
//! non-zero with a one-line cause on bad input.

mod commands;
mod progress;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// mimalloc, not the system allocator: every learned step allocates its conv
/// geometry and activations afresh (about 30 MB for CConv at 6K particles), and
/// glibc hands them back to the kernel between steps, so each step paid some
/// 8,000 page faults to get them again; mimalloc keeps the pages for reuse
/// (docs/bench_allocator.txt).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "micelle",
    version,
    about = "Learned Lagrangian fluids with dynamic multi-scale gridding (Liu et al., AAAI 2023)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Largest payload a record may inflate to, in bytes (default 4 GiB, or
    /// MICELLE_MAX_RECORD_BYTES): larger records are refused before the memory is taken
    #[arg(long, global = true)]
    max_record_bytes: Option<u64>,
    /// Most lattice points a scene's fluid body may be sampled from (default 200 million)
    #[arg(long, global = true)]
    max_lattice_points: Option<usize>,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: the default box scene, written and pictured under out/demo/
    Demo(commands::demo::Args),
    /// Build a scene's initial state (a scene file or a random 6K-box seed) and write it
    Scene(commands::scene::Args),
    /// Make ground truth: random 6K-box scenes simulated with DFSPH, as records (train/, valid/)
    Generate(commands::generate::Args),
    /// A student model's own states on the training scenes, labelled by a teacher model (on-policy data for train --extra-data)
    Onpolicy(commands::onpolicy::Args),
    /// Roll out a scene with a solver (dfsph, cconv, micelle [--rk2]) and write its frames
    Simulate(commands::simulate::Args),
    /// Train a learned simulator (cconv or micelle) on ground-truth records; checkpoints and resumes
    Train(commands::train::Args),
    /// Evaluate a learned model on ground truth: n+1, n+2, whole-sequence errors, speed
    Eval(commands::eval::Args),
    /// Compare a rollout with a reference, frame by frame (distance, centre of mass, energy, height, compression, escapes)
    Compare(commands::compare::Args),
    /// Convert a rollout (records or .ply frames) to per-frame ply/vtk/bgeo files or records
    Export(commands::export::Args),
    /// Render a rollout (records or .ply frames) to PNG frames or an animated GIF
    Render(commands::render::Args),
    /// Mesh a rollout's fluid surface per frame (splashsurf): OBJ or PLY files and a ParaView .series
    Surface(commands::surface::Args),
    /// The simulators live in a browser: a page on 127.0.0.1 with the fluid to tilt, shake, fill and stir
    Serve(commands::serve::Args),
    /// Check the CConv op and network against golden vectors (Open3D + published weights)
    CheckReference(commands::check_reference::Args),
    /// Time the pipeline's stages on this machine: neighbour search, DFSPH, CConv, Micelle net, training
    Bench(commands::bench::Args),
    /// A data set's velocity-entropy depth labels and micelle sizes, calm frames apart from moving ones
    GridStats(commands::grid_stats::Args),
    /// A Micelle net's error and speed against its inference gridding settings (paper Figure 5)
    Sweep(commands::sweep::Args),
    /// Plot the loss logs of training runs side by side in one PNG
    PlotLoss(commands::plot_loss::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(n) = cli.max_record_bytes {
        micelle_io::record::set_max_record_bytes(n);
    }
    if let Some(n) = cli.max_lattice_points {
        micelle_core::sampling::set_max_lattice_points(n);
    }
    let result = match cli.command {
        Command::Demo(a) => commands::demo::run(a),
        Command::Scene(a) => commands::scene::run(a),
        Command::Generate(a) => commands::generate::run(a),
        Command::Onpolicy(a) => commands::onpolicy::run(a),
        Command::Simulate(a) => commands::simulate::run(a),
        Command::Train(a) => commands::train::run(a),
        Command::Eval(a) => commands::eval::run(a),
        Command::Compare(a) => commands::compare::run(a),
        Command::Export(a) => commands::export::run(a),
        Command::Render(a) => commands::render::run(a),
        Command::Surface(a) => commands::surface::run(a),
        Command::Serve(a) => commands::serve::run(a),
        Command::PlotLoss(a) => commands::plot_loss::run(a),
        Command::CheckReference(a) => commands::check_reference::run(a),
        Command::Bench(a) => commands::bench::run(a),
        Command::Sweep(a) => commands::sweep::run(a),
        Command::GridStats(a) => commands::grid_stats::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the chain of causes joined, newlines flattened.
            let msg = format!("{e:#}").replace('\n', " ");
            eprintln!("error: {msg}");
            ExitCode::FAILURE
        }
    }
}
