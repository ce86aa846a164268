//! Cross-crate integration tests that are not closed-loop scenarios (those, `e2e` and `e2e_model`,
//! are binaries of their own so that no other test competes with a cell for the CPU).
//!
//! One test binary for the crate's integration tests (one link instead of one per file); each
//! module is one concern and says what it covers.

mod acquire;
mod cli_run;
mod dataset_tools;
mod design_doc;
mod recording;
mod ros_interop;
mod security_nodes;
mod ur_bridge;
mod ur_check;
mod ur_standin;
mod urscript_rules;
