//! `plyfollow bench …`: speed measurements on this machine.

use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use plyfollow_io::Stats;
use serde::Serialize;

use crate::model::ModelArgs;

/// What to benchmark.
#[derive(Debug, clap::Subcommand)]
pub enum Bench {
    /// Per-member and ensemble latency of a model, serial vs parallel (min/median/p99, frames/s).
    Estimator(EstimatorArgs),
}

/// `plyfollow bench estimator`.
#[derive(Debug, clap::Args)]
pub struct EstimatorArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Timed runs per case.
    #[arg(long, default_value_t = 30)]
    runs: usize,
    /// Untimed runs before each case.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Print the results as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Instead: time every operator of the first member's optimised graph over the runs and
    /// print them, slowest first (with --json: as JSON).
    #[arg(long)]
    profile: bool,
    /// Sleep this long after every run (e.g. 33, a 30 frames/s camera's interval), so each run
    /// starts the way it does in a cell: after other work had the cores and their caches.
    /// The times and the CPU per run leave the sleep out.
    #[arg(long, default_value_t = 0.0, value_name = "MS")]
    pace_ms: f64,
}

#[derive(Debug, Serialize)]
struct Row {
    case: String,
    min_ms: f64,
    median_ms: f64,
    p99_ms: f64,
    frames_per_s: f64,
    /// CPU time of the whole process (every thread) per timed run, ms; `None` where the
    /// operating system does not say.
    cpu_ms: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Report {
    model: String,
    members: usize,
    input_shape: [usize; 4],
    cores: usize,
    cpu_tuning: Option<String>,
    runs: usize,
    /// The sleep after every run, ms (0: back to back).
    pace_ms: f64,
    rows: Vec<Row>,
}

pub fn run(b: Bench) -> anyhow::Result<ExitCode> {
    match b {
        Bench::Estimator(args) => estimator(args),
    }
}

/// A fixed, plausible input: a plane sloping from 0.8 to 1.2 m with a missing border.
fn input(shape: [usize; 4]) -> Vec<f32> {
    let (h, w) = (shape[2], shape[3]);
    (0..h * w)
        .map(|i| {
            let (u, v) = (i % w, i / w);
            if u < 4 || v < 4 {
                0.0
            } else {
                0.8 + 0.4 * v as f32 / h as f32 + 0.01 * u as f32 / w as f32
            }
        })
        .collect()
}

fn estimator(args: EstimatorArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(args.runs > 0, "--runs must be at least 1");
    anyhow::ensure!(
        args.pace_ms.is_finite() && (0.0..=10_000.0).contains(&args.pace_ms),
        "--pace-ms {} must be between 0 and 10000",
        args.pace_ms
    );
    let pace = Duration::from_secs_f64(args.pace_ms * 1e-3);
    let mut est = args.model.load()?;
    let shape = est.input_shape();
    let x = input(shape);
    if args.profile {
        for _ in 0..args.warmup {
            est.run_member(0, &x).context("warm-up run")?;
        }
        let rows = est.profile_member(0, &x, args.runs).context("profiling the first member")?;
        let total: f64 = rows.iter().map(|r| r.2).sum();
        if args.json {
            let ops: Vec<_> = rows
                .iter()
                .map(|(node, op, ms)| serde_json::json!({"node": node, "operator": op, "ms": ms}))
                .collect();
            println!(
                "{}",
                serde_json::to_string_pretty(&serde_json::json!({"runs": args.runs, "total_ms": total, "operators": ops}))?
            );
            return Ok(ExitCode::SUCCESS);
        }
        println!("first member, {} runs: {total:.3} ms per run in its operators", args.runs);
        println!();
        println!("| node | operator | ms per run | share |");
        println!("| --- | --- | ---: | ---: |");
        for (name, op, ms) in &rows {
            println!("| {name} | {op} | {ms:.4} | {:.1} % |", 100.0 * ms / total.max(f64::MIN_POSITIVE));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let n = est.members();
    let names: Vec<String> = est
        .member_paths()
        .iter()
        .map(|p| {
            p.file_name()
                .map_or_else(|| p.display().to_string(), |f| f.to_string_lossy().into_owned())
        })
        .collect();
    let mut cases: Vec<(String, Case)> = (0..n).map(|i| (format!("{} alone", names[i]), Case::Member(i))).collect();
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    if n > 1 {
        cases.push((format!("ensemble of {n}, serial"), Case::Serial));
        cases.push((format!("ensemble of {n}, parallel (all at once)"), Case::Parallel(n)));
        if cores < n {
            cases.push((format!("ensemble of {n}, parallel ({cores} at once)"), Case::Parallel(cores)));
        }
    }
    let total = (cases.len() * (args.runs + args.warmup)) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{msg:32} [{bar:30}] {pos}/{len} {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let mut rows = Vec::new();
    for (name, case) in &cases {
        bar.set_message(name.clone());
        let mut times = Vec::with_capacity(args.runs);
        let mut cpu_start = None;
        for k in 0..args.warmup + args.runs {
            if k == args.warmup {
                cpu_start = process_cpu_ns();
            }
            let t = Instant::now();
            match case {
                Case::Member(i) => est.run_member(*i, &x).map(|_| ()),
                Case::Serial => est.estimate_serial(&x).map(|_| ()),
                Case::Parallel(k) => {
                    est.set_max_parallel(*k);
                    est.estimate(&x).map(|_| ())
                }
            }
            .with_context(|| format!("benchmark case {name}"))?;
            if k >= args.warmup {
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            bar.inc(1);
            if !pace.is_zero() {
                std::thread::sleep(pace);
            }
        }
        let cpu_ms = cpu_start
            .zip(process_cpu_ns())
            .map(|(a, b)| b.saturating_sub(a) as f64 * 1e-6 / args.runs as f64);
        let min = times.iter().copied().fold(f64::INFINITY, f64::min);
        let s = Stats::of(&mut times);
        rows.push(Row {
            case: name.clone(),
            min_ms: min,
            median_ms: s.p50,
            p99_ms: s.p99,
            frames_per_s: 1e3 / s.p50,
            cpu_ms,
        });
    }
    bar.finish_and_clear();
    est.set_max_parallel(n);
    let report = Report {
        model: est.card().map_or_else(|| "bare ONNX model".to_owned(), |c| c.name.clone()),
        members: n,
        input_shape: shape,
        cores,
        cpu_tuning: plyfollow_io::estimator::cpu_tuning().map(str::to_owned),
        runs: args.runs,
        pace_ms: args.pace_ms,
        rows,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(ExitCode::SUCCESS)
}

/// CPU time of this process so far (every thread, the kernel's exact accounting,
/// `CLOCK_PROCESS_CPUTIME_ID` on Linux), ns; `None` where the system does not say.
fn process_cpu_ns() -> Option<u64> {
    cpu_time::ProcessTime::try_now().ok().map(|t| t.as_duration().as_nanos() as u64)
}

enum Case {
    Member(usize),
    Serial,
    /// At most this many members at once.
    Parallel(usize),
}

fn print_table(r: &Report) {
    println!(
        "{}: {} member(s), input {:?}, {} core(s), {} timed runs per case{}",
        r.model,
        r.members,
        r.input_shape,
        r.cores,
        r.runs,
        if r.pace_ms > 0.0 {
            format!(", {} ms of sleep after each", r.pace_ms)
        } else {
            String::new()
        }
    );
    if let Some(t) = &r.cpu_tuning {
        println!("CPU tuning: {t}");
    }
    println!();
    println!("| case | min ms | median ms | p99 ms | frames/s | CPU ms per run |");
    println!("| --- | ---: | ---: | ---: | ---: | ---: |");
    for row in &r.rows {
        let cpu = row.cpu_ms.map_or_else(|| "–".to_owned(), |c| format!("{c:.2}"));
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.1} | {cpu} |",
            row.case, row.min_ms, row.median_ms, row.p99_ms, row.frames_per_s
        );
    }
}
