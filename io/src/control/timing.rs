//! The loop's timing statistics in fixed-size storage: one status window (the last
//! [`WINDOW_SAMPLES`] latenesses for its p99) and the whole run (a histogram allocated once).

use plyfollow_core::Instant;

use super::WINDOW_SAMPLES;
use crate::msg::control::LoopStats;

/// Buckets (1 µs each) of the whole-run lateness histogram; later ticks land in the last one.
pub(super) const HISTOGRAM_BUCKETS: usize = 20_000;

/// What both the window and the whole run accumulate per tick: counts, sums and extremes.
/// `Copy` and a few words, so a reset is one assignment.
#[derive(Clone, Copy)]
pub(super) struct Accumulator {
    ticks: u64,
    periods: u64,
    period_sum_us: u64,
    period_min_us: u64,
    period_max_us: u64,
    late_sum_us: u64,
    late_max_us: u64,
    work_max_us: u64,
}

impl Accumulator {
    const EMPTY: Accumulator = Accumulator {
        ticks: 0,
        periods: 0,
        period_sum_us: 0,
        period_min_us: u64::MAX,
        period_max_us: 0,
        late_sum_us: 0,
        late_max_us: 0,
        work_max_us: 0,
    };

    fn record(&mut self, period_us: Option<u64>, late_us: u64) {
        if let Some(p) = period_us {
            self.periods += 1;
            self.period_sum_us += p;
            self.period_min_us = self.period_min_us.min(p);
            self.period_max_us = self.period_max_us.max(p);
        }
        self.ticks += 1;
        self.late_sum_us += late_us;
        self.late_max_us = self.late_max_us.max(late_us);
    }

    fn stats(&self, late_p99: f64, overruns: u64) -> LoopStats {
        let mean = |sum: u64, n: u64| if n == 0 { 0.0 } else { sum as f64 / n as f64 };
        LoopStats {
            ticks: self.ticks,
            period_mean_us: mean(self.period_sum_us, self.periods),
            period_min_us: if self.periods == 0 { 0.0 } else { self.period_min_us as f64 },
            period_max_us: self.period_max_us as f64,
            lateness_mean_us: mean(self.late_sum_us, self.ticks),
            lateness_p99_us: late_p99,
            lateness_max_us: self.late_max_us as f64,
            overruns,
            work_max_us: self.work_max_us as f64,
        }
    }
}

/// Timing of one status window, in fixed-size storage.
pub(super) struct Window {
    pub(super) start: Instant,
    acc: Accumulator,
    /// The last [`WINDOW_SAMPLES`] latenesses (µs), a ring indexed by the tick count.
    late: [u32; WINDOW_SAMPLES],
    pub(super) estimates: u64,
    pub(super) robot_states: u64,
}

impl Window {
    pub(super) fn new(start: Instant) -> Window {
        Window {
            start,
            acc: Accumulator::EMPTY,
            late: [0; WINDOW_SAMPLES],
            estimates: 0,
            robot_states: 0,
        }
    }

    /// Starts the next window. The lateness ring is not cleared: only its first
    /// `min(ticks, WINDOW_SAMPLES)` entries are read, and those are this window's. (A whole new
    /// `Window` would build a 4 KB temporary on the stack.)
    pub(super) fn reset(&mut self, start: Instant) {
        self.start = start;
        self.acc = Accumulator::EMPTY;
        self.estimates = 0;
        self.robot_states = 0;
    }

    pub(super) fn record(&mut self, period_us: Option<u64>, late_us: u64) {
        self.late[(self.acc.ticks % WINDOW_SAMPLES as u64) as usize] = late_us.min(u64::from(u32::MAX)) as u32;
        self.acc.record(period_us, late_us);
    }

    pub(super) fn record_work(&mut self, work_us: u64) {
        self.acc.work_max_us = self.acc.work_max_us.max(work_us);
    }

    pub(super) fn stats(&mut self, overruns: u64) -> LoopStats {
        let n = (self.acc.ticks as usize).min(WINDOW_SAMPLES);
        let p99 = if n == 0 {
            0.0
        } else {
            let rank = ((0.99 * n as f64).ceil() as usize).clamp(1, n) - 1;
            f64::from(*self.late[..n].select_nth_unstable(rank).1)
        };
        self.acc.stats(p99, overruns)
    }
}

/// Timing of the whole run: a lateness histogram allocated once, at construction.
pub(super) struct Totals {
    acc: Accumulator,
    histogram: Box<[u32]>,
}

impl Totals {
    pub(super) fn new() -> Totals {
        Totals {
            acc: Accumulator::EMPTY,
            histogram: vec![0; HISTOGRAM_BUCKETS].into_boxed_slice(),
        }
    }

    pub(super) fn record(&mut self, period_us: Option<u64>, late_us: u64) {
        self.acc.record(period_us, late_us);
        let b = (late_us as usize).min(HISTOGRAM_BUCKETS - 1);
        self.histogram[b] = self.histogram[b].saturating_add(1);
    }

    pub(super) fn record_work(&mut self, work_us: u64) {
        self.acc.work_max_us = self.acc.work_max_us.max(work_us);
    }

    pub(super) fn stats(&self, overruns: u64) -> LoopStats {
        let ticks = self.acc.ticks;
        let mut p99 = 0.0;
        if ticks > 0 {
            let rank = ((0.99 * ticks as f64).ceil() as u64).clamp(1, ticks);
            let mut seen = 0u64;
            for (us, count) in self.histogram.iter().enumerate() {
                seen += u64::from(*count);
                if seen >= rank {
                    // The last bucket holds every later tick: its value is the largest lateness.
                    p99 = if us == HISTOGRAM_BUCKETS - 1 {
                        self.acc.late_max_us as f64
                    } else {
                        us as f64
                    };
                    break;
                }
            }
        }
        self.acc.stats(p99, overruns)
    }
}
