//! `camera/depth`: the binary depth frame (docs/design.md §4).
//!
//! Layout, all little-endian, no padding (31-byte header, then the pixels row-major):
//!
//! | offset | size | field |
//! | --- | --- | --- |
//! | 0 | 4 | magic `PFDF` |
//! | 4 | 2 | version (u16, currently 1) |
//! | 6 | 8 | seq (u64) |
//! | 14 | 8 | stamp_us (u64, UNIX µs of the exposure) |
//! | 22 | 4 | width (u32) |
//! | 26 | 4 | height (u32) |
//! | 30 | 1 | encoding: 1 = 16UC1 millimetres, 2 = 32FC1 metres |
//! | 31 | … | width · height pixels (u16 or f32) |
//!
//! No reading is 0 (16UC1) or NaN (32FC1).

use thiserror::Error;
use zerocopy::{FromBytes, Immutable, IntoBytes};

/// The Zenoh encoding string of a depth frame.
pub const DEPTH_FRAME_ENCODING: &str = "application/octet-stream;plyfollow/DepthFrame/1";
/// The magic bytes that start every frame.
pub const MAGIC: [u8; 4] = *b"PFDF";
/// The format version this code writes and reads.
pub const VERSION: u16 = 1;
/// The header length in bytes.
pub const HEADER_LEN: usize = 31;
/// The largest frame accepted, in pixels (4096 × 4096): a corrupt header cannot make us allocate more.
pub const MAX_PIXELS: u64 = 4096 * 4096;

/// The pixels of a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthPixels {
    /// 16UC1: millimetres, 0 = no reading.
    Millimetres(Vec<u16>),
    /// 32FC1: metres, NaN = no reading.
    Metres(Vec<f32>),
}

impl DepthPixels {
    /// Number of pixels.
    pub fn len(&self) -> usize {
        match self {
            DepthPixels::Millimetres(p) => p.len(),
            DepthPixels::Metres(p) => p.len(),
        }
    }
    /// Whether there are no pixels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The encoding byte.
    pub fn encoding(&self) -> u8 {
        match self {
            DepthPixels::Millimetres(_) => 1,
            DepthPixels::Metres(_) => 2,
        }
    }
}

/// One depth frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFrame {
    /// Sequence number, increasing by one per frame from one source.
    pub seq: u64,
    /// The exposure instant, UNIX microseconds (not the publish instant).
    pub stamp_us: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The pixels, row-major.
    pub pixels: DepthPixels,
}

/// Why bytes are not a valid depth frame.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FrameError {
    /// Fewer bytes than a header.
    #[error("depth frame too short: {len} bytes, the header alone is {HEADER_LEN}")]
    TooShort {
        /// Bytes received.
        len: usize,
    },
    /// The magic is not `PFDF`.
    #[error("not a depth frame: magic {found:02x?}, expected \"PFDF\"")]
    BadMagic {
        /// The first four bytes.
        found: [u8; 4],
    },
    /// A version this code does not read.
    #[error("depth frame version {found}, this build reads version {VERSION}")]
    BadVersion {
        /// The version in the header.
        found: u16,
    },
    /// An encoding byte other than 1 or 2.
    #[error("unknown depth encoding {found} (1 = 16UC1 mm, 2 = 32FC1 m)")]
    UnknownEncoding {
        /// The encoding byte.
        found: u8,
    },
    /// Zero or absurd dimensions.
    #[error("bad depth frame size {width}×{height} (at most {MAX_PIXELS} pixels, none zero)")]
    BadSize {
        /// Width in the header.
        width: u32,
        /// Height in the header.
        height: u32,
    },
    /// The payload does not hold exactly width · height pixels.
    #[error("depth frame {width}×{height} with encoding {encoding} needs {expected} bytes, got {found}")]
    LengthMismatch {
        /// Width in the header.
        width: u32,
        /// Height in the header.
        height: u32,
        /// Encoding byte.
        encoding: u8,
        /// Bytes a whole frame has.
        expected: usize,
        /// Bytes received.
        found: usize,
    },
}

impl DepthFrame {
    /// Encodes the frame. Fails if the pixel count does not match the dimensions.
    pub fn encode(&self) -> Result<Vec<u8>, FrameError> {
        let n = check_size(self.width, self.height)?;
        let bpp = bytes_per_pixel(self.pixels.encoding());
        if self.pixels.len() != n {
            return Err(FrameError::LengthMismatch {
                width: self.width,
                height: self.height,
                encoding: self.pixels.encoding(),
                expected: HEADER_LEN + n * bpp,
                found: HEADER_LEN + self.pixels.len() * bpp,
            });
        }
        let mut out = Vec::with_capacity(HEADER_LEN + n * bpp);
        out.extend_from_slice(&MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.stamp_us.to_le_bytes());
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.push(self.pixels.encoding());
        match &self.pixels {
            DepthPixels::Millimetres(p) => extend_le(&mut out, p, |v| v.to_le_bytes()),
            DepthPixels::Metres(p) => extend_le(&mut out, p, |v| v.to_le_bytes()),
        }
        Ok(out)
    }

    /// Decodes a frame, checking every header field and the exact length.
    pub fn decode(bytes: &[u8]) -> Result<DepthFrame, FrameError> {
        let h = FrameHeader::read(bytes)?;
        let body = &bytes[HEADER_LEN..];
        let pixels = if h.encoding == 1 {
            DepthPixels::Millimetres(from_le(body, u16::from_le_bytes))
        } else {
            DepthPixels::Metres(from_le(body, f32::from_le_bytes))
        };
        Ok(DepthFrame {
            seq: h.seq,
            stamp_us: h.stamp_us,
            width: h.width,
            height: h.height,
            pixels,
        })
    }
}

/// A frame's header, read and checked (with the exact length of its pixels) without copying
/// them: the pixels are `bytes[HEADER_LEN..]`, little endian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    /// Sequence number.
    pub seq: u64,
    /// Exposure instant, UNIX µs.
    pub stamp_us: u64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// 1 = 16UC1 millimetres, 2 = 32FC1 metres.
    pub encoding: u8,
}

impl FrameHeader {
    /// Reads the header of the frame `bytes` and checks that the rest is exactly its pixels.
    pub fn read(bytes: &[u8]) -> Result<FrameHeader, FrameError> {
        let header: &[u8; HEADER_LEN] = bytes
            .get(..HEADER_LEN)
            .and_then(|h| h.try_into().ok())
            .ok_or(FrameError::TooShort { len: bytes.len() })?;
        let magic = [header[0], header[1], header[2], header[3]];
        if magic != MAGIC {
            return Err(FrameError::BadMagic { found: magic });
        }
        let version = u16::from_le_bytes([header[4], header[5]]);
        if version != VERSION {
            return Err(FrameError::BadVersion { found: version });
        }
        let u64_at = |o: usize| u64::from_le_bytes([0, 1, 2, 3, 4, 5, 6, 7].map(|i| header[o + i]));
        let u32_at = |o: usize| u32::from_le_bytes([0, 1, 2, 3].map(|i| header[o + i]));
        let (seq, stamp_us, width, height, encoding) = (u64_at(6), u64_at(14), u32_at(22), u32_at(26), header[30]);
        if encoding != 1 && encoding != 2 {
            return Err(FrameError::UnknownEncoding { found: encoding });
        }
        let n = check_size(width, height)?;
        let bpp = bytes_per_pixel(encoding);
        if bytes.len() - HEADER_LEN != n * bpp {
            return Err(FrameError::LengthMismatch {
                width,
                height,
                encoding,
                expected: HEADER_LEN + n * bpp,
                found: bytes.len(),
            });
        }
        Ok(FrameHeader {
            seq,
            stamp_us,
            width,
            height,
            encoding,
        })
    }
}

fn bytes_per_pixel(encoding: u8) -> usize {
    if encoding == 1 { 2 } else { 4 }
}

/// Appends the pixels little-endian. A frame is a megabyte: on a little-endian machine (every
/// target we build for) this is one copy, where a per-pixel loop was most of the SIL cell's CPU
/// in an unoptimised build.
fn extend_le<T: IntoBytes + Immutable, const N: usize>(out: &mut Vec<u8>, pixels: &[T], to_le_bytes: fn(&T) -> [u8; N]) {
    if cfg!(target_endian = "little") {
        out.extend_from_slice(pixels.as_bytes());
    } else {
        pixels.iter().for_each(|v| out.extend_from_slice(&to_le_bytes(v)));
    }
}

/// The pixels of `body`, little-endian (its length already checked: a whole number of pixels).
pub(crate) fn from_le<T: FromBytes + IntoBytes + Copy, const N: usize>(body: &[u8], from_le_bytes: fn([u8; N]) -> T) -> Vec<T> {
    if cfg!(target_endian = "little") {
        let mut v = vec![T::new_zeroed(); body.len() / N];
        v.as_mut_bytes().copy_from_slice(body);
        return v;
    }
    body.chunks_exact(N)
        .map(|c| {
            let mut b = [0u8; N];
            b.copy_from_slice(c);
            from_le_bytes(b)
        })
        .collect()
}

fn check_size(width: u32, height: u32) -> Result<usize, FrameError> {
    let n = u64::from(width) * u64::from(height);
    if n == 0 || n > MAX_PIXELS {
        return Err(FrameError::BadSize { width, height });
    }
    usize::try_from(n).map_err(|_| FrameError::BadSize { width, height })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> DepthFrame {
        DepthFrame {
            seq: u64::MAX - 1,
            stamp_us: 1_765_000_000_123_456,
            width: 3,
            height: 2,
            pixels: DepthPixels::Millimetres(vec![0, 1, 2, 1000, 65535, 7]),
        }
    }

    #[test]
    fn round_trips_both_encodings() {
        let f = frame();
        let bytes = f.encode().unwrap();
        assert_eq!(bytes.len(), HEADER_LEN + 12);
        assert_eq!(&bytes[..4], b"PFDF");
        assert_eq!(DepthFrame::decode(&bytes).unwrap(), f);
        let g = DepthFrame {
            pixels: DepthPixels::Metres(vec![0.5, 1.25, -0.0, 3.0, 1e-3, 2.0]),
            ..frame()
        };
        assert_eq!(DepthFrame::decode(&g.encode().unwrap()).unwrap(), g);
        let h = DepthFrame {
            pixels: DepthPixels::Metres(vec![f32::NAN; 6]),
            ..frame()
        };
        let back = DepthFrame::decode(&h.encode().unwrap()).unwrap();
        assert!(matches!(back.pixels, DepthPixels::Metres(p) if p.iter().all(|v| v.is_nan())));
    }

    #[test]
    fn header_fields_are_little_endian_at_their_offsets() {
        let bytes = frame().encode().unwrap();
        assert_eq!(u16::from_le_bytes([bytes[4], bytes[5]]), 1);
        assert_eq!(u32::from_le_bytes([bytes[22], bytes[23], bytes[24], bytes[25]]), 3);
        assert_eq!(u32::from_le_bytes([bytes[26], bytes[27], bytes[28], bytes[29]]), 2);
        assert_eq!(bytes[30], 1);
        assert_eq!(u16::from_le_bytes([bytes[31 + 6], bytes[31 + 7]]), 1000);
    }

    proptest::proptest! {
        /// The bulk pixel copy against the layout written out pixel by pixel.
        #[test]
        fn pixels_are_little_endian_row_major(mm in proptest::collection::vec(proptest::num::u16::ANY, 6), m in proptest::collection::vec(proptest::num::f32::ANY, 6)) {
            let f = DepthFrame { pixels: DepthPixels::Millimetres(mm.clone()), ..frame() };
            let bytes = f.encode().unwrap();
            let want: Vec<u8> = mm.iter().flat_map(|v| v.to_le_bytes()).collect();
            proptest::prop_assert_eq!(&bytes[HEADER_LEN..], &want[..]);
            proptest::prop_assert_eq!(DepthFrame::decode(&bytes).unwrap(), f);
            let g = DepthFrame { pixels: DepthPixels::Metres(m.clone()), ..frame() };
            let bytes = g.encode().unwrap();
            let want: Vec<u8> = m.iter().flat_map(|v| v.to_le_bytes()).collect();
            proptest::prop_assert_eq!(&bytes[HEADER_LEN..], &want[..]);
            let DepthPixels::Metres(back) = DepthFrame::decode(&bytes).unwrap().pixels else { panic!("not metres") };
            proptest::prop_assert!(back.iter().zip(&m).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn malformed_frames_are_named() {
        let good = frame().encode().unwrap();
        assert_eq!(DepthFrame::decode(&good[..10]), Err(FrameError::TooShort { len: 10 }));
        let mut b = good.clone();
        b[0] = b'X';
        assert!(matches!(DepthFrame::decode(&b), Err(FrameError::BadMagic { .. })));
        let mut b = good.clone();
        b[4] = 2;
        assert_eq!(DepthFrame::decode(&b), Err(FrameError::BadVersion { found: 2 }));
        let mut b = good.clone();
        b[30] = 3;
        assert_eq!(DepthFrame::decode(&b), Err(FrameError::UnknownEncoding { found: 3 }));
        let b = &good[..good.len() - 1];
        assert!(matches!(DepthFrame::decode(b), Err(FrameError::LengthMismatch { found, .. }) if found == good.len() - 1));
        let mut b = good.clone();
        b[22..26].copy_from_slice(&u32::MAX.to_le_bytes());
        b[26..30].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(DepthFrame::decode(&b), Err(FrameError::BadSize { .. })));
        let mut b = good;
        b[22..26].copy_from_slice(&0u32.to_le_bytes());
        assert!(matches!(DepthFrame::decode(&b), Err(FrameError::BadSize { width: 0, .. })));
        let wrong = DepthFrame { width: 4, ..frame() };
        assert!(matches!(wrong.encode(), Err(FrameError::LengthMismatch { .. })));
    }
}
