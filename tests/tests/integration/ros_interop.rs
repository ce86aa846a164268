//! ROS 2 and Foxglove from the outside: images serialised by `rosbags` and published by
//! eclipse-zenoh in both of ROS 2's Zenoh key forms reach `camera/depth` through the camera
//! source (bad ones counted, never published); a ROS 2 bag written by `rosbags` is estimated by
//! `plyfollow estimate --bag` exactly as the same frames as PNGs; Foxglove's own WebSocket client
//! sees every channel of the live view and cannot publish.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use npyz::WriterBuilder;
use plyfollow_io::camera::{CameraNode, CameraOptions, SourceRules};
use plyfollow_io::msg::camera::RejectKind;
use plyfollow_io::ros::{CAMERA_INFO_TYPE, IMAGE_TYPE, KeyForm, ros_key};
use plyfollow_io::{DepthFrame, DepthPixels, Keys, ZenohArgs};
use plyfollow_tests::free_port;

use crate::recording::{frames_on, plyfollow_bin, python, root, run_replay, temp_dir};

fn camera_options(form: KeyForm) -> CameraOptions {
    let card = plyfollow_io::estimator::ModelCard::read(&root().join("models/plyfollow-compact-patch4")).unwrap();
    CameraOptions {
        image_key: ros_key(form, "/camera/depth/image_raw", IMAGE_TYPE, 0).unwrap(),
        camera_info_key: ros_key(form, "/camera/depth/camera_info", CAMERA_INFO_TYPE, 0).unwrap(),
        rules: SourceRules {
            expected: card.camera,
            ..SourceRules::default()
        },
        status_period: Duration::from_millis(200),
    }
}

async fn camera_source_case(form: KeyForm, encoding: &str) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell("ros-in").unwrap();
    let (frames, _sub) = frames_on(&session, &keys).await;
    let node = CameraNode::start(&session, &keys, camera_options(form)).await.unwrap();
    let form_arg = if form == KeyForm::Bridge { "bridge" } else { "rmw_zenoh" };
    let enc = encoding.to_owned();
    let out = tokio::task::spawn_blocking(move || {
        Command::new(python())
            .arg(root().join("tests/python/ros_camera.py"))
            .arg(&endpoint)
            .args(["--form", form_arg, "--good", "6", "--bad", "--encoding", &enc])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(out.status.success(), "ros_camera.py: {}", String::from_utf8_lossy(&out.stderr));
    tokio::time::sleep(Duration::from_millis(300)).await;
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (sent, summary) = lines.split_at(lines.len() - 1);
    assert_eq!(summary[0]["sent_good"], 12);
    let frames = frames.lock().unwrap().clone();
    assert_eq!(
        frames.len(),
        sent.len(),
        "{form:?}: {} frames for {} good images",
        frames.len(),
        sent.len()
    );
    for (i, (f, s)) in frames.iter().zip(sent).enumerate() {
        assert_eq!((f.seq, f.width, f.height), (i as u64, 512, 512));
        assert_eq!(
            f.stamp_us,
            s["stamp_ns"].as_u64().unwrap() / 1000,
            "frame {i}: the capture stamp is header.stamp"
        );
        let px: Vec<f64> = match &f.pixels {
            DepthPixels::Millimetres(p) if encoding == "16UC1" => p.iter().map(|v| f64::from(*v)).collect(),
            DepthPixels::Metres(p) if encoding == "32FC1" => p.iter().map(|v| f64::from(*v)).collect(),
            other => panic!("frame {i}: {encoding} came as {other:?}"),
        };
        let sum: f64 = px.iter().sum();
        let want = s["sum"].as_f64().unwrap();
        assert!((sum - want).abs() <= 1e-6 * want.abs(), "frame {i}: pixel sum {sum} vs {want}");
        assert_eq!(
            (px[0], px[px.len() - 1]),
            (s["first"].as_f64().unwrap(), s["last"].as_f64().unwrap())
        );
    }
    let c = node.stop();
    assert_eq!(c.published, 12);
    for kind in [
        RejectKind::Encoding,
        RejectKind::BigEndian,
        RejectKind::Step,
        RejectKind::Size,
        RejectKind::Future,
        RejectKind::Malformed,
    ] {
        assert_eq!(c.of(kind), 1, "{form:?}: {kind:?} in {c:?}");
    }
    assert_eq!(c.refused(), 6, "{c:?}");
    let _ = session.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_camera_source_takes_images_from_zenoh_bridge_ros2dds_keys() {
    camera_source_case(KeyForm::Bridge, "16UC1").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_camera_source_takes_images_from_rmw_zenoh_keys() {
    camera_source_case(KeyForm::RmwZenoh, "32FC1").await;
}

/// Renders four frames of the simulated cell (the model's camera), as PNGs and as one `.npy`.
fn rendered_frames(dir: &std::path::Path) -> Vec<PathBuf> {
    let cfg = plyfollow_world::config::SimConfig::load(&root().join("config/sim.toml")).unwrap();
    let offsets: [(&str, [f64; 5]); 4] = [
        ("rest", [0.0; 5]),
        ("y+", [0.0, 0.06, 0.0, 0.0, 0.0]),
        ("x+", [0.05, 0.0, 0.0, 0.0, 0.0]),
        ("rz+", [0.0, 0.0, 0.0, 0.0, 10.0]),
    ];
    let images = plyfollow_world::figure::render_offsets(&cfg, &offsets, 7).unwrap();
    let (w, h) = (images[0].2.width as u64, images[0].2.height as u64);
    let mut all = Vec::new();
    let mut pngs = Vec::new();
    for (name, _, img) in &images {
        let p = dir.join(format!("{name}.png"));
        plyfollow_io::depth_png::write(&p, img.width, img.height, &img.data).unwrap();
        pngs.push(p);
        all.extend_from_slice(&img.data);
    }
    let mut bytes = Vec::new();
    {
        let mut w = npyz::WriteOptions::<u16>::new()
            .default_dtype()
            .shape(&[images.len() as u64, h, w])
            .writer(&mut bytes)
            .begin_nd()
            .unwrap();
        w.extend(all.iter().copied()).unwrap();
        w.finish().unwrap();
    }
    std::fs::write(dir.join("frames.npy"), bytes).unwrap();
    pngs
}

fn json_lines(out: &std::process::Output) -> Vec<serde_json::Value> {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn estimate_reads_a_rosbags_bag_as_it_reads_the_same_frames_as_pngs() {
    let dir = temp_dir("bag");
    let pngs = rendered_frames(&dir);
    let model = root().join("models/plyfollow-compact-patch4");
    let from_png = json_lines(
        &Command::new(plyfollow_bin())
            .args(["estimate", "--json", "--model"])
            .arg(&model)
            .args(&pngs)
            .output()
            .unwrap(),
    );
    for encoding in ["16UC1", "32FC1"] {
        let bag = dir.join(format!("bag-{encoding}"));
        let out = Command::new(python())
            .arg(root().join("tests/python/ros_bag.py"))
            .arg("write")
            .arg(&bag)
            .arg(dir.join("frames.npy"))
            .args(["--topic", "/depth/image_raw", "--encoding", encoding])
            .output()
            .unwrap();
        assert!(out.status.success(), "ros_bag.py write: {}", String::from_utf8_lossy(&out.stderr));
        let mcap = PathBuf::from(String::from_utf8(out.stdout).unwrap().trim());
        let plot = dir.join(format!("bag-{encoding}.png"));
        let from_bag = json_lines(
            &Command::new(plyfollow_bin())
                .args(["estimate", "--json", "--model"])
                .arg(&model)
                .arg("--bag")
                .arg(&mcap)
                .args(["--topic", "/depth/image_raw", "--plot"])
                .arg(&plot)
                .output()
                .unwrap(),
        );
        assert_eq!(from_bag.len(), 4, "{encoding}");
        for (i, (b, p)) in from_bag.iter().zip(&from_png).enumerate() {
            assert_eq!(
                b["value"], p["value"],
                "{encoding} frame {i}: the bag's estimate differs from the PNG's"
            );
            assert_eq!(b["seq"], i as u64);
            let t = b["t_s"].as_f64().unwrap();
            assert!((t - i as f64 / 30.0).abs() < 1e-6, "{encoding} frame {i}: t {t}");
        }
        assert!(std::fs::metadata(&plot).unwrap().len() > 10_000, "no plot");
        if encoding == "16UC1" {
            replay_bag_into_a_cell(&mcap, &dir);
        }
        // The bag has two image-like topics only by name: camera_info is not an image.
        let out = Command::new(plyfollow_bin())
            .args(["estimate", "--model"])
            .arg(&model)
            .arg("--bag")
            .arg(&mcap)
            .args(["--topic", "/depth/camera_info"])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("/depth/camera_info is not an image topic") && err.contains("/depth/image_raw"),
            "{err}"
        );
    }
}

/// One message of each JSON kind the live view relays, built from the real types.
fn cell_messages() -> (Vec<u8>, Vec<u8>, Vec<u8>, Vec<u8>) {
    use plyfollow_core::{ActiveLimits, Deformation, Mode, PerAxis};
    use plyfollow_io::msg::control::SessionId;
    use plyfollow_io::{CommandMode, ControlCounters, ControlStatus, Estimate, LinkState, LoopStats, RobotState, TwistCommand};
    let d = Deformation::new(0.01, 0.62, -0.01, 0.02, -0.03);
    let status = ControlStatus {
        stamp_us: 1,
        mode: Mode::Following,
        status_code: 0,
        status: "following".into(),
        limits: ActiveLimits::default(),
        fault: None,
        reference: Deformation::new(0.0, 0.6, 0.0, 0.0, 0.0),
        deformation: Some(d),
        law: plyfollow_core::Law::Proportional,
        feedforward: PerAxis::default(),
        estimate_age_ms: Some(50.0),
        condition_number: Some(1.0),
        command: [0.0, 0.05, 0.0, 0.0, 0.0, 0.0],
        period: LoopStats::default(),
        estimate_rate_hz: 30.0,
        robot_state_rate_hz: 125.0,
        estimate_transit_ms: Some(5.0),
        counters: ControlCounters::default(),
    };
    let estimate = Estimate {
        seq: 1,
        frame_seq: 1,
        captured_stamp_us: 1,
        value: d,
        spread: PerAxis::default(),
        members: vec![d],
        preprocess_us: 100,
        inference_us: 2000,
        valid_fraction: 0.9,
    };
    let command = TwistCommand {
        session: SessionId(1),
        seq: 1,
        stamp_us: 1,
        valid_for_us: 50_000,
        mode: CommandMode::Follow,
        twist: [0.0, 0.05, 0.0, 0.0, 0.01, 0.02],
        acceleration: 0.5,
        angular_acceleration: 0.5,
    };
    let state = RobotState {
        seq: 1,
        stamp_us: 1,
        link: LinkState::Connected,
        tcp_pose: [0.0, 0.4, 0.3, 0.0, 3.0, 0.0],
        joints: [0.0; 6],
        robot_mode: 7,
        safety_mode: 1,
        protective_stop: false,
        emergency_stop: false,
        follower_status: 1,
        heartbeat_echo: 1,
        follower_stalled: false,
        poll_us: 800,
        last_error: None,
        guard: Default::default(),
    };
    let j = |v: serde_json::Result<Vec<u8>>| v.unwrap();
    (
        j(serde_json::to_vec(&status)),
        j(serde_json::to_vec(&estimate)),
        j(serde_json::to_vec(&command)),
        j(serde_json::to_vec(&state)),
    )
}

/// `plyfollow replay` of the bag: its images arrive on `camera/depth` as the frames rendered.
fn replay_bag_into_a_cell(mcap: &std::path::Path, dir: &std::path::Path) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
        let session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
        let keys = Keys::for_cell("bag-replay").unwrap();
        let (frames, _sub) = frames_on(&session, &keys).await;
        let stdout = run_replay(&["--fast", "--cell", "bag-replay", "--topic", "/depth/image_raw"], mcap, &endpoint).await;
        let frames = frames.lock().unwrap().clone();
        let npy = std::fs::read(dir.join("frames.npy")).unwrap();
        let want: Vec<u16> = npyz::NpyFile::new(&npy[..]).unwrap().into_vec().unwrap();
        assert_eq!(frames.len(), 4, "{stdout}");
        for (i, f) in frames.iter().enumerate() {
            let DepthPixels::Millimetres(p) = &f.pixels else {
                panic!("frame {i} is not 16UC1")
            };
            let n = p.len();
            assert_eq!(&p[..], &want[i * n..(i + 1) * n], "frame {i}");
            assert_eq!(f.stamp_us, 1_765_000_000_000_000 + i as u64 * 1_000_000 / 30, "frame {i}");
        }
        let _ = session.close().await;
    });
}

/// The fields a Foxglove layout path names, followed in a message (`a.b[2]` style).
fn resolve<'a>(v: &'a serde_json::Value, path: &str) -> Option<&'a serde_json::Value> {
    let mut cur = v;
    for part in path.split('.') {
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => (n, rest.trim_end_matches(']').parse::<usize>().ok()),
            None => (part, None),
        };
        cur = cur.get(name)?;
        if let Some(i) = index {
            cur = cur.get(i)?;
        }
    }
    Some(cur)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxgloves_client_sees_every_channel_of_the_live_view_and_cannot_publish() {
    let node_dir = {
        let out = Command::new("bash")
            .arg(root().join("tests/foxglove/setup.sh"))
            .stderr(Stdio::inherit())
            .output()
            .unwrap();
        assert!(out.status.success(), "tests/foxglove/setup.sh failed");
        PathBuf::from(String::from_utf8(out.stdout).unwrap().trim().lines().last().unwrap())
    };
    let endpoint = format!("tcp/127.0.0.1:{}", free_port().unwrap());
    let session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell("fox").unwrap();
    let ws_port = free_port().unwrap();
    let mut monitor = Command::new(plyfollow_bin())
        .args(["monitor", "--cell", "fox", "--once", "12", "--foxglove"])
        .arg(format!("127.0.0.1:{ws_port}"))
        .args(["-m", "peer", "-e", &endpoint, "--no-multicast-scouting"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Heard by the cell: anything a viewer might send.
    let operator_heard = Arc::new(Mutex::new(0u64));
    let h = operator_heard.clone();
    let _op = session
        .declare_subscriber(keys.control_operator())
        .callback(move |_| *h.lock().unwrap() += 1)
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let url = format!("ws://127.0.0.1:{ws_port}");
    let client = std::thread::spawn(move || {
        Command::new("node")
            .arg(node_dir.join("client.js"))
            .args([&url, "6"])
            .output()
            .unwrap()
    });
    // A cell's traffic: frames, estimates, statuses, commands, robot states.
    let (status, estimate, command, state) = cell_messages();
    let frame = DepthFrame {
        seq: 0,
        stamp_us: 1,
        width: 32,
        height: 24,
        pixels: DepthPixels::Millimetres(vec![800; 32 * 24]),
    }
    .encode()
    .unwrap();
    for _ in 0..100 {
        session.put(keys.camera_depth(), frame.clone()).await.unwrap();
        session.put(keys.perception_estimate(), estimate.clone()).await.unwrap();
        session.put(keys.control_status(), status.clone()).await.unwrap();
        session.put(keys.control_command(), command.clone()).await.unwrap();
        session.put(keys.robot_state(), state.clone()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let out = client.join().unwrap();
    assert!(out.status.success(), "client.js: {}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        r["capabilities"],
        serde_json::json!([]),
        "the live view must advertise no capability: {r}"
    );
    let counts = r["counts"].as_object().unwrap();
    for topic in [
        "/camera/depth",
        "/perception/estimate",
        "/control/status",
        "/control/command",
        "/robot/state",
        "/view/deformation",
    ] {
        assert!(counts.get(topic).and_then(|c| c.as_u64()).unwrap_or(0) > 10, "{topic}: {r}");
    }
    let channels = r["channels"].as_array().unwrap();
    let depth = channels.iter().find(|c| c["topic"] == "/camera/depth").unwrap();
    assert_eq!(
        (depth["encoding"].as_str(), depth["schemaName"].as_str()),
        (Some("protobuf"), Some("foxglove.RawImage"))
    );
    // The layout in config/ names only what the live view serves, field by field.
    let layout: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join("config/foxglove/plyfollow.json")).unwrap()).unwrap();
    let mut paths = Vec::new();
    for cfg in layout["configById"].as_object().unwrap().values() {
        for p in cfg["paths"].as_array().into_iter().flatten() {
            paths.push(p["value"].as_str().unwrap().to_owned());
        }
        for key in ["topicPath"] {
            if let Some(t) = cfg[key].as_str() {
                paths.push(t.to_owned());
            }
        }
        if let Some(t) = cfg["imageMode"]["imageTopic"].as_str() {
            paths.push(t.to_owned());
        }
    }
    assert!(paths.len() >= 15, "{paths:?}");
    for p in &paths {
        let (topic, field) = match p.find('.') {
            Some(i) => (&p[..i], Some(&p[i + 1..])),
            None => (p.as_str(), None),
        };
        assert!(counts.contains_key(topic), "layout path {p}: the live view has no {topic}");
        if let Some(field) = field {
            let first = &r["firstJson"][topic];
            assert!(resolve(first, field).is_some(), "layout path {p}: no {field} in {first}");
        }
    }
    let _ = monitor.wait();
    let mut err = String::new();
    std::io::Read::read_to_string(monitor.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert!(err.contains(&format!("ws://127.0.0.1:{ws_port}")), "{err}");
    assert_eq!(*operator_heard.lock().unwrap(), 0, "something reached control/operator");
    let _ = session.close().await;
}

/// Every shipped model's card names the camera its training frames were rendered with — the one
/// config/sim.toml configures (a camera source refuses any other; a card without `[camera]`
/// would let any camera through) — and its members load in tract.
#[test]
fn every_shipped_cards_camera_is_the_simulators_and_its_members_load() {
    let sim = plyfollow_world::config::SimConfig::load(&root().join("config/sim.toml"))
        .unwrap()
        .intrinsics;
    let mut models: Vec<_> = std::fs::read_dir(root().join("models"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|d| d.join("model.toml").is_file())
        .collect();
    models.sort();
    let names: Vec<_> = models
        .iter()
        .map(|d| d.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for shipped in ["plyfollow-compact", "plyfollow-compact-cotton", "plyfollow-compact-patch4"] {
        assert!(names.iter().any(|n| n == shipped), "models/{shipped} is gone: {names:?}");
    }
    for dir in &models {
        let card = plyfollow_io::estimator::ModelCard::read(dir).unwrap();
        let c = card
            .camera
            .unwrap_or_else(|| panic!("{}/model.toml has no [camera]", dir.display()));
        assert_eq!(
            (c.width, c.height, c.fx, c.fy, c.cx, c.cy),
            (sim.width, sim.height, sim.fx, sim.fy, sim.cx, sim.cy),
            "{}",
            dir.display()
        );
        let mut estimator = plyfollow_io::estimator::Estimator::load_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        assert_eq!(estimator.members(), 3, "{}", dir.display());
        // A flat surface 1 m away: every member runs and gives finite numbers.
        let input = vec![1.0f32; estimator.input_shape().iter().product()];
        let e = estimator.estimate(&input).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        assert!(e.members.iter().all(|m| m.is_finite()), "{}: {e:?}", dir.display());
    }
}
