//! Shared test fixtures: a kinematic plant (robot integrates the twist, a scripted person
//! moves H), a delayed and noisy camera, and a seeded generator.
#![allow(dead_code, clippy::unwrap_used)]

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use plyfollow_core::kinematics::Dh;
use plyfollow_core::{Controller, Deformation, Estimate, Instant, Operator, PerAxis, PoseVec, RobotState, TickOutput, Twist};

/// xorshift64*: seeded, deterministic, good enough for test noise.
pub struct Rng(pub u64);

impl Rng {
    pub fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Approximately standard normal (sum of 12 uniforms).
    pub fn normal(&mut self) -> f64 {
        (0..12).map(|_| self.next_f64()).sum::<f64>() - 6.0
    }
}

pub fn robot_state(measured: Instant, flange: &Isometry3<f64>) -> RobotState {
    RobotState {
        measured,
        flange: PoseVec::from_isometry(flange),
        running: true,
        protective_stop: false,
        emergency_stop: false,
        safety_mode: plyfollow_core::SafetyMode::Normal,
        follower_taking: true,
        executing: true,
        joints: None,
    }
}

pub fn estimate(captured: Instant, value: Deformation) -> Estimate {
    Estimate {
        captured,
        value,
        spread: PerAxis::default(),
    }
}

/// The flange→R offset used by the plant tests: R 12 cm beyond the flange along the flange's z
/// (which points down), turned over so that R's z points up.
pub fn flange_to_r() -> PoseVec {
    PoseVec {
        translation: [0.0, 0.0, 0.12],
        rotation_vector: [core::f64::consts::PI, 0.0, 0.0],
    }
}

/// A flange pointing down, yawed so that no base axis lines up with R's.
pub fn initial_flange() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.45, -0.1, 0.55),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::PI),
    )
}

/// Robot, person and camera in virtual time.
pub struct World {
    pub ctl: Controller,
    pub flange: Isometry3<f64>,
    pub f2r: Isometry3<f64>,
    /// The person's grasp frame at rest, in base.
    pub h0: Isometry3<f64>,
    pub now: Instant,
    pub tick_us: u64,
    pub frame_every_us: u64,
    pub delay_us: u64,
    pub noise: PerAxis,
    pub rng: Rng,
    /// (capture instant, true deformation at capture), awaiting delivery.
    pending: std::collections::VecDeque<(Instant, Deformation)>,
    next_frame: Instant,
    /// An arm with these kinematics and joints moves the flange instead of a free body: the
    /// twist is executed through `q̇ = J⁻¹ ξ`, and the robot state carries the joints.
    pub arm: Option<(Dh, [f64; 6])>,
}

pub struct Sample {
    pub t: f64,
    pub out: TickOutput,
    pub truth: Deformation,
    /// Pose of R in the initial R frame.
    pub r_moved: Isometry3<f64>,
    /// The flange (the TCP) in base when the tick ran.
    pub flange: Isometry3<f64>,
}

impl World {
    pub fn new(ctl: Controller) -> Self {
        let f2r = ctl.params().flange_to_r.to_isometry();
        let flange = initial_flange();
        let h0 = flange * f2r * ctl.reference().to_pose();
        World {
            ctl,
            flange,
            f2r,
            h0,
            now: Instant::from_secs(10),
            tick_us: 8_000,
            frame_every_us: 33_333,
            delay_us: 100_000,
            noise: PerAxis::default(),
            rng: Rng(0x9E37_79B9_7F4A_7C15),
            pending: Default::default(),
            next_frame: Instant::from_secs(10),
            arm: None,
        }
    }

    /// A world whose flange is moved by an arm with kinematics `dh`, starting at joints `q0`.
    pub fn with_arm(ctl: Controller, dh: Dh, q0: [f64; 6]) -> Self {
        let mut w = World::new(ctl);
        w.flange = dh.forward(&q0);
        w.h0 = w.flange * w.f2r * w.ctl.reference().to_pose();
        w.arm = Some((dh, q0));
        w
    }

    /// The robot state the controller sees now.
    pub fn state(&self) -> RobotState {
        RobotState {
            joints: self.arm.map(|(_, q)| q),
            ..robot_state(self.now, &self.flange)
        }
    }

    pub fn r_pose(&self) -> Isometry3<f64> {
        self.flange * self.f2r
    }

    pub fn truth(&self, person: &Isometry3<f64>) -> Deformation {
        Deformation::from_pose(&(self.r_pose().inverse() * person)).0
    }

    /// Runs for `secs` with the person at `person(t)` (t in seconds from the start of this run).
    pub fn run(&mut self, secs: f64, person: impl Fn(f64) -> Isometry3<f64>) -> Vec<Sample> {
        let r0 = self.r_pose();
        let start = self.now;
        let mut trace = Vec::new();
        let ticks = (secs * 1e6 / self.tick_us as f64) as u64;
        for _ in 0..ticks {
            let t = self.now.saturating_duration_since(start).as_secs_f64();
            let h = person(t);
            // Camera: capture on schedule, deliver after the delay.
            while self.next_frame <= self.now {
                let mut d = self.truth(&h).to_array();
                for (v, s) in d.iter_mut().zip(self.noise.to_array()) {
                    *v += s * self.rng.normal();
                }
                self.pending.push_back((self.now, Deformation::from_array(d)));
                self.next_frame = Instant::from_micros(self.next_frame.micros + self.frame_every_us);
            }
            while let Some(&(captured, d)) = self.pending.front() {
                if captured.micros + self.delay_us > self.now.micros {
                    break;
                }
                self.pending.pop_front();
                self.ctl.handle_estimate(self.now, estimate(captured, d));
            }
            self.ctl.handle_robot_state(self.now, self.state());
            let out = self.ctl.handle_tick(self.now);
            while self.ctl.poll_event().is_some() {}
            trace.push(Sample {
                t,
                out,
                truth: self.truth(&h),
                r_moved: r0.inverse() * self.r_pose(),
                flange: self.flange,
            });
            self.integrate(&out.command, self.tick_us as f64 * 1e-6);
            self.now = Instant::from_micros(self.now.micros + self.tick_us);
        }
        trace
    }

    /// The robot executes the twist exactly (the flange moves, base-frame angular velocity).
    pub fn integrate(&mut self, tw: &Twist, dt: f64) {
        if let Some((dh, q)) = &mut self.arm {
            // Through the joints: an arm at a singularity cannot make every twist, and one
            // driven through it swings its joints, as a real one would.
            let xi = nalgebra::Vector6::from(tw.to_array());
            if let Some(qd) = dh.jacobian(q).lu().solve(&xi) {
                for (qi, v) in q.iter_mut().zip(qd.iter()) {
                    *qi += v * dt;
                }
            }
            self.flange = dh.forward(q);
            return;
        }
        let v = Vector3::from(tw.linear) * dt;
        let w = Vector3::from(tw.angular) * dt;
        self.flange = Isometry3::from_parts(
            Translation3::from(self.flange.translation.vector + v),
            UnitQuaternion::from_scaled_axis(w) * self.flange.rotation,
        );
    }

    pub fn enable(&mut self) {
        self.ctl.handle_robot_state(self.now, self.state());
        self.ctl.handle_operator(self.now, Operator::Enable);
    }
}

/// The person's grasp frame displaced by `delta` (a pose in H's own frame), ramped in over
/// `ramp_s` seconds.
pub fn ramp(h0: Isometry3<f64>, delta: Deformation, ramp_s: f64) -> impl Fn(f64) -> Isometry3<f64> {
    move |t| {
        let k = (t / ramp_s).clamp(0.0, 1.0);
        let d = Deformation::from_array(delta.to_array().map(|v| v * k));
        h0 * d.to_pose()
    }
}

/// The person's grasp frame moved by `delta` (a pose in H's own frame) along a minimum-jerk
/// profile from `start_s` to `start_s + duration_s`: zero speed and acceleration at both ends,
/// peak speed 1.875 · distance / duration, as the simulator's scripted person moves.
pub fn min_jerk(h0: Isometry3<f64>, delta: Deformation, start_s: f64, duration_s: f64) -> impl Fn(f64) -> Isometry3<f64> {
    move |t| {
        let s = ((t - start_s) / duration_s).clamp(0.0, 1.0);
        let k = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
        let d = Deformation::from_array(delta.to_array().map(|v| v * k));
        h0 * d.to_pose()
    }
}
