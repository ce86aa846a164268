//! Measures the control loop's timing: starts the control node on loopback Zenoh with synthetic
//! inputs (a running robot at 125 Hz, estimates at 30 Hz, enabled and following) for N seconds,
//! then prints the loop statistics of the whole run and of the worst status window.
//!
//! `cargo run --release -p plyfollow-io --example control_loop_stats -- [SECONDS] [SPIN_US]`
//! (default 10 s and the node's default spin margin); `bench/control-loop.sh` runs it.
#![allow(clippy::unwrap_used)]

use std::sync::{Arc, Mutex};
use std::time::Duration;

use plyfollow_core::{Deformation, Params, PerAxis};
use plyfollow_io::clock::wall_us;
use plyfollow_io::{ControlNode, ControlOptions, ControlStatus, Estimate, Keys, LinkState, OperatorCommand, RobotState, ZenohArgs};

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let mut args = std::env::args().skip(1);
    let seconds: f64 = args.next().map_or(10.0, |s| s.parse().expect("SECONDS: a number"));
    let defaults = ControlOptions::default();
    let spin = args
        .next()
        .map_or(defaults.spin, |s| Duration::from_micros(s.parse().expect("SPIN_US: an integer")));
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let node_session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let feeder = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell("bench").unwrap();
    let params = Params::default();
    let node = ControlNode::start(&node_session, &keys, params, ControlOptions { spin, ..defaults })
        .await
        .unwrap();
    let statuses = Arc::new(Mutex::new(Vec::<ControlStatus>::new()));
    let st = statuses.clone();
    let _status_sub = feeder
        .declare_subscriber(keys.control_status())
        .callback(move |s| st.lock().unwrap().push(serde_json::from_slice(&s.payload().to_bytes()).unwrap()))
        .await
        .unwrap();
    let robot = feeder.declare_publisher(keys.robot_state()).await.unwrap();
    let estimates = feeder.declare_publisher(keys.perception_estimate()).await.unwrap();
    let mut tick = tokio::time::interval(Duration::from_millis(8));
    let ticks = (seconds * 125.0) as u64;
    for k in 0..ticks {
        tick.tick().await;
        let msg = RobotState {
            seq: k,
            stamp_us: wall_us() - 500,
            link: LinkState::Connected,
            tcp_pose: [0.4, 0.0, 0.3, 0.0, 0.0, 0.0],
            joints: [0.0; 6],
            robot_mode: 7,
            safety_mode: 1,
            protective_stop: false,
            emergency_stop: false,
            follower_status: 1,
            heartbeat_echo: 0,
            follower_stalled: false,
            poll_us: 400,
            last_error: None,
            guard: Default::default(),
        };
        robot.put(serde_json::to_vec(&msg).unwrap()).await.unwrap();
        if k.is_multiple_of(4) {
            let e = Estimate {
                seq: k,
                frame_seq: k,
                captured_stamp_us: wall_us() - 30_000,
                value: Deformation::new(0.0, 0.70, 0.0, 0.0, 0.0),
                spread: PerAxis::default(),
                members: vec![],
                preprocess_us: 0,
                inference_us: 0,
                valid_fraction: 1.0,
            };
            estimates.put(serde_json::to_vec(&e).unwrap()).await.unwrap();
        }
        if k % 125 == 10 {
            feeder
                .put(keys.control_operator(), serde_json::to_vec(&OperatorCommand::Enable).unwrap())
                .await
                .unwrap();
        }
    }
    let report = node.stop();
    let s = report.loop_stats;
    let windows = statuses.lock().unwrap().clone();
    let worst_p99 = windows.iter().map(|w| w.period.lateness_p99_us).fold(0.0, f64::max);
    let following = windows.iter().filter(|w| w.mode == plyfollow_core::Mode::Following).count();
    println!(
        "control loop, {seconds} s at {} us period, spin margin {} us",
        params.control_period_us.micros,
        spin.as_micros()
    );
    println!("  ticks              {}", s.ticks);
    println!(
        "  period mean        {:.1} us (min {:.0}, max {:.0})",
        s.period_mean_us, s.period_min_us, s.period_max_us
    );
    println!("  lateness mean      {:.1} us", s.lateness_mean_us);
    println!("  lateness p99       {:.0} us", s.lateness_p99_us);
    println!("  lateness max       {:.0} us", s.lateness_max_us);
    println!("  overruns           {}", s.overruns);
    println!("  work max           {:.0} us", s.work_max_us);
    println!(
        "  status windows     {} ({following} following), worst window p99 {worst_p99:.0} us",
        windows.len()
    );
    println!("  counters           {:?}", report.counters);
}
