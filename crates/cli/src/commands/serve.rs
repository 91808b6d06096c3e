//! `micelle serve`: the simulators live in a browser. Serves one page on
//! 127.0.0.1 and streams frames over a WebSocket while the chosen solver steps;
//! the page tilts, shakes, fills and stirs the fluid (docs/serve.md).

use super::{Rk2Arg, print_json};
use anyhow::{Context, Result, bail};
use micelle_learn::micelle_net::Rk2Form;
use micelle_serve::{Access, Limits, ServeConfig, Server};
use micelle_sim::SolverKind;
use micelle_sim::interactive::LiveConfig;
use micelle_sim::{LearnedOptions, Model};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(clap::Args)]
pub struct Args {
    /// Model files (a Micelle net and/or a CConv network; default
    /// models/micelle-6k.safetensors and models/cconv-dlf.safetensors, for
    /// --scene dambreak models/micelle-dambreak.safetensors and
    /// models/cconv-dambreak.safetensors)
    #[arg(long)]
    model: Vec<PathBuf>,
    #[command(flatten)]
    source: super::SceneArgs,
    /// The solver at the start (the page switches)
    #[arg(long, value_parser = super::solver_parser(), default_value = "micelle")]
    solver: SolverKind,
    /// Port on 127.0.0.1 (0: any free port, printed)
    #[arg(long, default_value_t = 8080)]
    port: u16,
    /// Frames per second the simulation is held to (50: real time; 0: as fast as it steps)
    #[arg(long, default_value_t = 50.0)]
    fps: f64,
    /// The Micelle net without NN-RK2 (one network call per frame)
    #[arg(long)]
    no_rk2: bool,
    /// NN-RK2's frame between network calls [default: paper; a bundled model
    /// corrects its own]
    #[arg(long, value_enum, conflicts_with = "no_rk2")]
    rk2_form: Option<Rk2Arg>,
    /// Project the learned solvers' particles back into the box after every frame
    #[arg(long)]
    project: bool,
    /// Arithmetic of the conv layers [default: bf16 where the CPU has AMX, else f32]
    #[arg(long)]
    precision: Option<micelle_learn::bf16::Precision>,
    /// Most fluid particles that dropping fluid may bring the scene to
    #[arg(long, default_value_t = 30_000)]
    max_particles: usize,
    /// Let any program on this machine in without the token printed at start
    /// (browsers still only from the server's own page)
    #[arg(long)]
    no_token: bool,
    /// Connections open at once (pages, scripts, viewers); more are answered 503
    #[arg(long, default_value_t = Limits::default().max_connections)]
    max_connections: usize,
    /// Largest message a viewer may send, finished or not (bytes)
    #[arg(long, default_value_t = Limits::default().max_message_bytes)]
    max_message_bytes: usize,
    /// Commands one connection may have waiting; more are answered "busy"
    #[arg(long, default_value_t = Limits::default().max_queued)]
    max_queued_commands: usize,
    /// Longest the simulation spends on commands between two frames (ms)
    #[arg(long, default_value_t = Limits::default().command_budget.as_secs_f64() * 1e3)]
    command_budget_ms: f64,
    /// Print the start and the end as JSON lines
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    if !(a.fps.is_finite() && a.fps >= 0.0) {
        bail!("--fps must be 0 or positive");
    }
    if !(a.command_budget_ms.is_finite() && a.command_budget_ms >= 0.0) {
        bail!("--command-budget-ms must be 0 or positive");
    }
    // A command is a few hundred bytes; under 256 not even the page's own fit.
    if a.max_connections == 0 || a.max_queued_commands == 0 || a.max_message_bytes < 256 {
        bail!(
            "--max-connections and --max-queued-commands must be at least 1, --max-message-bytes at least 256"
        );
    }
    let limits = Limits {
        max_connections: a.max_connections,
        max_message_bytes: a.max_message_bytes,
        max_queued: a.max_queued_commands,
        command_budget: std::time::Duration::from_secs_f64(a.command_budget_ms / 1e3),
    };
    let start = a.source.start()?;
    // A bundled Micelle net makes its skipped frame in its own form.
    let form_given = a.rk2_form.map(|f| ("--rk2-form", f.into()));
    let (mut micelle, mut cconv) = (None, None);
    for path in &a.model {
        match Model::load(path)? {
            m @ Model::Micelle(_) if micelle.is_none() => {
                micelle_sim::model::check_bundle_form(&m, path, form_given)?;
                micelle = Some(m)
            }
            m @ Model::Cconv(_) if cconv.is_none() => cconv = Some(m),
            _ => bail!(
                "{}: a second model of the same architecture",
                path.display()
            ),
        }
    }
    // The shipped models fill what --model left open; a missing one only takes
    // its solver off the page.
    let shipped = |path: &Path| -> Result<Option<Model>> {
        let p = micelle_sim::model::resolve(path);
        if !p.is_file() {
            return Ok(None);
        }
        let m = Model::load(&p).with_context(|| format!("{}: the shipped model", p.display()))?;
        micelle_sim::model::check_bundle_form(&m, &p, form_given)?;
        Ok(Some(m))
    };
    // The scene's shipped models: the DamBreak's for `--scene dambreak`.
    let of_scene = |kind: SolverKind| {
        kind.shipped_model(&start)
            .expect("a learned solver ships a model")
    };
    if micelle.is_none() {
        micelle = shipped(of_scene(SolverKind::Micelle))?;
    }
    if cconv.is_none() {
        cconv = shipped(of_scene(SolverKind::Cconv))?;
    }
    let solver = a.solver;
    let options = LearnedOptions {
        rk2: !a.no_rk2,
        rk2_form: a.rk2_form.map_or(Rk2Form::Paper, Into::into),
        project: a.project,
        precision: a
            .precision
            .unwrap_or_else(micelle_learn::bf16::Precision::fastest),
        ..LearnedOptions::default()
    };
    let particles = start.state.len();
    let scene = start.scene_id.clone();
    let live = LiveConfig {
        start,
        micelle,
        cconv,
        options,
        max_particles: a.max_particles,
    };
    let access = if a.no_token {
        Access::Open
    } else {
        Access::Token
    };
    let server = Server::bind(a.port, access)?;
    let addr = server.local_addr()?;
    let stop = Arc::new(AtomicBool::new(false));
    let on_signal = Arc::clone(&stop);
    ctrlc::set_handler(move || on_signal.store(true, Ordering::SeqCst))
        .context("cannot catch Ctrl-C")?;
    let url = server.url();
    if a.json {
        print_json(
            &serde_json::json!({"url": url, "port": addr.port(), "token": server.token(), "scene": scene, "particles": particles, "solver": solver.name(), "precision": options.precision.name()}),
        );
    } else {
        println!(
            "micelle serve: {url} ({scene}, {particles} particles, {}{}, {} convs; Ctrl-C stops)",
            solver.name(),
            if solver == SolverKind::Micelle && options.rk2 {
                "+rk2"
            } else {
                ""
            },
            options.precision.name()
        );
    }
    std::io::stdout().flush()?;
    let summary = server.run(
        ServeConfig {
            live,
            solver,
            fps: a.fps,
            limits,
        },
        stop,
        &|line| eprintln!("micelle serve: {line}"),
    )?;
    if a.json {
        print_json(&summary);
    } else {
        println!(
            "micelle serve: stopped after {} frames, {} commands, {} viewers ({} requests and {} connections refused)",
            summary.frames,
            summary.commands,
            summary.viewers,
            summary.refused_requests,
            summary.refused_connections
        );
    }
    Ok(())
}
