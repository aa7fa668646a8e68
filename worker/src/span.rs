//! Work and span of a planner run: how far it could scale on more threads than a machine has.
//!
//! A run is a sequence of serial steps and parallel regions (`rayon::join`, `par_iter`), each
//! region a set of independent tasks. Measured on one thread, the *work* `W` is the run's wall
//! time and the *span* `S` (critical path) is its serial time plus, per region, its longest
//! task. Any greedy scheduler on `P` threads then takes between `max(W / P, S)` and `W / P + S`
//! (Brent's bound), so the parallel efficiency `W / (P T_P)` lies between `1 / (1 + P S / W)`
//! and `min(1, W / (P S))`. Both bounds leave out the hand-over between threads at each
//! region (tens of microseconds on the development machine, docs/MODEL.md), which is why
//! [`Span::regions`] is reported too. A task that itself splits over rayon tasks reports its
//! own critical path, not its wall time (until session 29 a large kd-tree build,
//! [`crate::kdtree::KdTree::build_span_ns`]; the grown tree's insertion is serial, so its
//! span is its time).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// The thread counts the bench (section A2) and `dexopt evaluate --span` project to.
pub const PROJECTED_THREADS: [u32; 5] = [2, 8, 16, 32, 128];

/// Collects the work and span of one run; does nothing unless enabled.
#[derive(Debug, Default)]
pub(crate) struct SpanMeter {
    on: bool,
    /// Wall time inside parallel regions.
    region_wall_ns: u64,
    /// Sum over parallel regions of their longest task.
    region_span_ns: u64,
    regions: u64,
    batches: u64,
}

/// The tasks of one parallel region: their longest duration.
#[derive(Debug)]
pub(crate) struct Tasks {
    on: bool,
    longest_ns: AtomicU64,
}

impl Tasks {
    /// Tasks that are not timed (outside a measured run).
    #[cfg(test)]
    pub(crate) fn off() -> Self {
        Self {
            on: false,
            longest_ns: AtomicU64::new(0),
        }
    }

    /// Runs one task, timing it if the meter is on.
    #[inline]
    pub(crate) fn time<R>(&self, f: impl FnOnce() -> R) -> R {
        if !self.on {
            return f();
        }
        let t = Instant::now();
        let r = f();
        self.report(t.elapsed().as_nanos() as u64);
        r
    }

    /// A task that timed itself.
    #[inline]
    pub(crate) fn report(&self, ns: u64) {
        if self.on {
            self.longest_ns.fetch_max(ns, Ordering::Relaxed);
        }
    }
}

impl SpanMeter {
    pub(crate) fn new(on: bool) -> Self {
        Self {
            on,
            ..Self::default()
        }
    }

    /// Counts one batch of the run.
    #[inline]
    pub(crate) fn batch(&mut self) {
        self.batches += 1;
    }

    /// Runs one parallel region, whose tasks report through the [`Tasks`] it is given.
    #[inline]
    pub(crate) fn region<R>(&mut self, f: impl FnOnce(&Tasks) -> R) -> R {
        let tasks = Tasks {
            on: self.on,
            longest_ns: AtomicU64::new(0),
        };
        if !self.on {
            return f(&tasks);
        }
        let t = Instant::now();
        let r = f(&tasks);
        self.region_wall_ns += t.elapsed().as_nanos() as u64;
        self.region_span_ns += tasks.longest_ns.into_inner();
        self.regions += 1;
        r
    }

    /// The run's work and span, given its whole wall time (zero when the meter was off).
    pub(crate) fn finish(&self, total_s: f64) -> Span {
        if !self.on {
            return Span::default();
        }
        let serial = (total_s - self.region_wall_ns as f64 * 1e-9).max(0.0);
        Span {
            work_s: total_s,
            span_s: serial + self.region_span_ns as f64 * 1e-9,
            serial_s: serial,
            regions: self.regions,
            batches: self.batches,
        }
    }
}

/// Work and span of a run, measured when [`crate::planner::RunOptions::measure_span`] is set
/// (meaningful on one thread, where every task's time is its own).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Span {
    /// Wall time of the run.
    pub work_s: f64,
    /// Serial time plus the longest task of every parallel region.
    pub span_s: f64,
    /// The part of the span outside parallel regions.
    pub serial_s: f64,
    /// Parallel regions entered.
    pub regions: u64,
    /// Batches run.
    pub batches: u64,
}

impl Span {
    /// Whether this is the zero of a run that did not measure it.
    pub fn is_unmeasured(&self) -> bool {
        *self == Span::default()
    }

    /// Work and span of runs executed side by side (the two arms of a design): work adds,
    /// the critical path is the longer one.
    pub fn beside(self, other: Span) -> Span {
        let longer = if self.span_s >= other.span_s {
            self
        } else {
            other
        };
        Span {
            work_s: self.work_s + other.work_s,
            span_s: longer.span_s,
            serial_s: longer.serial_s,
            regions: self.regions + other.regions,
            batches: self.batches + other.batches,
        }
    }

    /// Bounds `(low, high)` on the parallel efficiency on `threads` threads under a greedy
    /// scheduler, hand-over costs left out.
    pub fn efficiency(&self, threads: u32) -> (f64, f64) {
        let p = f64::from(threads.max(1));
        if self.span_s <= 0.0 || self.work_s <= 0.0 {
            return (1.0, 1.0);
        }
        let ratio = p * self.span_s / self.work_s;
        (1.0 / (1.0 + ratio), (1.0 / ratio).min(1.0))
    }

    /// `W / S`: the most threads the run could keep busy.
    pub fn parallelism(&self) -> f64 {
        if self.span_s > 0.0 {
            self.work_s / self.span_s
        } else {
            f64::INFINITY
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn efficiency_bounds_follow_brent() {
        let s = Span {
            work_s: 10.0,
            span_s: 0.1,
            serial_s: 0.05,
            regions: 1,
            batches: 1,
        };
        // W / S = 100: at 10 threads between 1 / 1.1 and 1, at 1000 between 1 / 11 and 1/10.
        let (lo, hi) = s.efficiency(10);
        assert!((lo - 1.0 / 1.1).abs() < 1e-12 && hi == 1.0);
        let (lo, hi) = s.efficiency(1000);
        assert!((lo - 1.0 / 11.0).abs() < 1e-12 && (hi - 0.1).abs() < 1e-12);
        assert!((s.parallelism() - 100.0).abs() < 1e-9);
        let both = s.beside(Span {
            work_s: 5.0,
            span_s: 0.2,
            serial_s: 0.01,
            regions: 2,
            batches: 1,
        });
        assert_eq!(
            (
                both.work_s,
                both.span_s,
                both.serial_s,
                both.regions,
                both.batches
            ),
            (15.0, 0.2, 0.01, 3, 2)
        );
    }

    #[test]
    fn span_is_serial_time_plus_longest_tasks() {
        let mut m = SpanMeter::new(true);
        m.region(|t| {
            t.report(3_000_000);
            t.report(1_000_000);
        });
        m.region(|t| t.report(2_000_000));
        m.batch();
        // The regions' wall time here is ~0; the whole run "took" 1 s.
        let s = m.finish(1.0);
        assert_eq!((s.regions, s.batches), (2, 1));
        assert!((s.span_s - 1.005).abs() < 1e-3, "{s:?}");
        assert!((s.span_s - s.serial_s - 0.005).abs() < 1e-9, "{s:?}");
        assert_eq!(SpanMeter::new(false).finish(1.0), Span::default());
    }
}
