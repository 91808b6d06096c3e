//! Implicit viscosity of Bender & Koschier 2017 (TVCG, "Divergence-free SPH for
//! incompressible and viscous fluids", §4) as SPlisHSPlasH implements it: the
//! strain rate D_i (6 components, Voigt order xx yy zz xy xz yz) is driven toward
//! the target `(1 - ν) D_i` by velocity impulses, solved by Jacobi iterations with
//! the inverse of each particle's 6×6 viscosity matrix; walls add an XSPH-like
//! friction `a_i -= (0.1 ν / dt) (ρ0 V_k / ρ_i) v_i W_ik`.

use crate::pairs::{Pairs, sub};
use rayon::prelude::*;

/// Parameters of the viscosity solve.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ViscosityParams {
    /// ν, the dimensionless viscosity coefficient (strain-rate reduction per
    /// step). Default 0.01.
    pub viscosity: f32,
    /// Iteration cap. Default 200 (the DLF scenes' `viscoMaxIter`).
    pub max_iterations: usize,
    /// Bound on the mean absolute strain-rate residual (1/s). Default 0.05.
    pub max_error: f32,
}

impl Default for ViscosityParams {
    fn default() -> Self {
        Self {
            viscosity: 0.01,
            max_iterations: 200,
            max_error: 0.05,
        }
    }
}

/// Per-particle state of the solver.
#[derive(Clone, Debug, Default)]
pub struct ViscosityScratch {
    target: Vec<[f32; 6]>,
    kinv: Vec<[[f32; 6]; 6]>,
    lambda: Vec<[f32; 6]>,
}

/// The 6×3 map from a kernel gradient to strain-rate components (times 2 on the
/// diagonal, as SPlisHSPlasH writes it): `T(g) u = [2 u_x g_x, 2 u_y g_y,
/// 2 u_z g_z, u_x g_y + u_y g_x, u_x g_z + u_z g_x, u_y g_z + u_z g_y]`.
#[inline]
fn strain(u: [f32; 3], g: [f32; 3]) -> [f32; 6] {
    [
        2.0 * u[0] * g[0],
        2.0 * u[1] * g[1],
        2.0 * u[2] * g[2],
        u[0] * g[1] + u[1] * g[0],
        u[0] * g[2] + u[2] * g[0],
        u[1] * g[2] + u[2] * g[1],
    ]
}

/// Columns of T(g) as 3 vectors of length 6 (T(g) e_x, T(g) e_y, T(g) e_z).
#[inline]
fn t_columns(g: [f32; 3]) -> [[f32; 6]; 3] {
    [
        [2.0 * g[0], 0.0, 0.0, g[1], g[2], 0.0],
        [0.0, 2.0 * g[1], 0.0, g[0], 0.0, g[2]],
        [0.0, 0.0, 2.0 * g[2], 0.0, g[0], g[1]],
    ]
}

/// Tᵀ(g) λ: the velocity direction of a strain-rate impulse λ.
#[inline]
fn t_transpose(g: [f32; 3], l: [f32; 6]) -> [f32; 3] {
    [
        2.0 * g[0] * l[0] + g[1] * l[3] + g[2] * l[4],
        2.0 * g[1] * l[1] + g[0] * l[3] + g[2] * l[5],
        2.0 * g[2] * l[2] + g[0] * l[4] + g[1] * l[5],
    ]
}

/// Strain rate of particle i: `(0.5/ρ_i) Σ_j m T(∇W_ij)(v_j - v_i)` (with T's
/// factor 2 on the diagonal).
#[inline]
fn strain_rate(pairs: &Pairs, mass: f32, rho_i: f32, v: &[[f32; 3]], i: usize) -> [f32; 6] {
    let mut s = [0.0f32; 6];
    for k in pairs.fluid.row_splits[i]..pairs.fluid.row_splits[i + 1] {
        let j = pairs.fluid.indices[k] as usize;
        let d = strain(sub(v[j], v[i]), pairs.grad[k]);
        for c in 0..6 {
            s[c] += mass * d[c];
        }
    }
    s.map(|c| 0.5 / rho_i * c)
}

/// Inverse of a 6×6 matrix by Gauss–Jordan elimination with partial pivoting, in
/// f64; `None` if (nearly) singular.
fn invert6(m: &[[f32; 6]; 6]) -> Option<[[f32; 6]; 6]> {
    let mut a = [[0f64; 12]; 6];
    for r in 0..6 {
        for c in 0..6 {
            a[r][c] = m[r][c] as f64;
        }
        a[r][6 + r] = 1.0;
    }
    for col in 0..6 {
        let piv = (col..6).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].abs() < 1e-30 {
            return None;
        }
        a.swap(col, piv);
        let inv = 1.0 / a[col][col];
        for c in 0..12 {
            a[col][c] *= inv;
        }
        for r in 0..6 {
            if r != col {
                let f = a[r][col];
                if f != 0.0 {
                    for c in 0..12 {
                        a[r][c] -= f * a[col][c];
                    }
                }
            }
        }
    }
    let mut out = [[0f32; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            out[r][c] = a[r][6 + c] as f32;
        }
    }
    Some(out)
}

/// Determinant of a 6×6 matrix (f64 LU), for SPlisHSPlasH's singularity test.
fn det6(m: &[[f32; 6]; 6]) -> f64 {
    let mut a = [[0f64; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            a[r][c] = m[r][c] as f64;
        }
    }
    let mut det = 1.0;
    for col in 0..6 {
        let piv = (col..6)
            .max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))
            .unwrap_or(col);
        if a[piv][col] == 0.0 {
            return 0.0;
        }
        if piv != col {
            a.swap(col, piv);
            det = -det;
        }
        det *= a[col][col];
        for r in col + 1..6 {
            let f = a[r][col] / a[col][col];
            for c in col..6 {
                a[r][c] -= f * a[col][c];
            }
        }
    }
    det
}

/// The viscosity matrix K_i = (1/ρ_i) [Σ_j G_j G_jᵀ + G_i G_iᵀ] with
/// G_j = (0.5 m / ρ_i) T(∇W_ij) and G_i = -Σ_j G_j, inverted after diagonal
/// preconditioning; a singular matrix gives K⁻¹ = 0 (no viscosity for particle i).
fn viscosity_factor(pairs: &Pairs, mass: f32, rho_i: f32, i: usize) -> [[f32; 6]; 6] {
    let mut k = [[0f32; 6]; 6];
    let mut gi = [[0f32; 6]; 3];
    let s = 0.5 * mass / rho_i;
    let add_outer = |k: &mut [[f32; 6]; 6], cols: &[[f32; 6]; 3]| {
        for r in 0..6 {
            for c in 0..6 {
                k[r][c] +=
                    (cols[0][r] * cols[0][c] + cols[1][r] * cols[1][c] + cols[2][r] * cols[2][c])
                        / rho_i;
            }
        }
    };
    for p in pairs.fluid.row_splits[i]..pairs.fluid.row_splits[i + 1] {
        let cols = t_columns(pairs.grad[p]).map(|col| col.map(|v| s * v));
        for a in 0..3 {
            for r in 0..6 {
                gi[a][r] -= cols[a][r];
            }
        }
        add_outer(&mut k, &cols);
    }
    add_outer(&mut k, &gi);
    let dinv: [f32; 6] = std::array::from_fn(|l| {
        if k[l][l].abs() < 1e-6 {
            1.0
        } else {
            1.0 / k[l][l]
        }
    });
    let mut pre = [[0f32; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            pre[r][c] = dinv[r] * k[r][c];
        }
    }
    if det6(&pre).abs() < 1e-6 {
        return [[0.0; 6]; 6];
    }
    let Some(mut inv) = invert6(&pre) else {
        return [[0.0; 6]; 6];
    };
    for r in 0..6 {
        for c in 0..6 {
            inv[r][c] *= dinv[c];
        }
    }
    inv
}

/// Runs the viscosity solve: updates `v` in place and adds the wall friction to
/// `accel`. Returns the iterations used.
pub fn viscosity_solve(
    pairs: &Pairs,
    mass: f32,
    density0: f32,
    dt: f32,
    density: &[f32],
    v: &mut [[f32; 3]],
    accel: &mut [[f32; 3]],
    scratch: &mut ViscosityScratch,
    vp: ViscosityParams,
) -> usize {
    let n = v.len();
    scratch.target.resize(n, [0.0; 6]);
    scratch.kinv.resize(n, [[0.0; 6]; 6]);
    scratch.lambda.resize(n, [0.0; 6]);
    {
        let vel = &*v;
        scratch
            .kinv
            .par_iter_mut()
            .zip(scratch.target.par_iter_mut())
            .enumerate()
            .with_min_len(128)
            .for_each(|(i, (kinv, target))| {
                *kinv = viscosity_factor(pairs, mass, density[i], i);
                *target =
                    strain_rate(pairs, mass, density[i], vel, i).map(|c| (1.0 - vp.viscosity) * c);
            });
    }
    let mut iterations = 0;
    while iterations < vp.max_iterations {
        let vel = &*v;
        let abs_sum: f64 = scratch
            .lambda
            .par_iter_mut()
            .enumerate()
            .with_min_len(256)
            .map(|(i, l)| {
                let d = strain_rate(pairs, mass, density[i], vel, i);
                let c: [f32; 6] = std::array::from_fn(|k| d[k] - scratch.target[i][k]);
                let err: f64 = c.iter().map(|x| x.abs() as f64).sum();
                let kinv = &scratch.kinv[i];
                *l = std::array::from_fn(|r| -(0..6).map(|k| kinv[r][k] * c[k]).sum::<f32>());
                err
            })
            .sum();
        let avg_error = abs_sum / (6.0 * n.max(1) as f64);
        let lambda = &scratch.lambda;
        v.par_iter_mut()
            .enumerate()
            .with_min_len(256)
            .for_each(|(i, vi)| {
                let rho_i = density[i];
                for p in pairs.fluid.row_splits[i]..pairs.fluid.row_splits[i + 1] {
                    let j = pairs.fluid.indices[p] as usize;
                    let rho_j = density[j];
                    let comb: [f32; 6] = std::array::from_fn(|k| {
                        mass / (rho_i * rho_i) * lambda[i][k]
                            + mass / (rho_j * rho_j) * lambda[j][k]
                    });
                    let dv = t_transpose(pairs.grad[p], comb);
                    for c in 0..3 {
                        vi[c] -= mass * 0.5 * dv[c];
                    }
                }
            });
        iterations += 1;
        if avg_error < vp.max_error as f64 {
            break;
        }
    }
    // Wall friction (XSPH form) on the final velocities; static walls (v_k = 0).
    let vel = &*v;
    accel
        .par_iter_mut()
        .enumerate()
        .with_min_len(256)
        .for_each(|(i, a)| {
            let scale = -(1.0 / dt) * 0.1 * vp.viscosity * density0 / density[i];
            for p in pairs.wall.row_splits[i]..pairs.wall.row_splits[i + 1] {
                let w = pairs.wall_vw[p];
                for c in 0..3 {
                    a[c] += scale * w * vel[i][c];
                }
            }
        });
    iterations
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_and_determinant() {
        let mut m = [[0f32; 6]; 6];
        for r in 0..6 {
            for c in 0..6 {
                m[r][c] = if r == c {
                    4.0 + r as f32
                } else {
                    0.3 * (r as f32 - c as f32).sin()
                };
            }
        }
        let inv = invert6(&m).unwrap();
        for r in 0..6 {
            for c in 0..6 {
                let v: f32 = (0..6).map(|k| m[r][k] * inv[k][c]).sum();
                approx::assert_abs_diff_eq!(v, if r == c { 1.0 } else { 0.0 }, epsilon = 1e-5);
            }
        }
        let diag: f64 = (0..6).map(|r| 4.0 + r as f64).product();
        assert!((det6(&m) / diag - 1.0).abs() < 0.05);
        assert_eq!(det6(&[[0.0; 6]; 6]), 0.0);
    }

    #[test]
    fn strain_and_its_transpose_are_adjoint() {
        let g = [0.3f32, -0.7, 1.1];
        let u = [0.5f32, 0.25, -2.0];
        let l = [1.0f32, -2.0, 0.5, 3.0, -1.0, 0.25];
        let lhs: f32 = strain(u, g).iter().zip(&l).map(|(a, b)| a * b).sum();
        let tt = t_transpose(g, l);
        let rhs: f32 = (0..3).map(|k| u[k] * tt[k]).sum();
        approx::assert_relative_eq!(lhs, rhs, max_relative = 1e-6);
        let cols = t_columns(g);
        let viacols: [f32; 6] = std::array::from_fn(|r| (0..3).map(|k| cols[k][r] * u[k]).sum());
        assert_eq!(viacols, strain(u, g));
    }
}
