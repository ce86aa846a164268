//! Zenoh key expressions (docs/design.md §4). All of plyfollow's keys are built here.

use thiserror::Error;

/// The default cell name.
pub const DEFAULT_CELL: &str = "cell1";

/// A cell name that cannot be used in a key expression.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KeyError {
    /// The cell name is empty.
    #[error("cell name is empty")]
    Empty,
    /// The cell name contains a character that has a meaning in key expressions.
    #[error("cell name {name:?} contains {ch:?}: use letters, digits, '-' and '_' only")]
    BadChar {
        /// The name given.
        name: String,
        /// The first offending character.
        ch: char,
    },
}

/// The keys' tails: what follows `plyfollow/<cell>/` (recordings name their topics by them).
pub mod tail {
    /// `camera/depth`.
    pub const CAMERA_DEPTH: &str = "camera/depth";
    /// `camera/status`.
    pub const CAMERA_STATUS: &str = "camera/status";
    /// `camera/mask`.
    pub const CAMERA_MASK: &str = "camera/mask";
    /// `perception/estimate`.
    pub const PERCEPTION_ESTIMATE: &str = "perception/estimate";
    /// `perception/status`.
    pub const PERCEPTION_STATUS: &str = "perception/status";
    /// `robot/state`.
    pub const ROBOT_STATE: &str = "robot/state";
    /// `control/command`.
    pub const CONTROL_COMMAND: &str = "control/command";
    /// `control/status`.
    pub const CONTROL_STATUS: &str = "control/status";
    /// `control/operator`.
    pub const CONTROL_OPERATOR: &str = "control/operator";
    /// `sim/truth`.
    pub const SIM_TRUTH: &str = "sim/truth";
    /// `sim/unlock`.
    pub const SIM_UNLOCK: &str = "sim/unlock";
    /// `sim/fault`.
    pub const SIM_FAULT: &str = "sim/fault";
}

/// The key expressions of one cell, under the prefix `plyfollow/<cell>`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Default for Keys {
    fn default() -> Self {
        Keys {
            prefix: format!("plyfollow/{DEFAULT_CELL}"),
        }
    }
}

impl Keys {
    /// Keys for the cell `cell` (letters, digits, `-`, `_`).
    pub fn for_cell(cell: &str) -> Result<Keys, KeyError> {
        if cell.is_empty() {
            return Err(KeyError::Empty);
        }
        if let Some(ch) = cell.chars().find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_')) {
            return Err(KeyError::BadChar { name: cell.to_owned(), ch });
        }
        Ok(Keys {
            prefix: format!("plyfollow/{cell}"),
        })
    }

    /// `plyfollow/<cell>`.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn key(&self, tail: &str) -> String {
        format!("{}/{tail}", self.prefix)
    }

    /// Depth frames (`DepthFrame`, binary).
    pub fn camera_depth(&self) -> String {
        self.key(tail::CAMERA_DEPTH)
    }
    /// The camera source's status (`CameraStatus` JSON).
    pub fn camera_status(&self) -> String {
        self.key(tail::CAMERA_STATUS)
    }
    /// Segmentation hints (`MaskHint` JSON).
    pub fn camera_mask(&self) -> String {
        self.key(tail::CAMERA_MASK)
    }
    /// Deformation estimates (`Estimate` JSON).
    pub fn perception_estimate(&self) -> String {
        self.key(tail::PERCEPTION_ESTIMATE)
    }
    /// The perception node's status (`PerceptionStatus` JSON).
    pub fn perception_status(&self) -> String {
        self.key(tail::PERCEPTION_STATUS)
    }
    /// The robot's state (`RobotState` JSON).
    pub fn robot_state(&self) -> String {
        self.key(tail::ROBOT_STATE)
    }
    /// The control node's twist commands (`TwistCommand` JSON).
    pub fn control_command(&self) -> String {
        self.key(tail::CONTROL_COMMAND)
    }
    /// The control node's status (`ControlStatus` JSON).
    pub fn control_status(&self) -> String {
        self.key(tail::CONTROL_STATUS)
    }
    /// Operator commands (`OperatorCommand` JSON).
    pub fn control_operator(&self) -> String {
        self.key(tail::CONTROL_OPERATOR)
    }
    /// The simulator's true deformation state (`SimTruth` JSON).
    pub fn sim_truth(&self) -> String {
        self.key(tail::SIM_TRUTH)
    }
    /// Simulator only: a put here unlocks the emulated robot's protective stop.
    pub fn sim_unlock(&self) -> String {
        self.key(tail::SIM_UNLOCK)
    }
    /// Simulator only: a put of a fault (JSON) here injects it now.
    pub fn sim_fault(&self) -> String {
        self.key(tail::SIM_FAULT)
    }
    /// The liveliness token of node `node`.
    pub fn alive(&self, node: &str) -> String {
        self.key(&format!("alive/{node}"))
    }
    /// The control claim of a session: `alive/control/<session>`. The UR bridge executes only
    /// the commands of the oldest live claim (see `msg::control::SessionId`).
    pub fn control_claim(&self, session: &str) -> String {
        self.key(&format!("alive/control/{session}"))
    }
    /// Every control claim: `alive/control/*`.
    pub fn control_claims(&self) -> String {
        self.key("alive/control/*")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_the_design_table() {
        let k = Keys::for_cell("cell7").unwrap();
        assert_eq!(k.camera_depth(), "plyfollow/cell7/camera/depth");
        assert_eq!(k.sim_truth(), "plyfollow/cell7/sim/truth");
        assert_eq!(k.alive("sim"), "plyfollow/cell7/alive/sim");
        assert_eq!(Keys::default().prefix(), "plyfollow/cell1");
    }

    #[test]
    fn bad_cell_names_are_refused() {
        assert_eq!(Keys::for_cell(""), Err(KeyError::Empty));
        for bad in ["a/b", "a*", "$x", "a b", "a?"] {
            assert!(matches!(Keys::for_cell(bad), Err(KeyError::BadChar { .. })), "{bad}");
        }
    }
}
