//! The node's I/O shell: the Zenoh subscribers that feed the loop's queues, the control and
//! publisher threads, and the liveliness claim.

use std::sync::Mutex;
use std::sync::atomic::Ordering;
use std::thread::JoinHandle;
use std::time::Duration as StdDuration;

use plyfollow_core::{Event, Params, Rejection};
use tracing::{debug, info, warn};
use zenoh::Wait;
use zenoh::bytes::Encoding;

use super::{ControlError, ControlLoop, ControlOptions, ControlReport, LoopPorts, Receipt};
use crate::clock::wall_us;
use crate::keys::Keys;
use crate::msg::control::{ControlCounters, ControlStatus, LoopStats, OperatorCommand, SessionId};
use crate::msg::estimate::Estimate as EstimateMsg;
use crate::msg::robot::RobotState as RobotStateMsg;
use crate::util::{RateLimit, lock};

/// One kind of problem, logged at most once a second.
struct Limited {
    what: &'static str,
    rate: RateLimit,
}

impl Limited {
    fn new(what: &'static str) -> Limited {
        Limited {
            what,
            rate: RateLimit::new(),
        }
    }

    fn warn(&mut self, message: &dyn std::fmt::Display) {
        if let Some(suppressed) = self.rate.due() {
            warn!(suppressed, "control: {}: {message}", self.what);
        }
    }
}

/// A running control node. Dropping it stops it (without the report).
pub struct ControlNode {
    ports: LoopPorts,
    control: Option<JoinHandle<LoopStats>>,
    publisher: Option<JoinHandle<()>>,
    loop_stats: LoopStats,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _token: crate::ur::ControlClaim,
}

impl ControlNode {
    /// Starts the node on `session` for the cell `keys`. Call within a tokio runtime.
    pub async fn start(
        session: &zenoh::Session,
        keys: &Keys,
        params: Params,
        mut options: ControlOptions,
    ) -> Result<ControlNode, ControlError> {
        options.session = SessionId::of(session);
        let (lp, ports) = ControlLoop::new(params, &options)?;
        let commands = session
            .declare_publisher(keys.control_command())
            .encoding(Encoding::APPLICATION_JSON)
            .express(true)
            .await
            .map_err(declare_err("the command publisher"))?;
        let status = session
            .declare_publisher(keys.control_status())
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(declare_err("the status publisher"))?;
        let subscribers = vec![
            subscribe_estimates(session, keys, &ports, options).await?,
            subscribe_robot_states(session, keys, &ports, options).await?,
            subscribe_operator(session, keys, &ports, options).await?,
        ];
        let token = crate::ur::ControlClaim::declare(session, keys)
            .await
            .map_err(declare_err("the liveliness tokens"))?;
        let publisher = Publisher {
            ports: ports.clone(),
            commands,
            status,
            status_period: options.status_period,
            last_window: std::time::Instant::now(),
            put_failed: Limited::new("publishing"),
            estimate_rejected: Limited::new("estimate rejected by the core"),
            robot_state_rejected: Limited::new("robot state rejected by the core"),
            stalled: Limited::new("no loop window for three status periods"),
        };
        let (control, publisher) = spawn_threads(lp, publisher, &ports, options.realtime_priority)?;
        info!(
            period_us = params.control_period_us.micros,
            "control: running; commands on {}",
            keys.control_command()
        );
        Ok(ControlNode {
            ports,
            control: Some(control),
            publisher: Some(publisher),
            loop_stats: LoopStats::default(),
            _subscribers: subscribers,
            _token: token,
        })
    }

    /// The counters so far.
    pub fn counters(&self) -> ControlCounters {
        self.ports.counters()
    }

    /// The most recent status published.
    pub fn last_status(&self) -> Option<ControlStatus> {
        lock(&self.ports.shared.last_status).clone()
    }

    /// Stops the loop (its last command, a zero twist in mode Stop, is published before this
    /// returns) and reports.
    pub fn stop(mut self) -> ControlReport {
        self.halt();
        ControlReport {
            counters: self.counters(),
            loop_stats: self.loop_stats,
            last_status: self.last_status(),
            final_seq: self.ports.shared.final_seq.load(Ordering::Relaxed),
        }
    }

    /// Fault injection for tests and drills: while muted the node keeps running (loop, status,
    /// liveliness token) but publishes no commands, as if its publisher had hung. The bridge
    /// must then stop the robot when the last command's validity runs out.
    pub fn mute_commands(&self, muted: bool) {
        self.ports.set_muted(muted);
    }

    fn halt(&mut self) {
        self.ports.request_stop();
        if let Some(h) = self.control.take() {
            match h.join() {
                Ok(stats) => self.loop_stats = stats,
                Err(_) => {
                    warn!("control: the control thread panicked");
                    self.ports.shared.done.store(true, Ordering::Release);
                }
            }
        }
        if let Some(h) = self.publisher.take() {
            h.thread().unpark();
            if h.join().is_err() {
                warn!("control: the publisher thread panicked");
            }
        }
    }
}

impl Drop for ControlNode {
    fn drop(&mut self) {
        self.halt();
    }
}

/// The error for a failed Zenoh declaration of `what`.
fn declare_err(what: &'static str) -> impl Fn(zenoh::Error) -> ControlError {
    move |source| ControlError::Declare { what, source }
}

type Subscriber = zenoh::pubsub::Subscriber<()>;

/// A subscriber (`what`, for its error) on `key` that decodes each sample as JSON `T` and hands
/// it to `on_message`; a sample that does not decode is counted as malformed and logged as
/// `malformed` at most once a second.
async fn subscribe_json<T: serde::de::DeserializeOwned>(
    session: &zenoh::Session,
    (key, what, malformed): (String, &'static str, &'static str),
    ports: &LoopPorts,
    on_message: impl Fn(&LoopPorts, T) + Send + Sync + 'static,
) -> Result<Subscriber, ControlError> {
    let p = ports.clone();
    let bad = Mutex::new(Limited::new(malformed));
    session
        .declare_subscriber(key)
        .callback(move |sample| match serde_json::from_slice::<T>(&sample.payload().to_bytes()) {
            Ok(m) => on_message(&p, m),
            Err(e) => {
                p.receive_malformed();
                lock(&bad).warn(&e);
            }
        })
        .await
        .map_err(declare_err(what))
}

/// `perception/estimate` into the loop's estimate queue, with its transit time.
async fn subscribe_estimates(
    session: &zenoh::Session,
    keys: &Keys,
    ports: &LoopPorts,
    options: ControlOptions,
) -> Result<Subscriber, ControlError> {
    let clock = options.clock;
    let full = Mutex::new(Limited::new("estimate queue full, oldest dropped"));
    let on_estimate = move |p: &LoopPorts, m: EstimateMsg| {
        if p.receive_estimate(&m, wall_us(), clock.now()) == Receipt::Overflowed {
            let lost = p.counters().input_overflow;
            lock(&full).warn(&format_args!("{lost} inputs lost so far"));
        }
    };
    let what = "the perception/estimate subscriber";
    subscribe_json(
        session,
        (keys.perception_estimate(), what, "malformed estimate"),
        ports,
        on_estimate,
    )
    .await
}

/// `robot/state` into the loop's robot-state queue; a state whose link is down is counted and
/// not handed over.
async fn subscribe_robot_states(
    session: &zenoh::Session,
    keys: &Keys,
    ports: &LoopPorts,
    options: ControlOptions,
) -> Result<Subscriber, ControlError> {
    let clock = options.clock;
    let full = Mutex::new(Limited::new("robot state queue full, oldest dropped"));
    let down = Mutex::new(Limited::new("robot link down, state not used"));
    let on_state = move |p: &LoopPorts, m: RobotStateMsg| match p.receive_robot_state(&m, wall_us(), clock.now()) {
        Receipt::Queued => {}
        Receipt::Overflowed => {
            let lost = p.counters().input_overflow;
            lock(&full).warn(&format_args!("{lost} inputs lost so far"));
        }
        Receipt::LinkDown => lock(&down).warn(&m.last_error.as_deref().unwrap_or("no reason given")),
    };
    let what = "the robot/state subscriber";
    subscribe_json(session, (keys.robot_state(), what, "malformed robot state"), ports, on_state).await
}

/// `control/operator` into the loop's operator queue (a full queue refuses the new command).
async fn subscribe_operator(
    session: &zenoh::Session,
    keys: &Keys,
    ports: &LoopPorts,
    options: ControlOptions,
) -> Result<Subscriber, ControlError> {
    let clock = options.clock;
    let on_command = move |p: &LoopPorts, cmd: OperatorCommand| {
        info!("control: operator command {cmd:?}");
        if !p.push_operator(clock.now(), cmd.into()) {
            warn!("control: operator queue full, {cmd:?} refused");
        }
    };
    let what = "the control/operator subscriber";
    subscribe_json(
        session,
        (keys.control_operator(), what, "malformed operator command"),
        ports,
        on_command,
    )
    .await
}

/// Starts the publisher thread, then the control thread (woken publisher on every command);
/// when the control thread cannot start, the publisher is stopped again.
fn spawn_threads(
    mut lp: ControlLoop,
    mut publisher: Publisher,
    ports: &LoopPorts,
    realtime: Option<u8>,
) -> Result<(JoinHandle<LoopStats>, JoinHandle<()>), ControlError> {
    let pub_handle = std::thread::Builder::new()
        .name("plyfollow-control-pub".into())
        .spawn(move || publisher.run())
        .map_err(|source| ControlError::Thread { what: "publisher", source })?;
    lp.set_notify(pub_handle.thread().clone());
    let control = std::thread::Builder::new().name("plyfollow-control".into()).spawn(move || {
        // Before the loop: the log line may allocate, the loop may not.
        if let Some(p) = realtime {
            match crate::sched::realtime_current_thread(p) {
                Ok(()) => info!(priority = p, "control: real-time scheduling (SCHED_FIFO)"),
                Err(e) => warn!("control: {e}: the loop runs at normal priority and may be late when the CPUs are busy"),
            }
        }
        let stats = lp.run();
        drop(lp);
        stats
    });
    match control {
        Ok(h) => Ok((h, pub_handle)),
        Err(source) => {
            ports.shared.done.store(true, Ordering::Release);
            pub_handle.thread().unpark();
            let _ = pub_handle.join();
            Err(ControlError::Thread { what: "control", source })
        }
    }
}

/// The publisher thread: commands, events, status.
struct Publisher {
    ports: LoopPorts,
    commands: zenoh::pubsub::Publisher<'static>,
    status: zenoh::pubsub::Publisher<'static>,
    status_period: StdDuration,
    last_window: std::time::Instant,
    put_failed: Limited,
    estimate_rejected: Limited,
    robot_state_rejected: Limited,
    stalled: Limited,
}

impl Publisher {
    fn run(&mut self) {
        loop {
            // Read before flushing: everything pushed before `done` was set gets published.
            let done = self.ports.is_done();
            self.flush();
            if done {
                return;
            }
            if self.last_window.elapsed() > 3 * self.status_period {
                self.stalled.warn(&"is the control thread starved?");
                self.last_window = std::time::Instant::now();
            }
            std::thread::park_timeout(self.status_period);
        }
    }

    fn flush(&mut self) {
        while let Some(cmd) = self.ports.pop_command() {
            if self.ports.is_muted() {
                continue;
            }
            match serde_json::to_vec(&cmd) {
                Ok(json) => {
                    if let Err(e) = self.commands.put(json).wait() {
                        self.put_failed.warn(&e);
                    }
                }
                Err(e) => self.put_failed.warn(&e),
            }
        }
        while let Some(e) = self.ports.pop_event() {
            self.log(e);
        }
        while let Some(w) = self.ports.pop_window() {
            self.last_window = std::time::Instant::now();
            let status = self.ports.status(&w, wall_us());
            match serde_json::to_vec(&status) {
                Ok(json) => {
                    if let Err(e) = self.status.put(json).wait() {
                        self.put_failed.warn(&e);
                    }
                }
                Err(e) => self.put_failed.warn(&e),
            }
            *lock(&self.ports.shared.last_status) = Some(status);
        }
    }

    fn no_estimate_used_yet(&self) -> bool {
        let c = self.ports.counters();
        c.estimates == c.estimates_rejected
    }

    fn log(&mut self, e: Event) {
        match e {
            Event::ModeChanged { from, to, .. } => info!("control: mode {from} -> {to}"),
            Event::FaultLatched { cause, .. } => warn!(code = 100 + cause.code(), "control: fault: {cause}"),
            Event::FaultCleared { cause, .. } => info!("control: fault cleared by reset ({cause})"),
            Event::ResetRefused { cause, .. } => warn!("control: reset refused, the cause persists: {cause}"),
            Event::EnableRefused { cause, .. } => warn!("control: enable refused: {cause}"),
            // At start the first frames are often captured before the first robot state: the core
            // has no pose to pair them with. Normal until an estimate has been used; a warning
            // after that.
            Event::EstimateRejected {
                reason: Rejection::NoRobotPose,
                ..
            } if self.no_estimate_used_yet() => debug!("control: estimate captured before the first robot state, not used"),
            Event::EstimateRejected { reason, .. } => self.estimate_rejected.warn(&format_args!("{reason:?}")),
            Event::RobotStateRejected { reason, .. } => self.robot_state_rejected.warn(&format_args!("{reason:?}")),
            Event::ReferenceChanged { reference, .. } => info!("control: reference changed to {reference:?}"),
            Event::ReferenceRefused { axis, .. } => warn!("control: reference refused: outside the envelope on {axis}"),
        }
        debug!("control: event {e:?}");
    }
}
