//! The poly6 SPH kernel of Müller et al. 2003, `W(r) = 315/(64π h⁹) (h² − r²)³`
//! for r < h (0 beyond): PBF's density, XSPH and cohesion weights
//! (micelle-pbf) and SPNets' ConvSP cells (micelle-learn) both use it.

/// Poly6 of support `h`, evaluated at squared distances.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Poly6 {
    h2: f32,
    c: f32,
}

impl Poly6 {
    /// The kernel of support `h` (in any unit: `w` is then in 1/unit³).
    pub fn new(h: f32) -> Poly6 {
        Poly6 {
            h2: h * h,
            c: 315.0 / (64.0 * std::f32::consts::PI * h.powi(9)),
        }
    }

    /// `W` at squared distance `r2`.
    #[inline(always)]
    pub fn w(&self, r2: f32) -> f32 {
        if r2 >= self.h2 {
            return 0.0;
        }
        let d = self.h2 - r2;
        self.c * d * d * d
    }
}
