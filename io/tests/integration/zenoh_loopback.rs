//! Depth frames and truth messages travel over real Zenoh on loopback.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use plyfollow_core::Deformation;
use plyfollow_io::{DEPTH_FRAME_ENCODING, DepthFrame, DepthPixels, Keys, SimTruth, ZenohArgs};

fn free_port() -> u16 {
    plyfollow_io::util::free_port().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_depth_frame_and_its_truth_cross_zenoh_intact() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let a = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let b = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell("looptest").unwrap();
    let depth_sub = b.declare_subscriber(keys.camera_depth()).await.unwrap();
    let truth_sub = b.declare_subscriber(keys.sim_truth()).await.unwrap();
    let frame = DepthFrame {
        seq: 42,
        stamp_us: 1_765_000_000_000_000,
        width: 320,
        height: 288,
        pixels: DepthPixels::Millimetres((0..320 * 288).map(|i| (i % 4000) as u16).collect()),
    };
    let truth = SimTruth {
        frame_seq: 42,
        stamp_us: frame.stamp_us,
        deformation: Deformation::new(0.01, 0.62, -0.02, 0.05, -0.1),
        tcp_pose: [0.0, 0.35, 0.4, 0.0, 0.0, 0.0],
        grasp: "g5".into(),
        material: "prepreg".into(),
        scenario: "stand_still".into(),
    };
    let depth_pub = a
        .declare_publisher(keys.camera_depth())
        .encoding(DEPTH_FRAME_ENCODING)
        .await
        .unwrap();
    // Discovery between the two peers takes a moment: publish until the subscriber hears.
    let mut got = None;
    for _ in 0..50 {
        depth_pub.put(frame.encode().unwrap()).await.unwrap();
        a.put(keys.sim_truth(), serde_json::to_vec(&truth).unwrap()).await.unwrap();
        if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(100), depth_sub.recv_async()).await {
            got = Some(s);
            break;
        }
    }
    let sample = got.expect("no depth frame arrived within 5 s");
    assert_eq!(sample.encoding().to_string(), DEPTH_FRAME_ENCODING);
    assert_eq!(DepthFrame::decode(&sample.payload().to_bytes()).unwrap(), frame);
    // Each subscriber's declaration reaches the publisher's session on its own: the truth
    // subscriber may become known after the frame's did, so publish the truth until it hears.
    let mut t = None;
    for _ in 0..50 {
        if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(100), truth_sub.recv_async()).await {
            t = Some(s);
            break;
        }
        a.put(keys.sim_truth(), serde_json::to_vec(&truth).unwrap()).await.unwrap();
    }
    let t = t.expect("no truth arrived within 5 s");
    let back: SimTruth = serde_json::from_slice(&t.payload().to_bytes()).unwrap();
    assert_eq!(back, truth);
    a.close().await.unwrap();
    b.close().await.unwrap();
}

#[test]
fn flags_become_the_zenoh_config() {
    let args = ZenohArgs::listen_on("tcp/127.0.0.1:17447");
    let cfg = args.to_config().unwrap();
    let s = format!("{cfg}");
    assert!(s.contains("17447"), "{s}");
    let bad = ZenohArgs {
        zenoh_config: Some("/nonexistent/zenoh.json5".into()),
        ..ZenohArgs::default()
    };
    let err = bad.to_config().unwrap_err().to_string();
    assert!(err.contains("/nonexistent/zenoh.json5"), "{err}");
}
