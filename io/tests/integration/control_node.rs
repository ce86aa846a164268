//! The control node on real Zenoh (loopback, two peer sessions): a running robot and a person
//! who stepped back make it command +y within the limits; stale estimates, a lost robot link and
//! an operator stop bring the command to zero and the mode to Hold/Fault; malformed inputs are
//! counted and ignored; the status arrives at about 10 Hz; `stop()` publishes a final Stop.
//!
//! Timing bounds are generous: the machine is shared and slow, and a test must not fail because
//! of that.
#![allow(clippy::unwrap_used)]

use crate::common;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::free_port;
use plyfollow_core::{Deformation, Mode, Params, PerAxis};
use plyfollow_io::clock::wall_us;
use plyfollow_io::{
    CommandMode, ControlNode, ControlOptions, ControlStatus, Estimate, Keys, LinkState, OperatorCommand, RobotState, TwistCommand,
    ZenohArgs,
};

/// Where the robot's flange is (identity orientation: R's +y is base +y).
const TCP: [f64; 6] = [0.4, 0.0, 0.3, 0.0, 0.0, 0.0];
/// How long to wait for anything that should happen "soon".
const PATIENCE: Duration = Duration::from_secs(20);

/// What the feeders publish.
struct Feed {
    estimates: AtomicBool,
    link_up: AtomicBool,
    running: AtomicBool,
    y: Mutex<f64>,
}

struct Rig {
    node: Option<ControlNode>,
    test: zenoh::Session,
    _node_session: zenoh::Session,
    keys: Keys,
    params: Params,
    feed: Arc<Feed>,
    commands: Arc<Mutex<Vec<TwistCommand>>>,
    statuses: Arc<Mutex<Vec<(Instant, ControlStatus)>>>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
    feeders: Vec<tokio::task::JoinHandle<()>>,
}

/// Estimate `seq` of a person at `y` (m), its frame captured 30 ms before now.
fn estimate(seq: u64, y: f64) -> Estimate {
    Estimate {
        seq,
        frame_seq: seq,
        captured_stamp_us: wall_us() - 30_000,
        value: Deformation::new(0.0, y, 0.0, 0.0, 0.0),
        spread: PerAxis::default(),
        members: vec![],
        preprocess_us: 0,
        inference_us: 0,
        valid_fraction: 1.0,
    }
}

/// Parameters with watchdog ages that a slow, shared machine keeps to.
fn params() -> Params {
    let mut p = Params::default();
    p.watchdog.robot_state_timeout_us = plyfollow_core::Duration::from_millis(300);
    p
}

async fn rig(cell: &str) -> Rig {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let node_session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let test = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell(cell).unwrap();
    let params = params();
    let node = ControlNode::start(&node_session, &keys, params, ControlOptions::default())
        .await
        .unwrap();
    let commands = Arc::new(Mutex::new(Vec::new()));
    let statuses = Arc::new(Mutex::new(Vec::new()));
    let c = commands.clone();
    let cmd_sub = test
        .declare_subscriber(keys.control_command())
        .callback(move |s| {
            let cmd: TwistCommand = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            c.lock().unwrap().push(cmd);
        })
        .await
        .unwrap();
    let st = statuses.clone();
    let status_sub = test
        .declare_subscriber(keys.control_status())
        .callback(move |s| {
            let status: ControlStatus = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            st.lock().unwrap().push((Instant::now(), status));
        })
        .await
        .unwrap();
    let feed = Arc::new(Feed {
        estimates: AtomicBool::new(true),
        link_up: AtomicBool::new(true),
        running: AtomicBool::new(true),
        y: Mutex::new(params.reference.y + 0.1),
    });
    // The UR bridge: a running robot at TCP, polled at 125 Hz.
    let robot_pub = test.declare_publisher(keys.robot_state()).await.unwrap();
    let f = feed.clone();
    let robot = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(8));
        let seq = AtomicU64::new(0);
        while f.running.load(Ordering::Relaxed) {
            tick.tick().await;
            let up = f.link_up.load(Ordering::Relaxed);
            let msg = RobotState {
                seq: seq.fetch_add(1, Ordering::Relaxed),
                stamp_us: wall_us() - 500,
                link: if up { LinkState::Connected } else { LinkState::Reconnecting },
                tcp_pose: TCP,
                joints: [0.0; 6],
                robot_mode: 7,
                safety_mode: 1,
                protective_stop: false,
                emergency_stop: false,
                follower_status: 1,
                heartbeat_echo: 0,
                follower_stalled: false,
                poll_us: 400,
                last_error: (!up).then(|| "connection refused".to_owned()),
                guard: Default::default(),
            };
            robot_pub.put(serde_json::to_vec(&msg).unwrap()).await.unwrap();
        }
    });
    // The perception node: 30 Hz, frames captured 30 ms before they are published.
    let est_pub = test.declare_publisher(keys.perception_estimate()).await.unwrap();
    let f = feed.clone();
    let estimates = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(33));
        let mut seq = 0;
        while f.running.load(Ordering::Relaxed) {
            tick.tick().await;
            if !f.estimates.load(Ordering::Relaxed) {
                continue;
            }
            let y = *f.y.lock().unwrap();
            let msg = estimate(seq, y);
            seq += 1;
            est_pub.put(serde_json::to_vec(&msg).unwrap()).await.unwrap();
        }
    });
    Rig {
        node: Some(node),
        test,
        _node_session: node_session,
        keys,
        params,
        feed,
        commands,
        statuses,
        _subs: vec![cmd_sub, status_sub],
        feeders: vec![robot, estimates],
    }
}

impl Rig {
    fn node(&self) -> &ControlNode {
        self.node.as_ref().unwrap()
    }

    fn last_status(&self) -> Option<ControlStatus> {
        self.statuses.lock().unwrap().last().map(|(_, s)| s.clone())
    }

    fn commands(&self) -> Vec<TwistCommand> {
        let mut c = self.commands.lock().unwrap().clone();
        c.sort_by_key(|c| c.seq);
        c
    }

    /// Polls `f` until it gives a value; panics with `what` after `within`.
    async fn wait_for<T>(&self, what: &str, within: Duration, f: impl Fn(&Rig) -> Option<T>) -> T {
        let t = Instant::now();
        loop {
            if let Some(v) = f(self) {
                return v;
            }
            assert!(
                t.elapsed() < within,
                "{what}: not within {within:?}; last status {:#?}",
                self.last_status()
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }

    async fn operator(&self, cmd: OperatorCommand) {
        self.test
            .put(self.keys.control_operator(), serde_json::to_vec(&cmd).unwrap())
            .await
            .unwrap();
    }

    /// Waits for the peers to find each other and the inputs to reach the core, then enables
    /// (again until it takes) and waits for a +y command.
    async fn enable_and_follow(&self) -> TwistCommand {
        self.wait_for("inputs reaching the core", PATIENCE, |r| {
            r.last_status().filter(|s| s.counters.robot_states > 0 && s.counters.estimates > 0)
        })
        .await;
        let t = Instant::now();
        while self.last_status().is_none_or(|s| s.mode == Mode::Disabled) {
            assert!(t.elapsed() < PATIENCE, "enable never took: {:#?}", self.last_status());
            self.operator(OperatorCommand::Enable).await;
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        self.wait_for("a +y follow command", PATIENCE, |r| {
            r.commands()
                .into_iter()
                .rev()
                .find(|c| c.mode == CommandMode::Follow && c.twist[1] > 0.05)
        })
        .await
    }

    /// Every command within the speed limit and the acceleration limit between consecutive ones
    /// (call before [`Rig::finish`]: the final Stop drops to zero at once by design).
    fn check_limits(&self) {
        let l = self.params.limits;
        let cmds = self.commands();
        assert!(cmds.len() > 10);
        for c in &cmds {
            let v = (c.twist[0].powi(2) + c.twist[1].powi(2) + c.twist[2].powi(2)).sqrt();
            assert!(v <= l.linear_speed + 1e-12, "{c:?}");
            assert!(c.twist.iter().all(|x| x.is_finite()));
            assert_eq!(c.acceleration, l.linear_acceleration);
            assert_eq!(c.valid_for_us, 50_000);
        }
        for w in cmds.windows(2) {
            let (a, b) = (&w[0], &w[1]);
            let dt = (b.stamp_us - a.stamp_us) as f64 * 1e-6;
            let dv = ((b.twist[0] - a.twist[0]).powi(2) + (b.twist[1] - a.twist[1]).powi(2) + (b.twist[2] - a.twist[2]).powi(2)).sqrt();
            assert!(dv <= l.linear_acceleration * dt + 1e-9, "{a:?} -> {b:?}: {dv} m/s in {dt} s");
        }
    }

    async fn finish(mut self) -> plyfollow_io::ControlReport {
        let report = self.node.take().unwrap().stop();
        self.wait_for("the final command", PATIENCE, |r| {
            r.commands().into_iter().find(|c| c.seq == report.final_seq)
        })
        .await;
        self.feed.running.store(false, Ordering::Relaxed);
        for f in self.feeders.drain(..) {
            f.await.unwrap();
        }
        report
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn follows_plus_y_within_limits_reports_10_hz_status_and_stops_when_estimates_stop() {
    let r = rig("ctl-follow").await;
    let first = r.enable_and_follow().await;
    assert!(first.twist[0].abs() < 1e-9 && first.twist[2].abs() < 1e-9, "{first:?}");
    assert!(first.twist[3..].iter().all(|w| w.abs() < 1e-9), "{first:?}");
    // Steady state: (0.70 − 0.60 − 0.03 dead band) · gain 1 = 0.07 m/s.
    let steady = r
        .wait_for("the steady +y speed", PATIENCE, |r| {
            r.commands().into_iter().rev().find(|c| (c.twist[1] - 0.07).abs() < 0.005)
        })
        .await;
    assert_eq!(steady.mode, CommandMode::Follow);

    // The status: about 10 Hz, sensible loop statistics and rates.
    let n0 = r.statuses.lock().unwrap().len();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let window: Vec<ControlStatus> = r.statuses.lock().unwrap()[n0..].iter().map(|(_, s)| s.clone()).collect();
    assert!((5..=40).contains(&window.len()), "{} statuses in 2 s", window.len());
    let mut means: Vec<f64> = window.iter().map(|s| s.period.period_mean_us).collect();
    means.sort_by(f64::total_cmp);
    let median = means[means.len() / 2];
    assert!((6_000.0..=16_000.0).contains(&median), "median period {median} us: {means:?}");
    let s = window.last().unwrap();
    assert!(
        s.period.ticks > 0 && s.period.period_min_us <= s.period.period_max_us,
        "{:?}",
        s.period
    );
    assert_eq!(s.mode, Mode::Following);
    assert!(s.status_code <= 3, "{}: {}", s.status_code, s.status);
    assert!(s.estimate_transit_ms.unwrap() >= 30.0, "{s:?}");
    assert!(s.estimate_age_ms.unwrap() >= 30.0, "{s:?}");
    assert!(window.iter().any(|s| s.estimate_rate_hz > 0.0 && s.robot_state_rate_hz > 0.0));
    assert_eq!(s.deformation.unwrap().y, 0.70);
    assert_eq!(s.reference, r.params.reference);
    assert!(s.counters.ticks > 100 && s.counters.malformed == 0, "{:?}", s.counters);
    // The liveliness token.
    let replies = r.test.liveliness().get(r.keys.alive("control")).await.unwrap();
    let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(reply.result().unwrap().key_expr().as_str(), r.keys.alive("control"));

    // The person's estimates stop: Holding (after hold_after), the command ramps to zero, then
    // the EstimateTimeout fault (after fault_after).
    r.feed.estimates.store(false, Ordering::Relaxed);
    let stopped_at = Instant::now();
    let w = r.params.watchdog;
    let bound =
        Duration::from_micros(w.fault_after_us.micros) + Duration::from_secs_f64(r.params.limits.stop_time_s()) + Duration::from_secs(5);
    r.wait_for("holding or fault with a zero command", bound, |r| {
        r.last_status()
            .filter(|s| (s.mode == Mode::Holding || s.mode == Mode::Fault) && s.command == [0.0; 6])
    })
    .await;
    let s = r
        .wait_for("the estimate timeout fault", bound, |r| {
            r.last_status().filter(|s| s.mode == Mode::Fault)
        })
        .await;
    assert!(stopped_at.elapsed() < bound);
    assert_eq!(s.status_code, 107, "{}", s.status);
    assert_eq!(s.fault.as_deref(), Some("no fresh estimate within fault_after"));
    let last = r.commands().last().copied().unwrap();
    assert_eq!((last.mode, last.twist), (CommandMode::Stop, [0.0; 6]));
    r.check_limits();

    // Stop: a final zero Stop command is published.
    let report = r.finish().await;
    assert!(report.loop_stats.ticks > 100, "{:?}", report.loop_stats);
    assert!(report.last_status.is_some());
    assert!(report.final_seq > 100);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_final_command_on_stop_is_a_zero_stop_even_while_following() {
    let r = rig("ctl-final").await;
    r.enable_and_follow().await;
    let report = r.node.as_ref().unwrap().counters();
    assert!(report.ticks > 0);
    let commands = r.commands.clone();
    let report = r.finish().await;
    let cmds = commands.lock().unwrap().clone();
    let last = cmds.iter().max_by_key(|c| c.seq).unwrap();
    assert_eq!(last.seq, report.final_seq);
    assert_eq!((last.mode, last.twist), (CommandMode::Stop, [0.0; 6]));
    assert!(cmds.iter().any(|c| c.mode == CommandMode::Follow && c.twist[1] > 0.05));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_inputs_are_counted_and_ignored() {
    let r = rig("ctl-malformed").await;
    r.enable_and_follow().await;
    for key in [r.keys.perception_estimate(), r.keys.robot_state(), r.keys.control_operator()] {
        r.test.put(key, b"{not json".to_vec()).await.unwrap();
    }
    r.test
        .put(r.keys.control_operator(), br#"{"command": "self_destruct"}"#.to_vec())
        .await
        .unwrap();
    let c = r
        .wait_for("four malformed inputs counted", PATIENCE, |r| {
            Some(r.node().counters()).filter(|c| c.malformed >= 4)
        })
        .await;
    assert_eq!(c.malformed, 4);
    let ticks = c.ticks;
    r.wait_for("the loop ticking on, still following", PATIENCE, |r| {
        r.last_status()
            .filter(|s| s.counters.ticks > ticks + 10 && s.mode == Mode::Following && s.counters.malformed == 4)
    })
    .await;
    r.check_limits();
    r.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reconnecting_robot_link_faults_robot_state_timeout() {
    let r = rig("ctl-link").await;
    r.enable_and_follow().await;
    r.feed.link_up.store(false, Ordering::Relaxed);
    let s = r
        .wait_for("the robot state timeout fault", PATIENCE, |r| {
            r.last_status().filter(|s| s.mode == Mode::Fault)
        })
        .await;
    assert_eq!(s.status_code, 105, "{}", s.status);
    assert_eq!(s.fault.as_deref(), Some("robot state is too old"));
    r.wait_for("a zero Stop command", PATIENCE, |r| {
        r.commands()
            .last()
            .copied()
            .filter(|c| c.mode == CommandMode::Stop && c.twist == [0.0; 6])
    })
    .await;
    assert!(r.node().counters().robot_states_link_down > 0);
    r.check_limits();
    r.finish().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_operator_stop_faults_108_and_zeroes_the_command() {
    let r = rig("ctl-opstop").await;
    r.enable_and_follow().await;
    r.operator(OperatorCommand::Stop).await;
    let s = r
        .wait_for("the operator stop fault", PATIENCE, |r| {
            r.last_status().filter(|s| s.mode == Mode::Fault)
        })
        .await;
    assert_eq!(s.status_code, 108, "{}", s.status);
    assert_eq!(s.status, "fault: operator stop");
    r.wait_for("a zero Stop command", PATIENCE, |r| {
        r.commands()
            .last()
            .copied()
            .filter(|c| c.mode == CommandMode::Stop && c.twist == [0.0; 6])
    })
    .await;
    // Enable is refused while the fault is latched.
    r.operator(OperatorCommand::Enable).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(r.last_status().unwrap().status_code, 108);
    r.check_limits();
    r.finish().await;
}

/// A new estimate is used by a tick at its arrival, not at the next deadline, and the grid
/// restarts from that tick (no interval between ticks longer than the period). A 1 s period puts
/// the next deadline far from the estimate: only a stall of most of a second could hide the
/// early tick.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_estimate_ticks_at_once_and_restarts_the_grid() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let node_session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let test = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell("ctl-tick-on-estimate").unwrap();
    let mut params = params();
    let period = Duration::from_secs(1);
    params.control_period_us = plyfollow_core::Duration::from_micros(period.as_micros() as u64);
    let options = ControlOptions {
        tick_on_estimate: true,
        ..ControlOptions::default()
    };
    assert!(options.tick_on_estimate, "the default");
    let commands = Arc::new(Mutex::new(Vec::<(Instant, TwistCommand)>::new()));
    let c = commands.clone();
    let _sub = test
        .declare_subscriber(keys.control_command())
        .callback(move |s| {
            let cmd: TwistCommand = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            c.lock().unwrap().push((Instant::now(), cmd));
        })
        .await
        .unwrap();
    let node = ControlNode::start(&node_session, &keys, params, options).await.unwrap();
    let count = || commands.lock().unwrap().len();
    let started = Instant::now();
    while count() < 2 {
        assert!(started.elapsed() < PATIENCE, "no commands from the node");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // A tenth of a period after a tick of the grid, one estimate.
    let before = count();
    tokio::time::sleep(period / 10).await;
    let est_pub = test.declare_publisher(keys.perception_estimate()).await.unwrap();
    let msg = estimate(1, 0.6);
    est_pub.put(serde_json::to_vec(&msg).unwrap()).await.unwrap();
    // The tick after the estimate's, a whole period later.
    while count() < before + 2 {
        assert!(started.elapsed() < PATIENCE, "no commands after the estimate");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let report = node.stop();
    let cmds = commands.lock().unwrap().clone();
    let stamp = |i: usize| Duration::from_micros(cmds[i].1.stamp_us);
    let (grid, early, next) = (before - 1, before, before + 1);
    assert!(
        stamp(early) - stamp(grid) < period * 9 / 10,
        "the estimate's tick came {:?} after the grid's, not early",
        stamp(early) - stamp(grid)
    );
    assert!(
        stamp(next) - stamp(early) >= period - Duration::from_millis(1),
        "the grid restarts from the estimate's tick: the next came {:?} after it",
        stamp(next) - stamp(early)
    );
    let stats = report.loop_stats;
    assert_eq!(stats.estimate_ticks, 1, "{stats:?}");
    assert!(
        stats.estimate_wait_max_us < (period.as_micros() as f64) * 0.8,
        "the estimate waited {} us for its tick",
        stats.estimate_wait_max_us
    );
    assert!(
        stats.capture_to_command_median_us >= 30_000.0,
        "captured 30 ms before it was published: {}",
        stats.capture_to_command_median_us
    );
}
