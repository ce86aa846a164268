//! End to end on the wall clock, the smoke tests of the real shells: the simulated cell
//! (`plyfollow-sim`'s world with its emulated UR controller on real Modbus TCP) and the real
//! nodes — perception (the truth stand-in), the control node, the UR bridge — on real Zenoh over
//! loopback, in real time: the demo's follow, and a bridge that dies (its real task gone, the
//! follower's watchdog on real registers). The closed loop's logic (these and the silent control
//! node, protective stop, set-reference, operator stop, every fault of the matrix) is tested in
//! virtual time, deterministically (`virtual_loop.rs`).
//! Each test is its own cell (own name, Modbus port and Zenoh port), so they run side by side.
//! A scenario that fails while the machine itself stopped (see
//! [`plyfollow_tests::FreezeWatch`]) runs again, at most three times in all, and says so.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use plyfollow_core::Mode;
use plyfollow_io::ZenohArgs;
use plyfollow_sim::cell::{CellOptions, Record, SilCell, free_port, shipped_config};
use plyfollow_tests::{DemoCheck, FOLLOW_DEMO_CHECKS, err_of, retry_if_the_machine_froze, within_rest};
use tokio_modbus::client::Reader;

fn options(cell: &str, scenario: &str) -> CellOptions {
    let port = free_port().unwrap();
    CellOptions {
        scenario: Some(scenario.to_owned()),
        cell: Some(cell.to_owned()),
        zenoh: ZenohArgs::listen_on(&format!("tcp/127.0.0.1:{port}")),
        ..CellOptions::new(shipped_config())
    }
}

/// The cells of this file start one at a time: five worlds being built and five sets of nodes
/// starting at once on a 2-core machine once made a world fall 135 ms behind the wall clock, so
/// the core faulted on stale robot state (105) before the test began — the right reaction, but
/// not what these tests are about.
static STARTING: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

async fn start(o: CellOptions) -> Result<SilCell, plyfollow_sim::cell::CellError> {
    let _one_at_a_time = STARTING.lock().await;
    let cell = SilCell::start(o).await?;
    // Let this cell's world and nodes settle before the next one starts.
    tokio::time::sleep(Duration::from_millis(300)).await;
    Ok(cell)
}

/// Enables a `follow_demo` cell and waits until 4 s, mid-way through the person's 0.30 m step
/// back (2–6 s), when the robot moves at about its fastest; checks that it moves and that the
/// core is following, and returns the TCP's speed (m/s). (Not `step_back`: its 0.30 m in 2 s
/// is faster than the robot's 0.25 m/s, so the ply stretches towards the envelope's edge — 134
/// mm of 120 mm measured at 3.5 s — and a slow machine saw the core fault on it (111) before
/// the failure under test was injected.)
async fn follow_into_the_step_back(cell: &SilCell) -> f64 {
    cell.enable(Duration::from_secs(5)).await.unwrap();
    cell.sleep_until(4.0).await;
    let speed = cell.record().tcp_speed(0.1).unwrap();
    assert!(speed > 0.03, "the robot should be following the person, moving at {speed} m/s");
    let before = cell.record().last_status().cloned().unwrap();
    assert_eq!(
        before.mode,
        Mode::Following,
        "the core must be following before the test starts ({}); {}",
        before.status,
        cell.record().timing()
    );
    speed
}

/// The first instant after which the true TCP position stayed still (`sim/truth`, 30 Hz).
fn came_to_rest_at(r: &Record) -> f64 {
    let mut t = r.tcp.last().unwrap().0;
    for w in r.tcp.windows(2).rev() {
        let d = ((w[1].1[0] - w[0].1[0]).powi(2) + (w[1].1[1] - w[0].1[1]).powi(2) + (w[1].1[2] - w[0].1[2]).powi(2)).sqrt();
        if d > 1e-5 {
            break;
        }
        t = w[0].0;
    }
    t
}

fn last_tcp(r: &Record) -> [f64; 6] {
    r.tcp.last().unwrap().1
}

/// The follower status (register 141) read straight from the emulated controller.
async fn follower_status(address: &str) -> u16 {
    let mut ctx = tokio_modbus::client::tcp::connect(address.parse().unwrap()).await.unwrap();
    ctx.read_holding_registers(141, 1).await.unwrap().unwrap()[0]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_robot_follows_each_motion_with_the_right_sign_and_the_ply_returns_to_rest() {
    async fn attempt() {
        let cell = start(options("e2e-follow", "follow_demo")).await.unwrap();
        let reference = cell.config.config.core.reference;
        cell.enable(Duration::from_secs(5)).await.unwrap();
        let start = last_tcp(&cell.record());
        for DemoCheck { at_s: t, what, axis, by } in FOLLOW_DEMO_CHECKS {
            cell.sleep_until(t).await;
            let r = cell.record();
            let d = r.mean_truth(0.5).unwrap();
            assert!(
                within_rest(d, reference),
                "after the {what}: the true deformation {d:?} is not within 2 cm / 3° of the reference {reference:?} (errors {:?})",
                err_of(d, reference)
            );
            let tcp = last_tcp(&r);
            let moved = tcp[axis] - start[axis];
            assert!(
                moved > 0.6 * by && moved < 1.4 * by,
                "after the {what}: the TCP moved {moved:+.3} along base axis {axis}, the person {by:+.3} (right sign, about as far)"
            );
            let s = r.last_status().unwrap();
            assert!(
                s.mode == Mode::Following,
                "after the {what}: mode {} ({}); {}",
                s.mode,
                s.status,
                r.timing()
            );
        }
        eprintln!("e2e-follow timing: {}", cell.record().timing());
        let (r, report) = cell.shutdown().await.unwrap();
        assert!(report.steps > 10_000, "the world ran {} cycles", report.steps);
        assert_eq!(r.malformed, 0);
        // Every command was within the configured limits (0.25 m/s, 0.5 rad/s).
        for (_, c) in &r.commands {
            let v = (c.twist[0].powi(2) + c.twist[1].powi(2) + c.twist[2].powi(2)).sqrt();
            let w = (c.twist[3].powi(2) + c.twist[4].powi(2) + c.twist[5].powi(2)).sqrt();
            assert!(v <= 0.25 + 1e-9 && w <= 0.5 + 1e-9, "command {c:?} beyond the limits");
        }
    }
    retry_if_the_machine_froze(attempt).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn when_the_bridge_dies_the_followers_watchdog_stops_the_robot() {
    async fn attempt() {
        let mut cell = start(options("e2e-bridge", "follow_demo")).await.unwrap();
        let address = cell.config.config.ur.address.clone();
        let speed = follow_into_the_step_back(&cell).await;
        let died_at = cell.now_s();
        cell.kill_bridge();
        let timeout_s = f64::from(cell.config.config.ur.command_timeout_ms) * 1e-3;
        cell.wait_for("the robot to come to rest", Duration::from_secs(3), |r| {
            r.tcp.last().is_some_and(|s| s.0 > died_at + 0.2) && r.tcp_speed(0.1).is_some_and(|v| v < 0.002)
        })
        .await
        .unwrap();
        let rest_at = came_to_rest_at(&cell.record());
        // The watchdog fires after command_timeout_ms (100 ms) without a new block, then stopl at
        // the last block's acceleration (0.5 m/s²).
        let bound = timeout_s + speed / cell.config.config.core.limits.linear_acceleration + 0.35;
        eprintln!(
            "dead bridge: moving at {speed:.3} m/s, at rest {:.3} s later (bound {bound:.3} s)",
            rest_at - died_at
        );
        assert!(rest_at - died_at <= bound, "the watchdog took too long: {:.3} s", rest_at - died_at);
        // The follower stopped by its watchdog: status 2.
        assert_eq!(follower_status(&address).await, 2);
        cell.shutdown().await.unwrap();
    }
    retry_if_the_machine_froze(attempt).await;
}
