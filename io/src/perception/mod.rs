//! The perception node: `camera/depth` (and `camera/mask`) in, `perception/estimate` and
//! `perception/status` out.
//!
//! Frames arrive in a Zenoh callback that only parks the newest one in a one-frame slot: a frame
//! that arrives while the node is busy replaces the parked one, and the replaced frame is counted
//! as dropped. Nothing queues, so latency never builds up. One worker thread (estimation is
//! CPU-bound, not a tokio task) takes the parked frame, decodes it, applies the model card's
//! preprocessing (the core's code, the same as in training), runs the ensemble, and publishes the
//! estimate stamped with the frame's **capture** instant. Malformed frames and failed estimates are
//! counted and skipped, with log lines limited to one per second per kind; nothing is published
//! for them, so the control node sees the estimate go stale and stops (it never sees a made-up
//! value). What happens to one frame is the sans-IO [`Perception`] machine's; this module is its
//! shell (the slot, the worker thread, Zenoh, the wall clock).

mod machine;

pub use machine::{Model, ModelInput, Perception, SkipKind, Skipped};

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use plyfollow_core::PreprocessParams;
use thiserror::Error;
use tracing::{debug, info, warn};
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::clock::{Clock, wall_us};
use crate::estimator::Estimator;
use crate::keys::Keys;
use crate::msg::estimate::{PerceptionCounters, PerceptionStatus};
use crate::util::{RateLimit, lock};

/// Options of the perception node.
#[derive(Debug, Clone, PartialEq)]
pub struct PerceptionOptions {
    /// The preprocessing (normally the model card's `[preprocess]`).
    pub preprocess: PreprocessParams,
    /// The camera's frame size; `None`: taken from the first valid frame (and logged), later
    /// frames of another size are malformed.
    pub frame_size: Option<(u32, u32)>,
    /// Use the mask hints on `camera/mask`; a frame without a recent enough hint is skipped.
    pub use_mask: bool,
    /// How many frames a mask hint may be away from the frame it is applied to.
    pub mask_max_age_frames: u64,
    /// A frame whose model input has fewer valid pixels than this share is skipped.
    pub min_valid_fraction: f64,
    /// How often `perception/status` is published.
    pub status_period: Duration,
    /// How many ensemble members run at once ([`crate::estimator::Estimator::set_max_parallel`];
    /// default: all; 1: one after another on the node's thread).
    pub members_at_once: usize,
}

impl Default for PerceptionOptions {
    fn default() -> Self {
        PerceptionOptions {
            preprocess: PreprocessParams::default(),
            frame_size: None,
            use_mask: false,
            mask_max_age_frames: 2,
            min_valid_fraction: 0.2,
            status_period: Duration::from_secs(1),
            members_at_once: usize::MAX,
        }
    }
}

/// Why the node could not start.
#[derive(Debug, Error)]
pub enum PerceptionError {
    /// A Zenoh declaration failed.
    #[error("zenoh: declaring {what}")]
    Declare {
        /// What was declared.
        what: String,
        /// Zenoh's error.
        source: zenoh::Error,
    },
    /// The options are unusable.
    #[error("perception options: {0}")]
    Options(String),
    /// The model card's preprocessing does not fit the camera's frames.
    #[error("the model card's preprocessing does not fit the camera's frames")]
    Preprocess(#[source] plyfollow_core::preprocess::PreprocessError),
    /// The worker thread could not be started.
    #[error("cannot start the perception worker")]
    Thread(#[source] std::io::Error),
}

/// Mask hints that may wait for the worker; beyond this the oldest go (only the newest is used,
/// the others are only counted and checked).
const PENDING_MASKS: usize = 64;

/// What the Zenoh callbacks hand to the worker.
#[derive(Default)]
struct Slot {
    /// The newest frame not yet taken.
    frame: Option<zenoh::bytes::ZBytes>,
    /// Frames received, and of those replaced before the worker took them.
    received: u64,
    dropped_busy: u64,
    /// Mask hints not yet taken, oldest first.
    masks: std::collections::VecDeque<zenoh::bytes::ZBytes>,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
    stop: AtomicBool,
    /// The worker's counters after its last step.
    counters: Mutex<PerceptionCounters>,
    last_status: Mutex<Option<PerceptionStatus>>,
}

/// A running perception node. Dropping it stops it.
pub struct PerceptionNode {
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
    _depth_sub: zenoh::pubsub::Subscriber<()>,
    _mask_sub: Option<zenoh::pubsub::Subscriber<()>>,
    _token: zenoh::liveliness::LivelinessToken,
}

impl PerceptionNode {
    /// Starts the node on `session` for the cell `keys`, with `estimator` and `options`.
    pub async fn start(
        session: &zenoh::Session,
        keys: &Keys,
        mut estimator: Estimator,
        options: PerceptionOptions,
    ) -> Result<PerceptionNode, PerceptionError> {
        let clock = Clock::new();
        let model = estimator.card().map_or_else(|| "bare ONNX model".to_owned(), |c| c.name.clone());
        let use_mask = options.use_mask;
        let members_at_once = options.members_at_once;
        let machine = Perception::new(options, model.clone(), estimator.members(), estimator.input_shape(), clock.now())?;
        let declare_err = |what: &str| {
            let what = what.to_owned();
            move |source: zenoh::Error| PerceptionError::Declare {
                what: what.clone(),
                source,
            }
        };
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot::default()),
            wake: Condvar::new(),
            stop: AtomicBool::new(false),
            counters: Mutex::new(PerceptionCounters::default()),
            last_status: Mutex::new(None),
        });
        let estimates = session
            .declare_publisher(keys.perception_estimate())
            .encoding(Encoding::APPLICATION_JSON)
            .express(true)
            .await
            .map_err(declare_err("the estimate publisher"))?;
        let status = session
            .declare_publisher(keys.perception_status())
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(declare_err("the status publisher"))?;
        let cb = shared.clone();
        let depth_sub = session
            .declare_subscriber(keys.camera_depth())
            .callback(move |sample| {
                let mut slot = lock(&cb.slot);
                slot.received += 1;
                if slot.frame.replace(sample.payload().clone()).is_some() {
                    slot.dropped_busy += 1;
                }
                drop(slot);
                cb.wake.notify_one();
            })
            .await
            .map_err(declare_err("the camera/depth subscriber"))?;
        let mask_sub = if use_mask {
            let cb = shared.clone();
            let sub = session
                .declare_subscriber(keys.camera_mask())
                .callback(move |sample| {
                    let mut slot = lock(&cb.slot);
                    if slot.masks.len() >= PENDING_MASKS {
                        slot.masks.pop_front();
                    }
                    slot.masks.push_back(sample.payload().clone());
                })
                .await
                .map_err(declare_err("the camera/mask subscriber"))?;
            Some(sub)
        } else {
            None
        };
        let token = session
            .liveliness()
            .declare_token(keys.alive("perception"))
            .await
            .map_err(declare_err("the liveliness token"))?;
        info!(
            model,
            members = estimator.members(),
            mask = use_mask,
            "perception: listening on {}",
            keys.camera_depth()
        );
        estimator.run_in_background();
        estimator.set_max_parallel(members_at_once);
        let mut worker = Worker {
            shared: shared.clone(),
            clock,
            machine,
            estimator,
            estimates,
            status,
            limits: HashMap::new(),
        };
        let handle = std::thread::Builder::new()
            .name("perception".into())
            .spawn(move || {
                // Inference is background work next to a real-time control loop.
                if let Err(e) = crate::sched::background_current_thread() {
                    debug!("perception worker: {e}");
                }
                worker.run()
            })
            .map_err(PerceptionError::Thread)?;
        Ok(PerceptionNode {
            shared,
            worker: Some(handle),
            _depth_sub: depth_sub,
            _mask_sub: mask_sub,
            _token: token,
        })
    }

    /// The counters so far (frames received and dropped up to now, the rest as of the worker's
    /// last step).
    pub fn counters(&self) -> PerceptionCounters {
        let mut c = *lock(&self.shared.counters);
        let slot = lock(&self.shared.slot);
        c.received = slot.received;
        c.dropped_busy = slot.dropped_busy;
        c
    }

    /// The most recent status published.
    pub fn last_status(&self) -> Option<PerceptionStatus> {
        lock(&self.shared.last_status).clone()
    }

    /// Stops the node and returns its final counters.
    pub fn stop(mut self) -> PerceptionCounters {
        self.halt();
        self.counters()
    }

    fn halt(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.wake.notify_all();
        if let Some(h) = self.worker.take()
            && h.join().is_err()
        {
            warn!("perception: the worker thread panicked");
        }
    }
}

impl Drop for PerceptionNode {
    fn drop(&mut self) {
        self.halt();
    }
}

struct Worker {
    shared: Arc<Shared>,
    clock: Clock,
    machine: Perception,
    estimator: Estimator,
    estimates: zenoh::pubsub::Publisher<'static>,
    status: zenoh::pubsub::Publisher<'static>,
    /// At most one log line a second per kind of skip.
    limits: HashMap<SkipKind, RateLimit>,
}

impl Worker {
    fn warn(&mut self, s: &Skipped) {
        if let Some(suppressed) = self.limits.entry(s.kind).or_default().due() {
            warn!(suppressed, "perception: {s}");
        }
    }

    fn run(&mut self) {
        loop {
            let (frame, masks, received, dropped) = {
                let mut slot = lock(&self.shared.slot);
                loop {
                    if self.shared.stop.load(Ordering::SeqCst) {
                        return;
                    }
                    if slot.frame.is_some() || !slot.masks.is_empty() {
                        break;
                    }
                    let left = self
                        .clock
                        .to_std(self.machine.status_due())
                        .saturating_duration_since(std::time::Instant::now());
                    if left.is_zero() {
                        break;
                    }
                    slot = self.shared.wake.wait_timeout(slot, left).unwrap_or_else(|p| p.into_inner()).0;
                }
                (slot.frame.take(), std::mem::take(&mut slot.masks), slot.received, slot.dropped_busy)
            };
            self.machine.arrived(received, dropped);
            for m in masks {
                if let Err(s) = self.machine.mask(&m.to_bytes()) {
                    self.warn(&s);
                }
            }
            if let Some(bytes) = frame {
                let clock = self.clock;
                match self.machine.frame(&bytes.to_bytes(), &mut self.estimator, || clock.now()) {
                    Ok(est) => {
                        let sent = serde_json::to_vec(&est)
                            .map_err(|e| e.to_string())
                            .and_then(|json| self.estimates.put(json).wait().map_err(|e| e.to_string()));
                        match sent {
                            Ok(()) => self.machine.published(&est, wall_us()),
                            Err(why) => {
                                let s = self.machine.publish_failed(est.frame_seq, why);
                                self.warn(&s);
                            }
                        }
                    }
                    Err(s) => self.warn(&s),
                }
            }
            let now = self.clock.now();
            if now >= self.machine.status_due() {
                self.publish_status(now);
            }
            *lock(&self.shared.counters) = self.machine.counters();
        }
    }

    fn publish_status(&mut self, now: plyfollow_core::Instant) {
        let status = self.machine.status(now, wall_us());
        match serde_json::to_vec(&status) {
            Ok(json) => {
                if let Err(e) = self.status.put(json).wait() {
                    warn!("perception: publishing the status: {e}");
                }
            }
            Err(e) => warn!("perception: encoding the status: {e}"),
        }
        *lock(&self.shared.last_status) = Some(status);
    }
}
