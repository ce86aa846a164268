//! `plyfollow operator …`: sends one operator command on `control/operator` and reports what the
//! control node made of it (its next `control/status`).

use std::process::ExitCode;
use std::time::Duration;

use plyfollow_core::Deformation;
use plyfollow_io::{ControlStatus, Keys, OperatorCommand, ZenohArgs};

/// `plyfollow operator`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: Op,
    /// The cell name (key prefix `plyfollow/<cell>`).
    #[arg(long, global = true, default_value = plyfollow_io::keys::DEFAULT_CELL)]
    cell: String,
    /// How long to wait for the control node's status afterwards, seconds.
    #[arg(long, global = true, default_value_t = 2.0)]
    wait: f64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[derive(Debug, Clone, clap::Subcommand)]
enum Op {
    /// Start following.
    Enable,
    /// Controlled stop to Disabled.
    Disable,
    /// Controlled stop to a latched fault (needs reset, then enable).
    Stop,
    /// Clear a fault whose cause is gone.
    Reset,
    /// Change the reference (rest) deformation: metres and degrees.
    SetReference {
        /// x, m.
        #[arg(long, allow_negative_numbers = true)]
        x: f64,
        /// y, m.
        #[arg(long, allow_negative_numbers = true)]
        y: f64,
        /// z, m.
        #[arg(long, allow_negative_numbers = true)]
        z: f64,
        /// Rotation about y, degrees.
        #[arg(long, allow_negative_numbers = true, default_value_t = 0.0)]
        ry_deg: f64,
        /// Rotation about z, degrees.
        #[arg(long, allow_negative_numbers = true, default_value_t = 0.0)]
        rz_deg: f64,
    },
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let keys = Keys::for_cell(&args.cell)?;
    let cmd = match args.command {
        Op::Enable => OperatorCommand::Enable,
        Op::Disable => OperatorCommand::Disable,
        Op::Stop => OperatorCommand::Stop,
        Op::Reset => OperatorCommand::Reset,
        Op::SetReference { x, y, z, ry_deg, rz_deg } => {
            let reference = Deformation::new(x, y, z, ry_deg.to_radians(), rz_deg.to_radians());
            if let Some(axis) = reference.first_non_finite() {
                anyhow::bail!("set-reference: {axis} is not a finite number");
            }
            OperatorCommand::SetReference { reference }
        }
    };
    if !(args.wait.is_finite() && args.wait >= 0.0) {
        anyhow::bail!("--wait {}: must be zero or more seconds", args.wait);
    }
    let rt = crate::runtime(1)?;
    rt.block_on(async move {
        let session = args.zenoh.open().await?;
        let status = session
            .declare_subscriber(keys.control_status())
            .await
            .map_err(|e| anyhow::anyhow!("zenoh: subscribing control/status: {e}"))?;
        // Give the routes a moment to form before the put (a fresh session's first put can
        // otherwise go nowhere).
        tokio::time::sleep(Duration::from_millis(300)).await;
        let json = serde_json::to_vec(&cmd)?;
        session
            .put(keys.control_operator(), json)
            .encoding("application/json")
            .await
            .map_err(|e| anyhow::anyhow!("zenoh: put on control/operator: {e}"))?;
        println!("sent {} on {}", serde_json::to_string(&cmd)?, keys.control_operator());
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(args.wait);
        // Skip the status already on its way, show the first one made after the command.
        let sent_us = plyfollow_io::clock::wall_us();
        let mut code = ExitCode::SUCCESS;
        loop {
            let Ok(Ok(s)) = tokio::time::timeout_at(deadline, status.recv_async()).await else {
                if args.wait > 0.0 {
                    eprintln!(
                        "no control/status within {:.1} s: is the control node running on {}?",
                        args.wait,
                        keys.prefix()
                    );
                    code = ExitCode::FAILURE;
                }
                break;
            };
            let Ok(st) = serde_json::from_slice::<ControlStatus>(&s.payload().to_bytes()) else {
                continue;
            };
            if st.stamp_us < sent_us + 20_000 {
                continue;
            }
            let fault = match &st.fault {
                Some(f) if !st.status.contains(f.as_str()) => format!(" · fault: {f}"),
                _ => String::new(),
            };
            println!("control: {} · {} ({}){fault}", st.mode, st.status, st.status_code);
            break;
        }
        let _ = session.close().await;
        Ok(code)
    })
}
