//! The core's integration tests: closed loops on a kinematic plant, the supervisor's rules, the
//! depth preprocessing and the safety properties.
//!
//! One test binary for the crate's integration tests (one link instead of one per file); each
//! module is one concern and says what it covers.

mod closed_loop;
mod common;
mod kinematics;
mod preprocess;
mod properties;
mod supervisor;
mod workspace;
