//! Input smoothing of the five-parameter error signal.

use crate::params::{FilterKind, FilterParams};

/// Filter state for the five deformation parameters. Fixed size, no allocation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ErrorFilter {
    kind: FilterKind,
    /// First order: `2π · cutoff`, rad/s.
    omega: f64,
    /// Butterworth coefficients `[b0, b1, b2, a1, a2]`.
    coeffs: [f64; 5],
    /// Per axis: `[x₋₁, x₋₂, y₋₁, y₋₂]`; `None` until the first sample primes it.
    state: Option<[[f64; 4]; 5]>,
}

impl ErrorFilter {
    /// A filter for the given parameters; `period_s` is the nominal sample period, used only by
    /// the Butterworth design.
    pub fn new(p: &FilterParams, period_s: f64) -> Self {
        let k = libm::tan(core::f64::consts::PI * p.cutoff_hz * period_s);
        let sqrt2 = core::f64::consts::SQRT_2;
        let norm = 1.0 / (1.0 + sqrt2 * k + k * k);
        let b0 = k * k * norm;
        ErrorFilter {
            kind: p.kind,
            omega: 2.0 * core::f64::consts::PI * p.cutoff_hz,
            coeffs: [b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - sqrt2 * k + k * k) * norm],
            state: None,
        }
    }

    /// Forgets the history: the next sample passes through unchanged and primes the filter.
    pub fn reset(&mut self) {
        self.state = None;
    }

    /// Filters one sample taken `dt_s` seconds after the previous one.
    /// A first sample (after [`ErrorFilter::reset`]) passes through unchanged, so starting to
    /// follow never begins with a transient; `dt_s == 0` returns the previous output.
    pub fn update(&mut self, x: [f64; 5], dt_s: f64) -> [f64; 5] {
        let Some(state) = self.state.as_mut() else {
            self.state = Some(core::array::from_fn(|i| [x[i]; 4]));
            return x;
        };
        if dt_s <= 0.0 {
            return core::array::from_fn(|i| state[i][2]);
        }
        match self.kind {
            FilterKind::None => {
                for (s, &xi) in state.iter_mut().zip(&x) {
                    *s = [xi; 4];
                }
                x
            }
            FilterKind::FirstOrder => {
                let alpha = 1.0 - libm::exp(-self.omega * dt_s);
                core::array::from_fn(|i| {
                    let y = state[i][2] + alpha * (x[i] - state[i][2]);
                    state[i] = [x[i], x[i], y, y];
                    y
                })
            }
            FilterKind::Butterworth2 => {
                let [b0, b1, b2, a1, a2] = self.coeffs;
                core::array::from_fn(|i| {
                    let [x1, x2, y1, y2] = state[i];
                    let y = b0 * x[i] + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2;
                    state[i] = [x[i], x1, y, y1];
                    y
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step_response(kind: FilterKind, ticks: usize) -> [f64; 2] {
        let mut f = ErrorFilter::new(&FilterParams { kind, cutoff_hz: 2.0 }, 0.008);
        f.update([0.0; 5], 0.008);
        let mut y = [0.0; 5];
        let mut at_tau = 0.0;
        for i in 0..ticks {
            y = f.update([1.0; 5], 0.008);
            if i == 9 {
                at_tau = y[0];
            }
        }
        [at_tau, y[0]]
    }

    #[test]
    fn first_order_matches_the_exponential() {
        // After 10 ticks of 8 ms = 80 ms with tau = 1/(2π·2) ≈ 79.6 ms: 1 − e^(−80/79.6).
        let [at, end] = step_response(FilterKind::FirstOrder, 500);
        let expect = 1.0 - libm::exp(-0.08 * 2.0 * 2.0 * core::f64::consts::PI);
        assert!((at - expect).abs() < 1e-12, "{at} vs {expect}");
        assert!((end - 1.0).abs() < 1e-9);
    }

    #[test]
    fn butterworth_has_unit_dc_gain_and_smooths() {
        let [at, end] = step_response(FilterKind::Butterworth2, 500);
        assert!(at > 0.05 && at < 0.6, "{at}");
        assert!((end - 1.0).abs() < 1e-9, "{end}");
    }

    #[test]
    fn first_sample_passes_through_and_none_is_identity() {
        let mut f = ErrorFilter::new(
            &FilterParams {
                kind: FilterKind::Butterworth2,
                cutoff_hz: 1.0,
            },
            0.008,
        );
        assert_eq!(f.update([0.3; 5], 0.008), [0.3; 5]);
        assert_eq!(f.update([0.3; 5], 0.008), [0.3; 5]);
        let mut g = ErrorFilter::new(
            &FilterParams {
                kind: FilterKind::None,
                cutoff_hz: 1.0,
            },
            0.008,
        );
        g.update([0.0; 5], 0.008);
        assert_eq!(g.update([0.7; 5], 0.008), [0.7; 5]);
    }
}
