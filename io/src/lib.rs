//! plyfollow's edges: Zenoh key expressions and message codecs, the Zenoh command-line
//! conventions, depth PNGs, the tract estimator and the perception node (the control node, the
//! UR bridge and the rest of the `plyfollow` CLI come in later issues).
//!
//! Everything that crosses a process boundary is defined here once, so the simulator, the nodes
//! and outside tools agree on it (DESIGN.md §4).

pub mod depth_png;
pub mod estimator;
pub mod keys;
pub mod msg;
pub mod perception;
pub mod zenoh_args;

pub use zenoh_args::{ZenohArgs, ZenohError, ZenohMode};

pub use keys::{KeyError, Keys};
pub use msg::depth::{DEPTH_FRAME_ENCODING, DepthFrame, DepthPixels, FrameError};
pub use msg::estimate::{Estimate, MaskHint, PerceptionCounters, PerceptionStatus, Stats};
pub use msg::truth::SimTruth;
pub use perception::{PerceptionError, PerceptionNode, PerceptionOptions};
