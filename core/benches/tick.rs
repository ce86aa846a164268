//! One control tick with the Butterworth filter, latency compensation and both limits active.
//!
//! `cargo bench -p plyfollow-core --bench tick`
#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use plyfollow_core::{
    Controller, Deformation, Duration, Estimate, FilterKind, Instant, Law, Operator, Params, PerAxis, PoseVec, RobotState,
};
use std::hint::black_box;

const PERIOD: Duration = Duration::from_micros(8_000);

fn robot(measured: Instant, k: u64) -> RobotState {
    // A moving, tilted flange so every transform does real work.
    let s = k as f64 * 1e-4;
    let flange = PoseVec {
        translation: [0.4 + s, -0.1, 0.5],
        rotation_vector: [3.0, 0.2 + s, 0.1],
    };
    RobotState {
        measured,
        flange,
        running: true,
        protective_stop: false,
        emergency_stop: false,
        safety_mode: plyfollow_core::SafetyMode::Normal,
        follower_taking: true,
        executing: true,
    }
}

fn estimate(captured: Instant, far: bool) -> Estimate {
    let value = if far {
        Deformation::new(0.08, 0.70, -0.05, 0.2, -0.15)
    } else {
        Deformation::new(0.0, 0.6, 0.0, 0.0, 0.0)
    };
    Estimate {
        captured,
        value,
        spread: PerAxis::split(0.005, 0.01),
    }
}

fn params(law: Law) -> Params {
    let mut p = Params { law, ..Params::default() };
    p.filter.kind = FilterKind::Butterworth2;
    p.filter.cutoff_hz = 5.0;
    p.latency_compensation = true;
    // Tight limits so that both bind on the measured tick (the cost does not depend on values).
    p.limits.linear_speed = 0.03;
    p.limits.linear_acceleration = 0.05;
    p.flange_to_r = PoseVec {
        translation: [0.0, 0.02, 0.12],
        rotation_vector: [std::f64::consts::PI, 0.0, 0.0],
    };
    p
}

/// A controller after two seconds of following, its history full, one tick after the person
/// moved far away: the speed limit and the acceleration limit both bind.
fn warmed_up(law: Law) -> (Controller, Instant) {
    let mut c = Controller::new(params(law)).unwrap();
    let mut now = Instant::from_secs(10);
    c.handle_robot_state(now, robot(now, 0));
    c.handle_operator(now, Operator::Enable);
    for k in 1..=250u64 {
        now = now + PERIOD;
        c.handle_robot_state(now, robot(now, k));
        // Every fourth tick an estimate, as a 30 Hz camera against 125 Hz ticks: the
        // predictive law's tracker takes each one.
        if k % 4 == 0 || k > 235 {
            c.handle_estimate(now, estimate(now - Duration::from_millis(80), k > 235));
        }
        c.handle_tick(now);
        while c.poll_event().is_some() {}
    }
    now = now + PERIOD;
    c.handle_robot_state(now, robot(now, 251));
    c.handle_estimate(now, estimate(now - Duration::from_millis(80), true));
    let probe = c.clone().handle_tick(now);
    assert!(probe.limits.speed && probe.limits.acceleration, "{probe:?}");
    (c, now)
}

fn bench(c: &mut Criterion) {
    for (law, name) in [(Law::Proportional, ""), (Law::Predictive, ", predictive law")] {
        let (ctl, now) = warmed_up(law);
        c.bench_function(&format!("handle_tick (butterworth, compensation, speed+accel limits{name})"), |b| {
            b.iter_batched_ref(
                || ctl.clone(),
                |ctl| black_box(ctl.handle_tick(black_box(now))),
                BatchSize::SmallInput,
            )
        });

        let (mut ctl, mut now) = warmed_up(law);
        let mut k = 300;
        c.bench_function(&format!("full cycle (robot state + estimate + tick + events{name})"), |b| {
            b.iter(|| {
                now = now + PERIOD;
                k += 1;
                ctl.handle_robot_state(now, robot(now, k % 1000));
                ctl.handle_estimate(now, estimate(now - Duration::from_millis(80), true));
                let out = ctl.handle_tick(now);
                while ctl.poll_event().is_some() {}
                black_box(out)
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
