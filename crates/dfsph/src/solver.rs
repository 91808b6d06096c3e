//! The DFSPH time step (Bender & Koschier 2015, SCA; 2017, TVCG [BK17]) in the order
//! SPlisHSPlasH 2.19 runs it:
//!
//! 1. neighbourhoods (re-sorting particles along a Morton curve every
//!    `zsort_interval` steps);
//! 2. densities `ρ_i = ρ0 (V W_0 + Σ_j V W_ij + Σ_k V_k W_ik)` and DFSPH factors;
//! 3. divergence-free solve (makes `dρ/dt = 0` for the current velocities);
//! 4. non-pressure accelerations: gravity, implicit viscosity, wall friction;
//!    `v += dt a`;
//! 5. constant-density solve (makes `ρ* = ρ0` for the predicted positions);
//! 6. `x += dt v`.

use crate::boundary::AkinciBoundary;
use crate::kernel::CubicSpline;
use crate::pairs::Pairs;
use crate::pressure::{self, SolveParams, SolveStats, SolverScratch};
use crate::viscosity::{self, ViscosityParams, ViscosityScratch};
use micelle_core::mesh::TriMesh;
use micelle_core::stages::Stages;
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;

/// Solver settings. `Default` is what SPlisHSPlasH used for the reference data
/// (`shared/reference/dfsph/README.md`) and DeepLagrangianFluids' scenes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DfsphParams {
    /// Particle radius r (m); the kernel support is 4r. Default 0.025.
    pub particle_radius: f32,
    /// Rest density ρ0 (kg/m³). Default 1000.
    pub density0: f32,
    /// Gravity (m/s²). Default (0, -9.81, 0).
    pub gravity: [f32; 3],
    /// Time step (s), or the largest step with `cfl`. Default 0.001.
    pub dt: f32,
    /// Adapt the step to the CFL condition `dt ≤ cfl_factor · 2r / v_max`
    /// (SPlisHSPlasH's cflMethod 1). Default off: the fixed 1 ms step.
    pub cfl: bool,
    /// CFL factor. Default 0.5.
    pub cfl_factor: f32,
    /// Smallest CFL step (s). Default 1e-4.
    pub cfl_min_dt: f32,
    /// Density solve: iterations always run. Default 2.
    pub min_iterations: usize,
    /// Density solve: iteration cap. Default 100.
    pub max_iterations: usize,
    /// Density solve: bound on the average density error (% of ρ0). Default 0.01.
    pub max_error_percent: f32,
    /// Run the divergence solve. Default true.
    pub divergence_solver: bool,
    /// Divergence solve: iteration cap. Default 100.
    pub max_iterations_v: usize,
    /// Divergence solve: bound on the average divergence error (% of ρ0 per dt).
    /// Default 0.1.
    pub max_error_v_percent: f32,
    /// Implicit viscosity (Bender & Koschier 2017).
    pub viscosity: ViscosityParams,
    /// Fluid particle volume as a fraction of the lattice cell (2r)³. Default 1:
    /// SPlisHSPlasH 2.19 read back through pysplishsplash reports
    /// `FluidModel.getVolume() = 1.25e-4 m³` (older versions used 0.8).
    pub volume_factor: f32,
    /// Steps between Morton re-sorts of the particles (0 = never). Default 500.
    pub zsort_interval: usize,
    /// Fail the step when a solve hits its iteration cap above its error bound.
    /// Default false: like SPlisHSPlasH, go on, and report it in [`StepStats`].
    pub strict: bool,
    /// Warm-start the density solve from the previous step's pressures.
    pub warm_start: bool,
    /// Warm-start the divergence solve from the previous step's pressures.
    pub warm_start_v: bool,
    /// Take particles that leave the container out of the simulation (counted
    /// in [`DfsphSolver::escaped`]) instead of failing the step. Default false:
    /// ground truth must not lose fluid; a live simulation (`micelle serve`)
    /// started from a network's state may.
    pub remove_escaped: bool,
}

impl Default for DfsphParams {
    fn default() -> Self {
        Self {
            particle_radius: 0.025,
            density0: 1000.0,
            gravity: [0.0, -9.81, 0.0],
            dt: 0.001,
            cfl: false,
            cfl_factor: 0.5,
            cfl_min_dt: 1e-4,
            min_iterations: 2,
            max_iterations: 100,
            max_error_percent: 0.01,
            divergence_solver: true,
            max_iterations_v: 100,
            max_error_v_percent: 0.1,
            viscosity: ViscosityParams::default(),
            volume_factor: 1.0,
            zsort_interval: 500,
            strict: false,
            warm_start: true,
            warm_start_v: true,
            remove_escaped: false,
        }
    }
}

impl DfsphParams {
    /// Kernel support radius h = 4r (m).
    pub fn support(&self) -> f32 {
        4.0 * self.particle_radius
    }

    /// Fluid particle volume `volume_factor · (2r)³` (m³).
    pub fn volume(&self) -> f32 {
        let d = 2.0 * self.particle_radius;
        self.volume_factor * d * d * d
    }

    /// Particle mass ρ0 V (kg).
    pub fn mass(&self) -> f32 {
        self.density0 * self.volume()
    }
}

/// Most fluid + wall neighbours a particle may have within the kernel support
/// (h = 4r holds about 33 particles at rest density; 15× that is no fluid).
pub const MAX_NEIGHBOURS: usize = 500;

/// What went wrong in a step. Every variant names the step.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum DfsphError {
    /// A position or velocity became NaN or infinite.
    #[error("step {step}: particle {particle} has a non-finite position or velocity")]
    NonFinite {
        /// Step index (0-based).
        step: u64,
        /// Particle (input order).
        particle: usize,
    },
    /// Particles overlap so densely that no pressure can separate them (a state
    /// the solver cannot resolve, e.g. particles stacked at one point).
    #[error(
        "step {step}: particle {particle} has {neighbours} neighbours within the kernel support (about 33 at rest density, at most {MAX_NEIGHBOURS} accepted): particles overlap and the state cannot be solved"
    )]
    Overlapping {
        /// Step index (0-based).
        step: u64,
        /// Particle (input order).
        particle: usize,
        /// Its fluid and wall neighbours.
        neighbours: usize,
    },
    /// A particle left the container's bounding box.
    #[error("step {step}: particle {particle} left the container at {position:?}")]
    LeftContainer {
        /// Step index (0-based).
        step: u64,
        /// Particle (input order).
        particle: usize,
        /// Its position (m).
        position: [f32; 3],
    },
    /// A pressure solve hit its iteration cap above its error bound.
    #[error(
        "step {step}: {solver} solve did not converge in {iterations} iterations (average error {error:.4} {unit}, bound {bound:.4})"
    )]
    NotConverged {
        /// Step index (0-based).
        step: u64,
        /// "density" or "divergence".
        solver: &'static str,
        /// Iterations run.
        iterations: usize,
        /// Final average error.
        error: f32,
        /// The bound.
        bound: f32,
        /// Unit of error and bound.
        unit: &'static str,
    },
}

/// Statistics of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepStats {
    /// Time step used (s).
    pub dt: f32,
    /// Density solve iterations.
    pub pressure_iterations: usize,
    /// Average density error after the density solve (% of ρ0).
    pub density_error_percent: f32,
    /// Divergence solve iterations.
    pub divergence_iterations: usize,
    /// Viscosity solve iterations.
    pub viscosity_iterations: usize,
    /// Whether the density solve met its bound.
    pub density_converged: bool,
    /// Whether the divergence solve met its bound (true when disabled).
    pub divergence_converged: bool,
}

/// A DFSPH simulation of one fluid in static walls.
#[derive(Clone, Debug)]
pub struct DfsphSolver {
    /// Settings.
    pub params: DfsphParams,
    kernel: CubicSpline,
    boundary: AkinciBoundary,
    /// Boundary particles of the static walls (those after them belong to a
    /// moving obstacle).
    static_boundary: usize,
    bounds: ([f32; 3], [f32; 3]),
    x: Vec<[f32; 3]>,
    v: Vec<[f32; 3]>,
    accel: Vec<[f32; 3]>,
    density: Vec<f32>,
    factor: Vec<f32>,
    p_rho2: Vec<f32>,
    pv_rho2: Vec<f32>,
    /// Input index of each slot (slots are re-sorted along a Morton curve).
    id: Vec<u32>,
    pairs: Pairs,
    scratch: SolverScratch,
    visco: ViscosityScratch,
    steps: u64,
    time: f64,
    escaped: usize,
    /// Wall-clock seconds per stage, summed over steps: neighbour search and
    /// kernel terms, densities and factors, the divergence, viscosity and
    /// density (pressure) solves, and the rest (integration, sorting, checks).
    pub times: Stages,
}

impl DfsphSolver {
    /// A solver for fluid particles `x`, `v` in the container `walls` (sampled
    /// into Akinci boundary particles with `seed`).
    pub fn new(
        walls: &TriMesh,
        x: Vec<[f32; 3]>,
        v: Vec<[f32; 3]>,
        params: DfsphParams,
        seed: u64,
    ) -> DfsphSolver {
        let kernel = CubicSpline::new(params.support());
        let boundary = AkinciBoundary::sample(walls, params.particle_radius as f64, &kernel, seed);
        Self::with_boundary(boundary, walls.bounds(), x, v, params)
    }

    /// A solver with given boundary particles; `bounds` (container AABB) is used
    /// to detect particles that leave.
    pub fn with_boundary(
        boundary: AkinciBoundary,
        bounds: ([f64; 3], [f64; 3]),
        x: Vec<[f32; 3]>,
        v: Vec<[f32; 3]>,
        params: DfsphParams,
    ) -> DfsphSolver {
        assert_eq!(
            x.len(),
            v.len(),
            "positions and velocities differ in length"
        );
        let n = x.len();
        let tol = params.particle_radius as f64;
        DfsphSolver {
            kernel: CubicSpline::new(params.support()),
            static_boundary: boundary.len(),
            boundary,
            bounds: (
                bounds.0.map(|c| (c - tol) as f32),
                bounds.1.map(|c| (c + tol) as f32),
            ),
            x,
            v,
            accel: vec![[0.0; 3]; n],
            density: vec![0.0; n],
            factor: vec![0.0; n],
            p_rho2: vec![0.0; n],
            pv_rho2: vec![0.0; n],
            id: (0..n as u32).collect(),
            pairs: Pairs::default(),
            scratch: SolverScratch::default(),
            visco: ViscosityScratch::default(),
            steps: 0,
            time: 0.0,
            escaped: 0,
            times: Stages::default(),
            params,
        }
    }

    /// Number of fluid particles.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True when there is no fluid.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Simulated time (s).
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Wall (boundary) particles.
    pub fn boundary(&self) -> &AkinciBoundary {
        &self.boundary
    }

    /// Boundary particles of a moving obstacle after the static walls (from
    /// [`AkinciBoundary::from_points`] with this solver's kernel), replacing
    /// the last; `None` takes it out. The walls do not move, so the obstacle
    /// pushes the fluid by the density it adds, not by a wall velocity.
    pub fn set_obstacle(&mut self, obstacle: Option<&AkinciBoundary>) {
        self.boundary.set_tail(self.static_boundary, obstacle);
    }

    /// The kernel (its support is 4r).
    pub fn kernel(&self) -> &CubicSpline {
        &self.kernel
    }

    /// Positions and velocities in input order.
    pub fn state(&self) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let mut x = vec![[0.0; 3]; self.len()];
        let mut v = vec![[0.0; 3]; self.len()];
        for (slot, &id) in self.id.iter().enumerate() {
            x[id as usize] = self.x[slot];
            v[id as usize] = self.v[slot];
        }
        (x, v)
    }

    /// Densities (kg/m³) of the last step, in input order.
    pub fn densities(&self) -> Vec<f32> {
        let mut d = vec![0.0; self.len()];
        for (slot, &id) in self.id.iter().enumerate() {
            d[id as usize] = self.density[slot];
        }
        d
    }

    /// Adds fluid particles (an emitter); they get the next input indices.
    pub fn add_particles(&mut self, x: &[[f32; 3]], v: &[[f32; 3]]) {
        assert_eq!(
            x.len(),
            v.len(),
            "positions and velocities differ in length"
        );
        let start = self.len() as u32;
        self.x.extend_from_slice(x);
        self.v.extend_from_slice(v);
        let n = self.len();
        self.accel.resize(n, [0.0; 3]);
        self.density.resize(n, 0.0);
        self.factor.resize(n, 0.0);
        self.p_rho2.resize(n, 0.0);
        self.pv_rho2.resize(n, 0.0);
        self.id.extend(start..n as u32);
    }

    fn zsort(&mut self) {
        let h = self.kernel.support();
        let keys: Vec<u64> = self
            .x
            .iter()
            .map(|p| morton(p.map(|c| ((c / h).floor() as i64 + (1 << 20)) as u64)))
            .collect();
        let mut order: Vec<u32> = (0..self.len() as u32).collect();
        order.sort_by_key(|&i| keys[i as usize]);
        let permute3 = |a: &Vec<[f32; 3]>| order.iter().map(|&i| a[i as usize]).collect::<Vec<_>>();
        let permute1 = |a: &Vec<f32>| order.iter().map(|&i| a[i as usize]).collect::<Vec<_>>();
        self.x = permute3(&self.x);
        self.v = permute3(&self.v);
        self.p_rho2 = permute1(&self.p_rho2);
        self.pv_rho2 = permute1(&self.pv_rho2);
        self.id = order.iter().map(|&i| self.id[i as usize]).collect();
    }

    /// Largest CFL-stable step for the current velocities.
    fn cfl_dt(&self) -> f32 {
        let p = &self.params;
        let vmax = self
            .v
            .par_iter()
            .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
            .reduce(|| 0.0, f32::max);
        let dt = p.cfl_factor * 2.0 * p.particle_radius / vmax.max(1e-6);
        dt.clamp(p.cfl_min_dt, p.dt)
    }

    /// Advances one time step.
    pub fn step(&mut self) -> Result<StepStats, DfsphError> {
        let p = self.params;
        let n = self.len();
        let t0 = Instant::now();
        if p.zsort_interval > 0 && self.steps.is_multiple_of(p.zsort_interval as u64) {
            self.zsort();
        }
        let dt = if p.cfl { self.cfl_dt() } else { p.dt };
        self.pairs.update(&self.x, &self.boundary, &self.kernel);
        if let Some((slot, neighbours)) = (0..n)
            .map(|i| (i, self.pairs.count(i)))
            .find(|&(_, c)| c > MAX_NEIGHBOURS)
        {
            return Err(DfsphError::Overlapping {
                step: self.steps,
                particle: self.id[slot] as usize,
                neighbours,
            });
        }
        let t1 = Instant::now();

        let (vol, rho0) = (p.volume(), p.density0);
        let w0 = self.kernel.w_zero();
        let pairs = &self.pairs;
        self.density
            .par_iter_mut()
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, d)| *d = pairs.density(i, vol, rho0, w0));
        pressure::compute_factors(pairs, vol, &mut self.factor);
        let t2 = Instant::now();

        let mut stats = StepStats {
            dt,
            ..StepStats::default()
        };
        if p.divergence_solver {
            let sp = SolveParams {
                dt,
                density0: rho0,
                volume: vol,
                min_iterations: 1,
                max_iterations: p.max_iterations_v,
                max_error_percent: p.max_error_v_percent,
                warm_start: p.warm_start_v,
            };
            let s = pressure::divergence_solve(
                pairs,
                &mut self.factor,
                &mut self.pv_rho2,
                &mut self.v,
                &mut self.scratch,
                sp,
            );
            self.check_converged(
                s,
                "divergence",
                sp.max_error_percent * 0.01 * rho0 / dt,
                "kg/(m^3 s)",
            )?;
            stats.divergence_iterations = s.iterations;
            stats.divergence_converged = s.converged;
        }
        let t3 = Instant::now();

        self.accel.par_iter_mut().for_each(|a| *a = p.gravity);
        stats.viscosity_iterations = if p.viscosity.viscosity > 0.0 {
            viscosity::viscosity_solve(
                pairs,
                p.mass(),
                rho0,
                dt,
                &self.density,
                &mut self.v,
                &mut self.accel,
                &mut self.visco,
                p.viscosity,
            )
        } else {
            0
        };
        self.v
            .par_iter_mut()
            .zip(self.accel.par_iter())
            .for_each(|(v, a)| {
                for c in 0..3 {
                    v[c] += dt * a[c];
                }
            });
        let t4 = Instant::now();

        let sp = SolveParams {
            dt,
            density0: rho0,
            volume: vol,
            min_iterations: p.min_iterations,
            max_iterations: p.max_iterations,
            max_error_percent: p.max_error_percent,
            warm_start: p.warm_start,
        };
        let s = pressure::pressure_solve(
            pairs,
            &self.density,
            &mut self.factor,
            &mut self.p_rho2,
            &mut self.v,
            &mut self.scratch,
            sp,
        );
        self.check_converged(s, "density", sp.max_error_percent * 0.01 * rho0, "kg/m^3")?;
        stats.pressure_iterations = s.iterations;
        stats.density_converged = s.converged;
        stats.density_error_percent = s.avg_error / rho0 * 100.0;
        let t5 = Instant::now();

        self.x
            .par_iter_mut()
            .zip(self.v.par_iter())
            .for_each(|(x, v)| {
                for c in 0..3 {
                    x[c] += dt * v[c];
                }
            });
        if p.remove_escaped {
            self.remove_outside();
        }
        self.check_state()?;
        self.steps += 1;
        self.time += dt as f64;
        let t6 = Instant::now();
        for (stage, (from, to)) in [
            ("neighbors", (t0, t1)),
            ("density_factor", (t1, t2)),
            ("divergence", (t2, t3)),
            ("viscosity", (t3, t4)),
            ("pressure", (t4, t5)),
            ("other", (t5, t6)),
        ] {
            self.times.add(stage, (to - from).as_secs_f64());
        }
        debug_assert_eq!(self.x.len(), n);
        Ok(stats)
    }

    fn check_converged(
        &self,
        s: SolveStats,
        solver: &'static str,
        bound: f32,
        unit: &'static str,
    ) -> Result<(), DfsphError> {
        if s.converged || self.is_empty() || !self.params.strict {
            return Ok(());
        }
        Err(DfsphError::NotConverged {
            step: self.steps,
            solver,
            iterations: s.iterations,
            error: s.avg_error,
            bound,
            unit,
        })
    }

    /// Particles taken out so far for leaving the container
    /// ([`DfsphParams::remove_escaped`]).
    pub fn escaped(&self) -> usize {
        self.escaped
    }

    /// Takes out the particles outside the container's box; the others keep
    /// their order and are renumbered without gaps (input order stays).
    fn remove_outside(&mut self) {
        let (lo, hi) = self.bounds;
        let keep: Vec<bool> = self
            .x
            .iter()
            .map(|x| (0..3).all(|a| x[a] >= lo[a] && x[a] <= hi[a]))
            .collect();
        if keep.iter().all(|&k| k) {
            return;
        }
        // New input index of each old one: the kept ones before it.
        let mut kept_before = vec![0u32; self.len()];
        let mut gone = vec![false; self.len()];
        for (slot, &id) in self.id.iter().enumerate() {
            gone[id as usize] = !keep[slot];
        }
        let mut k = 0;
        for (id, g) in gone.iter().enumerate() {
            kept_before[id] = k;
            k += !g as u32;
        }
        fn retain<T: Copy>(a: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            a.retain(|_| {
                i += 1;
                keep[i - 1]
            });
        }
        retain(&mut self.x, &keep);
        retain(&mut self.v, &keep);
        retain(&mut self.accel, &keep);
        retain(&mut self.density, &keep);
        retain(&mut self.factor, &keep);
        retain(&mut self.p_rho2, &keep);
        retain(&mut self.pv_rho2, &keep);
        retain(&mut self.id, &keep);
        for id in &mut self.id {
            *id = kept_before[*id as usize];
        }
        self.escaped += keep.iter().filter(|&&k| !k).count();
    }

    fn check_state(&self) -> Result<(), DfsphError> {
        let (lo, hi) = self.bounds;
        let bad = self
            .x
            .par_iter()
            .zip(self.v.par_iter())
            .enumerate()
            .find_first(|(_, (x, v))| {
                !x.iter().chain(v.iter()).all(|c| c.is_finite())
                    || (0..3).any(|a| x[a] < lo[a] || x[a] > hi[a])
            });
        match bad {
            None => Ok(()),
            Some((slot, (x, v))) => {
                let particle = self.id[slot] as usize;
                if !x.iter().chain(v.iter()).all(|c| c.is_finite()) {
                    Err(DfsphError::NonFinite {
                        step: self.steps,
                        particle,
                    })
                } else {
                    Err(DfsphError::LeftContainer {
                        step: self.steps,
                        particle,
                        position: *x,
                    })
                }
            }
        }
    }
}

/// Interleaves the low 21 bits of three cell coordinates (z-order curve).
fn morton(c: [u64; 3]) -> u64 {
    fn spread(mut v: u64) -> u64 {
        v &= 0x1f_ffff;
        v = (v | v << 32) & 0x1f00000000ffff;
        v = (v | v << 16) & 0x1f0000ff0000ff;
        v = (v | v << 8) & 0x100f00f00f00f00f;
        v = (v | v << 4) & 0x10c30c30c30c30c3;
        (v | v << 2) & 0x1249249249249249
    }
    spread(c[0]) | spread(c[1]) << 1 | spread(c[2]) << 2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_orders_by_interleaved_bits() {
        assert_eq!(morton([0, 0, 0]), 0);
        assert_eq!(morton([1, 0, 0]), 1);
        assert_eq!(morton([0, 1, 0]), 2);
        assert_eq!(morton([0, 0, 1]), 4);
        assert_eq!(morton([3, 3, 3]), 63);
    }
}
