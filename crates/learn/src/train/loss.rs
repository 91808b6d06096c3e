//! The training losses (docs/cconv_spec.md §3; docs/method.md §5):
//! the per-step position loss, the scale cross-entropy, and the chain rule
//! through the second unrolled step.

use crate::profile::{self, Stage};

/// Loss of one step: `mean_i exp(-n_i/40) (|P_i - Q_i|² + 1e-9)^¼` for predicted
/// positions P, ground truth Q and neighbour counts n, and its gradient wrt P
/// (scaled by `scale`).
pub fn step_loss(
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    counts: &[f32],
    scale: f64,
) -> (f64, Vec<[f32; 3]>) {
    profile::timed(Stage::Loss, || {
        let n = pred.len().max(1) as f64;
        let mut loss = 0.0;
        let grad = pred
            .iter()
            .zip(gt)
            .zip(counts)
            .map(|((p, q), &c)| {
                let d = [
                    p[0] as f64 - q[0] as f64,
                    p[1] as f64 - q[1] as f64,
                    p[2] as f64 - q[2] as f64,
                ];
                let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 1e-9;
                let w = (-(c as f64) / 40.0).exp();
                loss += w * d2.powf(0.25);
                // d/dP (d2)^(1/4) = ¼ d2^(-3/4) · 2 d
                let s = scale * w / n * 0.5 * d2.powf(-0.75);
                d.map(|x| (s * x) as f32)
            })
            .collect();
        (loss / n, grad)
    })
}

/// Mean softmax cross-entropy of `logits` (n × classes) against `labels`, and its
/// gradient wrt the logits scaled by `scale`. Labels past the last class count
/// as the last class.
pub fn cross_entropy(logits: &[f32], labels: &[u8], classes: usize, scale: f64) -> (f64, Vec<f32>) {
    profile::timed(Stage::Loss, || {
        let n = labels.len().max(1) as f64;
        let mut loss = 0.0;
        let mut grad = vec![0f32; logits.len()];
        for ((l, g), &y) in logits
            .chunks_exact(classes)
            .zip(grad.chunks_exact_mut(classes))
            .zip(labels)
        {
            let y = (y as usize).min(classes - 1);
            let m = l.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
            let z: f64 = l.iter().map(|&v| (v as f64 - m).exp()).sum();
            loss += m + z.ln() - l[y] as f64;
            for (k, (gk, &lk)) in g.iter_mut().zip(l).enumerate() {
                let p = (lk as f64 - m).exp() / z;
                *gk = (scale / n * (p - (k == y) as u8 as f64)) as f32;
            }
        }
        (loss / n, grad)
    })
}

/// dL/dx1 of the 2-step unroll: step 2 starts from x1 with v1 = (x1 - x0)/dt, so
/// x*2 = 2 x1 - x0 + c and v*2 = (x1 - x0)/dt + c, and
/// `dL/dx1 = g1 + 2 dL/dx*2 + dL/dv*2 / dt` (dL/dx*2 = dL/dx2).
pub fn through_step2(g1: &[[f32; 3]], g2: &[[f32; 3]], dv2: &[[f32; 3]], dt: f32) -> Vec<[f32; 3]> {
    let inv_dt = 1.0 / dt;
    g1.iter()
        .zip(g2)
        .zip(dv2)
        .map(|((a, b), c)| std::array::from_fn(|k| a[k] + 2.0 * b[k] + inv_dt * c[k]))
        .collect()
}

/// A sample's (weighted) loss: the 2-step position loss and, for the Micelle
/// net, the scale cross-entropy.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossParts {
    /// `weight · 128 · (½ L1 + ½ L2)`.
    pub position: f64,
    /// `weight · λ · (½ CE1 + ½ CE2)` (0 for CConv).
    pub scale: f64,
}

impl LossParts {
    /// Total loss.
    pub fn total(&self) -> f64 {
        self.position + self.scale
    }
}

impl std::ops::AddAssign for LossParts {
    fn add_assign(&mut self, o: LossParts) {
        self.position += o.position;
        self.scale += o.scale;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_gradient_matches_finite_differences() {
        let pred = vec![[0.1f32, 0.2, 0.3], [0.0, -0.1, 0.05]];
        let gt = vec![[0.11f32, 0.19, 0.31], [0.02, -0.12, 0.07]];
        let counts = vec![10.0, 30.0];
        let (_, g) = step_loss(&pred, &gt, &counts, 1.0);
        for i in 0..2 {
            for k in 0..3 {
                let mut p = pred.clone();
                let e = 1e-4f32;
                p[i][k] += e;
                let (lp, _) = step_loss(&p, &gt, &counts, 1.0);
                p[i][k] -= 2.0 * e;
                let (lm, _) = step_loss(&p, &gt, &counts, 1.0);
                approx::assert_relative_eq!(
                    g[i][k] as f64,
                    (lp - lm) / (2.0 * e as f64),
                    max_relative = 2e-2
                );
            }
        }
    }

    #[test]
    fn cross_entropy_gradient_is_softmax_minus_one_hot() {
        let logits = [1.0f32, 2.0, 0.5, -1.0, 0.0, 3.0];
        let (l, g) = cross_entropy(&logits, &[1, 2], 3, 1.0);
        let lse = |a: &[f32]| a.iter().map(|v| (*v as f64).exp()).sum::<f64>().ln();
        approx::assert_relative_eq!(
            l,
            ((lse(&logits[..3]) - 2.0) + (lse(&logits[3..]) - 3.0)) / 2.0,
            max_relative = 1e-9
        );
        for r in g.chunks_exact(3) {
            approx::assert_abs_diff_eq!(r.iter().sum::<f32>(), 0.0, epsilon = 1e-6);
        }
        assert!(g[1] < 0.0 && g[5] < 0.0 && g[0] > 0.0);
    }
}
