//! plyfollow's control core: deterministic, `no_std`, no allocation, no clock.
//!
//! It turns deformation estimates of a soft ply and the robot's state into a saturated
//! base-frame twist for a Universal Robots arm, once per tick, and supervises the person's and
//! the material's safety while doing so. It is a sans-IO state machine in the style of
//! quinn-proto and smoltcp: inputs go in through `handle_*` methods that carry the time, the
//! command comes back from [`Controller::handle_tick`] as plain data, and state changes come out
//! of [`Controller::poll_event`]. The edges (crate `plyfollow-io`) own clocks, sockets, threads
//! and allocation.
//!
//! ```
//! use plyfollow_core::{Controller, Estimate, Operator, Params, RobotState, Instant, Deformation, PerAxis, PoseVec, SafetyMode};
//! let mut c = Controller::new(Params::default()).unwrap();
//! let t0 = Instant::from_millis(1_000);
//! let robot = RobotState { measured: t0, flange: PoseVec::IDENTITY, running: true, protective_stop: false, emergency_stop: false,
//!     safety_mode: SafetyMode::Normal, follower_taking: true, executing: true, joints: None };
//! c.handle_robot_state(t0, robot);
//! c.handle_estimate(t0, Estimate { captured: t0, value: Deformation::new(0.0, 0.70, 0.0, 0.0, 0.0), spread: PerAxis::default() });
//! c.handle_operator(t0, Operator::Enable);
//! let out = c.handle_tick(t0);
//! assert_eq!(out.mode, plyfollow_core::Mode::Following);
//! ```
#![no_std]
#![forbid(unsafe_code)]
#![deny(missing_docs)]

pub mod controller;
pub mod deform;
pub mod filter;
pub mod history;
pub mod kinematics;
pub mod limits;
pub mod params;
pub mod predict;
pub mod preprocess;
pub mod time;
pub mod workspace;

pub use controller::{
    ActiveLimits, Controller, EVENT_CAPACITY, Estimate, Event, FaultCause, HoldReason, Mode, Operator, Rejection, RobotState, SafetyMode,
    Stats, StatusCode, TickOutput,
};
pub use deform::{Axis, Deformation, PerAxis, PoseVec};
pub use kinematics::{KinematicLimit, KinematicParams, RobotModel, Singularity};
pub use limits::Twist;
pub use params::{
    Envelope, FilterKind, FilterParams, Law, LimitParams, LinAng, MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, ParamError, Params,
    PredictiveParams, REDUCED_SPEED, WatchdogParams,
};
pub use preprocess::{
    Crop, DynamicMask, MaskMode, MaskShape, PreprocessError, PreprocessParams, PreprocessStats, Preprocessor, StaticMask,
};
pub use time::{Duration, Instant};
pub use workspace::{Aabb, Boundary, KeepOut, WorkspaceParams};
