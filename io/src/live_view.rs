//! The live view: a Foxglove WebSocket server relaying a cell (`plyfollow monitor --foxglove`).
//!
//! Every key of the cell becomes a channel, with the recording's encodings
//! ([`crate::record::format`]): `camera/depth` as `foxglove.RawImage`, the JSON messages as they
//! are with their inferred JSON Schema. One derived channel, `/view/deformation`, puts each
//! estimate beside the reference (from `control/status`) and the configured envelope, so one
//! plot shows all three.
//!
//! It is read-only: the server advertises no capability (no client publishing, no services, no
//! parameters), so nothing a viewer sends reaches the cell, and its Zenoh session only
//! subscribes.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use foxglove::{Context, PartialMetadata, RawChannel, Schema, WebSocketServer, WebSocketServerHandle};
use plyfollow_core::{Deformation, Envelope};
use serde::Serialize;
use thiserror::Error;
use tracing::info;

use crate::keys::Keys;
use crate::msg::control::ControlStatus;
use crate::msg::estimate::Estimate;
use crate::record::format::{self, ChannelKind};
use crate::util::lock;

/// The derived channel's topic.
pub const DEFORMATION_TOPIC: &str = "/view/deformation";

/// A live view that could not start.
#[derive(Debug, Error)]
pub enum LiveViewError {
    /// The WebSocket server could not bind or start.
    #[error("the Foxglove WebSocket server on {addr}")]
    Server {
        /// The address.
        addr: String,
        /// Foxglove's error.
        source: foxglove::FoxgloveError,
    },
    /// A Zenoh declaration failed.
    #[error("zenoh: subscribing to {key}")]
    Subscribe {
        /// The key expression.
        key: String,
        /// Zenoh's error.
        source: zenoh::Error,
    },
}

/// `/view/deformation`: an estimate, the reference and the envelope.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct DeformationView {
    /// The estimate's capture stamp, UNIX µs.
    pub captured_stamp_us: u64,
    /// The estimate.
    pub estimate: Deformation,
    /// The core's reference (the last `control/status`'s, else the configuration's).
    pub reference: Deformation,
    /// The envelope's lower corner.
    pub envelope_min: Deformation,
    /// The envelope's upper corner.
    pub envelope_max: Deformation,
}

struct Relay {
    ctx: Arc<Context>,
    channels: Mutex<HashMap<String, Arc<RawChannel>>>,
    reference: Mutex<Deformation>,
    envelope: Envelope,
    raw_image: (String, String, Vec<u8>, String),
}

impl Relay {
    fn channel(&self, topic: &str, schema: Schema, encoding: &str) -> Option<Arc<RawChannel>> {
        let mut map = lock(&self.channels);
        if let Some(c) = map.get(topic) {
            return Some(c.clone());
        }
        let c = self
            .ctx
            .channel_builder(topic)
            .message_encoding(encoding)
            .schema(schema)
            .build_raw()
            .ok()?;
        map.insert(topic.to_owned(), c.clone());
        Some(c)
    }

    fn relay(&self, tail: &str, payload: &[u8], log_ns: u64) {
        let meta = PartialMetadata::with_log_time(log_ns);
        match format::channel_kind(tail) {
            ChannelKind::DepthImage => {
                let topic = format::topic_of(tail);
                let known = lock(&self.channels).get(&topic).cloned();
                let chan = known.or_else(|| {
                    let (name, enc, data, msg_enc) = &self.raw_image;
                    self.channel(&topic, Schema::new(name.clone(), enc.clone(), data.clone()), msg_enc)
                });
                // The conversion copies the frame: only for a viewer that is subscribed.
                if let Some(c) = chan.filter(|c| c.has_sinks())
                    && let Ok((bytes, _)) = format::depth_to_raw_image(payload)
                {
                    c.log_with_meta(&bytes, meta);
                }
            }
            ChannelKind::Json => {
                let topic = format::topic_of(tail);
                let known = lock(&self.channels).get(&topic).cloned();
                let chan = match known {
                    Some(c) => Some(c),
                    None => {
                        let first: serde_json::Value = serde_json::from_slice(payload).unwrap_or(serde_json::Value::Null);
                        let title = format::message_type(tail);
                        let schema = serde_json::to_vec(&format::json_schema_of(title, &first)).unwrap_or_default();
                        self.channel(&topic, Schema::new(title, "jsonschema", schema), "json")
                    }
                };
                if let Some(c) = chan {
                    c.log_with_meta(payload, meta);
                }
                self.derive(tail, payload, log_ns);
            }
        }
    }

    fn derive(&self, tail: &str, payload: &[u8], log_ns: u64) {
        match tail {
            crate::keys::tail::CONTROL_STATUS => {
                if let Ok(s) = serde_json::from_slice::<ControlStatus>(payload) {
                    *lock(&self.reference) = s.reference;
                }
            }
            crate::keys::tail::PERCEPTION_ESTIMATE => {
                let Ok(e) = serde_json::from_slice::<Estimate>(payload) else {
                    return;
                };
                let view = DeformationView {
                    captured_stamp_us: e.captured_stamp_us,
                    estimate: e.value,
                    reference: *lock(&self.reference),
                    envelope_min: self.envelope.min,
                    envelope_max: self.envelope.max,
                };
                let Ok(bytes) = serde_json::to_vec(&view) else { return };
                let first = serde_json::to_value(view).unwrap_or(serde_json::Value::Null);
                let schema = serde_json::to_vec(&format::json_schema_of("plyfollow.DeformationView", &first)).unwrap_or_default();
                if let Some(c) = self.channel(
                    DEFORMATION_TOPIC,
                    Schema::new("plyfollow.DeformationView", "jsonschema", schema),
                    "json",
                ) {
                    c.log_with_meta(&bytes, PartialMetadata::with_log_time(log_ns));
                }
            }
            _ => {}
        }
    }
}

/// A running live view.
pub struct LiveView {
    server: Option<WebSocketServerHandle>,
    _sub: zenoh::pubsub::Subscriber<()>,
    _relay: Arc<Relay>,
}

impl LiveView {
    /// Serves the cell `keys` (seen on `session`) to Foxglove on `host:port` (port 0: any free
    /// port); `reference` and `envelope` are the configuration's, for the derived channel.
    pub async fn start(
        session: &zenoh::Session,
        keys: &Keys,
        host: &str,
        port: u16,
        reference: Deformation,
        envelope: Envelope,
    ) -> Result<LiveView, LiveViewError> {
        let ctx = Context::new();
        let server = WebSocketServer::new()
            .name(format!("plyfollow {}", keys.prefix()))
            .bind(host, port)
            .context(&ctx)
            .start()
            .await
            .map_err(|source| LiveViewError::Server {
                addr: format!("{host}:{port}"),
                source,
            })?;
        let relay = Arc::new(Relay {
            ctx,
            channels: Mutex::new(HashMap::new()),
            reference: Mutex::new(reference),
            envelope,
            raw_image: format::raw_image_schema(),
        });
        let r = relay.clone();
        let prefix = format!("{}/", keys.prefix());
        let key = format!("{}/**", keys.prefix());
        let sub = session
            .declare_subscriber(key.as_str())
            .callback(move |sample| {
                let Some(tail) = sample.key_expr().as_str().strip_prefix(prefix.as_str()) else {
                    return;
                };
                let bytes = sample.payload().to_bytes();
                r.relay(tail, &bytes, crate::clock::wall_us() * 1000);
            })
            .await
            .map_err(|source| LiveViewError::Subscribe { key: key.clone(), source })?;
        info!(
            port = server.port(),
            "live view: Foxglove WebSocket on {host}:{} relays {key}",
            server.port()
        );
        Ok(LiveView {
            server: Some(server),
            _sub: sub,
            _relay: relay,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.server.as_ref().map_or(0, WebSocketServerHandle::port)
    }

    /// Stops the server (its clients are disconnected) and the subscription.
    pub async fn stop(mut self) {
        if let Some(s) = self.server.take() {
            s.stop().wait().await;
        }
    }
}
