//! SPNets' ConvSP as a filter basis (Schenck & Fox, CoRL 2018; the definition
//! of SmoothParticleNets' `compute_kernel_cells`, docs/baselines.md §ConvSP): a
//! K × K × K lattice of cells around the output point, cell c centred at
//! r_c = (idx_c − ⌊K/2⌋)·dilation, and each neighbour at relative position d
//! weighted on cell c by the SPH kernel W(‖d − r_c‖, H) where that distance is
//! under H (poly6, SmoothParticleNets' default: 315 / (64 π H⁹) (H² − r²)³),
//! times the particle's volume V: ConvSP's callers multiply the features by
//! m/ρ to make the sum an SPH interpolation, which is V here. The sum is not
//! normalised.

use super::basis::FilterBasis;
use micelle_core::poly6::Poly6;

/// ConvSP's cells: `K` per axis (odd), their spacing and the kernel's support
/// in units of the search radius R, which must reach H + ⌊K/2⌋·dilation·√3, and
/// the particles' volume in units of R³.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SphCells<const K: usize> {
    /// Spacing of the cell centres / R.
    pub dilation: f32,
    /// The SPH kernel's support H / R.
    pub support: f32,
    /// A particle's volume V / R³.
    pub volume: f32,
    /// Poly6 of support H / R.
    kernel: Poly6,
}

impl<const K: usize> SphCells<K> {
    /// Cells `dilation` apart with support `support` (both / R) for particles of
    /// `volume` (/ R³); panics for an even K or a lattice the radius R does not
    /// cover.
    pub fn new(dilation: f32, support: f32, volume: f32) -> Self {
        assert!(
            K % 2 == 1,
            "ConvSP needs an odd number of cells per axis, not {K}"
        );
        let reach = support + (K / 2) as f32 * dilation * 3f32.sqrt();
        assert!(
            dilation > 0.0 && support > 0.0 && reach <= 1.0 + 1e-6,
            "cells {dilation} apart with support {support} reach {reach} R: past the search radius"
        );
        SphCells {
            dilation,
            support,
            volume,
            kernel: Poly6::new(support),
        }
    }

    /// W_poly6(r, H) for r and H in units of R (W in 1/R³).
    #[inline(always)]
    pub fn poly6(&self, r: f32) -> f32 {
        self.kernel.w(r * r)
    }

    /// Centre of cell `c` (index ix + K (iy + K iz)) / R.
    #[inline(always)]
    pub fn centre(&self, c: usize) -> [f32; 3] {
        let half = (K / 2) as f32;
        [c % K, (c / K) % K, c / (K * K)].map(|i| (i as f32 - half) * self.dilation)
    }
}

impl<const K: usize> FilterBasis for SphCells<K> {
    const TAPS: usize = K * K * K;

    fn cells(&self) -> usize {
        K * K * K
    }

    #[inline(always)]
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]) {
        let u = d.map(|x| x * inv_radius);
        for (c, (cell, w)) in cells.iter_mut().zip(weights.iter_mut()).enumerate() {
            let r_c = self.centre(c);
            let e = [0, 1, 2].map(|a| u[a] - r_c[a]);
            *cell = c as u16;
            // V W: both in units of R, their product has none (0 beyond H).
            *w = self.kernel.w(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) * self.volume;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poly6_integrates_to_one_and_vanishes_at_the_support() {
        let s = SphCells::<3>::new(0.3, 0.4, 1.0);
        assert_eq!(s.poly6(0.4), 0.0);
        assert_eq!(s.poly6(0.5), 0.0);
        // ∫ W dV = ∫ 4π r² W(r) dr = 1 (a normalised SPH kernel).
        let n = 20_000;
        let dr = 0.4 / n as f64;
        let total: f64 = (0..n)
            .map(|k| {
                let r = (k as f64 + 0.5) * dr;
                4.0 * std::f64::consts::PI * r * r * s.poly6(r as f32) as f64 * dr
            })
            .sum();
        approx::assert_abs_diff_eq!(total, 1.0, epsilon = 1e-4);
    }

    #[test]
    fn each_cell_weighs_the_kernel_around_its_centre() {
        let s = SphCells::<3>::new(0.3, 0.4, 0.037);
        assert_eq!(s.centre(13), [0.0; 3]);
        assert_eq!(s.centre(0), [-0.3, -0.3, -0.3]);
        assert_eq!(s.centre(1 + 3 * 2), [0.0, 0.3, -0.3]);
        let r = 0.15f32;
        // A neighbour at cell 14's centre (0.3, 0, 0): W(0) there, W(0.3) on the
        // centre cell.
        let c14 = s.centre(14);
        let (mut cells, mut w) = ([0u16; 27], [0f32; 27]);
        s.pair_taps(c14.map(|x| x * r), 1.0 / r, &mut cells, &mut w);
        approx::assert_relative_eq!(w[14], s.poly6(0.0) * 0.037, max_relative = 1e-5);
        approx::assert_relative_eq!(w[13], s.poly6(0.3) * 0.037, max_relative = 1e-5);
        // Cells farther than H get nothing.
        let far = (0..27).filter(|&c| {
            let e = [0, 1, 2].map(|a| c14[a] - s.centre(c)[a]);
            (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() >= 0.4
        });
        for c in far {
            assert_eq!(w[c], 0.0, "cell {c}");
        }
    }

    #[test]
    #[should_panic(expected = "past the search radius")]
    fn a_lattice_past_the_radius_is_refused() {
        SphCells::<3>::new(0.5, 0.5, 1.0);
    }
}
