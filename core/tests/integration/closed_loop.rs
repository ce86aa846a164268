//! Closed-loop tests against a kinematic plant: the robot integrates the commanded twist, the
//! person moves along a scripted path, the estimate is the true relative pose, delayed and noisy.
#![allow(clippy::unwrap_used)]

use crate::common;

use common::{World, flange_to_r, ramp};
use nalgebra::Vector3;
use plyfollow_core::{Axis, Controller, Deformation, FilterKind, Mode, Params, PerAxis};

fn params() -> Params {
    Params {
        flange_to_r: flange_to_r(),
        ..Params::default()
    }
}

/// The person displaces one axis by `delta`; the robot must follow so that the deformation
/// returns to the reference (within the dead band), moving the right way.
fn converges(axis: Axis, delta: f64) {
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
        panic!("{axis} {delta:+}: left Following at {:.3} s: {:?}", bad.t, bad.out.status);
    }

    let band = params().dead_band.get(axis);
    let last = trace.last().unwrap();
    let err = last.truth.get(axis) - params().reference.get(axis);
    assert!(
        err.abs() <= band + 0.01,
        "{axis} {delta:+}: final error {err:+.4} beyond the dead band {band}"
    );
    let peak = trace
        .iter()
        .map(|s| (s.truth.get(axis) - params().reference.get(axis)).abs())
        .fold(0.0, f64::max);
    assert!(
        peak > band + 0.01,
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
        "{axis} {delta:+}: robot moved {moved:+.4}, the wrong way"
    );
    assert!((moved - delta).abs() <= band + 0.012, "{axis} {delta:+}: robot moved {moved:+.4}");
    // And every other axis stays near the reference.
    for other in Axis::ALL.into_iter().filter(|a| *a != axis) {
        let e = last.truth.get(other) - params().reference.get(other);
        assert!(e.abs() <= params().dead_band.get(other) + 0.01, "{axis}: {other} ends at {e:+.4}");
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
