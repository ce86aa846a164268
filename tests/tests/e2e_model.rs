//! The closed loop with the shipped CNN ensemble in it (`models/plyfollow-compact-patch4`, the default
//! of `config/sim.toml`): the simulator renders real depth frames, the perception node
//! preprocesses them and runs the three members with tract, the control node and the UR bridge
//! close the loop over real Zenoh and Modbus TCP, in real time.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use plyfollow_io::ZenohArgs;
use plyfollow_sim::cell::{CellOptions, EstimatorChoice, SilCell, free_port, shipped_config};
use plyfollow_tests::{DemoCheck, FOLLOW_DEMO_CHECKS, err_of, rest_error_words, retry_if_the_machine_froze, within_rest};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_the_shipped_model_the_robot_follows_each_motion_and_the_ply_returns_to_rest() {
    async fn attempt() {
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
        // follow_demo (FOLLOW_DEMO_CHECKS): step back, sideways, lift, turn. (`step_back` walks
        // 0.30 m in 2 s, faster than the speed limit: the ply leaves the envelope and the core
        // faults, as it should.) The lift is the check that a model which reads z off the floor's
        // distance fails: the robot rises, the floor moves away, and such a model saw the ply as
        // back at rest 53 mm too early.
        for DemoCheck { at_s: t, what, axis, by } in FOLLOW_DEMO_CHECKS {
            cell.sleep_until(t).await;
            let r = cell.record();
            let d = r.mean_truth(0.5).unwrap();
            let e = err_of(d, reference);
            eprintln!("after the {what}: {}", rest_error_words(e));
            assert!(
                within_rest(d, reference),
                "after the {what}: the true deformation {d:?} is not within 2 cm / 3° of the reference {reference:?} (errors {e:?}); {}",
                r.timing()
            );
            let moved = r.tcp.last().unwrap().1[axis] - start[axis];
            assert!(
                moved > 0.6 * by && moved < 1.4 * by,
                "after the {what}: the TCP moved {moved:+.3} along base axis {axis}, the person {by:+.3} (right sign, about as far)"
            );
            let s = r.last_status().unwrap();
            assert_eq!(s.mode, plyfollow_core::Mode::Following, "after the {what}: {s:?}; {}", r.timing());
            // The CNN really was in the loop: estimates came at about the camera's rate.
            assert!(r.estimates.len() as f64 > 15.0 * t, "{} estimates in {t} s", r.estimates.len());
        }
        cell.shutdown().await.unwrap();
    }
    retry_if_the_machine_froze(attempt).await;
}
