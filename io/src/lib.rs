//! plyfollow's edges: Zenoh key expressions and message codecs, the Zenoh command-line
//! conventions, depth PNGs, the tract estimator, configuration files ([`config`]), the edge clock
//! ([`clock`]) and the nodes: perception ([`PerceptionNode`]), the fixed-rate control node
//! ([`ControlNode`]) and the UR bridge ([`ur`]: the Modbus register codec and [`UrBridge`]); a
//! cell's certificates for Zenoh's mutual TLS ([`certs`]); the `plyfollow` CLI lives in
//! `src/bin/plyfollow/`.
//!
//! Everything that crosses a process boundary is defined here once, so the simulator, the nodes
//! and outside tools agree on it (docs/design.md §4).

pub mod camera;
pub mod certs;
pub mod clock;
pub mod config;
pub mod control;
pub mod depth_png;
pub mod estimator;
pub mod keys;
pub mod live_view;
pub mod logs;
pub mod msg;
pub mod perception;
pub mod plot;
pub mod record;
pub mod replay;
pub mod ros;
pub mod sched;
pub mod ur;
pub mod util;
pub mod zenoh_args;

pub use zenoh_args::{ZenohArgs, ZenohError, ZenohMode};

pub use clock::Clock;
pub use control::{ControlError, ControlLoop, ControlNode, ControlOptions, ControlReport, LoopPorts, LoopWindow, TickRecord};
pub use keys::{KeyError, Keys};
pub use msg::control::{CommandMode, ControlCounters, ControlStatus, LoopStats, OperatorCommand, TwistCommand};
pub use msg::depth::{DEPTH_FRAME_ENCODING, DepthFrame, DepthPixels, FrameError};
pub use msg::estimate::{Estimate, MaskHint, PerceptionCounters, PerceptionStatus, Stats};
pub use msg::robot::{LinkState, RobotState};
pub use msg::truth::SimTruth;
pub use perception::{PerceptionError, PerceptionNode, PerceptionOptions};
pub use ur::{BridgeCounters, BridgeError, BridgeReport, UrBridge, UrBridgeOptions};

/// An error and its causes on one line, `outer: cause: …`. Our errors say their cause only in
/// `source()`, so each appears once; a library error that also prints its cause in its own
/// message (its text ends with the cause's) has the repeat left out.
pub fn error_report(e: &(dyn std::error::Error + 'static)) -> String {
    let mut prev = e.to_string().trim_end().to_owned();
    let mut line = prev.clone();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string().trim_end().to_owned();
        if !prev.ends_with(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        prev = text;
        cause = c.source();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::error_report;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}")]
    struct Named {
        path: String,
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("loading the model")]
    struct Outer(#[source] Named);

    /// As some libraries write theirs: the cause in the message and in `source()`.
    #[derive(Debug, thiserror::Error)]
    #[error("transport error: {0}")]
    struct Repeating(#[source] std::io::Error);

    #[derive(Debug, thiserror::Error)]
    #[error("reading 400–405")]
    struct Request(#[source] Repeating);

    #[test]
    fn each_cause_is_said_once() {
        let missing = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = Outer(Named {
            path: "/m/model.toml".into(),
            source: missing(),
        });
        assert_eq!(error_report(&e), "loading the model: /m/model.toml: no such file");
        let e = Request(Repeating(missing()));
        assert_eq!(error_report(&e), "reading 400–405: transport error: no such file");
    }
}
