//! The arm's kinematics (`[core.kinematics]`): singularities, joint limits and joint speeds.
//!
//! With the robot model configured, every tick the core takes the joint angles from the robot
//! state, computes the geometric Jacobian `J(q)` of the flange (the TCP the follower program
//! sets) in the UR base frame from the model's published DH parameters, and scales the desired
//! twist `ξ` down by one factor `s ∈ [0, 1]`, the smallest of:
//!
//! - **Singularity**: the condition number `κ = σ_max / σ_min` of `J`. Above `slow_condition`
//!   the twist is scaled by `(stop_condition − κ) / (stop_condition − slow_condition)`, to zero
//!   at `stop_condition`, but only when the commanded joint motion `q̇ = J⁻¹ ξ` increases `κ`
//!   (measured: `κ` at `q + ε q̇/|q̇|`); motion away from the singularity is never scaled, so the
//!   person can always lead the arm out again. MoveIt Servo's scheme and defaults (17, 30).
//!   Near a shoulder singularity `κ` rises by 13 within a few centimetres, less than the
//!   braking distance at full speed, so the approach is also bounded like a workspace plane's,
//!   on `1/κ`, which falls about linearly with the distance to a singularity (`κ` grows as one
//!   over it): with `r` the rate the twist lowers `1/κ` at and `T` the time it takes to stop
//!   braking at [`crate::workspace::BRAKING_SHARE`] of the acceleration limits, the twist is
//!   scaled by the largest `s` with `s r (s T / 2 + Δ) ≤ 1/κ − 1/stop_condition` (`Δ`: two
//!   control periods, as at a boundary). The rate is measured, not modelled, so where `1/κ` does
//!   not fall linearly the arm stops a little before or after `stop_condition`; the tests
//!   measure where.
//! - **Joint limits**: a joint moving towards its limit is scaled linearly from 1 at
//!   `joint_slow_rad` from the limit to 0 at `joint_margin_rad` from it.
//! - **Joint speeds**: `s · |q̇_i| ≤ joint_speed_share · joint_speed_limits_rad_s[i]`.
//!
//! `q̇` is linear in `ξ`, so one factor keeps every joint's speed and the twist's direction.
//! The scaled twist then goes through the workspace governor and the acceleration limit like
//! any other, so the command still changes by at most the acceleration budget per tick: when the
//! factor drops faster than that, the command follows it down at the acceleration limit (the
//! slow bands and the speed share leave room for that lag).
//!
//! The joint state must agree with the reported pose: forward kinematics of the joints within
//! `pose_tolerance_m` and `pose_tolerance_deg` of the pose (which also catches a wrong robot
//! model), else the robot state is implausible, a fault.

use core::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::limits::Twist;
use crate::params::{LimitParams, ParamError};
use crate::workspace::BRAKING_SHARE;

/// A Universal Robots arm, by the name used in its kinematic parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RobotModel {
    /// UR3e.
    Ur3e,
    /// UR5e.
    Ur5e,
    /// UR10e.
    Ur10e,
    /// UR16e.
    Ur16e,
    /// UR20.
    Ur20,
    /// UR30.
    Ur30,
    /// CB3 UR5.
    Ur5,
    /// CB3 UR10.
    Ur10,
}

/// Denavit–Hartenberg parameters in UR's convention: `T_i = Rz(θi)·Tz(di)·Tx(ai)·Rx(αi)`; frame 0
/// is the controller's base frame, frame 6 the tool flange.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dh {
    /// Link offsets d1..d6, metres.
    pub d: [f64; 6],
    /// Link lengths a1..a6, metres.
    pub a: [f64; 6],
    /// Link twists α1..α6, radians.
    pub alpha: [f64; 6],
}

/// UR's link twists, the same for every model.
const UR_ALPHA: [f64; 6] = [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0];

const fn ur(d1: f64, a2: f64, a3: f64, d4: f64, d5: f64, d6: f64) -> Dh {
    Dh {
        d: [d1, 0.0, 0.0, d4, d5, d6],
        a: [0.0, a2, a3, 0.0, 0.0, 0.0],
        alpha: UR_ALPHA,
    }
}

const DEG: f64 = PI / 180.0;

impl RobotModel {
    /// Every model, in the order of the enum.
    pub const ALL: [RobotModel; 8] = [
        RobotModel::Ur3e,
        RobotModel::Ur5e,
        RobotModel::Ur10e,
        RobotModel::Ur16e,
        RobotModel::Ur20,
        RobotModel::Ur30,
        RobotModel::Ur5,
        RobotModel::Ur10,
    ];

    /// The name in the configuration (`ur5e`).
    pub const fn name(self) -> &'static str {
        match self {
            RobotModel::Ur3e => "ur3e",
            RobotModel::Ur5e => "ur5e",
            RobotModel::Ur10e => "ur10e",
            RobotModel::Ur16e => "ur16e",
            RobotModel::Ur20 => "ur20",
            RobotModel::Ur30 => "ur30",
            RobotModel::Ur5 => "ur5",
            RobotModel::Ur10 => "ur10",
        }
    }

    /// The model's nominal DH parameters, as Universal Robots publishes them ("DH parameters
    /// for calculations of kinematics and dynamics"), checked against the joint frames of
    /// `Universal_Robots_ROS2_Description`'s `config/<model>/default_kinematics.yaml` (d1 =
    /// shoulder z, a2 = forearm x, a3 = wrist_1 x, d4 = wrist_1 z, d5 = −wrist_2 y, d6 =
    /// wrist_3 y). A real arm's calibration differs from these by millimetres.
    pub const fn dh(self) -> Dh {
        match self {
            RobotModel::Ur3e => ur(0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
            RobotModel::Ur5e => ur(0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
            RobotModel::Ur10e => ur(0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
            RobotModel::Ur16e => ur(0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655),
            RobotModel::Ur20 => ur(0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543),
            RobotModel::Ur30 => ur(0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543),
            RobotModel::Ur5 => ur(0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823),
            RobotModel::Ur10 => ur(0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
        }
    }

    /// The model's maximum joint speeds, rad/s, base to wrist 3 (UR's technical specifications;
    /// the `max_velocity` of the ROS description's `joint_limits.yaml`).
    pub const fn max_joint_speeds(self) -> [f64; 6] {
        let (big, mid, wrist) = match self {
            RobotModel::Ur3e => (180.0, 180.0, 360.0),
            RobotModel::Ur5e | RobotModel::Ur5 => (180.0, 180.0, 180.0),
            RobotModel::Ur10e | RobotModel::Ur16e | RobotModel::Ur10 => (120.0, 180.0, 180.0),
            RobotModel::Ur20 | RobotModel::Ur30 => (120.0, 150.0, 210.0),
        };
        [big * DEG, big * DEG, mid * DEG, wrist * DEG, wrist * DEG, wrist * DEG]
    }
}

impl core::fmt::Display for RobotModel {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

impl Dh {
    /// The transform of link `i` (0-based) at joint angle `theta` (the emulated controller's
    /// inverse kinematics composes them too).
    pub fn link(&self, i: usize, theta: f64) -> Isometry3<f64> {
        let (s, c) = (libm::sin(theta), libm::cos(theta));
        let rot =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.alpha[i]);
        Isometry3::from_parts(Translation3::new(self.a[i] * c, self.a[i] * s, self.d[i]), rot)
    }

    /// Forward kinematics: the flange pose in base for joint angles `q` (radians).
    pub fn forward(&self, q: &[f64; 6]) -> Isometry3<f64> {
        (0..6).fold(Isometry3::identity(), |t, i| t * self.link(i, q[i]))
    }

    /// The geometric Jacobian of the flange in base: column `i` maps joint `i`'s speed to the
    /// flange's `[v; ω]` (the twist `speedl` takes).
    pub fn jacobian(&self, q: &[f64; 6]) -> Matrix6<f64> {
        let mut frames = [Isometry3::identity(); 7];
        for i in 0..6 {
            frames[i + 1] = frames[i] * self.link(i, q[i]);
        }
        let end = frames[6].translation.vector;
        let mut j = Matrix6::zeros();
        for (i, f) in frames[..6].iter().enumerate() {
            let z = f.rotation * Vector3::z();
            let v = z.cross(&(end - f.translation.vector));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// How close `q` is to each of the UR's three singularities, each a dimensionless factor
    /// of `det J` (0 at the singularity, about 1 far from it): `|sin θ5|` (wrist: axes 4 and 6
    /// aligned), `|sin θ3|` (elbow: the arm stretched or folded) and the wrist's distance from
    /// the shoulder axis, `|a2 cos θ2 + a3 cos(θ2+θ3) + d5 sin(θ2+θ3+θ4)|` over the arm's
    /// reach (shoulder). `det J = a2 a3 sin θ3 sin θ5 (a2 cos θ2 + a3 cos θ23 + d5 sin θ234)`.
    pub fn singularity_factors(&self, q: &[f64; 6]) -> [f64; 3] {
        let (a2, a3, d5) = (self.a[1], self.a[2], self.d[4]);
        let shoulder = a2 * libm::cos(q[1]) + a3 * libm::cos(q[1] + q[2]) + d5 * libm::sin(q[1] + q[2] + q[3]);
        let reach = libm::fabs(a2) + libm::fabs(a3) + libm::fabs(d5);
        [
            libm::fabs(libm::sin(q[4])),
            libm::fabs(libm::sin(q[2])),
            libm::fabs(shoulder) / reach,
        ]
    }

    /// The singularity `q` is nearest (the smallest of [`Dh::singularity_factors`]).
    pub fn nearest_singularity(&self, q: &[f64; 6]) -> Singularity {
        let [w, e, s] = self.singularity_factors(q);
        if w <= e && w <= s {
            Singularity::Wrist
        } else if e <= s {
            Singularity::Elbow
        } else {
            Singularity::Shoulder
        }
    }

    /// The singularity the joint motion from `q` to `ahead` approaches: the factor of
    /// [`Dh::singularity_factors`] that falls fastest, relative to its size (the factors
    /// multiply to `|det J|`, so this one is what drives the arm towards singular). The
    /// nearest one when none falls.
    pub fn approached_singularity(&self, q: &[f64; 6], ahead: &[f64; 6]) -> Singularity {
        let (now, next) = (self.singularity_factors(q), self.singularity_factors(ahead));
        let kinds = [Singularity::Wrist, Singularity::Elbow, Singularity::Shoulder];
        let mut best = (0.0, self.nearest_singularity(q));
        for i in 0..3 {
            let rate = (next[i] - now[i]) / now[i].max(1e-12);
            if rate < best.0 {
                best = (rate, kinds[i]);
            }
        }
        best.1
    }
}

/// The condition number `σ_max / σ_min` of a Jacobian; infinite at a singularity.
pub fn condition_number(j: &Matrix6<f64>) -> f64 {
    let s = j.singular_values();
    let (lo, hi) = (s.min(), s.max());
    if lo > 0.0 { hi / lo } else { f64::INFINITY }
}

/// The UR's three kinds of singularity.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Singularity {
    /// θ5 = 0 or π: the axes of wrists 1 and 3 line up.
    Wrist,
    /// θ3 = 0 or π: the arm stretched out or folded back.
    Elbow,
    /// The wrist above the base: it lies on the shoulder's axis.
    Shoulder,
}

/// The joints' names, base to wrist 3.
pub const JOINT_NAMES: [&str; 6] = ["base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3"];

/// What the kinematic checks slowed the command for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KinematicLimit {
    /// The arm approaches a singularity (the condition number is above `slow_condition`).
    Singularity(Singularity),
    /// A joint approaches its position limit; 0 = base … 5 = wrist 3.
    JointLimit(u8),
    /// A joint would exceed its speed share; 0 = base … 5 = wrist 3.
    JointSpeed(u8),
}

impl KinematicLimit {
    /// A number for [`crate::StatusCode::code`]: 0–2 wrist, elbow, shoulder singularity; 10 +
    /// joint for a joint limit; 20 + joint for a joint speed.
    pub const fn index(self) -> u16 {
        match self {
            KinematicLimit::Singularity(s) => s as u16,
            KinematicLimit::JointLimit(j) => 10 + j as u16,
            KinematicLimit::JointSpeed(j) => 20 + j as u16,
        }
    }
}

impl core::fmt::Display for KinematicLimit {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let name = |j: u8| JOINT_NAMES[usize::from(j.min(5))];
        match *self {
            KinematicLimit::Singularity(Singularity::Wrist) => f.write_str("near a wrist singularity"),
            KinematicLimit::Singularity(Singularity::Elbow) => f.write_str("near an elbow singularity"),
            KinematicLimit::Singularity(Singularity::Shoulder) => f.write_str("near a shoulder singularity"),
            KinematicLimit::JointLimit(j) => write!(f, "before joint {} ({})'s limit", j + 1, name(j)),
            KinematicLimit::JointSpeed(j) => write!(f, "to joint {} ({})'s speed limit", j + 1, name(j)),
        }
    }
}

/// `[core.kinematics]`. Without `model` (the default) the core checks no singularity, joint
/// limit or joint speed: only the controller's own safety limits apply.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KinematicParams {
    /// The arm: `ur3e`, `ur5e`, `ur10e`, `ur16e`, `ur20`, `ur30`, CB3 `ur5` or `ur10`.
    pub model: Option<RobotModel>,
    /// Condition number above which motion towards a singularity is slowed.
    pub slow_condition: f64,
    /// Condition number at which motion towards a singularity stops.
    pub stop_condition: f64,
    /// Lowest joint angles, radians, base to wrist 3. Default −2π: the controller's range
    /// for every joint (the ROS description's ±π elbow is a planning convenience).
    pub joint_min_rad: [f64; 6],
    /// Highest joint angles, radians.
    pub joint_max_rad: [f64; 6],
    /// A joint moving towards its limit slows from this distance to it, radians.
    pub joint_slow_rad: f64,
    /// … and stops at this distance from it, radians.
    pub joint_margin_rad: f64,
    /// The joints' speed limits, rad/s, base to wrist 3; `None`: the model's maximum joint
    /// speeds. Set them to the safety configuration's joint speed limits when those are lower.
    pub joint_speed_limits_rad_s: Option<[f64; 6]>,
    /// The share of each joint speed limit the command may use (the rest is room for the
    /// acceleration limit's lag behind a falling scale).
    pub joint_speed_share: f64,
    /// How far forward kinematics of the reported joints may be from the reported pose, metres.
    pub pose_tolerance_m: f64,
    /// … and degrees.
    pub pose_tolerance_deg: f64,
}

impl Default for KinematicParams {
    fn default() -> Self {
        KinematicParams {
            model: None,
            slow_condition: 17.0,
            stop_condition: 30.0,
            joint_min_rad: [-TAU; 6],
            joint_max_rad: [TAU; 6],
            joint_slow_rad: 0.3,
            joint_margin_rad: 0.1,
            joint_speed_limits_rad_s: None,
            joint_speed_share: 0.8,
            pose_tolerance_m: 0.02,
            pose_tolerance_deg: 2.0,
        }
    }
}

/// Key paths of per-joint parameters, so errors name the joint.
macro_rules! joint_names {
    ($prefix:literal) => {
        [
            concat!($prefix, "[0]"),
            concat!($prefix, "[1]"),
            concat!($prefix, "[2]"),
            concat!($prefix, "[3]"),
            concat!($prefix, "[4]"),
            concat!($prefix, "[5]"),
        ]
    };
}
const JOINT_MIN_NAMES: [&str; 6] = joint_names!("kinematics.joint_min_rad");
const JOINT_SPEED_NAMES: [&str; 6] = joint_names!("kinematics.joint_speed_limits_rad_s");

fn bad(param: &'static str, problem: &'static str) -> Result<(), ParamError> {
    Err(ParamError { param, problem })
}

fn finite_positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

impl KinematicParams {
    /// Rejects inconsistent parameters, naming the first bad one.
    pub fn validate(&self) -> Result<(), ParamError> {
        if !(self.slow_condition.is_finite() && self.slow_condition >= 1.0) {
            return bad("kinematics.slow_condition", "must be a finite number, 1 or greater");
        }
        if !(self.stop_condition.is_finite() && self.stop_condition > self.slow_condition) {
            return bad(
                "kinematics.stop_condition",
                "must be finite and greater than kinematics.slow_condition",
            );
        }
        for (i, name) in JOINT_MIN_NAMES.iter().enumerate() {
            let (lo, hi) = (self.joint_min_rad[i], self.joint_max_rad[i]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return bad(name, "must be finite and below kinematics.joint_max_rad of the same joint");
            }
            if hi - lo <= 2.0 * self.joint_slow_rad {
                return bad(name, "the joint's range must be wider than twice kinematics.joint_slow_rad");
            }
        }
        if !(self.joint_margin_rad.is_finite() && self.joint_margin_rad >= 0.0) {
            return bad("kinematics.joint_margin_rad", "must be a finite number, zero or greater");
        }
        if !(self.joint_slow_rad.is_finite() && self.joint_slow_rad > self.joint_margin_rad) {
            return bad(
                "kinematics.joint_slow_rad",
                "must be finite and greater than kinematics.joint_margin_rad",
            );
        }
        if let Some(l) = self.joint_speed_limits_rad_s {
            for (v, name) in l.iter().zip(JOINT_SPEED_NAMES) {
                if !finite_positive(*v) {
                    return bad(name, "must be a finite number greater than zero");
                }
            }
        }
        if !(finite_positive(self.joint_speed_share) && self.joint_speed_share <= 1.0) {
            return bad("kinematics.joint_speed_share", "must be greater than zero and at most 1");
        }
        if !finite_positive(self.pose_tolerance_m) {
            return bad("kinematics.pose_tolerance_m", "must be a finite number greater than zero");
        }
        if !finite_positive(self.pose_tolerance_deg) {
            return bad("kinematics.pose_tolerance_deg", "must be a finite number greater than zero");
        }
        Ok(())
    }
}

/// The result of [`Kinematics::scale`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scaled {
    /// The desired twist times `factor`.
    pub twist: Twist,
    /// The factor, in `[0, 1]`.
    pub factor: f64,
    /// What set the factor, when it is below 1.
    pub limit: Option<KinematicLimit>,
    /// The Jacobian's condition number at the joint state.
    pub condition: f64,
}

/// The kinematic checks of one configured model.
#[derive(Clone, Copy, Debug)]
pub struct Kinematics {
    params: KinematicParams,
    dh: Dh,
    speed_limits: [f64; 6],
    /// Braking accelerations, linear and angular (m/s², rad/s²).
    braking: [f64; 2],
    /// The latest a tick may come, s (as the workspace's).
    max_tick_s: f64,
}

/// The step along the commanded joint motion at which the condition number is compared, radians.
const TOWARDS_STEP: f64 = 1e-3;

impl Kinematics {
    /// The checks for `params`, planning stops with `limits`' accelerations and a control
    /// period of `control_period_s`; `None` without a model.
    pub fn new(params: &KinematicParams, limits: &LimitParams, control_period_s: f64) -> Option<Kinematics> {
        let model = params.model?;
        let share = params.joint_speed_share;
        let speed_limits = params
            .joint_speed_limits_rad_s
            .unwrap_or(model.max_joint_speeds())
            .map(|v| v * share);
        Some(Kinematics {
            params: *params,
            dh: model.dh(),
            speed_limits,
            braking: [
                BRAKING_SHARE * limits.linear_acceleration,
                BRAKING_SHARE * limits.angular_acceleration,
            ],
            max_tick_s: 2.0 * control_period_s,
        })
    }

    /// The model's DH parameters.
    pub fn dh(&self) -> &Dh {
        &self.dh
    }

    /// Whether the joint state is finite and its forward kinematics is within the tolerances
    /// of the reported flange pose.
    pub fn plausible(&self, q: &[f64; 6], flange: &Isometry3<f64>) -> bool {
        if !q.iter().all(|v| v.is_finite()) {
            return false;
        }
        let f = self.dh.forward(q);
        (f.translation.vector - flange.translation.vector).norm() <= self.params.pose_tolerance_m
            && f.rotation.angle_to(&flange.rotation) <= self.params.pose_tolerance_deg * DEG
    }

    /// Scales `desired` for joint state `q` (module docs).
    pub fn scale(&self, q: &[f64; 6], desired: &Twist) -> Scaled {
        let j = self.dh.jacobian(q);
        let condition = condition_number(&j);
        let unscaled = Scaled {
            twist: *desired,
            factor: 1.0,
            limit: None,
            condition,
        };
        if desired.is_zero() {
            return unscaled;
        }
        let xi = Vector6::from(desired.to_array());
        // An exactly singular J has no inverse: nothing is known of the joint motion, stop.
        let Some(qd) = j.lu().solve(&xi).filter(|v| v.iter().all(|x| x.is_finite())) else {
            return Scaled {
                twist: Twist::ZERO,
                factor: 0.0,
                limit: Some(KinematicLimit::Singularity(self.dh.nearest_singularity(q))),
                condition,
            };
        };
        let mut factor = 1.0;
        let mut limit = None;
        let mut take = |s: f64, why: KinematicLimit| {
            let s = s.clamp(0.0, 1.0);
            if s < factor {
                factor = s;
                limit = Some(why);
            }
        };

        let p = &self.params;
        let n = qd.norm();
        if n > 0.0 {
            // κ a moment ahead along the commanded joint motion: `h` seconds, at most
            // TOWARDS_STEP radians of it.
            let h = TOWARDS_STEP / n;
            let ahead: [f64; 6] = core::array::from_fn(|i| q[i] + h * qd[i]);
            let ahead_condition = condition_number(&self.dh.jacobian(&ahead));
            // A NaN ahead counts as approaching.
            if ahead_condition > condition || ahead_condition.is_nan() {
                let why = KinematicLimit::Singularity(self.dh.approached_singularity(q, &ahead));
                if condition > p.slow_condition {
                    take((p.stop_condition - condition) / (p.stop_condition - p.slow_condition), why);
                }
                // The braking bound on 1/κ, which near a singularity falls about linearly with the
                // distance to it: s·rate·(s·T/2 + Δ) ≤ 1/κ − 1/stop, solved for s.
                let rate = (1.0 / condition - 1.0 / ahead_condition) / h;
                let t = (desired.linear_norm() / self.braking[0]).max(desired.angular_norm() / self.braking[1]);
                let room = 1.0 / condition - 1.0 / p.stop_condition;
                let s = if !(rate.is_finite() && room > 0.0) {
                    0.0
                } else {
                    let (a, b) = (rate * t / 2.0, rate * self.max_tick_s);
                    if a > 0.0 {
                        (libm::sqrt(b * b + 4.0 * a * room) - b) / (2.0 * a)
                    } else {
                        room / b
                    }
                };
                take(s, why);
            }
        }
        let band = p.joint_slow_rad - p.joint_margin_rad;
        for i in 0..6 {
            let room = if qd[i] > 0.0 {
                p.joint_max_rad[i] - q[i]
            } else if qd[i] < 0.0 {
                q[i] - p.joint_min_rad[i]
            } else {
                continue;
            };
            take((room - p.joint_margin_rad) / band, KinematicLimit::JointLimit(i as u8));
        }
        for i in 0..6 {
            let speed = libm::fabs(qd[i]);
            if speed > self.speed_limits[i] {
                take(self.speed_limits[i] / speed, KinematicLimit::JointSpeed(i as u8));
            }
        }
        Scaled {
            twist: desired.scaled(factor),
            factor,
            limit,
            condition,
        }
    }
}
