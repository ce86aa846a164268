//! Replaying a recording: into a live cell over Zenoh ([`replay_live`]), or offline through
//! perception and the control core in virtual time ([`replay_offline`]).
//!
//! A live replay never publishes what acts on a cell: `control/command`, `control/operator` and
//! the simulator's `sim/unlock` and `sim/fault` are left out, so replaying a recording cannot
//! move a robot or change a controller's mode.
//!
//! The offline replay is open loop: the robot states are the recorded ones, which followed the
//! recorded commands, not the ones this model and configuration compute. What it answers is
//! "what would this model and configuration have commanded at each tick, given what the cell
//! saw", deterministically (virtual time; the model's latency a fixed number).

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use plyfollow_core::{Instant, Mode};
use thiserror::Error;
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::config::Loaded;
use crate::control::{ControlLoop, ControlOptions};
use crate::estimator::Estimator;
use crate::keys::{Keys, tail};
use crate::msg::control::{OperatorCommand, TwistCommand};
use crate::msg::depth::DEPTH_FRAME_ENCODING;
use crate::msg::estimate::Estimate;
use crate::msg::robot::RobotState;
use crate::perception::Perception;
use crate::record::format::{self, DEPTH_TAIL};
use crate::record::frames::{ImageChannel, frame_of, image_channel};
use crate::record::{McapFile, ReadEnd, ReadError};

/// Keys a live replay never publishes: they act on a cell.
pub const NEVER_REPLAYED: [&str; 4] = [tail::CONTROL_COMMAND, tail::CONTROL_OPERATOR, tail::SIM_UNLOCK, tail::SIM_FAULT];

/// A replay that cannot run.
#[derive(Debug, Error)]
pub enum ReplayError {
    /// The file.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// A Zenoh declaration or put failed.
    #[error("zenoh: {what}")]
    Zenoh {
        /// What failed.
        what: String,
        /// Zenoh's error.
        source: zenoh::Error,
    },
    /// Perception or the control loop could not be built.
    #[error("{0}")]
    Setup(String),
    /// The file has nothing to replay.
    #[error("{path}: {problem}")]
    Empty {
        /// The file.
        path: String,
        /// What it lacks.
        problem: String,
    },
}

/// Options of a live replay.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LiveOptions {
    /// Times real time (1 = as recorded); `None`: as fast as possible.
    pub speed: Option<f64>,
    /// Shift the depth frames' capture stamps to the replay's clock (so a perception node and a
    /// control node treat them as fresh); otherwise they keep their recorded stamps.
    pub restamp: bool,
    /// Key tails to replay (empty: all but [`NEVER_REPLAYED`]).
    pub only: Vec<String>,
    /// The image topic of a ROS 2 bag (republished as `camera/depth`); plyfollow's recordings
    /// need none.
    pub image_topic: Option<String>,
}

/// What a replay did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiveReport {
    /// Messages published, by key tail.
    pub published: BTreeMap<String, u64>,
    /// Messages on keys that are never replayed, or not asked for.
    pub left_out: u64,
    /// Messages that could not be converted (a bad image).
    pub bad: u64,
    /// How the file ended.
    pub end: Option<ReadEnd>,
}

/// What to do with one message of the file: the key tail and the bytes to put, or why not.
enum Route {
    Put(&'static str, Encoding, Vec<u8>),
    PutTail(String, Vec<u8>),
    LeaveOut,
    Bad,
}

/// Classifies the channels of `file`: plyfollow's topics (`/tail`), a bag's image topic.
struct Router {
    bag_image: Option<(String, ImageChannel)>,
    index: u64,
}

impl Router {
    fn new(file: &McapFile, image_topic: Option<&str>) -> Result<Router, ReplayError> {
        let (channels, _) = file.channels()?;
        let ours = channels
            .iter()
            .any(|c| c.topic == format::topic_of(DEPTH_TAIL) || c.message_encoding == "json");
        let bag_image = if ours && image_topic.is_none() {
            None
        } else {
            let picked = crate::record::frames::pick_topic(file, image_topic).map_err(|e| ReplayError::Empty {
                path: file.path().display().to_string(),
                problem: e.to_string(),
            })?;
            (picked.0 != format::topic_of(DEPTH_TAIL)).then_some(picked)
        };
        Ok(Router { bag_image, index: 0 })
    }

    fn route(&mut self, m: &crate::record::Msg, only: &[String], restamp_us: i64) -> Route {
        let depth = |frame: crate::msg::depth::DepthFrame| {
            let mut frame = frame;
            frame.stamp_us = frame.stamp_us.saturating_add_signed(restamp_us);
            match frame.encode() {
                Ok(b) => Route::Put(DEPTH_TAIL, Encoding::from(DEPTH_FRAME_ENCODING), b),
                Err(_) => Route::Bad,
            }
        };
        if let Some((topic, kind)) = &self.bag_image {
            if m.topic != topic {
                return Route::LeaveOut;
            }
            self.index += 1;
            return match frame_of(m, *kind, self.index - 1) {
                Ok(f) => depth(f),
                Err(_) => Route::Bad,
            };
        }
        let Some(tail) = format::tail_of(m.topic) else {
            return Route::LeaveOut;
        };
        if NEVER_REPLAYED.contains(&tail) || (!only.is_empty() && !only.iter().any(|o| o == tail)) {
            return Route::LeaveOut;
        }
        match image_channel(m.schema, m.message_encoding) {
            Some(kind) => match frame_of(m, kind, u64::from(m.sequence)) {
                Ok(f) => depth(f),
                Err(_) => Route::Bad,
            },
            None if m.message_encoding == "json" => Route::PutTail(tail.to_owned(), m.data.to_vec()),
            None => Route::LeaveOut,
        }
    }
}

/// Republishes `file` into the cell `keys` on `session` (blocking; a put waits for room rather
/// than dropping).
pub fn replay_live(
    file: &McapFile,
    session: &zenoh::Session,
    keys: &Keys,
    options: &LiveOptions,
    mut progress: impl FnMut(u64),
) -> Result<LiveReport, ReplayError> {
    let mut router = Router::new(file, options.image_topic.as_deref())?;
    let mut report = LiveReport::default();
    let started = std::time::Instant::now();
    let mut first_log: Option<u64> = None;
    let mut restamp_us = 0i64;
    let mut failure: Option<ReplayError> = None;
    let end = file.for_each(|m| {
        let t0 = *first_log.get_or_insert_with(|| {
            if options.restamp {
                restamp_us = (crate::clock::wall_us() * 1000) as i64 / 1000 - (m.log_time / 1000) as i64;
            }
            m.log_time
        });
        if let Some(speed) = options.speed {
            let due = Duration::from_nanos(((m.log_time.saturating_sub(t0)) as f64 / speed) as u64);
            if let Some(wait) = due.checked_sub(started.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        let (tail, encoding, bytes) = match router.route(m, &options.only, restamp_us) {
            Route::Put(tail, enc, b) => (tail.to_owned(), enc, b),
            Route::PutTail(tail, b) => (tail, Encoding::APPLICATION_JSON, b),
            Route::LeaveOut => {
                report.left_out += 1;
                return true;
            }
            Route::Bad => {
                report.bad += 1;
                return true;
            }
        };
        let key = format!("{}/{tail}", keys.prefix());
        if let Err(source) = session
            .put(key.as_str(), bytes)
            .encoding(encoding)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
        {
            failure = Some(ReplayError::Zenoh {
                what: format!("put on {key}"),
                source,
            });
            return false;
        }
        let n = report.published.entry(tail).or_default();
        *n += 1;
        progress(report.published.values().sum());
        true
    })?;
    if let Some(e) = failure {
        return Err(e);
    }
    report.end = Some(end);
    Ok(report)
}

/// Options of an offline replay.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OfflineOptions {
    /// The time from a frame's arrival to its estimate; `None`: the recording's median (the
    /// recorded estimate's log time minus its frame's), or 4 ms without recorded estimates.
    pub latency: Option<Duration>,
    /// Enable the core at the first message (for a recording that starts already following).
    pub enable_at_start: bool,
    /// The image topic of a ROS 2 bag.
    pub image_topic: Option<String>,
}

/// One control tick of an offline replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OfflineTick {
    /// Seconds since the first message.
    pub t_s: f64,
    /// What this model and configuration commanded.
    pub replayed: TwistCommand,
    /// The core's mode after the tick.
    pub mode: Mode,
    /// The recorded command in force then (the newest recorded before the tick), if any.
    pub recorded: Option<TwistCommand>,
}

/// One frame's estimates: recorded and replayed.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEstimate {
    /// Seconds since the first message (the frame's arrival).
    pub t_s: f64,
    /// The frame's sequence number.
    pub frame_seq: u64,
    /// This model's estimate (`None`: skipped, with the reason in `skipped`).
    pub replayed: Option<Estimate>,
    /// Why this model gave none.
    pub skipped: Option<String>,
    /// The recorded estimate of the same frame, if any.
    pub recorded: Option<Estimate>,
}

/// The result of an offline replay.
#[derive(Debug, Clone, PartialEq)]
pub struct OfflineReport {
    /// Every tick.
    pub ticks: Vec<OfflineTick>,
    /// Every frame.
    pub frames: Vec<FrameEstimate>,
    /// The model latency used.
    pub latency: Duration,
    /// Robot states, operator commands and recorded commands read.
    pub robot_states: u64,
    /// Operator commands replayed into the core.
    pub operator_commands: u64,
    /// How the file ended.
    pub end: ReadEnd,
}

const ORIGIN_US: u64 = 1_000_000;

/// The estimator with its timing fixed: a replay's report must not depend on how fast this
/// machine ran the model.
struct FixedTiming {
    estimator: Estimator,
    inference_us: u64,
}

impl crate::perception::Model for FixedTiming {
    fn estimate(&mut self, input: &[f32]) -> Result<crate::estimator::EnsembleEstimate, crate::estimator::EstimatorError> {
        let mut e = self.estimator.estimate(input)?;
        e.inference_us = self.inference_us;
        Ok(e)
    }
}

fn instant(t_us: u64) -> Instant {
    Instant::from_micros(ORIGIN_US + t_us)
}

/// Runs perception (`estimator`, `loaded`'s preprocessing from the model card) and the control
/// core (`loaded.config.core`) over the frames, robot states and operator commands of `file`.
pub fn replay_offline(
    file: &McapFile,
    estimator: Estimator,
    loaded: &Loaded,
    options: &OfflineOptions,
) -> Result<OfflineReport, ReplayError> {
    let card = estimator
        .card()
        .cloned()
        .ok_or_else(|| ReplayError::Setup("the model has no card (its preprocessing)".to_owned()))?;
    let path = file.path().display().to_string();
    let mut router = Router::new(file, options.image_topic.as_deref())?;
    // Pass 1: the recorded estimates by frame, and the latency the recording shows.
    let mut recorded_estimates: BTreeMap<u64, (u64, Estimate)> = BTreeMap::new();
    let mut frame_logs: BTreeMap<u64, u64> = BTreeMap::new();
    let mut t0: Option<u64> = None;
    file.for_each(|m| {
        t0.get_or_insert(m.log_time);
        match format::tail_of(m.topic) {
            Some(tail::PERCEPTION_ESTIMATE) => {
                if let Ok(e) = serde_json::from_slice::<Estimate>(m.data) {
                    recorded_estimates.insert(e.frame_seq, (m.log_time, e));
                }
            }
            Some(DEPTH_TAIL) => {
                frame_logs.insert(u64::from(m.sequence), m.log_time);
            }
            _ => {}
        }
        true
    })?;
    let Some(t0) = t0 else {
        return Err(ReplayError::Empty {
            path,
            problem: "no messages".to_owned(),
        });
    };
    let latency = options.latency.unwrap_or_else(|| {
        let mut d: Vec<u64> = recorded_estimates
            .iter()
            .filter_map(|(seq, (log, _))| frame_logs.get(&(*seq as u32 as u64)).map(|f| log.saturating_sub(*f)))
            .collect();
        d.sort_unstable();
        d.get(d.len() / 2).map_or(Duration::from_millis(4), |ns| Duration::from_nanos(*ns))
    });
    let t0_us = t0 / 1000;
    let control_options = ControlOptions {
        status_period: loaded.control_status_period(),
        command_valid_for: loaded.command_valid_for(),
        ..ControlOptions::default()
    };
    let wall_offset = t0_us as i64 - ORIGIN_US as i64;
    let (control, ports) = ControlLoop::new_at(loaded.config.core, &control_options, instant(0), wall_offset)
        .map_err(|e| ReplayError::Setup(crate::error_report(&e)))?;
    let mut perception = Perception::new(
        loaded.perception_options(card.preprocess.clone()),
        card.name.clone(),
        estimator.members(),
        estimator.input_shape(),
        instant(0),
    )
    .map_err(|e| ReplayError::Setup(crate::error_report(&e)))?;
    let mut engine = Engine {
        control,
        ports,
        period_us: loaded.config.core.control_period_us.micros,
        next_tick_us: 0,
        t0_us,
        pending: VecDeque::new(),
        recorded_cmd: None,
        report: OfflineReport {
            ticks: Vec::new(),
            frames: Vec::new(),
            latency,
            robot_states: 0,
            operator_commands: 0,
            end: ReadEnd::Complete,
        },
    };
    // `--enable`: once the core has a robot state (it refuses to enable without one).
    let mut enable_pending = options.enable_at_start;
    let latency_us = latency.as_micros() as u64;
    let mut model = FixedTiming {
        estimator,
        inference_us: latency_us,
    };
    let mut last_at = 0u64;
    let end = file.for_each(|m| {
        let at = (m.log_time / 1000).saturating_sub(t0_us);
        last_at = last_at.max(at);
        // The ticks up to this message's instant run without it (a message that arrives as a
        // tick runs is that tick's too late).
        engine.ticks_before(at + 1);
        let key_tail = format::tail_of(m.topic).unwrap_or("");
        match router.route(m, &[], 0) {
            Route::Put(DEPTH_TAIL, _, bytes) => {
                let seq = crate::msg::depth::DepthFrame::decode(&bytes).map(|f| f.seq).unwrap_or(0);
                let recorded = recorded_estimates.get(&seq).map(|(_, e)| e.clone());
                let (replayed, skipped) = match perception.frame(&bytes, &mut model, || instant(at)) {
                    Ok(e) => {
                        perception.published(&e, t0_us + at + latency_us);
                        engine.pending.push_back((at + latency_us, e.clone()));
                        (Some(e), None)
                    }
                    Err(s) => (None, Some(s.to_string())),
                };
                engine.report.frames.push(FrameEstimate {
                    t_s: at as f64 * 1e-6,
                    frame_seq: seq,
                    replayed,
                    skipped,
                    recorded,
                });
            }
            Route::PutTail(_, bytes) if key_tail == tail::ROBOT_STATE => {
                if let Ok(s) = serde_json::from_slice::<RobotState>(&bytes) {
                    engine.report.robot_states += 1;
                    let _ = engine.ports.receive_robot_state(&s, t0_us + at, instant(at));
                    if std::mem::take(&mut enable_pending) {
                        engine.ports.push_operator(instant(at), OperatorCommand::Enable.into());
                        engine.report.operator_commands += 1;
                    }
                }
            }
            _ => {}
        }
        match key_tail {
            tail::CONTROL_COMMAND => {
                if let Ok(c) = serde_json::from_slice::<TwistCommand>(m.data) {
                    engine.recorded_cmd = Some(c);
                }
            }
            tail::CONTROL_OPERATOR => {
                if let Ok(c) = serde_json::from_slice::<OperatorCommand>(m.data) {
                    engine.report.operator_commands += 1;
                    engine.ports.push_operator(instant(at), c.into());
                }
            }
            _ => {}
        }
        true
    })?;
    engine.ticks_before(last_at + 2);
    engine.report.end = end;
    Ok(engine.report)
}

/// The virtual-time state of an offline replay.
struct Engine {
    control: ControlLoop,
    ports: crate::control::LoopPorts,
    period_us: u64,
    next_tick_us: u64,
    t0_us: u64,
    /// Estimates on their way to the core: (delivery time, estimate).
    pending: VecDeque<(u64, Estimate)>,
    recorded_cmd: Option<TwistCommand>,
    report: OfflineReport,
}

impl Engine {
    /// Runs every tick before `at` (µs since the first message).
    fn ticks_before(&mut self, at: u64) {
        while self.next_tick_us < at {
            let tick = self.next_tick_us;
            while self.pending.front().is_some_and(|(t, _)| *t <= tick) {
                if let Some((t, e)) = self.pending.pop_front() {
                    let _ = self.ports.receive_estimate(&e, self.t0_us + t, instant(t));
                }
            }
            let cmd = self.control.run_once(instant(tick));
            while self.ports.pop_command().is_some() {}
            while self.ports.pop_event().is_some() {}
            while self.ports.pop_window().is_some() {}
            self.report.ticks.push(OfflineTick {
                t_s: tick as f64 * 1e-6,
                replayed: cmd,
                mode: self.control.controller().mode(),
                recorded: self.recorded_cmd,
            });
            self.next_tick_us += self.period_us;
        }
    }
}

/// Order statistics of `|replayed − recorded|` per twist component over the ticks that have a
/// recorded command: `(median, p95, max)` for vx, vy, vz (m/s) and wx, wy, wz (rad/s).
pub fn command_differences(ticks: &[OfflineTick]) -> [(f64, f64, f64); 6] {
    core::array::from_fn(|i| {
        let mut d: Vec<f64> = ticks
            .iter()
            .filter_map(|t| t.recorded.map(|r| (t.replayed.twist[i] - r.twist[i]).abs()))
            .collect();
        d.sort_by(f64::total_cmp);
        let q = |p: f64| {
            d.get(((d.len() as f64 * p).ceil() as usize).saturating_sub(1))
                .copied()
                .unwrap_or(0.0)
        };
        (q(0.5), q(0.95), d.last().copied().unwrap_or(0.0))
    })
}
