//! The controller: supervisor state machine, control law, latency compensation and limits.
//!
//! Call order, per tick of the edge's fixed-rate loop:
//! 1. feed every input that arrived since the last tick: [`Controller::handle_estimate`],
//!    [`Controller::handle_robot_state`], [`Controller::handle_operator`] (any order; each
//!    takes the edge's monotonic `now`);
//! 2. call [`Controller::handle_tick`] with `now` and send the returned command;
//! 3. drain [`Controller::poll_event`] until it returns `None`.
//!
//! Each call does a bounded amount of work (at most one pass over the
//! [`HISTORY_CAPACITY`](crate::history::HISTORY_CAPACITY) poses) and never allocates.

use crate::deform::{Axis, Deformation, PerAxis, PoseVec};
use crate::filter::ErrorFilter;
use crate::history::PoseHistory;
use crate::kinematics::{KinematicLimit, Kinematics};
use crate::limits::{Twist, limit_acceleration, limit_speed};
use crate::params::{Law, LimitParams, ParamError, Params};
use crate::predict::{FeedforwardGate, GraspTracker, OscillationGuard};
use crate::time::{Duration, Instant};
use crate::workspace::{Boundary, Workspace};
use core::fmt;
use heapless::Deque;
use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

/// Capacity of the event queue. When it is full, new events are dropped and counted in
/// [`Stats::events_dropped`]; drain it every tick.
pub const EVENT_CAPACITY: usize = 32;

/// Largest plausible magnitude of a robot pose component (metres, radians); anything larger is
/// treated like a NaN. UR's registers hold at most ±3.2767 m and ±32.767 rad.
pub const PLAUSIBLE_POSE_LIMIT: f64 = 100.0;

/// A deformation estimate from the perception node.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// When its depth frame was captured (not when it was computed).
    pub captured: Instant,
    /// The ensemble mean.
    pub value: Deformation,
    /// The ensemble standard deviation per parameter (zero for a single model).
    pub spread: PerAxis,
}

/// What the robot reports.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// When the controller's registers were read.
    pub measured: Instant,
    /// The flange pose in the UR base frame.
    pub flange: PoseVec,
    /// Robot mode is "running" (UR robot mode 7).
    pub running: bool,
    /// The controller reports a protective stop.
    pub protective_stop: bool,
    /// The controller reports an emergency stop.
    pub emergency_stop: bool,
    /// The controller's safety mode (register 266): anything but normal or reduced is a stop.
    pub safety_mode: SafetyMode,
    /// The follower program takes the commands written to it (the UR bridge saw it take every
    /// block within its watchdog time). When it does not, its program is not running or the
    /// registers do not reach it: a fault, as a stopped robot is.
    pub follower_taking: bool,
    /// The robot executes this controller's commands (nothing between, such as the UR bridge's
    /// guard, is stopping it on its own). While it does
    /// not, the command is held at zero (no fault): when execution resumes, the command ramps up
    /// from rest, as the robot does, instead of continuing from a twist the robot never had.
    pub executing: bool,
    /// The joint angles, radians, base to wrist 3 (UR's registers 270–275 with the revolution
    /// counters 320–325); needed when `kinematics.model` is set.
    #[serde(default)]
    pub joints: Option<[f64; 6]>,
}

/// UR's safety mode (Modbus register 266), numbered as UR's client library numbers it
/// (`urcl::SafetyMode` / `SafetyStatus`, the same numbers as `ur_dashboard_msgs/SafetyMode`).
/// Only [`SafetyMode::Normal`] and [`SafetyMode::Reduced`] allow motion.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SafetyMode {
    /// 1: normal operation.
    Normal,
    /// 2: reduced mode (the safety system's reduced limits apply; motion allowed).
    Reduced,
    /// 3: protective stop.
    ProtectiveStop,
    /// 4: recovery mode (a limit was exceeded; the arm may only be moved back by hand).
    Recovery,
    /// 5: safeguard stop (a safeguard input, e.g. a light curtain or a door, is open).
    SafeguardStop,
    /// 6: system emergency stop (an emergency stop input of the cell).
    SystemEmergencyStop,
    /// 7: robot emergency stop (the teach pendant's or the robot's own button).
    RobotEmergencyStop,
    /// 8: safety violation.
    Violation,
    /// 9: safety fault.
    Fault,
    /// 10: joint id validation.
    ValidateJointId,
    /// 11: undefined safety mode.
    Undefined,
    /// 12: automatic-mode safeguard stop.
    AutomaticModeSafeguardStop,
    /// 13: three-position enabling device released.
    SystemThreePositionEnablingStop,
    /// A number UR's client library does not list (0, 14 and above): read as a stop.
    Unknown(u16),
}

impl SafetyMode {
    /// The mode for register 266's value.
    pub const fn from_code(code: u16) -> SafetyMode {
        match code {
            1 => SafetyMode::Normal,
            2 => SafetyMode::Reduced,
            3 => SafetyMode::ProtectiveStop,
            4 => SafetyMode::Recovery,
            5 => SafetyMode::SafeguardStop,
            6 => SafetyMode::SystemEmergencyStop,
            7 => SafetyMode::RobotEmergencyStop,
            8 => SafetyMode::Violation,
            9 => SafetyMode::Fault,
            10 => SafetyMode::ValidateJointId,
            11 => SafetyMode::Undefined,
            12 => SafetyMode::AutomaticModeSafeguardStop,
            13 => SafetyMode::SystemThreePositionEnablingStop,
            n => SafetyMode::Unknown(n),
        }
    }

    /// Register 266's value.
    pub const fn code(self) -> u16 {
        match self {
            SafetyMode::Normal => 1,
            SafetyMode::Reduced => 2,
            SafetyMode::ProtectiveStop => 3,
            SafetyMode::Recovery => 4,
            SafetyMode::SafeguardStop => 5,
            SafetyMode::SystemEmergencyStop => 6,
            SafetyMode::RobotEmergencyStop => 7,
            SafetyMode::Violation => 8,
            SafetyMode::Fault => 9,
            SafetyMode::ValidateJointId => 10,
            SafetyMode::Undefined => 11,
            SafetyMode::AutomaticModeSafeguardStop => 12,
            SafetyMode::SystemThreePositionEnablingStop => 13,
            SafetyMode::Unknown(n) => n,
        }
    }

    /// Whether the safety system lets the arm move (normal or reduced).
    pub const fn allows_motion(self) -> bool {
        matches!(self, SafetyMode::Normal | SafetyMode::Reduced)
    }

    /// The mode in words.
    pub const fn name(self) -> &'static str {
        match self {
            SafetyMode::Normal => "normal",
            SafetyMode::Reduced => "reduced",
            SafetyMode::ProtectiveStop => "protective stop",
            SafetyMode::Recovery => "recovery",
            SafetyMode::SafeguardStop => "safeguard stop",
            SafetyMode::SystemEmergencyStop => "system emergency stop",
            SafetyMode::RobotEmergencyStop => "robot emergency stop",
            SafetyMode::Violation => "violation",
            SafetyMode::Fault => "fault",
            SafetyMode::ValidateJointId => "validate joint id",
            SafetyMode::Undefined => "undefined",
            SafetyMode::AutomaticModeSafeguardStop => "automatic-mode safeguard stop",
            SafetyMode::SystemThreePositionEnablingStop => "three-position enabling stop",
            SafetyMode::Unknown(_) => "unknown",
        }
    }
}

/// An operator command.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Operator {
    /// Disabled → Following (or Holding until a fresh, confident estimate arrives).
    Enable,
    /// Following/Holding → Disabled: a controlled stop; a later enable resumes.
    Disable,
    /// A software stop button: latches [`FaultCause::OperatorStop`], so resuming needs a reset
    /// and an enable.
    Stop,
    /// Fault → Disabled, refused while the fault's cause persists.
    Reset,
    /// Change the rest deformation; refused outside the envelope.
    SetReference(Deformation),
}

/// The supervisor's mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Commands decay to zero; the initial mode.
    Disabled,
    /// The control law drives the robot.
    Following,
    /// Commands decay to zero and the controller resumes by itself once estimates are fresh
    /// and confident again.
    Holding,
    /// Commands decay to zero (or drop to zero at once where the robot has already stopped);
    /// latched until an operator reset.
    Fault,
}

/// Why a fault latched.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultCause {
    /// The robot reports an emergency stop.
    EmergencyStop,
    /// The robot reports a protective stop.
    ProtectiveStop,
    /// The robot is not in running mode.
    RobotNotRunning,
    /// The robot's safety mode forbids motion (anything but normal or reduced: a safeguard
    /// stop, recovery, a violation, …) while neither stop register says so.
    SafetyStop(SafetyMode),
    /// A robot pose was NaN, infinite or implausibly large.
    RobotStateInvalid,
    /// No robot state for longer than `watchdog.robot_state_timeout_us`.
    RobotStateTimeout,
    /// An estimate value or spread was NaN or infinite.
    EstimateNonFinite,
    /// An estimate left the envelope on this axis: the model is extrapolating.
    EstimateOutsideEnvelope(Axis),
    /// No fresh estimate for longer than `watchdog.fault_after_us`.
    EstimateTimeout,
    /// The operator pressed stop.
    OperatorStop,
    /// The computed command was not finite (a defect; never seen in the property tests).
    NonFiniteCommand,
    /// The follower program does not take the commands written to it.
    FollowerStalled,
    /// With `kinematics.model` set: the robot state has no joint angles, or they are not
    /// finite, or their forward kinematics is off the reported pose (a wrong model, a wrong
    /// decoding, or joints and pose from different instants).
    JointStateInvalid,
}

impl FaultCause {
    /// Stable numeric code, used in [`StatusCode::code`].
    pub const fn code(self) -> u16 {
        match self {
            FaultCause::EmergencyStop => 1,
            FaultCause::ProtectiveStop => 2,
            FaultCause::RobotNotRunning => 3,
            FaultCause::RobotStateInvalid => 4,
            FaultCause::RobotStateTimeout => 5,
            FaultCause::EstimateNonFinite => 6,
            FaultCause::EstimateTimeout => 7,
            FaultCause::OperatorStop => 8,
            FaultCause::NonFiniteCommand => 9,
            FaultCause::FollowerStalled => 15,
            FaultCause::JointStateInvalid => 16,
            FaultCause::EstimateOutsideEnvelope(a) => 10 + a as u16,
            // 20 + UR's number (23 … 33); a number UR does not list: 39.
            FaultCause::SafetyStop(m) => match m {
                SafetyMode::Unknown(_) => 39,
                m => 20 + m.code(),
            },
        }
    }
}

impl fmt::Display for FaultCause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FaultCause::EmergencyStop => f.write_str("robot reports an emergency stop"),
            FaultCause::ProtectiveStop => f.write_str("robot reports a protective stop"),
            FaultCause::RobotNotRunning => f.write_str("robot is not in running mode"),
            FaultCause::SafetyStop(m) => write!(f, "robot's safety mode is {} ({})", m.name(), m.code()),
            FaultCause::RobotStateInvalid => f.write_str("robot pose is NaN, infinite or implausible"),
            FaultCause::RobotStateTimeout => f.write_str("robot state is too old"),
            FaultCause::EstimateNonFinite => f.write_str("estimate is NaN or infinite"),
            FaultCause::EstimateOutsideEnvelope(a) => write!(f, "estimate outside the envelope on {a}"),
            FaultCause::EstimateTimeout => f.write_str("no fresh estimate within fault_after"),
            FaultCause::OperatorStop => f.write_str("operator stop"),
            FaultCause::NonFiniteCommand => f.write_str("computed command was not finite"),
            FaultCause::FollowerStalled => f.write_str("the follower program does not take the commands"),
            FaultCause::JointStateInvalid => {
                f.write_str("joint state missing, NaN or off the reported pose (forward kinematics of kinematics.model)")
            }
        }
    }
}

impl fmt::Display for Mode {
    /// The mode as `ControlStatus.mode` names it (the serde name).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mode::Disabled => "disabled",
            Mode::Following => "following",
            Mode::Holding => "holding",
            Mode::Fault => "fault",
        })
    }
}

/// Why the controller holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldReason {
    /// No usable estimate yet.
    NoEstimate,
    /// The newest estimate is older than `watchdog.hold_after_us`.
    StaleEstimate,
    /// The ensemble spread on this axis exceeds `max_spread`.
    LowConfidence(Axis),
}

/// What governs the command this tick, like MoveIt Servo's status code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StatusCode {
    /// Following, no limit active.
    Following,
    /// Following, every axis inside its dead band: commanding rest.
    DeadBand,
    /// Following, the twist was scaled down to the speed limits.
    SpeedLimited,
    /// Following, the change of command was limited by the acceleration limits.
    AccelerationLimited,
    /// Following, the TCP's approach to a workspace boundary was slowed or stopped (motion
    /// along it and away from it goes on).
    AtBoundary(Boundary),
    /// Following, slowed near a singularity, a joint limit or a joint speed limit (motion away
    /// from them goes on).
    Kinematic(KinematicLimit),
    /// Disabled.
    Disabled,
    /// Holding, and why.
    Holding(HoldReason),
    /// Fault, and its cause.
    Fault(FaultCause),
}

impl fmt::Display for StatusCode {
    /// The status in words, as `ControlStatus.status` carries it: the mode, and for a hold or a
    /// fault its reason (a fault's in [`FaultCause`]'s words). The one place these texts live.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StatusCode::Following => f.write_str("following"),
            StatusCode::DeadBand => f.write_str("following: every axis inside its dead band, commanding rest"),
            StatusCode::SpeedLimited => f.write_str("following: scaled down to the speed limits"),
            StatusCode::AccelerationLimited => f.write_str("following: limited by the acceleration limits"),
            StatusCode::AtBoundary(b) => write!(f, "following: stopping at {b}"),
            StatusCode::Kinematic(k) => write!(f, "following: slowed {k}"),
            StatusCode::Disabled => f.write_str("disabled"),
            StatusCode::Holding(HoldReason::NoEstimate) => f.write_str("holding: no usable estimate yet"),
            StatusCode::Holding(HoldReason::StaleEstimate) => f.write_str("holding: the newest estimate is too old"),
            StatusCode::Holding(HoldReason::LowConfidence(a)) => write!(f, "holding: ensemble spread too large on {a}"),
            StatusCode::Fault(cause) => write!(f, "fault: {cause}"),
        }
    }
}

impl StatusCode {
    /// Stable numeric code: 0–3 following, 10 disabled, 20–29 holding, 30–49 following at a
    /// workspace boundary (30 + [`Boundary::index`]), 50–79 following, slowed by the kinematic
    /// checks (50 + [`KinematicLimit::index`]), 100+ fault.
    pub const fn code(self) -> u16 {
        match self {
            StatusCode::Following => 0,
            StatusCode::DeadBand => 1,
            StatusCode::SpeedLimited => 2,
            StatusCode::AccelerationLimited => 3,
            StatusCode::AtBoundary(b) => 30 + b.index(),
            StatusCode::Kinematic(k) => 50 + k.index(),
            StatusCode::Disabled => 10,
            StatusCode::Holding(HoldReason::NoEstimate) => 20,
            StatusCode::Holding(HoldReason::StaleEstimate) => 21,
            StatusCode::Holding(HoldReason::LowConfidence(a)) => 22 + a as u16,
            StatusCode::Fault(c) => 100 + c.code(),
        }
    }
}

/// Which limits shaped this tick's command.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActiveLimits {
    /// The desired twist was scaled to the speed limits.
    pub speed: bool,
    /// The change of command was limited by the acceleration limits.
    pub acceleration: bool,
    /// Bit `i` set: axis `i` of `[x, y, z, ry, rz]` inside its dead band.
    pub dead_band: u8,
    /// The command dropped to zero at once because the robot has stopped by itself.
    pub immediate_stop: bool,
    /// The workspace boundary that bounded the TCP's approach, if one did.
    pub boundary: Option<Boundary>,
    /// What the kinematic checks slowed the command for, if they did.
    pub kinematic: Option<KinematicLimit>,
}

/// The result of one tick.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TickOutput {
    /// The flange twist to send, in the UR base frame.
    pub command: Twist,
    /// The supervisor's mode after this tick.
    pub mode: Mode,
    /// What governs the command.
    pub status: StatusCode,
    /// Which limits were active.
    pub limits: ActiveLimits,
    /// Age of the newest usable estimate, from its capture instant.
    pub estimate_age: Option<Duration>,
    /// The newest estimate expressed in the robot's current frame (latency compensated when
    /// enabled).
    pub deformation: Option<Deformation>,
    /// The predictive law's feedforward this tick, per axis of R (m/s, rad/s), after its dead
    /// band and fade, before the limits; zero for the proportional law and whenever not
    /// following.
    pub feedforward: PerAxis,
    /// The Jacobian's condition number at the reported joints (with `kinematics.model` set and
    /// a twist being computed).
    pub condition: Option<f64>,
}

/// Why an input was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rejection {
    /// Stamped later than `now`.
    FromFuture,
    /// Not newer than the newest input of its kind already taken (out of order or duplicated).
    OutOfOrder,
    /// NaN or infinite values (or an implausible robot pose).
    NonFinite,
    /// Estimate outside the envelope on this axis.
    OutsideEnvelope(Axis),
    /// Latency compensation is on and no robot pose covers the capture instant.
    NoRobotPose,
}

/// Something that happened, for logs and the monitor.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Event {
    /// The mode changed.
    ModeChanged {
        /// The `now` of the call that caused it.
        at: Instant,
        /// Previous mode.
        from: Mode,
        /// New mode.
        to: Mode,
    },
    /// A fault latched.
    FaultLatched {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The cause, latched until an operator reset clears it.
        cause: FaultCause,
    },
    /// An operator reset cleared the fault.
    FaultCleared {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The cause that was latched.
        cause: FaultCause,
    },
    /// An operator reset was refused because the cause persists.
    ResetRefused {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The cause that persists.
        cause: FaultCause,
    },
    /// An operator enable was refused.
    EnableRefused {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The condition that forbids it (the latched fault, when in Fault).
        cause: FaultCause,
    },
    /// An estimate was not used.
    EstimateRejected {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The check it failed.
        reason: Rejection,
    },
    /// A robot state was not used.
    RobotStateRejected {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The check it failed.
        reason: Rejection,
    },
    /// The reference changed.
    ReferenceChanged {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The new reference.
        reference: Deformation,
    },
    /// A new reference was refused: not finite or outside the envelope on this axis.
    ReferenceRefused {
        /// The `now` of the call that caused it.
        at: Instant,
        /// The first offending axis.
        axis: Axis,
    },
}

/// Counters since construction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stats {
    /// Estimates taken.
    pub estimates_accepted: u64,
    /// Estimates not used (any [`Rejection`]).
    pub estimates_rejected: u64,
    /// Robot states not used.
    pub robot_states_rejected: u64,
    /// Events dropped because the queue was full.
    pub events_dropped: u64,
    /// Ticks run.
    pub ticks: u64,
}

#[derive(Clone, Copy, Debug)]
struct RobotFlags {
    measured: Instant,
    running: bool,
    protective_stop: bool,
    emergency_stop: bool,
    safety_mode: SafetyMode,
    follower_taking: bool,
    executing: bool,
}

#[derive(Clone, Copy, Debug)]
struct HeldEstimate {
    captured: Instant,
    value: Deformation,
    spread: PerAxis,
    /// Pose of H in base at capture (`T_B^R(captured) · T_R^H`), when compensating.
    anchor: Option<Isometry3<f64>>,
}

/// The supervisor's state: [`Mode`] with the data that belongs to it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Disabled,
    Following,
    Holding,
    Fault(FaultCause),
}

impl State {
    const fn mode(self) -> Mode {
        match self {
            State::Disabled => Mode::Disabled,
            State::Following => Mode::Following,
            State::Holding => Mode::Holding,
            State::Fault(_) => Mode::Fault,
        }
    }
}

/// The control core. See the module docs for the call order.
#[derive(Clone, Debug)]
pub struct Controller {
    params: Params,
    flange_to_r: Isometry3<f64>,
    /// The mode, with the latched cause when in fault (no fault without a cause, no cause
    /// without a fault).
    state: State,
    enabled_at: Instant,
    last_tick: Option<Instant>,
    command: Twist,
    filter: ErrorFilter,
    /// The person's grasp motion in base (fed by every accepted estimate, used by
    /// [`Law::Predictive`]).
    tracker: GraspTracker,
    /// Fades the feedforward on an axis where it oscillates.
    guard: OscillationGuard,
    /// `params.limits` shaped ([`LimitParams::shaped`]): what the commands are shaped with.
    shaping: LimitParams,
    /// The feedforward's dead band, with its start threshold.
    ff_gate: FeedforwardGate,
    history: PoseHistory,
    /// Bounds the command where the TCP may not go.
    workspace: Workspace,
    /// Slows the command near singularities, joint limits and joint speed limits (with a model).
    kinematics: Option<Kinematics>,
    /// The newest plausible joint state.
    joints: Option<[f64; 6]>,
    /// The newest joint state was missing or implausible (with a model).
    joints_invalid: bool,
    robot: Option<RobotFlags>,
    robot_pose: Option<Isometry3<f64>>,
    robot_invalid: bool,
    last_estimate_captured: Option<Instant>,
    estimate_problem: Option<FaultCause>,
    estimate: Option<HeldEstimate>,
    events: Deque<Event, EVENT_CAPACITY>,
    stats: Stats,
}

fn plausible(p: &PoseVec) -> bool {
    p.is_finite()
        && p.translation
            .iter()
            .chain(&p.rotation_vector)
            .all(|v| libm::fabs(*v) <= PLAUSIBLE_POSE_LIMIT)
}

impl Controller {
    /// A controller in [`Mode::Disabled`], after [`Params::validate`].
    pub fn new(params: Params) -> Result<Self, ParamError> {
        params.validate()?;
        let shaping = params.limits.shaped();
        Ok(Controller {
            params,
            flange_to_r: params.flange_to_r.to_isometry(),
            state: State::Disabled,
            enabled_at: Instant::ZERO,
            last_tick: None,
            command: Twist::ZERO,
            filter: ErrorFilter::new(&params.filter, params.control_period_us.as_secs_f64()),
            tracker: GraspTracker::new(params.predictive, params.watchdog.hold_after_us),
            guard: OscillationGuard::new(),
            shaping,
            ff_gate: FeedforwardGate::new(),
            history: PoseHistory::new(),
            workspace: Workspace::new(
                params.workspace,
                shaping.linear_acceleration,
                params.control_period_us.as_secs_f64(),
            ),
            kinematics: Kinematics::new(&params.kinematics, &shaping, params.control_period_us.as_secs_f64()),
            joints: None,
            joints_invalid: false,
            robot: None,
            robot_pose: None,
            robot_invalid: false,
            last_estimate_captured: None,
            estimate_problem: None,
            estimate: None,
            events: Deque::new(),
            stats: Stats::default(),
        })
    }

    /// The parameters in force.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.state.mode()
    }

    /// The latched fault, if in [`Mode::Fault`].
    pub fn fault(&self) -> Option<FaultCause> {
        match self.state {
            State::Fault(cause) => Some(cause),
            _ => None,
        }
    }

    /// The reference deformation in force.
    pub fn reference(&self) -> Deformation {
        self.params.reference
    }

    /// The last command returned by [`Controller::handle_tick`].
    pub fn last_command(&self) -> Twist {
        self.command
    }

    /// Counters.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// The next event, oldest first.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    fn push_event(&mut self, e: Event) {
        if self.events.push_back(e).is_err() {
            self.stats.events_dropped += 1;
        }
    }

    fn active(&self) -> bool {
        matches!(self.state, State::Following | State::Holding)
    }

    fn set_state(&mut self, at: Instant, to: State) {
        let from = self.state.mode();
        self.state = to;
        if from != to.mode() {
            if to != State::Following {
                self.filter.reset();
                self.ff_gate = FeedforwardGate::new();
            }
            self.push_event(Event::ModeChanged { at, from, to: to.mode() });
        }
    }

    fn latch(&mut self, at: Instant, cause: FaultCause) {
        if matches!(self.state, State::Fault(_)) {
            return;
        }
        self.push_event(Event::FaultLatched { at, cause });
        self.set_state(at, State::Fault(cause));
    }

    /// The robot has stopped by itself (or is about to): the command goes to zero at once.
    fn robot_halted(&self) -> bool {
        self.robot.is_some_and(|r| {
            r.emergency_stop || r.protective_stop || !r.running || !r.safety_mode.allows_motion() || !r.follower_taking || !r.executing
        })
    }

    /// The first robot condition that forbids motion, if any.
    fn robot_cause(&self, now: Instant) -> Option<FaultCause> {
        let Some(r) = self.robot else {
            return Some(FaultCause::RobotStateTimeout);
        };
        if r.emergency_stop {
            Some(FaultCause::EmergencyStop)
        } else if r.protective_stop {
            Some(FaultCause::ProtectiveStop)
        } else if !r.safety_mode.allows_motion() {
            Some(FaultCause::SafetyStop(r.safety_mode))
        } else if !r.running {
            Some(FaultCause::RobotNotRunning)
        } else if !r.follower_taking {
            Some(FaultCause::FollowerStalled)
        } else if self.robot_invalid {
            Some(FaultCause::RobotStateInvalid)
        } else if self.joints_invalid {
            Some(FaultCause::JointStateInvalid)
        } else if now
            .checked_duration_since(r.measured)
            .is_none_or(|age| age > self.params.watchdog.robot_state_timeout_us)
        {
            Some(FaultCause::RobotStateTimeout)
        } else {
            None
        }
    }

    fn estimate_age(&self, now: Instant) -> Option<Duration> {
        // An estimate stamped after `now` (the tick's clock lags a handle's) counts as stale.
        self.estimate
            .map(|e| now.checked_duration_since(e.captured).unwrap_or(Duration::MAX))
    }

    /// No fresh estimate within `fault_after` of the later of its capture and the enable.
    fn estimate_timed_out(&self, now: Instant) -> bool {
        let since = match self.estimate {
            Some(e) if e.captured > self.enabled_at => e.captured,
            _ => self.enabled_at,
        };
        now.checked_duration_since(since)
            .is_none_or(|age| age > self.params.watchdog.fault_after_us)
    }

    fn hold_reason(&self, now: Instant) -> Option<HoldReason> {
        let (Some(e), Some(age)) = (self.estimate, self.estimate_age(now)) else {
            return Some(HoldReason::NoEstimate);
        };
        if age > self.params.watchdog.hold_after_us {
            return Some(HoldReason::StaleEstimate);
        }
        Axis::ALL
            .into_iter()
            .find(|&a| e.spread.get(a) > self.params.max_spread.get(a))
            .map(HoldReason::LowConfidence)
    }

    fn cause_persists(&self, cause: FaultCause, now: Instant) -> bool {
        match cause {
            FaultCause::EmergencyStop
            | FaultCause::ProtectiveStop
            | FaultCause::RobotNotRunning
            | FaultCause::SafetyStop(_)
            | FaultCause::RobotStateInvalid
            | FaultCause::FollowerStalled
            | FaultCause::JointStateInvalid
            | FaultCause::RobotStateTimeout => self.robot_cause(now).is_some(),
            FaultCause::EstimateNonFinite | FaultCause::EstimateOutsideEnvelope(_) => self.estimate_problem.is_some(),
            FaultCause::EstimateTimeout => self.estimate_age(now).is_none_or(|age| age > self.params.watchdog.fault_after_us),
            FaultCause::OperatorStop | FaultCause::NonFiniteCommand => false,
        }
    }

    fn reject_estimate(&mut self, at: Instant, reason: Rejection) {
        self.stats.estimates_rejected += 1;
        self.push_event(Event::EstimateRejected { at, reason });
    }

    fn estimate_problem(&mut self, now: Instant, cause: FaultCause, reason: Rejection) {
        self.estimate_problem = Some(cause);
        // What the person did is unknown until a valid estimate arrives: track afresh.
        self.tracker.reset();
        self.reject_estimate(now, reason);
        if self.active() {
            self.latch(now, cause);
        }
    }

    /// Takes a new estimate. `now` is the edge's monotonic clock on arrival.
    ///
    /// Rejected (and counted) when stamped in the future or not newer than the newest estimate
    /// seen. A NaN/infinite value or spread, or a value outside the envelope, latches a fault
    /// while following or holding (and forbids enabling otherwise) until a valid one arrives.
    pub fn handle_estimate(&mut self, now: Instant, est: Estimate) {
        if est.captured > now {
            return self.reject_estimate(now, Rejection::FromFuture);
        }
        if self.last_estimate_captured.is_some_and(|last| est.captured <= last) {
            return self.reject_estimate(now, Rejection::OutOfOrder);
        }
        self.last_estimate_captured = Some(est.captured);
        if !est.value.is_finite() || !est.spread.is_finite() {
            return self.estimate_problem(now, FaultCause::EstimateNonFinite, Rejection::NonFinite);
        }
        if let Some(axis) = self.params.envelope.first_outside(&est.value) {
            return self.estimate_problem(now, FaultCause::EstimateOutsideEnvelope(axis), Rejection::OutsideEnvelope(axis));
        }
        self.estimate_problem = None;
        let anchor = if self.params.latency_compensation {
            let Some(flange) = self.history.pose_at(est.captured) else {
                return self.reject_estimate(now, Rejection::NoRobotPose);
            };
            Some(flange * self.flange_to_r * est.value.to_pose())
        } else {
            None
        };
        self.stats.estimates_accepted += 1;
        if let Some(a) = &anchor {
            self.tracker.update(est.captured, a);
        }
        self.estimate = Some(HeldEstimate {
            captured: est.captured,
            value: est.value,
            spread: est.spread,
            anchor,
        });
    }

    /// Takes a new robot state. `now` is the edge's monotonic clock on arrival.
    ///
    /// Rejected when stamped in the future or not newer than the newest state seen. Stop flags
    /// and a NaN or implausible pose latch a fault while following or holding.
    pub fn handle_robot_state(&mut self, now: Instant, s: RobotState) {
        let reject = |c: &mut Self, reason| {
            c.stats.robot_states_rejected += 1;
            c.push_event(Event::RobotStateRejected { at: now, reason });
        };
        if s.measured > now {
            return reject(self, Rejection::FromFuture);
        }
        if self.robot.is_some_and(|r| s.measured <= r.measured) {
            return reject(self, Rejection::OutOfOrder);
        }
        self.robot = Some(RobotFlags {
            measured: s.measured,
            running: s.running,
            protective_stop: s.protective_stop,
            emergency_stop: s.emergency_stop,
            safety_mode: s.safety_mode,
            follower_taking: s.follower_taking,
            executing: s.executing,
        });
        let pose = s.flange.to_isometry();
        let pose_ok = plausible(&s.flange) && pose.rotation.coords.iter().all(|v| v.is_finite());
        self.robot_invalid = !pose_ok;
        if pose_ok {
            self.robot_pose = Some(pose);
            self.history.push(s.measured, pose);
        } else {
            reject(self, Rejection::NonFinite);
        }
        if let Some(k) = &self.kinematics {
            // With an implausible pose there is nothing to compare the joints with: that pose's
            // own fault is the one reported.
            self.joints = s.joints.filter(|q| pose_ok && k.plausible(q, &pose));
            self.joints_invalid = pose_ok && self.joints.is_none();
        }
        if self.active()
            && let Some(cause) = self.robot_cause(now).filter(|c| *c != FaultCause::RobotStateTimeout)
        {
            self.latch(now, cause);
        }
    }

    /// Takes an operator command.
    pub fn handle_operator(&mut self, now: Instant, op: Operator) {
        match op {
            Operator::Enable => match self.state {
                State::Fault(cause) => self.push_event(Event::EnableRefused { at: now, cause }),
                State::Disabled => {
                    if let Some(cause) = self.robot_cause(now).or(self.estimate_problem) {
                        self.push_event(Event::EnableRefused { at: now, cause });
                    } else {
                        self.enabled_at = now;
                        let to = if self.hold_reason(now).is_some() {
                            State::Holding
                        } else {
                            State::Following
                        };
                        self.set_state(now, to);
                    }
                }
                State::Following | State::Holding => {}
            },
            Operator::Disable => {
                if self.active() {
                    self.set_state(now, State::Disabled);
                }
            }
            Operator::Stop => self.latch(now, FaultCause::OperatorStop),
            Operator::Reset => {
                if let State::Fault(cause) = self.state {
                    if self.cause_persists(cause, now) {
                        self.push_event(Event::ResetRefused { at: now, cause });
                    } else {
                        self.push_event(Event::FaultCleared { at: now, cause });
                        self.set_state(now, State::Disabled);
                    }
                }
            }
            Operator::SetReference(d) => match self.params.envelope.first_outside(&d) {
                Some(axis) => self.push_event(Event::ReferenceRefused { at: now, axis }),
                None => {
                    self.params.reference = d;
                    self.push_event(Event::ReferenceChanged { at: now, reference: d });
                }
            },
        }
    }

    /// The newest estimate expressed in the robot's current grasp frame.
    fn current_deformation(&self) -> Option<Deformation> {
        let e = self.estimate?;
        match (e.anchor, self.robot_pose) {
            (Some(anchor), Some(flange)) => Some(Deformation::from_pose(&((flange * self.flange_to_r).inverse() * anchor)).0),
            _ => Some(e.value),
        }
    }

    /// The deformation the law acts on, and the predictive law's feedforward in R's axes
    /// (before its dead band): the newest estimate in the robot's current frame and no
    /// feedforward for the proportional law; the tracked grasp predicted to `now`, in the
    /// robot's current frame, and the velocity R needs to keep it, for the predictive law.
    /// `current` is [`Self::current_deformation`], which the caller has already computed.
    fn law_input(&self, now: Instant, current: Option<Deformation>) -> Option<(Deformation, [f64; 5])> {
        let d = current?;
        if self.params.law != Law::Predictive {
            return Some((d, [0.0; 5]));
        }
        let (Some(m), Some(flange)) = (self.tracker.predict(now), self.robot_pose) else {
            return Some((d, [0.0; 5]));
        };
        let r = flange * self.flange_to_r;
        let predicted = Deformation::from_pose(&(r.inverse() * m.pose)).0;
        // R keeps its pose relative to H when it turns with H and moves with H's point velocity
        // at R's origin: v_H + ω_H × (p_R − p_H). Expressed in R; R's x rotation is not
        // commanded (the state has none), as in the proportional law.
        let lever = r.translation.vector - m.pose.translation.vector;
        let v = r.rotation.inverse() * (m.linear + m.angular.cross(&lever));
        let w = r.rotation.inverse() * m.angular;
        let k = self.params.predictive.feedforward_gain;
        Some((predicted, [v.x * k, v.y * k, v.z * k, w.y * k, w.z * k]))
    }

    /// The control law: filtered, dead-banded, proportional, plus the (dead-banded)
    /// feedforward; returns the desired flange twist in base, the dead-band mask (bit set: the
    /// axis commands rest) and the feedforward used.
    fn control_law(&mut self, d: &Deformation, ff: [f64; 5], dt_s: f64) -> (Twist, u8, PerAxis) {
        let p = &self.params;
        let e = self.filter.update(d.minus(&p.reference).to_array(), dt_s);
        let (gains, bands) = (p.gains.to_array(), p.dead_band.to_array());
        let ff_bands = p.predictive.feedforward_dead_band.to_array();
        let soft = |x: f64, band: f64| {
            let excess = libm::fabs(x) - band;
            if excess <= 0.0 { 0.0 } else { libm::copysign(excess, x) }
        };
        let mut mask = 0u8;
        let ff = self.ff_gate.apply(ff, ff_bands);
        let ff = if p.law == Law::Predictive {
            self.guard.apply(ff, ff_bands, dt_s)
        } else {
            ff
        };
        let v: [f64; 5] = core::array::from_fn(|i| {
            let fb = gains[i] * soft(e[i], bands[i]);
            if fb == 0.0 && ff[i] == 0.0 {
                mask |= 1 << i;
            }
            fb + ff[i]
        });
        let ff = PerAxis::from_array(ff);
        let Some(flange) = self.robot_pose else {
            return (Twist::ZERO, mask, PerAxis::default());
        };
        let r_in_base = flange.rotation * self.flange_to_r.rotation;
        let linear_r = r_in_base * Vector3::new(v[0], v[1], v[2]);
        let angular = r_in_base * Vector3::new(0.0, v[3], v[4]);
        // R moves with `linear_r`; the flange, `lever` away from it, moves with v − ω × lever.
        let lever = flange.rotation * self.flange_to_r.translation.vector;
        let linear = linear_r - angular.cross(&lever);
        (
            Twist {
                linear: linear.into(),
                angular: angular.into(),
            },
            mask,
            ff,
        )
    }

    /// Where the TCP is now: the newest robot pose moved on by the command since it was
    /// measured (the robot runs on it meanwhile). `None` without a pose.
    fn tcp(&self, now: Instant) -> Option<[f64; 3]> {
        let (pose, robot) = (self.robot_pose?, self.robot?);
        let age = now
            .saturating_duration_since(robot.measured)
            .min(self.params.watchdog.robot_state_timeout_us)
            .as_secs_f64();
        let p = pose.translation.vector;
        Some(core::array::from_fn(|i| p[i] + self.command.linear[i] * age))
    }

    /// Runs one control cycle at `now` and returns the command to send.
    ///
    /// The command is finite, within every speed limit, and differs from the previous one by
    /// at most the acceleration limits times the time since the previous tick, except that it
    /// drops to zero at once when the robot reports a stop or leaves running mode.
    pub fn handle_tick(&mut self, now: Instant) -> TickOutput {
        self.stats.ticks += 1;
        let dt_s = self.last_tick.map_or(0.0, |t| now.saturating_duration_since(t).as_secs_f64());
        if self.last_tick.is_none_or(|t| now > t) {
            self.last_tick = Some(now);
        }

        if self.active() {
            let cause = self
                .robot_cause(now)
                .or(self.estimate_problem)
                .or(self.estimate_timed_out(now).then_some(FaultCause::EstimateTimeout));
            if let Some(cause) = cause {
                self.latch(now, cause);
            } else {
                let to = if self.hold_reason(now).is_some() {
                    State::Holding
                } else {
                    State::Following
                };
                self.set_state(now, to);
            }
        }

        let mut limits = ActiveLimits::default();
        let mut condition = None;
        let deformation = self.current_deformation();
        let mut feedforward = PerAxis::default();
        let desired = match (self.state, self.law_input(now, deformation)) {
            (State::Following, Some((d, ff))) => {
                let (t, mask, used) = self.control_law(&d, ff, dt_s);
                limits.dead_band = mask;
                feedforward = used;
                t
            }
            _ => Twist::ZERO,
        };

        let command = if self.robot_halted() {
            limits.immediate_stop = !self.command.is_zero();
            Twist::ZERO
        } else {
            let (capped, speed) = limit_speed(&desired, &self.params.limits);
            let capped = match (&self.kinematics, &self.joints) {
                (Some(k), Some(q)) => {
                    let s = k.scale(q, &capped);
                    limits.kinematic = s.limit;
                    condition = Some(s.condition);
                    s.twist
                }
                _ => capped,
            };
            let (out, accel) = match self.tcp(now) {
                Some(tcp) => {
                    let g = self.workspace.govern(&tcp, &self.command, &capped, dt_s, &self.shaping);
                    limits.boundary = g.boundary;
                    (g.command, g.acceleration_limited)
                }
                None => limit_acceleration(&self.command, &capped, dt_s, &self.shaping),
            };
            limits.speed = speed;
            limits.acceleration = accel;
            if out.is_finite() {
                out
            } else {
                // Defence in depth: never emit a NaN. Hold the last (finite) command and fault,
                // so the next ticks ramp it down.
                self.latch(now, FaultCause::NonFiniteCommand);
                self.command
            }
        };
        self.command = command;

        let status = match self.state {
            State::Fault(cause) => StatusCode::Fault(cause),
            State::Disabled => StatusCode::Disabled,
            State::Holding => StatusCode::Holding(self.hold_reason(now).unwrap_or(HoldReason::StaleEstimate)),
            State::Following if let Some(b) = limits.boundary => StatusCode::AtBoundary(b),
            State::Following if let Some(k) = limits.kinematic => StatusCode::Kinematic(k),
            State::Following if limits.acceleration => StatusCode::AccelerationLimited,
            State::Following if limits.speed => StatusCode::SpeedLimited,
            State::Following if limits.dead_band == 0b1_1111 => StatusCode::DeadBand,
            State::Following => StatusCode::Following,
        };
        TickOutput {
            command,
            mode: self.state.mode(),
            status,
            limits,
            estimate_age: self.estimate_age(now),
            deformation,
            feedforward,
            condition,
        }
    }
}
