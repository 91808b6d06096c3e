//! The PBF substep (Macklin & Müller 2013, Algorithm 1, in FleX's variant;
//! docs/pbf.md, "The substep"), one method per stage:
//!
//! 1. [`PbfSolver::predict`]: `v += dt g` (speed capped at `maxSpeed`),
//!    `x* = x + dt v`, pushed out of the planes;
//! 2. [`PbfSolver::find_neighbours`]: the neighbours of `x*` within h, kept
//!    for the substep;
//! 3. [`PbfSolver::solve_density`]: `numIterations` Jacobi iterations of the
//!    density constraint with cohesion ([`crate::density`]);
//! 4. [`PbfSolver::update_velocities`]: `v = (x* − x)/dt`, vorticity
//!    confinement and XSPH ([`crate::velocity`]), the velocity change capped
//!    at `maxAcceleration · dt`; `x = x*`.
//!
//! A frame is `numSubsteps` substeps.

use crate::density::{Constraint, DensityScratch};
use crate::kernel::{Kernels, RestState, rest_state};
use crate::params::{PbfError, PbfParams};
use crate::planes::{Plane, Sphere, collide, dot, sub};
use crate::velocity::{VORTICITY_SCALE, VelocityScratch, vorticity_confinement, xsph};
use micelle_core::neighbors::{NeighborList, NeighborSearch, SearchParams};
use micelle_core::stages::Stages;
use rayon::prelude::*;
use serde::Serialize;

/// Statistics of one substep.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SubstepStats {
    /// Substep (s).
    pub dt: f32,
    /// Mean relative over-density `max(ρ/ρ0 − 1, 0)` before the first
    /// iteration (the prediction's compression).
    pub over_density_first: f32,
    /// The same before the last iteration.
    pub over_density_last: f32,
    /// Mean neighbours within h.
    pub mean_neighbours: f32,
}

/// Relative density errors `ρ/ρ0 − 1` of a set of particles.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DensityError {
    /// Particles measured.
    pub particles: usize,
    /// Mean of |ρ/ρ0 − 1|.
    pub mean_abs: f64,
    /// 99th percentile of |ρ/ρ0 − 1|.
    pub p99_abs: f64,
    /// Mean of ρ/ρ0 − 1 (positive: compressed).
    pub mean_signed: f64,
}

/// Means over the substeps so far of their [`SubstepStats`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SubstepMeans {
    /// Of `over_density_first`.
    pub over_density_first: f64,
    /// Of `over_density_last`.
    pub over_density_last: f64,
    /// Of `mean_neighbours`.
    pub neighbours: f64,
}

/// A PBF fluid between collision planes.
#[derive(Clone, Debug)]
pub struct PbfSolver {
    /// Settings (checked at construction; `gravity` may be changed between
    /// frames).
    pub params: PbfParams,
    kernels: Kernels,
    rest: RestState,
    planes: Vec<Plane>,
    sphere: Option<Sphere>,
    x: Vec<[f32; 3]>,
    v: Vec<[f32; 3]>,
    /// Positions at the substep's start (the prediction is in `x`).
    x0: Vec<[f32; 3]>,
    /// Velocities at the substep's start, for the acceleration clamp.
    v0: Vec<[f32; 3]>,
    search: NeighborSearch,
    neighbours: NeighborList,
    density: DensityScratch,
    velocity: VelocityScratch,
    substeps: u64,
    /// Sums over the substeps of their statistics (for [`PbfSolver::means`]).
    sums: SubstepMeans,
    /// Wall-clock seconds per stage, summed over substeps: `predict`,
    /// `neighbours`, `density`, `velocity`.
    pub times: Stages,
}

impl PbfSolver {
    /// A solver for particles `x`, `v` between `planes`; refuses bad
    /// parameters and non-finite or mismatched input, in one line.
    pub fn new(
        x: Vec<[f32; 3]>,
        v: Vec<[f32; 3]>,
        planes: Vec<Plane>,
        params: PbfParams,
    ) -> Result<PbfSolver, PbfError> {
        params.check()?;
        check_state(&x, &v)?;
        if let Some(p) = planes
            .iter()
            .position(|p| (dot(p.normal, p.normal) - 1.0).abs() > 1e-4 || !p.offset.is_finite())
        {
            return Err(PbfError::Input(format!(
                "plane {p} has no unit normal or a non-finite offset"
            )));
        }
        let kernels = Kernels::new(params.radius);
        let rest = rest_state(&kernels, params.fluid_rest_distance, params.rest_packing);
        Ok(PbfSolver {
            params,
            kernels,
            rest,
            planes,
            sphere: None,
            x,
            v,
            x0: Vec::new(),
            v0: Vec::new(),
            search: NeighborSearch::default(),
            neighbours: NeighborList::default(),
            density: DensityScratch::default(),
            velocity: VelocityScratch::default(),
            substeps: 0,
            sums: SubstepMeans::default(),
            times: Stages::default(),
        })
    }

    /// Particles.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True without particles.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Positions (m).
    pub fn positions(&self) -> &[[f32; 3]] {
        &self.x
    }

    /// Velocities (m/s), as the solver integrates them (after XSPH and
    /// vorticity confinement).
    pub fn velocities(&self) -> &[[f32; 3]] {
        &self.v
    }

    /// The collision planes.
    pub fn planes(&self) -> &[Plane] {
        &self.planes
    }

    /// The rest state (ρ0, its neighbours).
    pub fn rest(&self) -> RestState {
        self.rest
    }

    /// Substeps taken.
    pub fn substeps(&self) -> u64 {
        self.substeps
    }

    /// The means of the substeps' statistics so far.
    pub fn means(&self) -> SubstepMeans {
        let n = self.substeps.max(1) as f64;
        SubstepMeans {
            over_density_first: self.sums.over_density_first / n,
            over_density_last: self.sums.over_density_last / n,
            neighbours: self.sums.neighbours / n,
        }
    }

    /// Adds particles (an emitter; a non-finite one fails the next substep).
    pub fn add_particles(&mut self, x: &[[f32; 3]], v: &[[f32; 3]]) {
        self.x.extend_from_slice(x);
        self.v.extend_from_slice(v);
    }

    /// Puts a solid sphere into the fluid for the following substeps, or takes
    /// it out (`None`).
    pub fn set_sphere(&mut self, sphere: Option<Sphere>) {
        self.sphere = sphere;
    }

    /// Advances one frame of `frame_dt` seconds (`numSubsteps` substeps);
    /// returns the last substep's statistics.
    pub fn frame(&mut self, frame_dt: f32) -> Result<SubstepStats, PbfError> {
        let dt = self.params.substep(frame_dt);
        let mut last = SubstepStats::default();
        for _ in 0..self.params.num_substeps {
            last = self.substep(dt)?;
        }
        Ok(last)
    }

    /// One substep of `dt` seconds.
    pub fn substep(&mut self, dt: f32) -> Result<SubstepStats, PbfError> {
        let mut times = std::mem::take(&mut self.times);
        times.time("predict", || self.predict(dt));
        times.time("neighbours", || self.find_neighbours());
        let (first, last) = times.time("density", || self.solve_density());
        times.time("velocity", || self.update_velocities(dt));
        self.times = times;
        if let Some(particle) = non_finite(&self.x, &self.v) {
            return Err(PbfError::NonFinite {
                substep: self.substeps,
                particle,
            });
        }
        self.substeps += 1;
        let stats = SubstepStats {
            dt,
            over_density_first: first,
            over_density_last: last,
            mean_neighbours: self.neighbours.mean_count() as f32,
        };
        self.sums.over_density_first += stats.over_density_first as f64;
        self.sums.over_density_last += stats.over_density_last as f64;
        self.sums.neighbours += stats.mean_neighbours as f64;
        Ok(stats)
    }

    /// Stage 1: gravity, the speed cap, the prediction and its collisions.
    pub fn predict(&mut self, dt: f32) {
        let p = &self.params;
        let g = p.gravity;
        let vmax = p.max_speed;
        self.x0.clone_from(&self.x);
        self.v0.clone_from(&self.v);
        let (planes, sphere) = (&self.planes, self.sphere.as_ref());
        let (dist, mu) = (p.collision_distance, p.dynamic_friction);
        self.x
            .par_iter_mut()
            .zip(self.v.par_iter_mut())
            .for_each(|(x, v)| {
                *v = [v[0] + dt * g[0], v[1] + dt * g[1], v[2] + dt * g[2]];
                let s = dot(*v, *v).sqrt();
                if s > vmax {
                    *v = v.map(|c| c * vmax / s);
                }
                let prev = *x;
                *x = [x[0] + dt * v[0], x[1] + dt * v[1], x[2] + dt * v[2]];
                collide(planes, sphere, x, prev, dist, mu);
            });
    }

    /// Stage 2: the neighbours of the prediction within h.
    pub fn find_neighbours(&mut self) {
        self.search.search_into(
            &self.x,
            &self.x,
            SearchParams::new(self.params.radius),
            &mut self.neighbours,
        );
    }

    /// Stage 3: the density iterations; returns the mean over-density before
    /// the first and before the last.
    pub fn solve_density(&mut self) -> (f32, f32) {
        let c = Constraint {
            neighbours: &self.neighbours,
            kernels: &self.kernels,
            rest: &self.rest,
            params: &self.params,
            planes: &self.planes,
            sphere: self.sphere.as_ref(),
        };
        let (mut first, mut last) = (0.0, 0.0);
        for it in 0..self.params.num_iterations {
            last = c.iterate(&mut self.x, &self.x0, &mut self.density);
            if it == 0 {
                first = last;
            }
        }
        (first, last)
    }

    /// Stage 4: velocities from the solved positions, vorticity confinement,
    /// XSPH, the acceleration cap.
    pub fn update_velocities(&mut self, dt: f32) {
        let inv = 1.0 / dt;
        self.v
            .par_iter_mut()
            .zip(self.x.par_iter().zip(self.x0.par_iter()))
            .for_each(|(v, (x, x0))| *v = sub(*x, *x0).map(|c| c * inv));
        let p = self.params;
        let volume = 1.0 / self.rest.density;
        if p.vorticity_confinement > 0.0 {
            vorticity_confinement(
                &self.x,
                &mut self.v,
                &self.neighbours,
                &self.kernels,
                volume,
                p.vorticity_confinement * VORTICITY_SCALE,
                dt,
                &mut self.velocity,
            );
        }
        if p.viscosity > 0.0 {
            xsph(
                &self.x,
                &mut self.v,
                &self.neighbours,
                &self.kernels,
                volume,
                p.viscosity,
                dt,
                &mut self.velocity,
            );
        }
        let dv_max = p.max_acceleration * dt;
        self.v
            .par_iter_mut()
            .zip(self.v0.par_iter())
            .for_each(|(v, v0)| {
                let d = sub(*v, *v0);
                let s = dot(d, d).sqrt();
                if s > dv_max {
                    let f = dv_max / s;
                    *v = [v0[0] + f * d[0], v0[1] + f * d[1], v0[2] + f * d[2]];
                }
            });
    }

    /// The density error of the particles farther than h from every plane
    /// (the interior, where the kernel sum is not cut off by a wall).
    pub fn interior_density_error(&self) -> DensityError {
        let h = self.params.radius;
        let mut e: Vec<f32> = self
            .density_errors()
            .into_iter()
            .zip(&self.x)
            .filter(|(_, x)| self.planes.iter().all(|p| p.distance(**x) > h))
            .map(|(e, _)| e)
            .collect();
        let n = e.len().max(1) as f64;
        let mean_signed = e.iter().map(|&e| e as f64).sum::<f64>() / n;
        e.iter_mut().for_each(|e| *e = e.abs());
        e.sort_by(f32::total_cmp);
        DensityError {
            particles: e.len(),
            mean_abs: e.iter().map(|&e| e as f64).sum::<f64>() / n,
            p99_abs: e.get(e.len() * 99 / 100).copied().unwrap_or(0.0) as f64,
            mean_signed,
        }
    }

    /// `ρ_i/ρ0 − 1` of every particle at the current positions (a fresh
    /// neighbour search; for statistics, not used by the step).
    pub fn density_errors(&self) -> Vec<f32> {
        let nb =
            micelle_core::neighbors::search_within(&self.x, SearchParams::new(self.params.radius));
        let c = Constraint {
            neighbours: &nb,
            kernels: &self.kernels,
            rest: &self.rest,
            params: &self.params,
            planes: &self.planes,
            sphere: self.sphere.as_ref(),
        };
        (0..self.x.len())
            .into_par_iter()
            .map(|i| c.density(&self.x, i) / self.rest.density - 1.0)
            .collect()
    }
}

/// Refuses mismatched or non-finite particles, naming the first.
fn check_state(x: &[[f32; 3]], v: &[[f32; 3]]) -> Result<(), PbfError> {
    if x.len() != v.len() {
        return Err(PbfError::Input(format!(
            "{} positions but {} velocities",
            x.len(),
            v.len()
        )));
    }
    if let Some(i) = non_finite(x, v) {
        return Err(PbfError::Input(format!(
            "particle {i} has a non-finite position or velocity"
        )));
    }
    Ok(())
}

/// The first particle with a non-finite position or velocity.
fn non_finite(x: &[[f32; 3]], v: &[[f32; 3]]) -> Option<usize> {
    x.iter()
        .chain(v)
        .position(|p| !p.iter().all(|c| c.is_finite()))
        .map(|i| i % x.len().max(1))
}
