//! The emulated arm's kinematics and twist integration, for any UR model: the DH parameters
//! are the control core's ([`plyfollow_core::RobotModel::dh`], UR's published ones), so the
//! emulation and the core's singularity checks agree on the arm by construction.
//!
//! DH convention: `T_i = Rz(θi)·Tz(di)·Tx(ai)·Rx(αi)`, `α = (π/2, 0, 0, π/2, −π/2, 0)`. The base
//! frame is DH frame 0 (the controller's base frame), the TCP is DH frame 6 (the flange).
//!
//! The analytic inverse (after Hawkins, "Analytic inverse kinematics for the Universal Robots
//! UR-5/UR-10 arms", which holds for every UR: the same joint layout, other lengths) gives up to
//! eight solutions; each is checked by forward kinematics before it is returned.

use core::f64::consts::{PI, TAU};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
pub use plyfollow_core::kinematics::Dh;

/// Position tolerance of the FK check on IK solutions, metres.
const IK_POS_TOL: f64 = 1e-7;
/// Rotation tolerance of the FK check on IK solutions, radians.
const IK_ROT_TOL: f64 = 1e-7;
/// Below this `|sin θ5|` the wrist is singular and θ6 is taken from the hint.
const WRIST_SINGULAR: f64 = 1e-9;

/// Wraps an angle into (−π, π].
fn wrap(a: f64) -> f64 {
    let w = a.rem_euclid(TAU);
    if w > PI { w - TAU } else { w }
}

/// All inverse kinematics solutions of `pose` (at most 8, each within (−π, π] per joint and
/// verified by forward kinematics). At the wrist singularity (sin θ5 ≈ 0) θ6 is set to `q6_hint`.
/// Empty when the pose is unreachable (or not finite).
#[must_use]
pub fn inverse(dh: &Dh, pose: &Isometry3<f64>, q6_hint: f64) -> Vec<[f64; 6]> {
    let link = |i: usize, theta: f64| dh.link(i, theta);
    let mut out = Vec::with_capacity(8);
    let p = pose.translation.vector;
    let r = pose.rotation.to_rotation_matrix();
    let m = r.matrix();
    if !p.iter().chain(m.iter()).all(|v| v.is_finite()) {
        return out;
    }
    let (d4, d6) = (dh.d[3], dh.d[5]);
    let (a2, a3) = (dh.a[1], dh.a[2]);
    // Wrist centre (origin of frame 5).
    let z6 = m.column(2);
    let p05 = p - d6 * z6;
    let rxy = p05.x.hypot(p05.y);
    if rxy < d4 {
        return out;
    }
    let phi = p05.y.atan2(p05.x);
    let psi = (d4 / rxy).asin();
    for theta1 in [phi + psi, phi + PI - psi] {
        let (s1, c1) = theta1.sin_cos();
        let c5 = (p.x * s1 - p.y * c1 - d4) / d6;
        if c5.abs() > 1.0 + 1e-9 {
            continue;
        }
        let t5 = c5.clamp(-1.0, 1.0).acos();
        for theta5 in [t5, -t5] {
            let s5 = theta5.sin();
            let theta6 = if s5.abs() < WRIST_SINGULAR {
                q6_hint
            } else {
                ((-m[(0, 1)] * s1 + m[(1, 1)] * c1) / s5).atan2((m[(0, 0)] * s1 - m[(1, 0)] * c1) / s5)
            };
            let t14 = link(0, theta1).inverse() * pose * (link(4, theta5) * link(5, theta6)).inverse();
            let (x, y) = (t14.translation.x, t14.translation.y);
            let d = (x * x + y * y - a2 * a2 - a3 * a3) / (2.0 * a2 * a3);
            if d.abs() > 1.0 + 1e-9 {
                continue;
            }
            let t3 = d.clamp(-1.0, 1.0).acos();
            let r14 = t14.rotation.to_rotation_matrix();
            let theta234 = r14[(1, 0)].atan2(r14[(0, 0)]);
            for theta3 in [t3, -t3] {
                let theta2 = y.atan2(x) - (a3 * theta3.sin()).atan2(a2 + a3 * theta3.cos());
                let theta4 = theta234 - theta2 - theta3;
                let q = [wrap(theta1), wrap(theta2), wrap(theta3), wrap(theta4), wrap(theta5), wrap(theta6)];
                let f = dh.forward(&q);
                if (f.translation.vector - p).norm() < IK_POS_TOL && f.rotation.angle_to(&pose.rotation) < IK_ROT_TOL {
                    out.push(q);
                }
                if t3 == 0.0 {
                    break;
                }
            }
        }
    }
    out
}

/// The inverse kinematics solution nearest `previous` (least sum of squared joint differences),
/// each joint shifted by a multiple of 2π towards `previous` while staying within ±2π (UR's joint
/// range). `None` when the pose is unreachable.
#[must_use]
pub fn inverse_nearest(dh: &Dh, pose: &Isometry3<f64>, previous: &[f64; 6]) -> Option<[f64; 6]> {
    let mut best: Option<([f64; 6], f64)> = None;
    for sol in inverse(dh, pose, previous[5]) {
        let mut q = sol;
        let mut cost = 0.0;
        for (j, qj) in q.iter_mut().enumerate() {
            let mut pick = *qj;
            for k in [-1.0, 1.0] {
                let cand = *qj + k * TAU;
                if cand.abs() <= TAU && (cand - previous[j]).abs() < (pick - previous[j]).abs() {
                    pick = cand;
                }
            }
            *qj = pick;
            cost += (pick - previous[j]).powi(2);
        }
        if best.is_none_or(|(_, c)| cost < c) {
            best = Some((q, cost));
        }
    }
    best.map(|(q, _)| q)
}

/// Integrates a base-frame twist over `dt`: `p += v·dt`, `R ← exp([ω]×·dt)·R` (left-multiplied).
#[must_use]
pub fn integrate(pose: &Isometry3<f64>, twist: &[f64; 6], dt: f64) -> Isometry3<f64> {
    let v = Vector3::new(twist[0], twist[1], twist[2]);
    let w = Vector3::new(twist[3], twist[4], twist[5]);
    let mut rotation = UnitQuaternion::from_scaled_axis(w * dt) * pose.rotation;
    rotation.renormalize();
    Isometry3::from_parts(Translation3::from(pose.translation.vector + v * dt), rotation)
}
