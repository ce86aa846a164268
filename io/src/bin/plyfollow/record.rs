//! `plyfollow record --out FILE.mcap`: every key of a cell into an MCAP file until Ctrl-C,
//! SIGTERM or `--duration`. `plyfollow run --record DIR` records the same way beside the nodes.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use plyfollow_io::Keys;
use plyfollow_io::ZenohArgs;
use plyfollow_io::config::{Config, RecordSection};
use plyfollow_io::record::{RecordOptions, RecordReport, Recorder};

/// `plyfollow record`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The file to write (an existing one is refused).
    #[arg(long, value_name = "FILE.mcap")]
    out: PathBuf,
    /// The cell name (key prefix `plyfollow/<cell>`); default: the configuration's.
    #[arg(long)]
    cell: Option<String>,
    /// A cell configuration: its `cell` and `[record]` (chunk size, compression, queue).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Stop after this many seconds (default: until Ctrl-C or SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// The file name `run --record DIR` writes: `<cell>-<UTC time>.mcap`.
pub fn file_in(dir: &Path, cell: &str) -> PathBuf {
    let t = time::OffsetDateTime::now_utc();
    dir.join(format!(
        "{cell}-{:04}{:02}{:02}T{:02}{:02}{:02}Z.mcap",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute(),
        t.second()
    ))
}

/// One line per topic and the totals.
pub fn summary(r: &RecordReport, seconds: f64) -> String {
    let mut s = format!(
        "{}: {} messages, {:.1} MB in {seconds:.1} s ({:.1} MB/min)",
        r.path.display(),
        r.total(),
        r.bytes as f64 / 1e6,
        r.bytes as f64 / 1e6 / seconds.max(1e-3) * 60.0
    );
    for (topic, n) in &r.messages {
        s.push_str(&format!("\n  {topic:<22} {n}"));
    }
    if r.dropped > 0 {
        s.push_str(&format!("\n  dropped (the writer was behind): {}", r.dropped));
    }
    if r.bad_frames > 0 {
        s.push_str(&format!("\n  invalid depth frames (not written): {}", r.bad_frames));
    }
    if r.not_json > 0 {
        s.push_str(&format!(
            "\n  non-JSON payloads on JSON keys (written as they came): {}",
            r.not_json
        ));
    }
    s
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let (cell, section) = match &args.config {
        Some(p) => {
            let l = Config::load(p)?;
            (l.config.cell.clone(), l.config.record.clone())
        }
        None => (plyfollow_io::keys::DEFAULT_CELL.to_owned(), RecordSection::default()),
    };
    let cell = args.cell.clone().unwrap_or(cell);
    let keys = Keys::for_cell(&cell).with_context(|| format!("--cell {cell}"))?;
    if args.out.exists() {
        anyhow::bail!("{}: already exists (a recording is never overwritten)", args.out.display());
    }
    let duration = match args.duration {
        Some(s) if s.is_finite() && s > 0.0 => Some(Duration::from_secs_f64(s)),
        Some(s) => anyhow::bail!("--duration {s}: must be a positive number of seconds"),
        None => None,
    };
    let options = RecordOptions::from_section(&section, &cell);
    let rt = crate::runtime(1)?;
    rt.block_on(async move {
        let session = args.zenoh.open().await?;
        let rec = Recorder::record_cell(&session, &keys, &args.out, &options).await?;
        let started = Instant::now();
        let bar = crate::progress::spinner("recording");
        let why = loop {
            let tick = tokio::time::sleep(Duration::from_millis(500));
            tokio::select! {
                _ = tick => {}
                w = crate::run::shutdown_signal() => break w,
            }
            let p = rec.progress();
            bar.set_message(format!("{} messages, {} dropped", p.total(), p.dropped));
            if duration.is_some_and(|d| started.elapsed() >= d) {
                break "--duration elapsed";
            }
        };
        bar.finish_and_clear();
        tracing::info!("{why}: completing {}", args.out.display());
        let report = rec.stop()?;
        let _ = session.close().await;
        println!("{}", summary(&report, started.elapsed().as_secs_f64()));
        Ok(ExitCode::SUCCESS)
    })
}
