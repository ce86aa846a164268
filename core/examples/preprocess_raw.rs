//! Runs the core's preprocessing on a raw frame, for comparisons with other implementations
//! (`bench/preprocess-compare.sh`).
//!
//! `preprocess_raw IN.u16 WIDTH HEIGHT OUT.f32 [REPEATS]`: IN is little-endian u16 millimetres,
//! row-major; OUT gets the 224×224 little-endian f32 metres. The parameters are the benchmark's:
//! window 250–2000 mm, crop 448×448 at (32, 32), a removed rectangle, a half-plane, and the
//! hands line through (100, 90) and (420, 70) with the robot at (256, 500). Prints the median
//! time of REPEATS runs.

use std::time::Instant;

use heapless::Vec as HVec;
use plyfollow_core::{Crop, DynamicMask, MaskMode, MaskShape, PreprocessParams, Preprocessor, StaticMask};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        return Err("usage: preprocess_raw IN.u16 WIDTH HEIGHT OUT.f32 [REPEATS]".into());
    }
    let (w, h): (u32, u32) = (args[2].parse()?, args[3].parse()?);
    let repeats: usize = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(200);
    let bytes = std::fs::read(&args[1])?;
    let img: Vec<u16> = bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
    let params = PreprocessParams {
        min_depth_mm: 250,
        max_depth_mm: 2000,
        static_mask: StaticMask {
            shapes: HVec::from_slice(&[
                MaskShape::Rect {
                    mode: MaskMode::Remove,
                    u0: 200,
                    v0: 460,
                    u1: 312,
                    v1: 512,
                },
                MaskShape::HalfPlane { a: 0.1, b: 1.0, c: -20.0 },
            ])
            .map_err(|_| "shapes")?,
        },
        crop: Some(Crop {
            u0: 32,
            v0: 32,
            width: 448,
            height: 448,
        }),
        output_width: 224,
        output_height: 224,
        robot_side_px: [256.0, 500.0],
    };
    let hands = DynamicMask::HandsLine {
        a: [100.0, 90.0],
        b: [420.0, 70.0],
    };
    let p = Preprocessor::new(params, w, h)?;
    let mut scratch = vec![0u16; p.scratch_len()];
    let mut out = vec![0f32; p.output_len()];
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let t = Instant::now();
        p.run(&img, w, h, &hands, &mut scratch, &mut out)?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let bytes: Vec<u8> = out.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&args[4], bytes)?;
    println!(
        "rust plyfollow-core: median {:.3} ms over {} runs",
        times[times.len() / 2] * 1e3,
        times.len()
    );
    Ok(())
}
