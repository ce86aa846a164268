//! The UR bridge against a UR stand-in we did not write: pymodbus's Modbus TCP server holding
//! registers encoded from UR's published table (`tests/pymodbus/ur_standin.py`), for a known
//! arm state with negative joints. A decoder that read 270–275 as two's complement, or ignored
//! the revolution counters 320–325, fails here even if it agrees with our own emulation.

#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use plyfollow_io::{Keys, LinkState, RobotState, UrBridge, UrBridgeOptions};
use plyfollow_tests::{free_port, lock, wait_until, zenoh_pair};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The pymodbus environment's python (made by `tests/pymodbus/setup.sh` if missing).
fn python() -> PathBuf {
    let out = Command::new("bash")
        .arg(root().join("tests/pymodbus/setup.sh"))
        .stderr(Stdio::inherit())
        .output()
        .expect("running tests/pymodbus/setup.sh");
    assert!(out.status.success(), "tests/pymodbus/setup.sh failed: {:?}", out.status);
    PathBuf::from(String::from_utf8(out.stdout).unwrap().lines().last().unwrap().trim())
}

struct Standin(Child);

impl Drop for Standin {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bridge_decodes_a_ur_stand_in_written_from_urs_table() {
    let port = free_port().unwrap();
    let mut child = Command::new(python())
        .arg(root().join("tests/pymodbus/ur_standin.py"))
        .arg(port.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let _standin = Standin(child);
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    let want: serde_json::Value = serde_json::from_str(&line).unwrap();
    let joints: Vec<f64> = serde_json::from_value(want["joints"].clone()).unwrap();
    let tcp: Vec<f64> = serde_json::from_value(want["tcp"].clone()).unwrap();

    let (a, b) = zenoh_pair().await.unwrap();
    let keys = Keys::for_cell(&format!("standin{port}")).unwrap();
    let states = Arc::new(Mutex::new(Vec::<RobotState>::new()));
    let s = states.clone();
    let _sub = b
        .declare_subscriber(keys.robot_state())
        .callback(move |sample| {
            if let Ok(st) = serde_json::from_slice::<RobotState>(&sample.payload().to_bytes()) {
                lock(&s).push(st);
            }
        })
        .await
        .unwrap();
    let options = UrBridgeOptions {
        address: format!("127.0.0.1:{port}"),
        reconnect_min: Duration::from_millis(50),
        reconnect_max: Duration::from_millis(200),
        ..UrBridgeOptions::default()
    };
    let bridge = UrBridge::start(&a, &keys, options).await.unwrap();
    // The server takes a moment to listen after printing: the bridge reconnects until it does.
    assert!(
        wait_until(Duration::from_secs(20), || lock(&states)
            .iter()
            .any(|s| s.link == LinkState::Connected))
        .await,
        "no connected robot/state from the stand-in"
    );
    let st = lock(&states)
        .iter()
        .rev()
        .find(|s| s.link == LinkState::Connected)
        .cloned()
        .unwrap();
    for i in 0..6 {
        assert!(
            (st.joints[i] - joints[i]).abs() <= 0.5e-3 + 1e-9,
            "joint {i}: decoded {} rad, the stand-in holds {} rad",
            st.joints[i],
            joints[i]
        );
        let tol = if i < 3 { 0.5e-4 } else { 0.5e-3 } + 1e-9;
        assert!((st.tcp_pose[i] - tcp[i]).abs() <= tol, "tcp[{i}] {} vs {}", st.tcp_pose[i], tcp[i]);
    }
    assert_eq!((st.robot_mode, st.safety_mode), (7, 1));
    let report = bridge.stop().await;
    assert!(report.stop_written, "{report:?}");
}
