//! The shipped Zenoh configuration of a real cell (`config/zenoh/`), end to end: a CA and role
//! certificates made by `plyfollow_io::certs`, a router session opened in this process from
//! `router.json5` and client sessions from `client-*.json5` (only the certificate paths and the
//! loopback port overridden), real mutual TLS on loopback, and the router's access control.
//!
//! A denied put is dropped by the router without a word to the sender, so "denied" is asserted
//! as "never arrives at a subscriber within a bounded time while a permitted put sent *after* it
//! does arrive": the route was live the whole time, the test is not merely slow. Forged puts go
//! through `Session::put` (no declared publisher) so they leave the client even when the router
//! never told it about a subscriber: what a hostile client would do, and what the router's
//! ingress rules must stop.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use plyfollow_io::certs::{self, CertOptions, Role};
use zenoh::Session;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::{Sample, SampleKind};

/// How long a denied put is given to show up anyway.
const DENIED_WAIT: Duration = Duration::from_millis(500);
/// How long a permitted message may take (discovery over a fresh router included).
const ALLOWED_WAIT: Duration = Duration::from_secs(10);

const COMMAND: &str = "plyfollow/cell1/control/command";
const OPERATOR: &str = "plyfollow/cell1/control/operator";
const STATE: &str = "plyfollow/cell1/robot/state";

fn shipped(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/zenoh").join(file)
}

/// A scratch folder, removed when dropped.
struct Scratch(PathBuf);

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let d = std::env::temp_dir().join(format!("plyfollow-security-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        Scratch(d)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn set(config: &mut zenoh::Config, key: &str, value: &str) {
    config
        .insert_json5(key, value)
        .unwrap_or_else(|e| panic!("setting {key} = {value}: {e}"));
}

fn path_json(p: &Path) -> String {
    format!("{:?}", p.display().to_string())
}

/// A cell's router over the shipped `router.json5`, with the CA and every role's certificate.
struct Cell {
    certs: Scratch,
    endpoint: String,
    _router: Session,
}

impl Cell {
    async fn start(tag: &str) -> Cell {
        let certs = Scratch::new(tag);
        let opts = CertOptions { days: 2, force: false };
        certs::init_ca(&certs.0, &CertOptions { days: 3, force: false }).unwrap();
        for role in Role::ALL {
            certs::issue(&certs.0, role, &[], &opts).unwrap();
        }
        let port = common::free_port();
        let endpoint = format!("tls/127.0.0.1:{port}");
        let mut config = zenoh::Config::from_file(shipped("router.json5")).expect("the shipped router.json5 loads");
        let dir = &certs.0;
        set(
            &mut config,
            "transport/link/tls/root_ca_certificate",
            &path_json(&dir.join("ca.pem")),
        );
        set(
            &mut config,
            "transport/link/tls/listen_certificate",
            &path_json(&dir.join("router.pem")),
        );
        set(
            &mut config,
            "transport/link/tls/listen_private_key",
            &path_json(&dir.join("router-key.pem")),
        );
        set(&mut config, "listen/endpoints", &format!("[{endpoint:?}]"));
        let router = zenoh::open(config).await.expect("the router opens with the shipped configuration");
        Cell {
            certs,
            endpoint,
            _router: router,
        }
    }

    /// `client-ROLE.json5` pointed at this cell's router and certificates.
    fn client_config(&self, role: Role) -> zenoh::Config {
        let mut config = zenoh::Config::from_file(shipped(&format!("client-{role}.json5"))).expect("the shipped client file loads");
        let dir = &self.certs.0;
        set(&mut config, "connect/endpoints", &format!("[{:?}]", self.endpoint));
        set(
            &mut config,
            "transport/link/tls/root_ca_certificate",
            &path_json(&dir.join("ca.pem")),
        );
        set(
            &mut config,
            "transport/link/tls/connect_certificate",
            &path_json(&dir.join(role.cert_file())),
        );
        set(
            &mut config,
            "transport/link/tls/connect_private_key",
            &path_json(&dir.join(role.key_file())),
        );
        config
    }

    async fn client(&self, role: Role) -> Session {
        zenoh::open(self.client_config(role))
            .await
            .unwrap_or_else(|e| panic!("the {role} client cannot open a session: {e}"))
    }
}

type Sub = Subscriber<FifoChannelHandler<Sample>>;

async fn subscribe(s: &Session, key: &str) -> Sub {
    s.declare_subscriber(key).await.unwrap()
}

fn text(s: &Sample) -> String {
    String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()
}

/// Puts `payload` from `from` (once every 100 ms: the router learns of the subscriber a moment
/// after it is declared) until `sub` hears it; everything `sub` heard on the way.
async fn put_until_heard(from: &Session, key: &str, payload: &str, sub: &Sub) -> Vec<String> {
    let deadline = Instant::now() + ALLOWED_WAIT;
    let mut heard = Vec::new();
    while Instant::now() < deadline {
        from.put(key, payload).await.unwrap();
        let until = Instant::now() + Duration::from_millis(100);
        while let Ok(Ok(s)) = tokio::time::timeout_at(until.into(), sub.recv_async()).await {
            heard.push(text(&s));
            if heard.last().is_some_and(|h| h == payload) {
                return heard;
            }
        }
    }
    panic!("{payload:?} on {key} never arrived within {ALLOWED_WAIT:?} (heard {heard:?})");
}

/// Everything `sub` hears within `wait`.
async fn drain(sub: &Sub, wait: Duration) -> Vec<String> {
    let until = Instant::now() + wait;
    let mut heard = Vec::new();
    while let Ok(Ok(s)) = tokio::time::timeout_at(until.into(), sub.recv_async()).await {
        heard.push(text(&s));
    }
    heard
}

/// `forger`'s put on `key` never reaches `sub`, while `allowed`'s put sent right after it does
/// (the route to `sub` must already be live: call [`put_until_heard`] first; `sub` must belong
/// to another session than `forger`, whose own subscribers hear it locally).
async fn assert_dropped(forger: &Session, who: &str, allowed: &Session, key: &str, sub: &Sub) {
    let forged = format!("forged by {who}");
    forger
        .put(key, forged.as_str())
        .await
        .expect("a put the router refuses still succeeds for the sender: it is dropped silently");
    // The permitted put follows at once; it arrives within ALLOWED_WAIT or the route is broken.
    let marker = format!("after {who}'s forgery");
    allowed.put(key, marker.as_str()).await.unwrap();
    let mut heard = Vec::new();
    let deadline = Instant::now() + ALLOWED_WAIT;
    while !heard.contains(&marker) {
        match tokio::time::timeout_at(deadline.into(), sub.recv_async()).await {
            Ok(Ok(s)) => heard.push(text(&s)),
            _ => panic!("the permitted put after {who}'s on {key} did not arrive (heard {heard:?})"),
        }
    }
    heard.extend(drain(sub, DENIED_WAIT).await);
    assert!(!heard.contains(&forged), "{who}'s put on {key} reached a subscriber: {heard:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_nodes_talk_over_mutual_tls_with_their_role_certificates() {
    let cell = Cell::start("flow").await;
    let control = cell.client(Role::Control).await;
    let ur = cell.client(Role::Ur).await;

    // The way the nodes do it: declared publishers, a subscriber per input.
    let commands = subscribe(&ur, COMMAND).await;
    let states = subscribe(&control, STATE).await;
    let command_pub = control.declare_publisher(COMMAND).await.unwrap();
    let state_pub = ur.declare_publisher(STATE).await.unwrap();
    let deadline = Instant::now() + ALLOWED_WAIT;
    let (mut got_command, mut got_state) = (None, None);
    while (got_command.is_none() || got_state.is_none()) && Instant::now() < deadline {
        command_pub.put(r#"{"seq":1}"#).await.unwrap();
        state_pub.put(r#"{"stamp_us":1}"#).await.unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        if let Ok(Some(s)) = commands.try_recv() {
            got_command = Some(text(&s));
        }
        if let Ok(Some(s)) = states.try_recv() {
            got_state = Some(text(&s));
        }
    }
    assert_eq!(got_command.as_deref(), Some(r#"{"seq":1}"#), "control/command: control → ur");
    assert_eq!(got_state.as_deref(), Some(r#"{"stamp_us":1}"#), "robot/state: ur → control");

    // The bridge sees the control node's token and its claim token come and go (a watch on
    // each: the rules name both key expressions, not alive/control/**). With history, so that a
    // token reaching the router before the watch's declaration is reported too.
    let watch = ur
        .liveliness()
        .declare_subscriber("plyfollow/cell1/alive/control")
        .history(true)
        .await
        .unwrap();
    let watch_claims = ur
        .liveliness()
        .declare_subscriber("plyfollow/cell1/alive/control/*")
        .history(true)
        .await
        .unwrap();
    let alive = control.liveliness().declare_token("plyfollow/cell1/alive/control").await.unwrap();
    let claim = format!("plyfollow/cell1/alive/control/{}", control.zid());
    let claim_token = control.liveliness().declare_token(claim.as_str()).await.unwrap();
    for (w, key) in [(&watch, "plyfollow/cell1/alive/control"), (&watch_claims, claim.as_str())] {
        let s = tokio::time::timeout(ALLOWED_WAIT, w.recv_async())
            .await
            .unwrap_or_else(|_| panic!("the ur role never saw {key}"))
            .unwrap();
        assert_eq!((s.kind(), s.key_expr().as_str()), (SampleKind::Put, key));
    }
    let replies = ur.liveliness().get("plyfollow/cell1/alive/control/*").await.unwrap();
    let first = tokio::time::timeout(ALLOWED_WAIT, replies.recv_async()).await.unwrap().unwrap();
    assert_eq!(first.result().unwrap().key_expr().as_str(), claim);
    drop(claim_token);
    drop(alive);
    for w in [&watch, &watch_claims] {
        let gone = tokio::time::timeout(ALLOWED_WAIT, w.recv_async()).await.unwrap().unwrap();
        assert_eq!(gone.kind(), SampleKind::Delete, "the control node's going away reaches the bridge");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_without_a_certificate_of_the_cell_cannot_connect() {
    let cell = Cell::start("nocert").await;
    // The monitor's file, certificate left out: TLS, the right CA, no client certificate.
    let mut bare = cell.client_config(Role::Monitor);
    set(&mut bare, "transport/link/tls/enable_mtls", "false");
    set(&mut bare, "transport/link/tls/connect_certificate", "null");
    set(&mut bare, "transport/link/tls/connect_private_key", "null");
    let opened = tokio::time::timeout(ALLOWED_WAIT, zenoh::open(bare)).await.expect("open answers");
    let e = opened.expect_err("a client without a certificate opened a session to the router");
    assert!(e.to_string().contains("Unable to connect"), "{e}");

    // A certificate with the control role's common name, from another CA: refused all the same.
    let other = Scratch::new("nocert-other");
    certs::init_ca(&other.0, &CertOptions { days: 3, force: false }).unwrap();
    certs::issue(&other.0, Role::Control, &[], &CertOptions { days: 2, force: false }).unwrap();
    let mut forged = cell.client_config(Role::Control);
    set(
        &mut forged,
        "transport/link/tls/connect_certificate",
        &path_json(&other.0.join("control.pem")),
    );
    set(
        &mut forged,
        "transport/link/tls/connect_private_key",
        &path_json(&other.0.join("control-key.pem")),
    );
    let opened = tokio::time::timeout(ALLOWED_WAIT, zenoh::open(forged)).await.expect("open answers");
    assert!(opened.is_err(), "a control certificate from another CA opened a session");

    // Plain TCP to the TLS port.
    let mut tcp = zenoh::Config::default();
    set(&mut tcp, "mode", r#""client""#);
    set(&mut tcp, "scouting/multicast/enabled", "false");
    set(
        &mut tcp,
        "connect/endpoints",
        &format!("[{:?}]", cell.endpoint.replace("tls/", "tcp/")),
    );
    let opened = tokio::time::timeout(ALLOWED_WAIT, zenoh::open(tcp)).await.expect("open answers");
    assert!(opened.is_err(), "a plain TCP client opened a session to the TLS listener");

    // And the cell's own certificate still gets in (the refusals above are not a broken router).
    let monitor = cell.client(Role::Monitor).await;
    drop(monitor);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_monitor_reads_the_cell_and_can_command_nothing() {
    let cell = Cell::start("monitor").await;
    let control = cell.client(Role::Control).await;
    let ur = cell.client(Role::Ur).await;
    let operator = cell.client(Role::Operator).await;
    let monitor = cell.client(Role::Monitor).await;

    // It reads robot/state and control/command.
    let monitor_states = subscribe(&monitor, STATE).await;
    put_until_heard(&ur, STATE, "state 1", &monitor_states).await;
    let monitor_commands = subscribe(&monitor, COMMAND).await;
    put_until_heard(&control, COMMAND, "command 1", &monitor_commands).await;

    // It cannot command the robot: the bridge never hears its twist.
    let bridge_commands = subscribe(&ur, COMMAND).await;
    put_until_heard(&control, COMMAND, "command 2", &bridge_commands).await;
    assert_dropped(&monitor, "the monitor", &control, COMMAND, &bridge_commands).await;
    // Even through a declared publisher (which the router never tells about subscribers).
    let publisher = monitor.declare_publisher(COMMAND).await.unwrap();
    publisher.put("forged by the monitor's publisher").await.unwrap();
    control.put(COMMAND, "command 3").await.unwrap();
    let heard = put_until_heard(&control, COMMAND, "command 4", &bridge_commands).await;
    let heard = [heard, drain(&bridge_commands, DENIED_WAIT).await].concat();
    assert!(!heard.iter().any(|h| h.contains("forged")), "{heard:?}");

    // Nor operate it: the control node never hears its operator command.
    let control_ops = subscribe(&control, OPERATOR).await;
    put_until_heard(&operator, OPERATOR, "enable", &control_ops).await;
    assert_dropped(&monitor, "the monitor", &operator, OPERATOR, &control_ops).await;

    // Nor pose as the control node: its alive/control token never reaches the bridge, whose
    // watch does see the real one.
    let watch = ur
        .liveliness()
        .declare_subscriber("plyfollow/cell1/alive/control")
        .history(true)
        .await
        .unwrap();
    let watch_claims = ur
        .liveliness()
        .declare_subscriber("plyfollow/cell1/alive/control/*")
        .history(true)
        .await
        .unwrap();
    let fake = monitor.liveliness().declare_token("plyfollow/cell1/alive/control").await.unwrap();
    let fake_claim = monitor
        .liveliness()
        .declare_token("plyfollow/cell1/alive/control/fake")
        .await
        .unwrap();
    tokio::time::sleep(DENIED_WAIT).await;
    let real_claim = format!("plyfollow/cell1/alive/control/{}", control.zid());
    let _real = control.liveliness().declare_token("plyfollow/cell1/alive/control").await.unwrap();
    let _real_claim = control.liveliness().declare_token(real_claim.as_str()).await.unwrap();
    for (w, key) in [(&watch, "plyfollow/cell1/alive/control"), (&watch_claims, real_claim.as_str())] {
        let s = tokio::time::timeout(ALLOWED_WAIT, w.recv_async()).await.unwrap().unwrap();
        assert_eq!(
            s.key_expr().as_str(),
            key,
            "the bridge's first sight of a control token is the real one"
        );
        assert!(
            tokio::time::timeout(DENIED_WAIT, w.recv_async()).await.is_err(),
            "a second token on {key}: the monitor's"
        );
    }
    let mut claims = Vec::new();
    let replies = ur.liveliness().get("plyfollow/cell1/alive/control/*").await.unwrap();
    while let Ok(r) = replies.recv_async().await {
        claims.push(r.result().unwrap().key_expr().as_str().to_owned());
    }
    assert_eq!(claims, [real_claim], "the bridge's query finds the real claim only");
    // (A session's own tokens answer its own queries: the monitor's fakes would be in its list.)
    drop((fake, fake_claim));

    // It sees who is alive (what `plyfollow monitor` asks every second).
    let _ur_token = ur.liveliness().declare_token("plyfollow/cell1/alive/ur").await.unwrap();
    let deadline = Instant::now() + ALLOWED_WAIT;
    let mut alive = Vec::new();
    while Instant::now() < deadline {
        let replies = monitor.liveliness().get("plyfollow/cell1/alive/*").await.unwrap();
        alive.clear();
        while let Ok(r) = replies.recv_async().await {
            alive.push(r.result().unwrap().key_expr().as_str().to_owned());
        }
        alive.sort();
        if alive.len() == 2 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(alive, ["plyfollow/cell1/alive/control", "plyfollow/cell1/alive/ur"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_operator_operates_but_cannot_command_the_robot() {
    let cell = Cell::start("operator").await;
    let control = cell.client(Role::Control).await;
    let ur = cell.client(Role::Ur).await;
    let operator = cell.client(Role::Operator).await;

    let control_ops = subscribe(&control, OPERATOR).await;
    let heard = put_until_heard(&operator, OPERATOR, r#"{"command":"enable"}"#, &control_ops).await;
    assert_eq!(heard.last().map(String::as_str), Some(r#"{"command":"enable"}"#));

    let bridge_commands = subscribe(&ur, COMMAND).await;
    put_until_heard(&control, COMMAND, "command 1", &bridge_commands).await;
    assert_dropped(&operator, "the operator", &control, COMMAND, &bridge_commands).await;

    // Roles other than control cannot command the robot either; nobody but the bridge may
    // publish robot/state.
    let perception = cell.client(Role::Perception).await;
    let camera = cell.client(Role::Camera).await;
    assert_dropped(&perception, "perception", &control, COMMAND, &bridge_commands).await;
    assert_dropped(&camera, "the camera", &control, COMMAND, &bridge_commands).await;
    // (The subscriber is another control session: a session's own subscribers hear its puts
    // locally, without the router.)
    let control2 = cell.client(Role::Control).await;
    let control_states = subscribe(&control2, STATE).await;
    put_until_heard(&ur, STATE, "state 1", &control_states).await;
    assert_dropped(&control, "the control node", &ur, STATE, &control_states).await;
    assert_dropped(&operator, "the operator", &ur, STATE, &control_states).await;
}
