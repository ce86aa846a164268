//! The loop's timing statistics in fixed-size storage: one status window (the last
//! [`WINDOW_SAMPLES`] latenesses for its p99) and the whole run (a histogram allocated once).

use plyfollow_core::Instant;

use super::WINDOW_SAMPLES;
use crate::msg::control::LoopStats;

/// Buckets of each whole-run histogram (lateness and estimate wait 1 µs each, capture → tick
/// [`CAPTURE_BUCKET_US`] each); later values land in the last one.
pub(super) const HISTOGRAM_BUCKETS: usize = 20_000;

/// The capture → tick histogram's bucket width, µs (20 000 buckets: 200 ms).
const CAPTURE_BUCKET_US: u64 = 10;

/// Estimate timings kept per status window for its medians (a 10 Hz window holds about three
/// estimates at 30 frames/s).
const ESTIMATE_SAMPLES: usize = 64;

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
    estimate_ticks: u64,
    wait_max_us: u64,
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
        estimate_ticks: 0,
        wait_max_us: 0,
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

    fn record_estimate(&mut self, wait_us: u64) {
        self.estimate_ticks += 1;
        self.wait_max_us = self.wait_max_us.max(wait_us);
    }

    fn stats(&self, late_p99: f64, overruns: u64, medians: EstimateMedians) -> LoopStats {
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
            estimate_ticks: self.estimate_ticks,
            estimate_wait_median_us: medians.wait_us,
            estimate_wait_max_us: self.wait_max_us as f64,
            capture_to_command_median_us: medians.capture_us,
        }
    }
}

/// The medians of a window's or a run's estimate timings, µs (zero without an estimate).
#[derive(Clone, Copy, Default)]
pub(super) struct EstimateMedians {
    wait_us: f64,
    capture_us: f64,
}

/// Nearest-rank index of quantile `q` among `n > 0` sorted values.
fn rank(q: f64, n: u64) -> u64 {
    ((q * n as f64).ceil() as u64).clamp(1, n) - 1
}

/// The nearest-rank `q` quantile of the first `n` entries of a ring (reordered in place).
fn ring_quantile(ring: &mut [u32], n: u64, q: f64) -> f64 {
    let n = (n as usize).min(ring.len());
    if n == 0 {
        return 0.0;
    }
    f64::from(*ring[..n].select_nth_unstable(rank(q, n as u64) as usize).1)
}

/// A histogram of µs values in fixed buckets, allocated once; values past the last bucket land
/// in it and read as the largest value seen.
struct Histogram {
    counts: Box<[u32]>,
    bucket_us: u64,
    n: u64,
    max_us: u64,
}

impl Histogram {
    fn new(buckets: usize, bucket_us: u64) -> Histogram {
        Histogram {
            counts: vec![0; buckets].into_boxed_slice(),
            bucket_us,
            n: 0,
            max_us: 0,
        }
    }

    fn record(&mut self, us: u64) {
        let b = ((us / self.bucket_us) as usize).min(self.counts.len() - 1);
        self.counts[b] = self.counts[b].saturating_add(1);
        self.n += 1;
        self.max_us = self.max_us.max(us);
    }

    /// The nearest-rank `q` quantile, to the bucket's lower edge; 0 when empty.
    fn quantile(&self, q: f64) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        let want = rank(q, self.n) + 1;
        let mut seen = 0u64;
        for (b, count) in self.counts.iter().enumerate() {
            seen += u64::from(*count);
            if seen >= want {
                return if b == self.counts.len() - 1 {
                    self.max_us as f64
                } else {
                    (b as u64 * self.bucket_us) as f64
                };
            }
        }
        self.max_us as f64
    }
}

/// Timing of one status window, in fixed-size storage.
pub(super) struct Window {
    pub(super) start: Instant,
    acc: Accumulator,
    /// The last [`WINDOW_SAMPLES`] latenesses (µs), a ring indexed by the tick count.
    late: [u32; WINDOW_SAMPLES],
    /// The last [`ESTIMATE_SAMPLES`] estimate waits and capture → tick times (µs) of the
    /// window, rings indexed by the estimate-tick count.
    wait: [u32; ESTIMATE_SAMPLES],
    capture: [u32; ESTIMATE_SAMPLES],
    pub(super) estimates: u64,
    pub(super) robot_states: u64,
}

impl Window {
    pub(super) fn new(start: Instant) -> Window {
        Window {
            start,
            acc: Accumulator::EMPTY,
            late: [0; WINDOW_SAMPLES],
            wait: [0; ESTIMATE_SAMPLES],
            capture: [0; ESTIMATE_SAMPLES],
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

    /// A tick that used a new estimate: its wait since arrival and its time since capture.
    pub(super) fn record_estimate(&mut self, wait_us: u64, capture_us: u64) {
        let i = (self.acc.estimate_ticks % ESTIMATE_SAMPLES as u64) as usize;
        self.wait[i] = wait_us.min(u64::from(u32::MAX)) as u32;
        self.capture[i] = capture_us.min(u64::from(u32::MAX)) as u32;
        self.acc.record_estimate(wait_us);
    }

    pub(super) fn stats(&mut self, overruns: u64) -> LoopStats {
        let p99 = ring_quantile(&mut self.late, self.acc.ticks, 0.99);
        let medians = EstimateMedians {
            wait_us: ring_quantile(&mut self.wait, self.acc.estimate_ticks, 0.5),
            capture_us: ring_quantile(&mut self.capture, self.acc.estimate_ticks, 0.5),
        };
        self.acc.stats(p99, overruns, medians)
    }
}

/// Timing of the whole run: histograms allocated once, at construction.
pub(super) struct Totals {
    acc: Accumulator,
    late: Histogram,
    wait: Histogram,
    capture: Histogram,
}

impl Totals {
    pub(super) fn new() -> Totals {
        Totals {
            acc: Accumulator::EMPTY,
            late: Histogram::new(HISTOGRAM_BUCKETS, 1),
            wait: Histogram::new(HISTOGRAM_BUCKETS, 1),
            capture: Histogram::new(HISTOGRAM_BUCKETS, CAPTURE_BUCKET_US),
        }
    }

    pub(super) fn record(&mut self, period_us: Option<u64>, late_us: u64) {
        self.acc.record(period_us, late_us);
        self.late.record(late_us);
    }

    pub(super) fn record_work(&mut self, work_us: u64) {
        self.acc.work_max_us = self.acc.work_max_us.max(work_us);
    }

    /// As [`Window::record_estimate`].
    pub(super) fn record_estimate(&mut self, wait_us: u64, capture_us: u64) {
        self.acc.record_estimate(wait_us);
        self.wait.record(wait_us);
        self.capture.record(capture_us);
    }

    pub(super) fn stats(&self, overruns: u64) -> LoopStats {
        let medians = EstimateMedians {
            wait_us: self.wait.quantile(0.5),
            capture_us: self.capture.quantile(0.5),
        };
        self.acc.stats(self.late.quantile(0.99), overruns, medians)
    }
}
