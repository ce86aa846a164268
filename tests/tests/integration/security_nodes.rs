//! The real control node and UR bridge as Zenoh clients of a router on the shipped
//! `config/zenoh/router.json5`, each with its own role's client file and certificate (mutual TLS
//! on loopback), the bridge driving the emulated controller over real Modbus TCP: robot state
//! and commands flow; a monitor-certificate client's follow commands never reach the robot,
//! while the same command from a control-certificate client moves it.
//!
//! (`io/tests/integration/security.rs` checks the rules one by one with plain sessions.)

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use plyfollow_core::Params;
use plyfollow_io::certs::{self, CertOptions, Role};
use plyfollow_io::clock::wall_us;
use plyfollow_io::msg::control::SessionId;
use plyfollow_io::ur::ControlClaim;
use plyfollow_io::{CommandMode, ControlNode, ControlOptions, Keys, TwistCommand, UrBridge, UrBridgeOptions};
use plyfollow_tests::{UrRig, free_port, wait_until};
use plyfollow_world::ur::FollowerStatus;

const LONG: Duration = Duration::from_secs(10);

fn shipped(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/zenoh").join(file)
}

fn set(config: &mut zenoh::Config, key: &str, value: &str) {
    config
        .insert_json5(key, value)
        .unwrap_or_else(|e| panic!("setting {key} = {value}: {e}"));
}

fn quoted(p: &Path) -> String {
    format!("{:?}", p.display().to_string())
}

/// Removes the certificates when the test ends, passed or not.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn client_config(role: Role, certs: &Path, endpoint: &str) -> zenoh::Config {
    let mut c = zenoh::Config::from_file(shipped(&format!("client-{role}.json5"))).unwrap();
    set(&mut c, "connect/endpoints", &format!("[{endpoint:?}]"));
    set(&mut c, "transport/link/tls/root_ca_certificate", &quoted(&certs.join("ca.pem")));
    set(
        &mut c,
        "transport/link/tls/connect_certificate",
        &quoted(&certs.join(role.cert_file())),
    );
    set(
        &mut c,
        "transport/link/tls/connect_private_key",
        &quoted(&certs.join(role.key_file())),
    );
    c
}

fn follow(session: SessionId, seq: u64) -> Vec<u8> {
    serde_json::to_vec(&TwistCommand {
        session,
        seq,
        stamp_us: wall_us(),
        valid_for_us: 2_000_000,
        mode: CommandMode::Follow,
        twist: [0.02, 0.0, 0.0, 0.0, 0.0, 0.0],
        acceleration: 0.5,
        angular_acceleration: 1.0,
    })
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_real_nodes_run_over_mutual_tls_and_a_monitor_cannot_move_the_robot() {
    plyfollow_tests::init_logs();
    let dir = Scratch(std::env::temp_dir().join(format!("plyfollow-security-nodes-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&dir.0);
    certs::init_ca(&dir.0, &CertOptions { days: 3, force: false }).unwrap();
    for role in [Role::Router, Role::Control, Role::Ur, Role::Monitor] {
        certs::issue(&dir.0, role, &[], &CertOptions { days: 2, force: false }).unwrap();
    }
    let endpoint = format!("tls/127.0.0.1:{}", free_port().unwrap());
    let mut router = zenoh::Config::from_file(shipped("router.json5")).unwrap();
    set(
        &mut router,
        "transport/link/tls/root_ca_certificate",
        &quoted(&dir.0.join("ca.pem")),
    );
    set(
        &mut router,
        "transport/link/tls/listen_certificate",
        &quoted(&dir.0.join("router.pem")),
    );
    set(
        &mut router,
        "transport/link/tls/listen_private_key",
        &quoted(&dir.0.join("router-key.pem")),
    );
    set(&mut router, "listen/endpoints", &format!("[{endpoint:?}]"));
    let _router = zenoh::open(router).await.unwrap();

    let ur = UrRig::default_controller().await.unwrap();
    let keys = Keys::default();
    let ur_session = zenoh::open(client_config(Role::Ur, &dir.0, &endpoint)).await.unwrap();
    let control_session = zenoh::open(client_config(Role::Control, &dir.0, &endpoint)).await.unwrap();
    let bridge = UrBridge::start(
        &ur_session,
        &keys,
        UrBridgeOptions {
            address: ur.addr.to_string(),
            ..UrBridgeOptions::default()
        },
    )
    .await
    .unwrap();
    let control = ControlNode::start(&control_session, &keys, Params::default(), ControlOptions::default())
        .await
        .unwrap();

    // robot/state reaches the control node and its commands reach the bridge, which judges
    // them as the holder's (the disabled control node commands stops: at rest, nothing to write).
    assert!(
        wait_until(LONG, || control.counters().robot_states > 10
            && bridge.counters().commands_received > 10)
        .await,
        "no traffic through the router: control {:?}, bridge {:?}",
        control.counters(),
        bridge.counters()
    );
    // Through a router Zenoh may deliver the control node's first commands before its claim's
    // liveliness token: those few are refused as from no holder (foreign, never a stop), and
    // once the claim is seen none is (at 125 Hz, 25 commands are the bridge's 200 ms grace).
    let early = bridge.counters();
    assert_eq!(early.commands_refused, early.commands_foreign, "{early:?}");
    assert!(early.commands_refused <= 25, "{early:?}");
    assert!(
        wait_until(LONG, || bridge.counters().commands_received > early.commands_received + 10).await,
        "{:?}",
        bridge.counters()
    );
    assert_eq!(
        bridge.counters().commands_refused,
        early.commands_refused,
        "{:?}",
        bridge.counters()
    );
    // The control node is disabled until an operator enables it: it commands stops.
    assert_ne!(ur.sim(|s| s.status().follower), FollowerStatus::Following);
    control.stop();

    // A monitor's follow command, again and again for a second: nothing reaches the bridge.
    let monitor = zenoh::open(client_config(Role::Monitor, &dir.0, &endpoint)).await.unwrap();
    let received = bridge.counters().commands_received;
    let start = Instant::now();
    let mut seq = 1_000;
    while start.elapsed() < Duration::from_secs(1) {
        seq += 1;
        monitor
            .put(keys.control_command(), follow(SessionId::of(&monitor), seq))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(
        bridge.counters().commands_received,
        received,
        "a monitor's command reached the bridge"
    );
    assert_ne!(ur.sim(|s| s.status().follower), FollowerStatus::Following);

    // The same command from a control-certificate client (holding the control node's tokens,
    // as the control node does) moves the robot: the monitor's were refused, not ineffective.
    let control2 = zenoh::open(client_config(Role::Control, &dir.0, &endpoint)).await.unwrap();
    let claim = ControlClaim::declare(&control2, &keys).await.unwrap();
    let deadline = Instant::now() + LONG;
    while ur.sim(|s| s.status().follower) != FollowerStatus::Following {
        assert!(
            Instant::now() < deadline,
            "a control client's follow command never moved the robot: bridge {:?}",
            bridge.counters()
        );
        seq += 1;
        control2.put(keys.control_command(), follow(claim.session(), seq)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The claim held through the router for two seconds more is never taken as lost (its
    // token may be withdrawn and declared again within the guard's grace) and the robot keeps
    // following: no stop ramp from a claim that is still there.
    let lost = bridge.counters().control_lost;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(2) {
        seq += 1;
        control2.put(keys.control_command(), follow(claim.session(), seq)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(bridge.counters().control_lost, lost, "{:?}", bridge.counters());
    assert_eq!(ur.sim(|s| s.status().follower), FollowerStatus::Following);
    bridge.stop().await;
    drop(ur);
}
