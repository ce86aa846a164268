//! `SimWorld`: the whole cell stepped in virtual time.
//!
//! One [`SimWorld::step`] is one cycle of the emulated controller (2 ms for an e-series, 8 ms
//! for a CB3): scheduled faults are applied, the controller runs its follower program and moves
//! the TCP, the person moves along their scenario, the ply follows both grasps, and when an
//! exposure is due the camera renders a frame. The frame becomes available from
//! [`SimWorld::poll_frame`] only once its capture-to-publish delay has passed, stamped at the
//! exposure — like a real depth camera. Nothing here reads a clock: tests drive the world as fast
//! as the CPU allows (the quinn-proto `Pair` style), `serve` paces it against the wall clock.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use nalgebra::{Isometry3, Point3};
use plyfollow_core::{Deformation, PoseVec};
use plyfollow_io::{DepthFrame, DepthPixels, SimTruth};
use thiserror::Error;

use crate::camera::{CameraError, DepthImage, Mesh, OwnedMesh, Renderer, Surface};
use crate::config::Resolved;
use crate::person::PersonScript;
use crate::ply::{Ply, PlyError};
use crate::rng::mix;
use crate::ur::{Fault, FaultEvent, FaultSchedule, LinkFaults, TimedFault, UrError, UrSim};

/// Longest settling of the ply when the world is built, seconds of virtual time.
pub const INITIAL_SETTLE_S: f64 = 6.0;

/// Why the world cannot be built or stepped.
#[derive(Debug, Error)]
pub enum SimError {
    /// The emulated controller refused its configuration.
    #[error("robot")]
    Ur(#[from] UrError),
    /// The ply refused its configuration or its inputs.
    #[error("ply")]
    Ply(#[from] PlyError),
    /// The camera refused its configuration.
    #[error("camera")]
    Camera(#[from] CameraError),
    /// The depth frame could not be encoded (a size mismatch: a bug).
    #[error("depth frame")]
    Frame(#[from] plyfollow_io::FrameError),
    /// The emulated controller's lock was poisoned by a panic elsewhere.
    #[error("the emulated controller's state was poisoned by a panic in another thread")]
    Poisoned,
}

/// A frame and the truth at its exposure.
#[derive(Debug, Clone)]
pub struct Captured {
    /// When it may be published, µs of virtual time (exposure + delay).
    pub publish_at_us: u64,
    /// The frame, stamped at exposure. When `camera.render` is off its pixels are empty (no
    /// frame is rendered, only the truth is kept).
    pub frame: DepthFrame,
    /// Whether the frame was rendered (`camera.render`).
    pub rendered: bool,
    /// The true state at exposure.
    pub truth: SimTruth,
}

/// The simulated cell.
pub struct SimWorld {
    cfg: Resolved,
    ur: Arc<Mutex<UrSim>>,
    link: Arc<LinkFaults>,
    schedules: Vec<FaultSchedule>,
    fault_log: Vec<FaultEvent>,
    ply: Ply,
    script: PersonScript,
    h0: Isometry3<f64>,
    renderer: Renderer,
    image: DepthImage,
    floor: OwnedMesh,
    now_us: u64,
    period_us: u64,
    epoch_us: u64,
    exposures: u64,
    seq: u64,
    pending: VecDeque<Captured>,
    /// The person has given up the script (see [`SimWorld::relax_person`]).
    relax: Option<Relax>,
    /// The person's way back to the script (see [`SimWorld::resume_person`]).
    resume: Option<Resume>,
}

/// The person's way back to the script after a [`Relax`]: their pose is `correction · script`,
/// the correction going from `correction` at `t0_us` to none at `t1_us`.
#[derive(Debug, Clone, Copy)]
struct Resume {
    correction: Isometry3<f64>,
    t0_us: u64,
    t1_us: u64,
}

/// The person's move to relax the ply: from `from` at `t0_us` to `to` at `t1_us`, then held.
#[derive(Debug, Clone, Copy)]
struct Relax {
    from: Isometry3<f64>,
    to: Isometry3<f64>,
    t0_us: u64,
    t1_us: u64,
}

impl SimWorld {
    /// Builds the world: the robot at its initial pose, the person at the rest deformation, the
    /// ply settled between them. `epoch_us` is the UNIX time (µs) that virtual time 0 maps to in
    /// frame stamps.
    pub fn new(cfg: Resolved, script: PersonScript, epoch_us: u64) -> Result<SimWorld, SimError> {
        let ur = UrSim::new(&cfg.config.robot)?;
        let period_us = (ur.period_s() * 1e6).round() as u64;
        let r0 = ur.tcp_pose() * cfg.flange_to_r;
        let h0 = r0 * cfg.rest.to_pose();
        let mut ply = Ply::new(&cfg.material, &cfg.grasp, &cfg.config.ply.model, &r0, &h0)?;
        if cfg.config.camera.render {
            ply.settle(&r0, &h0, INITIAL_SETTLE_S, cfg.config.dataset.settle_speed_m_s)?;
        }
        let renderer = Renderer::new(cfg.intrinsics)?;
        let image = renderer.new_image();
        let floor = floor_mesh(cfg.config.world.floor_z_m, cfg.config.world.floor_reflectivity);
        let schedules = vec![cfg.config.faults.clone()];
        Ok(SimWorld {
            ur: Arc::new(Mutex::new(ur)),
            link: Arc::new(LinkFaults::new()),
            schedules,
            fault_log: Vec::new(),
            ply,
            script,
            h0,
            renderer,
            image,
            floor,
            now_us: 0,
            period_us,
            epoch_us,
            exposures: 0,
            seq: 0,
            pending: VecDeque::new(),
            relax: None,
            resume: None,
            cfg,
        })
    }

    /// Moves the UNIX time that virtual time maps to later by `lag_us` (when a wall-clock driver
    /// fell behind and skipped ahead, so stamps stay true to the wall clock).
    pub fn shift_epoch(&mut self, lag_us: u64) {
        self.epoch_us += lag_us;
    }

    /// The emulated controller, shared with a Modbus server.
    pub fn ur(&self) -> Arc<Mutex<UrSim>> {
        Arc::clone(&self.ur)
    }

    /// The link faults, shared with a Modbus server.
    pub fn link(&self) -> Arc<LinkFaults> {
        Arc::clone(&self.link)
    }

    fn lock_ur(&self) -> Result<MutexGuard<'_, UrSim>, SimError> {
        self.ur.lock().map_err(|_| SimError::Poisoned)
    }

    /// Virtual time, µs since the start.
    pub fn now_us(&self) -> u64 {
        self.now_us
    }

    /// One controller cycle, µs.
    pub fn period_us(&self) -> u64 {
        self.period_us
    }

    /// The configuration the world was built from.
    pub fn config(&self) -> &Resolved {
        &self.cfg
    }

    /// The ply.
    pub fn ply(&self) -> &Ply {
        &self.ply
    }

    /// The person's scenario.
    pub fn script(&self) -> &PersonScript {
        &self.script
    }

    /// Faults that began or ended so far.
    pub fn fault_log(&self) -> &[FaultEvent] {
        &self.fault_log
    }

    /// Injects a fault now, for `duration_s` (None: until the run ends; instants take none).
    pub fn inject(&mut self, fault: Fault, duration_s: Option<f64>) -> Result<(), SimError> {
        let at_s = self.now_us as f64 * 1e-6;
        self.schedules
            .push(FaultSchedule::new(vec![TimedFault { at_s, fault, duration_s }])?);
        Ok(())
    }

    /// R's pose in W now (from the controller's TCP pose).
    pub fn robot_grasp(&self) -> Result<Isometry3<f64>, SimError> {
        Ok(self.lock_ur()?.tcp_pose() * self.cfg.flange_to_r)
    }

    /// H's pose in W at virtual time `t_us`.
    pub fn human_grasp_at(&self, t_us: u64) -> Isometry3<f64> {
        match self.relax {
            Some(r) if t_us >= r.t0_us => {
                let k = ((t_us - r.t0_us) as f64 / (r.t1_us - r.t0_us).max(1) as f64).min(1.0);
                r.from.lerp_slerp(&r.to, k)
            }
            _ => {
                let scripted = self.script.pose_at(t_us as f64 * 1e-6, &self.h0);
                match self.resume {
                    Some(r) if t_us < r.t1_us => {
                        let k = (t_us.saturating_sub(r.t0_us) as f64 / (r.t1_us - r.t0_us).max(1) as f64).min(1.0);
                        r.correction.lerp_slerp(&Isometry3::identity(), k) * scripted
                    }
                    _ => scripted,
                }
            }
        }
    }

    /// The person takes up the scenario again after [`SimWorld::relax_person`]: from where they
    /// are, they follow the script's motion and, over `over_s`, make up the way between them
    /// and where the script has them (so a long run stays where the script keeps it).
    pub fn resume_person(&mut self, over_s: f64) {
        let now = self.now_us;
        let here = self.human_grasp_at(now);
        let scripted = self.script.pose_at(now as f64 * 1e-6, &self.h0);
        self.relax = None;
        self.resume = Some(Resume {
            correction: here * scripted.inverse(),
            t0_us: now,
            t1_us: now + (over_s.max(0.0) * 1e6) as u64,
        });
    }

    /// The person gives up the scenario (as one does when the robot stops): over `over_s` they
    /// move their edge, along a straight line and a steady turn, to where the ply is at its
    /// rest relative to the robot's grasp as it is now, and hold it there.
    pub fn relax_person(&mut self, over_s: f64) -> Result<(), SimError> {
        let to = self.robot_grasp()? * self.cfg.rest.to_pose();
        self.relax = Some(Relax {
            from: self.human_grasp_at(self.now_us),
            to,
            t0_us: self.now_us,
            t1_us: self.now_us + (over_s.max(0.0) * 1e6) as u64,
        });
        Ok(())
    }

    /// The true deformation state now: the pose of H in R.
    pub fn truth(&self) -> Result<Deformation, SimError> {
        let r = self.robot_grasp()?;
        Ok(Deformation::from_pose(&(r.inverse() * self.human_grasp_at(self.now_us))).0)
    }

    /// Advances one controller cycle.
    pub fn step(&mut self) -> Result<(), SimError> {
        let dt = self.period_us as f64 * 1e-6;
        let t_next = self.now_us + self.period_us;
        let tcp = {
            let mut ur = self.ur.lock().map_err(|_| SimError::Poisoned)?;
            for s in &mut self.schedules {
                let events = s.apply(self.now_us as f64 * 1e-6, &mut ur, &self.link);
                self.fault_log.extend(events);
            }
            ur.step();
            ur.tcp_pose()
        };
        let r_w = tcp * self.cfg.flange_to_r;
        let h_w = self.human_grasp_at(t_next);
        // Without rendering nothing observes the ply (the truth is the two grasps' poses): it
        // is not simulated, which makes a long virtual-time run with the truth stand-in cheap.
        if self.cfg.config.camera.render {
            self.ply.step(dt, &r_w, &h_w)?;
        }
        self.now_us = t_next;
        let next_exposure_us = (self.exposures as f64 * 1e6 / self.cfg.config.camera.rate_hz).round() as u64;
        if self.now_us >= next_exposure_us {
            self.exposures += 1;
            self.expose(&tcp, &r_w, &h_w)?;
        }
        Ok(())
    }

    /// Steps until virtual time has advanced by at least `duration_us`.
    pub fn run_for(&mut self, duration_us: u64) -> Result<(), SimError> {
        let end = self.now_us + duration_us;
        while self.now_us < end {
            self.step()?;
        }
        Ok(())
    }

    /// The next frame whose publish time has come, oldest first.
    pub fn poll_frame(&mut self) -> Option<Captured> {
        if self.pending.front().is_some_and(|c| c.publish_at_us <= self.now_us) {
            self.pending.pop_front()
        } else {
            None
        }
    }

    /// Frames exposed but not yet published.
    pub fn frames_in_flight(&self) -> usize {
        self.pending.len()
    }

    fn expose(&mut self, tcp: &Isometry3<f64>, r_w: &Isometry3<f64>, h_w: &Isometry3<f64>) -> Result<(), SimError> {
        let body = self.cfg.config.world.body.meshes(
            h_w,
            self.cfg.grasp.hands_w(self.cfg.material.width_m, h_w),
            self.cfg.config.world.floor_z_m,
        );
        let rendered = self.cfg.config.camera.render;
        if rendered {
            let camera = tcp * self.cfg.flange_to_camera;
            let seed = mix(self.cfg.config.seed, self.seq);
            let meshes = scene(&self.ply, &self.floor, &body);
            self.renderer
                .render(&camera, &meshes, &self.cfg.config.camera.sensor, seed, &mut self.image)?;
        }
        let stamp_us = self.epoch_us + self.now_us;
        let frame = DepthFrame {
            seq: self.seq,
            stamp_us,
            width: self.image.width,
            height: self.image.height,
            pixels: DepthPixels::Millimetres(if rendered { self.image.data.clone() } else { Vec::new() }),
        };
        let tcp_vec = PoseVec::from_isometry(tcp);
        let t = tcp_vec.translation;
        let r = tcp_vec.rotation_vector;
        let truth = SimTruth {
            frame_seq: self.seq,
            stamp_us,
            deformation: Deformation::from_pose(&(r_w.inverse() * h_w)).0,
            tcp_pose: [t[0], t[1], t[2], r[0], r[1], r[2]],
            grasp: self.cfg.grasp.name.clone(),
            material: self.cfg.material.name.clone(),
            scenario: self.script.name().to_owned(),
        };
        let delay_us = (self.cfg.config.camera.delay_ms * 1000.0).round() as u64;
        self.pending.push_back(Captured {
            publish_at_us: self.now_us + delay_us,
            frame,
            rendered,
            truth,
        });
        self.seq += 1;
        Ok(())
    }
}

/// The meshes of a scene: the ply, the floor and the body.
pub fn scene<'a>(ply: &'a Ply, floor: &'a OwnedMesh, body: &'a [OwnedMesh]) -> Vec<Mesh<'a>> {
    let mut meshes = Vec::with_capacity(2 + body.len());
    meshes.push(Mesh {
        vertices: ply.vertices(),
        triangles: ply.triangles(),
        surface: Surface {
            reflectivity: ply.material().reflectivity,
        },
    });
    meshes.push(floor.as_mesh());
    meshes.extend(body.iter().map(OwnedMesh::as_mesh));
    meshes
}

/// A floor quad 8 m × 8 m around the base at height `z`.
pub fn floor_mesh(z: f64, reflectivity: f64) -> OwnedMesh {
    OwnedMesh::quad(
        [
            Point3::new(-4.0, -4.0, z),
            Point3::new(4.0, -4.0, z),
            Point3::new(4.0, 4.0, z),
            Point3::new(-4.0, 4.0, z),
        ],
        Surface { reflectivity },
    )
}
