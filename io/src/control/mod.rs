//! The fixed-rate control node: `perception/estimate`, `robot/state` and `control/operator` in,
//! `control/command` (every tick) and `control/status` (10 Hz by default) out (docs/design.md §1, §3,
//! §4).
//!
//! # Threads and queues
//!
//! - **Zenoh callbacks** (Zenoh's threads) decode the JSON inputs, turn them into the core's
//!   `Copy` inputs *at the edge* (wall-clock stamps mapped onto the node's monotonic [`Clock`],
//!   docs/design.md §3) and push them into bounded lock-free queues ([`ArrayQueue`](crossbeam_queue::ArrayQueue)). Malformed
//!   messages are counted and logged at most once a second per input; nothing panics.
//! - **The control thread** (`plyfollow-control`, a plain OS thread, not a tokio task) runs
//!   [`ControlLoop::run`]: absolute deadlines `start + k · period`, so timing errors never
//!   accumulate, except where a new estimate restarts the grid (below). Each tick drains the queues into the core (robot states first, so the pose
//!   history covers the estimates; operator commands last), reads the clock, calls
//!   [`Controller::handle_tick`](plyfollow_core::Controller::handle_tick), and pushes the [`TwistCommand`] and the core's events into
//!   outbound queues. It keeps the loop's timing statistics in fixed-size storage and hands a
//!   [`LoopWindow`] out once per status period. After warm-up it allocates nothing (proved by
//!   `io/tests/control_alloc.rs`), takes no lock and makes no system call but the clock, the
//!   sleep and waking the publisher.
//! - **The publisher thread** (`plyfollow-control-pub`) is woken by the control thread after each
//!   command (`Thread::unpark`, no allocation), encodes and publishes the commands, logs the
//!   core's events with `tracing`, and publishes `control/status` for each loop window.
//!
//! # Choices
//!
//! - **Full input queues.** Estimates and robot states: the *oldest* queued one is dropped (only
//!   the newest data matters to a controller; the dropped pose only thins the pose history).
//!   Operator commands: the *new* one is refused and warned about (a queue of 16 cannot fill at a
//!   125 Hz drain unless someone floods it). Commands out: the oldest unpublished one is
//!   dropped. Every loss is counted (`input_overflow`, `output_overflow`, `events_dropped`).
//! - **Overruns.** A tick that starts more than a whole period after its deadline counts the
//!   deadlines it missed as overruns and skips ahead to the latest due deadline, instead of
//!   bursting ticks to catch up.
//! - **Sleeping.** `std::thread::sleep` until the deadline by default. [`ControlOptions::spin`]
//!   makes the loop sleep until that long before the deadline and then `yield_now` until it.
//!   A spin lowers the mean lateness but not the tails, which the machine's load sets
//!   (`bench/control-loop.sh`, figures in BENCHMARKS.md); lateness of a few hundred µs is
//!   immaterial to a 125 Hz loop whose commands are valid for 50 ms, while a spin takes CPU from
//!   the perception node's inference on the same cores: the default is zero (only sleep). A
//!   pinned core on a real-time kernel may favour a margin.
//! - **A tick on each new estimate** ([`ControlOptions::tick_on_estimate`], on by default). The
//!   estimate callback wakes the control thread, which ticks at once and restarts its grid
//!   from that tick (`wake + k · period`). The 30 frames/s camera and the 125 Hz grid are not
//!   commensurate, so on the fixed grid an estimate waited up to a whole period (4 ms on
//!   average) for the tick that used it; now it waits for a thread wake-up. No deadline is more
//!   than a period after the previous tick (lateness aside, as before), so every timing bound of the core (the watchdogs, the
//!   stop times, the braking distances that assume at most two periods between ticks) holds as
//!   before; one interval per estimate gets shorter, and the core limits each tick's change
//!   by its measured interval. The cost: one tick per frame more than 125/s (about 150/s at
//!   30 frames/s), each a command to the bridge. A filter that assumes the fixed rate
//!   (`butterworth2`) is refused with it (`crate::config`).
//! - **Robot state.** A message whose `link` is not `connected` is never handed to the core
//!   (counted in `robot_states_link_down`), so the core's robot-state watchdog faults
//!   (`RobotStateTimeout`, code 105). `running` is UR robot mode 7; the follower program's status
//!   does not gate it (idle and "stopped by mode" are normal while disabled).
//! - **Command stamps** are the tick's monotonic instant plus a wall-clock offset measured at
//!   start and re-measured once per status period (adopted when it moved by more than 1 ms), so
//!   the spacing of stamps is exactly the `dt` the core used for its acceleration limit.
//! - **Stop.** The loop's last act is a zero twist in mode [`CommandMode::Stop`], published
//!   before [`ControlNode::stop`] returns.

mod control_loop;
mod inputs;
mod node;
mod ports;
mod timing;

use std::time::Duration as StdDuration;

use plyfollow_core::{Deformation, FaultCause, ParamError, TickOutput};
use thiserror::Error;

use crate::clock::Clock;
#[cfg(doc)]
use crate::msg::control::{CommandMode, TwistCommand};
use crate::msg::control::{ControlCounters, ControlStatus, LoopStats, SessionId};

pub use control_loop::ControlLoop;
pub use inputs::{estimate_input, robot_state_input};
pub use node::ControlNode;
pub use ports::{LoopPorts, Receipt};

/// Latenesses kept per status window for its p99 (the last ones, when a window holds more ticks).
pub const WINDOW_SAMPLES: usize = 1024;

/// Options of the control node.
#[derive(Debug, Clone, Copy)]
pub struct ControlOptions {
    /// How often `control/status` is published (and the loop's timing window closed).
    pub status_period: StdDuration,
    /// How long a command may be executed after its stamp (`valid_for_us`).
    pub command_valid_for: StdDuration,
    /// The node's monotonic clock (share one between the nodes of a process).
    pub clock: Clock,
    /// Capacity of each of the estimate and robot-state queues into the loop.
    pub input_capacity: usize,
    /// Capacity of the operator-command queue into the loop.
    pub operator_capacity: usize,
    /// Capacity of the command queue out of the loop.
    pub output_capacity: usize,
    /// Capacity of the core-event queue out of the loop.
    pub event_capacity: usize,
    /// The loop sleeps until this long before each deadline, then yields until it (default zero:
    /// only sleep; see the module docs for the measurement).
    pub spin: StdDuration,
    /// Ask for real-time scheduling (`SCHED_FIFO` at this priority, 1–99) for the control
    /// thread; refused without the privilege, which is logged (default `None`: normal
    /// scheduling).
    pub realtime_priority: Option<u8>,
    /// Run a tick as soon as a new estimate arrives and restart the tick grid from it, instead
    /// of leaving the estimate queued until the next deadline (see the module docs).
    pub tick_on_estimate: bool,
    /// The session stamped on every command ([`TwistCommand::session`]);
    /// [`ControlNode::start`] sets it to its Zenoh session's id.
    pub session: SessionId,
}

impl Default for ControlOptions {
    fn default() -> Self {
        ControlOptions {
            status_period: StdDuration::from_millis(100),
            command_valid_for: StdDuration::from_millis(50),
            clock: Clock::new(),
            input_capacity: 16,
            operator_capacity: 16,
            output_capacity: 64,
            event_capacity: 128,
            spin: StdDuration::ZERO,
            realtime_priority: None,
            tick_on_estimate: true,
            session: SessionId::default(),
        }
    }
}

/// Why the node could not start.
#[derive(Debug, Error)]
pub enum ControlError {
    /// The core refused its parameters.
    #[error("control parameters")]
    Params(#[from] ParamError),
    /// The options are unusable.
    #[error("control options: {0}")]
    Options(String),
    /// A Zenoh declaration failed.
    #[error("zenoh: declaring {what}")]
    Declare {
        /// What was declared.
        what: &'static str,
        /// Zenoh's error.
        source: zenoh::Error,
    },
    /// A thread could not be started.
    #[error("cannot start the control node's {what} thread")]
    Thread {
        /// Which thread.
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
}

/// What the node did, returned by [`ControlNode::stop`].
#[derive(Debug, Clone, PartialEq)]
pub struct ControlReport {
    /// Counters since start.
    pub counters: ControlCounters,
    /// Loop timing over the whole run (lateness p99 from a 1 µs histogram up to 20 ms).
    pub loop_stats: LoopStats,
    /// The last status published.
    pub last_status: Option<ControlStatus>,
    /// Sequence number of the final (zero, [`CommandMode::Stop`]) command.
    pub final_seq: u64,
}

/// The core's state after one tick, as the status reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// The command's sequence number.
    pub seq: u64,
    /// The core's output.
    pub output: TickOutput,
    /// The reference in force.
    pub reference: Deformation,
    /// The control law in force.
    pub law: plyfollow_core::Law,
    /// The latched fault.
    pub fault: Option<FaultCause>,
}

/// One status period of the loop, handed from the control thread to the publisher.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopWindow {
    /// Timing of the ticks in the window.
    pub stats: LoopStats,
    /// The last tick.
    pub last: TickRecord,
    /// Estimates handed to the core in the window.
    pub estimates: u64,
    /// Robot states handed to the core in the window.
    pub robot_states: u64,
    /// Length of the window, seconds.
    pub seconds: f64,
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use plyfollow_core::{Instant, Params};

    use super::timing::{Totals, Window};
    use super::*;
    use crate::msg::control::CommandMode;
    use crate::msg::robot::{LinkState, RobotState as RobotStateMsg};

    fn robot_msg(link: LinkState, robot_mode: u16) -> RobotStateMsg {
        RobotStateMsg {
            seq: 1,
            stamp_us: 9_000,
            link,
            tcp_pose: [0.1, 0.2, 0.3, 0.0, 0.0, 1.0],
            joints: [0.0; 6],
            robot_mode,
            safety_mode: 1,
            protective_stop: false,
            emergency_stop: true,
            follower_status: 0,
            heartbeat_echo: 0,
            follower_stalled: false,
            poll_us: 0,
            last_error: None,
            guard: Default::default(),
        }
    }

    #[test]
    fn robot_states_map_at_the_edge_and_a_down_link_is_not_handed_over() {
        let now = Instant::from_micros(5_000_000);
        let s = robot_state_input(&robot_msg(LinkState::Connected, 7), 10_000, now).unwrap();
        assert_eq!(s.measured, Instant::from_micros(4_999_000));
        assert_eq!(s.flange.translation, [0.1, 0.2, 0.3]);
        assert_eq!(s.flange.rotation_vector, [0.0, 0.0, 1.0]);
        assert!(s.running && s.emergency_stop && !s.protective_stop);
        assert!(!robot_state_input(&robot_msg(LinkState::Connected, 5), 10_000, now).unwrap().running);
        assert_eq!(robot_state_input(&robot_msg(LinkState::Reconnecting, 7), 10_000, now), None);
    }

    #[test]
    fn estimate_waits_and_capture_times_are_medians_and_maxima() {
        let mut w = Window::new(Instant::ZERO);
        let mut t = Totals::new();
        for i in 1..=5u64 {
            w.record_estimate(100 * i, 40_000 + 1_000 * i);
            t.record_estimate(100 * i, 40_000 + 1_000 * i);
        }
        let (ws, ts) = (w.stats(0), t.stats(0));
        assert_eq!(ws, ts);
        assert_eq!(ws.estimate_ticks, 5);
        assert_eq!((ws.estimate_wait_median_us, ws.estimate_wait_max_us), (300.0, 500.0));
        assert_eq!(ws.capture_to_command_median_us, 43_000.0);
        // Past the capture histogram (200 ms), the median reads as the largest value.
        let mut t = Totals::new();
        t.record_estimate(0, 300_000);
        assert_eq!(t.stats(0).capture_to_command_median_us, 300_000.0);
    }

    #[test]
    fn window_and_total_statistics_use_nearest_rank() {
        let mut w = Window::new(Instant::ZERO);
        let mut t = Totals::new();
        for late in 1..=100u64 {
            let period = (late > 1).then_some(8_000 + late);
            w.record(period, late);
            t.record(period, late);
        }
        let (ws, ts) = (w.stats(3), t.stats(3));
        assert_eq!(ws, ts);
        assert_eq!(
            (ws.ticks, ws.lateness_p99_us, ws.lateness_max_us, ws.overruns),
            (100, 99.0, 100.0, 3)
        );
        assert_eq!((ws.period_min_us, ws.period_max_us), (8_002.0, 8_100.0));
        assert_eq!(ws.lateness_mean_us, 50.5);
        let mut empty = Window::new(Instant::ZERO);
        assert_eq!(empty.stats(0), LoopStats::default());
        // Beyond the histogram, the p99 is the largest lateness.
        let mut t = Totals::new();
        t.record(None, 50_000);
        assert_eq!(t.stats(0).lateness_p99_us, 50_000.0);
    }

    #[test]
    fn a_queued_estimate_asks_for_one_tick_and_a_tick_clears_the_request() {
        let est = plyfollow_core::Estimate {
            captured: Instant::from_secs(1),
            value: Deformation::default(),
            spread: Default::default(),
        };
        let (mut lp, ports) = ControlLoop::new(Params::default(), &ControlOptions::default()).unwrap();
        assert!(!lp.take_estimate_wake());
        assert!(ports.push_estimate(Instant::from_secs(2), est));
        assert!(lp.take_estimate_wake());
        assert!(!lp.take_estimate_wake(), "one request per estimate");
        // A tick that drains the estimate answers its request too.
        assert!(ports.push_estimate(Instant::from_secs(2), est));
        lp.run_once(Instant::from_secs(2));
        assert!(!lp.take_estimate_wake());
        let stats = lp.controller().stats();
        assert_eq!(stats.ticks, 1);
        let off = ControlOptions {
            tick_on_estimate: false,
            ..ControlOptions::default()
        };
        let (lp, ports) = ControlLoop::new(Params::default(), &off).unwrap();
        assert!(ports.push_estimate(Instant::from_secs(2), est));
        assert!(!lp.take_estimate_wake(), "off: estimates wait for the grid");
    }

    #[test]
    fn an_unpaced_loop_commands_stop_until_enabled() {
        let (mut lp, ports) = ControlLoop::new(Params::default(), &ControlOptions::default()).unwrap();
        let c = lp.run_once(Instant::from_secs(2));
        assert_eq!((c.seq, c.mode, c.twist), (1, CommandMode::Stop, [0.0; 6]));
        assert_eq!(ports.pop_command(), Some(c));
        let f = lp.finish(Instant::from_secs(3));
        assert_eq!((f.seq, f.mode), (2, CommandMode::Stop));
        assert_eq!(f.stamp_us - c.stamp_us, 1_000_000, "stamps are spaced as the ticks");
        assert!(ports.is_done());
        let bad = ControlOptions {
            input_capacity: 0,
            ..ControlOptions::default()
        };
        assert!(matches!(ControlLoop::new(Params::default(), &bad), Err(ControlError::Options(_))));
        let mut p = Params::default();
        p.limits.linear_speed = -1.0;
        assert!(matches!(
            ControlLoop::new(p, &ControlOptions::default()),
            Err(ControlError::Params(_))
        ));
    }
}
