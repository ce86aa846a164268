//! `sim/truth`: the simulator's true state, for evaluation.

use plyfollow_core::Deformation;
use serde::{Deserialize, Serialize};

/// The true deformation state at one camera exposure, published by the simulator only.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimTruth {
    /// The depth frame this truth belongs to.
    pub frame_seq: u64,
    /// The exposure instant, UNIX microseconds (equal to the frame's `stamp_us`).
    pub stamp_us: u64,
    /// The true pose of H in R.
    pub deformation: Deformation,
    /// The true TCP pose in the base frame: `[x, y, z, rx, ry, rz]` (metres, rotation vector).
    pub tcp_pose: [f64; 6],
    /// The person's grasp configuration.
    pub grasp: String,
    /// The ply's material.
    pub material: String,
    /// The scenario being played.
    pub scenario: String,
}
