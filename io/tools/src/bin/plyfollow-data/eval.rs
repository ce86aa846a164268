//! `plyfollow-data eval`: a model's errors over the sets of a split, as box plots and a table.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use plyfollow_io::estimator::Estimator;
use plyfollow_tools::calibration;
use plyfollow_tools::dataset::prepare;
use plyfollow_tools::dataset::split::{self, Set};
use plyfollow_tools::eval::{self, EvalOptions};

/// `plyfollow-data eval`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The model folder (model.toml and its members).
    #[arg(long, value_name = "DIR")]
    model: PathBuf,
    /// The prepared folder (plyfollow-data prepare, with the model card's preprocessing).
    #[arg(long, value_name = "DIR")]
    prepared: PathBuf,
    /// The split (plyfollow-data split); default: split.csv in the prepared folder's dataset.
    #[arg(long, value_name = "FILE")]
    split: Option<PathBuf>,
    /// The sets, comma-separated: test, unused_labels, unused_grasp, trainval.
    #[arg(long, value_delimiter = ',', default_value = "test,unused_labels,unused_grasp")]
    sets: Vec<String>,
    /// At most this many samples per set (evenly spaced over the set).
    #[arg(long)]
    limit: Option<usize>,
    /// The threshold the spread calibration evaluates, x,y,z in mm and ry,rz in degrees;
    /// default: the core's default max_spread.
    #[arg(long, value_delimiter = ',', num_args = 5, value_name = "X,Y,Z,RY,RZ")]
    max_spread: Option<Vec<f64>>,
    /// Output folder for errors.png, errors.md and errors.csv (and calibration.png, .md, .csv:
    /// the ensemble's spread against its error); default: eval-NAME (the card's name) in the
    /// prepared folder.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let sets = a
        .sets
        .iter()
        .map(|s| Set::parse(s).with_context(|| format!("--sets: {s:?} is not a set (test, unused_labels, unused_grasp, trainval)")))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let (manifest, _) = prepare::open(&a.prepared)?;
    let split_path = a.split.clone().unwrap_or_else(|| manifest.dataset.join("split.csv"));
    let rows = split::read(&split_path).with_context(|| "reading the split (give --split FILE)".to_owned())?;
    let mut est = Estimator::load_dir(&a.model).with_context(|| format!("loading the model folder {}", a.model.display()))?;
    eval::check_match(&est, &a.model, &a.prepared, &manifest)?;
    let name = est.card().map_or_else(|| "model".to_owned(), |c| c.name.clone());
    let ev = eval::evaluate(
        &mut est,
        &a.prepared,
        &rows,
        &EvalOptions {
            sets,
            limit: a.limit,
            progress: true,
        },
    )
    .with_context(|| format!("evaluating {} with {}", a.model.display(), split_path.display()))?;
    if ev.errors.is_empty() {
        anyhow::bail!("{}: none of the chosen sets has a sample", split_path.display());
    }
    let out = a.out.unwrap_or_else(|| a.prepared.join(format!("eval-{name}")));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let table = eval::summary(&ev);
    let md = eval::markdown(&table);
    std::fs::write(out.join("errors.md"), &md).with_context(|| format!("writing {}", out.join("errors.md").display()))?;
    std::fs::write(out.join("errors.csv"), eval::csv(&table)).with_context(|| format!("writing {}", out.join("errors.csv").display()))?;
    let png = out.join("errors.png");
    let title = format!(
        "{name} on {}",
        manifest
            .dataset
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    );
    eval::plot(&ev, &title, &png)?;
    let max_spread: [f64; 5] = match a.max_spread.as_deref() {
        Some(&[x, y, z, ry, rz]) => [x, y, z, ry, rz],
        Some(other) => anyhow::bail!("--max-spread: five values x,y,z (mm),ry,rz (deg), got {other:?}"),
        None => {
            let m = plyfollow_core::Params::default().max_spread.to_array();
            [m[0] * 1000.0, m[1] * 1000.0, m[2] * 1000.0, m[3].to_degrees(), m[4].to_degrees()]
        }
    };
    if let Some(bad) = max_spread.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
        anyhow::bail!("--max-spread: {bad} is not a positive number");
    }
    let cal = calibration::calibrate(&ev, max_spread);
    if !cal.rows.is_empty() {
        let cmd = calibration::markdown(&cal);
        std::fs::write(out.join("calibration.md"), &cmd).with_context(|| format!("writing {}", out.join("calibration.md").display()))?;
        std::fs::write(out.join("calibration.csv"), calibration::bins_csv(&cal))
            .with_context(|| format!("writing {}", out.join("calibration.csv").display()))?;
        calibration::plot(
            &ev,
            &cal,
            &format!("{title}: ensemble spread against error"),
            &out.join("calibration.png"),
        )?;
    }
    print!("{md}");
    println!(
        "wrote {}, errors.md and errors.csv{}",
        png.display(),
        if cal.rows.is_empty() {
            ""
        } else {
            "; calibration.png, .md and .csv"
        }
    );
    Ok(ExitCode::SUCCESS)
}
