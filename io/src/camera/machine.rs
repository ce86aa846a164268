//! What happens to one ROS 2 message in the camera source, without I/O: payload bytes and the
//! caller's UNIX time in, a depth frame to publish or a counted refusal out.

use crate::estimator::CameraCard;
use crate::msg::camera::{CameraCounters, RejectKind};
use crate::msg::depth::DepthFrame;
use crate::ros::image::{CameraInfo, Image, decode_cdr};

/// What the camera source checks, and against what.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceRules {
    /// The camera the model was trained with (size and intrinsics); `None`: any camera, and
    /// `frame_size` alone is checked.
    pub expected: Option<CameraCard>,
    /// The frame size the model needs, `(width, height)`, when no card camera says it.
    pub frame_size: Option<(u32, u32)>,
    /// Frames are refused until a `CameraInfo` that matches `expected` arrived.
    pub require_camera_info: bool,
    /// Largest relative difference of fx and fy from the card's.
    pub focal_tolerance: f64,
    /// Largest difference of cx and cy from the card's, pixels.
    pub principal_tolerance_px: f64,
    /// A stamp more than this ahead of the caller's clock is refused, µs.
    pub max_future_us: u64,
}

impl Default for SourceRules {
    fn default() -> Self {
        SourceRules {
            expected: None,
            frame_size: None,
            require_camera_info: true,
            focal_tolerance: 0.02,
            principal_tolerance_px: 4.0,
            max_future_us: 100_000,
        }
    }
}

/// A refused message: the kind (counted, and the key of the shell's log limit) and what was
/// wrong, in words.
#[derive(Debug, Clone, PartialEq)]
pub struct Refused {
    /// The kind.
    pub kind: RejectKind,
    /// The detail, naming the bad value.
    pub detail: String,
}

/// The state of a camera source: the last camera calibration seen, the sequence number, the
/// counters.
#[derive(Debug, Clone)]
pub struct CameraSource {
    rules: SourceRules,
    seq: u64,
    last_stamp_us: Option<u64>,
    /// `None`: no CameraInfo yet; `Some(Ok)`: the last one matched; `Some(Err(detail))`: it did not.
    info: Option<Result<(), String>>,
    counters: CameraCounters,
}

impl CameraSource {
    /// A source with `rules`, nothing seen yet.
    pub fn new(rules: SourceRules) -> CameraSource {
        CameraSource {
            rules,
            seq: 0,
            last_stamp_us: None,
            info: None,
            counters: CameraCounters::default(),
        }
    }

    /// The counters so far.
    pub fn counters(&self) -> CameraCounters {
        self.counters
    }

    /// Whether the last `CameraInfo` matched the model's camera (`None`: none seen yet).
    pub fn camera_info_ok(&self) -> Option<bool> {
        self.info.as_ref().map(Result::is_ok)
    }

    /// The frame size frames must have, if known.
    fn want_size(&self) -> Option<(u32, u32)> {
        self.rules.expected.map(|c| (c.width, c.height)).or(self.rules.frame_size)
    }

    /// One `sensor_msgs/msg/CameraInfo` payload. A calibration that does not match the card
    /// refuses every frame until one that does arrives (the camera was re-configured).
    pub fn on_camera_info(&mut self, payload: &[u8]) -> Result<(), Refused> {
        self.counters.camera_infos += 1;
        let info: CameraInfo = match decode_cdr(payload) {
            Ok(i) => i,
            Err(e) => {
                self.counters.malformed += 1;
                return Err(Refused {
                    kind: RejectKind::Malformed,
                    detail: format!("camera_info: {}", crate::error_report(&e)),
                });
            }
        };
        let verdict = self.check_info(&info);
        let changed = self.info.as_ref() != Some(&verdict);
        self.info = Some(verdict.clone());
        match verdict {
            Ok(()) => Ok(()),
            Err(detail) if changed => Err(Refused {
                kind: RejectKind::CameraInfo,
                detail,
            }),
            Err(_) => Ok(()),
        }
    }

    fn check_info(&self, info: &CameraInfo) -> Result<(), String> {
        let (fx, fy, cx, cy) = info.intrinsics();
        if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
            return Err(format!("camera_info: K = {:?} has no usable fx, fy, cx, cy", info.k));
        }
        if let Some((w, h)) = self.want_size()
            && (info.width, info.height) != (w, h)
        {
            return Err(format!(
                "camera_info: {}×{} pixels, the model was trained on {w}×{h}",
                info.width, info.height
            ));
        }
        if let Some(card) = self.rules.expected {
            let tol = self.rules.focal_tolerance;
            for (name, have, want) in [("fx", fx, card.fx), ("fy", fy, card.fy)] {
                if ((have - want) / want).abs() > tol {
                    return Err(format!(
                        "camera_info: {name} = {have} px, the model's camera has {want} px (tolerance {:.1} %)",
                        tol * 100.0
                    ));
                }
            }
            let tol = self.rules.principal_tolerance_px;
            for (name, have, want) in [("cx", cx, card.cx), ("cy", cy, card.cy)] {
                if (have - want).abs() > tol {
                    return Err(format!(
                        "camera_info: {name} = {have} px, the model's camera has {want} px (tolerance {tol} px)"
                    ));
                }
            }
        }
        Ok(())
    }

    /// One `sensor_msgs/msg/Image` payload at the caller's UNIX time `now_us`: the frame to
    /// publish on `camera/depth`, or why not.
    pub fn on_image(&mut self, payload: &[u8], now_us: u64) -> Result<DepthFrame, Refused> {
        self.counters.received += 1;
        let result = self.image(payload, now_us);
        match &result {
            Ok(f) => {
                self.counters.published += 1;
                self.seq += 1;
                self.last_stamp_us = Some(f.stamp_us);
            }
            Err(r) => self.counters.count(r.kind),
        }
        result
    }

    fn image(&self, payload: &[u8], now_us: u64) -> Result<DepthFrame, Refused> {
        let refuse = |kind, detail: String| Refused { kind, detail };
        let image: Image = decode_cdr(payload).map_err(|e| refuse(RejectKind::Malformed, crate::error_report(&e)))?;
        let frame = image.to_depth_frame(self.seq).map_err(|e| {
            use crate::ros::ImageError as E;
            let kind = match e {
                E::Encoding { .. } => RejectKind::Encoding,
                E::BigEndian { .. } => RejectKind::BigEndian,
                E::Step { .. } | E::DataLength { .. } => RejectKind::Step,
                E::Size { .. } => RejectKind::Size,
                E::Stamp { .. } => RejectKind::Stamp,
            };
            refuse(kind, e.to_string())
        })?;
        if let Some((w, h)) = self.want_size()
            && (frame.width, frame.height) != (w, h)
        {
            return Err(refuse(
                RejectKind::Size,
                format!("{}×{} pixels, the model was trained on {w}×{h}", frame.width, frame.height),
            ));
        }
        if frame.stamp_us > now_us.saturating_add(self.rules.max_future_us) {
            return Err(refuse(
                RejectKind::Future,
                format!(
                    "header.stamp is {:.3} s ahead of this computer's clock (at most {:.3} s)",
                    (frame.stamp_us - now_us) as f64 / 1e6,
                    self.rules.max_future_us as f64 / 1e6
                ),
            ));
        }
        if let Some(last) = self.last_stamp_us
            && frame.stamp_us <= last
        {
            return Err(refuse(
                RejectKind::Stamp,
                format!("header.stamp {} µs is not after the last frame's {last} µs", frame.stamp_us),
            ));
        }
        match &self.info {
            Some(Ok(())) => {}
            Some(Err(detail)) => return Err(refuse(RejectKind::CameraInfo, detail.clone())),
            None if self.rules.require_camera_info => {
                return Err(refuse(RejectKind::CameraInfo, "no camera_info received yet".to_owned()));
            }
            None => {}
        }
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::depth::DepthPixels;
    use crate::ros::image::{Header, RegionOfInterest, Time, encode_cdr_le};

    const NOW: u64 = 1_765_000_000_000_000;

    fn card() -> CameraCard {
        CameraCard {
            width: 4,
            height: 2,
            fx: 252.0,
            fy: 252.0,
            cx: 1.5,
            cy: 0.5,
        }
    }

    fn image_bytes(stamp_us: u64, width: u32) -> Vec<u8> {
        let f = DepthFrame {
            seq: 0,
            stamp_us,
            width,
            height: 2,
            pixels: DepthPixels::Millimetres(vec![700; 2 * width as usize]),
        };
        let mut data = Vec::new();
        encode_cdr_le(&Image::from_depth_frame(&f, "depth_camera_link", &mut data)).unwrap()
    }

    fn info_bytes(fx: f64, width: u32) -> Vec<u8> {
        let info = CameraInfo {
            header: Header {
                stamp: Time::from_unix_us(NOW),
                frame_id: "depth_camera_link".into(),
            },
            height: 2,
            width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [fx, 0.0, 1.5, 0.0, fx, 0.5, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, 1.5, 0.0, 0.0, fx, 0.5, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        };
        encode_cdr_le(&info).unwrap()
    }

    fn source() -> CameraSource {
        CameraSource::new(SourceRules {
            expected: Some(card()),
            ..SourceRules::default()
        })
    }

    #[test]
    fn frames_wait_for_a_matching_camera_info_then_flow_numbered() {
        let mut s = source();
        let r = s.on_image(&image_bytes(NOW - 30_000, 4), NOW).unwrap_err();
        assert_eq!(r.kind, RejectKind::CameraInfo);
        s.on_camera_info(&info_bytes(252.0, 4)).unwrap();
        let a = s.on_image(&image_bytes(NOW - 20_000, 4), NOW).unwrap();
        let b = s.on_image(&image_bytes(NOW - 10_000, 4), NOW).unwrap();
        assert_eq!((a.seq, b.seq), (0, 1));
        assert_eq!(b.stamp_us, NOW - 10_000);
        let c = s.counters();
        assert_eq!((c.received, c.published, c.camera_info, c.camera_infos), (3, 2, 1, 1));
    }

    #[test]
    fn a_camera_the_model_was_not_trained_with_is_refused_until_it_changes_back() {
        let mut s = source();
        let r = s.on_camera_info(&info_bytes(300.0, 4)).unwrap_err();
        assert_eq!(r.kind, RejectKind::CameraInfo);
        assert!(r.detail.contains("fx = 300"), "{}", r.detail);
        // The same wrong calibration again is not a new refusal to log.
        assert!(s.on_camera_info(&info_bytes(300.0, 4)).is_ok());
        assert_eq!(s.on_image(&image_bytes(NOW, 4), NOW).unwrap_err().kind, RejectKind::CameraInfo);
        let r = s.on_camera_info(&info_bytes(252.0, 5)).unwrap_err();
        assert!(r.detail.contains("5×2 pixels"), "{}", r.detail);
        s.on_camera_info(&info_bytes(253.0, 4)).unwrap(); // within 2 %
        assert!(s.on_image(&image_bytes(NOW, 4), NOW).is_ok());
    }

    #[test]
    fn each_bad_input_is_counted_by_kind() {
        let mut s = source();
        s.on_camera_info(&info_bytes(252.0, 4)).unwrap();
        let good = image_bytes(NOW - 1000, 4);
        assert_eq!(s.on_image(&good[..good.len() - 3], NOW).unwrap_err().kind, RejectKind::Malformed);
        assert_eq!(s.on_image(&image_bytes(NOW - 1000, 5), NOW).unwrap_err().kind, RejectKind::Size);
        assert_eq!(
            s.on_image(&image_bytes(NOW + 500_000, 4), NOW).unwrap_err().kind,
            RejectKind::Future
        );
        let mut big = good.clone();
        // is_bigendian follows the encoding string "16UC1\0" (the one byte after it).
        let at = good.windows(6).position(|w| w == b"16UC1\0").unwrap() + 6;
        big[at] = 1;
        assert_eq!(s.on_image(&big, NOW).unwrap_err().kind, RejectKind::BigEndian);
        let mut mono = good.clone();
        mono[at - 6..at - 1].copy_from_slice(b"mono8");
        assert_eq!(s.on_image(&mono, NOW).unwrap_err().kind, RejectKind::Encoding);
        s.on_image(&good, NOW).unwrap();
        assert_eq!(s.on_image(&good, NOW).unwrap_err().kind, RejectKind::Stamp);
        let c = s.counters();
        assert_eq!(
            (c.malformed, c.size, c.future, c.big_endian, c.encoding, c.stamp, c.published),
            (1, 1, 1, 1, 1, 1, 1)
        );
        assert_eq!(c.received, 7);
    }
}
