//! Configuration of the emulated controller.

use plyfollow_core::RobotModel;
use serde::{Deserialize, Serialize};

use super::UrError;

/// The controller generation, which fixes the controller rate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum UrSeries {
    /// e-Series: 500 Hz.
    #[default]
    #[serde(rename = "e")]
    E,
    /// CB3: 125 Hz.
    #[serde(rename = "cb3")]
    Cb3,
}

impl UrSeries {
    /// The series' controller rate in Hz.
    #[must_use]
    pub fn rate_hz(self) -> f64 {
        match self {
            UrSeries::E => 500.0,
            UrSeries::Cb3 => 125.0,
        }
    }
}

/// Configuration of [`super::UrSim`] and its server (the `[ur]` table of `sim.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UrConfig {
    /// Controller generation: `"e"` (500 Hz) or `"cb3"` (125 Hz).
    pub series: UrSeries,
    /// Explicit controller rate in Hz; overrides `series` when set (1..=10000).
    pub rate_hz: Option<f64>,
    /// The arm (`ur5e`, …; the names of `core.kinematics.model`): its DH parameters move the
    /// joints, its maximum joint speeds raise protective stops (rule S3).
    pub model: RobotModel,
    /// Initial TCP position in base, metres.
    pub initial_position_m: [f64; 3],
    /// Initial TCP orientation in base as a rotation vector, radians (norm ≤ 2π).
    pub initial_rotation_vector_rad: [f64; 3],
    /// Safety system's TCP linear speed limit, m/s (rule S1).
    pub tcp_speed_limit_m_s: f64,
    /// Safety system's TCP angular speed limit, rad/s (rule S1).
    pub tcp_angular_speed_limit_rad_s: f64,
    /// Deceleration used when a block's acceleration (register 136) is 0, m/s² (and rad/s²).
    pub default_stop_deceleration_m_s2: f64,
    /// Address the Modbus server listens on, `IP:port`.
    pub listen: String,
    /// How often the Modbus server's robot-state registers (256–275, 320–325, 400–405) take
    /// new values, Hz; `None`: every controller cycle. A real controller's server may refresh
    /// more slowly than it answers (UR publishes no rate), which `plyfollow ur check` measures.
    pub register_refresh_hz: Option<f64>,
}

impl Default for UrConfig {
    fn default() -> Self {
        UrConfig {
            series: UrSeries::E,
            rate_hz: None,
            model: RobotModel::Ur5,
            initial_position_m: [0.0, 0.35, 0.40],
            initial_rotation_vector_rad: [0.0, 0.0, 0.0],
            tcp_speed_limit_m_s: 1.0,
            tcp_angular_speed_limit_rad_s: 3.0,
            default_stop_deceleration_m_s2: 1.0,
            listen: "127.0.0.1:5020".to_owned(),
            register_refresh_hz: None,
        }
    }
}

fn bad(field: &'static str, value: impl std::fmt::Debug, reason: &'static str) -> UrError {
    UrError::InvalidConfig {
        field,
        value: format!("{value:?}"),
        reason,
    }
}

fn positive(field: &'static str, v: f64) -> Result<(), UrError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(bad(field, v, "must be finite and > 0"))
    }
}

impl UrConfig {
    /// The controller rate in Hz (`rate_hz` if set, else the series' rate).
    #[must_use]
    pub fn effective_rate_hz(&self) -> f64 {
        self.rate_hz.unwrap_or_else(|| self.series.rate_hz())
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), UrError> {
        if let Some(r) = self.rate_hz
            && !(r.is_finite() && (1.0..=10_000.0).contains(&r))
        {
            return Err(bad("rate_hz", r, "must be within 1..=10000 Hz"));
        }
        if self.initial_position_m.iter().any(|v| !v.is_finite()) {
            return Err(bad("initial_position_m", self.initial_position_m, "must be finite"));
        }
        let rv = self.initial_rotation_vector_rad;
        if rv.iter().any(|v| !v.is_finite()) || (rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2]).sqrt() > 2.0 * std::f64::consts::PI {
            return Err(bad("initial_rotation_vector_rad", rv, "must be finite with norm ≤ 2π"));
        }
        positive("tcp_speed_limit_m_s", self.tcp_speed_limit_m_s)?;
        positive("tcp_angular_speed_limit_rad_s", self.tcp_angular_speed_limit_rad_s)?;
        positive("default_stop_deceleration_m_s2", self.default_stop_deceleration_m_s2)?;
        if let Some(r) = self.register_refresh_hz
            && !(r.is_finite() && r > 0.0 && r <= self.effective_rate_hz())
        {
            return Err(bad("register_refresh_hz", r, "must be > 0 and at most the controller rate"));
        }
        if self.listen.parse::<std::net::SocketAddr>().is_err() {
            return Err(bad("listen", &self.listen, "must be IP:port, e.g. 127.0.0.1:5020"));
        }
        Ok(())
    }
}
