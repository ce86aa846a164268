//! Property tests: over arbitrary input sequences (estimates with NaN and infinities, random
//! arrival times, out-of-order and duplicated stamps, random robot states and operator
//! commands) and arbitrary valid limits, every tick's command is finite, within every speed
//! limit, changes no faster than the acceleration limits allow, decays to exactly zero in
//! Disabled and Fault, and is at rest within `hold_after + stop time (+ one tick)` of the last
//! fresh estimate. And the same inputs give bit-identical outputs. Half the runs have a random
//! workspace, half an arm model whose kinematic checks slow the command (the robot states then
//! carry joints whose forward kinematics is the pose, now and then joints off the pose).
#![allow(clippy::unwrap_used)]

use plyfollow_core::params::ACCELERATION_SHARE;
use plyfollow_core::{Aabb, KeepOut, KinematicParams, RobotModel, WorkspaceParams};
use plyfollow_core::{
    Controller, Deformation, Duration, Estimate, Event, FaultCause, FilterKind, HoldReason, Instant, Law, LinAng, Mode, Operator, Params,
    PerAxis, PoseVec, PredictiveParams, RobotState, StatusCode, TickOutput, Twist,
};
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{Config, FileFailurePersistence, TestRng, TestRunner};

/// Longest gap between two ticks in the generated sequences, µs.
const MAX_TICK_GAP_US: u64 = 20_000;

#[derive(Clone, Debug)]
enum Input {
    /// Advance the clock and tick.
    Tick {
        gap_us: u64,
    },
    /// An estimate captured `age_us` before now (negative: from the future).
    Estimate {
        age_us: i64,
        value: [f64; 5],
        spread: [f64; 5],
    },
    /// A robot state measured `age_us` before now.
    Robot {
        age_us: i64,
        pose: [f64; 6],
        running: bool,
        protective_stop: bool,
        emergency_stop: bool,
        /// Register 266's value (1 normal, 2 reduced, anything else a stop).
        safety_mode: u16,
        /// The robot executes the commands.
        /// The follower takes the blocks.
        follower_taking: bool,
        executing: bool,
        /// Joint angles; with an arm model, the pose is their forward kinematics unless
        /// `off_pose`.
        joints: [f64; 6],
        off_pose: bool,
    },
    Operator(Operator),
    /// The previous estimate and robot state handed in again, stamps and all.
    Duplicate,
}

fn special() -> impl Strategy<Value = f64> {
    prop_oneof![
        Just(f64::NAN),
        Just(f64::INFINITY),
        Just(f64::NEG_INFINITY),
        Just(1e300),
        Just(-1e300),
        Just(f64::MAX)
    ]
}

/// Mostly plausible values in `range`, sometimes a NaN, an infinity or a huge number.
fn value(range: std::ops::Range<f64>) -> impl Strategy<Value = f64> {
    prop_oneof![60 => range, 1 => special()]
}

fn deformation() -> impl Strategy<Value = [f64; 5]> {
    // Mostly inside the default envelope (reference ± 0.12 m, ± 22°), sometimes outside.
    let t = || prop_oneof![30 => -0.1..0.1f64, 1 => -0.3..0.3f64];
    let r = || prop_oneof![30 => -0.35..0.35f64, 1 => -1.0..1.0f64];
    (t(), t(), t(), r(), r()).prop_flat_map(|(x, y, z, ry, rz)| {
        let exact = [x, 0.6 + y, z, ry, rz];
        prop_oneof![40 => Just(exact), 1 => (0..5usize, special()).prop_map(move |(i, s)| { let mut v = exact; v[i] = s; v })]
    })
}

fn operator() -> impl Strategy<Value = Operator> {
    prop_oneof![
        8 => Just(Operator::Enable),
        1 => Just(Operator::Disable),
        1 => Just(Operator::Stop),
        4 => Just(Operator::Reset),
        1 => deformation().prop_map(|d| Operator::SetReference(Deformation::from_array(d))),
    ]
}

/// Mostly an arm near a regular pose (the flange down, in front of the base), now and then
/// anywhere, singularities and joint limits included.
fn joints() -> impl Strategy<Value = [f64; 6]> {
    let near = proptest::array::uniform6(-0.4..0.4f64).prop_map(|d| {
        let regular = [0.0, -1.9, 1.9, -1.57, -1.57, 0.0];
        core::array::from_fn(|i| regular[i] + d[i])
    });
    prop_oneof![6 => near, 1 => proptest::array::uniform6(-3.2..3.2f64)]
}

fn input() -> impl Strategy<Value = Input> {
    // Mostly below the default max_spread (1.5 cm, 2.5°), now and then anything.
    let spread = prop_oneof![20 => proptest::array::uniform5(0.0..0.015f64), 1 => proptest::array::uniform5(value(0.0..1.0))];
    let est_age = prop_oneof![20 => 20_000..150_000i64, 2 => 150_000..1_500_000i64, 1 => -20_000..0i64, 1 => Just(0i64)];
    let robot_age = prop_oneof![20 => 0..8_000i64, 1 => 8_000..300_000i64, 1 => -5_000..0i64];
    let pose = (
        value(0.2..0.7),
        value(-0.3..0.3),
        value(0.3..0.7),
        value(2.9..3.3),
        value(-0.3..0.3),
        value(-0.3..0.3),
    )
        .prop_map(|(a, b, c, d, e, f)| [a, b, c, d, e, f]);
    let robot = (
        robot_age,
        pose,
        proptest::bool::weighted(0.97),
        proptest::bool::weighted(0.01),
        proptest::bool::weighted(0.005),
        prop_oneof![200 => Just(1u16), 20 => Just(2u16), 1 => 0u16..=20, 1 => Just(5u16)],
        proptest::bool::weighted(0.99),
        proptest::bool::weighted(0.97),
        (joints(), proptest::bool::weighted(0.01)),
    )
        .prop_map(
            |(age_us, pose, running, protective_stop, emergency_stop, safety_mode, follower_taking, executing, (joints, off_pose))| {
                Input::Robot {
                    age_us,
                    pose,
                    running,
                    protective_stop,
                    emergency_stop,
                    safety_mode,
                    follower_taking,
                    executing,
                    joints,
                    off_pose,
                }
            },
        );
    prop_oneof![
        40 => (1..=MAX_TICK_GAP_US).prop_map(|gap_us| Input::Tick { gap_us }),
        1 => Just(Input::Tick { gap_us: 0 }),
        25 => robot,
        12 => (est_age, deformation(), spread).prop_map(|(age_us, value, spread)| Input::Estimate { age_us, value, spread }),
        3 => operator().prop_map(Input::Operator),
        2 => Just(Input::Duplicate),
    ]
}

/// The predictive law's tuning, anywhere valid (`fade_after_us` clamped to the hold age later).
fn predictive() -> impl Strategy<Value = PredictiveParams> {
    (
        (0.01..20.0f64, 0.01..40.0f64),
        (1e-4..0.05f64, 1e-4..0.1f64),
        (0.0..0.05f64, 0.0..0.1f64),
        prop_oneof![Just(1.0), 0.0..1.0f64],
        0..400_000u64,
    )
        .prop_map(|((al, aa), (ml, ma), (bl, ba), gain, fade)| PredictiveParams {
            acceleration_sigma: LinAng { linear: al, angular: aa },
            measurement_sigma: LinAng { linear: ml, angular: ma },
            feedforward_dead_band: PerAxis::split(bl, ba),
            feedforward_gain: gain,
            fade_after_us: Duration::from_micros(fade),
        })
}

/// Half the time no workspace; else an allowed box and up to two keep-out boxes across the
/// generated robot poses (x 0.2…0.7, y ±0.3, z 0.3…0.7 m), which they jump in and out of.
fn workspace() -> impl Strategy<Value = WorkspaceParams> {
    let zone = (
        proptest::array::uniform3(-0.3..0.3f64),
        proptest::array::uniform3(0.02..0.2f64),
        0.0..0.05f64,
    );
    let bounded = (
        proptest::array::uniform3(-0.2..0.2f64),
        proptest::array::uniform3(0.05..0.4f64),
        0.0..0.04f64,
        proptest::collection::vec(zone, 0..=2),
    )
        .prop_map(|(shift, half, margin, zones)| {
            let centre = [0.45, 0.0, 0.5];
            let mut w = WorkspaceParams {
                allowed: Aabb {
                    min: core::array::from_fn(|i| centre[i] + shift[i] - half[i]),
                    max: core::array::from_fn(|i| centre[i] + shift[i] + half[i]),
                },
                allowed_margin_m: margin,
                ..WorkspaceParams::default()
            };
            for (at, size, margin_m) in zones {
                let min: [f64; 3] = core::array::from_fn(|i| centre[i] + at[i]);
                w.keep_out
                    .push(KeepOut {
                        min,
                        max: core::array::from_fn(|i| min[i] + size[i]),
                        margin_m,
                    })
                    .unwrap();
            }
            w
        });
    prop_oneof![Just(WorkspaceParams::default()), bounded]
}

/// Half the time no arm model; else any model with thresholds and joint ranges anywhere valid.
fn kinematics() -> impl Strategy<Value = KinematicParams> {
    let checked = (
        proptest::sample::select(RobotModel::ALL.to_vec()),
        (1.0..30.0f64, 1.0..40.0f64),
        (0.5..3.2f64, 0.5..3.2f64),
        (0.0..0.2f64, 0.05..0.4f64),
        0.1..1.0f64,
    )
        .prop_map(|(model, (slow, span), (lo, hi), (margin, band), share)| KinematicParams {
            model: Some(model),
            slow_condition: slow,
            stop_condition: slow + span,
            joint_min_rad: [-lo; 6],
            joint_max_rad: [hi; 6],
            joint_margin_rad: margin,
            joint_slow_rad: margin + band,
            joint_speed_share: share,
            ..KinematicParams::default()
        })
        .prop_filter("the joint range must be wider than twice the slow band", |k| {
            k.joint_max_rad[0] - k.joint_min_rad[0] > 2.0 * k.joint_slow_rad
        });
    prop_oneof![Just(KinematicParams::default()), checked]
}

/// Valid parameters for `law` with arbitrary limits, gains, filters, watchdogs, offsets,
/// predictive tuning, workspaces and kinematic checks.
fn params(law: Law) -> impl Strategy<Value = Params> {
    let limits = (
        0.02..1.0f64,
        proptest::array::uniform3(0.02..1.0f64),
        0.05..2.0f64,
        proptest::array::uniform3(0.05..2.0f64),
        0.05..5.0f64,
        0.1..10.0f64,
    );
    let filter = prop_oneof![Just(FilterKind::None), Just(FilterKind::FirstOrder), Just(FilterKind::Butterworth2)];
    let watchdog = (20_000..400_000u64, 0..1_000_000u64, 10_000..200_000u64);
    let offset = (proptest::array::uniform3(-0.2..0.2f64), proptest::array::uniform3(-3.2..3.2f64));
    (
        (limits, workspace(), kinematics()),
        filter,
        0.5..30.0f64,
        watchdog,
        any::<bool>(),
        offset,
        0.0..5.0f64,
        0.0..0.05f64,
        predictive(),
    )
        .prop_map(
            move |((l, workspace, kinematics), kind, cutoff_hz, (hold, extra, robot), compensate, (t, rv), gain, band, pr)| {
                let mut p = Params {
                    law,
                    predictive: pr,
                    workspace,
                    kinematics,
                    ..Params::default()
                };
                p.predictive.fade_after_us.micros = pr.fade_after_us.micros.min(hold);
                (p.limits.linear_speed, p.limits.linear_speed_per_axis, p.limits.angular_speed) = (l.0, l.1, l.2);
                (
                    p.limits.angular_speed_per_axis,
                    p.limits.linear_acceleration,
                    p.limits.angular_acceleration,
                ) = (l.3, l.4, l.5);
                // Limits above 0.25 m/s are drawn too: the properties hold at any admissible limit.
                p.limits.acknowledge_above_reduced_speed = true;
                p.filter.kind = kind;
                p.filter.cutoff_hz = cutoff_hz;
                p.watchdog.hold_after_us = Duration::from_micros(hold);
                p.watchdog.fault_after_us = Duration::from_micros(hold + extra);
                p.watchdog.robot_state_timeout_us = Duration::from_micros(robot);
                // The predictive law tracks the person from the flange poses at capture: it needs
                // the compensation's history.
                p.latency_compensation = compensate || law == Law::Predictive;
                p.flange_to_r = PoseVec {
                    translation: t,
                    rotation_vector: rv,
                };
                p.gains = PerAxis::split(gain, gain);
                p.dead_band = PerAxis::split(band, band * 2.0);
                p.validate().unwrap();
                p
            },
        )
}

fn scenario(law: Law) -> impl Strategy<Value = (Params, Vec<Input>)> {
    (params(law), proptest::collection::vec(input(), 1..800))
}

/// What one run did, to show the properties were not checked vacuously.
#[derive(Default, Debug)]
struct Coverage {
    ticks: usize,
    moving_ticks: usize,
    speed_limited: usize,
    accel_limited: usize,
    faults: usize,
    immediate_stops: usize,
    /// Ticks decelerating because the estimates went stale.
    stale_stops: usize,
    /// Ticks with a non-zero feedforward (predictive law).
    feedforward_ticks: usize,
    /// Ticks a workspace boundary bounded.
    boundary_ticks: usize,
    /// Ticks the kinematic checks slowed.
    kinematic_ticks: usize,
}

fn offset(now: Instant, age_us: i64) -> Instant {
    Instant::from_micros((now.micros as i64 - age_us).max(0) as u64)
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Hands an estimate in, keeping the newest capture instant the controller could call fresh.
fn feed_estimate(c: &mut Controller, newest_capture: &mut Option<Instant>, now: Instant, e: Estimate) {
    if e.captured <= now {
        *newest_capture = (*newest_capture).max(Some(e.captured));
    }
    c.handle_estimate(now, e);
}

/// Hands a robot state in, keeping (by the same ordering rule as the controller) whether the
/// newest state it can have taken says the robot has stopped itself.
fn feed_robot(c: &mut Controller, robot: &mut Option<(Instant, bool)>, now: Instant, s: RobotState) {
    if s.measured <= now && robot.is_none_or(|(t, _)| s.measured > t) {
        *robot = Some((
            s.measured,
            s.emergency_stop || s.protective_stop || !s.running || !s.safety_mode.allows_motion() || !s.follower_taking || !s.executing,
        ));
    }
    c.handle_robot_state(now, s);
}

/// Drives a controller through the inputs, checking every property on every tick. Returns the
/// outputs and events (for the determinism test) and what was exercised.
fn check(p: &Params, inputs: &[Input]) -> Result<(Vec<TickOutput>, Vec<Event>, Coverage), TestCaseError> {
    const TOL: f64 = 1e-9;
    let l = p.limits;
    let stop_s = p.stop_time_s();
    let mut c = Controller::new(*p).unwrap();
    let mut now = Instant::from_secs(100);
    let mut prev_tick: Option<Instant> = None;
    let mut prev_cmd = Twist::ZERO;
    // The newest capture instant of any estimate handed in with a stamp not in the future:
    // no estimate the controller could consider fresh is newer.
    let mut newest_capture: Option<Instant> = None;
    // Flags of the newest robot state the controller can have taken (same ordering rule).
    let mut robot: Option<(Instant, bool)> = None;
    // The tick before the current run of Disabled/Fault ticks.
    let mut inactive_from: Option<Instant> = None;
    let (mut outs, mut events, mut cov) = (Vec::new(), Vec::new(), Coverage::default());
    let (mut last_estimate, mut last_robot): (Option<Estimate>, Option<RobotState>) = (None, None);

    for input in inputs {
        match input {
            Input::Tick { gap_us } => now = Instant::from_micros(now.micros + gap_us),
            Input::Estimate { age_us, value, spread } => {
                let e = Estimate {
                    captured: offset(now, *age_us),
                    value: Deformation::from_array(*value),
                    spread: PerAxis::from_array(*spread),
                };
                last_estimate = Some(e);
                feed_estimate(&mut c, &mut newest_capture, now, e);
                continue;
            }
            Input::Robot {
                age_us,
                pose,
                running,
                protective_stop,
                emergency_stop,
                safety_mode,
                follower_taking,
                executing,
                joints,
                off_pose,
            } => {
                let generated = PoseVec {
                    translation: [pose[0], pose[1], pose[2]],
                    rotation_vector: [pose[3], pose[4], pose[5]],
                };
                let flange = match p.kinematics.model {
                    Some(m) if !*off_pose => PoseVec::from_isometry(&m.dh().forward(joints)),
                    _ => generated,
                };
                let s = RobotState {
                    measured: offset(now, *age_us),
                    flange,
                    running: *running,
                    protective_stop: *protective_stop,
                    emergency_stop: *emergency_stop,
                    safety_mode: plyfollow_core::SafetyMode::from_code(*safety_mode),
                    follower_taking: *follower_taking,
                    executing: *executing,
                    joints: Some(*joints),
                };
                last_robot = Some(s);
                feed_robot(&mut c, &mut robot, now, s);
                continue;
            }
            Input::Duplicate => {
                // Same stamps as before: taken only if they were in the future then and are
                // newer than anything taken since.
                if let Some(e) = last_estimate {
                    feed_estimate(&mut c, &mut newest_capture, now, e);
                }
                if let Some(r) = last_robot {
                    feed_robot(&mut c, &mut robot, now, r);
                }
                continue;
            }
            Input::Operator(op) => {
                c.handle_operator(now, *op);
                continue;
            }
        }

        let out = c.handle_tick(now);
        while let Some(e) = c.poll_event() {
            if matches!(e, Event::FaultLatched { .. }) {
                cov.faults += 1;
            }
            events.push(e);
        }
        let cmd = out.command;
        let dt = prev_tick.map_or(0.0, |t| now.saturating_duration_since(t).as_secs_f64());
        cov.ticks += 1;

        // 1. Finite.
        prop_assert!(cmd.is_finite(), "non-finite command {cmd:?}");
        // 2. Speed limits, per axis and as norms.
        prop_assert!(
            norm(&cmd.linear) <= l.linear_speed * (1.0 + TOL),
            "linear speed {} > {}",
            norm(&cmd.linear),
            l.linear_speed
        );
        prop_assert!(
            norm(&cmd.angular) <= l.angular_speed * (1.0 + TOL),
            "angular speed {} > {}",
            norm(&cmd.angular),
            l.angular_speed
        );
        for i in 0..3 {
            prop_assert!(
                cmd.linear[i].abs() <= l.linear_speed_per_axis[i] * (1.0 + TOL),
                "v[{i}] = {}",
                cmd.linear[i]
            );
            prop_assert!(
                cmd.angular[i].abs() <= l.angular_speed_per_axis[i] * (1.0 + TOL),
                "w[{i}] = {}",
                cmd.angular[i]
            );
        }
        // 3. Acceleration limits on every change, stops included, unless the robot has
        //    already stopped by itself; then the command is zero at once. The core keeps
        //    ACCELERATION_SHARE of them (the slack the bridge's guard needs to write every
        //    command in time), so that is what is checked.
        let halted = robot.is_some_and(|(_, h)| h);
        if halted {
            prop_assert!(cmd.is_zero(), "robot reports a stop but the command is {cmd:?}");
            cov.immediate_stops += usize::from(!prev_cmd.is_zero());
        } else {
            let dl = norm(&core::array::from_fn(|i| cmd.linear[i] - prev_cmd.linear[i]));
            let da = norm(&core::array::from_fn(|i| cmd.angular[i] - prev_cmd.angular[i]));
            prop_assert!(
                dl <= ACCELERATION_SHARE * l.linear_acceleration * dt * (1.0 + TOL) + 1e-15,
                "linear change {dl} in {dt} s"
            );
            prop_assert!(
                da <= ACCELERATION_SHARE * l.angular_acceleration * dt * (1.0 + TOL) + 1e-15,
                "angular change {da} in {dt} s"
            );
        }
        // 4. Disabled and Fault: the command only shrinks, and is exactly zero once a full stop
        //    time has passed since the tick before they began (plus one tick).
        if matches!(out.mode, Mode::Disabled | Mode::Fault) {
            let from = *inactive_from.get_or_insert(prev_tick.unwrap_or(now));
            prop_assert!(
                norm(&cmd.linear) <= norm(&prev_cmd.linear) * (1.0 + TOL),
                "speed grew in {:?}",
                out.mode
            );
            prop_assert!(
                norm(&cmd.angular) <= norm(&prev_cmd.angular) * (1.0 + TOL),
                "angular speed grew in {:?}",
                out.mode
            );
            if now.saturating_duration_since(from).as_secs_f64() >= stop_s + MAX_TICK_GAP_US as f64 * 1e-6 {
                prop_assert!(
                    cmd.is_zero(),
                    "{:?} for {:?} but still commanding {cmd:?}",
                    out.mode,
                    now.saturating_duration_since(from)
                );
            }
        } else {
            inactive_from = None;
        }
        // 5. At rest within hold_after + stop time (+ one tick) of the last fresh estimate.
        let deadline = match newest_capture {
            None => Some(0.0),
            Some(t) => {
                let since = now.saturating_duration_since(t).as_secs_f64();
                let limit = p.watchdog.hold_after_us.as_secs_f64() + stop_s + MAX_TICK_GAP_US as f64 * 1e-6;
                (since > limit).then_some(since)
            }
        };
        if deadline.is_some() {
            prop_assert!(
                cmd.is_zero(),
                "no fresh estimate for {deadline:?} s but commanding {cmd:?} ({:?})",
                out.status
            );
        }
        let stale = matches!(
            out.status,
            StatusCode::Holding(HoldReason::StaleEstimate) | StatusCode::Fault(FaultCause::EstimateTimeout)
        );
        cov.stale_stops += usize::from(stale && !prev_cmd.is_zero());
        if out.mode == Mode::Following {
            prop_assert!(
                matches!(out.status.code(), 0..=3 | 30..=45 | 50..=52 | 60..=65 | 70..=75),
                "status {:?} in Following",
                out.status
            );
        }

        cov.moving_ticks += usize::from(!cmd.is_zero());
        cov.feedforward_ticks += usize::from(out.feedforward.to_array().iter().any(|v| *v != 0.0));
        if p.law == Law::Proportional || out.mode != Mode::Following {
            prop_assert!(
                out.feedforward == PerAxis::default(),
                "feedforward {:?} in {:?}",
                out.feedforward,
                out.mode
            );
        }
        cov.speed_limited += usize::from(out.limits.speed);
        cov.accel_limited += usize::from(out.limits.acceleration);
        cov.boundary_ticks += usize::from(out.limits.boundary.is_some());
        cov.kinematic_ticks += usize::from(out.limits.kinematic.is_some());
        prev_cmd = cmd;
        prev_tick = Some(now);
        outs.push(out);
    }
    Ok((outs, events, cov))
}

/// A well-behaved cell that follows a person far from the reference (so the robot moves at its
/// limits), until the estimates stop at a random instant; then only robot states and ticks,
/// for longer than the bound.
/// The person also sways (±15 mm, ±0.03 rad at about 2 Hz), so the predictive law tracks a
/// moving grasp and feeds it forward.
fn moving_then_silent(law: Law) -> impl Strategy<Value = (Params, Vec<Input>)> {
    let direction = proptest::array::uniform5(-1.0..1.0f64);
    let gaps = proptest::collection::vec((2_000..=MAX_TICK_GAP_US, 0..150_000i64), 64);
    (params(law), direction, 20..400usize, gaps).prop_map(|(mut p, dir, follow_ticks, gaps)| {
        // Well past any dead band, inside the envelope: the robot moves as fast as allowed.
        let dir = dir.map(|d| d.signum() * (0.6 + 0.4 * d.abs()));
        let value = [0.1 * dir[0], 0.6 + 0.1 * dir[1], 0.1 * dir[2], 0.3 * dir[3], 0.3 * dir[4]];
        p.max_spread = PerAxis::split(1.0, 1.0);
        // No workspace: it could bound every direction this one robot pose wants to move in, and
        // the robot must move before the camera goes silent (the governor only ever slows it).
        p.workspace = WorkspaceParams::default();
        // No kinematic checks either: they might stop the arm at this pose for good.
        p.kinematics = KinematicParams::default();
        // No dead band: the robot could catch up with the last estimates and rest inside it
        // before they go stale, and the watchdog would have nothing to stop.
        p.dead_band = PerAxis::default();
        // A healthy cell: robot states and estimates arrive well within their watchdogs.
        let w = &mut p.watchdog;
        w.robot_state_timeout_us.micros = w.robot_state_timeout_us.micros.max(2 * MAX_TICK_GAP_US);
        w.hold_after_us.micros = w.hold_after_us.micros.max(3 * MAX_TICK_GAP_US);
        w.fault_after_us.micros = w.fault_after_us.micros.max(w.hold_after_us.micros);
        let max_age = (w.hold_after_us.micros - 2 * MAX_TICK_GAP_US) as i64;
        let silent_us = w.hold_after_us.micros + (p.stop_time_s() * 1e6) as u64 + 3 * MAX_TICK_GAP_US;

        let robot = Input::Robot {
            age_us: 0,
            pose: [0.4, 0.0, 0.5, 3.1, 0.0, 0.0],
            running: true,
            protective_stop: false,
            emergency_stop: false,
            safety_mode: 1,
            follower_taking: true,
            executing: true,
            joints: [0.0; 6],
            off_pose: false,
        };
        let mut v = vec![robot.clone(), Input::Operator(Operator::Enable)];
        let mut silent_for = 0;
        for (i, &(gap_us, est_age)) in gaps.iter().cycle().enumerate() {
            v.push(Input::Tick { gap_us });
            v.push(robot.clone());
            if i < follow_ticks {
                let sway = (i as f64 * 0.15).sin();
                let k = [0.015, 0.015, 0.015, 0.03, 0.03];
                v.push(Input::Estimate {
                    age_us: est_age % max_age,
                    value: core::array::from_fn(|j| value[j] + k[j] * sway),
                    spread: [0.0; 5],
                });
            } else if silent_for > silent_us {
                break;
            } else {
                silent_for += gap_us;
            }
        }
        (p, v)
    })
}

/// The properties, for one law.
macro_rules! properties {
    ($law:ident, $silent:ident, $safe:ident, $same:ident) => {
        proptest! {
            #![proptest_config(Config {
                cases: 768,
                failure_persistence: Some(Box::new(FileFailurePersistence::Direct("tests/properties.proptest-regressions"))),
                ..Config::default()
            })]

            #[test]
            fn $silent((p, inputs) in moving_then_silent(Law::$law)) {
                let (outs, events, cov) = check(&p, &inputs)?;
                // The scenario is not vacuous: the robot did move, and was stopped by the watchdog.
                prop_assert!(cov.moving_ticks > 0 && cov.stale_stops > 0, "{cov:?} {:?}", &events[..events.len().min(6)]);
                prop_assert!(outs.last().unwrap().command.is_zero());
            }

            #[test]
            fn $safe((p, inputs) in scenario(Law::$law)) {
                check(&p, &inputs)?;
            }

            #[test]
            fn $same((p, inputs) in scenario(Law::$law)) {
                let (a, ea, _) = check(&p, &inputs)?;
                let (b, eb, _) = check(&p, &inputs)?;
                prop_assert_eq!(a.len(), b.len());
                for (x, y) in a.iter().zip(&b) {
                    let bits = |t: &TickOutput| t.command.to_array().map(f64::to_bits);
                    prop_assert_eq!(bits(x), bits(y));
                    prop_assert_eq!((x.mode, x.status, x.limits, x.estimate_age), (y.mode, y.status, y.limits, y.estimate_age));
                    let dbits = |t: &TickOutput| t.deformation.map(|d| d.to_array().map(f64::to_bits));
                    prop_assert_eq!(dbits(x), dbits(y));
                    prop_assert_eq!(x.feedforward.to_array().map(f64::to_bits), y.feedforward.to_array().map(f64::to_bits));
                    prop_assert_eq!(x.condition.map(f64::to_bits), y.condition.map(f64::to_bits));
                }
                prop_assert_eq!(format!("{ea:?}"), format!("{eb:?}"));
            }
        }
    };
}

properties!(
    Proportional,
    a_silent_camera_brings_the_robot_to_rest_in_bounded_time,
    every_tick_is_safe,
    same_inputs_give_bit_identical_outputs
);
properties!(
    Predictive,
    a_silent_camera_brings_the_robot_to_rest_in_bounded_time_predictive,
    every_tick_is_safe_predictive,
    same_inputs_give_bit_identical_outputs_predictive
);

/// The generated scenarios really exercise what the properties are about: motion, both
/// limits, faults, immediate stops and stops after the estimates end.
fn exercised(law: Law, strategy: impl Strategy<Value = (Params, Vec<Input>)>) -> Coverage {
    let mut runner = TestRunner::new_with_rng(
        Config::default(),
        TestRng::deterministic_rng(proptest::test_runner::RngAlgorithm::ChaCha),
    );
    let mut total = Coverage::default();
    for _ in 0..300 {
        let (p, inputs) = strategy.new_tree(&mut runner).unwrap().current();
        assert_eq!(p.law, law);
        let (_, _, c) = check(&p, &inputs).unwrap();
        total.ticks += c.ticks;
        total.moving_ticks += c.moving_ticks;
        total.speed_limited += c.speed_limited;
        total.accel_limited += c.accel_limited;
        total.faults += c.faults;
        total.immediate_stops += c.immediate_stops;
        total.stale_stops += c.stale_stops;
        total.feedforward_ticks += c.feedforward_ticks;
        total.boundary_ticks += c.boundary_ticks;
        total.kinematic_ticks += c.kinematic_ticks;
    }
    total
}

#[test]
fn the_generator_exercises_the_interesting_cases() {
    for law in [Law::Proportional, Law::Predictive] {
        let total = exercised(law, scenario(law));
        eprintln!("{law:?}: {total:?}");
        check_coverage(&total);
        if law == Law::Predictive {
            assert!(
                total.feedforward_ticks * 20 > total.moving_ticks,
                "feedforward rarely active: {total:?}"
            );
        }
    }
    let silent = exercised(Law::Predictive, moving_then_silent(Law::Predictive));
    eprintln!("predictive, moving then silent: {silent:?}");
    assert!(
        silent.feedforward_ticks * 4 > silent.moving_ticks,
        "the sway is not fed forward: {silent:?}"
    );
}

fn check_coverage(total: &Coverage) {
    assert!(total.moving_ticks * 20 > total.ticks, "too few moving ticks: {total:?}");
    assert!(total.speed_limited > 100 && total.accel_limited > 100, "{total:?}");
    assert!(total.boundary_ticks > 100, "workspace boundaries rarely bound: {total:?}");
    assert!(total.kinematic_ticks > 100, "the kinematic checks rarely slow: {total:?}");
    assert!(
        total.faults > 100 && total.immediate_stops > 5 && total.stale_stops > 5,
        "{total:?}"
    );
}
