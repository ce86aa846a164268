//! One control tick with the Butterworth filter, latency compensation and both limits active;
//! and the same with a workspace (an allowed box, a height range, eight keep-out boxes) and the
//! UR5e's kinematic checks (Jacobian, condition number, joint limits and speeds) on.
//!
//! `cargo bench -p plyfollow-core --bench tick`
#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use plyfollow_core::{
    Aabb, Controller, Deformation, Duration, Estimate, FilterKind, Instant, KeepOut, KinematicParams, Law, Operator, Params, PerAxis,
    PoseVec, RobotModel, RobotState, WorkspaceParams,
};
use std::hint::black_box;

const PERIOD: Duration = Duration::from_micros(8_000);

/// A moving arm, its flange tilted, so every transform does real work: the UR5e's forward
/// kinematics of slowly turning joints.
fn robot(measured: Instant, k: u64) -> RobotState {
    let s = k as f64 * 1e-4;
    let q = [0.3 + s, -1.9, 1.9 - s, -1.2, -1.0, 0.2];
    let flange = PoseVec::from_isometry(&RobotModel::Ur5e.dh().forward(&q));
    RobotState {
        measured,
        flange,
        running: true,
        protective_stop: false,
        emergency_stop: false,
        safety_mode: plyfollow_core::SafetyMode::Normal,
        follower_taking: true,
        executing: true,
        joints: Some(q),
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

fn params(law: Law, checks: bool) -> Params {
    let mut p = Params { law, ..Params::default() };
    if checks {
        p.kinematics = KinematicParams {
            model: Some(RobotModel::Ur5e),
            ..KinematicParams::default()
        };
        // Around the flange, far enough that nothing binds but every plane is computed.
        let mut w = WorkspaceParams {
            allowed: Aabb {
                min: [-1.5, -1.5, -0.5],
                max: [1.5, 1.5, 1.5],
            },
            allowed_margin_m: 0.05,
            height_m: [-0.4, 1.4],
            height_margin_m: 0.05,
            ..WorkspaceParams::default()
        };
        for i in 0..8 {
            let x = -1.4 + 0.3 * i as f64;
            w.keep_out
                .push(KeepOut {
                    min: [x, 1.2, -0.4],
                    max: [x + 0.1, 1.3, 0.0],
                    margin_m: 0.05,
                })
                .unwrap();
        }
        p.workspace = w;
    }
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
fn warmed_up(law: Law, checks: bool) -> (Controller, Instant) {
    let mut c = Controller::new(params(law, checks)).unwrap();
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
    assert_eq!(probe.condition.is_some(), checks, "{probe:?}");
    assert_eq!(probe.mode, plyfollow_core::Mode::Following, "{probe:?}");
    (c, now)
}

fn bench(c: &mut Criterion) {
    let cases = [
        (Law::Proportional, false, ""),
        (Law::Predictive, false, ", predictive law"),
        (Law::Proportional, true, ", workspace and ur5e kinematics"),
        (Law::Predictive, true, ", predictive law, workspace and ur5e kinematics"),
    ];
    for (law, checks, name) in cases {
        let (ctl, now) = warmed_up(law, checks);
        c.bench_function(&format!("handle_tick (butterworth, compensation, speed+accel limits{name})"), |b| {
            b.iter_batched_ref(
                || ctl.clone(),
                |ctl| black_box(ctl.handle_tick(black_box(now))),
                BatchSize::SmallInput,
            )
        });

        let (mut ctl, mut now) = warmed_up(law, checks);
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
