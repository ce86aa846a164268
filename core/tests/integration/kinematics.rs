//! The arm's kinematics: the DH parameters against UR's ROS description (an implementation we
//! did not write), the Jacobian against the derivative of forward kinematics, the singularity
//! factors against the Jacobian's determinant; the scaling's properties (never enlarged, never
//! turned, the joint speeds kept, motion away from a singularity or a limit never slowed); the
//! joint state's plausibility fault; and a person leading the arm towards a wrist singularity.
#![allow(clippy::unwrap_used)]

use core::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};
use plyfollow_core::kinematics::{Dh, KinematicLimit, KinematicParams, Kinematics, RobotModel, Singularity, condition_number};
use plyfollow_core::{Controller, Deformation, FaultCause, Instant, Law, LimitParams, Mode, Operator, Params, StatusCode, Twist};
use proptest::prelude::*;

use crate::common::{Rng, World, flange_to_r, min_jerk};

/// The joint origins of `config/<model>/default_kinematics.yaml` in UniversalRobots'
/// `Universal_Robots_ROS2_Description` (its commit 2221ec0f): `[x, y, z, roll, pitch,
/// yaw]` for the shoulder, upper arm, forearm, wrist 1, wrist 2 and wrist 3 joints.
const ROS_JOINT_ORIGINS: [(RobotModel, [[f64; 6]; 6]); 8] = [
    (RobotModel::Ur3e, origins(0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921)),
    (RobotModel::Ur5e, origins(0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996)),
    (RobotModel::Ur10e, origins(0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655)),
    (RobotModel::Ur16e, origins(0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655)),
    (RobotModel::Ur20, origins(0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543)),
    (RobotModel::Ur30, origins(0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543)),
    (RobotModel::Ur5, origins(0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823)),
    (RobotModel::Ur10, origins(0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922)),
];

/// The yaml's layout, the same for every model: the numbers are where the file puts them
/// (`shoulder.z`, `forearm.x`, `wrist_1.x`, `wrist_1.z`, `wrist_2.y` negated, `wrist_3.y`; the
/// UR5e's `0.09959999999999999` written 0.0996); the rolls, pitches and yaws are the file's
/// (`ROLL` is its `1.570796327`), and its ~2e-11 m wrist z offsets are left out.
/// The file's rounded π/2.
#[allow(clippy::approx_constant)]
const ROLL: f64 = 1.570796327;

const fn origins(shoulder_z: f64, forearm_x: f64, wrist1_x: f64, wrist1_z: f64, wrist2_y: f64, wrist3_y: f64) -> [[f64; 6]; 6] {
    [
        [0.0, 0.0, shoulder_z, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, ROLL, 0.0, 0.0],
        [forearm_x, 0.0, 0.0, 0.0, 0.0, 0.0],
        [wrist1_x, 0.0, wrist1_z, 0.0, 0.0, 0.0],
        [0.0, -wrist2_y, 0.0, ROLL, 0.0, 0.0],
        [0.0, wrist3_y, 0.0, 1.570796326589793, PI, PI],
    ]
}

fn rpy(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    // URDF: fixed axes x, y, z, i.e. Rz(yaw)·Ry(pitch)·Rx(roll).
    UnitQuaternion::from_euler_angles(roll, pitch, yaw)
}

/// tool0 in UR's base frame by the URDF's chain: `base_link_inertia` (the controller's base,
/// like `base`: π about z from `base_link`), each joint's origin then its rotation about z, then
/// `wrist_3_link → flange` (rpy 0, −π/2, −π/2) and `flange → tool0` (rpy π/2, 0, π/2).
fn urdf_tool0(o: &[[f64; 6]; 6], q: &[f64; 6]) -> Isometry3<f64> {
    let mut t = Isometry3::identity();
    for (j, qj) in o.iter().zip(q) {
        t = t * Isometry3::from_parts(Translation3::new(j[0], j[1], j[2]), rpy(j[3], j[4], j[5])) * Isometry3::rotation(Vector3::z() * *qj);
    }
    t * Isometry3::rotation(rpy(0.0, -FRAC_PI_2, -FRAC_PI_2).scaled_axis())
        * Isometry3::rotation(rpy(FRAC_PI_2, 0.0, FRAC_PI_2).scaled_axis())
}

fn random_q(rng: &mut Rng) -> [f64; 6] {
    core::array::from_fn(|_| (rng.next_f64() * 2.0 - 1.0) * PI)
}

#[test]
fn the_dh_parameters_give_the_ros_descriptions_tool0_for_every_model() {
    let mut rng = Rng(7);
    for (model, o) in ROS_JOINT_ORIGINS {
        let dh = model.dh();
        for _ in 0..200 {
            let q = random_q(&mut rng);
            let (a, b) = (dh.forward(&q), urdf_tool0(&o, &q));
            let dp = (a.translation.vector - b.translation.vector).norm();
            let dr = a.rotation.angle_to(&b.rotation);
            assert!(dp < 1e-6 && dr < 1e-6, "{model} at {q:?}: {dp} m, {dr} rad");
        }
    }
}

#[test]
fn the_jacobian_is_the_derivative_of_forward_kinematics() {
    let mut rng = Rng(11);
    let h = 1e-6;
    for model in RobotModel::ALL {
        let dh = model.dh();
        for _ in 0..50 {
            let q = random_q(&mut rng);
            let j = dh.jacobian(&q);
            let f0 = dh.forward(&q);
            for i in 0..6 {
                let mut qh = q;
                qh[i] += h;
                let f1 = dh.forward(&qh);
                let v = (f1.translation.vector - f0.translation.vector) / h;
                let w = (f1.rotation * f0.rotation.inverse()).scaled_axis() / h;
                let col = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
                let err = (col - j.column(i)).norm();
                assert!(err < 1e-5, "{model} joint {i} at {q:?}: {err}");
            }
        }
    }
}

#[test]
fn the_singularity_factors_are_the_factors_of_the_determinant() {
    let mut rng = Rng(13);
    for model in RobotModel::ALL {
        let dh = model.dh();
        let reach = dh.a[1].abs() + dh.a[2].abs() + dh.d[4].abs();
        for _ in 0..200 {
            let q = random_q(&mut rng);
            let det = dh.jacobian(&q).determinant().abs();
            let [w, e, s] = dh.singularity_factors(&q);
            let product = (dh.a[1] * dh.a[2]).abs() * w * e * s * reach;
            assert!((det - product).abs() < 1e-9, "{model} at {q:?}: det {det}, factors {product}");
        }
    }
}

fn ur5e_params() -> KinematicParams {
    KinematicParams {
        model: Some(RobotModel::Ur5e),
        ..KinematicParams::default()
    }
}

/// A UR5e pose with the flange pointing down, 40 cm in front of the base.
const DOWN: [f64; 6] = [0.0, -1.9, 1.9, -1.57, -1.57, 0.0];

/// The condition number of the UR5e's Jacobian as wrist 2 nears its singularity from
/// [`DOWN`] (printed for the README's table of thresholds).
#[test]
fn the_condition_number_rises_steadily_towards_the_wrist_singularity() {
    let dh = RobotModel::Ur5e.dh();
    {
        let joint = 4;
        let mut last = 0.0;
        let mut row = String::new();
        for deg in [90.0, 60.0, 45.0, 30.0, 25.0, 20.0, 15.0, 10.0, 5.0, 2.0, 1.0] {
            let mut q = DOWN;
            q[joint] = -f64::to_radians(deg);
            let k = condition_number(&dh.jacobian(&q));
            row += &format!(" {deg}°: {k:.1}");
            assert!(k > last, "joint {joint} at {deg}°: {k} after {last}");
            last = k;
        }
        eprintln!("joint {}:{row}", joint + 1);
    }
}

#[test]
fn the_condition_number_grows_without_bound_at_each_singularity() {
    let dh = RobotModel::Ur5e.dh();
    let cond = |q: &[f64; 6]| condition_number(&dh.jacobian(q));
    assert!(cond(&DOWN) < 17.0, "{}", cond(&DOWN));
    for (joint, kind) in [(4, Singularity::Wrist), (2, Singularity::Elbow)] {
        let mut q = DOWN;
        q[joint] = 1e-4;
        assert!(cond(&q) > 1e3, "{kind:?}: {}", cond(&q));
        assert_eq!(dh.nearest_singularity(&q), kind);
    }
    // The shoulder: the wrist over the base's axis.
    let mut q = DOWN;
    let (a2, a3, d5) = (dh.a[1], dh.a[2], dh.d[4]);
    let f = |q2: f64| a2 * q2.cos() + a3 * (q2 + q[2]).cos() + d5 * (q2 + q[2] + q[3]).sin();
    let start = (0..100)
        .map(|i| -PI + i as f64 * PI / 100.0)
        .find(|&x| f(x) * f(x + PI / 100.0) < 0.0)
        .unwrap();
    let (mut lo, mut hi) = (start, start + PI / 100.0);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if f(lo) * f(mid) <= 0.0 { hi = mid } else { lo = mid }
    }
    q[1] = lo;
    assert!(cond(&q) > 1e3, "shoulder: {}", cond(&q));
    assert_eq!(dh.nearest_singularity(&q), Singularity::Shoulder);
}

/// The joint speeds of `twist` at `q`.
fn joint_speeds(dh: &Dh, q: &[f64; 6], twist: &Twist) -> Vector6<f64> {
    dh.jacobian(q).lu().solve(&Vector6::from(twist.to_array())).unwrap()
}

fn model() -> impl Strategy<Value = RobotModel> {
    proptest::sample::select(RobotModel::ALL.to_vec())
}

fn any_q() -> impl Strategy<Value = [f64; 6]> {
    proptest::array::uniform6(-6.2..6.2f64)
}

fn any_twist() -> impl Strategy<Value = Twist> {
    (proptest::array::uniform3(-0.3..0.3f64), proptest::array::uniform3(-0.6..0.6f64))
        .prop_map(|(linear, angular)| Twist { linear, angular })
}

fn scaled_twist_is(desired: &Twist, factor: f64, got: &Twist) -> bool {
    desired
        .to_array()
        .iter()
        .zip(got.to_array())
        .all(|(d, g)| (d * factor - g).abs() <= 1e-12)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// The scaled twist is the desired one times a factor in [0, 1] (never enlarged, never
    /// turned), within every joint's speed share, and a factor below 1 names its reason.
    #[test]
    fn the_scaling_only_shrinks_and_keeps_the_joint_speeds(model in model(), q in any_q(), desired in any_twist(), share in 0.1..1.0f64) {
        let p = KinematicParams { model: Some(model), joint_speed_share: share, ..KinematicParams::default() };
        let k = Kinematics::new(&p, &LimitParams::default(), 0.008).unwrap();
        let s = k.scale(&q, &desired);
        prop_assert!((0.0..=1.0).contains(&s.factor), "{s:?}");
        prop_assert!(scaled_twist_is(&desired, s.factor, &s.twist), "{s:?}");
        prop_assert_eq!(s.factor < 1.0, s.limit.is_some());
        if s.factor > 0.0 {
            let qd = joint_speeds(k.dh(), &q, &s.twist);
            let limits = model.max_joint_speeds();
            for i in 0..6 {
                prop_assert!(qd[i].abs() <= share * limits[i] * (1.0 + 1e-9), "joint {i}: {} rad/s", qd[i]);
            }
        }
    }

    /// Motion that lowers the condition number, moves no joint towards a limit it is near and
    /// is slow enough for every joint is never slowed, however near the singularity.
    #[test]
    fn motion_away_from_a_singularity_is_never_slowed(q in proptest::array::uniform6(-2.5..2.5f64), desired in any_twist()) {
        let k = Kinematics::new(&ur5e_params(), &LimitParams::default(), 0.008).unwrap();
        let qd = joint_speeds(k.dh(), &q, &desired);
        let n = qd.norm();
        let ahead: [f64; 6] = core::array::from_fn(|i| q[i] + 1e-3 * qd[i] / n);
        let away = condition_number(&k.dh().jacobian(&ahead)) <= condition_number(&k.dh().jacobian(&q));
        let slow_enough = qd.iter().all(|v| v.abs() <= 0.8 * PI);
        if !(away && slow_enough) {
            return Ok(());
        }
        let s = k.scale(&q, &desired);
        prop_assert_eq!(s.factor, 1.0, "{:?}", s);
    }
}

#[test]
fn a_joint_slows_towards_its_limit_and_leaves_it_freely() {
    let k = Kinematics::new(&ur5e_params(), &LimitParams::default(), 0.008).unwrap();
    let dh = k.dh();
    // A base rotation: the twist that turns joint 1 alone at 0.1 rad/s.
    let base_turn = |q: &[f64; 6], speed: f64| {
        let t = dh.jacobian(q) * Vector6::new(speed, 0.0, 0.0, 0.0, 0.0, 0.0);
        Twist {
            linear: [t[0], t[1], t[2]],
            angular: [t[3], t[4], t[5]],
        }
    };
    let max = 2.0 * PI;
    for (room, want) in [(0.5, 1.0), (0.2, 0.5), (0.15, 0.25), (0.1, 0.0), (0.05, 0.0)] {
        let mut q = DOWN;
        q[0] = max - room;
        let s = k.scale(&q, &base_turn(&q, 0.1));
        assert!((s.factor - want).abs() < 1e-6, "{room} rad from the limit: {s:?}");
        if want < 1.0 {
            assert_eq!(s.limit, Some(KinematicLimit::JointLimit(0)));
        }
        assert_eq!(k.scale(&q, &base_turn(&q, -0.1)).factor, 1.0, "away from the limit");
    }
}

fn controller(model: RobotModel) -> Controller {
    Controller::new(Params {
        flange_to_r: flange_to_r(),
        kinematics: KinematicParams {
            model: Some(model),
            ..KinematicParams::default()
        },
        ..Params::default()
    })
    .unwrap()
}

#[test]
fn a_joint_state_off_the_pose_or_missing_is_a_fault() {
    let mut w = World::with_arm(controller(RobotModel::Ur5e), RobotModel::Ur5e.dh(), DOWN);
    w.enable();
    assert_eq!(w.ctl.mode(), Mode::Holding);
    // The joints 3 cm away from the pose (beyond the 2 cm tolerance).
    w.now = Instant::from_micros(w.now.micros + 8_000);
    let mut s = w.state();
    s.flange.translation[0] += 0.03;
    w.ctl.handle_robot_state(w.now, s);
    assert_eq!(w.ctl.fault(), Some(FaultCause::JointStateInvalid));
    assert_eq!(w.ctl.handle_tick(w.now).status.code(), 116);
    // Back on the pose: the fault resets.
    w.now = Instant::from_micros(w.now.micros + 8_000);
    w.ctl.handle_robot_state(w.now, w.state());
    w.ctl.handle_operator(w.now, Operator::Reset);
    assert_eq!(w.ctl.mode(), Mode::Disabled);
    // No joints at all: enabling is refused.
    w.now = Instant::from_micros(w.now.micros + 8_000);
    w.ctl
        .handle_robot_state(w.now, plyfollow_core::RobotState { joints: None, ..w.state() });
    w.ctl.handle_operator(w.now, Operator::Enable);
    assert_eq!(w.ctl.mode(), Mode::Disabled);
    // A wrong model: the UR5e's joints read as a UR10e's are 40 cm off.
    let mut w = World::with_arm(controller(RobotModel::Ur10e), RobotModel::Ur5e.dh(), DOWN);
    w.enable();
    assert_eq!(w.ctl.mode(), Mode::Disabled);
}

/// A person turns the ply about R's y, which leads wrist 2 towards θ5 = 0; the arm slows from
/// a condition number of 17 and stops before 30 without the twist the singularity would need,
/// then follows the person back.
fn led_towards_a_wrist_singularity(law: Law) {
    let mut ctl = controller(RobotModel::Ur5e);
    let mut p = *ctl.params();
    p.law = law;
    ctl = Controller::new(p).unwrap();
    // Wrist 2 at −40° from the singularity (condition number 14), the flange tilted accordingly.
    let q0 = [0.3, -1.9, 1.9, -1.57, -0.7, 0.2];
    let dh = RobotModel::Ur5e.dh();
    let mut w = World::with_arm(ctl, dh, q0);
    // The axis of wrist 2 in R's frame: the person turns about it, towards θ5 = 0.
    let frame4 = (0..4).fold(Isometry3::identity(), |t, i| t * dh.link(i, q0[i]));
    let axis_base = frame4.rotation * Vector3::z();
    let r = w.r_pose();
    let axis_r = r.rotation.inverse() * axis_base;
    // R's y and z components of the axis; the turn ry, rz that approximates it.
    let (ay, az) = (axis_r.y, axis_r.z);
    let n = (ay * ay + az * az).sqrt();
    assert!(n > 0.7, "the wrist axis must lie mostly in R's y-z plane: {axis_r:?}");
    // Past where the arm stops, less than the envelope's 22° beyond it.
    let turn = 0.45;
    let sign = 1.0; // +θ5 direction
    let h0 = w.h0;
    w.enable();
    let to = Deformation::new(0.0, 0.0, 0.0, sign * turn * ay / n, sign * turn * az / n);
    let there = w.run(10.0, min_jerk(h0, to, 0.5, 6.0));
    let start_cond = there[0].out.condition.unwrap();
    assert!(start_cond < 17.0, "starts in the slow band: {start_cond}");
    let max_cond = there.iter().filter_map(|s| s.out.condition).fold(0.0f64, f64::max);
    let kinematic: Vec<_> = there
        .iter()
        .filter_map(|s| match s.out.status {
            StatusCode::Kinematic(k) => Some(k),
            _ => None,
        })
        .collect();
    let q5 = w.arm.unwrap().1[4];
    eprintln!(
        "{law:?}: max condition {max_cond:.1}, θ5 {:.1}° at rest, {} ticks slowed, {:?}",
        q5.to_degrees(),
        kinematic.len(),
        there.last().unwrap().out.status
    );
    assert!(!kinematic.is_empty(), "never slowed");
    assert!(
        kinematic.iter().all(|k| *k == KinematicLimit::Singularity(Singularity::Wrist)),
        "{kinematic:?}"
    );
    assert!(max_cond < 30.0 * 1.05, "went to condition {max_cond}");
    assert_eq!(w.ctl.mode(), Mode::Following);
    // Back: the person turns the ply back to where it started and the arm follows.
    let back = w.run(
        10.0,
        min_jerk(h0 * to.to_pose(), Deformation::new(0.0, 0.0, 0.0, -to.ry, -to.rz), 0.5, 6.0),
    );
    let q = w.arm.unwrap().1;
    // Back within the dead bands of where it started, out of the slow band.
    assert!((q[4] - q0[4]).abs() < 0.1, "θ5 {} after the way back, started at {}", q[4], q0[4]);
    let last = back.last().unwrap().out;
    assert!(
        last.condition.unwrap() < 17.0 && !matches!(last.status, StatusCode::Kinematic(_)),
        "{last:?}"
    );
    assert!(back.iter().all(|s| !matches!(s.out.status, StatusCode::Fault(_))));
}

#[test]
fn a_person_leading_the_arm_towards_a_wrist_singularity_is_stopped_before_it_proportional() {
    led_towards_a_wrist_singularity(Law::Proportional);
}

#[test]
fn a_person_leading_the_arm_towards_a_wrist_singularity_is_stopped_before_it_predictive() {
    led_towards_a_wrist_singularity(Law::Predictive);
}

/// The emulated cell's start (UR5e, TCP at y = 0.35 m, flange up) and a person who steps 22 cm
/// towards the base at up to 0.21 m/s: the wrist nears the shoulder's axis (singular at y ≈
/// 0.13 m), where κ climbs from 17 to 30 within 4 cm, less than the braking distance at full
/// speed; the braking bound stops the arm at κ = 30 all the same.
#[test]
fn a_person_stepping_towards_the_base_is_stopped_before_the_shoulder_singularity() {
    for law in [Law::Proportional, Law::Predictive] {
        let mut p = Params {
            law,
            kinematics: ur5e_params(),
            ..Params::default()
        };
        p.gains = plyfollow_core::PerAxis::split(2.5, 2.0);
        p.dead_band = plyfollow_core::PerAxis::split(0.01, 0.0175);
        let ctl = Controller::new(p).unwrap();
        let q0: [f64; 6] = [-112.25, -71.57, 114.13, 47.50, -90.14, 22.23].map(f64::to_radians);
        let mut w = World::with_arm(ctl, RobotModel::Ur5e.dh(), q0);
        let h0 = w.h0;
        w.enable();
        let trace = w.run(6.0, min_jerk(h0, Deformation::new(0.0, -0.22, 0.0, 0.0, 0.0), 1.0, 2.0));
        let max_cond = trace.iter().filter_map(|s| s.out.condition).fold(0.0f64, f64::max);
        let top_speed = trace.iter().map(|s| s.out.command.linear_norm()).fold(0.0f64, f64::max);
        let lowest = trace.iter().map(|s| s.flange.translation.y).fold(f64::INFINITY, f64::min);
        eprintln!("{law:?}: top speed {top_speed:.3} m/s, stopped at y = {lowest:.4} m, condition ≤ {max_cond:.2}");
        assert!(
            trace
                .iter()
                .any(|s| s.out.status == StatusCode::Kinematic(KinematicLimit::Singularity(Singularity::Shoulder)))
        );
        assert!(max_cond <= 30.0 * 1.01, "{law:?}: went to condition {max_cond}");
        assert_eq!(w.ctl.mode(), Mode::Following);
    }
}
