//! `plyfollow estimate`: one estimate per depth PNG or raw model input.

use std::fs::File;
use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use plyfollow_core::{Deformation, DynamicMask, PerAxis};
use plyfollow_io::depth_png;
use plyfollow_io::estimator::{EnsembleEstimate, Estimator};
use plyfollow_io::perception::ModelInput;
use serde::Serialize;

use crate::model::ModelArgs;

/// `plyfollow estimate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    /// 16-bit grayscale depth PNGs in millimetres (0 = no reading), preprocessed as the model
    /// card says.
    #[arg(value_name = "FRAME.png")]
    frames: Vec<PathBuf>,
    /// A raw model input (.npy, float32, shape [1, 1, H, W] or [H, W], metres), fed to the
    /// model as it is (no preprocessing). Repeatable.
    #[arg(long, value_name = "INPUT.npy")]
    raw: Vec<PathBuf>,
    /// Every depth frame of an MCAP file: a ROS 2 bag (`sensor_msgs/msg/Image` in CDR, 16UC1 or
    /// 32FC1) or a plyfollow recording.
    #[arg(long, value_name = "FILE.mcap")]
    bag: Option<PathBuf>,
    /// The bag's image topic (default: its only image topic).
    #[arg(long, requires = "bag")]
    topic: Option<String>,
    /// With --bag: draw the estimates over time into this PNG.
    #[arg(long, value_name = "FILE.png", requires = "bag")]
    plot: Option<PathBuf>,
    /// One JSON object per input, one per line.
    #[arg(long)]
    json: bool,
}

/// One line of `--json` output.
#[derive(Debug, Serialize)]
struct Line<'a> {
    input: &'a Path,
    /// Whether the values are de-normalised by a model card (false for a bare ONNX file).
    de_normalised: bool,
    value: Deformation,
    spread: PerAxis,
    members: &'a [Deformation],
    valid_fraction: Option<f64>,
    preprocess_us: Option<u64>,
    inference_us: u64,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    if args.frames.is_empty() && args.raw.is_empty() && args.bag.is_none() {
        bail!("nothing to estimate: give depth PNGs, --raw INPUT.npy or --bag FILE.mcap");
    }
    let mut est = args.model.load()?;
    if let Some(bag) = &args.bag {
        return estimate_bag(&mut est, bag, args.topic.as_deref(), args.plot.as_deref(), args.json);
    }
    let mut prep: Option<ModelInput> = None;
    let mut failures = 0usize;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for path in &args.frames {
        match estimate_png(&mut est, &mut prep, path) {
            Ok((e, valid, pre_us)) => print(&mut out, &est, path, &e, Some(valid), Some(pre_us), args.json)?,
            Err(e) => {
                failures += 1;
                eprintln!("error: {}", plyfollow_io::error_report(e.as_ref()));
            }
        }
    }
    for path in &args.raw {
        match read_npy(path, est.input_shape())
            .and_then(|input| est.estimate(&input).with_context(|| format!("{}: no estimate", path.display())))
        {
            Ok(e) => print(&mut out, &est, path, &e, None, None, args.json)?,
            Err(e) => {
                failures += 1;
                eprintln!("error: {}", plyfollow_io::error_report(e.as_ref()));
            }
        }
    }
    if failures > 0 {
        eprintln!("{failures} of {} inputs gave no estimate", args.frames.len() + args.raw.len());
        return Ok(ExitCode::FAILURE);
    }
    Ok(ExitCode::SUCCESS)
}

/// One line of `--bag --json` output.
#[derive(Debug, Serialize)]
struct BagLine<'a> {
    /// Seconds since the bag's first frame (by header stamp).
    t_s: f64,
    seq: u64,
    stamp_us: u64,
    value: Option<Deformation>,
    spread: Option<PerAxis>,
    valid_fraction: Option<f64>,
    error: Option<&'a str>,
}

fn estimate_bag(est: &mut Estimator, bag: &Path, topic: Option<&str>, plot: Option<&Path>, json: bool) -> anyhow::Result<ExitCode> {
    use plyfollow_io::record::{McapFile, ReadEnd, frames};
    let Some(card) = est.card().cloned() else {
        bail!("--bag: a bare ONNX model has no card with preprocessing parameters: use a model folder");
    };
    let file = McapFile::open(bag)?;
    let mut prep: Option<ModelInput> = None;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let (mut t0, mut n, mut failed) = (None::<u64>, 0u64, 0u64);
    let mut rows: Vec<(f64, Deformation)> = Vec::new();
    let mut io_error = None;
    let (topic, end) = frames::for_each_frame(&file, topic, |ff| {
        n += 1;
        let result = ff.frame.and_then(|frame| {
            let first = *t0.get_or_insert(frame.stamp_us);
            let t = (frame.stamp_us as i64 - first as i64) as f64 * 1e-6;
            let mm = frame_mm(&frame);
            let size = (frame.width, frame.height);
            if prep.as_ref().is_none_or(|p| p.frame_size() != size) {
                prep = Some(ModelInput::new(card.preprocess.clone(), size.0, size.1).map_err(|e| format!("{}×{}: {e}", size.0, size.1))?);
            }
            let p = prep.as_mut().ok_or("no preprocessor")?;
            let (input, valid) = p.run(&mm, &DynamicMask::None).map_err(|e| e.to_string())?;
            let e = est.estimate(input).map_err(|e| plyfollow_io::error_report(&e))?;
            Ok((t, frame.seq, frame.stamp_us, e, valid))
        });
        let line = match &result {
            Ok((t, seq, stamp_us, e, valid)) => {
                rows.push((*t, e.value));
                if json {
                    let l = BagLine {
                        t_s: *t,
                        seq: *seq,
                        stamp_us: *stamp_us,
                        value: Some(e.value),
                        spread: Some(e.spread),
                        valid_fraction: Some(*valid),
                        error: None,
                    };
                    serde_json::to_string(&l).unwrap_or_default()
                } else {
                    let v = e.value;
                    format!(
                        "{t:8.3} s  #{seq:<6} x {:+6.1} mm  y {:+6.1} mm  z {:+6.1} mm  ry {:+5.2}°  rz {:+5.2}°  valid {:.0} %",
                        v.x * 1e3,
                        v.y * 1e3,
                        v.z * 1e3,
                        v.ry.to_degrees(),
                        v.rz.to_degrees(),
                        valid * 100.0
                    )
                }
            }
            Err(why) => {
                failed += 1;
                if json {
                    let l = BagLine {
                        t_s: f64::NAN,
                        seq: n - 1,
                        stamp_us: 0,
                        value: None,
                        spread: None,
                        valid_fraction: None,
                        error: Some(why),
                    };
                    serde_json::to_string(&l).unwrap_or_default()
                } else {
                    format!("frame {}: no estimate: {why}", n - 1)
                }
            }
        };
        if let Err(e) = writeln!(out, "{line}") {
            io_error = Some(e);
            return false;
        }
        true
    })?;
    if let Some(e) = io_error {
        return Err(e).context("writing to stdout");
    }
    if let ReadEnd::CutOff { messages, detail } = &end {
        eprintln!(
            "warning: {} is cut off after {messages} messages ({detail}); the frames before it were read",
            bag.display()
        );
    }
    eprintln!(
        "{}: {topic}: {n} frames, {} estimated, {failed} without an estimate",
        bag.display(),
        n - failed
    );
    if let Some(plot) = plot {
        draw_bag(plot, &format!("{} · {topic} · {}", bag.display(), card.name), &rows)?;
        eprintln!("plot: {}", plot.display());
    }
    Ok(if n > 0 && failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// The frame's pixels in millimetres (the preprocessing's input), 0 for no reading.
fn frame_mm(frame: &plyfollow_io::DepthFrame) -> Vec<u16> {
    match &frame.pixels {
        plyfollow_io::DepthPixels::Millimetres(p) => p.clone(),
        plyfollow_io::DepthPixels::Metres(p) => p
            .iter()
            .map(|m| {
                if m.is_finite() && *m > 0.0 {
                    (m * 1000.0).round().min(65535.0) as u16
                } else {
                    0
                }
            })
            .collect(),
    }
}

fn draw_bag(path: &Path, title: &str, rows: &[(f64, Deformation)]) -> anyhow::Result<()> {
    use plyfollow_io::plot::{Line, Panel, time_series};
    let series = |name: &str, colour: usize, k: f64, f: fn(&Deformation) -> f64| Line {
        name: name.to_owned(),
        points: rows.iter().map(|(t, d)| (*t, f(d) * k)).collect(),
        colour,
        dashed: false,
    };
    let panels = vec![
        Panel {
            caption: "translation of H in R".into(),
            ylabel: "mm".into(),
            lines: vec![
                series("x", 0, 1e3, |d| d.x),
                series("y", 1, 1e3, |d| d.y),
                series("z", 2, 1e3, |d| d.z),
            ],
        },
        Panel {
            caption: "rotation of H in R".into(),
            ylabel: "degrees".into(),
            lines: vec![
                series("ry", 3, 1f64.to_degrees(), |d| d.ry),
                series("rz", 4, 1f64.to_degrees(), |d| d.rz),
            ],
        },
    ];
    time_series(path, title, &panels, 1200, 800).map_err(anyhow::Error::msg)
}

fn estimate_png(est: &mut Estimator, prep: &mut Option<ModelInput>, path: &Path) -> anyhow::Result<(EnsembleEstimate, f64, u64)> {
    let Some(card) = est.card() else {
        bail!(
            "{}: a bare ONNX model has no card with preprocessing parameters: give its input as --raw INPUT.npy, or use a model folder",
            path.display()
        );
    };
    let img = depth_png::read(path)?;
    let started = Instant::now();
    let size = (img.width, img.height);
    if prep.as_ref().is_none_or(|p| p.frame_size() != size) {
        let p = ModelInput::new(card.preprocess.clone(), img.width, img.height).map_err(|e| {
            anyhow::anyhow!(
                "{}: the model card's preprocessing does not fit this {}×{} frame: {e}",
                path.display(),
                size.0,
                size.1
            )
        })?;
        *prep = Some(p);
    }
    let Some(p) = prep.as_mut() else {
        bail!("internal: no preprocessor")
    };
    let (input, valid) = p
        .run(&img.data, &DynamicMask::None)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let pre_us = started.elapsed().as_micros() as u64;
    if valid < 0.2 {
        tracing::warn!(
            "{}: only {:.1} % of the model input is valid depth: check the depth window and the masks",
            path.display(),
            100.0 * valid
        );
    }
    let e = est.estimate(input).with_context(|| format!("{}: no estimate", path.display()))?;
    Ok((e, valid, pre_us))
}

/// Reads a float32 `.npy` of `shape` (or of its last two dimensions).
fn read_npy(path: &Path, shape: [usize; 4]) -> anyhow::Result<Vec<f32>> {
    let file = File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let npy = npyz::NpyFile::new(BufReader::new(file)).with_context(|| format!("{}: not a .npy file", path.display()))?;
    let dims: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let fits = dims == shape || dims == shape[2..];
    if !fits {
        bail!(
            "{}: array shape {dims:?}, the model takes {shape:?} (or [{}, {}])",
            path.display(),
            shape[2],
            shape[3]
        );
    }
    let dtype = npy.dtype();
    let is_f32 = matches!(&dtype, npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4);
    if !is_f32 {
        bail!("{}: dtype {}, the model takes float32", path.display(), dtype.descr());
    }
    let data: Vec<f32> = npy.into_vec().with_context(|| format!("{}: reading the array", path.display()))?;
    if let Some((i, v)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        bail!("{}: element {i} is {v}: inputs must be finite (0 = no reading)", path.display());
    }
    Ok(data)
}

fn print(
    out: &mut impl Write,
    est: &Estimator,
    path: &Path,
    e: &EnsembleEstimate,
    valid: Option<f64>,
    pre_us: Option<u64>,
    json: bool,
) -> anyhow::Result<()> {
    let de_normalised = est.card().is_some();
    if json {
        let line = Line {
            input: path,
            de_normalised,
            value: e.value,
            spread: e.spread,
            members: &e.members,
            valid_fraction: valid,
            preprocess_us: pre_us,
            inference_us: e.inference_us,
        };
        writeln!(out, "{}", serde_json::to_string(&line)?)?;
        return Ok(());
    }
    let v = e.value;
    if de_normalised {
        let s = e.spread;
        write!(
            out,
            "{}: x {:+.1} mm  y {:+.1} mm  z {:+.1} mm  ry {:+.2}°  rz {:+.2}°",
            path.display(),
            v.x * 1e3,
            v.y * 1e3,
            v.z * 1e3,
            v.ry.to_degrees(),
            v.rz.to_degrees()
        )?;
        if e.members.len() > 1 {
            write!(
                out,
                "  (spread of {} members: {:.1} {:.1} {:.1} mm, {:.2}° {:.2}°)",
                e.members.len(),
                s.x * 1e3,
                s.y * 1e3,
                s.z * 1e3,
                s.ry.to_degrees(),
                s.rz.to_degrees()
            )?;
        }
    } else {
        write!(
            out,
            "{}: raw outputs (bare model, not de-normalised) [{:+.6}, {:+.6}, {:+.6}, {:+.6}, {:+.6}]",
            path.display(),
            v.x,
            v.y,
            v.z,
            v.ry,
            v.rz
        )?;
    }
    if let Some(valid) = valid {
        write!(out, "  valid {:.0} %", 100.0 * valid)?;
    }
    writeln!(out, "  {:.1} ms", e.inference_us as f64 / 1e3)?;
    Ok(())
}
