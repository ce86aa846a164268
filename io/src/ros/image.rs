//! `sensor_msgs/msg/Image` and `sensor_msgs/msg/CameraInfo` (ROS 2, `common_interfaces`), their
//! CDR encapsulation, and the conversion of a depth image into a [`DepthFrame`].
//!
//! The field order of each struct is the message definition's: CDR has no field names, so the
//! order *is* the format.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::msg::depth::{DepthFrame, DepthPixels, FrameError, MAX_PIXELS, from_le};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    /// Seconds (of the UNIX epoch for a driver's stamps).
    pub sec: i32,
    /// Nanoseconds within the second, 0 ≤ nanosec < 10⁹.
    pub nanosec: u32,
}

impl Time {
    /// UNIX microseconds, or `None` for a negative or malformed time.
    pub fn unix_us(self) -> Option<u64> {
        if self.sec < 0 || self.nanosec >= 1_000_000_000 {
            return None;
        }
        Some(self.sec as u64 * 1_000_000 + u64::from(self.nanosec) / 1000)
    }

    /// The time of UNIX microseconds `us` (saturating at `i32::MAX` seconds, year 2038).
    pub fn from_unix_us(us: u64) -> Time {
        let sec = (us / 1_000_000).min(i32::MAX as u64) as i32;
        Time {
            sec,
            nanosec: ((us % 1_000_000) * 1000) as u32,
        }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// The capture instant (for a camera: the exposure).
    pub stamp: Time,
    /// The frame the data is expressed in.
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`. The pixel bytes are borrowed from the payload (one copy fewer for a
/// 512 kB frame).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image<'a> {
    /// Capture stamp and optical frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`sensor_msgs/image_encodings.hpp`): `16UC1`, `32FC1`, `mono16`, `rgb8`, …
    pub encoding: String,
    /// 1 if the pixel data is big endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `step · height` bytes.
    #[serde(borrow, serialize_with = "as_bytes")]
    pub data: &'a [u8],
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    /// Leftmost pixel of the region.
    pub x_offset: u32,
    /// Topmost pixel of the region.
    pub y_offset: u32,
    /// Rows of the region.
    pub height: u32,
    /// Columns of the region.
    pub width: u32,
    /// Whether the region is to be rectified.
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Capture stamp and optical frame.
    pub header: Header,
    /// Rows of the calibrated image.
    pub height: u32,
    /// Columns of the calibrated image.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, `equidistant`, …
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsic matrix, row-major: `[fx 0 cx; 0 fy cy; 0 0 1]`.
    pub k: [f64; 9],
    /// Rectification rotation, row-major.
    pub r: [f64; 9],
    /// Projection matrix, row-major 3×4.
    pub p: [f64; 12],
    /// Binning along x (0 and 1: none).
    pub binning_x: u32,
    /// Binning along y (0 and 1: none).
    pub binning_y: u32,
    /// Region of interest (all zero: the whole image).
    pub roi: RegionOfInterest,
}

impl CameraInfo {
    /// `(fx, fy, cx, cy)` from `k`.
    pub fn intrinsics(&self) -> (f64, f64, f64, f64) {
        (self.k[0], self.k[4], self.k[2], self.k[5])
    }
}

fn as_bytes<S: serde::Serializer>(data: &&[u8], s: S) -> Result<S::Ok, S::Error> {
    s.serialize_bytes(data)
}

/// Bytes that are not a CDR encapsulation of the expected message.
#[derive(Debug, Error)]
pub enum CdrError {
    /// Fewer bytes than the encapsulation header.
    #[error("{len} bytes: shorter than the 4-byte CDR encapsulation header")]
    TooShort {
        /// Bytes received.
        len: usize,
    },
    /// A representation other than plain CDR (big or little endian).
    #[error("CDR representation {found:#06x}: only plain CDR (0x0000 big endian, 0x0001 little endian) is read")]
    Representation {
        /// The representation identifier.
        found: u16,
    },
    /// The message body is truncated or malformed.
    #[error("malformed CDR body")]
    Body(#[source] cdr_encoding::Error),
    /// Bytes left after the message beyond the alignment padding.
    #[error("{extra} bytes after the end of the message")]
    Trailing {
        /// Bytes after the message.
        extra: usize,
    },
}

/// Decodes a CDR encapsulation (header and body) into `T`.
///
/// Up to 3 bytes after the body are accepted: serialisers pad a message to a 4-byte boundary.
pub fn decode_cdr<'a, T: Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, CdrError> {
    let Some((head, body)) = bytes.split_first_chunk::<4>() else {
        return Err(CdrError::TooShort { len: bytes.len() });
    };
    let representation = u16::from_be_bytes([head[0], head[1]]);
    let (value, used) = match representation {
        0x0001 => cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body),
        0x0000 => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        found => return Err(CdrError::Representation { found }),
    }
    .map_err(CdrError::Body)?;
    let extra = body.len() - used.min(body.len());
    if extra > 3 {
        return Err(CdrError::Trailing { extra });
    }
    Ok(value)
}

/// Encodes `value` as a little-endian CDR encapsulation (`00 01 00 00`, then the body), as ROS 2
/// publishers on x86 and ARM write it.
pub fn encode_cdr_le<T: Serialize>(value: &T) -> Result<Vec<u8>, CdrError> {
    let body = cdr_encoding::to_vec::<T, byteorder::LittleEndian>(value).map_err(CdrError::Body)?;
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&[0, 1, 0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Why a decoded image is not a depth frame plyfollow reads.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ImageError {
    /// An encoding other than `16UC1` (millimetres) or `32FC1` (metres).
    #[error("image encoding {found:?}: a depth frame is 16UC1 (mm) or 32FC1 (m)")]
    Encoding {
        /// The encoding field.
        found: String,
    },
    /// Big-endian pixel data.
    #[error("big-endian pixel data (is_bigendian = {found}): only little endian is read")]
    BigEndian {
        /// The is_bigendian field.
        found: u8,
    },
    /// A row is shorter than its pixels.
    #[error("step {step} bytes is less than width {width} × {bytes_per_pixel} bytes per pixel")]
    Step {
        /// The step field.
        step: u32,
        /// The width field.
        width: u32,
        /// Bytes per pixel of the encoding.
        bytes_per_pixel: u32,
    },
    /// The data is not `step · height` bytes.
    #[error("data is {found} bytes, step {step} × height {height} = {expected}")]
    DataLength {
        /// The step field.
        step: u32,
        /// The height field.
        height: u32,
        /// `step · height`.
        expected: u64,
        /// Bytes in `data`.
        found: usize,
    },
    /// Zero or absurd dimensions.
    #[error("image size {width}×{height} (at most {MAX_PIXELS} pixels, none zero)")]
    Size {
        /// The width field.
        width: u32,
        /// The height field.
        height: u32,
    },
    /// A stamp before 1970 or with nanoseconds ≥ 10⁹.
    #[error("header.stamp {sec} s {nanosec} ns is not a UNIX time")]
    Stamp {
        /// The seconds.
        sec: i32,
        /// The nanoseconds.
        nanosec: u32,
    },
}

impl From<FrameError> for ImageError {
    fn from(e: FrameError) -> Self {
        match e {
            FrameError::BadSize { width, height } => ImageError::Size { width, height },
            // Frames built here have the right pixel count: any other error is a size one.
            _ => ImageError::Size { width: 0, height: 0 },
        }
    }
}

impl Image<'_> {
    /// The depth frame this image is, numbered `seq`, stamped with `header.stamp`. Padded rows
    /// (`step` above the pixels' bytes, which `sensor_msgs` allows) are cut to the pixels.
    pub fn to_depth_frame(&self, seq: u64) -> Result<DepthFrame, ImageError> {
        let bytes_per_pixel: u32 = match self.encoding.as_str() {
            "16UC1" => 2,
            "32FC1" => 4,
            _ => {
                return Err(ImageError::Encoding {
                    found: self.encoding.clone(),
                });
            }
        };
        if self.is_bigendian != 0 {
            return Err(ImageError::BigEndian { found: self.is_bigendian });
        }
        let pixels = u64::from(self.width) * u64::from(self.height);
        if pixels == 0 || pixels > MAX_PIXELS {
            return Err(ImageError::Size {
                width: self.width,
                height: self.height,
            });
        }
        let row = u64::from(self.width) * u64::from(bytes_per_pixel);
        if u64::from(self.step) < row {
            return Err(ImageError::Step {
                step: self.step,
                width: self.width,
                bytes_per_pixel,
            });
        }
        let expected = u64::from(self.step) * u64::from(self.height);
        if self.data.len() as u64 != expected {
            return Err(ImageError::DataLength {
                step: self.step,
                height: self.height,
                expected,
                found: self.data.len(),
            });
        }
        let stamp_us = self.header.stamp.unix_us().ok_or(ImageError::Stamp {
            sec: self.header.stamp.sec,
            nanosec: self.header.stamp.nanosec,
        })?;
        let (row, step) = (row as usize, self.step as usize);
        // Unpadded rows (every driver measured) are one bulk copy; padded ones row by row.
        let packed: std::borrow::Cow<[u8]> = if step == row {
            std::borrow::Cow::Borrowed(self.data)
        } else {
            std::borrow::Cow::Owned(self.data.chunks_exact(step).flat_map(|r| &r[..row]).copied().collect())
        };
        let pixels = if bytes_per_pixel == 2 {
            DepthPixels::Millimetres(from_le(&packed, u16::from_le_bytes))
        } else {
            DepthPixels::Metres(from_le(&packed, f32::from_le_bytes))
        };
        let frame = DepthFrame {
            seq,
            stamp_us,
            width: self.width,
            height: self.height,
            pixels,
        };
        Ok(frame)
    }

    /// The image of a depth frame (`16UC1` or `32FC1`, little endian, unpadded), for writing ROS 2
    /// messages (tests, `replay` into a ROS 2 graph).
    pub fn from_depth_frame<'b>(frame: &DepthFrame, frame_id: &str, data: &'b mut Vec<u8>) -> Image<'b> {
        data.clear();
        let encoding = match &frame.pixels {
            DepthPixels::Millimetres(p) => {
                p.iter().for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
                "16UC1"
            }
            DepthPixels::Metres(p) => {
                p.iter().for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
                "32FC1"
            }
        };
        let bpp = if encoding == "16UC1" { 2 } else { 4 };
        Image {
            header: Header {
                stamp: Time::from_unix_us(frame.stamp_us),
                frame_id: frame_id.to_owned(),
            },
            height: frame.height,
            width: frame.width,
            encoding: encoding.to_owned(),
            is_bigendian: 0,
            step: frame.width * bpp,
            data: data.as_slice(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame_mm() -> DepthFrame {
        DepthFrame {
            seq: 0,
            stamp_us: 1_765_000_000_123_456,
            width: 3,
            height: 2,
            pixels: DepthPixels::Millimetres(vec![0, 1, 2, 1000, 65535, 7]),
        }
    }

    /// The bytes of a 3×2 16UC1 image written out field by field, as the CDR rules and the
    /// message definition give them (offsets relative to the body, after the 4-byte header).
    #[test]
    fn image_layout_is_the_message_definitions() {
        let f = frame_mm();
        let mut data = Vec::new();
        let img = Image::from_depth_frame(&f, "depth", &mut data);
        let bytes = encode_cdr_le(&img).unwrap();
        let mut want = vec![0u8, 1, 0, 0];
        want.extend_from_slice(&1_765_000_000i32.to_le_bytes()); // stamp.sec
        want.extend_from_slice(&123_456_000u32.to_le_bytes()); // stamp.nanosec
        want.extend_from_slice(&6u32.to_le_bytes()); // frame_id: length with the NUL
        want.extend_from_slice(b"depth\0");
        want.extend_from_slice(&[0, 0]); // pad to 4
        want.extend_from_slice(&2u32.to_le_bytes()); // height
        want.extend_from_slice(&3u32.to_le_bytes()); // width
        want.extend_from_slice(&6u32.to_le_bytes());
        want.extend_from_slice(b"16UC1\0");
        want.push(0); // is_bigendian
        want.push(0); // pad to 4
        want.extend_from_slice(&6u32.to_le_bytes()); // step
        want.extend_from_slice(&12u32.to_le_bytes()); // data length
        for v in [0u16, 1, 2, 1000, 65535, 7] {
            want.extend_from_slice(&v.to_le_bytes());
        }
        assert_eq!(bytes, want);
        let back: Image = decode_cdr(&bytes).unwrap();
        assert_eq!(back, img);
        assert_eq!(back.to_depth_frame(0).unwrap(), f);
    }

    #[test]
    fn padded_rows_are_cut_and_metres_read() {
        let mut data = Vec::new();
        for row in [[0.5f32, 1.5], [2.5, f32::NAN]] {
            row.iter().for_each(|v| data.extend_from_slice(&v.to_le_bytes()));
            data.extend_from_slice(&[9, 9, 9, 9]); // 4 bytes of row padding
        }
        let img = Image {
            header: Header {
                stamp: Time { sec: 5, nanosec: 7000 },
                frame_id: String::new(),
            },
            height: 2,
            width: 2,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 12,
            data: &data,
        };
        let f = img.to_depth_frame(4).unwrap();
        assert_eq!((f.seq, f.stamp_us), (4, 5_000_007));
        let DepthPixels::Metres(p) = f.pixels else { panic!("not metres") };
        assert_eq!(&p[..3], &[0.5, 1.5, 2.5]);
        assert!(p[3].is_nan());
    }

    #[test]
    fn refusals_are_named() {
        let f = frame_mm();
        let mut data = Vec::new();
        let good = Image::from_depth_frame(&f, "d", &mut data);
        let e = |img: Image| img.to_depth_frame(0).unwrap_err();
        assert_eq!(
            e(Image {
                encoding: "mono16".into(),
                ..good.clone()
            }),
            ImageError::Encoding { found: "mono16".into() }
        );
        assert_eq!(
            e(Image {
                is_bigendian: 1,
                ..good.clone()
            }),
            ImageError::BigEndian { found: 1 }
        );
        assert!(matches!(
            e(Image { step: 5, ..good.clone() }),
            ImageError::Step {
                step: 5,
                width: 3,
                bytes_per_pixel: 2
            }
        ));
        assert!(matches!(
            e(Image { step: 8, ..good.clone() }),
            ImageError::DataLength {
                expected: 16,
                found: 12,
                ..
            }
        ));
        let short = good.data[..11].to_vec();
        assert!(matches!(
            e(Image {
                data: &short,
                ..good.clone()
            }),
            ImageError::DataLength { .. }
        ));
        assert!(matches!(e(Image { width: 0, ..good.clone() }), ImageError::Size { .. }));
        let stamp = Time { sec: -1, nanosec: 0 };
        let header = Header {
            stamp,
            frame_id: String::new(),
        };
        assert!(matches!(e(Image { header, ..good.clone() }), ImageError::Stamp { sec: -1, .. }));

        let bytes = encode_cdr_le(&good).unwrap();
        assert!(matches!(decode_cdr::<Image>(&bytes[..3]), Err(CdrError::TooShort { len: 3 })));
        assert!(matches!(decode_cdr::<Image>(&bytes[..bytes.len() - 1]), Err(CdrError::Body(_))));
        let mut xcdr2 = bytes.clone();
        xcdr2[1] = 0x07;
        assert!(matches!(decode_cdr::<Image>(&xcdr2), Err(CdrError::Representation { found: 7 })));
        let mut long = bytes.clone();
        long.extend_from_slice(&[0; 4]);
        assert!(matches!(decode_cdr::<Image>(&long), Err(CdrError::Trailing { extra: 4 })));
        let mut padded = bytes;
        padded.extend_from_slice(&[0; 3]);
        assert!(decode_cdr::<Image>(&padded).is_ok());
    }

    #[test]
    fn big_endian_cdr_is_read() {
        let mut data = Vec::new();
        let img = Image::from_depth_frame(&frame_mm(), "d", &mut data);
        let body = cdr_encoding::to_vec::<_, byteorder::BigEndian>(&img).unwrap();
        let mut bytes = vec![0, 0, 0, 0];
        bytes.extend_from_slice(&body);
        let back: Image = decode_cdr(&bytes).unwrap();
        assert_eq!(back, img);
    }

    #[test]
    fn camera_info_round_trips() {
        let info = CameraInfo {
            header: Header::default(),
            height: 512,
            width: 512,
            distortion_model: "rational_polynomial".into(),
            d: vec![0.1, -0.2, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0],
            k: [252.0, 0.0, 255.5, 0.0, 252.0, 255.5, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [252.0, 0.0, 255.5, 0.0, 0.0, 252.0, 255.5, 0.0, 0.0, 0.0, 1.0, 0.0],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        };
        let bytes = encode_cdr_le(&info).unwrap();
        let back: CameraInfo = decode_cdr(&bytes).unwrap();
        assert_eq!(back, info);
        assert_eq!(back.intrinsics(), (252.0, 252.0, 255.5, 255.5));
    }
}
