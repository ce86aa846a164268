//! plyfollow-io's integration tests over real Zenoh on loopback, real ONNX files and the real
//! `plyfollow` binary (the control loop's allocation count is its own binary: it installs a
//! counting allocator).
//!
//! One test binary for the crate's integration tests (one link instead of one per file); each
//! module is one concern and says what it covers.

mod cli;
mod common;
mod control_node;
mod decoders;
mod estimator;
mod guard;
mod link;
mod perception;
mod security;
mod zenoh_loopback;
