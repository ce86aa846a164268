//! The truth stand-in for perception: **a test stand-in, not a model.** It subscribes the
//! simulator's `sim/truth` and publishes it on `perception/estimate` after a configurable delay,
//! with Gaussian noise, so the closed loop can run before a trained model exists (and so tests
//! can separate the control loop's behaviour from a model's errors). Its `perception/status`
//! names it as the stand-in.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use plyfollow_core::{Deformation, PerAxis};
use plyfollow_io::clock::wall_us;
use plyfollow_io::{Estimate, Keys, PerceptionCounters, PerceptionStatus, SimTruth, Stats};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use thiserror::Error;
use tracing::warn;

/// The model name the stand-in reports on `perception/status`.
pub const STAND_IN_NAME: &str = "TRUTH STAND-IN (the simulator's true state + noise; not a model)";

/// How the stand-in distorts the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthOptions {
    /// Added between the truth's publication (exposure + the camera's delay) and the estimate's,
    /// like inference time.
    pub delay: Duration,
    /// Standard deviation of the noise on x, y, z, metres.
    pub noise_m: f64,
    /// Standard deviation of the noise on ry, rz, radians.
    pub noise_rad: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for TruthOptions {
    fn default() -> Self {
        TruthOptions {
            delay: Duration::from_millis(20),
            noise_m: 0.002,
            noise_rad: 0.3f64.to_radians(),
            seed: 1,
        }
    }
}

/// Why the stand-in could not start.
#[derive(Debug, Error)]
pub enum TruthError {
    /// A Zenoh declaration failed.
    #[error("truth stand-in: zenoh: declaring {what}")]
    Declare {
        /// What was declared.
        what: &'static str,
        /// Zenoh's error.
        source: zenoh::Error,
    },
    /// The options are unusable.
    #[error("truth stand-in: {0}")]
    Options(String),
}

/// The stand-in's logic, without I/O: the truth at exposure in, a noisy estimate out (the shell
/// publishes it `delay` later). Same seed, same estimates.
pub struct TruthModel {
    options: TruthOptions,
    rng: ChaCha8Rng,
    lin: Normal<f64>,
    ang: Normal<f64>,
    seq: u64,
}

impl TruthModel {
    /// A model with `options` (the noise must be finite and zero or more).
    pub fn new(options: TruthOptions) -> Result<TruthModel, TruthError> {
        if !(options.noise_m.is_finite() && options.noise_m >= 0.0 && options.noise_rad.is_finite() && options.noise_rad >= 0.0) {
            return Err(TruthError::Options(format!(
                "noise {} m / {} rad must be finite and zero or more",
                options.noise_m, options.noise_rad
            )));
        }
        let normal = |sigma: f64| Normal::new(0.0, sigma.max(f64::MIN_POSITIVE)).map_err(|e| TruthError::Options(e.to_string()));
        Ok(TruthModel {
            lin: normal(options.noise_m)?,
            ang: normal(options.noise_rad)?,
            rng: ChaCha8Rng::seed_from_u64(options.seed),
            seq: 0,
            options,
        })
    }

    /// The options.
    pub fn options(&self) -> &TruthOptions {
        &self.options
    }

    /// The estimate of the frame whose truth is `truth`.
    pub fn estimate(&mut self, truth: &SimTruth) -> Estimate {
        let o = self.options;
        let d = truth.deformation;
        let rng = &mut self.rng;
        let mut noisy = |v: f64, n: &Normal<f64>, sigma: f64| if sigma > 0.0 { v + n.sample(rng) } else { v };
        let value = Deformation::new(
            noisy(d.x, &self.lin, o.noise_m),
            noisy(d.y, &self.lin, o.noise_m),
            noisy(d.z, &self.lin, o.noise_m),
            noisy(d.ry, &self.ang, o.noise_rad),
            noisy(d.rz, &self.ang, o.noise_rad),
        );
        let est = Estimate {
            seq: self.seq,
            frame_seq: truth.frame_seq,
            captured_stamp_us: truth.stamp_us,
            value,
            spread: PerAxis::split(o.noise_m, o.noise_rad),
            members: Vec::new(),
            preprocess_us: 0,
            inference_us: o.delay.as_micros() as u64,
            valid_fraction: 1.0,
        };
        self.seq += 1;
        est
    }
}

/// The running stand-in.
pub struct TruthEstimator {
    task: tokio::task::JoinHandle<()>,
    published: Arc<AtomicU64>,
}

impl TruthEstimator {
    /// Starts it on `session` (its own participant) for the cell `keys`.
    pub async fn start(session: &zenoh::Session, keys: &Keys, options: TruthOptions) -> Result<TruthEstimator, TruthError> {
        let mut model = TruthModel::new(options)?;
        let declare = |what: &'static str| move |source: zenoh::Error| TruthError::Declare { what, source };
        let sub = session.declare_subscriber(keys.sim_truth()).await.map_err(declare("sim/truth"))?;
        let est_pub = session
            .declare_publisher(keys.perception_estimate())
            .encoding("application/json")
            .express(true)
            .await
            .map_err(declare("perception/estimate"))?;
        let status_pub = session
            .declare_publisher(keys.perception_status())
            .encoding("application/json")
            .await
            .map_err(declare("perception/status"))?;
        let token = session
            .liveliness()
            .declare_token(keys.alive("perception"))
            .await
            .map_err(declare("liveliness"))?;
        let published = Arc::new(AtomicU64::new(0));
        let count = published.clone();
        let task = tokio::spawn(async move {
            let _token = token;
            let mut counters = PerceptionCounters::default();
            let mut latencies: Vec<f64> = Vec::new();
            let mut status_at = tokio::time::Instant::now() + Duration::from_secs(1);
            let mut window_start = wall_us();
            loop {
                let sample = tokio::select! {
                    s = sub.recv_async() => match s { Ok(s) => s, Err(_) => break },
                    _ = tokio::time::sleep_until(status_at) => {
                        status_at += Duration::from_secs(1);
                        let now = wall_us();
                        let status = PerceptionStatus {
                            stamp_us: now,
                            model: STAND_IN_NAME.to_owned(),
                            members: 0,
                            rate_hz: latencies.len() as f64 / ((now - window_start) as f64 * 1e-6).max(1e-3),
                            latency_ms: Stats::of(&mut latencies),
                            inference_ms: Stats::default(),
                            preprocess_ms: Stats::default(),
                            counters,
                            last_error: None,
                        };
                        latencies.clear();
                        window_start = now;
                        if let Ok(j) = serde_json::to_vec(&status) { let _ = status_pub.put(j).await; }
                        continue;
                    }
                };
                counters.received += 1;
                let truth: SimTruth = match serde_json::from_slice(&sample.payload().to_bytes()) {
                    Ok(t) => t,
                    Err(e) => {
                        counters.malformed += 1;
                        warn!(error = %e, "truth stand-in: sim/truth is not a SimTruth");
                        continue;
                    }
                };
                tokio::time::sleep(options.delay).await;
                let est = model.estimate(&truth);
                match serde_json::to_vec(&est) {
                    Ok(j) => {
                        if est_pub.put(j).await.is_ok() {
                            counters.estimated += 1;
                            count.fetch_add(1, Ordering::Relaxed);
                            latencies.push(wall_us().saturating_sub(truth.stamp_us) as f64 * 1e-3);
                        }
                    }
                    Err(_) => counters.failed += 1,
                }
            }
        });
        Ok(TruthEstimator { task, published })
    }

    /// Estimates published so far.
    pub fn published(&self) -> u64 {
        self.published.load(Ordering::Relaxed)
    }

    /// Stops it; returns the estimates published.
    pub fn stop(self) -> u64 {
        self.task.abort();
        self.published()
    }
}
