//! The edge's mapping of the JSON inputs onto the core's `Copy` inputs: wall-clock stamps onto
//! the node's monotonic clock, the bridge's link and robot mode onto what the core may use.

use plyfollow_core::{Instant, PoseVec};

use crate::clock::Clock;
use crate::msg::estimate::Estimate as EstimateMsg;
use crate::msg::robot::{LinkState, ROBOT_MODE_RUNNING, RobotState as RobotStateMsg};

/// The core's robot state for a bridge message, or `None` when the bridge's link is down.
/// `measured` is the message's stamp mapped onto `clock` at receipt.
pub fn robot_state_input(msg: &RobotStateMsg, now_wall_us: u64, now: Instant) -> Option<plyfollow_core::RobotState> {
    if msg.link != LinkState::Connected {
        return None;
    }
    let [x, y, z, rx, ry, rz] = msg.tcp_pose;
    Some(plyfollow_core::RobotState {
        measured: Clock::from_stamp(msg.stamp_us, now_wall_us, now),
        flange: PoseVec {
            translation: [x, y, z],
            rotation_vector: [rx, ry, rz],
        },
        running: msg.robot_mode == ROBOT_MODE_RUNNING,
        protective_stop: msg.protective_stop,
        emergency_stop: msg.emergency_stop,
        safety_mode: plyfollow_core::SafetyMode::from_code(msg.safety_mode),
        follower_taking: !msg.follower_stalled,
        // The bridge's guard is not ramping the robot down on its own: while it is, the core's
        // command is held at zero and restarts from rest, from the guard's final mode-0 block.
        // (A follower watchdog stop is not counted: the guard's reference is still the last
        // written twist, which the core's continuing command is within reach of.)
        executing: !msg.guard.stopping,
        joints: Some(msg.joints),
    })
}

/// The core's estimate for a perception message; `captured` is its capture stamp mapped onto the
/// clock at receipt.
pub fn estimate_input(msg: &EstimateMsg, now_wall_us: u64, now: Instant) -> plyfollow_core::Estimate {
    plyfollow_core::Estimate {
        captured: Clock::from_stamp(msg.captured_stamp_us, now_wall_us, now),
        value: msg.value,
        spread: msg.spread,
    }
}
