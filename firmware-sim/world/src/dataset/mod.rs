//! Synthetic datasets: the paper's acquisition procedure (its Sec. 2.3) in simulation.
//!
//! The person is replaced by a fixed frame holding the ply (as in the paper's rig); the robot
//! visits a grid of deformation states relative to it, waits for the ply to settle, and takes
//! `shots` depth images per pose, each with its own sensor noise. Output is the dataset format of
//! docs/design.md §8: `dataset.toml`, `labels.csv`, `frames/<grasp>/<pose>-<shot>.png` (16-bit
//! millimetres).
//!
//! Work is cut into units of `chunk_poses` consecutive poses of one grasp configuration. Each
//! unit starts from a ply freshly settled at its first pose, so its frames do not depend on which
//! thread ran it or in what order: the output is the same for any number of threads, and it is
//! deterministic in the seed. A unit's frames are written to temporary names and renamed, then
//! its labels are written to `parts/<grasp>-<unit>.csv` (also by rename); on a rerun into the same
//! folder, units whose part exists are skipped, so an interrupted run resumes without duplicating
//! or losing frames. When every unit is done, `labels.csv` is assembled from the parts.

use plyfollow_tools::dataset::manifest::{self, PosesRecord, Source};
pub use plyfollow_tools::dataset::{FORMAT_VERSION, LabelRow, grid};
use plyfollow_tools::dataset::{LABELS_HEADER, first_difference};

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use plyfollow_core::Deformation;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::camera::{CameraError, DepthImage, Intrinsics, OwnedMesh, Renderer, SensorModel};
use crate::config::{DatasetSection, Resolved};
use crate::ply::{GraspConfig, Material, Ply, PlyConfig, PlyError};
use crate::rng::mix;
use crate::world::{floor_mesh, scene};

/// The random stream of the floor's height (mixed with a frame's seed).
const FLOOR_STREAM: u64 = 0xF100_0F10_0000_0001;
/// The random stream of the shared roll (mixed with a pose's seed).
const ROLL_STREAM: u64 = 0x7011_0000_0000_0001;
/// The random stream of the camera's mounting error (mixed with a frame's seed; six draws).
const MOUNT_STREAM: u64 = 0x3017_0000_0000_0001;
/// The random stream of the flying-pixel probability (mixed with a frame's seed).
const FLYING_STREAM: u64 = 0xF171_0000_0000_0001;
/// The random streams of the person's body (mixed with a pose's seed; two draws).
const BODY_STREAM: u64 = 0xB0D1_0000_0000_0001;
/// The random stream of the ply's width (mixed with a unit's seed).
const WIDTH_STREAM: u64 = 0x71D7_0000_0000_0001;

/// A uniform draw in ±`half` from `key`.
fn symmetric(key: u64, half: f64) -> f64 {
    half * (2.0 * unit_interval(key) - 1.0)
}

/// `u` mapped to [0, 1).
fn unit_interval(u: u64) -> f64 {
    (u >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Why a dataset cannot be generated.
#[derive(Debug, Error)]
pub enum DatasetError {
    /// A configuration value is out of range.
    #[error("{key} = {value}: {problem}")]
    Config {
        /// The key path.
        key: &'static str,
        /// The value given.
        value: f64,
        /// What is wrong.
        problem: &'static str,
    },
    /// The output folder holds a dataset made with other settings.
    #[error("{path} was generated with different settings ({key} differs): choose another --out, or delete the folder to start over")]
    Mismatch {
        /// The existing `dataset.toml`.
        path: PathBuf,
        /// The first key that differs.
        key: String,
    },
    /// A file could not be read or written.
    #[error("{path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// An existing `dataset.toml` is not readable.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The ply simulation failed.
    #[error("grasp {grasp}, pose {pose}: ply")]
    Ply {
        /// The grasp configuration.
        grasp: String,
        /// The pose id.
        pose: usize,
        /// The simulation's error.
        source: PlyError,
    },
    /// Rendering or writing a frame failed.
    #[error("grasp {grasp}, pose {pose}: camera")]
    Camera {
        /// The grasp configuration.
        grasp: String,
        /// The pose id.
        pose: usize,
        /// The camera's error.
        source: CameraError,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The camera, as recorded in `dataset.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraRecord {
    /// Pinhole intrinsics of the frames.
    pub intrinsics: Intrinsics,
    /// The sensor model used for noise and dropouts.
    pub sensor: SensorModel,
    /// Camera position in the flange frame, metres.
    pub eye: [f64; 3],
    /// A point on the optical axis in the flange frame, metres.
    pub target: [f64; 3],
    /// Depth unit of the PNG values, metres (0.001: millimetres).
    pub depth_unit_m: f64,
}

/// How the acquisition was run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AcquisitionRecord {
    /// Virtual move time between poses, s.
    pub move_time_s: f64,
    /// Longest settling per pose, s.
    pub settle_max_s: f64,
    /// Settling speed threshold, m/s.
    pub settle_speed_m_s: f64,
    /// Poses per unit of work.
    pub chunk_poses: usize,
    /// Whether a person's body was drawn.
    pub body_visible: bool,
    /// Floor height in the base frame, m.
    pub floor_z_m: f64,
    /// Each frame's floor is at `floor_z_m` plus a uniform offset in ±this, m, drawn from the
    /// frame's seed (absent in datasets made before it existed: 0, one floor height).
    #[serde(default)]
    pub floor_z_jitter_m: f64,
    /// The robot and the person roll together about H's y axis by a uniform angle in ±this per
    /// pose, degrees (absent in older datasets: 0, H level).
    #[serde(default)]
    pub shared_roll_deg: f64,
    /// The camera's mounting is off by a uniform offset in ±this per flange axis per frame, m
    /// (absent in older datasets: 0).
    #[serde(default)]
    pub camera_offset_jitter_m: f64,
    /// The camera's mounting is turned by a rotation vector with components uniform in ±this
    /// per frame, degrees (absent in older datasets: 0).
    #[serde(default)]
    pub camera_angle_jitter_deg: f64,
    /// Each frame's flying-pixel probability is uniform in [0, this]; 0: the sensor's own
    /// (absent in older datasets: 0).
    #[serde(default)]
    pub flying_pixels_up_to: f64,
    /// Each pose's person has hands higher or lower and a torso nearer or further by a uniform
    /// offset in ±this, m (absent in older datasets: 0, one person).
    #[serde(default)]
    pub body_jitter_m: f64,
    /// Each unit's ply is wider or narrower by a uniform factor in 1 ± this (absent in older
    /// datasets: 0, the material's width).
    #[serde(default)]
    pub ply_width_jitter: f64,
}

/// The tables only the simulator writes: the ply's material and model, and how it acquired.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimTables {
    /// The ply's material.
    pub material: Material,
    /// The ply model's numerical settings.
    pub ply_model: PlyConfig,
    /// How it was acquired.
    pub acquisition: AcquisitionRecord,
}

/// `dataset.toml` of a synthetic dataset: the one manifest type with the simulator's camera
/// record, full grasp configurations and tables.
pub type DatasetManifest = manifest::DatasetManifest<CameraRecord, GraspConfig, SimTables>;

/// What a run did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Report {
    /// Units of work in the dataset.
    pub units: usize,
    /// Units done by this run.
    pub units_done: usize,
    /// Units found done by an earlier run.
    pub units_resumed: usize,
    /// Frames written by this run.
    pub frames_written: usize,
    /// Frames in the dataset.
    pub frames_total: usize,
    /// Whether the dataset is complete (`labels.csv` written).
    pub complete: bool,
}

/// Options of a run beyond the configuration.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    /// Show a progress bar on stderr (hidden anyway when stderr is not a terminal).
    pub progress: bool,
    /// Stop after this many units (simulates an interruption; for tests).
    pub max_units: Option<usize>,
}

struct Unit {
    grasp: usize,
    index: usize,
    poses: Vec<usize>,
}

fn fnv(s: &str) -> u64 {
    s.bytes()
        .fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// The manifest a configuration produces.
pub fn manifest(cfg: &Resolved) -> Result<DatasetManifest, DatasetError> {
    let d: &DatasetSection = &cfg.config.dataset;
    let grasps = d
        .grasps
        .iter()
        .map(|g| {
            GraspConfig::preset(g).ok_or(DatasetError::Config {
                key: "dataset.grasps",
                value: f64::NAN,
                problem: "unknown grasp preset",
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let poses_per_grasp = d.grid.visit_order(d.fraction, 0).len();
    Ok(DatasetManifest {
        format: FORMAT_VERSION,
        what: "synthetic depth images of a ply held by a robot and a fixed frame, labelled with the deformation state".to_owned(),
        source: Source::Simulator {
            seed: cfg.config.seed,
            generator: format!("plyfollow-sim {}", env!("CARGO_PKG_VERSION")),
        },
        labels: "labels.csv".to_owned(),
        frames: "frames".to_owned(),
        camera: CameraRecord {
            intrinsics: cfg.intrinsics,
            sensor: cfg.config.camera.sensor,
            eye: cfg.config.camera.eye,
            target: cfg.config.camera.target,
            depth_unit_m: 0.001,
        },
        poses: PosesRecord {
            rest: cfg.rest,
            grid: d.grid,
            grid_poses: d.grid.len(),
            fraction: d.fraction,
            poses_per_grasp,
            shots: d.shots,
        },
        grasps,
        extra: SimTables {
            material: cfg.material.clone(),
            ply_model: cfg.config.ply.model.clone(),
            acquisition: AcquisitionRecord {
                move_time_s: d.move_time_s,
                settle_max_s: d.settle_max_s,
                settle_speed_m_s: d.settle_speed_m_s,
                chunk_poses: d.chunk_poses,
                body_visible: d.body_visible,
                floor_z_m: cfg.config.world.floor_z_m,
                floor_z_jitter_m: d.floor_z_jitter_m,
                shared_roll_deg: d.shared_roll_deg,
                camera_offset_jitter_m: d.camera_offset_jitter_m,
                camera_angle_jitter_deg: d.camera_angle_jitter_deg,
                flying_pixels_up_to: d.flying_pixels_up_to,
                body_jitter_m: d.body_jitter_m,
                ply_width_jitter: d.ply_width_jitter,
            },
        },
    })
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let tmp = path.with_extension("tmp");
    fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))
}

/// Generates (or resumes) a dataset in `out`.
pub fn generate(cfg: &Resolved, out: &Path, opts: RunOptions) -> Result<Report, DatasetError> {
    let man = manifest(cfg)?;
    let man_text = toml::to_string_pretty(&man).map_err(|e| DatasetError::Parse {
        path: out.join("dataset.toml"),
        message: e.to_string(),
    })?;
    fs::create_dir_all(out.join("parts")).map_err(io_err(out))?;
    let man_path = out.join("dataset.toml");
    if man_path.exists() {
        let old = fs::read_to_string(&man_path).map_err(io_err(&man_path))?;
        let old: toml::Value = toml::from_str(&old).map_err(|e| DatasetError::Parse {
            path: man_path.clone(),
            message: e.to_string(),
        })?;
        let new: toml::Value = toml::from_str(&man_text).map_err(|e| DatasetError::Parse {
            path: man_path.clone(),
            message: e.to_string(),
        })?;
        if let Some(key) = first_difference(&old, &new, "") {
            return Err(DatasetError::Mismatch { path: man_path, key });
        }
    } else {
        write_atomic(&man_path, man_text.as_bytes())?;
    }
    let d = &cfg.config.dataset;
    let mut units = Vec::new();
    for (gi, g) in man.grasps.iter().enumerate() {
        fs::create_dir_all(out.join("frames").join(&g.name)).map_err(io_err(out))?;
        let order = d.grid.visit_order(d.fraction, mix(cfg.config.seed, fnv(&g.name)));
        for (index, chunk) in order.chunks(d.chunk_poses).enumerate() {
            units.push(Unit {
                grasp: gi,
                index,
                poses: chunk.to_vec(),
            });
        }
    }
    let part_path = |u: &Unit| out.join("parts").join(format!("{}-{:05}.csv", man.grasps[u.grasp].name, u.index));
    let shots = d.shots as usize;
    let frames_total: usize = units.iter().map(|u| u.poses.len() * shots).sum();
    let todo: Vec<&Unit> = units.iter().filter(|u| !part_path(u).exists()).collect();
    let resumed = units.len() - todo.len();
    let frames_resumed = frames_total - todo.iter().map(|u| u.poses.len() * shots).sum::<usize>();
    let todo: Vec<&Unit> = match opts.max_units {
        Some(n) => todo.into_iter().take(n).collect(),
        None => todo,
    };
    let bar = if opts.progress {
        ProgressBar::with_draw_target(Some(frames_total as u64), ProgressDrawTarget::stderr())
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} frames, {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(man.extra.material.name.clone());
    bar.set_position(frames_resumed as u64);
    let threads = if d.threads == 0 {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    } else {
        d.threads
    }
    .min(todo.len().max(1));
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let first_error: Mutex<Option<DatasetError>> = Mutex::new(None);
    let written = AtomicUsize::new(0);
    let done_units = AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                let mut worker = match Worker::new(cfg, &man) {
                    Ok(w) => w,
                    Err(e) => {
                        abort.store(true, Ordering::SeqCst);
                        if let Ok(mut g) = first_error.lock() {
                            g.get_or_insert(e);
                        }
                        return;
                    }
                };
                while !abort.load(Ordering::SeqCst) {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(unit) = todo.get(i) else { break };
                    let res = worker.run(unit, out, &part_path(unit), &|| {
                        bar.inc(1);
                        written.fetch_add(1, Ordering::Relaxed);
                    });
                    match res {
                        Ok(()) => {
                            done_units.fetch_add(1, Ordering::SeqCst);
                        }
                        Err(e) => {
                            abort.store(true, Ordering::SeqCst);
                            if let Ok(mut g) = first_error.lock() {
                                g.get_or_insert(e);
                            }
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        bar.abandon_with_message("failed");
        return Err(e);
    }
    let units_done = done_units.load(Ordering::SeqCst);
    let complete = resumed + units_done == units.len();
    if complete {
        let mut labels = format!("{LABELS_HEADER}\n");
        for u in &units {
            let p = part_path(u);
            labels.push_str(&fs::read_to_string(&p).map_err(io_err(&p))?);
        }
        write_atomic(&out.join("labels.csv"), labels.as_bytes())?;
        bar.finish_with_message("done");
    } else {
        bar.abandon_with_message("interrupted: run again to resume");
    }
    if !bar.is_hidden() {
        eprintln!();
    }
    Ok(Report {
        units: units.len(),
        units_done,
        units_resumed: resumed,
        frames_written: written.load(Ordering::SeqCst),
        frames_total,
        complete,
    })
}

struct Worker<'a> {
    cfg: &'a Resolved,
    man: &'a DatasetManifest,
    renderer: Renderer,
    image: DepthImage,
    h_w: Isometry3<f64>,
    flange_to_r_inv: Isometry3<f64>,
}

impl<'a> Worker<'a> {
    fn new(cfg: &'a Resolved, man: &'a DatasetManifest) -> Result<Worker<'a>, DatasetError> {
        let renderer = Renderer::new(cfg.intrinsics).map_err(|source| DatasetError::Camera {
            grasp: String::new(),
            pose: 0,
            source,
        })?;
        let image = renderer.new_image();
        let tcp0 = cfg.initial_tcp();
        Ok(Worker {
            cfg,
            man,
            renderer,
            image,
            h_w: tcp0 * cfg.flange_to_r * cfg.rest.to_pose(),
            flange_to_r_inv: cfg.flange_to_r.inverse(),
        })
    }

    /// H in W for a pose: the rig's H rolled about its own y axis by the pose's shared roll.
    fn human_grasp(&self, pose_seed: u64) -> Isometry3<f64> {
        let roll = symmetric(mix(pose_seed, ROLL_STREAM), self.cfg.config.dataset.shared_roll_deg).to_radians();
        if roll == 0.0 {
            return self.h_w;
        }
        self.h_w * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), roll)
    }

    /// The camera's pose in the flange frame for a frame: the configured mounting, off by the
    /// frame's mounting error.
    fn flange_to_camera(&self, frame_seed: u64) -> Isometry3<f64> {
        let d = &self.cfg.config.dataset;
        if d.camera_offset_jitter_m == 0.0 && d.camera_angle_jitter_deg == 0.0 {
            return self.cfg.flange_to_camera;
        }
        let draw = |k: u64, half: f64| symmetric(mix(frame_seed, MOUNT_STREAM + k), half);
        let shift = Translation3::new(
            draw(0, d.camera_offset_jitter_m),
            draw(1, d.camera_offset_jitter_m),
            draw(2, d.camera_offset_jitter_m),
        );
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(
            draw(3, d.camera_angle_jitter_deg).to_radians(),
            draw(4, d.camera_angle_jitter_deg).to_radians(),
            draw(5, d.camera_angle_jitter_deg).to_radians(),
        ));
        shift * self.cfg.flange_to_camera * turn
    }

    fn run(&mut self, unit: &Unit, out: &Path, part: &Path, tick: &dyn Fn()) -> Result<(), DatasetError> {
        let d = &self.cfg.config.dataset;
        let grasp = &self.man.grasps[unit.grasp];
        let gname = grasp.name.clone();
        let ply_err = |pose: usize| {
            let g = gname.clone();
            move |source| DatasetError::Ply { grasp: g, pose, source }
        };
        let grid = &d.grid;
        let rest = self.cfg.rest;
        let gseed = mix(self.cfg.config.seed, fnv(&grasp.name));
        // R in W for deformation `def` with H at `h`: H = R · D.
        let robot_grasp = |h: &Isometry3<f64>, def: &Deformation| h * def.to_pose().inverse();
        let pose_seed = |pose: usize| mix(gseed ^ ROLL_STREAM, pose as u64);
        let first = unit.poses[0];
        let mut h_prev = self.human_grasp(pose_seed(first));
        let mut r_prev = robot_grasp(&h_prev, &grid.deformation(first, &rest));
        let mut material = self.cfg.material.clone();
        if d.ply_width_jitter > 0.0 {
            let unit_seed = mix(gseed ^ WIDTH_STREAM, unit.index as u64);
            material.width_m *= 1.0 + symmetric(unit_seed, d.ply_width_jitter);
        }
        let mut ply = Ply::new(&material, grasp, &self.cfg.config.ply.model, &r_prev, &h_prev).map_err(ply_err(first))?;
        ply.settle(&r_prev, &h_prev, d.settle_max_s.max(3.0), d.settle_speed_m_s)
            .map_err(ply_err(first))?;
        // The person of a pose: the configured one, or (with `body_jitter_m`) another build.
        let body_of = |pose: usize| {
            let base = crate::person::Body {
                visible: d.body_visible,
                ..self.cfg.config.world.body
            };
            if d.body_jitter_m == 0.0 {
                return base;
            }
            let draw = |k: u64| symmetric(mix(pose_seed(pose), BODY_STREAM + k), d.body_jitter_m);
            crate::person::Body {
                hand_height_m: base.hand_height_m + draw(0),
                torso_distance_m: (base.torso_distance_m + draw(1)).max(0.05),
                ..base
            }
        };
        let world = &self.cfg.config.world;
        let sensor = |frame_seed: u64| {
            let mut s = self.cfg.config.camera.sensor;
            if d.flying_pixels_up_to > 0.0 {
                s.flying_pixel_probability = d.flying_pixels_up_to * unit_interval(mix(frame_seed, FLYING_STREAM));
            }
            s
        };
        let mut lines = String::new();
        for (k, &pose) in unit.poses.iter().enumerate() {
            let def = grid.deformation(pose, &rest);
            let h_w = self.human_grasp(pose_seed(pose));
            let r_w = robot_grasp(&h_w, &def);
            if k > 0 {
                let steps = (d.move_time_s / 0.002).round().max(1.0) as usize;
                for s in 1..=steps {
                    let t = s as f64 / steps as f64;
                    let r_s = r_prev.lerp_slerp(&r_w, t);
                    // (H still: exactly H, so a dataset without the shared roll is unchanged.)
                    let h_s = if h_prev == h_w { h_w } else { h_prev.lerp_slerp(&h_w, t) };
                    ply.step(d.move_time_s / steps as f64, &r_s, &h_s).map_err(ply_err(pose))?;
                }
                if d.settle_max_s > 0.0 {
                    ply.settle(&r_w, &h_w, d.settle_max_s, d.settle_speed_m_s).map_err(ply_err(pose))?;
                }
            }
            r_prev = r_w;
            h_prev = h_w;
            let hands = grasp.hands_w(material.width_m, &h_w);
            let body_cfg = body_of(pose);
            for shot in 0..d.shots as usize {
                let seed = mix(gseed, (pose * d.shots as usize + shot) as u64);
                let camera = r_w * self.flange_to_r_inv * self.flange_to_camera(seed);
                let floor_z = world.floor_z_m + d.floor_z_jitter_m * (2.0 * unit_interval(mix(seed, FLOOR_STREAM)) - 1.0);
                let floor: OwnedMesh = floor_mesh(floor_z, world.floor_reflectivity);
                let body = body_cfg.meshes(&h_w, hands, floor_z);
                let meshes = scene(&ply, &floor, &body);
                self.renderer
                    .render(&camera, &meshes, &sensor(seed), seed, &mut self.image)
                    .map_err(|source| DatasetError::Camera {
                        grasp: gname.clone(),
                        pose,
                        source,
                    })?;
                let rel = format!("frames/{}/{:06}-{}.png", grasp.name, pose, shot);
                let path = out.join(&rel);
                let tmp = path.with_extension("png.tmp");
                self.image.write_png(&tmp).map_err(|source| DatasetError::Camera {
                    grasp: gname.clone(),
                    pose,
                    source,
                })?;
                fs::rename(&tmp, &path).map_err(io_err(&path))?;
                lines.push_str(
                    &LabelRow {
                        frame: rel,
                        grasp: grasp.name.clone(),
                        pose: pose as u64,
                        shot: shot as u32,
                        deformation: def,
                    }
                    .line(),
                );
                tick();
            }
        }
        let tmp = part.with_extension("tmp");
        let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(lines.as_bytes()).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
        fs::rename(&tmp, part).map_err(io_err(part))?;
        Ok(())
    }
}

/// Reads `labels.csv` of a dataset (the one reader, `plyfollow_tools::dataset::read_labels`).
pub fn read_labels(dir: &Path) -> Result<Vec<LabelRow>, plyfollow_tools::dataset::DatasetError> {
    plyfollow_tools::dataset::read_labels(&dir.join("labels.csv"))
}

/// Counts of a dataset per grasp configuration, for a summary table.
pub fn summary(rows: &[LabelRow]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for r in rows {
        *m.entry(r.grasp.clone()).or_insert(0) += 1;
    }
    m
}
