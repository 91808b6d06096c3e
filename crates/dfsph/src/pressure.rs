//! The pressure solvers of DFSPH (Bender & Koschier 2017, "Divergence-free SPH for
//! incompressible and viscous fluids", TVCG; [BK17]) in SPlisHSPlasH's form: a
//! relaxed Jacobi iteration on `p_i / ρ_i²` with the DFSPH factor as inverse
//! diagonal, `p_i ← max(p_i - ω (s_i - Σ_j a_ij p_j) α_i, 0)` with ω = ½, so that
//! only compression (or positive divergence) is corrected, warm-started from half
//! of the previous step's values.
//!
//! ω = ½ with the clamp on p (rather than ω = 1 with the clamp on the residual,
//! the other form found in SPlisHSPlasH's sources) is what SPlisHSPlasH 2.19 runs:
//! with it this solver needs the same iterations as pysplishsplash 2.19 on the
//! same states — 60 density and 4 divergence iterations for the first two steps
//! of a resting block, 2.114 / 2.293 density and 1.000 / 1.023 divergence
//! iterations per step on the two reference scenes against 2.116 / 2.295 and
//! 1.000 / 1.023 logged there — where the unrelaxed form needs half as many.
//!
//! Both solves — constant density (Algorithm 3) and divergence-free (Algorithm 2)
//! — share [`pressure_accel`] and [`aij_pj`]; they differ in the source term and
//! the time scaling.

use crate::pairs::{Pairs, dot};
use rayon::prelude::*;

/// Threshold below which pressure values and factor denominators count as zero
/// (SPlisHSPlasH's `m_eps`).
pub const EPS: f32 = 1e-5;

/// Particles with fewer neighbours (fluid + wall) start the divergence solve at
/// zero pressure and are left out of its error, as in SPlisHSPlasH (particle
/// deficiency at the free surface). Their pressures are still iterated.
pub const MIN_NEIGHBORS_DIVERGENCE: usize = 20;

/// The DFSPH factor of [BK17] Eq. (11), without ρ0 (SPlisHSPlasH's multiphase form):
/// `α_i = 1 / (Σ_j |V_j ∇W_ij|² + |Σ_j V_j ∇W_ij + Σ_k V_k ∇W_ik|²)`, 0 when the
/// denominator is below [`EPS`].
pub fn compute_factors(pairs: &Pairs, volume: f32, factor: &mut [f32]) {
    factor
        .par_iter_mut()
        .enumerate()
        .with_min_len(256)
        .for_each(|(i, f)| {
            let mut sum = 0.0f32;
            let mut grad_i = [0.0f32; 3];
            for s in pairs.fluid.row_splits[i]..pairs.fluid.row_splits[i + 1] {
                let g = pairs.grad[s].map(|c| volume * c);
                sum += dot(g, g);
                for a in 0..3 {
                    grad_i[a] += g[a];
                }
            }
            for s in pairs.wall.row_splits[i]..pairs.wall.row_splits[i + 1] {
                for a in 0..3 {
                    grad_i[a] += pairs.wall_vgrad[s][a];
                }
            }
            sum += dot(grad_i, grad_i);
            *f = if sum > EPS { 1.0 / sum } else { 0.0 };
        });
}

/// Pressure acceleration from the values `p` (= p/ρ²):
/// `a_i = -Σ_j V_j (p_i + p_j) ∇W_ij - Σ_k V_k p_i ∇W_ik` (walls only push, with
/// the fluid particle's own pressure: Akinci 2012 mirroring).
pub fn pressure_accel(pairs: &Pairs, volume: f32, p: &[f32], accel: &mut [[f32; 3]]) {
    accel
        .par_iter_mut()
        .enumerate()
        .with_min_len(256)
        .for_each(|(i, a)| {
            let pi = p[i];
            let mut acc = [0.0f32; 3];
            for s in pairs.fluid.row_splits[i]..pairs.fluid.row_splits[i + 1] {
                let psum = pi + p[pairs.fluid.indices[s] as usize];
                if psum.abs() > EPS {
                    for c in 0..3 {
                        acc[c] -= volume * psum * pairs.grad[s][c];
                    }
                }
            }
            if pi.abs() > EPS {
                for s in pairs.wall.row_splits[i]..pairs.wall.row_splits[i + 1] {
                    for c in 0..3 {
                        acc[c] -= pi * pairs.wall_vgrad[s][c];
                    }
                }
            }
            *a = acc;
        });
}

/// `Σ_j a_ij p_j` without the time factor: the density change rate the current
/// pressure accelerations cause, `V Σ_j (a_i - a_j)·∇W_ij + Σ_k V_k a_i·∇W_ik`
/// ([BK17] Eq. (12), right-hand side).
#[inline]
pub fn aij_pj(pairs: &Pairs, volume: f32, accel: &[[f32; 3]], i: usize) -> f32 {
    let ai = accel[i];
    let mut fluid = 0.0f32;
    for s in pairs.fluid.row_splits[i]..pairs.fluid.row_splits[i + 1] {
        let aj = accel[pairs.fluid.indices[s] as usize];
        fluid += dot([ai[0] - aj[0], ai[1] - aj[1], ai[2] - aj[2]], pairs.grad[s]);
    }
    let mut wall = 0.0f32;
    for s in pairs.wall.row_splits[i]..pairs.wall.row_splits[i + 1] {
        wall += dot(ai, pairs.wall_vgrad[s]);
    }
    volume * fluid + wall
}

/// `V Σ_j (v_i - v_j)·∇W_ij + Σ_k V_k v_i·∇W_ik`: the relative density change rate
/// of particle i (static walls).
#[inline]
pub fn density_change(pairs: &Pairs, volume: f32, v: &[[f32; 3]], i: usize) -> f32 {
    aij_pj(pairs, volume, v, i)
}

/// Outcome of one solve.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SolveStats {
    /// Iterations run.
    pub iterations: usize,
    /// Average error after the last iteration, in the solver's unit (kg/m³ for
    /// density, kg/(m³ s) for divergence).
    pub avg_error: f32,
    /// Whether the error bound was met.
    pub converged: bool,
}

/// Work arrays shared by the two solves.
#[derive(Clone, Debug, Default)]
pub struct SolverScratch {
    /// Source term per particle (ρ_adv/ρ0 or dρ/dt / ρ0).
    pub density_adv: Vec<f32>,
    /// Pressure accelerations of the current iterate.
    pub accel: Vec<[f32; 3]>,
}

/// Relaxation ω of the Jacobi sweeps (see the module docs).
pub const RELAXATION: f32 = 0.5;

/// One relaxed Jacobi sweep, `p_i ← max(p_i - ω r_i α_i, 0)` with the residual
/// `r_i = s_i - scale·Σ_j a_ij p_j` (`α_i` already holds the time scaling);
/// returns Σ_i -ρ0 min(r_i, 0) over the particles not `uncounted`, the summed
/// compression error. An uncounted particle is still updated: SPlisHSPlasH
/// leaves the divergence error of a particle with too few neighbours out of the
/// sum, but iterates its pressure like any other's.
fn jacobi_sweep(
    pairs: &Pairs,
    volume: f32,
    density0: f32,
    scale: f32,
    source: impl Fn(usize) -> f32 + Sync,
    uncounted: impl Fn(usize) -> bool + Sync,
    factor: &[f32],
    scratch: &mut SolverScratch,
    p: &mut [f32],
) -> f64 {
    pressure_accel(pairs, volume, p, &mut scratch.accel);
    let accel = &scratch.accel;
    p.par_iter_mut()
        .enumerate()
        .with_min_len(256)
        .map(|(i, pi)| {
            let residual = source(i) - aij_pj(pairs, volume, accel, i) * scale;
            *pi = (*pi - RELAXATION * residual * factor[i]).max(0.0);
            if uncounted(i) {
                0.0
            } else {
                -(density0 * residual.min(0.0)) as f64
            }
        })
        .sum()
}

/// Parameters of one solve.
#[derive(Clone, Copy, Debug)]
pub struct SolveParams {
    /// Time step (s).
    pub dt: f32,
    /// Rest density ρ0 (kg/m³).
    pub density0: f32,
    /// Fluid particle volume V (m³).
    pub volume: f32,
    /// Iterations always run.
    pub min_iterations: usize,
    /// Iteration cap.
    pub max_iterations: usize,
    /// Error bound in percent (of ρ0, or of ρ0/dt for the divergence).
    pub max_error_percent: f32,
    /// Start from half of the previous step's pressures.
    pub warm_start: bool,
}

/// Constant-density solve ([BK17] Algorithm 3): on return `v` holds the velocities
/// after the pressure accelerations, `p` the pressures times dt² (for the next
/// warm start), and `factor` is scaled by 1/dt².
pub fn pressure_solve(
    pairs: &Pairs,
    density: &[f32],
    factor: &mut [f32],
    p: &mut [f32],
    v: &mut [[f32; 3]],
    scratch: &mut SolverScratch,
    sp: SolveParams,
) -> SolveStats {
    let n = v.len();
    let (dt, vol, rho0) = (sp.dt, sp.volume, sp.density0);
    let inv_dt2 = 1.0 / (dt * dt);
    scratch.density_adv.resize(n, 0.0);
    scratch.accel.resize(n, [0.0; 3]);
    {
        let vel = &*v;
        scratch
            .density_adv
            .par_iter_mut()
            .zip(factor.par_iter_mut())
            .zip(p.par_iter_mut())
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, ((adv, f), pi))| {
                *adv = density[i] / rho0 + dt * density_change(pairs, vol, vel, i);
                *f *= inv_dt2;
                *pi = if sp.warm_start {
                    if *adv > 1.0 {
                        0.5 * pi.min(0.00025) * inv_dt2
                    } else {
                        0.0
                    }
                } else {
                    -(1.0 - *adv).min(0.0) * *f
                };
            });
    }
    let eta = sp.max_error_percent * 0.01 * rho0;
    let mut stats = SolveStats::default();
    let mut converged = false;
    while (!converged || stats.iterations < sp.min_iterations)
        && stats.iterations < sp.max_iterations
    {
        let adv = std::mem::take(&mut scratch.density_adv);
        let err = jacobi_sweep(
            pairs,
            vol,
            rho0,
            dt * dt,
            |i| 1.0 - adv[i],
            |_| false,
            factor,
            scratch,
            p,
        );
        scratch.density_adv = adv;
        stats.avg_error = (err / n.max(1) as f64) as f32;
        converged = stats.avg_error <= eta;
        stats.iterations += 1;
    }
    stats.converged = converged;
    integrate_accel(pairs, vol, p, scratch, v, dt);
    p.par_iter_mut().for_each(|pi| *pi *= dt * dt);
    stats
}

/// Divergence-free solve ([BK17] Algorithm 2): on return `v` is (nearly)
/// divergence free, `pv` holds the pressures times dt, `factor` is unchanged.
///
/// As in SPlisHSPlasH 2.19, the source of the sweeps is the raw density change
/// rate of every particle; its clamp to compression and the deficiency cut
/// decide only the warm start and which errors count. Sweeping with the clamped,
/// cut rate instead leaves splash particles uncorrected: the fluid then kept
/// about 25 % more kinetic energy after an impact than SPlisHSPlasH's, and one
/// step from a splash differed from pysplishsplash's by up to 0.11 m/s far from
/// the walls (tests/splishsplash.rs; now < 1e-4).
pub fn divergence_solve(
    pairs: &Pairs,
    factor: &mut [f32],
    pv: &mut [f32],
    v: &mut [[f32; 3]],
    scratch: &mut SolverScratch,
    sp: SolveParams,
) -> SolveStats {
    let n = v.len();
    let (dt, vol, rho0) = (sp.dt, sp.volume, sp.density0);
    let inv_dt = 1.0 / dt;
    scratch.density_adv.resize(n, 0.0);
    scratch.accel.resize(n, [0.0; 3]);
    let deficient = |i: usize| pairs.count(i) < MIN_NEIGHBORS_DIVERGENCE;
    {
        let vel = &*v;
        scratch
            .density_adv
            .par_iter_mut()
            .zip(factor.par_iter_mut())
            .zip(pv.par_iter_mut())
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, ((adv, f), pi))| {
                *adv = density_change(pairs, vol, vel, i);
                // Only the start value sees the clamped, deficiency-cut rate;
                // the sweeps use the raw one (SPlisHSPlasH clamps a copy).
                let d = if deficient(i) { 0.0 } else { adv.max(0.0) };
                *f *= inv_dt;
                *pi = if sp.warm_start {
                    if d > 0.0 {
                        0.5 * pi.min(0.5) * inv_dt
                    } else {
                        0.0
                    }
                } else {
                    d * *f
                };
            });
    }
    let eta = inv_dt * sp.max_error_percent * 0.01 * rho0;
    let mut stats = SolveStats::default();
    let mut converged = false;
    while (!converged || stats.iterations < sp.min_iterations.max(1))
        && stats.iterations < sp.max_iterations
    {
        let adv = std::mem::take(&mut scratch.density_adv);
        let err = jacobi_sweep(
            pairs,
            vol,
            rho0,
            dt,
            |i| -adv[i],
            deficient,
            factor,
            scratch,
            pv,
        );
        scratch.density_adv = adv;
        stats.avg_error = (err / n.max(1) as f64) as f32;
        converged = stats.avg_error <= eta;
        stats.iterations += 1;
    }
    stats.converged = converged;
    integrate_accel(pairs, vol, pv, scratch, v, dt);
    factor.par_iter_mut().for_each(|f| *f *= dt);
    pv.par_iter_mut().for_each(|pi| *pi *= dt);
    stats
}

/// `v += dt · a(p)`.
fn integrate_accel(
    pairs: &Pairs,
    volume: f32,
    p: &[f32],
    scratch: &mut SolverScratch,
    v: &mut [[f32; 3]],
    dt: f32,
) {
    pressure_accel(pairs, volume, p, &mut scratch.accel);
    let accel = &scratch.accel;
    v.par_iter_mut().zip(accel.par_iter()).for_each(|(vi, a)| {
        for c in 0..3 {
            vi[c] += dt * a[c];
        }
    });
}
