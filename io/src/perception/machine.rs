//! The perception node's logic without its I/O: depth-frame bytes and mask-hint bytes in,
//! estimates and statuses out, driven by the caller's clock. The node's shell
//! ([`PerceptionNode`](super::PerceptionNode)) feeds it from Zenoh on the wall clock; the
//! virtual-time SIL harness feeds it from its own transport on a virtual one. Both get the same
//! skip rules, counters and status windows.
//!
//! What it does with one frame: decode it ([`DepthFrame`]), check its size against the camera's
//! (configured, or taken from the first valid frame), pick the mask hint (when masks are used:
//! one at most `mask_max_age_frames` frames away, else the frame is skipped), run the model
//! card's preprocessing (the core's code, as in training), skip it when too little of the model
//! input is valid depth, run the model, and refuse an estimate that is not finite. Every skip
//! has a kind, counted, and words, kept as the status's last problem; nothing is made up for a
//! skipped frame, so the control node sees its estimate go stale and stops.

use plyfollow_core::{Duration, DynamicMask, Instant, PreprocessError, PreprocessParams, Preprocessor};
use tracing::info;

use super::{PerceptionError, PerceptionOptions};
use crate::estimator::{EnsembleEstimate, Estimator, EstimatorError};
use crate::msg::depth::{DepthFrame, DepthPixels};
use crate::msg::estimate::{Estimate, MaskHint, PerceptionCounters, PerceptionStatus, Stats};

/// A [`Preprocessor`] with the buffers it needs, for one frame size: depth frame in, model input
/// out (shared by the node and `plyfollow estimate`).
pub struct ModelInput {
    /// Boxed: a `Preprocessor` holds its tap tables inline (about 74 KB), too much to move
    /// around on a thread's stack in debug builds.
    pre: Box<Preprocessor>,
    size: (u32, u32),
    scratch: Vec<u16>,
    out: Vec<f32>,
}

impl ModelInput {
    /// Checks `params` against frames of `width × height` and allocates the buffers.
    pub fn new(params: PreprocessParams, width: u32, height: u32) -> Result<ModelInput, PreprocessError> {
        let pre = Box::new(Preprocessor::new(params, width, height)?);
        Ok(ModelInput {
            size: (width, height),
            scratch: vec![0; pre.scratch_len()],
            out: vec![0.0; pre.output_len()],
            pre,
        })
    }

    /// The frame size this is built for.
    pub fn frame_size(&self) -> (u32, u32) {
        self.size
    }

    /// Preprocesses one frame (millimetres, row-major): the model input (metres) and the share of
    /// its pixels that hold a valid depth.
    pub fn run(&mut self, depth_mm: &[u16], mask: &DynamicMask) -> Result<(&[f32], f64), PreprocessError> {
        let (w, h) = self.frame_size();
        let stats = self.pre.run(depth_mm, w, h, mask, &mut self.scratch, &mut self.out)?;
        Ok((&self.out, f64::from(stats.valid_output) / self.out.len() as f64))
    }
}

/// What turns a model input into an estimate: the tract ensemble ([`Estimator`]), or in the
/// virtual-time harness a wrapper around it (fixed timing, injected model faults).
pub trait Model {
    /// One estimate from one preprocessed input.
    fn estimate(&mut self, input: &[f32]) -> Result<EnsembleEstimate, EstimatorError>;
}

impl Model for Estimator {
    fn estimate(&mut self, input: &[f32]) -> Result<EnsembleEstimate, EstimatorError> {
        Estimator::estimate(self, input)
    }
}

/// Why a frame or a mask hint gave nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SkipKind {
    /// Not a valid depth frame (header, size, encoding) or not one of the camera's size.
    Malformed,
    /// Masks are used and none is near enough to the frame.
    NoMask,
    /// The frame was valid but gave no estimate (too little valid depth, a model error, a
    /// non-finite output, a failed publication).
    Failed,
    /// A mask hint that is not valid `MaskHint` JSON.
    BadMask,
}

impl SkipKind {
    /// The kind in words (the start of the status's `last_error`).
    pub fn what(self) -> &'static str {
        match self {
            SkipKind::Malformed => "malformed depth frame",
            SkipKind::NoMask => "no mask hint for the frame",
            SkipKind::Failed => "no estimate for the frame",
            SkipKind::BadMask => "bad mask hint",
        }
    }
}

/// A frame or a hint that gave nothing: its kind and what was wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Skipped {
    /// The kind (counted in [`PerceptionCounters`]).
    pub kind: SkipKind,
    /// What was wrong, naming the frame.
    pub message: String,
}

impl std::fmt::Display for Skipped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.kind.what(), self.message)
    }
}

/// Numbers gathered since the last status.
#[derive(Default)]
struct Window {
    latency_ms: Vec<f64>,
    inference_ms: Vec<f64>,
    preprocess_ms: Vec<f64>,
}

/// The perception node's state machine.
pub struct Perception {
    options: PerceptionOptions,
    model: String,
    members: usize,
    /// Built for the configured frame size, or on the first frame.
    preprocessor: Option<ModelInput>,
    mm: Vec<u16>,
    seq: u64,
    mask: Option<MaskHint>,
    counters: PerceptionCounters,
    last_error: Option<String>,
    window: Window,
    window_start: Instant,
}

impl Perception {
    /// Checks `options` against a model taking `input_shape` (`[1, 1, h, w]`), named `model`
    /// with `members` members; its first status window starts at `now`.
    pub fn new(
        options: PerceptionOptions,
        model: String,
        members: usize,
        input_shape: [usize; 4],
        now: Instant,
    ) -> Result<Perception, PerceptionError> {
        let out_len = options.preprocess.output_width as usize * options.preprocess.output_height as usize;
        if out_len != input_shape[2] * input_shape[3] {
            return Err(PerceptionError::Options(format!(
                "the preprocessing makes {}×{} inputs, the model takes {}×{}",
                options.preprocess.output_width, options.preprocess.output_height, input_shape[3], input_shape[2]
            )));
        }
        if !(0.0..=1.0).contains(&options.min_valid_fraction) || options.status_period.is_zero() {
            return Err(PerceptionError::Options(format!(
                "min_valid_fraction {} must be in [0, 1] and status_period {:?} positive",
                options.min_valid_fraction, options.status_period
            )));
        }
        let preprocessor = match options.frame_size {
            Some((w, h)) => Some(ModelInput::new(options.preprocess.clone(), w, h).map_err(PerceptionError::Preprocess)?),
            None => None,
        };
        Ok(Perception {
            options,
            model,
            members,
            preprocessor,
            mm: Vec::new(),
            seq: 0,
            mask: None,
            counters: PerceptionCounters::default(),
            last_error: None,
            window: Window::default(),
            window_start: now,
        })
    }

    /// The counters so far.
    pub fn counters(&self) -> PerceptionCounters {
        self.counters
    }

    /// The model's name.
    pub fn model(&self) -> &str {
        &self.model
    }

    /// The frames the transport has handed over so far, and how many of them were replaced by
    /// a newer one before the node took them (the one-frame slot lives in the shell).
    pub fn arrived(&mut self, received: u64, dropped_busy: u64) {
        self.counters.received = received;
        self.counters.dropped_busy = dropped_busy;
    }

    fn skip(&mut self, kind: SkipKind, message: String) -> Skipped {
        let c = &mut self.counters;
        match kind {
            SkipKind::Malformed => c.malformed += 1,
            SkipKind::NoMask => c.no_mask += 1,
            SkipKind::Failed => c.failed += 1,
            SkipKind::BadMask => c.bad_masks += 1,
        }
        let s = Skipped { kind, message };
        self.last_error = Some(s.to_string());
        s
    }

    /// A mask hint (`camera/mask` JSON); the newest one is kept.
    pub fn mask(&mut self, bytes: &[u8]) -> Result<(), Skipped> {
        match serde_json::from_slice::<MaskHint>(bytes) {
            Ok(hint) => {
                self.mask = Some(hint);
                self.counters.masks += 1;
                Ok(())
            }
            Err(e) => Err(self.skip(SkipKind::BadMask, e.to_string())),
        }
    }

    /// One depth frame (`camera/depth` bytes) through `model`; `now` tells the time (called
    /// before preprocessing and after it). The estimate is the node's to publish: then
    /// [`Perception::published`], or [`Perception::publish_failed`].
    pub fn frame(&mut self, bytes: &[u8], model: &mut impl Model, now: impl FnMut() -> Instant) -> Result<Estimate, Skipped> {
        self.estimate_frame(bytes, model, now)
            .map_err(|(kind, message)| self.skip(kind, message))
    }

    fn estimate_frame(
        &mut self,
        bytes: &[u8],
        model: &mut impl Model,
        mut now: impl FnMut() -> Instant,
    ) -> Result<Estimate, (SkipKind, String)> {
        let frame = DepthFrame::decode(bytes).map_err(|e| (SkipKind::Malformed, e.to_string()))?;
        let size = (frame.width, frame.height);
        match self.options.frame_size {
            Some(expected) if expected != size => {
                return Err((
                    SkipKind::Malformed,
                    format!(
                        "frame {} is {}×{}, the camera is configured for {}×{}",
                        frame.seq, size.0, size.1, expected.0, expected.1
                    ),
                ));
            }
            Some(_) => {}
            None => {
                info!("perception: frame size {}×{} taken from frame {}", size.0, size.1, frame.seq);
                self.options.frame_size = Some(size);
            }
        }
        let started = now();
        if self.preprocessor.is_none() {
            let p = ModelInput::new(self.options.preprocess.clone(), size.0, size.1)
                .map_err(|e| (SkipKind::Malformed, format!("frame {}: {e}", frame.seq)))?;
            self.preprocessor = Some(p);
        }
        let mask = if self.options.use_mask {
            match &self.mask {
                Some(h) if h.frame_seq.abs_diff(frame.seq) <= self.options.mask_max_age_frames => h.mask.clone(),
                Some(h) => {
                    return Err((
                        SkipKind::NoMask,
                        format!(
                            "frame {}: the newest mask hint is for frame {} (at most {} frames apart allowed)",
                            frame.seq, h.frame_seq, self.options.mask_max_age_frames
                        ),
                    ));
                }
                None => return Err((SkipKind::NoMask, format!("frame {}: no mask hint received yet", frame.seq))),
            }
        } else {
            DynamicMask::None
        };
        let depth: &[u16] = match &frame.pixels {
            DepthPixels::Millimetres(p) => p,
            DepthPixels::Metres(p) => {
                self.mm.clear();
                self.mm.extend(p.iter().map(|&m| {
                    // NaN and negative → 0 (no reading); beyond 65.535 m saturates (outside any window).
                    if m.is_finite() && m > 0.0 {
                        (m * 1000.0).round().min(65535.0) as u16
                    } else {
                        0
                    }
                }));
                &self.mm
            }
        };
        let Some(pre) = self.preprocessor.as_mut() else {
            return Err((SkipKind::Failed, "no preprocessor".into()));
        };
        let (input, valid_fraction) = pre
            .run(depth, &mask)
            .map_err(|e| (SkipKind::Failed, format!("frame {}: {e}", frame.seq)))?;
        if valid_fraction < self.options.min_valid_fraction {
            return Err((
                SkipKind::Failed,
                format!(
                    "frame {}: only {:.1} % of the model input is valid depth (at least {:.1} % needed)",
                    frame.seq,
                    100.0 * valid_fraction,
                    100.0 * self.options.min_valid_fraction
                ),
            ));
        }
        let preprocess_us = now().micros.saturating_sub(started.micros);
        let est = model
            .estimate(input)
            .map_err(|e| (SkipKind::Failed, format!("frame {}: {}", frame.seq, crate::error_report(&e))))?;
        // The tract ensemble refuses a non-finite member output itself; this holds for any
        // model (and for the mean and spread of finite but huge members).
        let finite = est
            .value
            .to_array()
            .iter()
            .chain(est.spread.to_array().iter())
            .all(|v| v.is_finite());
        if !finite {
            return Err((
                SkipKind::Failed,
                format!(
                    "frame {}: the model's estimate is not finite ({:?}, spread {:?})",
                    frame.seq, est.value, est.spread
                ),
            ));
        }
        Ok(Estimate {
            seq: self.seq,
            frame_seq: frame.seq,
            captured_stamp_us: frame.stamp_us,
            value: est.value,
            spread: est.spread,
            members: est.members,
            preprocess_us,
            inference_us: est.inference_us,
            valid_fraction,
        })
    }

    /// `estimate` (from [`Perception::frame`]) was published at `wall_us` (UNIX µs).
    pub fn published(&mut self, estimate: &Estimate, wall_us: u64) {
        self.seq = self.seq.max(estimate.seq + 1);
        self.counters.estimated += 1;
        let w = &mut self.window;
        w.latency_ms.push(wall_us.saturating_sub(estimate.captured_stamp_us) as f64 / 1e3);
        w.inference_ms.push(estimate.inference_us as f64 / 1e3);
        w.preprocess_ms.push(estimate.preprocess_us as f64 / 1e3);
    }

    /// The estimate of frame `frame_seq` could not be published.
    pub fn publish_failed(&mut self, frame_seq: u64, why: String) -> Skipped {
        self.skip(SkipKind::Failed, format!("frame {frame_seq}: publishing the estimate: {why}"))
    }

    /// When the next status is due.
    pub fn status_due(&self) -> Instant {
        self.window_start + Duration::from_micros(self.options.status_period.as_micros() as u64)
    }

    /// The status of the window ending `now` (at UNIX µs `wall_us`); the next window starts.
    pub fn status(&mut self, now: Instant, wall_us: u64) -> PerceptionStatus {
        let elapsed = now.micros.saturating_sub(self.window_start.micros) as f64 * 1e-6;
        let w = &mut self.window;
        let status = PerceptionStatus {
            stamp_us: wall_us,
            model: self.model.clone(),
            members: self.members,
            rate_hz: if elapsed > 0.0 { w.latency_ms.len() as f64 / elapsed } else { 0.0 },
            latency_ms: Stats::of(&mut w.latency_ms),
            inference_ms: Stats::of(&mut w.inference_ms),
            preprocess_ms: Stats::of(&mut w.preprocess_ms),
            counters: self.counters,
            last_error: self.last_error.clone(),
        };
        // Keep the buffers' capacity for the next window.
        w.latency_ms.clear();
        w.inference_ms.clear();
        w.preprocess_ms.clear();
        self.window_start = now;
        status
    }
}
