//! What the camera source adds per frame: a 512×512 16UC1 `sensor_msgs/msg/Image` in CDR (as
//! a ROS 2 driver publishes it) through `CameraSource` to a `camera/depth` frame, alone
//! (criterion), and end to end on loopback Zenoh: put of the CDR image on the ROS key → the
//! camera source → `camera/depth` at a subscriber, against a put of the same frame straight on
//! `camera/depth` (printed medians of interleaved trips).
//!
//! `cargo bench -p plyfollow-io --bench camera_ingest`
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use plyfollow_io::camera::{CameraNode, CameraOptions, CameraSource, SourceRules};
use plyfollow_io::clock::wall_us;
use plyfollow_io::estimator::CameraCard;
use plyfollow_io::ros::image::{CameraInfo, Header, Image, RegionOfInterest, Time, encode_cdr_le};
use plyfollow_io::{DepthFrame, DepthPixels, Keys, ZenohArgs};

const W: u32 = 512;
const H: u32 = 512;

fn card() -> CameraCard {
    CameraCard {
        width: W,
        height: H,
        fx: 252.0,
        fy: 252.0,
        cx: 255.5,
        cy: 255.5,
    }
}

fn frame(stamp_us: u64) -> DepthFrame {
    DepthFrame {
        seq: 0,
        stamp_us,
        width: W,
        height: H,
        pixels: DepthPixels::Millimetres((0..W * H).map(|i| (i % 1500 + 400) as u16).collect()),
    }
}

fn image_cdr(stamp_us: u64) -> Vec<u8> {
    let mut data = Vec::new();
    encode_cdr_le(&Image::from_depth_frame(&frame(stamp_us), "depth_camera_link", &mut data)).unwrap()
}

fn info_cdr() -> Vec<u8> {
    let c = card();
    encode_cdr_le(&CameraInfo {
        header: Header {
            stamp: Time::from_unix_us(wall_us()),
            frame_id: "depth_camera_link".into(),
        },
        height: H,
        width: W,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    })
    .unwrap()
}

fn rules() -> SourceRules {
    SourceRules {
        expected: Some(card()),
        ..SourceRules::default()
    }
}

fn bench_source(c: &mut Criterion) {
    let mut source = CameraSource::new(rules());
    source.on_camera_info(&info_cdr()).unwrap();
    let stamp = std::cell::Cell::new(wall_us() - 1_000_000);
    c.bench_function("camera source: 512x512 16UC1 CDR image to an encoded depth frame", |b| {
        b.iter_batched(
            || {
                stamp.set(stamp.get() + 1);
                image_cdr(stamp.get())
            },
            |payload| {
                let f = source.on_image(&payload, wall_us()).unwrap();
                std::hint::black_box(f.encode().unwrap())
            },
            criterion::BatchSize::LargeInput,
        )
    });
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench_hop(_c: &mut Criterion) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let endpoint = format!("tcp/127.0.0.1:{}", plyfollow_io::util::free_port().unwrap());
        let driver = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
        let cell = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
        let keys = Keys::for_cell("bench").unwrap();
        let options = CameraOptions {
            image_key: "camera/depth/image_raw".into(),
            camera_info_key: "camera/depth/camera_info".into(),
            rules: rules(),
            status_period: Duration::from_secs(10),
        };
        let _node = CameraNode::start(&cell, &keys, options).await.unwrap();
        let sub = driver.declare_subscriber(keys.camera_depth()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(500)).await;
        driver.put("camera/depth/camera_info", info_cdr()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        let (mut via, mut direct) = (Vec::new(), Vec::new());
        let mut stamp = wall_us() - 1_000_000;
        for block in 0..20 {
            for _ in 0..25 {
                stamp += 1;
                // Through the camera source: the driver's CDR image on the ROS key.
                let payload = image_cdr(stamp);
                let t = Instant::now();
                driver.put("camera/depth/image_raw", payload).await.unwrap();
                let _ = tokio::time::timeout(Duration::from_secs(2), sub.recv_async()).await.unwrap().unwrap();
                via.push(t.elapsed().as_secs_f64() * 1e3);
                // Straight: the same frame, already a DepthFrame, on camera/depth (the same hop
                // count: driver → cell session → back would be two, so the direct put goes from
                // the cell's session, one hop, like the republication).
                let bytes = frame(stamp).encode().unwrap();
                let t = Instant::now();
                cell.put(keys.camera_depth(), bytes).await.unwrap();
                let _ = tokio::time::timeout(Duration::from_secs(2), sub.recv_async()).await.unwrap().unwrap();
                direct.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let _ = block;
        }
        let (v, d) = (median(&mut via), median(&mut direct));
        println!(
            "camera ingest, 500 frames 512x512 16UC1 on loopback: via the camera source (2 hops + conversion) median {v:.3} ms, p99 {:.3} ms; a DepthFrame put directly (1 hop) median {d:.3} ms; added per frame {:.3} ms",
            via[via.len() * 99 / 100],
            v - d
        );
        let _ = cell.close().await;
        let _ = driver.close().await;
    });
}

criterion_group!(benches, bench_source, bench_hop);
criterion_main!(benches);
