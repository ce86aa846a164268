//! Example scenarios of the supervisor: holds, faults, resets, operator commands, status codes,
//! the flange→R lever arm and parameter files.
#![allow(clippy::unwrap_used)]

use crate::common;

use common::{estimate, flange_to_r, initial_flange, robot_state};
use nalgebra::Vector3;
use plyfollow_core::{
    Axis, Controller, Deformation, Duration, Estimate, Event, FaultCause, HoldReason, Instant, Mode, Operator, Params, PerAxis, Rejection,
    StatusCode,
};

const TICK: u64 = 8_000;

/// A controller following a person 0.1 m beyond the reference, with the robot state and an
/// estimate refreshed every tick until `until`.
struct Cell {
    c: Controller,
    now: Instant,
    value: Deformation,
    spread: PerAxis,
    estimates: bool,
    robot: plyfollow_core::RobotState,
    /// Events drained by the ticks.
    log: Vec<Event>,
}

impl Cell {
    fn new(p: Params) -> Self {
        let now = Instant::from_secs(5);
        let mut c = Controller::new(p).unwrap();
        // A robot-state history that covers the first estimates' capture instants.
        c.handle_robot_state(now, robot_state(now - Duration::from_millis(100), &initial_flange()));
        let robot = robot_state(now, &initial_flange());
        c.handle_robot_state(now, robot);
        let value = Deformation::new(0.0, 0.70, 0.0, 0.0, 0.0);
        Cell {
            c,
            now,
            value,
            spread: PerAxis::default(),
            estimates: true,
            robot,
            log: Vec::new(),
        }
    }

    fn tick(&mut self) -> plyfollow_core::TickOutput {
        self.now = Instant::from_micros(self.now.micros + TICK);
        self.robot.measured = self.now;
        self.c.handle_robot_state(self.now, self.robot);
        if self.estimates {
            let e = Estimate {
                captured: self.now - Duration::from_millis(40),
                value: self.value,
                spread: self.spread,
            };
            self.c.handle_estimate(self.now, e);
        }
        let out = self.c.handle_tick(self.now);
        let ev = self.events();
        self.log.extend(ev);
        out
    }

    fn ticks(&mut self, n: usize) -> plyfollow_core::TickOutput {
        (0..n).map(|_| self.tick()).last().unwrap()
    }

    fn op(&mut self, op: Operator) -> Vec<Event> {
        self.c.handle_operator(self.now, op);
        self.events()
    }

    fn events(&mut self) -> Vec<Event> {
        std::iter::from_fn(|| self.c.poll_event()).collect()
    }
}

fn following() -> Cell {
    let mut cell = Cell::new(Params::default());
    cell.op(Operator::Enable);
    let out = cell.ticks(100);
    assert_eq!(out.mode, Mode::Following);
    assert!(!out.command.is_zero());
    cell
}

#[test]
fn disabled_until_enabled_then_following() {
    let mut cell = Cell::new(Params::default());
    let out = cell.ticks(10);
    assert_eq!((out.mode, out.status), (Mode::Disabled, StatusCode::Disabled));
    assert!(out.command.is_zero());
    let ev = cell.op(Operator::Enable);
    assert!(
        matches!(
            ev[..],
            [Event::ModeChanged {
                from: Mode::Disabled,
                to: Mode::Following,
                ..
            }]
        ),
        "{ev:?}"
    );
}

#[test]
fn enable_is_refused_without_robot_state() {
    let mut c = Controller::new(Params::default()).unwrap();
    c.handle_operator(Instant::from_secs(1), Operator::Enable);
    assert_eq!(c.mode(), Mode::Disabled);
    assert!(matches!(
        c.poll_event(),
        Some(Event::EnableRefused {
            cause: FaultCause::RobotStateTimeout,
            ..
        })
    ));
}

#[test]
fn stale_estimates_hold_and_following_resumes_by_itself() {
    let mut cell = following();
    cell.estimates = false;
    // hold_after = 250 ms from capture; the last estimate was captured 40 ms before the last tick.
    let out = cell.ticks(30);
    assert_eq!(out.status, StatusCode::Holding(HoldReason::StaleEstimate));
    let out = cell.ticks(60);
    assert!(out.command.is_zero(), "still moving after a hold: {:?}", out.command);
    cell.estimates = true;
    let out = cell.tick();
    assert_eq!(out.mode, Mode::Following);
}

#[test]
fn low_confidence_holds_and_resumes() {
    let mut cell = following();
    cell.spread = PerAxis::new(0.0, 0.0, 0.0, 0.0, 0.2);
    let out = cell.ticks(2);
    assert_eq!(out.status, StatusCode::Holding(HoldReason::LowConfidence(Axis::Rz)));
    assert_eq!(out.status.code(), 26);
    let out = cell.ticks(100);
    assert!(out.command.is_zero());
    cell.spread = PerAxis::default();
    assert_eq!(cell.tick().mode, Mode::Following);
}

#[test]
fn silent_perception_faults_after_fault_after() {
    let mut cell = following();
    cell.estimates = false;
    // Captured 40 ms before the last tick; 1 s fault age → fault on the tick past 960 ms.
    for i in 1..=125 {
        let out = cell.tick();
        let expect = if i * TICK > 960_000 { Mode::Fault } else { Mode::Holding };
        if i * 8 > 250 {
            assert_eq!(out.mode, expect, "tick {i}");
        }
    }
    assert_eq!(cell.c.fault(), Some(FaultCause::EstimateTimeout));
    // The cause persists while perception stays silent.
    let ev = cell.op(Operator::Reset);
    assert!(
        matches!(
            ev[..],
            [Event::ResetRefused {
                cause: FaultCause::EstimateTimeout,
                ..
            }]
        ),
        "{ev:?}"
    );
    cell.estimates = true;
    cell.tick();
    let ev = cell.op(Operator::Reset);
    assert!(
        matches!(ev[..], [Event::FaultCleared { .. }, Event::ModeChanged { to: Mode::Disabled, .. }]),
        "{ev:?}"
    );
}

#[test]
fn nan_estimate_latches_a_fault_refused_reset_while_it_persists() {
    let mut cell = following();
    cell.value.z = f64::NAN;
    let out = cell.tick();
    assert_eq!(out.status, StatusCode::Fault(FaultCause::EstimateNonFinite));
    // A controlled stop, not a jump.
    assert!(!out.command.is_zero());
    let ev = cell.op(Operator::Reset);
    assert!(
        matches!(
            ev[..],
            [Event::ResetRefused {
                cause: FaultCause::EstimateNonFinite,
                ..
            }]
        ),
        "{ev:?}"
    );
    let out = cell.ticks(100);
    assert!(out.command.is_zero());
    cell.value.z = 0.0;
    cell.tick();
    cell.op(Operator::Reset);
    assert_eq!(cell.c.mode(), Mode::Disabled);
    cell.op(Operator::Enable);
    assert_eq!(cell.tick().mode, Mode::Following);
}

#[test]
fn outside_the_envelope_is_a_fault_naming_the_axis() {
    let mut cell = following();
    cell.value.ry = 0.5;
    let out = cell.tick();
    assert_eq!(out.status, StatusCode::Fault(FaultCause::EstimateOutsideEnvelope(Axis::Ry)));
    assert_eq!(out.status.code(), 113);
    let ev = &cell.log;
    assert!(
        ev.iter().any(|e| matches!(
            e,
            Event::EstimateRejected {
                reason: Rejection::OutsideEnvelope(Axis::Ry),
                ..
            }
        )),
        "{ev:?}"
    );
}

#[test]
fn protective_stop_zeroes_the_command_at_once() {
    let mut cell = following();
    cell.robot.protective_stop = true;
    let out = cell.tick();
    assert!(out.command.is_zero() && out.limits.immediate_stop);
    assert_eq!(out.status, StatusCode::Fault(FaultCause::ProtectiveStop));
    assert!(matches!(
        cell.op(Operator::Reset)[..],
        [Event::ResetRefused {
            cause: FaultCause::ProtectiveStop,
            ..
        }]
    ));
    cell.robot.protective_stop = false;
    cell.tick();
    cell.op(Operator::Reset);
    assert_eq!(cell.c.mode(), Mode::Disabled);
}

#[test]
fn emergency_stop_and_not_running_are_faults_too() {
    let mut cell = following();
    cell.robot.emergency_stop = true;
    assert_eq!(cell.tick().status, StatusCode::Fault(FaultCause::EmergencyStop));
    let mut cell = following();
    cell.robot.running = false;
    assert_eq!(cell.tick().status, StatusCode::Fault(FaultCause::RobotNotRunning));
}

#[test]
fn every_safety_mode_but_normal_and_reduced_is_a_stop_with_its_own_code() {
    use plyfollow_core::SafetyMode;
    // Reduced mode still allows motion: following goes on.
    let mut cell = following();
    cell.robot.safety_mode = SafetyMode::Reduced;
    assert_eq!(cell.c.mode(), Mode::Following);
    assert!(!matches!(cell.tick().status, StatusCode::Fault(_)));
    // A safeguard stop (a light curtain, an open door) with neither 261 nor 262 set.
    let mut cell = following();
    cell.robot.safety_mode = SafetyMode::from_code(5);
    let out = cell.tick();
    assert_eq!(out.status, StatusCode::Fault(FaultCause::SafetyStop(SafetyMode::SafeguardStop)));
    assert_eq!(out.status.code(), 125);
    assert!(
        out.command.is_zero() && out.limits.immediate_stop,
        "the robot already stopped: no ramp"
    );
    assert!(matches!(
        cell.op(Operator::Reset)[..],
        [Event::ResetRefused {
            cause: FaultCause::SafetyStop(SafetyMode::SafeguardStop),
            ..
        }]
    ));
    cell.robot.safety_mode = SafetyMode::Normal;
    cell.tick();
    cell.op(Operator::Reset);
    assert_eq!(cell.c.mode(), Mode::Disabled);
    // Every other number UR lists, and numbers it does not, stop the robot too.
    for code in [0u16, 3, 4, 6, 7, 8, 9, 10, 11, 12, 13, 14, 99] {
        let mut cell = following();
        cell.robot.safety_mode = SafetyMode::from_code(code);
        let out = cell.tick();
        assert!(
            matches!(out.status, StatusCode::Fault(FaultCause::SafetyStop(m)) if m.code() == code),
            "{code}: {out:?}"
        );
        assert!(out.command.is_zero(), "{code}");
    }
    assert_eq!(SafetyMode::from_code(7).name(), "robot emergency stop");
    assert_eq!(FaultCause::SafetyStop(SafetyMode::Unknown(99)).code(), 39);
}

#[test]
fn robot_state_timeout_is_a_fault() {
    let mut cell = following();
    // Ticks without robot states: 100 ms timeout.
    for _ in 0..12 {
        cell.now = Instant::from_micros(cell.now.micros + TICK);
        cell.c.handle_tick(cell.now);
    }
    assert_eq!(cell.c.mode(), Mode::Following);
    cell.now = Instant::from_micros(cell.now.micros + TICK);
    assert_eq!(
        cell.c.handle_tick(cell.now).status,
        StatusCode::Fault(FaultCause::RobotStateTimeout)
    );
}

#[test]
fn operator_stop_and_disable() {
    let mut cell = following();
    cell.op(Operator::Stop);
    assert_eq!(cell.tick().status, StatusCode::Fault(FaultCause::OperatorStop));
    assert!(matches!(
        cell.op(Operator::Enable)[..],
        [Event::EnableRefused {
            cause: FaultCause::OperatorStop,
            ..
        }]
    ));
    cell.op(Operator::Reset);
    assert_eq!(cell.c.mode(), Mode::Disabled);

    let mut cell = following();
    let before = cell.c.last_command().linear_norm();
    cell.op(Operator::Disable);
    let out = cell.tick();
    assert_eq!(out.status, StatusCode::Disabled);
    // Decelerates at 0.5 m/s², never jumps.
    assert!(out.command.linear_norm() >= before - 0.5 * 0.008 - 1e-12);
}

#[test]
fn out_of_order_duplicated_and_future_inputs_are_rejected() {
    let mut cell = following();
    let t = cell.now;
    let e = estimate(t - Duration::from_millis(500), Deformation::new(0.0, 0.6, 0.0, 0.0, 0.0));
    cell.c.handle_estimate(t, e);
    cell.c.handle_estimate(t, estimate(t + Duration::from_millis(1), e.value));
    cell.c.handle_robot_state(t, cell.robot);
    let ev = cell.events();
    let reasons: Vec<_> = ev
        .iter()
        .filter_map(|e| match e {
            Event::EstimateRejected { reason, .. } | Event::RobotStateRejected { reason, .. } => Some(*reason),
            _ => None,
        })
        .collect();
    assert_eq!(reasons, [Rejection::OutOfOrder, Rejection::FromFuture, Rejection::OutOfOrder]);
    assert_eq!(cell.c.stats().estimates_rejected, 2);
}

#[test]
fn status_codes_name_the_active_limit() {
    let mut cell = following();
    // 0.1 m error × gain 1/s minus the 0.03 m band = 0.07 m/s: below 0.25 m/s, so once the ramp
    // is over no limit is active.
    assert_eq!(cell.ticks(100).status, StatusCode::Following);
    cell.value.y = 0.62;
    assert_eq!(cell.ticks(200).status, StatusCode::DeadBand);
    let mut p = Params::default();
    p.limits.linear_speed = 0.05;
    let mut cell = Cell::new(p);
    cell.op(Operator::Enable);
    let out = cell.ticks(200);
    assert_eq!(out.status, StatusCode::SpeedLimited);
    assert!((out.command.linear_norm() - 0.05).abs() < 1e-12);
}

#[test]
fn set_reference_inside_the_envelope_only() {
    let mut cell = following();
    let ev = cell.op(Operator::SetReference(Deformation::new(0.0, 0.9, 0.0, 0.0, 0.0)));
    assert!(matches!(ev[..], [Event::ReferenceRefused { axis: Axis::Y, .. }]), "{ev:?}");
    let r = Deformation::new(0.0, 0.70, 0.0, 0.0, 0.0);
    cell.op(Operator::SetReference(r));
    assert_eq!(cell.c.reference(), r);
    // The person is at the new reference: the robot comes to rest.
    assert!(cell.ticks(200).command.is_zero());
}

#[test]
fn a_pure_rotation_error_turns_the_robot_about_r_without_moving_r() {
    let p = Params {
        flange_to_r: flange_to_r(),
        dead_band: PerAxis::default(),
        ..Params::default()
    };
    let mut cell = Cell::new(p);
    // About R's y, which is perpendicular to the lever arm (R lies along the flange's z).
    cell.value = Deformation::new(0.0, 0.6, 0.0, 0.1, 0.0);
    cell.op(Operator::Enable);
    let out = cell.ticks(3);
    let tw = out.command;
    assert!(tw.angular_norm() > 0.0);
    let flange = initial_flange();
    let f2r = flange_to_r().to_isometry();
    let lever = flange.rotation * f2r.translation.vector;
    let w = Vector3::from(tw.angular);
    // Velocity of R's origin = flange velocity + ω × lever.
    let v_r = Vector3::from(tw.linear) + w.cross(&lever);
    assert!(v_r.norm() < 1e-12, "R's origin moves at {v_r:?}");
    assert!(w.cross(&lever).norm() > 1e-3, "the test needs a lever arm");
    let r_y = (flange.rotation * f2r.rotation) * Vector3::y();
    assert!(
        (w.normalize().dot(&r_y) - 1.0).abs() < 1e-12,
        "turns about {w:?}, not R's +y {r_y:?}"
    );
}

#[test]
fn full_event_queue_counts_what_it_drops() {
    let mut c = Controller::new(Params::default()).unwrap();
    let t = Instant::from_secs(1);
    for _ in 0..40 {
        c.handle_operator(t, Operator::Enable);
    }
    assert_eq!(c.stats().events_dropped, 40 - plyfollow_core::EVENT_CAPACITY as u64);
}

#[test]
fn parameters_load_from_partial_toml_and_reject_unknown_keys() {
    let p: Params = toml::from_str(
        r#"
        latency_compensation = false
        [limits]
        linear_speed = 0.1
        [watchdog]
        hold_after_us = 200000
        [gains]
        x = 0.5
        y = 0.5
        z = 0.5
        ry = 0.8
        rz = 0.8
        "#,
    )
    .unwrap();
    assert_eq!(p.limits.linear_speed, 0.1);
    assert_eq!(p.limits.linear_acceleration, Params::default().limits.linear_acceleration);
    assert_eq!(p.watchdog.hold_after_us, Duration::from_millis(200));
    assert!(!p.latency_compensation);
    p.validate().unwrap();

    let err = toml::from_str::<Params>("[limits]\nlinear_sped = 0.1\n").unwrap_err().to_string();
    assert!(err.contains("linear_sped"), "{err}");
    let bad: Params = toml::from_str("[watchdog]\nhold_after_us = 2000000\n").unwrap();
    assert_eq!(bad.validate().unwrap_err().param, "watchdog.hold_after_us");
    // Round trip.
    let text = toml::to_string(&Params::default()).unwrap();
    assert_eq!(toml::from_str::<Params>(&text).unwrap(), Params::default());
}

#[test]
fn status_codes_are_unique() {
    use plyfollow_core::StatusCode as S;
    let mut all = vec![S::Following, S::DeadBand, S::SpeedLimited, S::AccelerationLimited, S::Disabled];
    all.extend([HoldReason::NoEstimate, HoldReason::StaleEstimate].map(S::Holding));
    all.extend(Axis::ALL.map(|a| S::Holding(HoldReason::LowConfidence(a))));
    let faults = [
        FaultCause::EmergencyStop,
        FaultCause::ProtectiveStop,
        FaultCause::RobotNotRunning,
        FaultCause::RobotStateInvalid,
        FaultCause::RobotStateTimeout,
        FaultCause::EstimateNonFinite,
        FaultCause::EstimateTimeout,
        FaultCause::OperatorStop,
        FaultCause::NonFiniteCommand,
        FaultCause::FollowerStalled,
    ];
    all.extend(faults.map(S::Fault));
    all.extend(
        (3..=13)
            .map(plyfollow_core::SafetyMode::from_code)
            .chain([plyfollow_core::SafetyMode::Unknown(0)])
            .map(|m| S::Fault(FaultCause::SafetyStop(m))),
    );
    all.extend(Axis::ALL.map(|a| S::Fault(FaultCause::EstimateOutsideEnvelope(a))));
    let mut codes: Vec<u16> = all.iter().map(|s| s.code()).collect();
    codes.sort_unstable();
    codes.dedup();
    assert_eq!(codes.len(), all.len());
    assert_eq!(S::Fault(FaultCause::EstimateOutsideEnvelope(Axis::Rz)).code(), 114);
}

/// The status texts `control/status` carries come from the core's `Display`: a fault's in the
/// cause's own words, a hold's and a limit's named.
#[test]
fn status_texts_name_the_cause() {
    use plyfollow_core::{Axis, FaultCause, HoldReason, Mode, SafetyMode, StatusCode};
    assert_eq!(
        StatusCode::Fault(FaultCause::RobotStateTimeout).to_string(),
        "fault: robot state is too old"
    );
    assert_eq!(
        StatusCode::Holding(HoldReason::LowConfidence(Axis::Ry)).to_string(),
        "holding: ensemble spread too large on ry"
    );
    assert_eq!(
        StatusCode::Fault(FaultCause::EstimateOutsideEnvelope(Axis::Z)).to_string(),
        "fault: estimate outside the envelope on z"
    );
    assert_eq!(
        StatusCode::Fault(FaultCause::SafetyStop(SafetyMode::SafeguardStop)).to_string(),
        "fault: robot's safety mode is safeguard stop (5)"
    );
    assert_eq!(
        StatusCode::DeadBand.to_string(),
        "following: every axis inside its dead band, commanding rest"
    );
    for (m, text) in [
        (Mode::Disabled, "disabled"),
        (Mode::Following, "following"),
        (Mode::Holding, "holding"),
        (Mode::Fault, "fault"),
    ] {
        assert_eq!(m.to_string(), text);
        // The words are the JSON's.
        assert_eq!(serde_json::to_string(&m).unwrap(), format!("\"{text}\""));
    }
}
