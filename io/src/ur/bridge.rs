//! The UR bridge node: `control/command` in, Modbus TCP to the controller, `robot/state` out.
//!
//! One tokio task owns the single Modbus TCP connection, so polls and command writes never
//! interleave on the wire. It waits (biased, in this order) for: the stop request, an event from
//! Zenoh (a command, the control node's liveliness), the active command's expiry deadline, and the
//! poll tick. Zenoh callbacks only parse and forward; a burst of commands that queued while a
//! request was in flight is coalesced to the newest one.
//!
//! Every path that must halt the robot writes a **mode-0 block** (mode 0, zero velocities): a
//! command that expired without a newer one, a refused command (malformed, non-finite or out of
//! register range), the control node's liveliness token going away, every (re)connection (before
//! anything else), and [`UrBridge::stop`]. A block is written once per such event; when the write
//! fails the link is dropped and the next connection writes it again first. While the robot is
//! already stopped, refused and expired-on-arrival commands do not write again.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use thiserror::Error;
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;
use tokio::time::MissedTickBehavior;
use tokio_modbus::client::{Client, Context, Reader, Writer};
use tracing::{debug, info, warn};
use zenoh::bytes::Encoding;
use zenoh::sample::SampleKind;

use super::codec::{self, RangeError};
use super::regs;
use crate::clock::wall_us;
use crate::keys::Keys;
use crate::msg::control::{CommandMode, TwistCommand};
use crate::msg::robot::{LinkState, RobotState};

/// The slowest poll rate accepted, Hz.
pub const MIN_POLL_RATE_HZ: f64 = 50.0;

/// Options of the UR bridge.
#[derive(Debug, Clone, PartialEq)]
pub struct UrBridgeOptions {
    /// The controller's Modbus TCP server, `host:port` (a real UR listens on port 502).
    pub address: String,
    /// How often the controller is polled (default 8 ms = 125 Hz; at most 20 ms = 50 Hz).
    pub poll_period: Duration,
    /// The follower's watchdog, written to register 138 with every block, ms (default 100; > 0).
    pub command_timeout_ms: u16,
    /// The longest one Modbus request (or a connection attempt) may take (default 100 ms).
    pub request_timeout: Duration,
    /// The first reconnection delay; it doubles after each failed attempt (default 100 ms).
    pub reconnect_min: Duration,
    /// The largest reconnection delay (default 2 s).
    pub reconnect_max: Duration,
    /// The slowest deceleration of the bridge's own mode-0 blocks, m/s²; a block written after a
    /// command uses that command's acceleration when it is larger (default 1.0).
    pub stop_deceleration: f64,
    /// This node's liveliness token is `alive/<node_name>` (default `ur`).
    pub node_name: String,
    /// The control node's liveliness token watched: `alive/<control_node>` (default `control`).
    pub control_node: String,
}

impl Default for UrBridgeOptions {
    fn default() -> Self {
        UrBridgeOptions {
            address: "127.0.0.1:502".to_owned(),
            poll_period: Duration::from_millis(8),
            command_timeout_ms: 100,
            request_timeout: Duration::from_millis(100),
            reconnect_min: Duration::from_millis(100),
            reconnect_max: Duration::from_secs(2),
            stop_deceleration: 1.0,
            node_name: "ur".to_owned(),
            control_node: "control".to_owned(),
        }
    }
}

/// Why the bridge could not start.
#[derive(Debug, Error)]
pub enum BridgeError {
    /// An option has a bad value.
    #[error("ur bridge option `{field}` = {value}: {reason}")]
    Options {
        /// The option's name.
        field: &'static str,
        /// The offending value, formatted.
        value: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A Zenoh declaration failed.
    #[error("zenoh: declaring {what}: {reason}")]
    Declare {
        /// What was declared.
        what: String,
        /// Zenoh's message.
        reason: String,
    },
}

/// The bridge's counters since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BridgeCounters {
    /// Polls completed (all three reads answered).
    pub polls: u64,
    /// Polls that failed (I/O error, timeout or exception); each drops the link.
    pub poll_errors: u64,
    /// `robot/state` messages published.
    pub states_published: u64,
    /// Commands received on `control/command` (including malformed ones).
    pub commands_received: u64,
    /// Command blocks written (follow or stop, as commanded).
    pub commands_written: u64,
    /// Commands not written: malformed JSON, non-finite values or values outside the registers.
    pub commands_refused: u64,
    /// Commands that expired: on arrival, or by their deadline without a newer one.
    pub commands_expired: u64,
    /// Commands replaced by a newer one before they could be written.
    pub commands_coalesced: u64,
    /// Commands not written because the link was down.
    pub commands_link_down: u64,
    /// Mode-0 blocks the bridge wrote on its own (expiry, refusal, control lost, connect, stop).
    pub stop_blocks_written: u64,
    /// Times the control node's liveliness token went away.
    pub control_lost: u64,
    /// Block writes that failed (each drops the link).
    pub write_errors: u64,
    /// Successful connections after a lost one.
    pub reconnects: u64,
    /// Connection attempts that failed.
    pub connect_failures: u64,
    /// Events lost because the queue to the link task was full.
    pub events_dropped: u64,
}

/// What [`UrBridge::stop`] returns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BridgeReport {
    /// The counters at the end.
    pub counters: BridgeCounters,
    /// Whether the final mode-0 block was written and acknowledged.
    pub stop_written: bool,
    /// Why it was not, if it was not.
    pub stop_error: Option<String>,
}

/// What the Zenoh callbacks hand to the link task.
#[derive(Debug)]
enum Event {
    /// A parsed command.
    Command(TwistCommand),
    /// A payload that was not a `TwistCommand`.
    Malformed(String),
    /// The control node's liveliness token appeared (`true`) or went away (`false`).
    ControlAlive(bool),
}

/// Why the bridge writes a mode-0 block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StopReason {
    Expired,
    Refused,
    ControlLost,
    Shutdown,
}

impl StopReason {
    /// Whether the block is written even when the last block was already mode 0.
    fn forced(self) -> bool {
        matches!(self, StopReason::ControlLost | StopReason::Shutdown)
    }
}

struct Shared {
    counters: Mutex<BridgeCounters>,
    last_state: Mutex<Option<RobotState>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    fn count(&self, f: impl FnOnce(&mut BridgeCounters)) {
        f(&mut lock(&self.counters));
    }
}

/// Logs at most one line per second for one kind of problem, saying how many were suppressed.
struct Limited {
    what: &'static str,
    last: Option<Instant>,
    suppressed: u64,
}

impl Limited {
    fn new(what: &'static str) -> Limited {
        Limited {
            what,
            last: None,
            suppressed: 0,
        }
    }

    fn warn(&mut self, message: &str) {
        let now = Instant::now();
        if self.last.is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1)) {
            warn!(suppressed = self.suppressed, "ur bridge: {}: {message}", self.what);
            self.last = Some(now);
            self.suppressed = 0;
        } else {
            self.suppressed += 1;
        }
    }
}

/// A running UR bridge. Dropping it without [`UrBridge::stop`] asks the task to write mode 0 and
/// end, without waiting for it.
pub struct UrBridge {
    shared: Arc<Shared>,
    stop_tx: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<(bool, Option<String>)>>,
    _command_sub: zenoh::pubsub::Subscriber<()>,
    _control_alive_sub: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
}

fn bad(field: &'static str, value: impl std::fmt::Debug, reason: &'static str) -> BridgeError {
    BridgeError::Options {
        field,
        value: format!("{value:?}"),
        reason,
    }
}

fn check(options: &UrBridgeOptions) -> Result<(), BridgeError> {
    let port_ok = options
        .address
        .rsplit_once(':')
        .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok());
    if !port_ok {
        return Err(bad("address", &options.address, "must be host:port"));
    }
    let slowest = Duration::from_secs_f64(1.0 / MIN_POLL_RATE_HZ);
    if options.poll_period.is_zero() || options.poll_period > slowest {
        return Err(bad("poll_period", options.poll_period, "must be > 0 and at most 20 ms (50 Hz)"));
    }
    if options.command_timeout_ms == 0 {
        return Err(bad(
            "command_timeout_ms",
            options.command_timeout_ms,
            "must be > 0 (0 is the follower's default)",
        ));
    }
    if options.request_timeout.is_zero() {
        return Err(bad("request_timeout", options.request_timeout, "must be > 0"));
    }
    if options.reconnect_min.is_zero() || options.reconnect_max < options.reconnect_min {
        return Err(bad(
            "reconnect_min",
            (options.reconnect_min, options.reconnect_max),
            "must be > 0 and at most reconnect_max",
        ));
    }
    if codec::encode_acceleration(options.stop_deceleration).is_err() || options.stop_deceleration <= 0.0 {
        return Err(bad("stop_deceleration", options.stop_deceleration, "must be in (0, 65.535] m/s²"));
    }
    for (field, name) in [("node_name", &options.node_name), ("control_node", &options.control_node)] {
        if name.is_empty() || name.contains(['/', '*', '$', '?', '#', ' ']) {
            return Err(bad(field, name, "must be a plain key chunk"));
        }
    }
    Ok(())
}

impl UrBridge {
    /// Starts the bridge on `session` for the cell `keys`. Connecting to the controller happens
    /// in the background (with backoff), so the bridge starts even when the controller is not up
    /// yet; `robot/state` says `reconnecting` until it is.
    pub async fn start(session: &zenoh::Session, keys: &Keys, options: UrBridgeOptions) -> Result<UrBridge, BridgeError> {
        check(&options)?;
        let declare_err = |what: &str| {
            let what = what.to_owned();
            move |e: zenoh::Error| BridgeError::Declare {
                what: what.clone(),
                reason: e.to_string(),
            }
        };
        let shared = Arc::new(Shared {
            counters: Mutex::new(BridgeCounters::default()),
            last_state: Mutex::new(None),
        });
        let publisher = session
            .declare_publisher(keys.robot_state())
            .encoding(Encoding::APPLICATION_JSON)
            .express(true)
            .await
            .map_err(declare_err("the robot/state publisher"))?;
        let (events_tx, events_rx) = mpsc::channel::<Event>(1024);
        let tx = events_tx.clone();
        let cb = shared.clone();
        let command_sub = session
            .declare_subscriber(keys.control_command())
            .callback(move |sample| {
                let ev = match serde_json::from_slice::<TwistCommand>(&sample.payload().to_bytes()) {
                    Ok(c) => Event::Command(c),
                    Err(e) => Event::Malformed(e.to_string()),
                };
                if tx.try_send(ev).is_err() {
                    cb.count(|c| c.events_dropped += 1);
                }
            })
            .await
            .map_err(declare_err("the control/command subscriber"))?;
        let tx = events_tx;
        let cb = shared.clone();
        let control_alive_sub = session
            .liveliness()
            .declare_subscriber(keys.alive(&options.control_node))
            .history(true)
            .callback(move |sample| {
                let alive = sample.kind() == SampleKind::Put;
                if tx.try_send(Event::ControlAlive(alive)).is_err() {
                    cb.count(|c| c.events_dropped += 1);
                }
            })
            .await
            .map_err(declare_err("the control liveliness subscriber"))?;
        let token = session
            .liveliness()
            .declare_token(keys.alive(&options.node_name))
            .await
            .map_err(declare_err("the liveliness token"))?;
        info!(
            address = %options.address,
            poll_hz = 1.0 / options.poll_period.as_secs_f64(),
            "ur bridge: commands from {}, state on {}",
            keys.control_command(),
            keys.robot_state()
        );
        let (stop_tx, stop_rx) = oneshot::channel();
        let link = Link {
            stop_accel_raw: codec::encode_acceleration(options.stop_deceleration).unwrap_or(1000),
            backoff: options.reconnect_min,
            options,
            shared: shared.clone(),
            publisher,
            ctx: None,
            ever_connected: false,
            next_seq: 0,
            state: RobotState {
                seq: 0,
                stamp_us: 0,
                link: LinkState::Reconnecting,
                tcp_pose: [0.0; 6],
                joints: [0.0; 6],
                robot_mode: 0,
                safety_mode: 0,
                protective_stop: false,
                emergency_stop: false,
                follower_status: 0,
                heartbeat_echo: 0,
                poll_us: 0,
                last_error: None,
            },
            state_seq: 0,
            deadline: None,
            last_written: None,
            last_accel_raw: 0,
            refused_log: Limited::new("command refused"),
            expired_log: Limited::new("command expired"),
            link_log: Limited::new("link"),
        };
        let task = tokio::spawn(link.run(events_rx, stop_rx));
        Ok(UrBridge {
            shared,
            stop_tx: Some(stop_tx),
            task: Some(task),
            _command_sub: command_sub,
            _control_alive_sub: control_alive_sub,
            _token: token,
        })
    }

    /// The counters so far.
    pub fn counters(&self) -> BridgeCounters {
        *lock(&self.shared.counters)
    }

    /// The last `robot/state` published.
    pub fn last_state(&self) -> Option<RobotState> {
        lock(&self.shared.last_state).clone()
    }

    /// Stops the bridge: writes a mode-0 block (best effort: connecting once if the link is down)
    /// and ends the link task; the report says whether the block was acknowledged.
    pub async fn stop(mut self) -> BridgeReport {
        if let Some(tx) = self.stop_tx.take() {
            let _ = tx.send(());
        }
        let (stop_written, stop_error) = match self.task.take() {
            Some(task) => match task.await {
                Ok(r) => r,
                Err(e) => (false, Some(format!("the link task ended abnormally: {e}"))),
            },
            None => (false, Some("already stopped".to_owned())),
        };
        if stop_written {
            info!("ur bridge: stopped (mode 0 written)");
        } else {
            warn!(
                error = stop_error.as_deref().unwrap_or(""),
                "ur bridge: stopped without writing mode 0"
            );
        }
        BridgeReport {
            counters: self.counters(),
            stop_written,
            stop_error,
        }
    }
}

impl UrBridge {
    /// Ends the bridge at once, **without** a mode-0 block — as if its process had died (for
    /// tests of the follower's watchdog; use [`UrBridge::stop`] otherwise).
    pub fn abort(mut self) {
        // Cancel the task first: the stop signal that `drop` sends afterwards then finds no
        // task left to write the block.
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

impl Drop for UrBridge {
    fn drop(&mut self) {
        if let Some(tx) = self.stop_tx.take() {
            let _ = tx.send(());
        }
    }
}

/// A failed request.
#[derive(Debug, Error)]
#[error("{what}: {reason}")]
struct LinkError {
    what: String,
    reason: String,
}

/// The task that owns the Modbus connection.
struct Link {
    options: UrBridgeOptions,
    shared: Arc<Shared>,
    publisher: zenoh::pubsub::Publisher<'static>,
    ctx: Option<Context>,
    ever_connected: bool,
    backoff: Duration,
    /// The sequence number of the next block.
    next_seq: u16,
    /// The last readings (published with `reconnecting` while the link is down).
    state: RobotState,
    state_seq: u64,
    /// When the active follow command expires.
    deadline: Option<tokio::time::Instant>,
    /// The mode of the last block acknowledged on this connection.
    last_written: Option<CommandMode>,
    /// Register 136 of the last command written.
    last_accel_raw: u16,
    stop_accel_raw: u16,
    refused_log: Limited,
    expired_log: Limited,
    link_log: Limited,
}

/// How a wait ended.
enum Wake {
    Stop,
    Event(Event),
    Closed,
    Deadline,
    Tick,
}

/// A command block 128..=138.
fn block(seq: u16, mode: u16, twist: [u16; 6], accel: u16, timeout_ms: u16) -> [u16; 11] {
    let mut b = [0u16; 11];
    b[0] = seq;
    b[1] = mode;
    b[2..8].copy_from_slice(&twist);
    b[8] = accel;
    b[9] = seq;
    b[10] = codec::encode_timeout_ms(timeout_ms);
    b
}

/// The registers of a command: twist (0.1 mm/s, 0.1 mrad/s) and acceleration (mm/s²).
fn encode_command(c: &TwistCommand) -> Result<([u16; 6], u16), String> {
    let mut twist = [0u16; 6];
    for (i, (v, out)) in c.twist.iter().zip(twist.iter_mut()).enumerate() {
        let scale = if i < 3 {
            codec::LINEAR_VELOCITY_SCALE
        } else {
            codec::ANGULAR_VELOCITY_SCALE
        };
        *out = codec::encode_signed(*v, scale).map_err(|e: RangeError| format!("twist[{i}]: {e}"))?;
    }
    let accel = codec::encode_acceleration(c.acceleration).map_err(|e| format!("acceleration: {e}"))?;
    Ok((twist, accel))
}

impl Link {
    async fn run(mut self, mut events: mpsc::Receiver<Event>, mut stop: oneshot::Receiver<()>) -> (bool, Option<String>) {
        let mut tick = tokio::time::interval(self.options.poll_period);
        tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        loop {
            if self.ctx.is_none() {
                if !self.connect_loop(&mut events, &mut stop).await {
                    break;
                }
                tick.reset_immediately();
            }
            let deadline = self.deadline;
            let wake = tokio::select! {
                biased;
                _ = &mut stop => Wake::Stop,
                ev = events.recv() => ev.map_or(Wake::Closed, Wake::Event),
                () = async { if let Some(d) = deadline { tokio::time::sleep_until(d).await } }, if deadline.is_some() => Wake::Deadline,
                _ = tick.tick() => Wake::Tick,
            };
            match wake {
                Wake::Stop | Wake::Closed => break,
                Wake::Event(ev) => {
                    let ev = self.coalesce(ev, &mut events);
                    for ev in ev {
                        self.handle(ev).await;
                    }
                }
                Wake::Deadline => {
                    self.deadline = None;
                    self.shared.count(|c| c.commands_expired += 1);
                    self.expired_log.warn("no newer command before the deadline: mode 0");
                    self.safety_stop(StopReason::Expired).await;
                }
                Wake::Tick => self.poll().await,
            }
        }
        self.shutdown().await
    }

    /// The event and everything queued behind it, with all commands but the newest left out.
    fn coalesce(&self, first: Event, events: &mut mpsc::Receiver<Event>) -> Vec<Event> {
        let mut out = vec![first];
        while let Ok(ev) = events.try_recv() {
            out.push(ev);
        }
        let last_cmd = out.iter().rposition(|e| matches!(e, Event::Command(_)));
        let mut kept = Vec::with_capacity(out.len());
        for (i, ev) in out.into_iter().enumerate() {
            if matches!(ev, Event::Command(_)) && Some(i) != last_cmd {
                self.shared.count(|c| {
                    c.commands_received += 1;
                    c.commands_coalesced += 1;
                });
            } else {
                kept.push(ev);
            }
        }
        kept
    }

    async fn handle(&mut self, ev: Event) {
        match ev {
            Event::Command(c) => self.command(c).await,
            Event::Malformed(e) => {
                self.shared.count(|c| {
                    c.commands_received += 1;
                    c.commands_refused += 1;
                });
                self.refused_log.warn(&format!("malformed JSON: {e}"));
                self.safety_stop(StopReason::Refused).await;
            }
            Event::ControlAlive(true) => debug!("ur bridge: the control node is alive"),
            Event::ControlAlive(false) => {
                self.shared.count(|c| c.control_lost += 1);
                warn!("ur bridge: the control node's liveliness token went away: mode 0");
                self.deadline = None;
                self.safety_stop(StopReason::ControlLost).await;
            }
        }
    }

    async fn command(&mut self, c: TwistCommand) {
        self.shared.count(|k| k.commands_received += 1);
        let (twist, accel) = match encode_command(&c) {
            Ok(r) => r,
            Err(e) => {
                self.shared.count(|k| k.commands_refused += 1);
                self.refused_log.warn(&format!("command {}: {e}", c.seq));
                self.deadline = None;
                self.safety_stop(StopReason::Refused).await;
                return;
            }
        };
        let expiry_us = c.stamp_us.saturating_add(c.valid_for_us);
        let now_us = wall_us();
        if expiry_us <= now_us {
            self.shared.count(|k| k.commands_expired += 1);
            self.expired_log
                .warn(&format!("command {} arrived {} µs after its deadline", c.seq, now_us - expiry_us));
            self.deadline = None;
            self.safety_stop(StopReason::Expired).await;
            return;
        }
        if self.ctx.is_none() {
            self.shared.count(|k| k.commands_link_down += 1);
            return;
        }
        let (mode, twist) = match c.mode {
            CommandMode::Follow => (1, twist),
            CommandMode::Stop => (0, [0; 6]),
        };
        // Never longer than the command's own validity from now: a stamp from the future (a
        // control node whose clock runs ahead) must not stretch it (DESIGN.md §3).
        let remaining = Duration::from_micros((expiry_us - now_us).min(c.valid_for_us));
        if self.write_block(mode, twist, accel).await {
            self.shared.count(|k| k.commands_written += 1);
            self.last_accel_raw = accel;
            self.last_written = Some(c.mode);
            self.deadline = match c.mode {
                CommandMode::Follow => Some(tokio::time::Instant::now() + remaining),
                CommandMode::Stop => None,
            };
        }
    }

    /// Writes a mode-0 block for `reason` (unless the robot is already stopped and the reason
    /// does not force it); `true` when it was acknowledged.
    async fn safety_stop(&mut self, reason: StopReason) -> bool {
        if self.ctx.is_none() {
            // The next connection writes mode 0 first.
            return false;
        }
        if !reason.forced() && self.last_written == Some(CommandMode::Stop) {
            return true;
        }
        let accel = self.stop_accel_raw.max(self.last_accel_raw);
        debug!(?reason, "ur bridge: writing mode 0");
        let ok = self.write_block(0, [0; 6], accel).await;
        if ok {
            self.shared.count(|k| k.stop_blocks_written += 1);
            self.last_written = Some(CommandMode::Stop);
            self.deadline = None;
        }
        ok
    }

    /// Writes registers 128–138 in one function-16 request with the next sequence number.
    async fn write_block(&mut self, mode: u16, twist: [u16; 6], accel: u16) -> bool {
        let b = block(self.next_seq, mode, twist, accel, self.options.command_timeout_ms);
        let timeout = self.options.request_timeout;
        let Some(ctx) = self.ctx.as_mut() else {
            return false;
        };
        let r = tokio::time::timeout(timeout, ctx.write_multiple_registers(regs::SEQ_START, &b)).await;
        match flatten(r, "writing 128–138") {
            Ok(()) => {
                self.next_seq = self.next_seq.wrapping_add(1);
                true
            }
            Err(e) => {
                self.shared.count(|k| k.write_errors += 1);
                self.lost(e).await;
                false
            }
        }
    }

    async fn read(&mut self, first: u16, count: u16) -> Result<Vec<u16>, LinkError> {
        let timeout = self.options.request_timeout;
        let what = format!("reading {first}–{}", first + count - 1);
        let Some(ctx) = self.ctx.as_mut() else {
            return Err(LinkError {
                what,
                reason: "not connected".to_owned(),
            });
        };
        let r = tokio::time::timeout(timeout, ctx.read_holding_registers(first, count)).await;
        let words = flatten(r, &what)?;
        if words.len() != usize::from(count) {
            return Err(LinkError {
                what,
                reason: format!("{} registers answered, {count} asked", words.len()),
            });
        }
        Ok(words)
    }

    async fn poll(&mut self) {
        let stamp_us = wall_us();
        let t0 = Instant::now();
        let r = async {
            let status = self.read(regs::LAST_SEQ, 2).await?;
            let ur = self.read(regs::ROBOT_MODE, regs::JOINT_1 + 6 - regs::ROBOT_MODE).await?;
            let tcp = self.read(regs::TCP_X, 6).await?;
            Ok::<_, LinkError>((status, ur, tcp))
        }
        .await;
        match r {
            Ok((status, ur, tcp)) => {
                let at = |a: u16| ur[usize::from(a - regs::ROBOT_MODE)];
                let s = &mut self.state;
                s.stamp_us = stamp_us;
                s.link = LinkState::Connected;
                s.heartbeat_echo = status[0];
                s.follower_status = status[1];
                s.robot_mode = at(regs::ROBOT_MODE);
                s.protective_stop = at(regs::PROTECTIVE_STOP) != 0;
                s.emergency_stop = at(regs::EMERGENCY_STOP) != 0;
                s.safety_mode = at(regs::SAFETY_MODE);
                for (i, q) in s.joints.iter_mut().enumerate() {
                    *q = f64::from(codec::decode_signed(at(regs::JOINT_1 + i as u16))) / codec::ANGLE_SCALE;
                }
                for (i, p) in s.tcp_pose.iter_mut().enumerate() {
                    let scale = if i < 3 { codec::POSITION_SCALE } else { codec::ANGLE_SCALE };
                    *p = f64::from(codec::decode_signed(tcp[i])) / scale;
                }
                s.poll_us = t0.elapsed().as_micros() as u64;
                s.last_error = None;
                self.shared.count(|c| c.polls += 1);
                self.publish().await;
            }
            Err(e) => {
                self.shared.count(|c| c.poll_errors += 1);
                self.lost(e).await;
            }
        }
    }

    async fn publish(&mut self) {
        self.state.seq = self.state_seq;
        self.state_seq += 1;
        match serde_json::to_vec(&self.state) {
            Ok(bytes) => match self.publisher.put(bytes).await {
                Ok(()) => self.shared.count(|c| c.states_published += 1),
                Err(e) => self.link_log.warn(&format!("publishing robot/state: {e}")),
            },
            Err(e) => self.link_log.warn(&format!("encoding robot/state: {e}")),
        }
        *lock(&self.shared.last_state) = Some(self.state.clone());
    }

    /// Drops the connection after an error and says so on `robot/state`.
    async fn lost(&mut self, e: LinkError) {
        if let Some(mut ctx) = self.ctx.take() {
            // Best effort and bounded: the peer may be gone.
            let _ = tokio::time::timeout(self.options.request_timeout, ctx.disconnect()).await;
        }
        warn!(error = %e, "ur bridge: link lost; reconnecting");
        self.backoff = self.options.reconnect_min;
        self.last_written = None;
        self.deadline = None;
        self.report_down(e.to_string()).await;
    }

    async fn report_down(&mut self, error: String) {
        self.state.link = LinkState::Reconnecting;
        self.state.stamp_us = wall_us();
        self.state.poll_us = 0;
        self.state.last_error = Some(error);
        self.publish().await;
    }

    /// Connects, reads the follower's last sequence and writes mode 0; `false` if it was asked
    /// to stop (or the event queue closed) meanwhile.
    async fn connect_loop(&mut self, events: &mut mpsc::Receiver<Event>, stop: &mut oneshot::Receiver<()>) -> bool {
        let mut first_try = !self.ever_connected;
        loop {
            if !first_try {
                let sleep = tokio::time::sleep(self.backoff);
                tokio::pin!(sleep);
                loop {
                    tokio::select! {
                        biased;
                        _ = &mut *stop => return false,
                        ev = events.recv() => match ev {
                            None => return false,
                            Some(Event::Command(_) | Event::Malformed(_)) => self.shared.count(|c| {
                                c.commands_received += 1;
                                c.commands_link_down += 1;
                            }),
                            Some(Event::ControlAlive(alive)) => {
                                if !alive {
                                    self.shared.count(|c| c.control_lost += 1);
                                }
                            }
                        },
                        () = &mut sleep => break,
                    }
                }
            }
            first_try = false;
            match self.try_connect().await {
                Ok(()) => {
                    if self.ever_connected {
                        self.shared.count(|c| c.reconnects += 1);
                    }
                    self.ever_connected = true;
                    info!(address = %self.options.address, next_seq = self.next_seq, "ur bridge: connected; mode 0 written");
                    return true;
                }
                Err(e) => {
                    self.shared.count(|c| c.connect_failures += 1);
                    self.link_log.warn(&format!("connecting to {}: {e}", self.options.address));
                    self.ctx = None;
                    self.report_down(e.to_string()).await;
                    self.backoff = (self.backoff * 2).min(self.options.reconnect_max);
                }
            }
        }
    }

    /// One connection attempt: connect, read 140, write a mode-0 block.
    async fn try_connect(&mut self) -> Result<(), LinkError> {
        let timeout = self.options.request_timeout;
        let address = self.options.address.clone();
        let err = |what: &str, reason: String| LinkError {
            what: what.to_owned(),
            reason,
        };
        let addr: SocketAddr = tokio::time::timeout(timeout, tokio::net::lookup_host(address.as_str()))
            .await
            .map_err(|_| err("resolving", format!("{address}: timed out after {timeout:?}")))?
            .map_err(|e| err("resolving", format!("{address}: {e}")))?
            .next()
            .ok_or_else(|| err("resolving", format!("{address}: no address")))?;
        let ctx = tokio::time::timeout(timeout, tokio_modbus::client::tcp::connect(addr))
            .await
            .map_err(|_| err("connecting", format!("{addr}: timed out after {timeout:?}")))?
            .map_err(|e| err("connecting", format!("{addr}: {e}")))?;
        self.ctx = Some(ctx);
        let last = self.read(regs::LAST_SEQ, 1).await?[0];
        // Never repeat the follower's last consumed sequence (F0, F4).
        self.next_seq = last.wrapping_add(1);
        self.last_written = None;
        let accel = self.stop_accel_raw.max(self.last_accel_raw);
        let b = block(self.next_seq, 0, [0; 6], accel, self.options.command_timeout_ms);
        let Some(ctx) = self.ctx.as_mut() else {
            return Err(err("connecting", "not connected".to_owned()));
        };
        let r = tokio::time::timeout(timeout, ctx.write_multiple_registers(regs::SEQ_START, &b)).await;
        flatten(r, "writing mode 0 after connecting")?;
        self.next_seq = self.next_seq.wrapping_add(1);
        self.last_written = Some(CommandMode::Stop);
        self.shared.count(|k| k.stop_blocks_written += 1);
        Ok(())
    }

    /// The final mode-0 block: on the open connection, else on a fresh one (one attempt).
    async fn shutdown(mut self) -> (bool, Option<String>) {
        if self.ctx.is_some() && self.safety_stop(StopReason::Shutdown).await {
            self.disconnect().await;
            return (true, None);
        }
        // Not connected, or the write failed (which dropped the link): one fresh attempt.
        let r = self.try_connect().await;
        self.disconnect().await;
        match r {
            Ok(()) => (true, None),
            Err(e) => (false, Some(e.to_string())),
        }
    }

    async fn disconnect(&mut self) {
        if let Some(mut ctx) = self.ctx.take() {
            let _ = tokio::time::timeout(self.options.request_timeout, ctx.disconnect()).await;
        }
    }
}

/// One error type out of a request's timeout, I/O and exception layers.
fn flatten<T>(r: Result<tokio_modbus::Result<T>, tokio::time::error::Elapsed>, what: &str) -> Result<T, LinkError> {
    let err = |reason: String| LinkError {
        what: what.to_owned(),
        reason,
    };
    match r {
        Err(_) => Err(err("timed out".to_owned())),
        Ok(Err(e)) => Err(err(e.to_string())),
        Ok(Ok(Err(code))) => Err(err(format!("exception {code:?}"))),
        Ok(Ok(Ok(v))) => Ok(v),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn cmd(twist: [f64; 6], acceleration: f64) -> TwistCommand {
        TwistCommand {
            seq: 1,
            stamp_us: 0,
            valid_for_us: 0,
            mode: CommandMode::Follow,
            twist,
            acceleration,
        }
    }

    #[test]
    fn commands_encode_exactly_or_not_at_all() {
        let (t, a) = encode_command(&cmd([0.1, -0.05, 0.0, 0.0, 0.0, -0.2], 0.5)).unwrap();
        assert_eq!(t, [1000, (-500i16).cast_unsigned(), 0, 0, 0, (-2000i16).cast_unsigned()]);
        assert_eq!(a, 500);
        let e = encode_command(&cmd([5.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.5)).unwrap_err();
        assert!(e.contains("twist[0]") && e.contains("50000"), "{e}");
        let e = encode_command(&cmd([0.0, 0.0, 0.0, 0.0, f64::NAN, 0.0], 0.5)).unwrap_err();
        assert!(e.contains("twist[4]"), "{e}");
        assert!(encode_command(&cmd([0.0; 6], -1.0)).unwrap_err().contains("acceleration"));
        assert_eq!(block(7, 1, [1, 2, 3, 4, 5, 6], 500, 100), [7, 1, 1, 2, 3, 4, 5, 6, 500, 7, 100]);
    }

    #[test]
    fn options_are_checked() {
        check(&UrBridgeOptions::default()).unwrap();
        let cases: [(&str, UrBridgeOptions); 6] = [
            (
                "address",
                UrBridgeOptions {
                    address: "localhost".into(),
                    ..UrBridgeOptions::default()
                },
            ),
            (
                "poll_period",
                UrBridgeOptions {
                    poll_period: Duration::from_millis(21),
                    ..UrBridgeOptions::default()
                },
            ),
            (
                "command_timeout_ms",
                UrBridgeOptions {
                    command_timeout_ms: 0,
                    ..UrBridgeOptions::default()
                },
            ),
            (
                "reconnect_min",
                UrBridgeOptions {
                    reconnect_max: Duration::from_millis(10),
                    ..UrBridgeOptions::default()
                },
            ),
            (
                "stop_deceleration",
                UrBridgeOptions {
                    stop_deceleration: 0.0,
                    ..UrBridgeOptions::default()
                },
            ),
            (
                "node_name",
                UrBridgeOptions {
                    node_name: "a/b".into(),
                    ..UrBridgeOptions::default()
                },
            ),
        ];
        for (field, o) in cases {
            match check(&o) {
                Err(BridgeError::Options { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        check(&UrBridgeOptions {
            poll_period: Duration::from_millis(20),
            ..UrBridgeOptions::default()
        })
        .unwrap();
    }
}
