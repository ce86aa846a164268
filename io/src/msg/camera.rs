//! `camera/status`: the camera source's JSON status (docs/design.md §4).

use serde::{Deserialize, Serialize};

use crate::msg::estimate::Stats;

/// Why a ROS 2 message did not become a depth frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectKind {
    /// Not a CDR encapsulation of the message (truncated, another representation, trailing bytes).
    Malformed,
    /// An encoding other than 16UC1 / 32FC1.
    Encoding,
    /// Big-endian pixel data.
    BigEndian,
    /// `step` shorter than a row, or data not `step · height` bytes.
    Step,
    /// A size the model was not trained for (or zero).
    Size,
    /// A stamp ahead of this computer's clock.
    Future,
    /// A stamp before 1970, malformed, or not after the previous frame's.
    Stamp,
    /// No `CameraInfo` yet, or one that does not match the model's camera.
    CameraInfo,
}

impl RejectKind {
    /// Every kind, in the counters' order.
    pub const ALL: [RejectKind; 8] = [
        RejectKind::Malformed,
        RejectKind::Encoding,
        RejectKind::BigEndian,
        RejectKind::Step,
        RejectKind::Size,
        RejectKind::Future,
        RejectKind::Stamp,
        RejectKind::CameraInfo,
    ];
}

/// Counters of a camera source since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraCounters {
    /// Image messages received.
    pub received: u64,
    /// Frames published on `camera/depth`.
    pub published: u64,
    /// `CameraInfo` messages received.
    pub camera_infos: u64,
    /// Refused: malformed CDR (images and camera infos).
    pub malformed: u64,
    /// Refused: another encoding.
    pub encoding: u64,
    /// Refused: big-endian pixels.
    pub big_endian: u64,
    /// Refused: step or data length.
    pub step: u64,
    /// Refused: a size the model was not trained for.
    pub size: u64,
    /// Refused: a stamp from the future.
    pub future: u64,
    /// Refused: a stamp not after the last one, or not a UNIX time.
    pub stamp: u64,
    /// Refused: no matching `CameraInfo`.
    pub camera_info: u64,
}

impl CameraCounters {
    /// Counts one refusal of `kind`.
    pub fn count(&mut self, kind: RejectKind) {
        *self.of_mut(kind) += 1;
    }

    /// The count of `kind`.
    pub fn of(&self, kind: RejectKind) -> u64 {
        let mut c = *self;
        *c.of_mut(kind)
    }

    fn of_mut(&mut self, kind: RejectKind) -> &mut u64 {
        match kind {
            RejectKind::Malformed => &mut self.malformed,
            RejectKind::Encoding => &mut self.encoding,
            RejectKind::BigEndian => &mut self.big_endian,
            RejectKind::Step => &mut self.step,
            RejectKind::Size => &mut self.size,
            RejectKind::Future => &mut self.future,
            RejectKind::Stamp => &mut self.stamp,
            RejectKind::CameraInfo => &mut self.camera_info,
        }
    }

    /// All refusals.
    pub fn refused(&self) -> u64 {
        RejectKind::ALL.iter().map(|k| self.of(*k)).sum()
    }
}

/// The camera source's status, published on `camera/status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraStatus {
    /// When this status was made, UNIX µs.
    pub stamp_us: u64,
    /// The Zenoh key the images come from.
    pub image_key: String,
    /// Frames published per second over the last status period.
    pub rate_hz: f64,
    /// Capture (`header.stamp`) to republication, ms, over the last status period.
    pub age_ms: Stats,
    /// Whether the last `CameraInfo` matched the model's camera (`null`: none seen).
    pub camera_info_ok: Option<bool>,
    /// Counters since start.
    pub counters: CameraCounters,
    /// The most recent refusal, in words.
    pub last_error: Option<String>,
}
