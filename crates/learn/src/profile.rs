//! Where training time goes, by stage (`micelle bench --train`): the leaf
//! operations of a training iteration add their wall time to one counter per
//! [`Stage`] of the profiling [`Session`] of the thread that runs them. Only
//! the outermost timed operation counts (a conv inside a timed geometry build
//! is not counted twice), so the stages are disjoint. The session belongs to
//! the thread that started it; the trainer hands it to the tasks that run a
//! batch's samples side by side ([`within`]), so their stages add up as
//! thread-seconds, and work a timed operation hands to the thread pool counts
//! in that operation. Threads outside a session (other tests, other runs)
//! never mix in. Off (the default), a timed operation costs one thread-local read.

use std::cell::{Cell, RefCell};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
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
    /// Adding the samples' gradients and the Adam update.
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

/// The counters of one profiling run: nanoseconds per stage, summed over
/// every thread that runs within it, and (last) of the [`task`]s.
#[derive(Clone, Debug, Default)]
pub struct Session(Arc<[AtomicU64; STAGES + 1]>);

impl Session {
    fn add(&self, slot: usize, seconds: f64) {
        self.0[slot].fetch_add((seconds * 1e9) as u64, Ordering::Relaxed);
    }

    fn totals(&self) -> StageTotals {
        let get = |k: usize| self.0[k].load(Ordering::Relaxed) as f64 * 1e-9;
        StageTotals {
            stages: std::array::from_fn(get),
            tasks: get(STAGES),
        }
    }
}

thread_local! {
    static CURRENT: RefCell<Option<Session>> = const { RefCell::new(None) };
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f`, adding its wall time to `stage` when this thread runs within a
/// session and no other timed operation encloses it.
pub fn timed<T>(stage: Stage, f: impl FnOnce() -> T) -> T {
    let Some(session) = current() else {
        return f();
    };
    if INSIDE.with(Cell::get) {
        return f();
    }
    INSIDE.with(|c| c.set(true));
    let t = Instant::now();
    let out = f();
    session.add(stage as usize, t.elapsed().as_secs_f64());
    INSIDE.with(|c| c.set(false));
    out
}

/// Runs `f`, a unit of work that holds timed operations and untimed glue (a
/// training sample), adding its wall time to the session's task total: the
/// glue is the tasks' time that no stage took.
pub fn task<T>(f: impl FnOnce() -> T) -> T {
    let Some(session) = current() else {
        return f();
    };
    let t = Instant::now();
    let out = f();
    session.add(STAGES, t.elapsed().as_secs_f64());
    out
}

/// Seconds per stage of a session (thread-seconds where samples ran side by
/// side), and of its tasks.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTotals {
    /// Per stage, in [`ALL`]'s order.
    pub stages: [f64; STAGES],
    /// Of the [`task`]s, stages inside them included.
    pub tasks: f64,
}

impl StageTotals {
    /// Seconds of `stage`.
    pub fn get(&self, stage: Stage) -> f64 {
        self.stages[stage as usize]
    }

    /// Seconds of all stages.
    pub fn sum(&self) -> f64 {
        self.stages.iter().sum()
    }
}

/// Starts a fresh session on this thread.
pub fn start() {
    CURRENT.with_borrow_mut(|c| *c = Some(Session::default()));
}

/// Ends this thread's session and returns its totals (zero without one).
pub fn stop() -> StageTotals {
    CURRENT
        .with_borrow_mut(Option::take)
        .map_or_else(StageTotals::default, |s| s.totals())
}

/// This thread's session, to hand to the tasks it spawns.
pub fn current() -> Option<Session> {
    CURRENT.with_borrow(Option::clone)
}

/// Runs `f` on this thread within `session` (none: unprofiled), then restores
/// the thread's own.
pub fn within<T>(session: Option<&Session>, f: impl FnOnce() -> T) -> T {
    let own = CURRENT.with_borrow_mut(|c| std::mem::replace(c, session.cloned()));
    let out = f();
    CURRENT.with_borrow_mut(|c| *c = own);
    out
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

    #[test]
    fn work_handed_to_other_threads_counts_only_within_the_session() {
        let spin = || {
            let t = Instant::now();
            while t.elapsed().as_micros() < 2000 {}
        };
        start();
        let session = current();
        std::thread::scope(|s| {
            for _ in 0..2 {
                s.spawn(|| within(session.as_ref(), || task(|| timed(Stage::Loss, spin))));
            }
            // A thread that was handed nothing stays out.
            s.spawn(|| timed(Stage::Optimizer, spin));
        });
        let p = stop();
        assert!(p.get(Stage::Loss) >= 0.004, "{p:?}");
        assert!(p.tasks >= p.get(Stage::Loss));
        assert_eq!(p.get(Stage::Optimizer), 0.0);
        assert!(current().is_none());
    }
}
