//! `plyfollow`: the command-line tool of a plyfollow cell.
//!
//! ```text
//! plyfollow estimate --model DIR FRAME.png…            one estimate per depth PNG
//! plyfollow estimate --onnx FILE --input-shape 1,1,224,224 --raw INPUT.npy
//! plyfollow bench estimator --model DIR                member and ensemble latency
//! plyfollow perception --model DIR                     the perception node on Zenoh
//! plyfollow run --config FILE [--nodes camera,perception,control,ur] [--record DIR]
//! plyfollow record --out FILE.mcap [--cell NAME]       every key of a cell into MCAP
//! plyfollow replay FILE.mcap [--fast] | --offline FILE.mcap   a recording or a ROS 2 bag
//! plyfollow estimate --bag FILE.mcap [--topic T]       every depth image of a bag
//! plyfollow config check FILE                          check a configuration, start nothing
//! plyfollow monitor [--cell NAME]                      the live state of a cell
//! plyfollow operator enable|disable|stop|reset|set-reference …
//! plyfollow ur check --address HOST:502                commissioning: a controller's Modbus server
//! plyfollow certs init --dir DIR                      the cell's CA for Zenoh's mutual TLS
//! plyfollow certs issue ROLE --dir DIR [--san HOST]   one role's certificate, signed by it
//! ```

mod bench;
mod certs;
mod config_cmd;
mod estimate;
mod model;
mod monitor;
mod operator;
mod perception;
mod progress;
mod record;
mod replay;
mod run;
mod ur_cmd;

use clap::{Parser, Subcommand};
use plyfollow_io::logs::LogDefault;

/// plyfollow: a UR arm that carries a soft ply together with a person.
#[derive(Debug, Parser)]
#[command(name = "plyfollow", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Estimates the deformation from depth PNGs (or raw model inputs) with a model.
    Estimate(estimate::Args),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(bench::Bench),
    /// Runs the perception node: camera/depth in, perception/estimate and perception/status out.
    Perception(perception::Args),
    /// Runs the nodes of a cell (all by default), each its own Zenoh participant, until Ctrl-C or SIGTERM.
    Run(run::Args),
    /// Records every key of a cell into an MCAP file (depth as foxglove.RawImage, JSON with schemas).
    Record(record::Args),
    /// Replays a recording (or a ROS 2 bag's depth images) into a cell, or offline through perception and the core.
    Replay(replay::Args),
    /// Configuration files.
    #[command(subcommand)]
    Config(config_cmd::ConfigCmd),
    /// Shows the live state of a cell, refreshing in place (works remotely: -m client -e tcp/HOST:7447).
    Monitor(monitor::Args),
    /// Sends an operator command to the control node.
    Operator(operator::Args),
    /// The UR controller: the commissioning check.
    #[command(subcommand)]
    Ur(ur_cmd::UrCmd),
    /// Certificates for Zenoh's mutual TLS: the cell's CA, one certificate per role.
    #[command(subcommand)]
    Certs(certs::CertsCmd),
}

/// The async runtime of a subcommand: `workers` threads (the nodes' own threads are separate).
fn runtime(workers: usize) -> anyhow::Result<tokio::runtime::Runtime> {
    use anyhow::Context as _;
    plyfollow_io::util::runtime(workers).context("starting the async runtime")
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let nodes = matches!(cli.command, Command::Run(_) | Command::Perception(_) | Command::Record(_));
    plyfollow_io::logs::init(if nodes { LogDefault::Node } else { LogDefault::Tool });
    let result = match cli.command {
        Command::Estimate(args) => estimate::run(args),
        Command::Bench(b) => bench::run(b),
        Command::Perception(args) => perception::run(args),
        Command::Run(args) => run::run(args),
        Command::Record(args) => record::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Config(c) => config_cmd::run(c),
        Command::Monitor(args) => monitor::run(args),
        Command::Operator(args) => operator::run(args),
        Command::Ur(c) => ur_cmd::run(c),
        Command::Certs(c) => certs::run(c),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", plyfollow_io::error_report(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}
