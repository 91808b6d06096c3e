//! Adam and DeepLagrangianFluids' learning-rate schedule (docs/cconv_spec.md §3).

use super::Trainable;

/// Adam (Kingma & Ba 2015) with PyTorch's conventions: `eps` outside the square
/// root, bias-corrected moments.
#[derive(Clone, Debug)]
pub struct Adam {
    /// First moments, one buffer per parameter tensor.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
    /// Steps taken.
    pub t: u64,
    /// β1. Default 0.9.
    pub beta1: f32,
    /// β2. Default 0.999.
    pub beta2: f32,
    /// ε. DLF: 1e-6.
    pub eps: f32,
    /// The run keeps the moments in bf16 (they were rounded at least once), so
    /// a checkpoint stores them so.
    pub moments_in_bf16: bool,
}

impl Adam {
    /// Zero moments for the parameters of `net`.
    pub fn new<M: Trainable>(net: &M) -> Adam {
        let sizes: Vec<usize> = net.named_params().iter().map(|p| p.2.len()).collect();
        Adam {
            m: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            v: sizes.iter().map(|&n| vec![0.0; n]).collect(),
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-6,
            moments_in_bf16: false,
        }
    }

    /// Rounds both moments to bfloat16 (nearest, ties to even). Done every few
    /// hundred updates, not each one: a β2 = 0.999 increment of v is below
    /// bf16's resolution, so rounding every step would freeze v.
    pub fn round_moments_to_bf16(&mut self) {
        use crate::bf16::{from_bf16, to_bf16};
        for x in self.m.iter_mut().chain(&mut self.v).flatten() {
            *x = from_bf16(to_bf16(*x));
        }
        self.moments_in_bf16 = true;
    }

    /// One update of `net` with gradient `grad` and learning rate `lr`.
    pub fn step<M: Trainable>(&mut self, net: &mut M, grad: &mut M, lr: f32) {
        self.t += 1;
        let bc1 = 1.0 - (self.beta1 as f64).powi(self.t as i32);
        let bc2 = 1.0 - (self.beta2 as f64).powi(self.t as i32);
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        for (((p, g), m), v) in net
            .params_mut()
            .into_iter()
            .zip(grad.params_mut())
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            for i in 0..p.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                let mh = m[i] as f64 / bc1;
                let vh = v[i] as f64 / bc2;
                p[i] -= (lr as f64 * mh / (vh.sqrt() + eps as f64)) as f32;
            }
        }
    }
}

/// DLF's piecewise-constant learning-rate factor, with the milestones at 50 %,
/// 60 %, …, 90 % of `total` iterations (25k…45k of 50k).
pub fn lr_factor(iteration: u64, total: u64) -> f32 {
    let frac = iteration as f64 / total.max(1) as f64;
    let halvings = [0.5, 0.6, 0.7, 0.8, 0.9]
        .iter()
        .filter(|&&m| frac > m)
        .count();
    0.5f32.powi(halvings as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_halves_like_dlf() {
        assert_eq!(lr_factor(25_000, 50_000), 1.0);
        assert_eq!(lr_factor(25_001, 50_000), 0.5);
        assert_eq!(lr_factor(49_999, 50_000), 0.03125);
    }
}
