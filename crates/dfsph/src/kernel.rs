//! The cubic spline kernel (Monaghan 1992) in SPlisHSPlasH's normalisation, with
//! support radius h (= 4r): `W(q) = k (6q³ - 6q² + 1)` for q ≤ ½,
//! `W(q) = 2k (1 - q)³` for ½ < q ≤ 1, with q = |x|/h and k = 8 / (π h³).

/// Cubic spline kernel of support radius `h`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CubicSpline {
    h: f32,
    inv_h: f32,
    k: f32,
    l: f32,
}

impl CubicSpline {
    /// The kernel with support radius `h` (m).
    pub fn new(h: f32) -> Self {
        let pi = std::f32::consts::PI;
        let h3 = h * h * h;
        Self {
            h,
            inv_h: 1.0 / h,
            k: 8.0 / (pi * h3),
            l: 48.0 / (pi * h3),
        }
    }

    /// Support radius h (m).
    pub fn support(&self) -> f32 {
        self.h
    }

    /// W(0) = k.
    pub fn w_zero(&self) -> f32 {
        self.k
    }

    /// W(|x|) for a distance `r` (m).
    #[inline]
    pub fn w(&self, r: f32) -> f32 {
        let q = r * self.inv_h;
        if q > 1.0 {
            0.0
        } else if q <= 0.5 {
            let q2 = q * q;
            self.k * (6.0 * q2 * q - 6.0 * q2 + 1.0)
        } else {
            let f = 1.0 - q;
            self.k * 2.0 * f * f * f
        }
    }

    /// ∇W(x) for the vector `x = x_i - x_j`: dW/dq · x / (|x| h), which points from
    /// j to i times a negative slope (so it points toward j).
    #[inline]
    pub fn grad_w(&self, x: [f32; 3]) -> [f32; 3] {
        let rl = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
        let q = rl * self.inv_h;
        if rl <= 1e-9 || q > 1.0 {
            return [0.0; 3];
        }
        let s = if q <= 0.5 {
            self.l * q * (3.0 * q - 2.0)
        } else {
            let f = 1.0 - q;
            -self.l * f * f
        };
        let c = s / (rl * self.h);
        [c * x[0], c * x[1], c * x[2]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrates_to_one_and_vanishes_at_the_support() {
        let k = CubicSpline::new(0.1);
        // ∫ W dV = ∫ 4π r² W(r) dr over [0, h].
        let n = 20000;
        let dr = 0.1 / n as f64;
        let integral: f64 = (0..n)
            .map(|i| {
                let r = (i as f64 + 0.5) * dr;
                4.0 * std::f64::consts::PI * r * r * k.w(r as f32) as f64 * dr
            })
            .sum();
        approx::assert_relative_eq!(integral, 1.0, max_relative = 1e-4);
        assert_eq!(k.w(0.1), 0.0);
        assert_eq!(k.w(0.2), 0.0);
        assert_eq!(k.w(0.0), k.w_zero());
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let k = CubicSpline::new(0.1);
        for r in [0.01f32, 0.03, 0.049, 0.051, 0.07, 0.095] {
            let x = [r * 0.6, -r * 0.8, 0.0];
            let g = k.grad_w(x);
            let e = 1e-4f32;
            let fd = (k.w(r + e) - k.w(r - e)) / (2.0 * e);
            let radial = (g[0] * 0.6 - g[1] * 0.8) as f64;
            approx::assert_relative_eq!(radial, fd as f64, max_relative = 2e-2);
            assert!(radial < 0.0, "W decreases outward");
        }
    }
}
