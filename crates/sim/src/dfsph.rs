//! DFSPH (the ground-truth solver, crate `micelle-dfsph`) as a [`Simulator`]:
//! each output frame is `round(frame_dt / dt)` fixed steps, or adaptive (CFL)
//! steps up to the frame's time, with iteration and density-error statistics.

use crate::obstacle::Obstacle;
use crate::rollout::Progress;
use crate::simulator::{SolverReport, State};
use crate::start::Start;
use crate::{SimError, Simulator};
use micelle_dfsph::boundary::AkinciBoundary;
use micelle_dfsph::{DfsphParams, DfsphSolver, StepStats};
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::Instant;

/// Settings of a DFSPH rollout besides the solver's own.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DfsphRun {
    /// Solver parameters.
    pub params: DfsphParams,
    /// Output frame rate (1/s).
    pub fps: f64,
    /// Wall sampling seed.
    pub seed: u64,
}

impl Default for DfsphRun {
    fn default() -> Self {
        DfsphRun {
            params: DfsphParams::default(),
            fps: micelle_core::FRAME_RATE,
            seed: 0,
        }
    }
}

/// One output frame of a DFSPH rollout.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DfsphFrame {
    /// Frame index.
    pub frame: usize,
    /// Solver steps of the frame.
    pub steps: usize,
    /// Wall-clock seconds of the frame.
    pub wall_s: f64,
    /// Pressure iterations of the frame's last step.
    pub last_pressure_iterations: usize,
    /// Density error after the frame's last step (%).
    pub last_density_error_percent: f32,
}

/// What a DFSPH rollout did.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct DfsphReport {
    /// The solver's wall (boundary) particles.
    pub solver_wall_particles: usize,
    /// Solver steps.
    pub steps: usize,
    /// Seconds to set the solver up (wall sampling).
    pub init_s: f64,
    /// Mean pressure (density) iterations per step.
    pub mean_pressure_iterations: f64,
    /// Most pressure iterations in a step.
    pub max_pressure_iterations: usize,
    /// Mean divergence iterations per step.
    pub mean_divergence_iterations: f64,
    /// Mean viscosity iterations per step.
    pub mean_viscosity_iterations: f64,
    /// Mean density error after the solve (%).
    pub mean_density_error_percent: f64,
    /// Largest density error after the solve (%).
    pub max_density_error_percent: f32,
    /// Milliseconds per step of each solver stage.
    pub stages_ms_per_step: BTreeMap<String, f64>,
    /// The run's settings.
    pub params: DfsphParams,
    /// Output frame rate.
    pub fps: f64,
    /// Wall sampling seed.
    pub seed: u64,
    /// Steps whose pressure solve stopped at its iteration cap.
    pub unconverged_steps: usize,
    /// The first 20 of them.
    pub unconverged: Vec<String>,
    /// Every frame.
    pub per_frame: Vec<DfsphFrame>,
}

impl std::fmt::Display for DfsphReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "  {} steps; density error after solve: mean {:.5} %, max {:.5} % (bound {} %); pressure iterations mean {:.2}, max {}",
            self.steps,
            self.mean_density_error_percent,
            self.max_density_error_percent,
            self.params.max_error_percent,
            self.mean_pressure_iterations,
            self.max_pressure_iterations
        )?;
        let stages: Vec<String> = self
            .stages_ms_per_step
            .iter()
            .map(|(k, v)| format!("{k} {v:.2}"))
            .collect();
        writeln!(f, "  ms per step: {}", stages.join(", "))?;
        if self.unconverged_steps > 0 {
            writeln!(
                f,
                "  {} steps stopped at a solver's iteration cap (listed in the stats file)",
                self.unconverged_steps
            )?;
        }
        Ok(())
    }
}

/// Sums over the steps so far, from which the report's means come.
#[derive(Clone, Copy, Debug, Default)]
struct Totals {
    pressure_iterations: usize,
    divergence_iterations: usize,
    viscosity_iterations: usize,
    density_error_percent: f64,
}

/// DFSPH stepping a [`State`]: the solver keeps its own (Morton-sorted) particle
/// arrays and pressures for the warm start, so the state it is given must be the
/// one it wrote last (a state of another length is an error).
pub struct DfsphSim<'p> {
    solver: DfsphSolver,
    run: DfsphRun,
    frame: usize,
    totals: Totals,
    report: DfsphReport,
    progress: &'p dyn Progress,
    /// A moving obstacle's radius and boundary particles (with their volumes).
    obstacle: Option<(f32, AkinciBoundary)>,
}

impl<'p> DfsphSim<'p> {
    /// A solver for `start` (walls sampled with `run.seed`); warnings about
    /// unconverged steps go to `progress`.
    pub fn new(start: &Start, run: DfsphRun, progress: &'p dyn Progress) -> DfsphSim<'p> {
        let t = Instant::now();
        let solver = DfsphSolver::new(
            &start.container,
            start.state.pos.clone(),
            start.state.vel.clone(),
            run.params,
            run.seed,
        );
        let report = DfsphReport {
            solver_wall_particles: solver.boundary().len(),
            init_s: t.elapsed().as_secs_f64(),
            params: run.params,
            fps: run.fps,
            seed: run.seed,
            ..DfsphReport::default()
        };
        DfsphSim {
            solver,
            run,
            frame: 0,
            totals: Totals::default(),
            report,
            progress,
            obstacle: None,
        }
    }

    fn record(&mut self, s: &StepStats, k: usize) {
        let r = &mut self.report;
        r.steps += 1;
        self.totals.pressure_iterations += s.pressure_iterations;
        self.totals.divergence_iterations += s.divergence_iterations;
        self.totals.viscosity_iterations += s.viscosity_iterations;
        self.totals.density_error_percent += s.density_error_percent as f64;
        r.max_density_error_percent = r.max_density_error_percent.max(s.density_error_percent);
        r.max_pressure_iterations = r.max_pressure_iterations.max(s.pressure_iterations);
        if !(s.density_converged && s.divergence_converged) {
            r.unconverged_steps += 1;
            if r.unconverged.len() < 20 {
                let which = if s.density_converged {
                    "divergence"
                } else {
                    "density"
                };
                let msg = format!(
                    "frame {k}, step {}: {which} solve stopped at its iteration cap (density error {:.4} %)",
                    r.steps - 1,
                    s.density_error_percent
                );
                if r.unconverged.len() < 3 {
                    self.progress.warn(&msg);
                }
                r.unconverged.push(msg);
            }
        }
    }
}

impl Simulator for DfsphSim<'_> {
    fn label(&self) -> String {
        "dfsph".into()
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        if state.len() != self.solver.len() {
            return Err(SimError::Input(format!(
                "DFSPH was handed {} particles but simulates {}",
                state.len(),
                self.solver.len()
            )));
        }
        let params = self.run.params;
        let frame_dt = 1.0 / self.run.fps;
        let max_dt = params.dt;
        // Fixed steps: exactly round(frame_dt / dt) per frame, so frame k is the
        // state after k·20 steps at the defaults.
        let n_fixed = (frame_dt / max_dt as f64).round().max(1.0) as usize;
        self.frame += 1;
        let k = self.frame;
        let t_frame = Instant::now();
        let target = k as f64 * frame_dt;
        let mut steps = 0usize;
        let mut last = StepStats::default();
        while if params.cfl {
            self.solver.time() < target - 1e-9
        } else {
            steps < n_fixed
        } {
            if params.cfl {
                self.solver.params.dt = max_dt.min((target - self.solver.time()) as f32).max(1e-7);
            }
            let s = self.solver.step()?;
            steps += 1;
            self.record(&s, k);
            last = s;
        }
        (state.pos, state.vel) = self.solver.state();
        self.report.per_frame.push(DfsphFrame {
            frame: k,
            steps,
            wall_s: t_frame.elapsed().as_secs_f64(),
            last_pressure_iterations: last.pressure_iterations,
            last_density_error_percent: last.density_error_percent,
        });
        Ok(())
    }

    fn emit(&mut self, state: &mut State, pos: &[[f32; 3]], vel: &[[f32; 3]]) {
        if !pos.is_empty() {
            self.solver.add_particles(pos, vel);
        }
        state.extend(pos, vel);
    }

    fn set_gravity(&mut self, gravity: [f32; 3]) {
        self.solver.params.gravity = gravity;
    }

    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        let Some(o) = obstacle else {
            return self.solver.set_obstacle(None);
        };
        // The sphere's own Akinci volumes depend on its radius only: computed
        // once per sphere, then moved with it.
        match &mut self.obstacle {
            Some((r, b)) if *r == o.radius && b.len() == o.walls.len() => {
                b.pos.clone_from(&o.walls.pos)
            }
            slot => {
                let b = AkinciBoundary::from_points(o.walls.pos.clone(), self.solver.kernel());
                *slot = Some((o.radius, b));
            }
        }
        self.solver
            .set_obstacle(self.obstacle.as_ref().map(|(_, b)| b));
    }

    fn report(&self) -> Box<dyn SolverReport> {
        let mut r = self.report.clone();
        let steps = r.steps.max(1) as f64;
        r.mean_pressure_iterations = self.totals.pressure_iterations as f64 / steps;
        r.mean_divergence_iterations = self.totals.divergence_iterations as f64 / steps;
        r.mean_viscosity_iterations = self.totals.viscosity_iterations as f64 / steps;
        r.mean_density_error_percent = self.totals.density_error_percent / steps;
        r.stages_ms_per_step = self
            .solver
            .times
            .iter()
            .map(|(n, s)| (n.to_string(), s * 1e3 / steps))
            .collect();
        Box::new(r)
    }
}
