//! The closed loop with the shipped CNN ensemble in it (`models/plyfollow-compact`, the default
//! of `config/sim.toml`): the simulator renders real depth frames, the perception node
//! preprocesses them and runs the three members with tract, the control node and the UR bridge
//! close the loop over real Zenoh and Modbus TCP, in real time.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use plyfollow_io::ZenohArgs;
use plyfollow_sim::cell::{CellOptions, EstimatorChoice, SilCell, free_port, shipped_config};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_the_shipped_model_the_robot_follows_a_step_back_and_the_ply_returns_to_rest() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_test_writer()
        .try_init();
    let port = free_port().unwrap();
    let cell = SilCell::start(CellOptions {
        scenario: Some("follow_demo".into()),
        cell: Some("e2e-model".into()),
        zenoh: ZenohArgs::listen_on(&format!("tcp/127.0.0.1:{port}")),
        estimator: EstimatorChoice::Model(None),
        ..CellOptions::new(shipped_config())
    })
    .await
    .unwrap();
    let reference = cell.config.config.core.reference;
    cell.enable(Duration::from_secs(10)).await.unwrap();
    let start = cell.record().tcp.last().unwrap().1;
    // follow_demo begins with a step back of +0.30 m on y from 2 s to 6 s (at most 0.11 m/s,
    // within the robot's 0.25 m/s), then the person stands until 10 s. (`step_back` walks the
    // same 0.30 m in 2 s, faster than the speed limit: the ply leaves the envelope and the core
    // faults, as it should.)
    cell.sleep_until(9.8).await;
    {
        let r = cell.record();
        let d = r.mean_truth(0.5).unwrap();
        let e = d.minus(&reference).to_array();
        assert!(
            e[..3].iter().all(|v| v.abs() <= 0.02) && e[3..].iter().all(|v| v.abs() <= 3f64.to_radians()),
            "the true deformation {d:?} is not within 2 cm / 3° of the reference {reference:?} (errors {e:?})"
        );
        let moved = r.tcp.last().unwrap().1[1] - start[1];
        assert!(
            moved > 0.2 && moved < 0.4,
            "the TCP moved {moved:+.3} m on y; the person stepped back 0.30 m (+y)"
        );
        let s = r.last_status().unwrap();
        assert_eq!(s.mode, "following", "{s:?}");
        // The CNN really was in the loop: estimates came at about the camera's rate.
        assert!(r.estimates.len() > 150, "{} estimates in 9.8 s", r.estimates.len());
    }
    cell.shutdown().await.unwrap();
}
