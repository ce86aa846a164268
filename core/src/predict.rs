//! The predictive law's tracker: where the person's grasp frame H is in the UR base frame, and
//! how fast it moves.
//!
//! Every accepted estimate gives H's pose in base at its capture instant,
//! `T_BH = T_BF(captured) · T_FR · T_RH` (the latency compensation's anchor): the robot's own
//! motion is taken out, so what is left is the person's. A constant-velocity Kalman filter per
//! coordinate tracks it: three translations, and three components of a small rotation vector
//! about a reference orientation that is moved to the estimate before every update (an
//! error-state filter on SO(3): the rotation vector never grows beyond one update's change, so
//! it stays far from the ±π ambiguity, and its rate is H's angular velocity in base). State and
//! covariance are six 2-vectors and six symmetric 2×2 matrices: fixed size, no allocation.
//!
//! The model: the person's acceleration is white noise of standard deviation
//! `acceleration_sigma` per update interval (the discrete white-noise acceleration model), the
//! estimate's error white noise of standard deviation `measurement_sigma`. Larger acceleration
//! or smaller measurement noise: a faster, noisier velocity.

use crate::params::PredictiveParams;
use crate::time::{Duration, Instant};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// One coordinate's state `[position, velocity]` and covariance `[p00, p01, p11]`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Axis1 {
    x: [f64; 2],
    p: [f64; 3],
}

impl Axis1 {
    fn start(pos: f64, r: f64, v_sigma: f64) -> Self {
        Axis1 {
            x: [pos, 0.0],
            p: [r, 0.0, v_sigma * v_sigma],
        }
    }

    /// Time update over `dt` seconds with acceleration standard deviation `sa`.
    fn predict(&mut self, dt: f64, sa: f64) {
        let [p00, p01, p11] = self.p;
        let q = sa * sa;
        let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
        self.x[0] += dt * self.x[1];
        self.p = [
            p00 + 2.0 * dt * p01 + dt2 * p11 + q * dt4 / 4.0,
            p01 + dt * p11 + q * dt3 / 2.0,
            p11 + q * dt2,
        ];
    }

    /// Measurement update with measurement `z` of variance `r`; returns the innovation.
    fn correct(&mut self, z: f64, r: f64) -> f64 {
        let [p00, p01, p11] = self.p;
        let s = p00 + r;
        let (k0, k1) = (p00 / s, p01 / s);
        let innovation = z - self.x[0];
        self.x[0] += k0 * innovation;
        self.x[1] += k1 * innovation;
        // Joseph-free form is fine here: the gains are exact for this 2-state filter and the
        // result is symmetric by construction.
        self.p = [(1.0 - k0) * p00, (1.0 - k0) * p01, p11 - k1 * p01];
        innovation
    }
}

/// The tracked motion of H, predicted to an instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GraspMotion {
    /// H's predicted pose in base.
    pub pose: Isometry3<f64>,
    /// H's linear velocity in base, m/s (already faded for the estimate's age).
    pub linear: Vector3<f64>,
    /// H's angular velocity in base, rad/s (already faded for the estimate's age).
    pub angular: Vector3<f64>,
    /// The fade factor applied, 1 (fresh) … 0 (stale).
    pub fade: f64,
}

/// Tracker of H's pose and velocity in base. See the module docs.
#[derive(Clone, Copy, Debug)]
pub struct GraspTracker {
    params: PredictiveParams,
    /// Restart (velocity zero) when two estimates' captures are further apart than this.
    max_gap: Duration,
    /// Full feedforward up to this age; faded linearly to zero at `max_gap`.
    fade_after: Duration,
    axes: [Axis1; 6],
    /// Orientation the three rotation coordinates are relative to (left perturbation).
    rotation_ref: UnitQuaternion<f64>,
    /// Capture instant of the last update; `None` before the first or after a reset.
    at: Option<Instant>,
    /// Capture instant of the track's first estimate.
    started: Instant,
    /// The newest estimate of H's pose itself (not the filter's), which the prediction starts
    /// from: the filter's position lags a moving person by its own dynamics, and inside the
    /// proportional term's loop that lag costs phase; the estimate lags only by its delay,
    /// which the extrapolation covers.
    measured: Isometry3<f64>,
}

/// Standard deviation of the velocity a restarted tracker assumes, m/s and rad/s: a person may
/// already be walking when tracking starts; the filter's own dynamics take it from there.
const START_SPEED_SIGMA: [f64; 2] = [0.1, 0.2];

/// A new track feeds forward from zero, rising linearly to full over this span from its first
/// capture: its first velocities are the difference of two noisy estimates (a 57 mrad/s jolt
/// of the turn rate when following starts, in SIL, without it).
pub const TRACK_WARM_UP: Duration = Duration::from_millis(500);

impl GraspTracker {
    /// A tracker with the law's parameters; `max_gap` is the age at which an estimate counts as
    /// stale (`watchdog.hold_after_us`).
    pub fn new(params: PredictiveParams, max_gap: Duration) -> Self {
        GraspTracker {
            params,
            max_gap,
            fade_after: if params.fade_after_us < max_gap {
                params.fade_after_us
            } else {
                max_gap
            },
            axes: [Axis1::default(); 6],
            rotation_ref: UnitQuaternion::identity(),
            at: None,
            started: Instant::ZERO,
            measured: Isometry3::identity(),
        }
    }

    /// Forgets the motion: the next estimate starts the track again at rest.
    pub fn reset(&mut self) {
        self.at = None;
    }

    fn sigma(&self, i: usize) -> (f64, f64) {
        let p = &self.params;
        if i < 3 {
            (p.acceleration_sigma.linear, p.measurement_sigma.linear)
        } else {
            (p.acceleration_sigma.angular, p.measurement_sigma.angular)
        }
    }

    /// Takes H's pose in base at `captured`. Captures must increase (the controller drops
    /// out-of-order estimates before they get here); a gap longer than the stale age restarts
    /// the track at rest, since what the person did in between is unknown.
    pub fn update(&mut self, captured: Instant, h: &Isometry3<f64>) {
        let gap = self.at.and_then(|t| captured.checked_duration_since(t));
        let Some(gap) = gap.filter(|g| *g <= self.max_gap && g.micros > 0) else {
            let t = h.translation.vector;
            self.rotation_ref = h.rotation;
            self.axes = core::array::from_fn(|i| {
                let (_, r) = self.sigma(i);
                let pos = if i < 3 { t[i] } else { 0.0 };
                Axis1::start(pos, r * r, START_SPEED_SIGMA[i / 3])
            });
            self.at = Some(captured);
            self.started = captured;
            self.measured = *h;
            return;
        };
        let dt = gap.as_secs_f64();
        for i in 0..6 {
            let (sa, _) = self.sigma(i);
            self.axes[i].predict(dt, sa);
        }
        // Move the rotation reference to the predicted orientation, so the measured rotation
        // vector is the small difference between prediction and estimate.
        let phi = Vector3::new(self.axes[3].x[0], self.axes[4].x[0], self.axes[5].x[0]);
        self.rotation_ref = UnitQuaternion::from_scaled_axis(phi) * self.rotation_ref;
        let z_rot = (h.rotation * self.rotation_ref.inverse()).scaled_axis();
        let t = h.translation.vector;
        for i in 0..6 {
            let (_, r) = self.sigma(i);
            if i >= 3 {
                self.axes[i].x[0] = 0.0;
            }
            let z = if i < 3 { t[i] } else { z_rot[i - 3] };
            self.axes[i].correct(z, r * r);
        }
        self.at = Some(captured);
        self.measured = *h;
    }

    /// The fade factor for an estimate `age` old: 1 up to `fade_after_us`, falling linearly to 0
    /// at the stale age.
    fn fade(&self, age: Duration) -> f64 {
        if age <= self.fade_after {
            return 1.0;
        }
        let span = self.max_gap.micros.saturating_sub(self.fade_after.micros);
        if span == 0 || age >= self.max_gap {
            return 0.0;
        }
        1.0 - (age.micros - self.fade_after.micros) as f64 / span as f64
    }

    /// `∫₀^age fade(τ) dτ`, seconds: how far the faded velocity carries the prediction.
    fn faded_span_s(&self, age: Duration) -> f64 {
        let a = self.fade_after.as_secs_f64();
        let h = self.max_gap.as_secs_f64();
        let t = age.as_secs_f64();
        if t <= a {
            t
        } else if t >= h {
            a + (h - a) / 2.0
        } else {
            let u = t - a;
            a + u - u * u / (2.0 * (h - a))
        }
    }

    /// H's motion predicted to `now`: the newest estimate's pose extrapolated with the tracked
    /// velocity, the velocity faded for the age of the newest estimate and for a track younger
    /// than [`TRACK_WARM_UP`]. `None` before the first estimate, or for a `now` before it.
    pub fn predict(&self, now: Instant) -> Option<GraspMotion> {
        let at = self.at?;
        let age = now.checked_duration_since(at)?;
        let warm = (at.saturating_duration_since(self.started).micros as f64 / TRACK_WARM_UP.micros as f64).min(1.0);
        let fade = self.fade(age) * warm;
        // A young track's velocity carries the prediction as little as it feeds forward.
        let span = self.faded_span_s(age) * warm;
        let vel = |i: usize| self.axes[i].x[1];
        let moved = Vector3::new(vel(0), vel(1), vel(2)) * span;
        let turned = UnitQuaternion::from_scaled_axis(Vector3::new(vel(3), vel(4), vel(5)) * span);
        Some(GraspMotion {
            pose: Isometry3::from_parts(
                Translation3::from(self.measured.translation.vector + moved),
                turned * self.measured.rotation,
            ),
            linear: Vector3::new(vel(0), vel(1), vel(2)) * fade,
            angular: Vector3::new(vel(3), vel(4), vel(5)) * fade,
            fade,
        })
    }

    /// The tracked velocity `[vx, vy, vz, wx, wy, wz]` in base at the last update (unfaded).
    pub fn velocity(&self) -> Option<[f64; 6]> {
        self.at?;
        Some(core::array::from_fn(|i| self.axes[i].x[1]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::{LinAng, PredictiveParams};

    fn tracker() -> GraspTracker {
        let p = PredictiveParams {
            fade_after_us: Duration::from_millis(100),
            ..PredictiveParams::default()
        };
        GraspTracker::new(p, Duration::from_millis(250))
    }

    fn pose(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, 0.2, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 3.0),
        )
    }

    #[test]
    fn a_steady_walk_and_turn_are_tracked_and_extrapolated() {
        let mut t = tracker();
        let (v, w) = (0.15, 0.3);
        for k in 0..90u64 {
            let s = k as f64 / 30.0;
            t.update(Instant::from_micros(1_000_000 + k * 33_333), &pose(v * s, w * s));
        }
        let vel = t.velocity().unwrap();
        assert!((vel[0] - v).abs() < 1e-3 && vel[1].abs() < 1e-6, "{vel:?}");
        assert!((vel[5] - w).abs() < 1e-3 && vel[3].abs() < 1e-6, "{vel:?}");
        // 50 ms after the last capture: the pose has moved on by v · 50 ms.
        let last = Instant::from_micros(1_000_000 + 89 * 33_333);
        let m = t.predict(last + Duration::from_millis(50)).unwrap();
        let s = 89.0 / 30.0 + 0.05;
        assert!((m.pose.translation.x - v * s).abs() < 1e-4, "{}", m.pose.translation.x);
        assert!(m.pose.rotation.angle_to(&pose(v * s, w * s).rotation) < 1e-4);
        assert_eq!(m.fade, 1.0);
    }

    #[test]
    fn the_velocity_fades_with_the_estimates_age_and_restarts_after_a_gap() {
        let mut t = tracker();
        for k in 0..60u64 {
            t.update(Instant::from_micros(k * 33_333), &pose(0.1 * k as f64 / 30.0, 0.0));
        }
        let last = Instant::from_micros(59 * 33_333);
        let fresh = t.predict(last + Duration::from_millis(100)).unwrap();
        let half = t.predict(last + Duration::from_millis(175)).unwrap();
        let stale = t.predict(last + Duration::from_millis(250)).unwrap();
        assert_eq!(fresh.fade, 1.0);
        assert!((half.fade - 0.5).abs() < 1e-9, "{}", half.fade);
        assert_eq!(stale.fade, 0.0);
        assert!(stale.linear.norm() == 0.0);
        // The prediction stops moving once faded out: 100 ms full, then half of 150 ms.
        let far = t.predict(last + Duration::from_secs(5)).unwrap();
        let expect = t.predict(last).unwrap().pose.translation.x + t.velocity().unwrap()[0] * 0.175;
        assert!((far.pose.translation.x - expect).abs() < 1e-12);
        // A gap beyond the stale age: the track starts again at rest, and feeds forward from
        // nothing, in full only after the warm-up.
        let restart = last + Duration::from_millis(300);
        t.update(restart, &pose(0.5, 0.0));
        assert_eq!(t.velocity().unwrap()[0], 0.0);
        assert_eq!(t.predict(restart).unwrap().fade, 0.0);
        t.update(restart + Duration::from_millis(250), &pose(0.5, 0.0));
        assert!((t.predict(restart + Duration::from_millis(250)).unwrap().fade - 0.5).abs() < 1e-9);
        t.update(restart + TRACK_WARM_UP, &pose(0.5, 0.0));
        assert_eq!(t.predict(restart + TRACK_WARM_UP).unwrap().fade, 1.0);
    }

    #[test]
    fn noise_alone_gives_a_small_velocity() {
        // A person standing still, estimates with white noise of the configured 1 mm: the
        // tracked speed's spread, and its worst over 20 s. With the default acceleration
        // sigma (0.1 m/s²) the filter passes about 3.4 mm/s of speed per mm of white noise
        // (18 mm/s at 1 m/s²), below the feedforward's dead band of 10 mm/s; the simulator's
        // CNN, standing still, is 0.5-0.9 mm and correlated frame to frame.
        let p = PredictiveParams {
            measurement_sigma: LinAng {
                linear: 0.001,
                angular: 0.005,
            },
            ..PredictiveParams::default()
        };
        let mut t = GraspTracker::new(p, Duration::from_millis(250));
        let mut rng = 0x1234_5678_9abc_def0u64;
        let mut normal = || {
            let mut s = 0.0;
            for _ in 0..12 {
                rng ^= rng >> 12;
                rng ^= rng << 25;
                rng ^= rng >> 27;
                s += (rng.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
            }
            s - 6.0
        };
        let (mut worst, mut sum2, mut n): (f64, f64, f64) = (0.0, 0.0, 0.0);
        for k in 0..600u64 {
            t.update(Instant::from_micros(k * 33_333), &pose(0.001 * normal(), 0.005 * normal()));
            if k > 30 {
                let v = t.velocity().unwrap()[0];
                worst = worst.max(libm::fabs(v));
                sum2 += v * v;
                n += 1.0;
            }
        }
        let sigma = libm::sqrt(sum2 / n);
        assert!(sigma > 0.002 && sigma < 0.005 && worst < 0.015, "σ {sigma} m/s, worst {worst} m/s");
    }
}

/// How fast the guard forgets a reversal of the feedforward, s (its count decays by 1/e in this
/// time).
pub const GUARD_MEMORY_S: f64 = 1.5;
/// Reversals within about [`GUARD_MEMORY_S`] that mean the feedforward oscillates: a person
/// wandering at 0.2 Hz reverses every 2.5 s (a steady count of about 1.2), the limit cycles
/// seen in SIL at 1.4–1.7 Hz three times a second (a count above 4).
pub const GUARD_REVERSALS: f64 = 3.0;
/// Time for an oscillating axis's feedforward to fade out, and for it to come back once the
/// reversals stop, s.
pub const GUARD_FADE_S: [f64; 2] = [0.25, 2.0];

/// Guards the feedforward against a limit cycle of its own making.
///
/// The feedforward differentiates the estimated grasp pose, and the estimate of a moving ply
/// is not the estimate of a still one: where a model over-reads the motion the robot itself
/// causes, the feedforward feeds the robot's motion back with a gain above one and the loop
/// oscillates (SIL: the shipped CNN on the stiffer prepreg, ±100 mm/s at 1.4 Hz). A person does
/// not reverse three times a second, so per axis of R the guard counts the reversals of the
/// feedforward's sign (a count that decays with [`GUARD_MEMORY_S`]); above [`GUARD_REVERSALS`]
/// the axis's feedforward fades to zero, and it returns slowly once the count has decayed. It
/// only ever scales the feedforward down, so every property of the limits holds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OscillationGuard {
    count: [f64; 5],
    sign: [i8; 5],
    weight: [f64; 5],
}

impl Default for OscillationGuard {
    fn default() -> Self {
        Self::new()
    }
}

impl OscillationGuard {
    /// A guard with full weight and no reversals seen.
    pub const fn new() -> Self {
        OscillationGuard {
            count: [0.0; 5],
            sign: [0; 5],
            weight: [1.0; 5],
        }
    }

    /// Takes this tick's feedforward (after its dead band), `dt_s` after the previous tick, and
    /// returns it scaled by the guard's weight per axis. Only values beyond `swing` per axis
    /// count as a sign (the feedforward's dead band: the noise of a person standing still
    /// flickers just past the band, and its reversals are not a limit cycle).
    pub fn apply(&mut self, ff: [f64; 5], swing: [f64; 5], dt_s: f64) -> [f64; 5] {
        let dt = if dt_s > 0.0 { dt_s } else { 0.0 };
        let decay = libm::exp(-dt / GUARD_MEMORY_S);
        core::array::from_fn(|i| {
            self.count[i] *= decay;
            let s: i8 = if ff[i] > swing[i] {
                1
            } else if ff[i] < -swing[i] {
                -1
            } else {
                0
            };
            if s != 0 {
                if self.sign[i] != 0 && s != self.sign[i] {
                    self.count[i] += 1.0;
                }
                self.sign[i] = s;
            }
            let w = &mut self.weight[i];
            *w = if self.count[i] > GUARD_REVERSALS {
                (*w - dt / GUARD_FADE_S[0]).max(0.0)
            } else {
                (*w + dt / GUARD_FADE_S[1]).min(1.0)
            };
            ff[i] * *w
        })
    }

    /// The weight per axis, 0 (faded out) … 1.
    pub fn weights(&self) -> [f64; 5] {
        self.weight
    }
}

#[cfg(test)]
mod guard_tests {
    use super::*;

    fn run(freq_hz: f64, secs: f64) -> f64 {
        let mut g = OscillationGuard::new();
        let dt = 0.008;
        for k in 0..(secs / dt) as usize {
            let v = 0.1 * libm::sin(2.0 * core::f64::consts::PI * freq_hz * k as f64 * dt);
            g.apply([v, 0.0, 0.0, 0.0, 0.0], [0.01; 5], dt);
        }
        g.weights()[0]
    }

    #[test]
    fn a_limit_cycle_fades_out_and_a_wandering_person_does_not() {
        assert_eq!(run(1.4, 6.0), 0.0, "1.4 Hz must fade out");
        assert_eq!(run(0.2, 30.0), 1.0, "a person reversing every 2.5 s keeps the feedforward");
        assert_eq!(run(0.5, 30.0), 1.0, "one reversal a second keeps it");
        // After the oscillation stops, it comes back within the memory plus the fade-in.
        let mut g = OscillationGuard::new();
        for k in 0..750 {
            let v = 0.1 * libm::sin(2.0 * core::f64::consts::PI * 1.4 * k as f64 * 0.008);
            g.apply([v; 5], [0.01; 5], 0.008);
        }
        assert_eq!(g.weights(), [0.0; 5]);
        for _ in 0..((2.0 * GUARD_MEMORY_S + GUARD_FADE_S[1] + 0.5) / 0.008) as usize {
            g.apply([0.05; 5], [0.01; 5], 0.008);
        }
        assert_eq!(g.weights(), [1.0; 5]);
        // Flicker within the swing, however fast, is not an oscillation.
        let mut g = OscillationGuard::new();
        for k in 0..2000 {
            let v = if k % 2 == 0 { 0.009 } else { -0.009 };
            g.apply([v; 5], [0.01; 5], 0.008);
        }
        assert_eq!(g.weights(), [1.0; 5]);
    }
}

/// How far beyond its dead band a tracked speed must go before the feedforward starts on an axis
/// where it is off: [`FeedforwardGate`].
pub const FEEDFORWARD_START: f64 = 2.0;

/// The feedforward's dead band, with a start threshold above it (a hysteresis) per axis of R.
///
/// The estimate of a still ply does not only flicker frame to frame, which the tracker smooths:
/// a model's error also wanders over half a second by a few millimetres as noise and lighting
/// change, and the tracker reads that as a person moving at 10–20 mm/s. Fed forward, it moves
/// the robot while the person stands still, and on a ply the model over-reads in motion that
/// motion grows into a limit cycle (SIL: the stiffer prepreg, 77 mm/s at 1.2 Hz in a pause).
/// So an axis whose feedforward is off starts it only once the tracked speed exceeds
/// [`FEEDFORWARD_START`] times the band; once on, it stays on down to the band itself, so a
/// person walking keeps their feedforward whatever their pace does near the band. Above the
/// band the band is subtracted, as without the gate; it only ever scales the feedforward down.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FeedforwardGate {
    /// Per axis: the sign the feedforward is on with, 0 where it is off.
    on: [i8; 5],
}

impl FeedforwardGate {
    /// A gate with every axis off.
    pub const fn new() -> Self {
        FeedforwardGate { on: [0; 5] }
    }

    /// This tick's feedforward `ff` through the dead band `band` (per axis, ≥ 0) and the gate.
    /// An axis is on in one direction: turning back goes through off, and starts afresh.
    pub fn apply(&mut self, ff: [f64; 5], band: [f64; 5]) -> [f64; 5] {
        core::array::from_fn(|i| {
            let speed = libm::fabs(ff[i]);
            let sign: i8 = if ff[i] > 0.0 { 1 } else { -1 };
            let threshold = if self.on[i] == sign { band[i] } else { FEEDFORWARD_START * band[i] };
            // A non-finite speed (never from a finite estimate) is off, not fed forward.
            if speed.is_finite() && speed > threshold {
                self.on[i] = sign;
                libm::copysign(speed - band[i], ff[i])
            } else {
                self.on[i] = 0;
                0.0
            }
        })
    }

    /// Bit `i` set: axis `i`'s feedforward is on.
    pub fn on(&self) -> u8 {
        self.on
            .iter()
            .enumerate()
            .fold(0, |bits, (i, s)| if *s != 0 { bits | 1 << i } else { bits })
    }
}

#[cfg(test)]
mod gate_tests {
    use super::*;

    const BAND: [f64; 5] = [0.01; 5];

    #[test]
    fn the_feedforward_starts_above_its_start_threshold_and_stops_at_its_band() {
        let mut g = FeedforwardGate::new();
        // From off: up to the start threshold nothing passes, however long it lasts.
        for _ in 0..100 {
            assert_eq!(g.apply([0.0199, -0.0199, 0.012, 0.0, 0.01], BAND), [0.0; 5]);
        }
        assert_eq!(g.on(), 0);
        // Past it, the band is subtracted as without the gate, signs kept.
        let out = g.apply([0.0201, -0.03, 0.0, 0.0, 0.0], BAND);
        assert!((out[0] - 0.0101).abs() < 1e-12 && (out[1] + 0.02).abs() < 1e-12, "{out:?}");
        assert_eq!(g.on(), 0b11);
        // Once on, it stays on down to the band (a person slowing keeps their feedforward) …
        let out = g.apply([0.0101, -0.0101, 0.0, 0.0, 0.0], BAND);
        assert!(out[0] > 0.0 && out[1] < 0.0, "{out:?}");
        // … and turning back starts afresh: the other way needs the start threshold.
        assert_eq!(g.apply([-0.0101, 0.001, 0.0, 0.0, 0.0], BAND)[..2], [0.0, 0.0]);
        assert_eq!(g.on(), 0);
        // A non-finite speed never passes, and turns the axis off.
        let mut g = FeedforwardGate::new();
        g.apply([0.05; 5], BAND);
        assert_eq!(g.apply([f64::NAN, f64::INFINITY, 0.05, 0.05, 0.05], BAND)[..2], [0.0, 0.0]);
        assert_eq!(g.on(), 0b11100);
    }
}

#[cfg(test)]
mod gate_properties {
    use super::*;
    use proptest::prelude::*;

    fn speed() -> impl Strategy<Value = f64> {
        prop_oneof![-0.05..0.05f64, Just(f64::NAN), Just(f64::INFINITY), Just(-f64::INFINITY), Just(0.0)]
    }

    proptest! {
        /// Whatever comes in, the gate never feeds forward more than the plain dead band would,
        /// never the other way, and nothing within the band.
        #[test]
        fn the_gate_only_ever_scales_the_dead_banded_feedforward_down(
            ticks in proptest::collection::vec(proptest::array::uniform5(speed()), 1..200),
            band in proptest::array::uniform5(0.0..0.03f64),
        ) {
            let mut g = FeedforwardGate::new();
            for ff in ticks {
                let out = g.apply(ff, band);
                for i in 0..5 {
                    let plain = if ff[i].is_finite() { (libm::fabs(ff[i]) - band[i]).max(0.0) } else { 0.0 };
                    prop_assert!(out[i].is_finite(), "{out:?} from {ff:?}");
                    prop_assert!(libm::fabs(out[i]) <= plain, "{} beyond the dead band's {plain}", out[i]);
                    prop_assert!(out[i] == 0.0 || out[i].signum() == ff[i].signum(), "{} against {}", out[i], ff[i]);
                    prop_assert!(out[i] == 0.0 || libm::fabs(out[i]) == plain, "on, the band is subtracted and no more");
                }
            }
        }
    }
}
