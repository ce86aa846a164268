//! plyfollow's edges: Zenoh key expressions and message codecs, the Zenoh command-line
//! conventions, and (in later issues) the nodes and the `plyfollow` CLI.
//!
//! Everything that crosses a process boundary is defined here once, so the simulator, the nodes
//! and outside tools agree on it (DESIGN.md §4).

pub mod estimator;
pub mod keys;
pub mod msg;
pub mod zenoh_args;

pub use zenoh_args::{ZenohArgs, ZenohError, ZenohMode};

pub use keys::{KeyError, Keys};
pub use msg::depth::{DEPTH_FRAME_ENCODING, DepthFrame, DepthPixels, FrameError};
pub use msg::truth::SimTruth;
