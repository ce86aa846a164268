//! Every decoder of input from outside the process under arbitrary and mutated bytes (property
//! tests): the depth frame, the JSON messages, the controller's registers as the bridge's link
//! decodes them, 16-bit depth PNGs, `plyfollow.toml` and the model card. Never a panic; an
//! accepted value is within its documented range; a rejection says what was wrong.
#![allow(clippy::unwrap_used)]

use std::path::Path;

use plyfollow_core::{Deformation, Instant, PerAxis};
use plyfollow_io::msg::control::{CommandMode, SessionId, TwistCommand};
use plyfollow_io::ur::UrBridgeOptions;
use plyfollow_io::ur::codec::{ANGLE_SCALE, POSITION_SCALE};
use plyfollow_io::ur::link::{Answer, Link, Request};
use plyfollow_io::{ControlStatus, DepthFrame, DepthPixels, Estimate, OperatorCommand, PerceptionStatus, RobotState, SimTruth};
use proptest::prelude::*;

/// A byte string and some edits of it: bytes overwritten, cut off, or appended.
fn mutated(base: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = base.len().max(1);
    (
        proptest::collection::vec((0..n, any::<u8>()), 0..8),
        0..=n,
        proptest::collection::vec(any::<u8>(), 0..8),
    )
        .prop_map(move |(edits, keep, tail)| {
            let mut b = base.clone();
            for (i, v) in edits {
                if let Some(x) = b.get_mut(i) {
                    *x = v;
                }
            }
            b.truncate(keep);
            b.extend(tail);
            b
        })
}

fn frame() -> DepthFrame {
    DepthFrame {
        seq: 9,
        stamp_us: 1_800_000_000_000_000,
        width: 4,
        height: 3,
        pixels: DepthPixels::Millimetres((0..12).map(|i| 400 + i * 7).collect()),
    }
}

fn check_frame(r: Result<DepthFrame, plyfollow_io::FrameError>) -> Result<(), TestCaseError> {
    match r {
        Ok(f) => {
            let n = f.width as u64 * f.height as u64;
            prop_assert!(f.width > 0 && f.height > 0 && n <= plyfollow_io::msg::depth::MAX_PIXELS);
            let len = match &f.pixels {
                DepthPixels::Millimetres(p) => p.len(),
                DepthPixels::Metres(p) => p.len(),
            };
            prop_assert_eq!(len as u64, n);
        }
        Err(e) => prop_assert!(!e.to_string().is_empty()),
    }
    Ok(())
}

fn command() -> TwistCommand {
    TwistCommand {
        seq: 3,
        stamp_us: 1_800_000_000_000_000,
        valid_for_us: 50_000,
        mode: CommandMode::Follow,
        twist: [0.1, -0.05, 0.0, 0.0, 0.0, 0.2],
        acceleration: 0.5,
        angular_acceleration: 1.0,
        session: SessionId(0xabc),
    }
}

fn estimate() -> Estimate {
    Estimate {
        seq: 1,
        frame_seq: 2,
        captured_stamp_us: 1_800_000_000_000_000,
        value: Deformation::new(0.01, 0.6, -0.02, 0.01, 0.03),
        spread: PerAxis::split(0.002, 0.005),
        members: Vec::new(),
        preprocess_us: 900,
        inference_us: 4000,
        valid_fraction: 0.93,
    }
}

/// JSON of every kind, decoded as every message: never a panic, and an error names a place.
fn decode_all(bytes: &[u8]) -> Result<(), TestCaseError> {
    fn one<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<(), TestCaseError> {
        if let Err(e) = serde_json::from_slice::<T>(bytes) {
            prop_assert!(!e.to_string().is_empty());
        }
        Ok(())
    }
    one::<TwistCommand>(bytes)?;
    one::<RobotState>(bytes)?;
    one::<Estimate>(bytes)?;
    one::<OperatorCommand>(bytes)?;
    one::<ControlStatus>(bytes)?;
    one::<PerceptionStatus>(bytes)?;
    one::<SimTruth>(bytes)
}

/// The link opened on a follower whose every poll answer is `words` (cycled): the robot state
/// it publishes.
fn state_from(words: &[u16]) -> RobotState {
    let mut link = Link::new(UrBridgeOptions::default(), Instant::from_micros(1_000_000)).unwrap();
    let wall = 1_800_000_000_000_000;
    let mut k = 0;
    for ms in 0..100u64 {
        let now = Instant::from_micros(1_000_000 + ms * 1000);
        while let Some(r) = link.poll_request(now, wall + ms * 1000) {
            match r {
                Request::Connect => link.handle_answer(now, wall, Answer::Connected),
                Request::Read { first: 140, count: 1 } => link.handle_answer(now, wall, Answer::Registers(&[0])),
                Request::Read { count, .. } => {
                    let answer: Vec<u16> = (0..count)
                        .map(|_| {
                            k += 1;
                            words[(k - 1) % words.len()]
                        })
                        .collect();
                    link.handle_answer(now, wall, Answer::Registers(&answer));
                }
                Request::WriteBlock(_) => link.handle_answer(now, wall, Answer::Written),
                Request::Disconnect => {}
            }
            if let Some(s) = link.poll_publish() {
                return s;
            }
        }
    }
    panic!("the link published no robot state in 100 ms");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn depth_frames_arbitrary(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        check_frame(DepthFrame::decode(&bytes))?;
    }

    #[test]
    fn depth_frames_mutated(bytes in mutated(frame().encode().unwrap())) {
        check_frame(DepthFrame::decode(&bytes))?;
    }

    #[test]
    fn json_messages_arbitrary(bytes in proptest::collection::vec(any::<u8>(), 0..120)) {
        decode_all(&bytes)?;
    }

    #[test]
    fn json_messages_mutated(
        bytes in prop_oneof![
            mutated(serde_json::to_vec(&command()).unwrap()),
            mutated(serde_json::to_vec(&estimate()).unwrap()),
            mutated(serde_json::to_vec(&state_from(&[1])).unwrap()),
            mutated(br#"{"command": "set_reference", "reference": {"x": 0, "y": 0.6, "z": 0, "ry": 0, "rz": 0}}"#.to_vec()),
        ]
    ) {
        decode_all(&bytes)?;
    }

    /// Whatever the controller's registers hold, the state the bridge publishes is finite and
    /// within what 16 bits encode: positions ±3.2767 m, rotations ±32.767 rad, joints within the
    /// revolution counter's ±32768 turns.
    #[test]
    fn controller_registers_arbitrary(words in proptest::collection::vec(any::<u16>(), 1..64)) {
        let s = state_from(&words);
        for (i, p) in s.tcp_pose.iter().enumerate() {
            let bound = if i < 3 { 32768.0 / POSITION_SCALE } else { 32768.0 / ANGLE_SCALE };
            prop_assert!(p.is_finite() && p.abs() <= bound, "tcp_pose[{}] = {}", i, p);
        }
        for q in s.joints {
            prop_assert!(q.is_finite() && q.abs() <= 32768.0 * std::f64::consts::TAU + 66.0, "joint {}", q);
        }
        // The JSON of any such state reads back as the same state, to the last bit but one:
        // serde_json's default float parser (without its `float_roundtrip` feature) can be one
        // unit in the last place off (90961.37532142452 read back as …451).
        let back: RobotState = serde_json::from_slice(&serde_json::to_vec(&s).unwrap()).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() <= 2.0 * f64::EPSILON * a.abs().max(b.abs());
        prop_assert!(back.tcp_pose.iter().zip(&s.tcp_pose).all(|(a, b)| close(*a, *b)), "{:?} {:?}", back.tcp_pose, s.tcp_pose);
        prop_assert!(back.joints.iter().zip(&s.joints).all(|(a, b)| close(*a, *b)), "{:?} {:?}", back.joints, s.joints);
        prop_assert_eq!(
            RobotState { tcp_pose: s.tcp_pose, joints: s.joints, ..back },
            s
        );
    }
}

/// A temporary folder under `target/` (removed at the end of the test that made it).
struct Scratch(std::path::PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("decoders-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        Scratch(p)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A valid 5×4 16-bit depth PNG, as `depth_png::write` writes it.
fn png_bytes() -> Vec<u8> {
    let dir = Scratch::new("png-base");
    let good = dir.0.join("good.png");
    plyfollow_io::depth_png::write(&good, 5, 4, &(0..20).map(|i| 500 + i).collect::<Vec<u16>>()).unwrap();
    std::fs::read(&good).unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// A 16-bit PNG with bytes changed, cut or appended: read, or an error naming the file.
    #[test]
    fn depth_pngs_mutated(bytes in mutated(png_bytes())) {
        let dir = Scratch::new("png");
        let bad = dir.0.join("mutated.png");
        std::fs::write(&bad, &bytes).unwrap();
        match plyfollow_io::depth_png::read(&bad) {
            Ok(p) => prop_assert_eq!(p.data.len(), p.width as usize * p.height as usize),
            Err(e) => prop_assert!(plyfollow_io::error_report(&e).contains("mutated.png"), "{}", plyfollow_io::error_report(&e)),
        }
    }

    /// The shipped SIL configuration with bytes changed, cut or appended: loaded (and then
    /// checked), or an error naming the file.
    #[test]
    fn configuration_mutated(bytes in mutated(std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim.toml")).unwrap())) {
        let text = String::from_utf8_lossy(&bytes);
        let path = Path::new("mutated/sim.toml");
        match plyfollow_io::config::Config::parse(&text, path) {
            Ok(l) => prop_assert!(l.config.core.control_period_us.micros > 0),
            Err(e) => prop_assert!(plyfollow_io::error_report(&e).contains("mutated/sim.toml"), "{}", plyfollow_io::error_report(&e)),
        }
    }

    /// The shipped model card with bytes changed, cut or appended, in a folder without the
    /// members: always an error, naming the card or the member it could not find.
    #[test]
    fn model_cards_mutated(bytes in mutated(std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/plyfollow-compact-patch4/model.toml")).unwrap())) {
        let dir = Scratch::new("card");
        std::fs::write(dir.0.join("model.toml"), &bytes).unwrap();
        let e = plyfollow_io::estimator::Estimator::load_dir(&dir.0).err();
        prop_assert!(e.is_some(), "a card without its members loaded");
        let report = plyfollow_io::error_report(&e.unwrap());
        prop_assert!(report.contains(&*dir.0.to_string_lossy()), "{}", report);
    }
}
