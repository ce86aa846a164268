//! The commanded twist and the speed and acceleration limits applied to it.

use crate::params::LimitParams;
use serde::{Deserialize, Serialize};

/// A twist of the flange in the UR base frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    /// `[vx, vy, vz]`, m/s.
    pub linear: [f64; 3],
    /// `[wx, wy, wz]`, rad/s.
    pub angular: [f64; 3],
}

/// Euclidean norm of a 3-vector.
pub(crate) fn norm(v: &[f64; 3]) -> f64 {
    libm::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
}

/// `limit / magnitude`, or 1 where the magnitude is within the limit.
fn ratio(limit: f64, magnitude: f64) -> f64 {
    if magnitude > limit { limit / magnitude } else { 1.0 }
}

impl Twist {
    /// No motion.
    pub const ZERO: Twist = Twist {
        linear: [0.0; 3],
        angular: [0.0; 3],
    };

    /// As `[vx, vy, vz, wx, wy, wz]`.
    pub fn to_array(&self) -> [f64; 6] {
        let [a, b, c] = self.linear;
        let [d, e, f] = self.angular;
        [a, b, c, d, e, f]
    }

    /// Norm of the linear part, m/s.
    pub fn linear_norm(&self) -> f64 {
        norm(&self.linear)
    }

    /// Norm of the angular part, rad/s.
    pub fn angular_norm(&self) -> f64 {
        norm(&self.angular)
    }

    /// Whether every component is exactly zero.
    pub fn is_zero(&self) -> bool {
        self.to_array().iter().all(|v| *v == 0.0)
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }

    pub(crate) fn scaled(&self, s: f64) -> Twist {
        Twist {
            linear: self.linear.map(|v| v * s),
            angular: self.angular.map(|v| v * s),
        }
    }
}

/// Scales the whole twist (linear and angular together, so the direction of motion is kept)
/// until every per-axis and norm speed limit holds. Returns the twist and whether it was scaled.
pub fn limit_speed(t: &Twist, l: &LimitParams) -> (Twist, bool) {
    let mut s = ratio(l.linear_speed, t.linear_norm()).min(ratio(l.angular_speed, t.angular_norm()));
    for i in 0..3 {
        s = s.min(ratio(l.linear_speed_per_axis[i], libm::fabs(t.linear[i])));
        s = s.min(ratio(l.angular_speed_per_axis[i], libm::fabs(t.angular[i])));
    }
    if s < 1.0 { (t.scaled(s), true) } else { (*t, false) }
}

/// Moves from `prev` towards `target` by at most what the acceleration limits allow in `dt_s`
/// seconds, along the straight line between them (so a twist between two admissible twists is
/// admissible too). Returns the twist and whether the limit was active. Reaches `target`
/// exactly once it is within reach, so a stop ends at exactly zero.
pub fn limit_acceleration(prev: &Twist, target: &Twist, dt_s: f64, l: &LimitParams) -> (Twist, bool) {
    let delta = Twist {
        linear: core::array::from_fn(|i| target.linear[i] - prev.linear[i]),
        angular: core::array::from_fn(|i| target.angular[i] - prev.angular[i]),
    };
    let dt = if dt_s > 0.0 { dt_s } else { 0.0 };
    let s = ratio(l.linear_acceleration * dt, delta.linear_norm()).min(ratio(l.angular_acceleration * dt, delta.angular_norm()));
    if s >= 1.0 {
        return (*target, false);
    }
    let step = delta.scaled(s);
    let out = Twist {
        linear: core::array::from_fn(|i| prev.linear[i] + step.linear[i]),
        angular: core::array::from_fn(|i| prev.angular[i] + step.angular[i]),
    };
    (out, true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_scaling_keeps_direction() {
        let l = LimitParams::default();
        let t = Twist {
            linear: [0.3, 0.4, 0.0],
            angular: [0.0, 0.0, 0.1],
        };
        let (out, scaled) = limit_speed(&t, &l);
        assert!(scaled);
        // |(0.3, 0.4)| = 0.5 → factor 0.5 on everything.
        assert!((out.linear_norm() - 0.25).abs() < 1e-12);
        assert!((out.angular[2] - 0.05).abs() < 1e-12);
        assert!((out.linear[0] / out.linear[1] - 0.75).abs() < 1e-12);
    }

    #[test]
    fn per_axis_limit_binds() {
        let l = LimitParams {
            linear_speed_per_axis: [0.25, 0.25, 0.05],
            ..LimitParams::default()
        };
        let (out, _) = limit_speed(
            &Twist {
                linear: [0.0, 0.1, 0.1],
                angular: [0.0; 3],
            },
            &l,
        );
        assert!((out.linear[2] - 0.05).abs() < 1e-12 && (out.linear[1] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn acceleration_limit_ramps_and_lands_on_zero() {
        let l = LimitParams::default(); // 0.5 m/s²
        let mut v = Twist {
            linear: [0.1, 0.0, 0.0],
            angular: [0.0; 3],
        };
        let mut ticks = 0;
        while !v.is_zero() {
            let (next, _) = limit_acceleration(&v, &Twist::ZERO, 0.008, &l);
            assert!((v.linear[0] - next.linear[0]) <= 0.5 * 0.008 + 1e-15);
            v = next;
            ticks += 1;
        }
        // 0.1 / (0.5 · 0.008) = 25 steps, give or take one for rounding.
        assert!((25..=26).contains(&ticks), "{ticks}");
        let (same, limited) = limit_acceleration(
            &v,
            &Twist {
                linear: [1.0, 0.0, 0.0],
                angular: [0.0; 3],
            },
            0.0,
            &l,
        );
        assert!(same.is_zero() && limited);
    }
}
