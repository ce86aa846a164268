//! The model flags shared by the commands: a model folder, or a bare ONNX file with its input
//! shape.

use std::path::PathBuf;

use anyhow::{Context, bail};
use plyfollow_io::estimator::Estimator;

/// Which model to load.
#[derive(Debug, Clone, clap::Args)]
pub struct ModelArgs {
    /// A model folder (model.toml and its ONNX members).
    #[arg(long, value_name = "DIR", conflicts_with = "onnx", required_unless_present = "onnx")]
    pub model: Option<PathBuf>,
    /// A bare ONNX file (outputs are not de-normalised); needs --input-shape.
    #[arg(long, value_name = "FILE", requires = "input_shape")]
    pub onnx: Option<PathBuf>,
    /// The bare model's input shape, e.g. 1,1,224,224.
    #[arg(long, value_name = "N,C,H,W", value_parser = parse_shape)]
    pub input_shape: Option<[usize; 4]>,
}

fn parse_shape(s: &str) -> Result<[usize; 4], String> {
    let dims: Vec<usize> = s
        .split(',')
        .map(|d| d.trim().parse::<usize>().map_err(|_| format!("{d:?} is not a dimension")))
        .collect::<Result<_, _>>()?;
    match dims.as_slice() {
        [1, 1, h, w] if *h > 0 && *w > 0 => Ok([1, 1, *h, *w]),
        _ => Err(format!("{s:?}: the input shape must be 1,1,HEIGHT,WIDTH (one depth image)")),
    }
}

impl ModelArgs {
    /// Loads the model.
    pub fn load(&self) -> anyhow::Result<Estimator> {
        match (&self.model, &self.onnx, self.input_shape) {
            (Some(dir), _, _) => Estimator::load_dir(dir).with_context(|| format!("loading the model folder {}", dir.display())),
            (None, Some(file), Some(shape)) => {
                Estimator::load_bare(file, shape).with_context(|| format!("loading the ONNX file {}", file.display()))
            }
            _ => bail!("give --model DIR, or --onnx FILE with --input-shape"),
        }
    }
}
