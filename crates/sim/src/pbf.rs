//! PBF (the FleX-like solver, crate `micelle-pbf`) as a [`Simulator`]: the
//! state is in the records' units and the solver works in FleX's, a length
//! [`FLEX_UNIT`] times longer (docs/pbf.md, "Units"); it collides with the
//! bounding box of the container's wall particles as FleX's five planes (floor
//! and four walls, no ceiling). Each output frame is one FleX frame of `numSubsteps` substeps, and
//! the velocities it hands back are the backward differences of the frames'
//! positions, as DPI-Nets stores them (docs/pbf.md, "Velocities").

use crate::obstacle::Obstacle;
use crate::simulator::{SolverReport, State};
use crate::start::Start;
use crate::{SimError, Simulator};
use micelle_core::Walls;
use micelle_pbf::{DensityError, PbfParams, PbfSolver, Plane, Sphere};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// FleX's length per unit of the records' (1.1: FleX's rest distance 0.055 is
/// DeepLagrangianFluids' particle diameter 0.05).
pub const FLEX_UNIT: f32 = 1.0 / micelle_core::dambreak::FLEX_TO_DLF;

/// FleX's frame rate in the DamBreak scene (PyFleX's `g_dt` = 1/60 s).
pub const FLEX_FPS: f64 = 60.0;

/// Settings of a PBF rollout.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PbfRun {
    /// Solver parameters (FleX units).
    pub params: PbfParams,
    /// Output frame rate (1/s): one FleX frame each.
    pub fps: f64,
}

impl Default for PbfRun {
    fn default() -> Self {
        PbfRun {
            params: PbfParams::default(),
            fps: FLEX_FPS,
        }
    }
}

/// PBF parameters from a JSON file of FleX's names (those it omits at the
/// DamBreak values), checked; refused in one line naming the file.
pub fn read_params(path: &Path) -> Result<PbfParams, SimError> {
    let text = std::fs::read_to_string(path).map_err(|e| SimError::file(path, e))?;
    let named = |e: &dyn std::fmt::Display| SimError::Input(format!("{}: {e}", path.display()));
    let params: PbfParams = serde_json::from_str(&text).map_err(|e| named(&e))?;
    params.check().map_err(|e| named(&e))?;
    Ok(params)
}

/// What a PBF rollout did.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct PbfReport {
    /// Frames stepped.
    pub frames: usize,
    /// Substeps.
    pub substeps: u64,
    /// ρ0, the poly6 number density of the close packing (1/m³, FleX units).
    pub rest_density: f32,
    /// Mean over substeps of the mean over-density before the first iteration.
    pub mean_over_density_first: f64,
    /// Mean over substeps of the mean over-density before the last iteration.
    pub mean_over_density_last: f64,
    /// Mean neighbours within h.
    pub mean_neighbours: f64,
    /// The density error of the last frame's interior (particles farther than
    /// h from every plane).
    pub final_interior_density_error: DensityError,
    /// Milliseconds per frame of each stage.
    pub stages_ms_per_frame: BTreeMap<String, f64>,
    /// The planes (FleX units).
    pub planes: Vec<Plane>,
    /// The run's settings.
    pub run: Option<PbfRun>,
}

impl std::fmt::Display for PbfReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "  {} substeps; mean over-density {:.3} % before the first iteration, {:.3} % before the last; {:.1} neighbours",
            self.substeps,
            100.0 * self.mean_over_density_first,
            100.0 * self.mean_over_density_last,
            self.mean_neighbours
        )?;
        let d = &self.final_interior_density_error;
        writeln!(
            f,
            "  last frame's interior ({} particles farther than h from a plane): density error mean {:.3} %, 99th percentile {:.3} % (signed mean {:+.3} %)",
            d.particles,
            100.0 * d.mean_abs,
            100.0 * d.p99_abs,
            100.0 * d.mean_signed
        )?;
        let stages: Vec<String> = self
            .stages_ms_per_frame
            .iter()
            .map(|(k, v)| format!("{k} {v:.2}"))
            .collect();
        writeln!(f, "  ms per frame: {}", stages.join(", "))
    }
}

/// PBF stepping a [`State`] (the state it is given must be the one it wrote
/// last: the solver keeps its own velocities).
pub struct PbfSim {
    solver: PbfSolver,
    run: PbfRun,
    frames: usize,
}

impl PbfSim {
    /// A solver for `start`: its fluid, the planes of its wall particles'
    /// bounding box; refuses bad parameters and a start without walls in one
    /// line.
    pub fn new(start: &Start, run: PbfRun) -> Result<PbfSim, SimError> {
        PbfSim::from_state(&start.walls, &start.state, run)
    }

    /// A solver for the fluid `state` in the planes of `walls`' bounding box
    /// (as [`PbfSim::new`]): e.g. a learned model's state, continued by the
    /// ground truth's solver (`micelle onpolicy --teacher pbf`).
    pub fn from_state(walls: &Walls, state: &State, run: PbfRun) -> Result<PbfSim, SimError> {
        if !(run.fps.is_finite() && run.fps > 0.0) {
            return Err(SimError::Input(format!(
                "PBF frame rate {} must be positive",
                run.fps
            )));
        }
        if walls.is_empty() {
            return Err(SimError::Input(
                "PBF needs the container's wall particles to place its planes".into(),
            ));
        }
        let (lo, hi) = walls.inner_bounds(0.0);
        let planes = Plane::open_box(lo.map(|c| c * FLEX_UNIT), hi.map(|c| c * FLEX_UNIT));
        let solver = PbfSolver::new(to_flex(&state.pos), to_flex(&state.vel), planes, run.params)?;
        Ok(PbfSim {
            solver,
            run,
            frames: 0,
        })
    }
}

/// Points (or velocities) in the records' units, in FleX's.
pub fn to_flex(points: &[[f32; 3]]) -> Vec<[f32; 3]> {
    points.iter().map(|p| p.map(|c| c * FLEX_UNIT)).collect()
}

impl Simulator for PbfSim {
    fn label(&self) -> String {
        "pbf".into()
    }

    fn step(&mut self, state: &mut State) -> Result<(), SimError> {
        if state.len() != self.solver.len() {
            return Err(SimError::Input(format!(
                "PBF was handed {} particles but simulates {}",
                state.len(),
                self.solver.len()
            )));
        }
        let frame_dt = (1.0 / self.run.fps) as f32;
        self.solver
            .frame(frame_dt)
            .map_err(|e| SimError::Input(format!("frame {}: {e}", self.frames + 1)))?;
        self.frames += 1;
        for ((p, v), x) in state
            .pos
            .iter_mut()
            .zip(state.vel.iter_mut())
            .zip(self.solver.positions())
        {
            let new = x.map(|c| c / FLEX_UNIT);
            *v = [0, 1, 2].map(|c| (new[c] - p[c]) / frame_dt);
            *p = new;
        }
        Ok(())
    }

    fn emit(&mut self, state: &mut State, pos: &[[f32; 3]], vel: &[[f32; 3]]) {
        self.solver.add_particles(&to_flex(pos), &to_flex(vel));
        state.extend(pos, vel);
    }

    fn set_gravity(&mut self, gravity: [f32; 3]) {
        self.solver.params.gravity = gravity.map(|g| g * FLEX_UNIT);
    }

    fn set_obstacle(&mut self, obstacle: Option<&Obstacle>) {
        self.solver.set_sphere(obstacle.map(|o| Sphere {
            centre: o.centre.map(|c| c * FLEX_UNIT),
            radius: o.radius * FLEX_UNIT,
        }));
    }

    fn report(&self) -> Box<dyn SolverReport> {
        let substeps = self.solver.substeps();
        let means = self.solver.means();
        let frames = self.frames.max(1) as f64;
        Box::new(PbfReport {
            frames: self.frames,
            substeps,
            rest_density: self.solver.rest().density,
            mean_over_density_first: means.over_density_first,
            mean_over_density_last: means.over_density_last,
            mean_neighbours: means.neighbours,
            final_interior_density_error: self.solver.interior_density_error(),
            stages_ms_per_frame: self
                .solver
                .times
                .iter()
                .map(|(k, s)| (k.to_string(), s * 1e3 / frames))
                .collect(),
            planes: self.solver.planes().to_vec(),
            run: Some(self.run),
        })
    }
}
