//! The velocity passes after a substep's position solve (docs/pbf.md,
//! "Velocity passes"), each Jacobi over the particles, with the SPH volume
//! `V = 1/ρ0` of a particle at rest:
//!
//! - vorticity confinement (Macklin & Müller 2013, eq. 15–16, with Fedkiw et
//!   al. 2001's length scale h so that the strength is dimensionless):
//!   `ω_i = Σ_j V ∇W_ij × (v_j − v_i)`, `η_i = Σ_j V (|ω_j| − |ω_i|) ∇W_ij`,
//!   `v_i += dt · ε_F h (η̂_i × ω_i)` with Fedkiw's `ε_F = vorticityConfinement
//!   / 40` ([`VORTICITY_SCALE`]);
//! - XSPH viscosity (eq. 17): `v_i += dt · viscosity · Σ_j V (v_j − v_i) W_ij`.

use crate::kernel::Kernels;
use crate::planes::{dot, sub};
use micelle_core::NeighborList;
use rayon::prelude::*;

/// Buffers of the velocity passes, kept between substeps.
#[derive(Clone, Debug, Default)]
pub struct VelocityScratch {
    omega: Vec<[f32; 3]>,
    /// |ω| of each particle.
    omega_len: Vec<f32>,
    /// `∇W(x_ij)` of each pair slot, from the curl pass for the η pass.
    grads: Vec<[f32; 3]>,
    out: Vec<[f32; 3]>,
}

/// Rows per rayon task of the passes that fill per-pair data.
const ROWS: usize = 256;

/// Fedkiw's ε per unit of FleX's `vorticityConfinement`. FleX's own scaling
/// is closed; this one makes the DamBreak's 40 Fedkiw's ε = 1, inside the
/// range where the dam break stays a liquid (docs/pbf.md, "Vorticity": at
/// ε_F = 0–2 it settles alike, at ε_F = 40 it boils into a gas).
pub const VORTICITY_SCALE: f32 = 1.0 / 40.0;

#[inline(always)]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
fn axpy(y: &mut [f32; 3], a: f32, x: [f32; 3]) {
    y[0] += a * x[0];
    y[1] += a * x[1];
    y[2] += a * x[2];
}

/// Vorticity confinement of Fedkiw strength `eps` over `dt` on velocities
/// `v` at positions `x`; `volume` = 1/ρ0.
pub fn vorticity_confinement(
    x: &[[f32; 3]],
    v: &mut [[f32; 3]],
    nb: &NeighborList,
    k: &Kernels,
    volume: f32,
    eps: f32,
    dt: f32,
    s: &mut VelocityScratch,
) {
    let n = x.len();
    s.omega.resize(n, [0.0; 3]);
    s.grads.resize(nb.num_pairs(), [0.0; 3]);
    let vs: &[[f32; 3]] = v;
    let split = |i: usize| nb.row_splits[i];
    nb.row_blocks_mut(&mut s.grads, 1, ROWS)
        .into_par_iter()
        .zip(s.omega.par_chunks_mut(ROWS))
        .for_each(|((r0, _, grads), omega)| {
            for (o, w) in omega.iter_mut().enumerate() {
                let i = r0 + o;
                let slots = split(i) - split(r0)..split(i + 1) - split(r0);
                let mut acc = [0.0f32; 3];
                for (&j, g) in nb.neighbors(i).iter().zip(&mut grads[slots]) {
                    let j = j as usize;
                    let d = sub(x[i], x[j]);
                    *g = k.grad(d, dot(d, d).sqrt());
                    axpy(&mut acc, volume, cross(*g, sub(vs[j], vs[i])));
                }
                *w = acc;
            }
        });
    s.omega_len.clear();
    s.omega_len
        .extend(s.omega.iter().map(|w| dot(*w, *w).sqrt()));
    let (omega, omega_len, grads) = (&s.omega, &s.omega_len, &s.grads);
    let scale = dt * eps * k.support();
    v.par_iter_mut().enumerate().for_each(|(i, vi)| {
        let wi = omega[i];
        let ai = omega_len[i];
        let mut eta = [0.0f32; 3];
        let slots = split(i)..split(i + 1);
        for (&j, g) in nb.neighbors(i).iter().zip(&grads[slots]) {
            axpy(&mut eta, volume * (omega_len[j as usize] - ai), *g);
        }
        let len = dot(eta, eta).sqrt();
        if len > 1e-12 {
            let nrm = eta.map(|c| c / len);
            axpy(vi, scale, cross(nrm, wi));
        }
    });
}

/// XSPH viscosity at rate `viscosity` (1/s) over `dt` on velocities `v`.
pub fn xsph(
    x: &[[f32; 3]],
    v: &mut [[f32; 3]],
    nb: &NeighborList,
    k: &Kernels,
    volume: f32,
    viscosity: f32,
    dt: f32,
    s: &mut VelocityScratch,
) {
    s.out.resize(x.len(), [0.0; 3]);
    let vs: &[[f32; 3]] = v;
    let c = dt * viscosity * volume;
    s.out.par_iter_mut().enumerate().for_each(|(i, out)| {
        let mut o = vs[i];
        for &j in nb.neighbors(i) {
            let j = j as usize;
            let d = sub(x[i], x[j]);
            axpy(&mut o, c * k.w(dot(d, d)), sub(vs[j], vs[i]));
        }
        *out = o;
    });
    v.copy_from_slice(&s.out);
}

#[cfg(test)]
mod tests {
    use super::*;
    use micelle_core::neighbors::{SearchParams, search_within};

    fn cloud() -> Vec<[f32; 3]> {
        let mut x = Vec::new();
        for i in 0..8 {
            for j in 0..8 {
                for l in 0..8 {
                    x.push([i as f32 * 0.05, j as f32 * 0.05, l as f32 * 0.05]);
                }
            }
        }
        x
    }

    #[test]
    fn a_uniform_velocity_is_left_alone_by_both_passes() {
        let x = cloud();
        let k = Kernels::new(0.1);
        let nb = search_within(&x, SearchParams::new(0.1));
        let mut v = vec![[0.3, -0.2, 0.1]; x.len()];
        let mut s = VelocityScratch::default();
        vorticity_confinement(&x, &mut v, &nb, &k, 1.0 / 8000.0, 40.0, 0.01, &mut s);
        xsph(&x, &mut v, &nb, &k, 1.0 / 8000.0, 2.0, 0.01, &mut s);
        for vi in &v {
            assert!(
                (vi[0] - 0.3).abs() < 1e-6 && (vi[1] + 0.2).abs() < 1e-6,
                "{vi:?}"
            );
        }
    }

    #[test]
    fn xsph_pulls_a_fast_particle_toward_its_neighbours_and_keeps_momentum() {
        let x = cloud();
        let k = Kernels::new(0.1);
        let nb = search_within(&x, SearchParams::new(0.1));
        let mut v = vec![[0.0; 3]; x.len()];
        let fast = 4 * 64 + 4 * 8 + 4;
        v[fast] = [1.0, 0.0, 0.0];
        let mut s = VelocityScratch::default();
        xsph(&x, &mut v, &nb, &k, 1.0 / 8000.0, 2.0, 0.01, &mut s);
        assert!(v[fast][0] < 1.0 && v[fast][0] > 0.9, "{:?}", v[fast]);
        let total: f32 = v.iter().map(|v| v[0]).sum();
        assert!((total - 1.0).abs() < 1e-5, "{total}");
    }

    #[test]
    fn a_rigid_rotation_has_twice_its_angular_velocity_as_vorticity() {
        let x = cloud();
        let k = Kernels::new(0.1);
        let nb = search_within(&x, SearchParams::new(0.1));
        let c = [0.175f32; 3];
        // v = Ω × (x − c) with Ω = (0, 0, 1): curl 2Ω.
        let v: Vec<[f32; 3]> = x
            .iter()
            .map(|p| [-(p[1] - c[1]), p[0] - c[0], 0.0])
            .collect();
        let mut s = VelocityScratch::default();
        let mut w = v.clone();
        // ε = 0 leaves v and fills ω.
        vorticity_confinement(&x, &mut w, &nb, &k, 0.05f32.powi(3), 0.0, 0.01, &mut s);
        let mid = 4 * 64 + 4 * 8 + 4;
        let o = s.omega[mid];
        assert!((o[2] - 2.0).abs() < 0.1 && o[0].abs() < 1e-3, "{o:?}");
        assert_eq!(w, v);
    }
}
