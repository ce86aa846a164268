//! The UR bridge (DESIGN.md §5): the register codec, the register addresses, and the
//! [`UrBridge`] node that links `control/command` and `robot/state` to a UR controller's Modbus
//! TCP server.
//!
//! The bridge polls, in three function-3 requests per period, 140–141 (the follower's last
//! sequence and status), 258–275 (robot mode, stops, safety mode, joints) and 400–405 (TCP pose),
//! and publishes one `robot/state` per poll. Each command becomes one function-16 write of
//! registers 128–138 with a fresh sequence number; the URScript follower
//! (`config/urscript/plyfollow_follower.script`) consumes it by the seqlock rule.

mod bridge;
pub mod codec;

pub use bridge::{BridgeCounters, BridgeError, BridgeReport, MIN_POLL_RATE_HZ, UrBridge, UrBridgeOptions};
pub use codec::{RangeError, decode_signed, encode_acceleration, encode_signed, encode_unsigned};

/// Register addresses of DESIGN.md §5 (the same numbers as the simulator's `ur::addr`).
pub mod regs {
    /// Sequence number, start of the command block (the block is 128–138).
    pub const SEQ_START: u16 = 128;
    /// Mode: 0 stop, 1 follow.
    pub const MODE: u16 = 129;
    /// Linear velocity x in base (0.1 mm/s); y and z follow.
    pub const LINEAR_X: u16 = 130;
    /// Angular velocity x in base (0.1 mrad/s); y and z follow.
    pub const ANGULAR_X: u16 = 133;
    /// Acceleration limit, mm/s².
    pub const ACCELERATION: u16 = 136;
    /// Sequence number, end of the command block.
    pub const SEQ_END: u16 = 137;
    /// Command timeout, ms.
    pub const TIMEOUT: u16 = 138;
    /// Last sequence consumed (written by the follower).
    pub const LAST_SEQ: u16 = 140;
    /// Follower status (written by the follower).
    pub const FOLLOWER_STATUS: u16 = 141;
    /// Robot mode (7 = running).
    pub const ROBOT_MODE: u16 = 258;
    /// Protective stop (0/1).
    pub const PROTECTIVE_STOP: u16 = 261;
    /// Emergency stop (0/1).
    pub const EMERGENCY_STOP: u16 = 262;
    /// Safety mode.
    pub const SAFETY_MODE: u16 = 266;
    /// Joint 1 position (mrad); joints 2–6 follow.
    pub const JOINT_1: u16 = 270;
    /// TCP x in base (0.1 mm); y, z follow, then the rotation vector (mrad).
    pub const TCP_X: u16 = 400;
}
