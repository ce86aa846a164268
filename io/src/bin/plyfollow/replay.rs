//! `plyfollow replay FILE.mcap`: republishes a recording (or a ROS 2 bag's depth images) into a
//! cell, in real time or as fast as possible. `plyfollow replay --offline FILE.mcap`: perception
//! and the control core over the recorded frames and robot states in virtual time, compared with
//! what was recorded.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use plyfollow_io::config::Config;
use plyfollow_io::estimator::Estimator;
use plyfollow_io::plot::{Line, Panel, time_series};
use plyfollow_io::record::{McapFile, ReadEnd};
use plyfollow_io::replay::{self, LiveOptions, OfflineOptions, OfflineReport};
use plyfollow_io::{Keys, ZenohArgs};

/// `plyfollow replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A plyfollow recording, or a ROS 2 bag in MCAP (its depth images).
    #[arg(value_name = "FILE.mcap")]
    file: PathBuf,
    /// Run perception and the control core over the file in virtual time instead of publishing.
    #[arg(long)]
    offline: bool,
    /// Live: times real time (default 1); offline: ignored.
    #[arg(long, default_value_t = 1.0, conflicts_with = "fast")]
    speed: f64,
    /// Live: as fast as possible.
    #[arg(long)]
    fast: bool,
    /// Live: shift the depth frames' capture stamps to now (so a cell's nodes take them as fresh).
    #[arg(long)]
    restamp: bool,
    /// Live: only these key tails (comma-separated, e.g. camera/depth,robot/state).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// A ROS 2 bag's image topic (default: its only one).
    #[arg(long)]
    topic: Option<String>,
    /// Live: the cell to publish into (default: the configuration's cell, else cell1).
    #[arg(long)]
    cell: Option<String>,
    /// The cell configuration: the core's parameters and perception's (offline), the cell name.
    #[arg(long, value_name = "FILE", default_value = "config/plyfollow.toml")]
    config: PathBuf,
    /// Offline: the model folder (default: the configuration's perception.model).
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Offline: frame to estimate latency, ms (default: the recording's median, else 4 ms).
    #[arg(long, value_name = "MS")]
    latency_ms: Option<f64>,
    /// Offline: enable the core at the start (for a recording that starts while following).
    #[arg(long)]
    enable: bool,
    /// Offline: every tick as CSV.
    #[arg(long, value_name = "FILE.csv")]
    csv: Option<PathBuf>,
    /// Offline: commands and estimates over time, replayed against recorded, as a PNG.
    #[arg(long, value_name = "FILE.png")]
    plot: Option<PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let file = McapFile::open(&args.file)?;
    if args.offline {
        return offline(&args, &file);
    }
    let cell = match &args.cell {
        Some(c) => c.clone(),
        None if args.config.exists() => Config::load(&args.config)?.config.cell,
        None => plyfollow_io::keys::DEFAULT_CELL.to_owned(),
    };
    let keys = Keys::for_cell(&cell).with_context(|| format!("--cell {cell}"))?;
    if !(args.speed.is_finite() && args.speed > 0.0) {
        anyhow::bail!("--speed {}: must be a positive factor", args.speed);
    }
    let options = LiveOptions {
        speed: (!args.fast).then_some(args.speed),
        restamp: args.restamp,
        only: args.only.clone(),
        image_topic: args.topic.clone(),
    };
    let rt = crate::runtime(1)?;
    let session = rt.block_on(args.zenoh.open())?;
    // Let the cell's subscriptions reach this new session before the first message goes out
    // (Zenoh drops a put nobody is known to want).
    std::thread::sleep(std::time::Duration::from_secs(1));
    let bar = crate::progress::spinner("replaying");
    let started = std::time::Instant::now();
    let report = replay::replay_live(&file, &session, &keys, &options, |n| {
        if n % 64 == 0 {
            bar.set_message(format!("{n} messages"));
        }
    })?;
    bar.finish_and_clear();
    let _ = rt.block_on(async { session.close().await });
    let total: u64 = report.published.values().sum();
    println!(
        "{}: {total} messages into {} in {:.1} s",
        args.file.display(),
        keys.prefix(),
        started.elapsed().as_secs_f64()
    );
    for (tail, n) in &report.published {
        println!("  {tail:<22} {n}");
    }
    if report.left_out > 0 {
        println!(
            "  left out: {} ({} are never replayed; and anything outside --only)",
            report.left_out,
            replay::NEVER_REPLAYED.join(", ")
        );
    }
    if report.bad > 0 {
        println!("  images that are not depth frames: {}", report.bad);
    }
    warn_cut_off(&args.file, report.end.as_ref());
    Ok(ExitCode::SUCCESS)
}

fn warn_cut_off(path: &Path, end: Option<&ReadEnd>) {
    if let Some(ReadEnd::CutOff { messages, detail }) = end {
        eprintln!(
            "warning: {} is cut off after {messages} messages ({detail}): replayed up to there",
            path.display()
        );
    }
}

fn offline(args: &Args, file: &McapFile) -> anyhow::Result<ExitCode> {
    let loaded = Config::load(&args.config)?;
    let dir = args.model.clone().unwrap_or_else(|| loaded.model_dir.clone());
    let estimator = Estimator::load_dir(&dir).with_context(|| format!("the model {}", dir.display()))?;
    let latency = match args.latency_ms {
        Some(ms) if ms.is_finite() && ms >= 0.0 => Some(std::time::Duration::from_secs_f64(ms * 1e-3)),
        Some(ms) => anyhow::bail!("--latency-ms {ms}: must be a non-negative number"),
        None => None,
    };
    let options = OfflineOptions {
        latency,
        enable_at_start: args.enable,
        image_topic: args.topic.clone(),
    };
    let started = std::time::Instant::now();
    let r = replay::replay_offline(file, estimator, &loaded, &options)?;
    let wall = started.elapsed().as_secs_f64();
    let span = r.ticks.last().map_or(0.0, |t| t.t_s);
    let out = std::io::stdout();
    let mut o = out.lock();
    writeln!(
        o,
        "{}: {span:.1} s replayed offline in {wall:.1} s ({:.1}× real time) with {} and {}",
        args.file.display(),
        span / wall.max(1e-9),
        dir.display(),
        args.config.display()
    )?;
    let estimated = r.frames.iter().filter(|f| f.replayed.is_some()).count();
    writeln!(
        o,
        "  {} ticks, {} frames ({estimated} estimated), {} robot states, {} operator commands, model latency {:.1} ms",
        r.ticks.len(),
        r.frames.len(),
        r.robot_states,
        r.operator_commands,
        r.latency.as_secs_f64() * 1e3
    )?;
    let share =
        |f: &dyn Fn(&replay::OfflineTick) -> bool| 100.0 * r.ticks.iter().filter(|t| f(t)).count() as f64 / r.ticks.len().max(1) as f64;
    let moving = |c: &plyfollow_io::TwistCommand| c.twist.iter().any(|v| *v != 0.0);
    writeln!(
        o,
        "  the core following: {:.1} % of ticks; moving (a non-zero command): replayed {:.1} %, recorded {:.1} %",
        share(&|t| t.mode == plyfollow_core::Mode::Following),
        share(&|t| moving(&t.replayed)),
        share(&|t| t.recorded.as_ref().is_some_and(moving))
    )?;
    writeln!(o, "  |replayed − recorded| command   median      p95      max")?;
    let d = replay::command_differences(&r.ticks);
    for (i, name) in ["vx m/s", "vy m/s", "vz m/s", "wx rad/s", "wy rad/s", "wz rad/s"]
        .iter()
        .enumerate()
    {
        writeln!(o, "    {name:<28} {:8.4} {:8.4} {:8.4}", d[i].0, d[i].1, d[i].2)?;
    }
    let with_both: Vec<_> = r
        .frames
        .iter()
        .filter_map(|f| Some((f.replayed.as_ref()?, f.recorded.as_ref()?)))
        .collect();
    if !with_both.is_empty() {
        writeln!(o, "  |replayed − recorded| estimate, median / max over {} frames:", with_both.len())?;
        let names = ["x mm", "y mm", "z mm", "ry °", "rz °"];
        for (i, name) in names.iter().enumerate() {
            let k = if i < 3 { 1e3 } else { 1f64.to_degrees() };
            let mut v: Vec<f64> = with_both
                .iter()
                .map(|(a, b)| (a.value.to_array()[i] - b.value.to_array()[i]).abs() * k)
                .collect();
            v.sort_by(f64::total_cmp);
            writeln!(o, "    {name:<6} {:8.2} {:8.2}", v[v.len() / 2], v[v.len() - 1])?;
        }
    }
    if r.robot_states == 0 {
        writeln!(
            o,
            "  the file has no robot/state (a camera's bag?): the core cannot follow without one; `plyfollow estimate --bag` gives the estimates frame by frame"
        )?;
    }
    warn_cut_off(&args.file, Some(&r.end));
    if let Some(csv) = &args.csv {
        write_csv(csv, &r)?;
        writeln!(o, "  ticks: {}", csv.display())?;
    }
    if let Some(png) = &args.plot {
        draw(png, &format!("{} · offline replay", args.file.display()), &r)?;
        writeln!(o, "  plot: {}", png.display())?;
    }
    Ok(ExitCode::SUCCESS)
}

fn write_csv(path: &Path, r: &OfflineReport) -> anyhow::Result<()> {
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
    writeln!(w, "t_s,mode,vx,vy,vz,wx,wy,wz,rec_vx,rec_vy,rec_vz,rec_wx,rec_wy,rec_wz")?;
    for t in &r.ticks {
        let rec = t.recorded.map_or([f64::NAN; 6], |c| c.twist);
        let v = t.replayed.twist;
        writeln!(
            w,
            "{:.6},{:?},{},{},{},{},{},{},{},{},{},{},{},{}",
            t.t_s, t.mode, v[0], v[1], v[2], v[3], v[4], v[5], rec[0], rec[1], rec[2], rec[3], rec[4], rec[5]
        )?;
    }
    w.flush().with_context(|| format!("writing {}", path.display()))
}

fn draw(path: &Path, title: &str, r: &OfflineReport) -> anyhow::Result<()> {
    let cmd = |i: usize, k: f64, recorded: bool| -> Vec<(f64, f64)> {
        r.ticks
            .iter()
            .filter_map(|t| {
                let v = if recorded { t.recorded?.twist[i] } else { t.replayed.twist[i] };
                Some((t.t_s, v * k))
            })
            .collect()
    };
    let est = |i: usize, k: f64, recorded: bool| -> Vec<(f64, f64)> {
        r.frames
            .iter()
            .filter_map(|f| {
                let e = if recorded { f.recorded.as_ref()? } else { f.replayed.as_ref()? };
                Some((f.t_s, e.value.to_array()[i] * k))
            })
            .collect()
    };
    let pair = |name: &str, colour: usize, a: Vec<(f64, f64)>, b: Vec<(f64, f64)>| {
        vec![
            Line {
                name: format!("{name} replayed"),
                points: a,
                colour,
                dashed: false,
            },
            Line {
                name: format!("{name} recorded"),
                points: b,
                colour,
                dashed: true,
            },
        ]
    };
    let mut lin = Vec::new();
    for (i, n) in ["vx", "vy", "vz"].iter().enumerate() {
        lin.extend(pair(n, i, cmd(i, 1e3, false), cmd(i, 1e3, true)));
    }
    let mut rot = Vec::new();
    for (i, n) in [(4, "wy"), (5, "wz")] {
        rot.extend(pair(n, i - 1, cmd(i, 1f64.to_degrees(), false), cmd(i, 1f64.to_degrees(), true)));
    }
    let mut es = Vec::new();
    for (i, n) in ["x", "y", "z"].iter().enumerate() {
        es.extend(pair(n, i, est(i, 1e3, false), est(i, 1e3, true)));
    }
    let panels = [
        Panel {
            caption: "commanded linear velocity".into(),
            ylabel: "mm/s".into(),
            lines: lin,
        },
        Panel {
            caption: "commanded angular velocity".into(),
            ylabel: "°/s".into(),
            lines: rot,
        },
        Panel {
            caption: "estimated deformation".into(),
            ylabel: "mm".into(),
            lines: es,
        },
    ];
    time_series(path, title, &panels, 1200, 1000).map_err(anyhow::Error::msg)
}
