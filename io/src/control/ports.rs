//! The queues between the edge (Zenoh callbacks, the publisher thread) and the control thread,
//! and the counters both sides bump.

use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::Thread;

use crossbeam_queue::ArrayQueue;
use plyfollow_core::{Event, Instant, Operator};

use super::{LoopWindow, estimate_input, robot_state_input};
use crate::msg::control::{ControlCounters, ControlStatus, TwistCommand};
use crate::msg::estimate::Estimate as EstimateMsg;
use crate::msg::robot::RobotState as RobotStateMsg;

/// What became of a received input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Receipt {
    /// Queued for the next tick.
    Queued,
    /// Queued; the queue was full and its oldest input was dropped (counted in
    /// `input_overflow`).
    Overflowed,
    /// A robot state whose link is down: counted (`robot_states_link_down`), not handed over.
    LinkDown,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Arrived<T> {
    pub(super) at: Instant,
    pub(super) input: T,
}

#[derive(Default)]
pub(super) struct Counters {
    pub(super) ticks: AtomicU64,
    pub(super) estimates: AtomicU64,
    pub(super) robot_states: AtomicU64,
    pub(super) robot_states_link_down: AtomicU64,
    pub(super) operator_commands: AtomicU64,
    pub(super) malformed: AtomicU64,
    pub(super) input_overflow: AtomicU64,
    pub(super) output_overflow: AtomicU64,
    pub(super) estimates_rejected: AtomicU64,
    pub(super) robot_states_rejected: AtomicU64,
    pub(super) core_events_dropped: AtomicU64,
    pub(super) edge_events_dropped: AtomicU64,
}

pub(super) fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

impl Counters {
    pub(super) fn snapshot(&self) -> ControlCounters {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        ControlCounters {
            ticks: g(&self.ticks),
            estimates: g(&self.estimates),
            robot_states: g(&self.robot_states),
            robot_states_link_down: g(&self.robot_states_link_down),
            operator_commands: g(&self.operator_commands),
            malformed: g(&self.malformed),
            input_overflow: g(&self.input_overflow),
            output_overflow: g(&self.output_overflow),
            estimates_rejected: g(&self.estimates_rejected),
            robot_states_rejected: g(&self.robot_states_rejected),
            events_dropped: g(&self.core_events_dropped) + g(&self.edge_events_dropped),
        }
    }
}

/// No estimate transit measured yet.
pub(super) const NO_TRANSIT: i64 = i64::MIN;

pub(super) struct Shared {
    pub(super) estimates: ArrayQueue<Arrived<plyfollow_core::Estimate>>,
    pub(super) robot_states: ArrayQueue<Arrived<plyfollow_core::RobotState>>,
    pub(super) operator: ArrayQueue<Arrived<Operator>>,
    pub(super) commands: ArrayQueue<TwistCommand>,
    pub(super) events: ArrayQueue<Event>,
    pub(super) windows: ArrayQueue<LoopWindow>,
    pub(super) counters: Counters,
    /// Receipt wall time minus capture stamp of the last estimate, µs.
    pub(super) transit_us: AtomicI64,
    pub(super) stop: AtomicBool,
    /// Set by the control thread after its final command.
    pub(super) done: AtomicBool,
    /// Fault injection: commands are dropped instead of published (see
    /// [`ControlNode::mute_commands`]).
    pub(super) muted: AtomicBool,
    pub(super) final_seq: AtomicU64,
    pub(super) last_status: Mutex<Option<ControlStatus>>,
    /// [`super::ControlOptions::tick_on_estimate`].
    pub(super) tick_on_estimate: bool,
    /// A new estimate was queued since the last tick began draining.
    pub(super) estimate_pending: AtomicBool,
    /// The thread running the loop at its own pace, woken for a new estimate.
    pub(super) control_thread: OnceLock<Thread>,
}

/// The edge's side of the loop's queues: push inputs in, pop outputs (what the Zenoh callbacks
/// and the publisher thread use; tests drive a [`ControlLoop`](super::ControlLoop) through it).
#[derive(Clone)]
pub struct LoopPorts {
    pub(super) shared: Arc<Shared>,
}

impl LoopPorts {
    /// Queues an estimate that arrived at `at`. Returns `false` when the queue was full and its
    /// oldest estimate was dropped (counted in `input_overflow`). With
    /// [`super::ControlOptions::tick_on_estimate`] it also wakes the loop for a tick.
    pub fn push_estimate(&self, at: Instant, estimate: plyfollow_core::Estimate) -> bool {
        let queued = self.forced(self.shared.estimates.force_push(Arrived { at, input: estimate }).is_none());
        if self.shared.tick_on_estimate {
            // After the push: a tick that sees the flag finds the estimate queued.
            self.shared.estimate_pending.store(true, Ordering::Release);
            if let Some(t) = self.shared.control_thread.get() {
                t.unpark();
            }
        }
        queued
    }

    /// Queues a robot state that arrived at `at`; as [`LoopPorts::push_estimate`].
    pub fn push_robot_state(&self, at: Instant, state: plyfollow_core::RobotState) -> bool {
        self.forced(self.shared.robot_states.force_push(Arrived { at, input: state }).is_none())
    }

    /// Queues an operator command that arrived at `at`. Returns `false` when the queue was full
    /// and the command was refused (counted in `input_overflow`).
    pub fn push_operator(&self, at: Instant, op: Operator) -> bool {
        self.forced(self.shared.operator.push(Arrived { at, input: op }).is_ok())
    }

    pub(super) fn forced(&self, ok: bool) -> bool {
        if !ok {
            bump(&self.shared.counters.input_overflow);
        }
        ok
    }

    /// The oldest command not yet taken.
    pub fn pop_command(&self) -> Option<TwistCommand> {
        self.shared.commands.pop()
    }

    /// The oldest core event not yet taken.
    pub fn pop_event(&self) -> Option<Event> {
        self.shared.events.pop()
    }

    /// The oldest closed timing window not yet taken.
    pub fn pop_window(&self) -> Option<LoopWindow> {
        self.shared.windows.pop()
    }

    /// Asks [`ControlLoop::run`](super::ControlLoop::run) to emit its final command and return.
    pub fn request_stop(&self) {
        self.shared.stop.store(true, Ordering::Release);
    }

    /// Whether [`ControlLoop::run`](super::ControlLoop::run) has emitted its final command.
    pub fn is_done(&self) -> bool {
        self.shared.done.load(Ordering::Acquire)
    }

    /// The counters so far.
    pub fn counters(&self) -> ControlCounters {
        self.shared.counters.snapshot()
    }

    /// A `perception/estimate` received at `now` (`now_wall_us` on the wall clock): its transit
    /// from capture is noted for the status, and it is queued.
    pub fn receive_estimate(&self, m: &EstimateMsg, now_wall_us: u64, now: Instant) -> Receipt {
        self.shared
            .transit_us
            .store(now_wall_us as i64 - m.captured_stamp_us as i64, Ordering::Relaxed);
        if self.push_estimate(now, estimate_input(m, now_wall_us, now)) {
            Receipt::Queued
        } else {
            Receipt::Overflowed
        }
    }

    /// A `robot/state` received at `now`: queued, or counted when its link is down.
    pub fn receive_robot_state(&self, m: &RobotStateMsg, now_wall_us: u64, now: Instant) -> Receipt {
        match robot_state_input(m, now_wall_us, now) {
            Some(s) if self.push_robot_state(now, s) => Receipt::Queued,
            Some(_) => Receipt::Overflowed,
            None => {
                bump(&self.shared.counters.robot_states_link_down);
                Receipt::LinkDown
            }
        }
    }

    /// A sample on an input key that did not decode (counted in `malformed`).
    pub fn receive_malformed(&self) {
        bump(&self.shared.counters.malformed);
    }

    /// The `control/status` of a closed window, stamped `stamp_us` (wall clock).
    pub fn status(&self, w: &LoopWindow, stamp_us: u64) -> ControlStatus {
        let out = &w.last.output;
        let rate = |n: u64| if w.seconds > 0.0 { n as f64 / w.seconds } else { 0.0 };
        let transit = self.shared.transit_us.load(Ordering::Relaxed);
        ControlStatus {
            stamp_us,
            mode: out.mode,
            status_code: out.status.code(),
            status: out.status.to_string(),
            limits: out.limits,
            fault: w.last.fault.map(|f| f.to_string()),
            reference: w.last.reference,
            deformation: out.deformation,
            law: w.last.law,
            feedforward: out.feedforward,
            estimate_age_ms: out
                .estimate_age
                .filter(|a| *a != plyfollow_core::Duration::MAX)
                .map(|a| a.micros as f64 / 1e3),
            condition_number: out.condition.filter(|c| c.is_finite()),
            command: out.command.to_array(),
            period: w.stats,
            estimate_rate_hz: rate(w.estimates),
            robot_state_rate_hz: rate(w.robot_states),
            estimate_transit_ms: (transit != NO_TRANSIT).then(|| transit as f64 / 1e3),
            counters: self.counters(),
        }
    }

    /// Drops commands instead of publishing them (fault injection), or stops dropping them.
    pub fn set_muted(&self, muted: bool) {
        self.shared.muted.store(muted, Ordering::Relaxed);
    }

    /// Whether commands are muted (dropped instead of published: fault injection).
    pub fn is_muted(&self) -> bool {
        self.shared.muted.load(Ordering::Relaxed)
    }
}
