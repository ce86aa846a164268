//! The camera source: a ROS 2 depth camera driver's `sensor_msgs/msg/Image` topic in (over
//! Zenoh, in either key form, [`crate::ros::topic`]), `camera/depth` and `camera/status` out.
//!
//! Each image is decoded, checked and converted in the Zenoh callback (one pass over the pixels,
//! well under a millisecond for 512×512) by the sans-IO [`CameraSource`]; a refused message is
//! counted by kind and logged at most once a second per kind, never published. A status thread
//! publishes `camera/status` at the configured rate.

mod machine;

pub use machine::{CameraSource, Refused, SourceRules};

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use thiserror::Error;
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::bytes::Encoding;

use crate::clock::wall_us;
use crate::keys::Keys;
use crate::msg::camera::{CameraCounters, CameraStatus, RejectKind};
use crate::msg::depth::DEPTH_FRAME_ENCODING;
use crate::msg::estimate::Stats;
use crate::util::{RateLimit, lock};

/// Options of the camera source.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraOptions {
    /// The Zenoh key expression of the image topic.
    pub image_key: String,
    /// The Zenoh key expression of the camera_info topic.
    pub camera_info_key: String,
    /// What is checked.
    pub rules: SourceRules,
    /// How often `camera/status` is published.
    pub status_period: Duration,
}

/// Why the source could not start.
#[derive(Debug, Error)]
pub enum CameraError {
    /// A Zenoh declaration failed.
    #[error("zenoh: declaring {what}")]
    Declare {
        /// What was declared.
        what: String,
        /// Zenoh's error.
        source: zenoh::Error,
    },
    /// The status thread could not be started.
    #[error("starting the camera status thread")]
    Thread(#[source] std::io::Error),
}

struct Shared {
    machine: Mutex<CameraSource>,
    limits: Mutex<HashMap<RejectKind, RateLimit>>,
    /// Capture → republication ages of the frames since the last status, ms.
    ages: Mutex<Vec<f64>>,
    last_error: Mutex<Option<String>>,
    stop: AtomicBool,
}

impl Shared {
    fn refused(&self, r: &Refused, what: &str) {
        *lock(&self.last_error) = Some(format!("{what}: {}", r.detail));
        if let Some(suppressed) = lock(&self.limits).entry(r.kind).or_default().due() {
            warn!(kind = ?r.kind, suppressed, "camera: {what} refused: {}", r.detail);
        }
    }
}

/// A running camera source. Dropping it (or [`CameraNode::stop`]) undeclares everything.
pub struct CameraNode {
    shared: Arc<Shared>,
    status: Option<JoinHandle<()>>,
    _image_sub: zenoh::pubsub::Subscriber<()>,
    _info_sub: zenoh::pubsub::Subscriber<()>,
}

impl CameraNode {
    /// Starts the source on `session` for the cell `keys`.
    pub async fn start(session: &zenoh::Session, keys: &Keys, options: CameraOptions) -> Result<CameraNode, CameraError> {
        let declare_err = |what: &str| {
            let what = what.to_owned();
            move |source: zenoh::Error| CameraError::Declare {
                what: what.clone(),
                source,
            }
        };
        let shared = Arc::new(Shared {
            machine: Mutex::new(CameraSource::new(options.rules.clone())),
            limits: Mutex::new(HashMap::new()),
            ages: Mutex::new(Vec::new()),
            last_error: Mutex::new(None),
            stop: AtomicBool::new(false),
        });
        let depth = session
            .declare_publisher(keys.camera_depth())
            .encoding(Encoding::from(DEPTH_FRAME_ENCODING))
            .express(true)
            .await
            .map_err(declare_err("the camera/depth publisher"))?;
        let status = session
            .declare_publisher(keys.camera_status())
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(declare_err("the camera/status publisher"))?;
        let cb = shared.clone();
        let image_sub = session
            .declare_subscriber(options.image_key.as_str())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let now = wall_us();
                let result = lock(&cb.machine).on_image(&bytes, now);
                match result {
                    Ok(frame) => match frame.encode() {
                        Ok(out) => {
                            if let Err(e) = depth.put(out).wait() {
                                *lock(&cb.last_error) = Some(format!("publishing camera/depth: {e}"));
                            }
                            lock(&cb.ages).push(now.saturating_sub(frame.stamp_us) as f64 * 1e-3);
                        }
                        Err(e) => *lock(&cb.last_error) = Some(format!("encoding a frame: {e}")),
                    },
                    Err(r) => cb.refused(&r, "image"),
                }
            })
            .await
            .map_err(declare_err(&format!("the image subscriber on {}", options.image_key)))?;
        let cb = shared.clone();
        let info_sub = session
            .declare_subscriber(options.camera_info_key.as_str())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let result = lock(&cb.machine).on_camera_info(&bytes);
                match result {
                    Ok(()) => {}
                    Err(r) => cb.refused(&r, "camera_info"),
                }
            })
            .await
            .map_err(declare_err(&format!("the camera_info subscriber on {}", options.camera_info_key)))?;
        info!(
            image = options.image_key,
            camera_info = options.camera_info_key,
            "camera source: republishing on {}",
            keys.camera_depth()
        );
        let st = shared.clone();
        let (period, image_key) = (options.status_period, options.image_key.clone());
        let handle = std::thread::Builder::new()
            .name("camera-status".into())
            .spawn(move || {
                let mut last_published = 0;
                while !st.stop.load(Ordering::SeqCst) {
                    std::thread::sleep(period);
                    let (counters, info_ok) = {
                        let m = lock(&st.machine);
                        (m.counters(), m.camera_info_ok())
                    };
                    let mut ages = std::mem::take(&mut *lock(&st.ages));
                    let msg = CameraStatus {
                        stamp_us: wall_us(),
                        image_key: image_key.clone(),
                        rate_hz: (counters.published - last_published) as f64 / period.as_secs_f64(),
                        age_ms: Stats::of(&mut ages),
                        camera_info_ok: info_ok,
                        counters,
                        last_error: lock(&st.last_error).clone(),
                    };
                    last_published = counters.published;
                    match serde_json::to_vec(&msg) {
                        Ok(b) => {
                            let _ = status.put(b).wait();
                        }
                        Err(e) => warn!("camera: encoding the status: {e}"),
                    }
                }
            })
            .map_err(CameraError::Thread)?;
        Ok(CameraNode {
            shared,
            status: Some(handle),
            _image_sub: image_sub,
            _info_sub: info_sub,
        })
    }

    /// The counters so far.
    pub fn counters(&self) -> CameraCounters {
        lock(&self.shared.machine).counters()
    }

    /// Stops the source and returns its final counters.
    pub fn stop(mut self) -> CameraCounters {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.status.take()
            && h.join().is_err()
        {
            warn!("camera: the status thread panicked");
        }
        self.counters()
    }
}

impl Drop for CameraNode {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
    }
}
