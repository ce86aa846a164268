//! A short, fixed-capacity history of timestamped flange poses for latency compensation.

use crate::time::{Duration, Instant};
use heapless::Deque;
use nalgebra::Isometry3;

/// Number of poses kept.
pub const HISTORY_CAPACITY: usize = 128;
/// Poses closer together than this are merged (the newest wins), so the history spans at least
/// `(HISTORY_CAPACITY − 2) × HISTORY_SPACING` = 1.008 s whatever the robot-state rate.
pub const HISTORY_SPACING: Duration = Duration::from_millis(8);

/// Timestamped flange poses in base, oldest first; the newest pose is always the last.
#[derive(Clone, Debug, Default)]
pub struct PoseHistory {
    samples: Deque<(Instant, Isometry3<f64>), HISTORY_CAPACITY>,
}

impl PoseHistory {
    /// An empty history.
    pub const fn new() -> Self {
        PoseHistory { samples: Deque::new() }
    }

    /// Records the pose measured at `t`. `t` must be later than every recorded instant (the
    /// controller rejects out-of-order robot states before they get here).
    pub fn push(&mut self, t: Instant, pose: Isometry3<f64>) {
        // The newest pose is provisional: it becomes permanent only once it lies at least
        // `HISTORY_SPACING` after the permanent pose before it; until then a newer pose replaces it.
        let mut newest = self.samples.iter().rev();
        let merge = match (newest.next(), newest.next()) {
            (Some((last, _)), Some((prev, _))) => last.saturating_duration_since(*prev) < HISTORY_SPACING,
            _ => false,
        };
        if merge {
            if let Some(back) = self.samples.back_mut() {
                *back = (t, pose);
            }
            return;
        }
        if self.samples.is_full() {
            self.samples.pop_front();
        }
        // Cannot fail: there is room now.
        let _ = self.samples.push_back((t, pose));
    }

    /// The pose at `t`, interpolated between the two recorded poses around it (translation
    /// linearly, rotation by slerp); the newest pose for any `t` after it; `None` for a `t`
    /// before the oldest pose, where the history cannot say where the robot was.
    pub fn pose_at(&self, t: Instant) -> Option<Isometry3<f64>> {
        let mut later: Option<&(Instant, Isometry3<f64>)> = None;
        for s in self.samples.iter().rev() {
            if s.0 <= t {
                let Some(l) = later else { return Some(s.1) };
                let span = l.0.saturating_duration_since(s.0).micros as f64;
                let frac = t.saturating_duration_since(s.0).micros as f64 / span;
                let nearer = if frac < 0.5 { s.1 } else { l.1 };
                return Some(s.1.try_lerp_slerp(&l.1, frac, 1e-9).unwrap_or(nearer));
            }
            later = Some(s);
        }
        None
    }

    /// The instant of the oldest pose.
    pub fn oldest(&self) -> Option<Instant> {
        self.samples.front().map(|s| s.0)
    }

    /// Number of poses held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether no pose is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn pose(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
        )
    }

    #[test]
    fn interpolates_between_samples() {
        let mut h = PoseHistory::new();
        h.push(Instant::from_millis(100), pose(0.0, 0.0));
        h.push(Instant::from_millis(120), pose(0.2, 0.4));
        let p = h.pose_at(Instant::from_millis(105)).unwrap();
        assert!((p.translation.x - 0.05).abs() < 1e-12);
        assert!((p.rotation.angle() - 0.1).abs() < 1e-12);
        assert!(h.pose_at(Instant::from_millis(99)).is_none());
        assert_eq!(h.pose_at(Instant::from_millis(500)).unwrap(), pose(0.2, 0.4));
    }

    #[test]
    fn dense_samples_merge_and_old_ones_fall_out() {
        let mut h = PoseHistory::new();
        for i in 0..2000u64 {
            // 500 Hz robot state: 2 ms apart.
            h.push(Instant::from_micros(i * 2_000), pose(i as f64, 0.0));
        }
        assert_eq!(h.len(), HISTORY_CAPACITY);
        let span = Instant::from_micros(1999 * 2_000).saturating_duration_since(h.oldest().unwrap());
        // All gaps but the provisional last one are at least the spacing.
        assert!(span.micros >= (HISTORY_CAPACITY as u64 - 2) * HISTORY_SPACING.micros, "{span}");
        // The newest pose is always kept exactly.
        assert_eq!(h.pose_at(Instant::from_micros(1999 * 2_000)).unwrap(), pose(1999.0, 0.0));
    }
}
