//! Simulated depth camera: a stand-in for the Azure Kinect on the robot's flange.
//!
//! # Conventions
//!
//! * **Camera frame** C: OpenCV convention — x right, y down, z forward along the optical axis.
//!   The renderer takes the camera pose in the world frame W as an `Isometry3<f64>` mapping
//!   camera-frame coordinates to W (`p_w = camera_pose_w * p_c`); [`look_at`] builds one.
//! * **Pixel coordinates**: OpenCV convention as well — the centre of pixel (u, v) (column u, row
//!   v, from the top-left corner) sits at the continuous image coordinate (u, v), so a camera-frame
//!   point p projects to `(fx·x/z + cx, fy·y/z + cy)` and lands in pixel
//!   `(round(·), round(·))`. The renderer samples every pixel at its centre: pixel (u, v) shows what
//!   the ray through `((u − cx)/fx, (v − cy)/fy, 1)` hits first. With this convention an image whose
//!   principal point is centred has `cx = (width − 1)/2`, which is what the presets use.
//! * **Depth** is the camera-frame Z coordinate of the surface point (not the length of the ray), in
//!   millimetres, as a `u16`; 0 means "no reading". Images are row-major, `data[v·width + u]`.
//!
//! # Rendering
//!
//! [`Renderer::render`] rasterises every triangle of every [`Mesh`] into a z-buffer (triangles are
//! double-sided, so the ply is seen from either side). Triangles are clipped against the near plane
//! z = [`NEAR_PLANE_M`], the pixels a triangle covers are found per row from its three edge functions,
//! and each covered pixel gets the exact ray/plane intersection depth (equivalently: 1/z interpolated
//! linearly in screen space, so a plane renders exactly). For each pixel the renderer also keeps the
//! incidence angle between the viewing ray and the surface normal and which mesh was hit; the
//! [`SensorModel`] then turns this ideal image into a realistic one (range window, grazing-angle
//! dropouts, "dark spots" on reflective material, depth-dependent Gaussian noise, 1 mm quantisation).
//! All randomness comes from the `seed` argument: the same scene and seed give a bit-identical
//! image, different seeds give different noise. The renderer allocates only in [`Renderer::new`].

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::rng::{GOLDEN_GAMMA, SplitMix64, mix64, unit_hash};

/// Near clipping plane of the renderer, metres along the optical axis. Geometry closer than this is
/// clipped away (the sensor's minimum range is far beyond it anyway).
pub const NEAR_PLANE_M: f64 = 0.05;

/// Largest image side [`Intrinsics::validate`] accepts, pixels.
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Largest depth a `u16` millimetre image can hold, metres.
pub const MAX_DEPTH_M: f64 = 65.535;

/// Names accepted by [`Intrinsics::preset`].
pub const PRESET_NAMES: &[&str] = &["nfov_2x2binned", "wfov_2x2binned"];

/// Errors of the camera module. Every variant names the offending value, field or path.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// An intrinsics field is out of range or not finite.
    #[error("invalid camera intrinsics: {field} = {value}")]
    InvalidIntrinsics {
        /// The offending field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// [`Intrinsics::preset`] got a name that is not in [`PRESET_NAMES`].
    #[error("unknown camera intrinsics preset {name:?} (known: nfov_2x2binned, wfov_2x2binned)")]
    UnknownPreset {
        /// The name asked for.
        name: String,
    },
    /// A sensor-model field is out of range or not finite.
    #[error("invalid sensor model: {field} = {value}")]
    InvalidSensorModel {
        /// The offending field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// The camera pose contains a NaN or infinity.
    #[error("camera pose is not finite: {pose:?}")]
    NonFinitePose {
        /// The pose given.
        pose: Isometry3<f64>,
    },
    /// [`look_at`] cannot build a pose from its arguments.
    #[error("look_at: {reason}")]
    DegenerateLookAt {
        /// What is wrong (eye equals target, up parallel to the viewing direction, non-finite input).
        reason: &'static str,
    },
    /// A mesh vertex contains a NaN or infinity.
    #[error("mesh {mesh}: vertex {vertex} is not finite: {value:?}")]
    NonFiniteVertex {
        /// Index of the mesh in the slice given to the renderer.
        mesh: usize,
        /// Index of the vertex.
        vertex: usize,
        /// The vertex.
        value: Point3<f64>,
    },
    /// A triangle references a vertex that does not exist.
    #[error("mesh {mesh}: triangle {triangle} references vertex {index} but the mesh has {vertex_count} vertices")]
    VertexIndexOutOfRange {
        /// Index of the mesh.
        mesh: usize,
        /// Index of the triangle.
        triangle: usize,
        /// The bad vertex index.
        index: u32,
        /// Number of vertices of the mesh.
        vertex_count: usize,
    },
    /// A surface reflectivity is outside [0, 1] or not finite.
    #[error("mesh {mesh}: reflectivity {value} is outside [0, 1]")]
    InvalidReflectivity {
        /// Index of the mesh.
        mesh: usize,
        /// The reflectivity.
        value: f64,
    },
    /// More meshes than the per-pixel mesh index can hold.
    #[error("too many meshes: {count}")]
    TooManyMeshes {
        /// Number of meshes given.
        count: usize,
    },
    /// The output image does not have the renderer's size.
    #[error("depth image is {width}x{height} with {len} pixels, expected {expected_width}x{expected_height}")]
    ImageSizeMismatch {
        /// Width of the image given.
        width: u32,
        /// Height of the image given.
        height: u32,
        /// Length of its data.
        len: usize,
        /// Width expected.
        expected_width: u32,
        /// Height expected.
        expected_height: u32,
    },
    /// A depth image's data length is not width × height.
    #[error("depth image data has {len} pixels but {width}x{height} needs {expected}")]
    ImageDataLength {
        /// Width of the image.
        width: u32,
        /// Height of the image.
        height: u32,
        /// Length of its data.
        len: usize,
        /// width × height.
        expected: u64,
    },
    /// [`DepthImage::write_colour_png`] got an empty depth range.
    #[error("colour range: min_mm = {min_mm} must be below max_mm = {max_mm}")]
    InvalidColourRange {
        /// Lower end of the range.
        min_mm: u16,
        /// Upper end of the range.
        max_mm: u16,
    },
    /// Opening or creating a file failed.
    #[error("{}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The PNG encoder failed.
    #[error("{}: PNG encoding failed", .path.display())]
    PngEncode {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: png::EncodingError,
    },
    /// The file is not a readable PNG.
    #[error("{}: PNG decoding failed", .path.display())]
    PngDecode {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: png::DecodingError,
    },
    /// The PNG is not a 16-bit single-channel depth image.
    #[error("{}: expected a 16-bit grayscale PNG (16UC1), found {found}", .path.display())]
    PngFormat {
        /// The file.
        path: PathBuf,
        /// What the file holds instead.
        found: String,
    },
}

// ---------------------------------------------------------------------------------------------------
// Intrinsics
// ---------------------------------------------------------------------------------------------------

/// Pinhole camera intrinsics, in pixels, with the pixel convention of the module docs (pixel centres
/// at integer coordinates, as in OpenCV). No lens distortion is modelled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// A named preset; see [`PRESET_NAMES`].
    ///
    /// These are **nominal** values for the Azure Kinect depth camera, not a calibration: a real
    /// unit's factory calibration differs by a few pixels and has lens distortion, which is not
    /// modelled here.
    ///
    /// * `"nfov_2x2binned"`: the narrow-field-of-view 2×2 binned mode, 320×288, fx = fy = 252
    ///   (half the ≈ 504 px of the unbinned 640×576 mode), principal point centred.
    /// * `"wfov_2x2binned"`: the wide-field-of-view 2×2 binned mode, 512×512, fx = fy = 252,
    ///   principal point centred. The real mode is a fisheye (≈ 120° field of view); here it is
    ///   treated as a pinhole, which gives ≈ 91° across the image.
    pub fn preset(name: &str) -> Result<Intrinsics, CameraError> {
        match name {
            "nfov_2x2binned" => Ok(Intrinsics {
                width: 320,
                height: 288,
                fx: 252.0,
                fy: 252.0,
                cx: 159.5,
                cy: 143.5,
            }),
            "wfov_2x2binned" => Ok(Intrinsics {
                width: 512,
                height: 512,
                fx: 252.0,
                fy: 252.0,
                cx: 255.5,
                cy: 255.5,
            }),
            _ => Err(CameraError::UnknownPreset { name: name.to_string() }),
        }
    }

    /// Checks every field: width and height in 1..=[`MAX_IMAGE_SIDE`], fx and fy finite and > 0, cx and
    /// cy finite. The error names the first bad field.
    pub fn validate(&self) -> Result<(), CameraError> {
        let bad = |field: &'static str, value: f64| Err(CameraError::InvalidIntrinsics { field, value });
        if self.width == 0 || self.width > MAX_IMAGE_SIDE {
            return bad("width", f64::from(self.width));
        }
        if self.height == 0 || self.height > MAX_IMAGE_SIDE {
            return bad("height", f64::from(self.height));
        }
        for (field, value) in [("fx", self.fx), ("fy", self.fy)] {
            if !(value.is_finite() && value > 0.0) {
                return bad(field, value);
            }
        }
        for (field, value) in [("cx", self.cx), ("cy", self.cy)] {
            if !value.is_finite() {
                return bad(field, value);
            }
        }
        Ok(())
    }

    /// Projects a camera-frame point to continuous pixel coordinates; `None` if it is not in front of
    /// the camera (z ≤ 0) or not finite.
    pub fn project(&self, p_c: &Point3<f64>) -> Option<Point2<f64>> {
        if !p_c.coords.iter().all(|c| c.is_finite()) || p_c.z <= 0.0 {
            return None;
        }
        Some(Point2::new(self.fx * p_c.x / p_c.z + self.cx, self.fy * p_c.y / p_c.z + self.cy))
    }

    /// The camera-frame point at depth `z` (camera-frame Z, metres) seen at continuous pixel
    /// coordinates (u, v): the inverse of [`Intrinsics::project`].
    pub fn back_project(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        Point3::new((u - self.cx) / self.fx * z, (v - self.cy) / self.fy * z, z)
    }
}

/// Builds a camera pose (camera frame → W, OpenCV axes) for a camera at `eye` looking at `target`,
/// with the image's "up" (−y of the camera) as close to `up` as possible.
///
/// Errors if an argument is not finite, `eye == target`, or `up` is (nearly) parallel to the viewing
/// direction.
pub fn look_at(eye: Point3<f64>, target: Point3<f64>, up: Vector3<f64>) -> Result<Isometry3<f64>, CameraError> {
    if !(eye
        .coords
        .iter()
        .chain(target.coords.iter())
        .chain(up.iter())
        .all(|c| c.is_finite()))
    {
        return Err(CameraError::DegenerateLookAt {
            reason: "an argument is not finite",
        });
    }
    let forward = target - eye;
    let dist = forward.norm();
    if dist <= 1e-12 {
        return Err(CameraError::DegenerateLookAt {
            reason: "eye and target coincide",
        });
    }
    let z = forward / dist;
    let x = z.cross(&up);
    let xn = x.norm();
    if up.norm() <= 0.0 || xn <= 1e-9 * up.norm() {
        return Err(CameraError::DegenerateLookAt {
            reason: "up is zero or parallel to the viewing direction",
        });
    }
    let x = x / xn;
    let y = z.cross(&x);
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Ok(Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

// ---------------------------------------------------------------------------------------------------
// Depth image
// ---------------------------------------------------------------------------------------------------

/// A depth image in millimetres (16UC1): row-major, `data[v·width + u]`, 0 = no reading.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DepthImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Pixels, row-major; must have `width·height` entries.
    pub data: Vec<u16>,
}

impl DepthImage {
    /// An all-zero (no reading) image.
    pub fn new(width: u32, height: u32) -> DepthImage {
        DepthImage {
            width,
            height,
            data: vec![0; width as usize * height as usize],
        }
    }

    /// The pixel at column `u`, row `v`; `None` outside the image (or if `data` is too short).
    pub fn get(&self, u: u32, v: u32) -> Option<u16> {
        if u >= self.width || v >= self.height {
            return None;
        }
        self.data.get(v as usize * self.width as usize + u as usize).copied()
    }

    /// Number of pixels with a reading (non-zero).
    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|&&d| d != 0).count()
    }

    fn check_len(&self) -> Result<(), CameraError> {
        let expected = u64::from(self.width) * u64::from(self.height);
        if self.width == 0 || self.height == 0 || self.data.len() as u64 != expected {
            return Err(CameraError::ImageDataLength {
                width: self.width,
                height: self.height,
                len: self.data.len(),
                expected,
            });
        }
        Ok(())
    }

    /// Writes the image as a 16-bit grayscale PNG in millimetres (the REP 118 16UC1 convention; PNG
    /// stores the samples big-endian).
    pub fn write_png(&self, path: impl AsRef<Path>) -> Result<(), CameraError> {
        let path = path.as_ref();
        self.check_len()?;
        let bytes: Vec<u8> = self.data.iter().flat_map(|d| d.to_be_bytes()).collect();
        write_png_bytes(
            path,
            self.width,
            self.height,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            &bytes,
        )
    }

    /// Reads a 16-bit grayscale PNG written by [`DepthImage::write_png`] (or any 16UC1 PNG). Any
    /// other PNG format (8-bit, colour, alpha) or a non-PNG file is an error naming the path.
    pub fn read_png(path: impl AsRef<Path>) -> Result<DepthImage, CameraError> {
        use plyfollow_io::depth_png::{self, DepthPngError};
        let img = depth_png::read(path).map_err(|e| match e {
            DepthPngError::Io { path, source } => CameraError::Io { path, source },
            DepthPngError::Decode { path, source } => CameraError::PngDecode { path, source },
            DepthPngError::Format { path, found } => CameraError::PngFormat { path, found },
        })?;
        Ok(DepthImage {
            width: img.width,
            height: img.height,
            data: img.data,
        })
    }

    /// Writes an 8-bit RGB false-colour picture of the image (for figures): depths from `min_mm`
    /// (dark purple) to `max_mm` (yellow) are mapped through the viridis colormap (a 17-entry table,
    /// interpolated linearly), depths outside the range are clamped to its ends, and 0 (no reading)
    /// is black.
    pub fn write_colour_png(&self, path: impl AsRef<Path>, min_mm: u16, max_mm: u16) -> Result<(), CameraError> {
        let path = path.as_ref();
        self.check_len()?;
        if min_mm >= max_mm {
            return Err(CameraError::InvalidColourRange { min_mm, max_mm });
        }
        let span = f64::from(max_mm - min_mm);
        let mut bytes = Vec::with_capacity(self.data.len() * 3);
        for &d in &self.data {
            if d == 0 {
                bytes.extend_from_slice(&[0, 0, 0]);
            } else {
                let t = (f64::from(d.clamp(min_mm, max_mm) - min_mm) / span).clamp(0.0, 1.0);
                bytes.extend_from_slice(&viridis(t));
            }
        }
        write_png_bytes(path, self.width, self.height, png::ColorType::Rgb, png::BitDepth::Eight, &bytes)
    }
}

fn write_png_bytes(
    path: &Path,
    width: u32,
    height: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    bytes: &[u8],
) -> Result<(), CameraError> {
    let file = File::create(path).map_err(|source| CameraError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_color(color);
    encoder.set_depth(depth);
    // fdeflate: about 25× faster than the default for depth images, files about 15 % larger
    // (a dataset writes one per shot; see BENCHMARKS.md).
    encoder.set_compression(png::Compression::Fast);
    let enc_err = |source| CameraError::PngEncode {
        path: path.to_path_buf(),
        source,
    };
    let mut writer = encoder.write_header().map_err(enc_err)?;
    writer.write_image_data(bytes).map_err(enc_err)?;
    writer.finish().map_err(enc_err)
}

/// Viridis (matplotlib), sampled at 17 equally spaced points.
const VIRIDIS: [[u8; 3]; 17] = [
    [0x44, 0x01, 0x54],
    [0x48, 0x18, 0x6a],
    [0x47, 0x2d, 0x7b],
    [0x42, 0x40, 0x86],
    [0x3b, 0x52, 0x8b],
    [0x33, 0x63, 0x8d],
    [0x2c, 0x72, 0x8e],
    [0x26, 0x82, 0x8e],
    [0x21, 0x91, 0x8c],
    [0x1f, 0xa0, 0x88],
    [0x28, 0xae, 0x80],
    [0x3f, 0xbc, 0x73],
    [0x5e, 0xc9, 0x62],
    [0x84, 0xd4, 0x4b],
    [0xad, 0xdc, 0x30],
    [0xd8, 0xe2, 0x19],
    [0xfd, 0xe7, 0x25],
];

fn viridis(t: f64) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0) * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |k: usize| (f64::from(a[k]) * (1.0 - f) + f64::from(b[k]) * f).round().clamp(0.0, 255.0) as u8;
    [mix(0), mix(1), mix(2)]
}

// ---------------------------------------------------------------------------------------------------
// Scene input
// ---------------------------------------------------------------------------------------------------

/// Optical property of a surface, as far as the sensor model cares.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Surface {
    /// 0 = matte (cotton, skin, floor), 1 = very reflective (carbon-fibre prepreg). Reflective
    /// surfaces lose pixels ("dark spots") when seen at an inclination; see [`SensorModel`].
    pub reflectivity: f64,
}

impl Surface {
    /// A matte surface (reflectivity 0).
    pub const MATTE: Surface = Surface { reflectivity: 0.0 };
}

/// A triangle mesh borrowed from its owner (the ply simulation, the person, the floor), in W.
/// Triangles are double-sided; winding does not matter.
#[derive(Debug, Clone, Copy)]
pub struct Mesh<'a> {
    /// Vertex positions in W, metres.
    pub vertices: &'a [Point3<f64>],
    /// Triangles as indices into `vertices`.
    pub triangles: &'a [[u32; 3]],
    /// Surface property of the whole mesh.
    pub surface: Surface,
}

/// A mesh that owns its data (for simple scene parts: the floor, the person's body boxes).
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedMesh {
    /// Vertex positions in W, metres.
    pub vertices: Vec<Point3<f64>>,
    /// Triangles as indices into `vertices`.
    pub triangles: Vec<[u32; 3]>,
    /// Surface property of the whole mesh.
    pub surface: Surface,
}

impl OwnedMesh {
    /// Borrows it as a [`Mesh`] for the renderer.
    pub fn as_mesh(&self) -> Mesh<'_> {
        Mesh {
            vertices: &self.vertices,
            triangles: &self.triangles,
            surface: self.surface,
        }
    }

    /// A box with the given half extents along its own axes, placed by `pose` (box frame → W):
    /// 8 vertices, 12 triangles wound counter-clockwise seen from outside.
    pub fn cuboid(pose: &Isometry3<f64>, half_extents: Vector3<f64>, surface: Surface) -> OwnedMesh {
        let h = half_extents;
        // Vertex index = 4·ix + 2·iy + iz, with i = 0 for the −h side and 1 for the +h side.
        let vertices = (0..8u32)
            .map(|i| {
                let s = |bit: u32| if i & bit != 0 { 1.0 } else { -1.0 };
                pose * Point3::new(s(4) * h.x, s(2) * h.y, s(1) * h.z)
            })
            .collect();
        let triangles = vec![
            [0, 1, 3],
            [0, 3, 2], // −x
            [4, 6, 7],
            [4, 7, 5], // +x
            [0, 4, 5],
            [0, 5, 1], // −y
            [2, 3, 7],
            [2, 7, 6], // +y
            [0, 2, 6],
            [0, 6, 4], // −z
            [1, 5, 7],
            [1, 7, 3], // +z
        ];
        OwnedMesh {
            vertices,
            triangles,
            surface,
        }
    }

    /// A planar quadrilateral from four corners in order around its boundary (two triangles:
    /// 0-1-2 and 0-2-3). Used for the floor.
    pub fn quad(corners: [Point3<f64>; 4], surface: Surface) -> OwnedMesh {
        OwnedMesh {
            vertices: corners.to_vec(),
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            surface,
        }
    }
}

// ---------------------------------------------------------------------------------------------------
// Sensor model
// ---------------------------------------------------------------------------------------------------

/// What turns the ideal z-buffer into a realistic depth image. The defaults ([`Default`]) are
/// Azure-Kinect-like, nominal values, not measured on a unit: the range window of the WFOV 2×2
/// binned mode (see [`SensorModel::azure_kinect`] for the other one) and a noise of 2 mm at 1 m
/// (the spec allows a random error up to 17 mm σ). Missing fields in a TOML table take the
/// default.
///
/// Per pixel, in this order:
/// 0. **Flying pixels** (mixed returns at depth edges, as time-of-flight sensors give them):
///    where one of the four neighbours' true depths differs from the pixel's by more than
///    `flying_pixel_min_jump_m`, the pixel reads, with probability `flying_pixel_probability`, a
///    depth drawn uniformly between its own and that neighbour's (the neighbour with the largest
///    jump; a neighbour that sees nothing does not count). Off by default (probability 0).
/// 1. **Range window**: a true depth outside `[min_range_m, max_range_m]` reads 0. (Azure Kinect
///    operating ranges: WFOV 2×2 binned 0.25–2.88 m, NFOV 2×2 binned 0.5–5.46 m.)
/// 2. **Grazing incidence**: with θ the angle between the viewing ray and the surface normal, the
///    pixel is lost with a probability that rises smoothly from 0 at
///    `grazing_angle_deg − grazing_band_deg/2` to 1 at `grazing_angle_deg + grazing_band_deg/2`
///    (capped at 90°; a hard cut at `grazing_angle_deg` when the band is 0).
/// 3. **Dark spots** (seen on the carbon-fibre prepreg): on a surface of reflectivity r the pixel
///    is lost where a seeded, spatially smooth value-noise field n(u, v) ∈ [0, 1) (uniform values on
///    a lattice of spacing `dark_spot_cell_px` pixels, blended with smoothstep weights) is below
///    p = `dark_spot_strength` · r · s(θ), with s rising smoothly from 0 at `dark_spot_start_deg`
///    to 1 at `dark_spot_full_deg`. The field is mapped through its own distribution function, so
///    it is close to uniform and about a fraction p of such pixels is lost; thresholding a smooth
///    field gives blobs rather than salt noise, and the pixels lost at a lower p are a subset of
///    those lost at a higher p (same seed).
///
///    Both ramps are smoothsteps in cos θ between the cosines of their two angles (no `acos` per
///    pixel); the field lives in image space, so the spots move with the noise seed, not with the
///    material.
/// 4. **Noise**: Gaussian with σ(z) = `noise_a_mm` + `noise_b_mm_per_m2` · z² (z in m, σ in mm),
///    independent per pixel.
/// 5. **Quantisation**: rounded to the nearest millimetre; a result outside 1..=65535 mm reads 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorModel {
    /// Nearest depth with a reading, metres (default 0.25).
    pub min_range_m: f64,
    /// Farthest depth with a reading, metres (default 2.88).
    pub max_range_m: f64,
    /// Depth-independent part of the noise σ, mm (default 0.5).
    pub noise_a_mm: f64,
    /// Quadratic part of the noise σ, mm per m² (default 1.5: σ = 2 mm at 1 m, 6.5 mm at 2 m).
    pub noise_b_mm_per_m2: f64,
    /// Centre of the grazing-incidence band, degrees (default 80).
    pub grazing_angle_deg: f64,
    /// Width of the soft band around `grazing_angle_deg`, degrees (default 4).
    pub grazing_band_deg: f64,
    /// Incidence angle where dark spots start on reflective surfaces, degrees (default 25).
    pub dark_spot_start_deg: f64,
    /// Incidence angle where the dark-spot probability reaches its full value, degrees (default 65).
    pub dark_spot_full_deg: f64,
    /// Dark-spot probability at reflectivity 1 and full inclination, in [0, 1] (default 0.6).
    pub dark_spot_strength: f64,
    /// Size of the dark-spot blobs: lattice spacing of the value noise, pixels (default 12).
    pub dark_spot_cell_px: f64,
    /// Probability that a pixel at a depth edge reads a mixed depth, in [0, 1] (default 0: off).
    pub flying_pixel_probability: f64,
    /// Smallest jump of true depth to a neighbour that makes a depth edge, metres (default 0.05).
    pub flying_pixel_min_jump_m: f64,
}

impl Default for SensorModel {
    fn default() -> Self {
        SensorModel {
            min_range_m: 0.25,
            max_range_m: 2.88,
            noise_a_mm: 0.5,
            noise_b_mm_per_m2: 1.5,
            grazing_angle_deg: 80.0,
            grazing_band_deg: 4.0,
            dark_spot_start_deg: 25.0,
            dark_spot_full_deg: 65.0,
            dark_spot_strength: 0.6,
            dark_spot_cell_px: 12.0,
            flying_pixel_probability: 0.0,
            flying_pixel_min_jump_m: 0.05,
        }
    }
}

impl SensorModel {
    /// No noise, no dropouts, the widest range window (0 to [`MAX_DEPTH_M`]): the ideal z-buffer,
    /// rounded to millimetres.
    pub fn ideal() -> SensorModel {
        SensorModel {
            min_range_m: 0.0,
            max_range_m: MAX_DEPTH_M,
            noise_a_mm: 0.0,
            noise_b_mm_per_m2: 0.0,
            grazing_angle_deg: 90.0,
            grazing_band_deg: 0.0,
            dark_spot_strength: 0.0,
            ..SensorModel::default()
        }
    }

    /// The defaults with the operating range of an Azure Kinect mode named as in [`PRESET_NAMES`]:
    /// `"nfov_2x2binned"` 0.5–5.46 m, `"wfov_2x2binned"` 0.25–2.88 m (the nominal ranges of the
    /// Azure Kinect hardware specification).
    pub fn azure_kinect(mode: &str) -> Result<SensorModel, CameraError> {
        let (min_range_m, max_range_m) = match mode {
            "nfov_2x2binned" => (0.5, 5.46),
            "wfov_2x2binned" => (0.25, 2.88),
            _ => return Err(CameraError::UnknownPreset { name: mode.to_string() }),
        };
        Ok(SensorModel {
            min_range_m,
            max_range_m,
            ..SensorModel::default()
        })
    }

    /// The noise σ at depth `z_m` metres, millimetres.
    pub fn sigma_mm(&self, z_m: f64) -> f64 {
        self.noise_a_mm + self.noise_b_mm_per_m2 * z_m * z_m
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), CameraError> {
        let bad = |field: &'static str, value: f64| Err(CameraError::InvalidSensorModel { field, value });
        if !(self.min_range_m.is_finite() && self.min_range_m >= 0.0) {
            return bad("min_range_m", self.min_range_m);
        }
        if !(self.max_range_m.is_finite() && self.max_range_m > self.min_range_m && self.max_range_m <= MAX_DEPTH_M) {
            return bad("max_range_m", self.max_range_m);
        }
        for (field, value) in [("noise_a_mm", self.noise_a_mm), ("noise_b_mm_per_m2", self.noise_b_mm_per_m2)] {
            if !(value.is_finite() && value >= 0.0) {
                return bad(field, value);
            }
        }
        if !(self.grazing_angle_deg > 0.0 && self.grazing_angle_deg <= 90.0) {
            return bad("grazing_angle_deg", self.grazing_angle_deg);
        }
        if !(self.grazing_band_deg >= 0.0 && self.grazing_band_deg / 2.0 <= self.grazing_angle_deg) {
            return bad("grazing_band_deg", self.grazing_band_deg);
        }
        if !(self.dark_spot_start_deg >= 0.0 && self.dark_spot_start_deg < 90.0) {
            return bad("dark_spot_start_deg", self.dark_spot_start_deg);
        }
        if !(self.dark_spot_full_deg > self.dark_spot_start_deg && self.dark_spot_full_deg <= 90.0) {
            return bad("dark_spot_full_deg", self.dark_spot_full_deg);
        }
        if !(self.dark_spot_strength >= 0.0 && self.dark_spot_strength <= 1.0) {
            return bad("dark_spot_strength", self.dark_spot_strength);
        }
        if !(self.dark_spot_cell_px >= 1.0 && self.dark_spot_cell_px <= 1e6) {
            return bad("dark_spot_cell_px", self.dark_spot_cell_px);
        }
        if !(0.0..=1.0).contains(&self.flying_pixel_probability) {
            return bad("flying_pixel_probability", self.flying_pixel_probability);
        }
        if !(self.flying_pixel_min_jump_m.is_finite() && self.flying_pixel_min_jump_m > 0.0) {
            return bad("flying_pixel_min_jump_m", self.flying_pixel_min_jump_m);
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------------
// Renderer
// ---------------------------------------------------------------------------------------------------

/// No mesh hit this pixel.
const NO_MESH: u32 = u32::MAX;

/// Tolerance of the coverage test, pixels: a pixel centre this close outside a triangle
/// edge still counts as covered, so that triangles sharing an edge leave no cracks.
const EDGE_TOLERANCE_PX: f64 = 1e-7;

/// Z-buffer renderer of depth images. Owns all its buffers; allocates only in [`Renderer::new`].
#[derive(Clone)]
pub struct Renderer {
    intrinsics: Intrinsics,
    width: usize,
    height: usize,
    /// (u − cx)/fx per column.
    ray_x: Vec<f64>,
    /// (v − cy)/fy per row.
    ray_y: Vec<f64>,
    /// 1/|ray| per pixel, ray = (ray_x, ray_y, 1).
    inv_ray_len: Vec<f64>,
    /// 1/z of the nearest surface per pixel; 0 = nothing.
    inv_depth: Vec<f64>,
    /// |n·ray| per pixel (unit normal, ray = (ray_x, ray_y, 1)): cos of the incidence angle times
    /// |ray|.
    cos_incidence: Vec<f32>,
    /// Index of the mesh seen per pixel, [`NO_MESH`] = none.
    mesh_index: Vec<u32>,
    /// Dark-spot value-noise lattice, (width + 2)·(height + 2) nodes at most.
    lattice: Vec<f64>,
}

/// A camera-frame plane n·p = d with unit n, stored as n and 1/d.
#[derive(Clone, Copy)]
struct Plane {
    n: Vector3<f64>,
    inv_d: f64,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("intrinsics", &self.intrinsics)
            .finish_non_exhaustive()
    }
}

impl Renderer {
    /// A renderer for images of the given intrinsics (validated).
    pub fn new(intrinsics: Intrinsics) -> Result<Renderer, CameraError> {
        intrinsics.validate()?;
        let width = intrinsics.width as usize;
        let height = intrinsics.height as usize;
        let ray_x: Vec<f64> = (0..width).map(|u| (u as f64 - intrinsics.cx) / intrinsics.fx).collect();
        let ray_y: Vec<f64> = (0..height).map(|v| (v as f64 - intrinsics.cy) / intrinsics.fy).collect();
        let mut inv_ray_len = Vec::with_capacity(width * height);
        for y in &ray_y {
            for x in &ray_x {
                inv_ray_len.push(1.0 / (x * x + y * y + 1.0).sqrt());
            }
        }
        let n = width * height;
        Ok(Renderer {
            intrinsics,
            width,
            height,
            ray_x,
            ray_y,
            inv_ray_len,
            inv_depth: vec![0.0; n],
            cos_incidence: vec![0.0; n],
            mesh_index: vec![NO_MESH; n],
            lattice: vec![0.0; (width + 2) * (height + 2)],
        })
    }

    /// The intrinsics this renderer was built for.
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.intrinsics
    }

    /// An all-zero image of the renderer's size, to render into.
    pub fn new_image(&self) -> DepthImage {
        DepthImage::new(self.intrinsics.width, self.intrinsics.height)
    }

    /// Index (into the `meshes` slice of the last successful render) of the mesh seen at pixel (u, v) before
    /// any sensor effect, e.g. for segmentation masks; `None` if nothing was hit or (u, v) is
    /// outside the image.
    pub fn mesh_at(&self, u: u32, v: u32) -> Option<usize> {
        let (u, v) = (u as usize, v as usize);
        if u >= self.width || v >= self.height {
            return None;
        }
        match self.mesh_index.get(v * self.width + u) {
            Some(&m) if m != NO_MESH => Some(m as usize),
            _ => None,
        }
    }

    /// Renders the scene seen from `camera_pose_w` (camera frame → W, OpenCV axes) through `sensor`
    /// into `out` (which must have the renderer's size). Deterministic in (`meshes`, pose, `sensor`,
    /// `seed`). On error `out` is left unchanged.
    pub fn render(
        &mut self,
        camera_pose_w: &Isometry3<f64>,
        meshes: &[Mesh<'_>],
        sensor: &SensorModel,
        seed: u64,
        out: &mut DepthImage,
    ) -> Result<(), CameraError> {
        sensor.validate()?;
        self.check_output(out)?;
        self.rasterise(camera_pose_w, meshes)?;
        self.apply_sensor(meshes, sensor, seed, out);
        Ok(())
    }

    /// [`Renderer::render`] with [`SensorModel::ideal`]: the exact z-buffer rounded to millimetres.
    pub fn render_ideal(&mut self, camera_pose_w: &Isometry3<f64>, meshes: &[Mesh<'_>], out: &mut DepthImage) -> Result<(), CameraError> {
        self.render(camera_pose_w, meshes, &SensorModel::ideal(), 0, out)
    }

    fn check_output(&self, out: &DepthImage) -> Result<(), CameraError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        if out.width != w || out.height != h || out.data.len() != self.width * self.height {
            return Err(CameraError::ImageSizeMismatch {
                width: out.width,
                height: out.height,
                len: out.data.len(),
                expected_width: w,
                expected_height: h,
            });
        }
        Ok(())
    }

    /// Validates the inputs, then fills the z-buffer, incidence and mesh-index buffers.
    fn rasterise(&mut self, camera_pose_w: &Isometry3<f64>, meshes: &[Mesh<'_>]) -> Result<(), CameraError> {
        let q = camera_pose_w.rotation.coords;
        if !(q.iter().chain(camera_pose_w.translation.vector.iter()).all(|c| c.is_finite())) {
            return Err(CameraError::NonFinitePose { pose: *camera_pose_w });
        }
        if meshes.len() >= NO_MESH as usize {
            return Err(CameraError::TooManyMeshes { count: meshes.len() });
        }
        for (mi, mesh) in meshes.iter().enumerate() {
            let r = mesh.surface.reflectivity;
            if !(0.0..=1.0).contains(&r) {
                return Err(CameraError::InvalidReflectivity { mesh: mi, value: r });
            }
            if let Some((vi, p)) = mesh
                .vertices
                .iter()
                .enumerate()
                .find(|(_, p)| !p.coords.iter().all(|c| c.is_finite()))
            {
                return Err(CameraError::NonFiniteVertex {
                    mesh: mi,
                    vertex: vi,
                    value: *p,
                });
            }
            let count = mesh.vertices.len();
            for (ti, tri) in mesh.triangles.iter().enumerate() {
                if let Some(&index) = tri.iter().find(|&&i| i as usize >= count) {
                    return Err(CameraError::VertexIndexOutOfRange {
                        mesh: mi,
                        triangle: ti,
                        index,
                        vertex_count: count,
                    });
                }
            }
        }

        self.inv_depth.fill(0.0);
        self.cos_incidence.fill(0.0);
        self.mesh_index.fill(NO_MESH);

        let world_to_cam = camera_pose_w.inverse();
        let rot = world_to_cam.rotation.to_rotation_matrix().into_inner();
        let trans = world_to_cam.translation.vector;
        for (mi, mesh) in meshes.iter().enumerate() {
            let id = mi as u32;
            for tri in mesh.triangles {
                let p = tri.map(|i| rot * mesh.vertices[i as usize].coords + trans);
                self.draw_triangle(p, id);
            }
        }
        Ok(())
    }

    /// Clips a camera-frame triangle against the near plane and rasterises what is left.
    fn draw_triangle(&mut self, p: [Vector3<f64>; 3], id: u32) {
        if p.iter().all(|v| v.z < NEAR_PLANE_M) {
            return;
        }
        let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
        let len = n.norm();
        if !len.is_finite() || len <= 0.0 {
            return;
        }
        let n = n / len;
        let d = n.dot(&p[0]);
        // A plane through the camera centre is seen edge-on: it covers no pixel area.
        if !d.is_finite() || d.abs() <= 1e-12 {
            return;
        }
        let plane = Plane { n, inv_d: 1.0 / d };

        // Sutherland–Hodgman against z ≥ near: at most 4 vertices.
        let mut poly = [Vector3::zeros(); 4];
        let mut count = 0;
        for i in 0..3 {
            let a = p[i];
            let b = p[(i + 1) % 3];
            let a_in = a.z >= NEAR_PLANE_M;
            let b_in = b.z >= NEAR_PLANE_M;
            if a_in {
                poly[count] = a;
                count += 1;
            }
            if a_in != b_in {
                let t = (NEAR_PLANE_M - a.z) / (b.z - a.z);
                let mut c = a + (b - a) * t;
                c.z = NEAR_PLANE_M;
                poly[count] = c;
                count += 1;
            }
        }
        let intr = self.intrinsics;
        let mut s = [[0.0f64; 2]; 4];
        for (si, v) in s.iter_mut().zip(&poly[..count]) {
            *si = [intr.fx * v.x / v.z + intr.cx, intr.fy * v.y / v.z + intr.cy];
        }
        for k in 1..count.saturating_sub(1) {
            self.fill_screen_triangle([s[0], s[k], s[k + 1]], plane, id);
        }
    }

    /// Fills the pixels whose centres lie inside a screen-space triangle.
    fn fill_screen_triangle(&mut self, mut t: [[f64; 2]; 3], plane: Plane, id: u32) {
        let area2 = (t[1][0] - t[0][0]) * (t[2][1] - t[0][1]) - (t[1][1] - t[0][1]) * (t[2][0] - t[0][0]);
        if !area2.is_finite() || area2.abs() <= 1e-12 {
            return;
        }
        if area2 < 0.0 {
            t.swap(1, 2);
        }
        let min_x = t[0][0].min(t[1][0]).min(t[2][0]);
        let max_x = t[0][0].max(t[1][0]).max(t[2][0]);
        let min_y = t[0][1].min(t[1][1]).min(t[2][1]);
        let max_y = t[0][1].max(t[1][1]).max(t[2][1]);
        let (wf, hf) = ((self.width - 1) as f64, (self.height - 1) as f64);
        if max_x < -EDGE_TOLERANCE_PX || max_y < -EDGE_TOLERANCE_PX || min_x > wf + EDGE_TOLERANCE_PX || min_y > hf + EDGE_TOLERANCE_PX {
            return;
        }
        let v0 = ceil_i((min_y - EDGE_TOLERANCE_PX).clamp(0.0, hf)) as usize;
        let v1 = floor_i((max_y + EDGE_TOLERANCE_PX).clamp(0.0, hf)) as usize;
        let u_lo = (min_x - EDGE_TOLERANCE_PX).clamp(0.0, wf);
        let u_hi = (max_x + EDGE_TOLERANCE_PX).clamp(0.0, wf);

        // Edge k from t[k] to t[k+1]: E(x, y) = a·x + b·y + c ≥ 0 inside (counter-clockwise in
        // y-down image coordinates after the swap above).
        let mut edges = [(0.0f64, 0.0f64, 0.0f64, 0.0f64); 3];
        for (k, e) in edges.iter_mut().enumerate() {
            let (p, q) = (t[k], t[(k + 1) % 3]);
            let a = -(q[1] - p[1]);
            let b = q[0] - p[0];
            let c = -(a * p[0] + b * p[1]);
            let tol = EDGE_TOLERANCE_PX * (a * a + b * b).sqrt();
            *e = (a, b, c, tol);
        }
        let (nx, ny, nz) = (plane.n.x, plane.n.y, plane.n.z);
        let inv_d = plane.inv_d;
        for v in v0..=v1 {
            let y = v as f64;
            // The span of x where all three edge functions are ≥ −tol.
            let mut lo = u_lo;
            let mut hi = u_hi;
            for &(a, b, c, tol) in &edges {
                let r = b * y + c + tol;
                if a > 0.0 {
                    lo = lo.max(-r / a);
                } else if a < 0.0 {
                    hi = hi.min(-r / a);
                } else if r < 0.0 {
                    hi = -1.0;
                }
            }
            // lo ≥ 0 and hi ≤ width − 1 here, so a non-empty span lies inside the image.
            let (lo, hi) = (ceil_i(lo), floor_i(hi));
            if hi < lo {
                continue;
            }
            let (u0, u1) = (lo as usize, hi as usize);
            let base = ny * self.ray_y[v] + nz;
            let row = v * self.width;
            let range = row + u0..row + u1 + 1;
            let depth = &mut self.inv_depth[range.clone()];
            let cos = &mut self.cos_incidence[range.clone()];
            let mesh = &mut self.mesh_index[range.clone()];
            let xs = &self.ray_x[u0..=u1];
            for (((dz, c), m), x) in depth.iter_mut().zip(cos.iter_mut()).zip(mesh.iter_mut()).zip(xs) {
                let den = nx * x + base;
                let w = den * inv_d;
                if w > *dz {
                    *dz = w;
                    *c = den.abs() as f32;
                    *m = id;
                }
            }
        }
    }

    /// Turns the z-buffer into the output image through the sensor model.
    /// The depth pixel (u, v) of true depth `z` reads under the flying-pixel step (see
    /// [`SensorModel`]): `z` itself away from depth edges or when the draw says no.
    fn flying_depth(&self, u: usize, v: usize, z: f64, sensor: &SensorModel, key: u64) -> f64 {
        let idx = v * self.width + u;
        let mut far = 0.0;
        let mut jump = sensor.flying_pixel_min_jump_m;
        let neighbours = [
            (u > 0).then(|| idx - 1),
            (u + 1 < self.width).then(|| idx + 1),
            (v > 0).then(|| idx - self.width),
            (v + 1 < self.height).then(|| idx + self.width),
        ];
        for n in neighbours.into_iter().flatten() {
            let w = self.inv_depth[n];
            if w > 0.0 && (1.0 / w - z).abs() > jump {
                jump = (1.0 / w - z).abs();
                far = 1.0 / w;
            }
        }
        if far == 0.0 || unit_hash(key, 2 * idx as u64) >= sensor.flying_pixel_probability {
            return z;
        }
        z + (far - z) * unit_hash(key, 2 * idx as u64 + 1)
    }

    fn apply_sensor(&mut self, meshes: &[Mesh<'_>], sensor: &SensorModel, seed: u64, out: &mut DepthImage) {
        let noise_key = mix64(seed ^ 0x3c6e_f372_fe94_f82b);
        let drop_key = mix64(seed ^ 0x6a09_e667_f3bc_c908);
        let spot_key = mix64(seed ^ 0xbb67_ae85_84ca_a73b);
        let fly_key = mix64(seed ^ 0x3c6e_f372_fe94_f82c);
        let flying = sensor.flying_pixel_probability > 0.0;
        let noisy = sensor.noise_a_mm > 0.0 || sensor.noise_b_mm_per_m2 > 0.0;

        // Grazing band and dark-spot ramp, both as smoothsteps in cos θ between their two angles.
        let half_band = sensor.grazing_band_deg / 2.0;
        let cos_graze_lo = (sensor.grazing_angle_deg - half_band).to_radians().cos();
        let cos_graze_hi = (sensor.grazing_angle_deg + half_band).min(90.0).to_radians().cos();
        let inv_graze_span = if cos_graze_lo > cos_graze_hi {
            1.0 / (cos_graze_lo - cos_graze_hi)
        } else {
            f64::INFINITY
        };
        let cos_spot_start = sensor.dark_spot_start_deg.to_radians().cos();
        let cos_spot_full = sensor.dark_spot_full_deg.to_radians().cos();
        let inv_spot_span = 1.0 / (cos_spot_start - cos_spot_full);
        let spot_on = sensor.dark_spot_strength > 0.0 && meshes.iter().any(|m| m.surface.reflectivity > 0.0);

        // Dark-spot value-noise lattice: one uniform value per lattice node covering the image.
        let inv_cell = 1.0 / sensor.dark_spot_cell_px;
        let lattice_w = ((self.width - 1) as f64 * inv_cell) as usize + 2;
        let lattice_h = ((self.height - 1) as f64 * inv_cell) as usize + 2;
        if spot_on {
            for j in 0..lattice_h {
                for i in 0..lattice_w {
                    self.lattice[j * lattice_w + i] = unit_hash(mix64(spot_key ^ i as u64), j as u64);
                }
            }
        }

        for v in 0..self.height {
            let gy = v as f64 * inv_cell;
            let j = gy as usize;
            let ty = smoothstep(gy - j as f64);
            let row = v * self.width;
            for u in 0..self.width {
                let idx = row + u;
                out.data[idx] = 0;
                let w = self.inv_depth[idx];
                if w <= 0.0 {
                    continue;
                }
                let mut z = 1.0 / w;
                if flying {
                    z = self.flying_depth(u, v, z, sensor, fly_key);
                }
                if z < sensor.min_range_m || z > sensor.max_range_m {
                    continue;
                }
                let cos = f64::from(self.cos_incidence[idx]) * self.inv_ray_len[idx];
                if cos < cos_graze_lo {
                    let p = smoothstep((cos_graze_lo - cos) * inv_graze_span);
                    if p >= 1.0 || unit_hash(drop_key, idx as u64) < p {
                        continue;
                    }
                }
                if spot_on && cos < cos_spot_start {
                    let refl = meshes.get(self.mesh_index[idx] as usize).map_or(0.0, |m| m.surface.reflectivity);
                    let p = if refl > 0.0 {
                        sensor.dark_spot_strength * refl * smoothstep((cos_spot_start - cos) * inv_spot_span)
                    } else {
                        0.0
                    };
                    if p > 0.0 {
                        let gx = u as f64 * inv_cell;
                        let i = gx as usize;
                        let tx = smoothstep(gx - i as f64);
                        let l = &self.lattice;
                        let (a, b) = (l[j * lattice_w + i], l[j * lattice_w + i + 1]);
                        let (c, d) = (l[(j + 1) * lattice_w + i], l[(j + 1) * lattice_w + i + 1]);
                        let top = a + (b - a) * tx;
                        let bottom = c + (d - c) * tx;
                        if uniformise(top + (bottom - top) * ty) < p {
                            continue;
                        }
                    }
                }
                let mut z_mm = z * 1000.0;
                if noisy {
                    // Each pixel has its own stretch of one SplitMix64 sequence (16 draws apart; the
                    // ziggurat needs one draw 99 % of the time), so its noise depends only on
                    // (seed, pixel).
                    let n: f64 =
                        SplitMix64(noise_key.wrapping_add((idx as u64).wrapping_mul(GOLDEN_GAMMA.wrapping_mul(16)))).sample(StandardNormal);
                    z_mm += sensor.sigma_mm(z) * n;
                }
                // Round to the nearest millimetre (z_mm ≥ 0.5 here, so truncating z_mm + 0.5 rounds).
                if (0.5..65535.5).contains(&z_mm) {
                    out.data[idx] = (z_mm + 0.5) as u16;
                }
            }
        }
    }
}

fn smoothstep(x: f64) -> f64 {
    let t = x.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Distribution function of the smoothstep-blended value noise at 33 equally spaced values (Monte
/// Carlo, 2·10⁸ samples, symmetrised): mapping the noise through it makes it nearly uniform.
const VALUE_NOISE_CDF: [f64; 33] = [
    0.0000, 0.0022, 0.0088, 0.0199, 0.0356, 0.0558, 0.0802, 0.1088, 0.1413, 0.1775, 0.2170, 0.2594, 0.3043, 0.3513, 0.4000, 0.4497, 0.5000,
    0.5503, 0.6000, 0.6487, 0.6957, 0.7406, 0.7830, 0.8225, 0.8587, 0.8912, 0.9198, 0.9442, 0.9644, 0.9801, 0.9912, 0.9978, 1.0000,
];

/// Maps a value-noise sample through [`VALUE_NOISE_CDF`] (linear interpolation).
fn uniformise(n: f64) -> f64 {
    let x = n.clamp(0.0, 1.0) * 32.0;
    let i = (x as usize).min(31);
    let f = x - i as f64;
    VALUE_NOISE_CDF[i] + (VALUE_NOISE_CDF[i + 1] - VALUE_NOISE_CDF[i]) * f
}

/// ⌈x⌉ as an integer (saturating), without a libm call.
fn ceil_i(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) < x { t + 1 } else { t }
}

/// ⌊x⌋ as an integer (saturating), without a libm call.
fn floor_i(x: f64) -> i64 {
    let t = x as i64;
    if (t as f64) > x { t - 1 } else { t }
}
