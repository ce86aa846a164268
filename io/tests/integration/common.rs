//! What the io tests share: the fixture models' known answers and small file writers.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

/// The fixture members: output_i = a_i · mean + b_i (fixtures/make_fixtures.py).
pub const MEMBERS: [([f64; 5], [f64; 5]); 3] = [
    ([1.0, 2.0, -1.0, 0.5, 0.0], [0.0, 0.1, 0.2, -0.3, 0.4]),
    ([1.1, 2.0, -1.0, 0.4, 0.1], [0.0, 0.1, 0.25, -0.3, 0.4]),
    ([0.9, 2.0, -1.0, 0.6, -0.1], [0.0, 0.1, 0.15, -0.3, 0.4]),
];
/// The fixture cards' de-normalisation.
pub const SCALE: [f64; 5] = [0.105, 0.105, 0.105, 0.349, 0.349];
/// The fixture cards' de-normalisation offset.
pub const OFFSET: [f64; 5] = [0.0, 0.6, 0.0, 0.0, 0.0];

/// io/tests/fixtures.
pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// Member `member`'s raw (not de-normalised) output for a mean input of `mean` metres.
pub fn raw(member: usize, mean: f64) -> [f64; 5] {
    let (a, b) = MEMBERS[member];
    core::array::from_fn(|i| a[i] * mean + b[i])
}

/// Member `member`'s de-normalised output for a mean input of `mean` metres.
pub fn expected(member: usize, mean: f64) -> [f64; 5] {
    let r = raw(member, mean);
    core::array::from_fn(|i| r[i] * SCALE[i] + OFFSET[i])
}

/// The ensemble fixture's mean and population standard deviation for a mean input of `mean`.
pub fn ensemble(mean: f64) -> ([f64; 5], [f64; 5]) {
    let per: Vec<[f64; 5]> = (0..3).map(|m| expected(m, mean)).collect();
    let mu: [f64; 5] = core::array::from_fn(|i| per.iter().map(|p| p[i]).sum::<f64>() / 3.0);
    let sd: [f64; 5] = core::array::from_fn(|i| (per.iter().map(|p| (p[i] - mu[i]).powi(2)).sum::<f64>() / 3.0).sqrt());
    (mu, sd)
}

/// Whether every value is within `tol`.
pub fn close(a: [f64; 5], b: [f64; 5], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    plyfollow_io::util::free_port().unwrap()
}

/// Writes a 16-bit grayscale PNG (millimetres).
pub fn write_png16(path: &Path, width: u32, height: u32, data: &[u16]) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut enc = png::Encoder::new(file, width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    let bytes: Vec<u8> = data.iter().flat_map(|d| d.to_be_bytes()).collect();
    enc.write_header().unwrap().write_image_data(&bytes).unwrap();
}

/// A fresh empty folder under the target dir for one test.
pub fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}
