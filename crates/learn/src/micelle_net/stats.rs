//! Statistics of the micelles of a rollout's network calls (docs/method.md §8).

use micelle_core::gridding::Micelles;

/// Micelle statistics over network calls (docs/method.md §8).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct MicelleStats {
    /// Network calls.
    pub calls: usize,
    /// Micelles summed over calls.
    pub micelles: usize,
    /// Particles summed over calls.
    pub particles: usize,
    /// Micelles per depth summed over calls.
    pub depth_histogram: Vec<usize>,
}

impl MicelleStats {
    /// Adds one call's micelles.
    pub fn add(&mut self, m: &Micelles) {
        self.calls += 1;
        self.micelles += m.len();
        self.particles += m.order.len();
        let h = m.depth_histogram();
        if self.depth_histogram.len() < h.len() {
            self.depth_histogram.resize(h.len(), 0);
        }
        for (a, b) in self.depth_histogram.iter_mut().zip(&h) {
            *a += b;
        }
    }

    /// Adds the calls of `other` (statistics of several rollouts).
    pub fn merge(&mut self, other: &MicelleStats) {
        self.calls += other.calls;
        self.micelles += other.micelles;
        self.particles += other.particles;
        if self.depth_histogram.len() < other.depth_histogram.len() {
            self.depth_histogram.resize(other.depth_histogram.len(), 0);
        }
        for (a, b) in self.depth_histogram.iter_mut().zip(&other.depth_histogram) {
            *a += b;
        }
    }

    /// Mean micelles per call.
    pub fn mean_micelles(&self) -> f64 {
        self.micelles as f64 / self.calls.max(1) as f64
    }

    /// Mean particles per micelle.
    pub fn mean_size(&self) -> f64 {
        self.particles as f64 / self.micelles.max(1) as f64
    }
}
