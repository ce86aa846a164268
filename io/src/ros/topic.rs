//! The Zenoh key of a ROS 2 topic, in the two forms ROS 2 reaches Zenoh in.
//!
//! * [`KeyForm::Bridge`]: `zenoh-bridge-ros2dds` routes a DDS topic `/a/b` on the Zenoh key
//!   `a/b` (the leading `/` dropped).
//! * [`KeyForm::RmwZenoh`]: `rmw_zenoh` (ROS 2 Jazzy and later, and Humble's backport) publishes
//!   on `<domain_id>/<topic without the leading />/<type>/<type hash>`, where the type is the DDS
//!   mangled name (`sensor_msgs::msg::dds_::Image_`) and the hash `RIHS01_<sha256>` (Humble:
//!   `TypeHashNotSupported`). plyfollow subscribes with `*` in place of the hash, so one key
//!   works for both distributions and any message revision.

use thiserror::Error;

/// How ROS 2 topics are mapped to Zenoh keys on the cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyForm {
    /// `zenoh-bridge-ros2dds`: the topic name.
    Bridge,
    /// `rmw_zenoh`: domain / topic / type / hash.
    RmwZenoh,
}

/// A topic or type name that has no Zenoh key.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum TopicError {
    /// Not a fully qualified ROS 2 name.
    #[error(
        "topic {topic:?}: a fully qualified ROS 2 name starts with '/' and has non-empty tokens of letters, digits and '_' (e.g. /camera/depth/image_raw)"
    )]
    Name {
        /// The topic given.
        topic: String,
    },
    /// Not a `package/msg/Type` name.
    #[error("type {ros_type:?}: expected package/msg/Type")]
    Type {
        /// The type given.
        ros_type: String,
    },
}

/// Checks a fully qualified ROS 2 topic name (the rules of ROS 2's name validation that matter
/// for a key: leading `/`, no empty token, no trailing `/`, `[A-Za-z0-9_]` tokens not starting
/// with a digit).
pub fn check_topic(topic: &str) -> Result<(), TopicError> {
    let bad = || TopicError::Name { topic: topic.to_owned() };
    let rest = topic.strip_prefix('/').ok_or_else(bad)?;
    if rest.is_empty() {
        return Err(bad());
    }
    for token in rest.split('/') {
        let ok = !token.is_empty()
            && !token.starts_with(|c: char| c.is_ascii_digit())
            && token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !ok {
            return Err(bad());
        }
    }
    Ok(())
}

/// The DDS name of a ROS 2 type, as `rmw_zenoh` writes it in keys: `pkg/msg/T` → `pkg::msg::dds_::T_`.
pub fn dds_type_name(ros_type: &str) -> Result<String, TopicError> {
    let parts: Vec<&str> = ros_type.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", name] if !pkg.is_empty() && !name.is_empty() => Ok(format!("{pkg}::msg::dds_::{name}_")),
        _ => Err(TopicError::Type {
            ros_type: ros_type.to_owned(),
        }),
    }
}

/// The Zenoh key expression a subscriber to `topic` (of type `ros_type`) declares.
pub fn ros_key(form: KeyForm, topic: &str, ros_type: &str, domain_id: u32) -> Result<String, TopicError> {
    check_topic(topic)?;
    let name = &topic[1..];
    Ok(match form {
        KeyForm::Bridge => name.to_owned(),
        KeyForm::RmwZenoh => format!("{domain_id}/{name}/{}/*", dds_type_name(ros_type)?),
    })
}

/// The sibling `camera_info` topic of an image topic: `/a/b/image_raw` → `/a/b/camera_info`
/// (the `image_transport` convention every camera driver follows).
pub fn camera_info_topic(image_topic: &str) -> Result<String, TopicError> {
    check_topic(image_topic)?;
    let (ns, _) = image_topic.rsplit_once('/').unwrap_or(("", image_topic));
    Ok(format!("{ns}/camera_info"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_key_forms() {
        let t = "/camera/depth/image_raw";
        assert_eq!(
            ros_key(KeyForm::Bridge, t, crate::ros::IMAGE_TYPE, 0).unwrap(),
            "camera/depth/image_raw"
        );
        assert_eq!(
            ros_key(KeyForm::RmwZenoh, t, crate::ros::IMAGE_TYPE, 7).unwrap(),
            "7/camera/depth/image_raw/sensor_msgs::msg::dds_::Image_/*"
        );
        assert_eq!(camera_info_topic(t).unwrap(), "/camera/depth/camera_info");
        assert_eq!(camera_info_topic("/image").unwrap(), "/camera_info");
    }

    #[test]
    fn bad_names_are_refused() {
        for t in ["camera/depth", "/", "/a//b", "/a/", "/a/1b", "/a/b*", "/a/**"] {
            assert!(matches!(check_topic(t), Err(TopicError::Name { .. })), "{t}");
        }
        assert!(dds_type_name("sensor_msgs/Image").is_err());
        assert_eq!(
            dds_type_name("sensor_msgs/msg/CameraInfo").unwrap(),
            "sensor_msgs::msg::dds_::CameraInfo_"
        );
    }
}
