//! The perception node on real Zenoh (loopback) with real ONNX fixture models: estimates carry
//! the capture stamp and the exact answer, malformed frames are counted and skipped, a busy node
//! drops (never queues) frames and always gets to the newest, mask hints are applied, and the
//! status reports rate and latency.
#![allow(clippy::unwrap_used)]

use crate::common;

use std::time::{Duration, Instant};

use common::{close, ensemble, expected, fixtures, free_port};
use plyfollow_core::DynamicMask;
use plyfollow_io::estimator::Estimator;
use plyfollow_io::{
    DEPTH_FRAME_ENCODING, DepthFrame, DepthPixels, Estimate, Keys, MaskHint, PerceptionCounters, PerceptionNode, PerceptionOptions,
    PerceptionStatus, ZenohArgs,
};

const W: u32 = 448;
const H: u32 = 448;
const STAMP0: u64 = 1_765_000_000_000_000;

struct Rig {
    node: PerceptionNode,
    test: zenoh::Session,
    _node_session: zenoh::Session,
    keys: Keys,
    frames: zenoh::pubsub::Publisher<'static>,
    estimates: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

async fn rig(cell: &str, model: &str, options: PerceptionOptions) -> Rig {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let node_session = ZenohArgs::listen_on(&endpoint).open().await.unwrap();
    let test = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
    let keys = Keys::for_cell(cell).unwrap();
    let est = Estimator::load_dir(&fixtures().join(model)).unwrap();
    let options = PerceptionOptions {
        preprocess: est.card().unwrap().preprocess.clone(),
        ..options
    };
    let node = PerceptionNode::start(&node_session, &keys, est, options).await.unwrap();
    let frames = test
        .declare_publisher(keys.camera_depth())
        .encoding(DEPTH_FRAME_ENCODING)
        .await
        .unwrap();
    let estimates = test.declare_subscriber(keys.perception_estimate()).await.unwrap();
    Rig {
        node,
        test,
        _node_session: node_session,
        keys,
        frames,
        estimates,
    }
}

fn frame_mm(seq: u64, mm: u16) -> DepthFrame {
    DepthFrame {
        seq,
        stamp_us: STAMP0 + seq * 33_333,
        width: W,
        height: H,
        pixels: DepthPixels::Millimetres(vec![mm; (W * H) as usize]),
    }
}

impl Rig {
    async fn send(&self, f: &DepthFrame) {
        self.frames.put(f.encode().unwrap()).await.unwrap();
    }

    async fn send_bytes(&self, b: Vec<u8>) {
        self.frames.put(b).await.unwrap();
    }

    async fn next_estimate(&self, within: Duration) -> Option<Estimate> {
        match tokio::time::timeout(within, self.estimates.recv_async()).await {
            Ok(Ok(s)) => Some(serde_json::from_slice(&s.payload().to_bytes()).unwrap()),
            _ => None,
        }
    }

    /// Publishes frame `seq` until an estimate for it arrives (the peers discover each other
    /// first); returns it.
    async fn warm_up(&self, seq: u64, mm: u16) -> Estimate {
        for _ in 0..100 {
            self.send(&frame_mm(seq, mm)).await;
            if let Some(e) = self.next_estimate(Duration::from_millis(200)).await {
                // Drain what the repeats produced.
                while self.next_estimate(Duration::from_millis(300)).await.is_some() {}
                return e;
            }
        }
        panic!("no estimate within 20 s");
    }

    /// Waits until the node's counters satisfy `f` (the node works on its own thread).
    async fn counters_until(&self, f: impl Fn(&PerceptionCounters) -> bool) -> PerceptionCounters {
        let t = Instant::now();
        loop {
            let c = self.node.counters();
            if f(&c) {
                return c;
            }
            assert!(t.elapsed() < Duration::from_secs(20), "counters never got there: {c:?}");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estimates_carry_the_capture_stamp_the_exact_answer_and_the_spread() {
    let r = rig(
        "perc-exact",
        "ensemble",
        PerceptionOptions {
            status_period: Duration::from_millis(200),
            ..PerceptionOptions::default()
        },
    )
    .await;
    let status_sub = r.test.declare_subscriber(r.keys.perception_status()).await.unwrap();
    let first = r.warm_up(1, 1000).await;
    assert_eq!(first.frame_seq, 1);
    assert_eq!(first.captured_stamp_us, STAMP0 + 33_333, "the capture stamp, not the compute time");
    // 448 → 224 is an exact 2× area average: every input value is 1.0 m.
    let (mu, sd) = ensemble(1.0);
    assert!(close(first.value.to_array(), mu, 1e-6), "{:?} vs {mu:?}", first.value);
    assert!(close(first.spread.to_array(), sd, 1e-6), "{:?} vs {sd:?}", first.spread);
    assert_eq!(first.members.len(), 3);
    assert!(close(first.members[2].to_array(), expected(2, 1.0), 1e-6));
    assert_eq!(first.valid_fraction, 1.0);

    // A 32FC1 frame in metres, with NaN holes: the holes are missing pixels, not values.
    let mut m = vec![1.25f32; (W * H) as usize];
    for v in 0..H as usize {
        for u in 0..W as usize {
            // Every pixel of output rows 0..10 is a hole: those 10 of 224 rows are invalid.
            if v < 20 {
                m[v * W as usize + u] = f32::NAN;
            }
        }
    }
    let f = DepthFrame {
        seq: 2,
        stamp_us: STAMP0 + 2 * 33_333,
        width: W,
        height: H,
        pixels: DepthPixels::Metres(m),
    };
    r.send(&f).await;
    let e = r
        .next_estimate(Duration::from_secs(10))
        .await
        .expect("an estimate for the 32FC1 frame");
    assert_eq!((e.frame_seq, e.captured_stamp_us), (2, f.stamp_us));
    let mean = 1.25 * 214.0 / 224.0;
    let (mu, _) = ensemble(mean);
    assert!(close(e.value.to_array(), mu, 1e-6), "{:?} vs {mu:?}", e.value);
    assert!((e.valid_fraction - 214.0 / 224.0).abs() < 1e-12);
    assert!(e.seq > first.seq);

    // The status: rate, latency and counters, from the node's own publisher.
    let t = Instant::now();
    let status: PerceptionStatus = loop {
        let s = tokio::time::timeout(Duration::from_secs(10), status_sub.recv_async())
            .await
            .unwrap()
            .unwrap();
        let s: PerceptionStatus = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
        if s.counters.estimated >= 2 {
            break s;
        }
        assert!(t.elapsed() < Duration::from_secs(10), "no status with 2 estimates: {s:?}");
    };
    assert_eq!(status.model, "fixture-ensemble");
    assert_eq!(status.members, 3);
    assert!(status.counters.received >= status.counters.estimated);
    // The liveliness token is declared.
    let replies = r.test.liveliness().get(r.keys.alive("perception")).await.unwrap();
    let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(reply.result().unwrap().key_expr().as_str(), r.keys.alive("perception"));
    let last = r.node.stop();
    assert_eq!(last.malformed, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_frames_are_counted_and_skipped_and_the_next_good_frame_is_estimated() {
    let r = rig(
        "perc-malformed",
        "single",
        PerceptionOptions {
            frame_size: Some((W, H)),
            ..PerceptionOptions::default()
        },
    )
    .await;
    r.warm_up(1, 1000).await;
    let base = r.node.counters();
    assert_eq!(base.malformed, 0);
    let good = frame_mm(5, 1000).encode().unwrap();
    let mut bad_magic = good.clone();
    bad_magic[0] = b'X';
    let mut bad_encoding = good.clone();
    bad_encoding[30] = 7;
    let truncated = good[..good.len() - 10].to_vec();
    let wrong_size = DepthFrame {
        seq: 9,
        stamp_us: STAMP0,
        width: 320,
        height: 288,
        pixels: DepthPixels::Millimetres(vec![1000; 320 * 288]),
    }
    .encode()
    .unwrap();
    let garbage = b"not a frame".to_vec();
    for (k, bytes) in [bad_magic, bad_encoding, truncated, wrong_size, garbage].into_iter().enumerate() {
        r.send_bytes(bytes).await;
        // One at a time, so none replaces another in the node's one-frame slot.
        r.counters_until(|c| c.malformed == base.malformed + k as u64 + 1).await;
    }
    assert!(
        r.next_estimate(Duration::from_millis(300)).await.is_none(),
        "a malformed frame gave an estimate"
    );
    r.send_bytes(good).await;
    let e = r
        .next_estimate(Duration::from_secs(10))
        .await
        .expect("the good frame after the bad ones");
    assert_eq!(e.frame_seq, 5);
    assert!(close(e.value.to_array(), expected(0, 1.0), 1e-6));
    let c = r.node.counters();
    assert_eq!(c.malformed - base.malformed, 5);
    assert_eq!(c.failed, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_busy_node_drops_stale_frames_and_always_reaches_the_newest() {
    // The slow fixture: 40 products with the 224×224 identity, the same answers as `single`.
    let r = rig("perc-busy", "slow", PerceptionOptions::default()).await;
    r.warm_up(1, 1000).await;
    let base = r.node.counters();
    let burst = 30u64;
    for seq in 100..100 + burst {
        r.send(&frame_mm(seq, 1000)).await;
    }
    let last = 100 + burst - 1;
    let mut seen = Vec::new();
    while let Some(e) = r.next_estimate(Duration::from_secs(20)).await {
        assert!(close(e.value.to_array(), expected(0, 1.0), 1e-6));
        if e.frame_seq >= 100 {
            seen.push(e.frame_seq);
        }
        if e.frame_seq == last {
            break;
        }
    }
    assert_eq!(seen.last(), Some(&last), "the newest frame must always be estimated: {seen:?}");
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "estimates out of order: {seen:?}");
    // The counters move just after the estimate is published. Wait until every frame received
    // has its outcome (estimated, or dropped for a newer one) rather than for an exact count:
    // under load a repeat of the warm-up frame can arrive after `base` was read, and Zenoh may
    // drop a sample of the burst (a put's default congestion control is "drop").
    let c = r
        .counters_until(|c| {
            c.received - base.received >= burst / 2 && c.estimated + c.dropped_busy + c.malformed + c.no_mask + c.failed == c.received
        })
        .await;
    let (est, dropped) = (c.estimated - base.estimated, c.dropped_busy - base.dropped_busy);
    assert!(
        est as usize >= seen.len(),
        "{est} estimated, {} of the burst seen: {c:?}",
        seen.len()
    );
    assert_eq!(c.malformed + c.no_mask + c.failed, 0, "{c:?}");
    // 30 frames published back to back at a node that needs ≥ 2·40·224³ flops per frame.
    assert!(dropped >= 1, "nothing was dropped: {c:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mask_hints_are_applied_and_a_frame_without_one_is_skipped() {
    let r = rig(
        "perc-mask",
        "single",
        PerceptionOptions {
            use_mask: true,
            mask_max_age_frames: 2,
            ..PerceptionOptions::default()
        },
    )
    .await;
    let hints = r.test.declare_publisher(r.keys.camera_mask()).await.unwrap();
    // Until a hint arrives, frames are skipped and counted.
    let t = Instant::now();
    while r.node.counters().no_mask == 0 {
        r.send(&frame_mm(1, 1000)).await;
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(t.elapsed() < Duration::from_secs(20), "frames never reached the node");
    }
    assert!(r.next_estimate(Duration::from_millis(200)).await.is_none());
    // The hands line v = 199.5 across the image; the robot is at v = 511 (the card's default
    // robot_side_px), so rows 0..=199 are zeroed: output rows 0..100 are empty, 124 of 224 stay.
    let hint = MaskHint {
        frame_seq: 11,
        mask: DynamicMask::HandsLine {
            a: [0.0, 199.5],
            b: [447.0, 199.5],
        },
    };
    let masks = r.node.counters().masks;
    hints.put(serde_json::to_vec(&hint).unwrap()).await.unwrap();
    r.counters_until(|c| c.masks == masks + 1).await;
    r.send(&frame_mm(12, 1000)).await;
    let e = r.next_estimate(Duration::from_secs(10)).await.expect("an estimate with the mask");
    assert_eq!(e.frame_seq, 12);
    assert!((e.valid_fraction - 124.0 / 224.0).abs() < 1e-12, "{}", e.valid_fraction);
    assert!(close(e.value.to_array(), expected(0, 124.0 / 224.0), 1e-6), "{:?}", e.value);
    // A hint 9 frames old is too old: skipped.
    let skipped = r.node.counters().no_mask;
    r.send(&frame_mm(20, 1000)).await;
    r.counters_until(|c| c.no_mask == skipped + 1).await;
    // A malformed hint is counted and does not replace the good one.
    let bad = r.node.counters().bad_masks;
    hints.put(r#"{"frame_seq": 21, "mask": {"kind": "circle"}}"#).await.unwrap();
    r.counters_until(|c| c.bad_masks == bad + 1).await;
    r.send(&frame_mm(13, 1000)).await;
    let e = r
        .next_estimate(Duration::from_secs(10))
        .await
        .expect("the old good hint still applies to frame 13");
    assert_eq!(e.frame_seq, 13);
}

/// The node's state machine without its shell: frame bytes in, estimates out, on the caller's
/// clock; each skip has its kind and words; the status window counts and measures what the
/// caller told it.
#[test]
fn the_machine_alone_estimates_skips_with_reasons_and_reports_its_window() {
    use plyfollow_io::estimator::{EnsembleEstimate, EstimatorError};
    use plyfollow_io::perception::{Model, Perception, SkipKind};

    /// The fixture ensemble, or its estimate made NaN.
    struct MaybeNan(Estimator, bool);
    impl Model for MaybeNan {
        fn estimate(&mut self, input: &[f32]) -> Result<EnsembleEstimate, EstimatorError> {
            let mut e = self.0.estimate_serial(input)?;
            if self.1 {
                e.value.rz = f64::NAN;
            }
            Ok(e)
        }
    }

    let est = Estimator::load_dir(&fixtures().join("ensemble")).unwrap();
    let options = PerceptionOptions {
        preprocess: est.card().unwrap().preprocess.clone(),
        status_period: Duration::from_millis(500),
        ..PerceptionOptions::default()
    };
    let t0 = plyfollow_core::Instant::from_micros(1_000_000);
    let mut m = Perception::new(options, "fixture".into(), est.members(), est.input_shape(), t0).unwrap();
    let mut model = MaybeNan(est, false);
    // The clock moves 300 µs between the machine's two readings (before and after preprocessing).
    let mut ticks = 0u64;
    let mut clock = || {
        ticks += 1;
        plyfollow_core::Instant::from_micros(t0.micros + 300 * ticks)
    };

    let good = frame_mm(1, 1000).encode().unwrap();
    let e = m.frame(&good, &mut model, &mut clock).unwrap();
    assert_eq!((e.seq, e.frame_seq, e.captured_stamp_us), (0, 1, STAMP0 + 33_333));
    assert!(close(e.value.to_array(), ensemble(1.0).0, 1e-6), "{:?}", e.value);
    assert_eq!(e.preprocess_us, 300);
    m.published(&e, STAMP0 + 33_333 + 40_000);

    let garbage = m.frame(b"not a depth frame", &mut model, &mut clock).unwrap_err();
    assert_eq!(garbage.kind, SkipKind::Malformed, "{garbage}");
    let other = DepthFrame {
        width: W / 2,
        pixels: DepthPixels::Millimetres(vec![1000; (W / 2 * H) as usize]),
        ..frame_mm(2, 1000)
    };
    let size = m.frame(&other.encode().unwrap(), &mut model, &mut clock).unwrap_err();
    assert_eq!(size.kind, SkipKind::Malformed);
    assert!(size.message.contains("224×448") && size.message.contains("448×448"), "{size}");
    model.1 = true;
    let nan = m.frame(&frame_mm(3, 1000).encode().unwrap(), &mut model, &mut clock).unwrap_err();
    assert_eq!(nan.kind, SkipKind::Failed);
    assert!(nan.message.contains("frame 3") && nan.message.contains("not finite"), "{nan}");
    model.1 = false;
    let bad_mask = m.mask(b"{\"frame_seq\": 1}").unwrap_err();
    assert_eq!(bad_mask.kind, SkipKind::BadMask);
    let e = m.frame(&frame_mm(4, 1000).encode().unwrap(), &mut model, &mut clock).unwrap();
    assert_eq!((e.seq, e.frame_seq), (1, 4), "the estimate's own sequence counts published ones");
    m.published(&e, STAMP0 + 4 * 33_333 + 60_000);
    m.arrived(6, 1);

    assert_eq!(m.status_due().micros, t0.micros + 500_000);
    let s = m.status(plyfollow_core::Instant::from_micros(t0.micros + 500_000), STAMP0 + 1);
    let c = s.counters;
    assert_eq!(
        (c.received, c.dropped_busy, c.estimated, c.malformed, c.failed, c.bad_masks),
        (6, 1, 2, 2, 1, 1)
    );
    assert_eq!(
        (s.rate_hz, s.latency_ms.count, s.latency_ms.p50, s.latency_ms.max),
        (4.0, 2, 40.0, 60.0)
    );
    assert!(
        s.last_error.as_deref().is_some_and(|e| e.starts_with("bad mask hint")),
        "{:?}",
        s.last_error
    );
    assert_eq!(m.status_due().micros, t0.micros + 1_000_000, "the next window starts");
}
