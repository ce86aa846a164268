//! The simulated world's integration tests: camera, ply, person scripts, the emulated UR controller
//! over real Modbus TCP, and the world served on real Zenoh.
//!
//! One test binary for the crate's integration tests (one link instead of one per file); each
//! module is one concern and says what it covers.

mod camera;
mod common;
mod dataset;
mod ply;
mod serve;
mod ur_modbus;
mod world;
