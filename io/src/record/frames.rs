//! The depth frames of an MCAP file, whoever wrote it: plyfollow's recordings
//! (`foxglove.RawImage` on `/camera/depth`) and ROS 2 bags (`sensor_msgs/msg/Image` in CDR, as
//! `ros2 bag record` writes them).

use thiserror::Error;

use super::format;
use super::reader::{McapFile, Msg, ReadEnd, ReadError};
use crate::msg::depth::DepthFrame;
use crate::ros::{IMAGE_TYPE, decode_cdr};

/// How a channel's images are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageChannel {
    /// `foxglove.RawImage`, protobuf.
    RawImage,
    /// `sensor_msgs/msg/Image`, CDR.
    RosImage,
}

/// The image encoding of a channel, if it carries images.
pub fn image_channel(schema: &str, message_encoding: &str) -> Option<ImageChannel> {
    match (schema, message_encoding) {
        ("foxglove.RawImage", "protobuf") => Some(ImageChannel::RawImage),
        (IMAGE_TYPE, "cdr") => Some(ImageChannel::RosImage),
        _ => None,
    }
}

/// A file whose frames cannot be read.
#[derive(Debug, Error)]
pub enum FramesError {
    /// The file itself.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// No image channel, or not the one asked for.
    #[error("{path}: {problem}")]
    Topic {
        /// The file.
        path: String,
        /// What is missing, with the image topics the file has.
        problem: String,
    },
}

/// One frame of the file.
#[derive(Debug)]
pub struct FileFrame {
    /// When it was recorded, UNIX ns.
    pub log_ns: u64,
    /// The frame (its `seq` counts the channel's messages from 0 for a ROS 2 bag, which has
    /// none; a recording's own sequence number otherwise).
    pub frame: Result<DepthFrame, String>,
}

/// The image channel to read: `topic`, or the file's only image channel.
pub fn pick_topic(file: &McapFile, topic: Option<&str>) -> Result<(String, ImageChannel), FramesError> {
    let (channels, _) = file.channels()?;
    let images: Vec<(String, ImageChannel)> = channels
        .iter()
        .filter_map(|c| image_channel(&c.schema, &c.message_encoding).map(|k| (c.topic.clone(), k)))
        .collect();
    let names = || images.iter().map(|(t, _)| t.as_str()).collect::<Vec<_>>().join(", ");
    let path = file.path().display().to_string();
    match topic {
        Some(t) => match images.iter().find(|(n, _)| n == t) {
            Some(found) => Ok(found.clone()),
            None if channels.iter().any(|c| c.topic == t) => Err(FramesError::Topic {
                path,
                problem: format!(
                    "{t} is not an image topic (foxglove.RawImage or {IMAGE_TYPE} in CDR); image topics: [{}]",
                    names()
                ),
            }),
            None => Err(FramesError::Topic {
                path,
                problem: format!("no topic {t}; image topics: [{}]", names()),
            }),
        },
        None => match images.as_slice() {
            [one] => Ok(one.clone()),
            [] => Err(FramesError::Topic {
                path,
                problem: "no image topic (foxglove.RawImage or sensor_msgs/msg/Image in CDR)".to_owned(),
            }),
            _ => Err(FramesError::Topic {
                path,
                problem: format!("several image topics, choose one with --topic: [{}]", names()),
            }),
        },
    }
}

/// Decodes one message of an image channel `kind` into a frame numbered `index` (for a bag).
pub fn frame_of(m: &Msg, kind: ImageChannel, index: u64) -> Result<DepthFrame, String> {
    match kind {
        ImageChannel::RawImage => format::raw_image_to_depth(m.data, u64::from(m.sequence)).map_err(|e| crate::error_report(&e)),
        ImageChannel::RosImage => {
            let image: crate::ros::Image = decode_cdr(m.data).map_err(|e| crate::error_report(&e))?;
            image.to_depth_frame(index).map_err(|e| e.to_string())
        }
    }
}

/// Calls `f` on every frame of `topic` (see [`pick_topic`]) until it returns `false`.
pub fn for_each_frame(
    file: &McapFile,
    topic: Option<&str>,
    mut f: impl FnMut(FileFrame) -> bool,
) -> Result<(String, ReadEnd), FramesError> {
    let (topic, kind) = pick_topic(file, topic)?;
    let mut index = 0u64;
    let end = file.for_each(|m| {
        if m.topic != topic {
            return true;
        }
        let frame = frame_of(m, kind, index);
        index += 1;
        f(FileFrame { log_ns: m.log_time, frame })
    })?;
    Ok((topic, end))
}
