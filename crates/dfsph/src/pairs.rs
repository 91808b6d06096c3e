//! Per-step neighbourhood of the fluid: the fluid→fluid and fluid→wall lists with
//! the kernel values and gradients every solver stage reuses (positions do not
//! change within a step until the final position update).

use crate::boundary::AkinciBoundary;
use crate::kernel::CubicSpline;
use micelle_core::neighbors::{NeighborList, NeighborSearch, SearchParams};
use rayon::prelude::*;

/// Neighbourhood of one step.
#[derive(Clone, Debug, Default)]
pub struct Pairs {
    /// Fluid neighbours j of each fluid particle i (self excluded, |x_ij| ≤ h).
    pub fluid: NeighborList,
    /// ∇W(x_i - x_j) per fluid pair.
    pub grad: Vec<[f32; 3]>,
    /// W(x_i - x_j) per fluid pair.
    pub w: Vec<f32>,
    /// Wall neighbours k of each fluid particle.
    pub wall: NeighborList,
    /// V_k ∇W(x_i - x_k) per wall pair.
    pub wall_vgrad: Vec<[f32; 3]>,
    /// V_k W(x_i - x_k) per wall pair.
    pub wall_vw: Vec<f32>,
    search: NeighborSearch,
}

impl Pairs {
    /// Recomputes the lists and kernel terms for positions `x`.
    pub fn update(&mut self, x: &[[f32; 3]], boundary: &AkinciBoundary, kernel: &CubicSpline) {
        let h = kernel.support();
        self.search
            .search_into(x, x, SearchParams::new(h), &mut self.fluid);
        boundary.grid.query_into(
            x,
            SearchParams::new(h).ignore_query_point(false),
            &mut self.wall,
        );
        let n = x.len();
        self.grad.resize(self.fluid.num_pairs(), [0.0; 3]);
        self.w.resize(self.fluid.num_pairs(), 0.0);
        let fluid = &self.fluid;
        per_row(fluid, &mut self.grad, &mut self.w, n, |i, s, g, w| {
            let j = fluid.indices[s] as usize;
            let d = sub(x[i], x[j]);
            *g = kernel.grad_w(d);
            *w = kernel.w(fluid.dist_sq[s].sqrt());
        });
        self.wall_vgrad.resize(self.wall.num_pairs(), [0.0; 3]);
        self.wall_vw.resize(self.wall.num_pairs(), 0.0);
        let wall = &self.wall;
        per_row(
            wall,
            &mut self.wall_vgrad,
            &mut self.wall_vw,
            n,
            |i, s, g, w| {
                let k = wall.indices[s] as usize;
                let v = boundary.volume[k];
                let d = sub(x[i], boundary.pos[k]);
                *g = kernel.grad_w(d).map(|c| v * c);
                *w = v * kernel.w(wall.dist_sq[s].sqrt());
            },
        );
    }

    /// SPH density of fluid particle i (kg/m³) with fluid volume `volume` and
    /// `w0` = W(0): `ρ0 (V W(0) + V Σ_j W_ij + Σ_k V_k W_ik)`, walls by their
    /// Akinci volumes.
    pub fn density(&self, i: usize, volume: f32, density0: f32, w0: f32) -> f32 {
        let fluid: f32 = self.w[self.fluid.row_splits[i]..self.fluid.row_splits[i + 1]]
            .iter()
            .sum();
        let wall: f32 = self.wall_vw[self.wall.row_splits[i]..self.wall.row_splits[i + 1]]
            .iter()
            .sum();
        density0 * (volume * w0 + volume * fluid + wall)
    }

    /// Fluid plus wall neighbours of particle i.
    pub fn count(&self, i: usize) -> usize {
        self.fluid.count(i) + self.wall.count(i)
    }
}

/// Runs `f(i, pair_slot, &mut a[slot], &mut b[slot])` for every pair, in parallel
/// over blocks of rows (each task owns the contiguous slots of its rows).
fn per_row<A: Send, B: Send>(
    list: &NeighborList,
    a: &mut [A],
    b: &mut [B],
    _n: usize,
    f: impl Fn(usize, usize, &mut A, &mut B) + Sync,
) {
    let blocks = list
        .row_blocks_mut(a, 1, 256)
        .into_iter()
        .zip(list.row_blocks_mut(b, 1, 256));
    blocks
        .collect::<Vec<_>>()
        .into_par_iter()
        .for_each(|((r0, r1, ca), (_, _, cb))| {
            let base = list.row_splits[r0];
            for i in r0..r1 {
                for s in list.row_splits[i]..list.row_splits[i + 1] {
                    f(i, s, &mut ca[s - base], &mut cb[s - base]);
                }
            }
        });
}

#[inline(always)]
pub(crate) fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub(crate) fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
