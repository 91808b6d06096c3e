//! Where training time goes, by stage (`micelle bench --train`): the leaf
//! operations of a training iteration add their wall time to one counter per
//! [`Stage`] while profiling is on for the thread that runs them. Only the
//! outermost timed operation counts (a conv inside a timed geometry build is
//! not counted twice), so the stages are disjoint and the rest of an iteration
//! is "other". The state is per thread: the training loop's thread is
//! profiled, work it hands to the thread pool counts in the operation that
//! handed it over, and other threads (other tests, other runs) never mix in.
//! Off (the default), a timed operation costs one thread-local read.

use std::cell::Cell;
use std::time::Instant;

/// A stage of a training iteration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Drawing a sample: choosing the window, rotating, input noise.
    Sample,
    /// Neighbour searches and conv / micelle geometry.
    SearchGeometry,
    /// Micelle gridding (training micelles and scale labels).
    Gridding,
    /// Continuous convolutions, forward (CConv and M-CConv).
    ForwardConvs,
    /// Dense layers, forward.
    ForwardDense,
    /// Continuous convolutions, backward (dkernel, dbias, dfeatures).
    BackwardConvs,
    /// Dense layers, backward.
    BackwardDense,
    /// Position loss and scale cross-entropy with their gradients.
    Loss,
    /// The Adam update.
    Optimizer,
}

const STAGES: usize = 9;

/// Every stage, in report order.
pub const ALL: [Stage; STAGES] = [
    Stage::Sample,
    Stage::SearchGeometry,
    Stage::Gridding,
    Stage::ForwardConvs,
    Stage::ForwardDense,
    Stage::BackwardConvs,
    Stage::BackwardDense,
    Stage::Loss,
    Stage::Optimizer,
];

impl Stage {
    /// Its name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Sample => "sample",
            Stage::SearchGeometry => "search_geometry",
            Stage::Gridding => "gridding",
            Stage::ForwardConvs => "forward_convs",
            Stage::ForwardDense => "forward_dense",
            Stage::BackwardConvs => "backward_convs",
            Stage::BackwardDense => "backward_dense",
            Stage::Loss => "loss",
            Stage::Optimizer => "optimizer",
        }
    }
}

thread_local! {
    static ON: Cell<bool> = const { Cell::new(false) };
    static INSIDE: Cell<bool> = const { Cell::new(false) };
    static SECONDS: Cell<[f64; STAGES]> = const { Cell::new([0.0; STAGES]) };
}

/// Runs `f`, adding its wall time to `stage` when this thread is profiling and
/// no other timed operation encloses it.
pub fn timed<T>(stage: Stage, f: impl FnOnce() -> T) -> T {
    if !ON.with(Cell::get) || INSIDE.with(Cell::get) {
        return f();
    }
    INSIDE.with(|c| c.set(true));
    let t = Instant::now();
    let out = f();
    let dt = t.elapsed().as_secs_f64();
    SECONDS.with(|c| {
        let mut s = c.get();
        s[stage as usize] += dt;
        c.set(s);
    });
    INSIDE.with(|c| c.set(false));
    out
}

/// Seconds per stage since the last [`start`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTotals(pub [f64; STAGES]);

impl StageTotals {
    /// Seconds of `stage`.
    pub fn get(&self, stage: Stage) -> f64 {
        self.0[stage as usize]
    }

    /// Seconds of all stages.
    pub fn sum(&self) -> f64 {
        self.0.iter().sum()
    }
}

/// Zeroes this thread's counters and turns its profiling on.
pub fn start() {
    SECONDS.with(|c| c.set([0.0; STAGES]));
    ON.with(|c| c.set(true));
}

/// Turns this thread's profiling off and returns its totals since [`start`].
pub fn stop() -> StageTotals {
    ON.with(|c| c.set(false));
    StageTotals(SECONDS.with(Cell::get))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nested_operations_count_once_and_nothing_counts_when_off() {
        let spin = || {
            let t = Instant::now();
            while t.elapsed().as_micros() < 2000 {}
        };
        timed(Stage::Loss, spin);
        start();
        timed(Stage::SearchGeometry, || {
            spin();
            timed(Stage::ForwardConvs, spin);
        });
        let p = stop();
        timed(Stage::Loss, spin);
        assert!(p.get(Stage::SearchGeometry) >= 0.004);
        assert_eq!(p.get(Stage::ForwardConvs), 0.0);
        assert_eq!(p.get(Stage::Loss), 0.0);
        assert_eq!(p.sum(), p.get(Stage::SearchGeometry));
    }
}
