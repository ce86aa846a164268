//! ROS 2 interop: the messages a depth camera's driver publishes (`sensor_msgs/msg/Image`,
//! `sensor_msgs/msg/CameraInfo`) in CDR, and the Zenoh keys ROS 2 topics have when they cross
//! over to Zenoh (docs/design.md §4.4).
//!
//! A ROS 2 payload is a CDR *encapsulation*: a 4-byte header (representation identifier, big
//! endian, then two option bytes) and the message serialised in that representation, aligned
//! relative to the first byte after the header. `0x0000` is plain CDR big endian, `0x0001` plain
//! CDR little endian; both are read here, anything else (XCDR2, parameter lists) is refused.
//! `rmw_zenoh`, `zenoh-bridge-ros2dds` and `ros2 bag record` all carry this encapsulation as the
//! payload bytes.

pub mod image;
pub mod topic;

pub use image::{CameraInfo, CdrError, Header, Image, ImageError, Time, decode_cdr, encode_cdr_le};
pub use topic::{KeyForm, TopicError, ros_key};

/// The ROS 2 type name of an image.
pub const IMAGE_TYPE: &str = "sensor_msgs/msg/Image";
/// The ROS 2 type name of a camera's calibration.
pub const CAMERA_INFO_TYPE: &str = "sensor_msgs/msg/CameraInfo";
