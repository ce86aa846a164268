//! The recording format: which MCAP channel, schema and message encoding each key of a cell is
//! written with, and the conversions of depth frames to and from `foxglove.RawImage`
//! (docs/design.md §8.4). The recorder, the replay and the live view all take their channels
//! from here.

use foxglove::{Decode, Encode};
use serde_json::{Map, Value, json};

use crate::msg::depth::{DepthFrame, DepthPixels, FrameError};

/// The MCAP profile of plyfollow's recordings (the header's `profile` field).
pub const PROFILE: &str = "plyfollow";
/// The name of the metadata record that describes a recording.
pub const METADATA_NAME: &str = "plyfollow";
/// The key tail of depth frames.
pub const DEPTH_TAIL: &str = crate::keys::tail::CAMERA_DEPTH;

/// How a key's messages are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChannelKind {
    /// `camera/depth`: `foxglove.RawImage` (protobuf); the frame's sequence number is the MCAP
    /// message's `sequence`.
    DepthImage,
    /// Everything else: the JSON payload as published, with a JSON Schema.
    Json,
}

/// The channel kind of a key tail (the key without `plyfollow/<cell>/`).
pub fn channel_kind(tail: &str) -> ChannelKind {
    if tail == DEPTH_TAIL {
        ChannelKind::DepthImage
    } else {
        ChannelKind::Json
    }
}

/// The MCAP topic of a key tail: `/` and the tail (`/camera/depth`, `/robot/state`), as Foxglove
/// and ROS 2 name topics.
pub fn topic_of(tail: &str) -> String {
    format!("/{tail}")
}

/// The key tail of an MCAP topic (`None` if it is not one of ours).
pub fn tail_of(topic: &str) -> Option<&str> {
    topic.strip_prefix('/').filter(|t| !t.is_empty())
}

/// The `foxglove.RawImage` schema (name, encoding, data) and the message encoding.
pub fn raw_image_schema() -> (String, String, Vec<u8>, String) {
    let s = foxglove::schemas::RawImage::get_schema().unwrap_or_else(|| foxglove::Schema::new("foxglove.RawImage", "protobuf", Vec::new()));
    (
        s.name,
        s.encoding,
        s.data.into_owned(),
        foxglove::schemas::RawImage::get_message_encoding(),
    )
}

/// Why bytes are not a recorded depth image.
#[derive(Debug, thiserror::Error)]
pub enum ImageCodecError {
    /// The published bytes are not a depth frame.
    #[error("not a depth frame")]
    Frame(#[source] FrameError),
    /// The recorded bytes are not a `foxglove.RawImage`.
    #[error("not a foxglove.RawImage")]
    Decode(#[source] <foxglove::schemas::RawImage as Decode>::Error),
    /// A RawImage that is not a depth frame plyfollow writes.
    #[error("RawImage {width}×{height} {encoding:?} with {bytes} bytes is not a 16UC1 or 32FC1 depth frame")]
    NotDepth {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Encoding.
        encoding: String,
        /// Data bytes.
        bytes: usize,
    },
}

/// The `foxglove.RawImage` protobuf bytes of a published depth frame, and the frame's sequence
/// number (as a `u32`: the MCAP message header's width).
pub fn depth_to_raw_image(frame_bytes: &[u8]) -> Result<(Vec<u8>, u32), ImageCodecError> {
    let frame = crate::msg::depth::FrameHeader::read(frame_bytes).map_err(ImageCodecError::Frame)?;
    let (encoding, bpp) = if frame.encoding == 1 { ("16UC1", 2) } else { ("32FC1", 4) };
    // The pixels are the frame's own bytes after its header: little endian, row-major, as
    // RawImage's 16UC1 / 32FC1 are.
    let data = &frame_bytes[crate::msg::depth::HEADER_LEN..];
    let image = foxglove::schemas::RawImage {
        timestamp: Some(timestamp_of_us(frame.stamp_us)),
        frame_id: "camera".to_owned(),
        width: frame.width,
        height: frame.height,
        encoding: encoding.to_owned(),
        step: frame.width * bpp,
        data: foxglove::bytes::Bytes::copy_from_slice(data),
    };
    let mut out = Vec::with_capacity(data.len() + 64);
    image.encode(&mut out).map_err(|_| ImageCodecError::NotDepth {
        width: frame.width,
        height: frame.height,
        encoding: encoding.to_owned(),
        bytes: data.len(),
    })?;
    Ok((out, frame.seq as u32))
}

/// The depth frame (as published on `camera/depth`) of recorded `foxglove.RawImage` bytes, with
/// sequence number `seq`.
pub fn raw_image_to_depth(bytes: &[u8], seq: u64) -> Result<DepthFrame, ImageCodecError> {
    let image = foxglove::schemas::RawImage::decode(bytes).map_err(ImageCodecError::Decode)?;
    let not_depth = || ImageCodecError::NotDepth {
        width: image.width,
        height: image.height,
        encoding: image.encoding.clone(),
        bytes: image.data.len(),
    };
    let n = image.width as usize * image.height as usize;
    let pixels = match image.encoding.as_str() {
        "16UC1" if image.step == image.width * 2 && image.data.len() == 2 * n => {
            DepthPixels::Millimetres(image.data.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect())
        }
        "32FC1" if image.step == image.width * 4 && image.data.len() == 4 * n => DepthPixels::Metres(
            image
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        ),
        _ => return Err(not_depth()),
    };
    let stamp_us = image.timestamp.map_or(0, us_of_timestamp);
    Ok(DepthFrame {
        seq,
        stamp_us,
        width: image.width,
        height: image.height,
        pixels,
    })
}

fn timestamp_of_us(us: u64) -> foxglove::schemas::Timestamp {
    let sec = (us / 1_000_000).min(u64::from(u32::MAX)) as u32;
    foxglove::schemas::Timestamp::new(sec, ((us % 1_000_000) * 1000) as u32)
}

fn us_of_timestamp(t: foxglove::schemas::Timestamp) -> u64 {
    u64::from(t.sec()) * 1_000_000 + u64::from(t.nsec()) / 1000
}

/// The JSON Schema of a JSON channel, inferred from its first message: every field's JSON type,
/// recursively (arrays by their first element). It describes what the channel carries for a
/// viewer (field names for plots); it does not constrain it (no `required`, additional
/// properties allowed), so later messages with other optional fields still match.
pub fn json_schema_of(title: &str, first: &Value) -> Value {
    let mut s = infer(first);
    if let Value::Object(m) = &mut s {
        m.insert("$schema".into(), json!("https://json-schema.org/draft/2020-12/schema"));
        m.insert("title".into(), json!(title));
    }
    s
}

fn infer(v: &Value) -> Value {
    match v {
        // A null says nothing about the type a later message has there.
        Value::Null => json!({}),
        Value::Bool(_) => json!({"type": "boolean"}),
        Value::Number(n) if n.is_i64() || n.is_u64() => json!({"type": "integer"}),
        Value::Number(_) => json!({"type": "number"}),
        Value::String(_) => json!({"type": "string"}),
        Value::Array(a) => match a.first() {
            Some(x) => json!({"type": "array", "items": infer(x)}),
            None => json!({"type": "array"}),
        },
        Value::Object(o) => {
            let props: Map<String, Value> = o.iter().map(|(k, v)| (k.clone(), infer(v))).collect();
            json!({"type": "object", "properties": props})
        }
    }
}

/// The message type a key tail carries (the schema's title), from docs/design.md §4.1.
pub fn message_type(tail: &str) -> &'static str {
    use crate::keys::tail as t;
    match tail {
        t::CAMERA_MASK => "plyfollow.MaskHint",
        t::CAMERA_STATUS => "plyfollow.CameraStatus",
        t::PERCEPTION_ESTIMATE => "plyfollow.Estimate",
        t::PERCEPTION_STATUS => "plyfollow.PerceptionStatus",
        t::ROBOT_STATE => "plyfollow.RobotState",
        t::CONTROL_COMMAND => "plyfollow.TwistCommand",
        t::CONTROL_STATUS => "plyfollow.ControlStatus",
        t::CONTROL_OPERATOR => "plyfollow.OperatorCommand",
        t::SIM_TRUTH => "plyfollow.SimTruth",
        t::SIM_FAULT => "plyfollow.SimFault",
        t::SIM_UNLOCK => "plyfollow.SimUnlock",
        _ => "plyfollow.Json",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_frames_survive_the_raw_image_round_trip() {
        for pixels in [
            DepthPixels::Millimetres(vec![0, 700, 65535, 1, 2, 3]),
            DepthPixels::Metres(vec![0.5, f32::NAN, 2.0, -0.0, 1e-3, 3.0]),
        ] {
            let f = DepthFrame {
                seq: 41,
                stamp_us: 1_765_000_000_123_456,
                width: 3,
                height: 2,
                pixels,
            };
            let (bytes, seq) = depth_to_raw_image(&f.encode().unwrap()).unwrap();
            assert_eq!(seq, 41);
            let back = raw_image_to_depth(&bytes, 41).unwrap();
            assert_eq!(back.encode().unwrap(), f.encode().unwrap());
        }
        assert!(matches!(raw_image_to_depth(b"\xff\xff", 0), Err(ImageCodecError::Decode(_))));
    }

    #[test]
    fn schemas_name_every_field_with_its_json_type() {
        let v = json!({"seq": 3, "value": {"x": 0.5}, "members": [{"x": 1.0}], "last_error": null, "ok": true, "mode": "following"});
        let s = json_schema_of("plyfollow.Estimate", &v);
        assert_eq!(s["title"], "plyfollow.Estimate");
        let p = &s["properties"];
        assert_eq!(p["seq"]["type"], "integer");
        assert_eq!(p["value"]["properties"]["x"]["type"], "number");
        assert_eq!(p["members"]["items"]["properties"]["x"]["type"], "number");
        assert_eq!(p["last_error"], json!({}));
        assert_eq!(
            (p["ok"]["type"].as_str(), p["mode"]["type"].as_str()),
            (Some("boolean"), Some("string"))
        );
    }
}
