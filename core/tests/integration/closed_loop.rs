//! Closed-loop tests against a kinematic plant: the robot integrates the commanded twist, the
//! person moves along a scripted path, the estimate is the true relative pose, delayed and noisy.
#![allow(clippy::unwrap_used)]

use crate::common;

use common::{World, flange_to_r, min_jerk, ramp};
use nalgebra::Vector3;
use plyfollow_core::{Axis, Controller, Deformation, FilterKind, Law, Mode, Params, PerAxis};

fn params() -> Params {
    Params {
        flange_to_r: flange_to_r(),
        ..Params::default()
    }
}

/// The SIL's tuning (config/sim.toml: gains 2.5/s and 2/s, dead band 1 cm / 1°) with `law`.
fn sil_params(law: Law) -> Params {
    Params {
        law,
        gains: PerAxis::split(2.5, 2.0),
        dead_band: PerAxis::split(0.01, 1.0f64.to_radians()),
        ..params()
    }
}

/// The person displaces one axis by `delta`; the robot must follow so that the deformation
/// returns to the reference (within the dead band), moving the right way.
fn converges(axis: Axis, delta: f64) {
    converges_with(params(), axis, delta);
    converges_with(
        Params {
            law: Law::Predictive,
            ..params()
        },
        axis,
        delta,
    );
}

fn converges_with(params: Params, axis: Axis, delta: f64) {
    let law = params.law;
    let params = || params;
    let mut w = World::new(Controller::new(params()).unwrap());
    w.noise = PerAxis::split(0.002, 0.3f64.to_radians());
    w.enable();
    let mut d = [0.0; 5];
    d[axis.index()] = delta;
    let person = ramp(w.h0, Deformation::from_array(d), 1.0);
    let trace = w.run(12.0, person);
    // Holding until the first estimate arrives, then following throughout.
    let first = trace.iter().position(|s| s.out.mode == Mode::Following).expect("never followed");
    assert!(first * 8 <= 200, "{axis}: took {} ms to start following", first * 8);
    if let Some(bad) = trace[first..].iter().find(|s| s.out.mode != Mode::Following) {
        panic!("{law:?} {axis} {delta:+}: left Following at {:.3} s: {:?}", bad.t, bad.out.status);
    }

    let band = params().dead_band.get(axis);
    let last = trace.last().unwrap();
    let err = last.truth.get(axis) - params().reference.get(axis);
    assert!(
        err.abs() <= band + 0.01,
        "{law:?} {axis} {delta:+}: final error {err:+.4} beyond the dead band {band}"
    );
    let peak = trace
        .iter()
        .map(|s| (s.truth.get(axis) - params().reference.get(axis)).abs())
        .fold(0.0, f64::max);
    // The proportional law lets the disturbance out of the dead band (or the test would show
    // nothing); the predictive one may keep it inside all along.
    assert!(
        law == Law::Predictive || peak > band + 0.01,
        "{axis}: the disturbance never left the dead band, the test shows nothing"
    );

    // The robot moved the way the person did, by about the displacement.
    let moved = match axis {
        Axis::X => last.r_moved.translation.x,
        Axis::Y => last.r_moved.translation.y,
        Axis::Z => last.r_moved.translation.z,
        Axis::Ry => last.r_moved.rotation.scaled_axis().dot(&Vector3::y()),
        Axis::Rz => last.r_moved.rotation.scaled_axis().dot(&Vector3::z()),
    };
    assert!(
        moved.signum() == delta.signum(),
        "{law:?} {axis} {delta:+}: robot moved {moved:+.4}, the wrong way"
    );
    assert!(
        (moved - delta).abs() <= band + 0.012,
        "{law:?} {axis} {delta:+}: robot moved {moved:+.4}"
    );
    // And every other axis stays near the reference.
    for other in Axis::ALL.into_iter().filter(|a| *a != axis) {
        let e = last.truth.get(other) - params().reference.get(other);
        assert!(
            e.abs() <= params().dead_band.get(other) + 0.01,
            "{law:?} {axis}: {other} ends at {e:+.4}"
        );
    }
}

#[test]
fn x_converges_both_ways() {
    converges(Axis::X, 0.09);
    converges(Axis::X, -0.09);
}

#[test]
fn y_converges_both_ways() {
    converges(Axis::Y, 0.09);
    converges(Axis::Y, -0.09);
}

#[test]
fn z_converges_both_ways() {
    converges(Axis::Z, 0.09);
    converges(Axis::Z, -0.09);
}

#[test]
fn ry_converges_both_ways() {
    converges(Axis::Ry, 0.2);
    converges(Axis::Ry, -0.2);
}

#[test]
fn rz_converges_both_ways() {
    converges(Axis::Rz, 0.2);
    converges(Axis::Rz, -0.2);
}

/// Overshoot of the robot past the person's step, with the estimate 150 ms late.
fn overshoot(compensate: bool) -> f64 {
    let mut p = params();
    p.latency_compensation = compensate;
    p.gains = PerAxis::split(4.0, 1.0);
    p.dead_band = PerAxis::default();
    p.filter.kind = FilterKind::None;
    p.limits.linear_acceleration = 20.0;
    p.limits.angular_acceleration = 20.0;
    let mut w = World::new(Controller::new(p).unwrap());
    w.delay_us = 150_000;
    w.enable();
    let step = 0.1;
    let trace = w.run(4.0, ramp(w.h0, Deformation::new(0.0, step, 0.0, 0.0, 0.0), 0.05));
    let last = trace.last().unwrap();
    assert!(
        (last.r_moved.translation.y - step).abs() < 1e-3,
        "did not settle: {}",
        last.r_moved.translation.y
    );
    trace.iter().map(|s| s.r_moved.translation.y - step).fold(0.0, f64::max)
}

#[test]
fn latency_compensation_removes_the_overshoot_of_a_delayed_estimate() {
    let without = overshoot(false);
    let with = overshoot(true);
    eprintln!(
        "overshoot of a 0.1 m step, 150 ms delay: {:.1} mm without, {:.2} mm with compensation",
        without * 1e3,
        with * 1e3
    );
    assert!(without > 0.01, "expected a clear overshoot without compensation, got {without}");
    assert!(with < 0.001, "compensation left an overshoot of {with}");
}

/// Largest and 95th-percentile distance from the reference per axis over a trace, and the
/// largest signed excursion against `sign` on `axis` from `after_s` on (the overrun).
fn deviation(trace: &[common::Sample], reference: Deformation, axis: Axis, sign: f64, after_s: f64) -> (f64, f64, f64) {
    let mut e: Vec<f64> = trace.iter().map(|s| (s.truth.get(axis) - reference.get(axis)).abs()).collect();
    e.sort_by(f64::total_cmp);
    let p95 = e[(e.len() as f64 * 0.95) as usize];
    let overrun = trace
        .iter()
        .filter(|s| s.t >= after_s)
        .map(|s| -(s.truth.get(axis) - reference.get(axis)) * sign)
        .fold(0.0, f64::max);
    (e[e.len() - 1], p95, overrun)
}

/// A person who walks on one axis of R (minimum jerk, `by` in 4 s from 1 s on, or at constant
/// speed `by` / 4 s with an instant stop when `abrupt`), then stands still; estimates at 30 Hz,
/// 50 ms after capture, with 1 mm / 0.2° of noise.
fn walk(law: Law, axis: Axis, by: f64, abrupt: bool) -> (f64, f64, f64) {
    let p = sil_params(law);
    let mut w = World::new(Controller::new(p).unwrap());
    w.delay_us = 50_000;
    w.noise = PerAxis::split(0.001, 0.2f64.to_radians());
    w.enable();
    let mut d = [0.0; 5];
    d[axis.index()] = by;
    let d = Deformation::from_array(d);
    let trace = if abrupt {
        let (h0, walk) = (w.h0, ramp(w.h0, d, 4.0));
        w.run(10.0, move |t| if t < 1.0 { h0 } else { walk(t - 1.0) })
    } else {
        w.run(10.0, min_jerk(w.h0, d, 1.0, 4.0))
    };
    assert!(trace.iter().skip(50).all(|s| s.out.mode == Mode::Following));
    deviation(&trace, p.reference, axis, by.signum(), 5.0)
}

#[test]
fn the_predictive_law_keeps_a_walking_person_close_and_does_not_overrun_a_stop() {
    let cases = [
        (Axis::X, 0.3),
        (Axis::Y, 0.3),
        (Axis::Y, -0.3),
        (Axis::Z, 0.15),
        (Axis::Rz, 0.35),
        (Axis::Ry, -0.25),
    ];
    let mut failures = Vec::new();
    for (axis, by) in cases {
        let (k, unit) = if axis.index() < 3 { (1e3, "mm") } else { (1f64.to_degrees(), "°") };
        let band = sil_params(Law::Predictive).dead_band.get(axis);
        let (p_max, p_p95, _) = walk(Law::Proportional, axis, by, false);
        let (f_max, f_p95, overrun) = walk(Law::Predictive, axis, by, false);
        let (a_max, _, a_overrun) = walk(Law::Predictive, axis, by, true);
        eprintln!(
            "{axis} {by:+}: proportional max {:.1} p95 {:.1}, predictive max {:.1} p95 {:.1} {unit}, overrun after the stop {:.2} {unit}; \
             at constant speed with an instant stop: max {:.1}, overrun {:.2} {unit}",
            p_max * k,
            p_p95 * k,
            f_max * k,
            f_p95 * k,
            overrun * k,
            a_max * k,
            a_overrun * k
        );
        let slack = if axis.index() < 3 { 0.015 } else { 1.5f64.to_radians() };
        if f_max >= 0.5 * p_max || f_max > band + slack {
            failures.push(format!("{axis}: predictive max {f_max:.4} against proportional {p_max:.4}"));
        }
        // After the stop the ply may rest anywhere inside the dead band, but the robot does not
        // carry on beyond it: not after a minimum-jerk stop, and not after an instant one.
        if overrun > band || a_overrun > band {
            failures.push(format!(
                "{axis}: the robot overran the stop by {overrun:.4} ({a_overrun:.4} after an instant stop)"
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
