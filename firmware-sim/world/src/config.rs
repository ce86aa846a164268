//! The simulator's configuration: the `[sim]` table of `config/sim.toml` (with the cell name at
//! the top level; the file's other tables are plyfollow's own, `plyfollow_io::config`, and are
//! checked here too, so a file `plyfollow-sim` accepts is one `plyfollow run` accepts).
//!
//! Every table and key is optional (the defaults are a 60×90 cm prepreg ply held by a UR e-series
//! arm and seen by an Azure Kinect in WFOV 2×2 binned mode); unknown keys are errors. Loading
//! errors name the file and the key.

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Vector3};
use plyfollow_core::{Deformation, PoseVec};
use serde::{Deserialize, Serialize};

use crate::camera::{self, Intrinsics, SensorModel};
use crate::person::Body;
use crate::ply::{GraspConfig, Material, PlyConfig};
use crate::ur::{FaultSchedule, UrConfig};
use plyfollow_tools::dataset::grid::PoseGrid;

/// The `[sim]` table (and the file's `cell`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// The cell name: keys live under `plyfollow/<cell>` (the file's top-level `cell`).
    #[serde(skip)]
    pub cell: String,
    /// The seed of every random thing in the world (sensor noise, dark spots).
    pub seed: u64,
    /// The person's scenario: a file `<scenarios_dir>/<name>.toml`.
    pub scenario: String,
    /// Where scenarios live, relative to this file's folder.
    pub scenarios_dir: PathBuf,
    /// The emulated controller.
    pub robot: UrConfig,
    /// The ply.
    pub ply: PlySection,
    /// The depth camera.
    pub camera: CameraSection,
    /// The rest of the cell.
    pub world: WorldSection,
    /// Faults to inject, at virtual times from the start.
    pub faults: FaultSchedule,
    /// Synthetic dataset generation.
    pub dataset: DatasetSection,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            cell: plyfollow_io::keys::DEFAULT_CELL.to_owned(),
            seed: 1,
            scenario: "stand_still".to_owned(),
            scenarios_dir: PathBuf::from("scenarios"),
            robot: UrConfig::default(),
            ply: PlySection::default(),
            camera: CameraSection::default(),
            world: WorldSection::default(),
            faults: FaultSchedule::default(),
            dataset: DatasetSection::default(),
        }
    }
}

/// The simulator's part of the SIL file: `cell` and `[sim]`. The other tables are plyfollow's
/// own; `plyfollow_io::config` checks them, and refuses unknown top-level keys, on the same text
/// ([`SimConfig::parse`]), so they are not listed (nor refused) here.
#[derive(Debug, Deserialize)]
struct SilFile {
    #[serde(default = "default_cell")]
    cell: String,
    #[serde(default)]
    sim: SimConfig,
}

fn default_cell() -> String {
    plyfollow_io::keys::DEFAULT_CELL.to_owned()
}

/// Applies one `dotted.key=VALUE` to a parsed file; the error is (key, problem).
fn apply_set(table: &mut toml::Table, set: &str) -> Result<(), (String, String)> {
    let Some((key, value)) = set.split_once('=') else {
        return Err((set.to_owned(), "expected KEY=VALUE".to_owned()));
    };
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err((key.to_owned(), "an empty part in the dotted key".to_owned()));
    }
    let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {}", value.trim()))
        .map_err(|e| (key.to_owned(), format!("the value is not TOML: {}", e.message())))?
        .remove("v")
        .ok_or_else(|| (key.to_owned(), "no value".to_owned()))?;
    let (last, path) = parts.split_last().ok_or_else(|| (key.to_owned(), "no key".to_owned()))?;
    let mut at = table;
    for (k, p) in path.iter().enumerate() {
        let next = at.entry((*p).to_owned()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        at = next
            .as_table_mut()
            .ok_or_else(|| (parts[..=k].join("."), "is a value, not a table".to_owned()))?;
    }
    at.insert((*last).to_owned(), value);
    Ok(())
}

/// `[ply]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlySection {
    /// A material preset: `prepreg`, `prepreg_stiff`, `cotton` or `cotton_60x90`.
    pub material: String,
    /// A material of your own; when given it replaces the preset.
    pub custom_material: Option<Material>,
    /// A grasp preset `g1` … `g9` (the paper's Fig. 6).
    pub grasp: String,
    /// A grasp of your own; when given it replaces the preset.
    pub custom_grasp: Option<GraspConfig>,
    /// The reference deformation state; by default `(0, rest_span, 0, 0, 0)` of the material.
    pub rest: Option<Deformation>,
    /// Numerical settings.
    pub model: PlyConfig,
}

impl PlySection {
    /// Uses the material preset `name` (a preset given this way replaces a custom material).
    pub fn use_material_preset(&mut self, name: &str) {
        self.material = name.to_owned();
        self.custom_material = None;
    }
}

impl Default for PlySection {
    fn default() -> Self {
        PlySection {
            material: "prepreg".to_owned(),
            custom_material: None,
            grasp: "g5".to_owned(),
            custom_grasp: None,
            rest: None,
            model: PlyConfig::default(),
        }
    }
}

/// `[camera]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSection {
    /// An intrinsics preset: `nfov_2x2binned` or `wfov_2x2binned`.
    pub preset: String,
    /// Intrinsics of your own; when given they replace the preset.
    pub intrinsics: Option<Intrinsics>,
    /// Noise, range and dropouts.
    pub sensor: SensorModel,
    /// Frames per second.
    pub rate_hz: f64,
    /// From exposure to publication, milliseconds (frames are stamped at exposure).
    pub delay_ms: f64,
    /// The camera's position in the flange frame, metres.
    pub eye: [f64; 3],
    /// A point the optical axis passes through, in the flange frame, metres.
    pub target: [f64; 3],
    /// Render depth frames. Off: no frame is rendered or published on `camera/depth`, only the
    /// truth on `sim/truth` at the camera's rate (for runs whose estimate is the truth stand-in),
    /// and the ply is not simulated (nothing would see it).
    pub render: bool,
}

impl Default for CameraSection {
    fn default() -> Self {
        CameraSection {
            preset: "wfov_2x2binned".to_owned(),
            intrinsics: None,
            sensor: SensorModel::default(),
            rate_hz: 30.0,
            delay_ms: 45.0,
            eye: [0.0, 0.0, 0.45],
            target: [0.0, 0.35, -0.25],
            render: true,
        }
    }
}

/// `[world]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldSection {
    /// The fixed pose of R in the flange frame (the gripper's grasp point).
    pub flange_to_r: PoseVec,
    /// Height of the floor in the base frame, metres.
    pub floor_z_m: f64,
    /// The person's body.
    pub body: Body,
    /// Reflectivity of the floor, 0..1.
    pub floor_reflectivity: f64,
}

impl Default for WorldSection {
    fn default() -> Self {
        WorldSection {
            flange_to_r: PoseVec::IDENTITY,
            floor_z_m: -0.60,
            body: Body::default(),
            floor_reflectivity: 0.0,
        }
    }
}

/// `[dataset]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DatasetSection {
    /// The grid of poses, relative to the rest state.
    pub grid: PoseGrid,
    /// The share of the grid's poses visited per grasp configuration (the paper found 25 % enough).
    pub fraction: f64,
    /// Shots per pose, each with its own noise.
    pub shots: u32,
    /// The grasp configurations, by preset name.
    pub grasps: Vec<String>,
    /// Poses per unit of work (a unit is the grain of parallelism and of resuming).
    pub chunk_poses: usize,
    /// Virtual time the robot takes to move between neighbouring poses, seconds (the paper: 0.2 s).
    pub move_time_s: f64,
    /// Longest settling after a move, seconds of virtual time.
    pub settle_max_s: f64,
    /// Settled when no particle moves faster than this, m/s.
    pub settle_speed_m_s: f64,
    /// Whether the person's body is drawn (the paper's rig holds the ply with a frame, not a person).
    pub body_visible: bool,
    /// Each frame's floor is `world.floor_z_m` plus a seeded uniform offset in ±this, metres.
    /// With one floor height a CNN learns the floor's distance as a cue for z, and reads a
    /// robot that has lifted (the floor further away) as a ply pushed down.
    pub floor_z_jitter_m: f64,
    /// Each pose rolls the robot and the person together about H's y axis (the line from the
    /// robot's edge to the person's) by a seeded uniform angle in ±this, degrees; the label,
    /// which is relative, is unchanged. With 0 the robot alone rolls (H stays level), so the
    /// floor's slant in the image tells a CNN the label's ry — a cue that a person who rolls the
    /// ply, with the robot level, does not give.
    pub shared_roll_deg: f64,
    /// Each frame's camera sits off its configured mounting (`camera.eye`) by a seeded uniform
    /// offset in ±this per axis of the flange frame, metres (a mounting error).
    pub camera_offset_jitter_m: f64,
    /// Each frame's camera is turned from its configured mounting by a seeded rotation vector
    /// with components uniform in ±this about its own axes, degrees (a mounting error).
    pub camera_angle_jitter_deg: f64,
    /// Each frame's flying-pixel probability (`camera.sensor.flying_pixel_probability`) is drawn
    /// uniformly in [0, this] (seeded); 0: the sensor's own value for every frame.
    pub flying_pixels_up_to: f64,
    /// Each pose's person is another: the hands' height above the floor (`world.body.hand_height_m`)
    /// and the torso's distance behind them (`world.body.torso_distance_m`) each off by a seeded
    /// uniform offset in ±this, metres (the torso at least 0.05 m behind the hands).
    pub body_jitter_m: f64,
    /// Each unit of work (`chunk_poses` poses) cuts the ply wider or narrower by a seeded uniform
    /// factor in 1 ± this (0.1: ±10 %; only the width, the rest is the material's).
    pub ply_width_jitter: f64,
    /// Worker threads (0 = one per core).
    pub threads: usize,
}

impl Default for DatasetSection {
    fn default() -> Self {
        DatasetSection {
            grid: PoseGrid::default(),
            fraction: 0.25,
            shots: 2,
            grasps: GraspConfig::presets().into_iter().map(|g| g.name).collect(),
            chunk_poses: 32,
            move_time_s: 0.2,
            settle_max_s: 1.0,
            settle_speed_m_s: 0.002,
            body_visible: false,
            floor_z_jitter_m: 0.20,
            shared_roll_deg: 0.0,
            camera_offset_jitter_m: 0.0,
            camera_angle_jitter_deg: 0.0,
            flying_pixels_up_to: 0.0,
            body_jitter_m: 0.0,
            ply_width_jitter: 0.0,
            threads: 0,
        }
    }
}

/// A configuration that cannot be used: the same error as plyfollow's own tables (one type
/// for one file).
pub use plyfollow_io::config::ConfigError;

/// The configuration resolved into what the world is built from.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The file as written.
    pub config: SimConfig,
    /// The file it came from (for messages), if any.
    pub path: PathBuf,
    /// The folder scenarios are loaded from.
    pub scenarios_dir: PathBuf,
    /// The ply's material.
    pub material: Material,
    /// The person's grasp.
    pub grasp: GraspConfig,
    /// The reference deformation.
    pub rest: Deformation,
    /// The camera's intrinsics.
    pub intrinsics: Intrinsics,
    /// The camera's pose in the flange frame (OpenCV axes).
    pub flange_to_camera: Isometry3<f64>,
    /// R's pose in the flange frame.
    pub flange_to_r: Isometry3<f64>,
}

impl Resolved {
    /// The TCP pose the robot starts at (`robot.initial_position_m`, `robot.initial_rotation_vector_rad`).
    pub fn initial_tcp(&self) -> Isometry3<f64> {
        let r = &self.config.robot;
        PoseVec {
            translation: r.initial_position_m,
            rotation_vector: r.initial_rotation_vector_rad,
        }
        .to_isometry()
    }
}

impl SimConfig {
    /// Reads and checks a file.
    pub fn load(path: &Path) -> Result<Resolved, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Reads a file, replaces or adds keys given as `dotted.key=VALUE` (VALUE in TOML syntax,
    /// e.g. `sim.camera.sensor.noise_a_mm=1.0` or `sim.world.body={ hand_height_m = 1.2 }`),
    /// then checks the result as [`SimConfig::load`] does; errors name the file and the key.
    pub fn load_with(path: &Path, sets: &[String]) -> Result<Resolved, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        if sets.is_empty() {
            return Self::parse(&text, path);
        }
        let mut table: toml::Table = toml::from_str(&text).map_err(|source| ConfigError::Parse {
            path: path.to_owned(),
            source,
        })?;
        for set in sets {
            apply_set(&mut table, set).map_err(|(key, problem)| ConfigError::Invalid {
                path: path.to_owned(),
                key,
                problem: format!("--set {set}: {problem}"),
            })?;
        }
        let text = toml::to_string(&table).map_err(|e| ConfigError::Invalid {
            path: path.to_owned(),
            key: "--set".to_owned(),
            problem: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks TOML text (the whole file: `cell`, plyfollow's tables and `[sim]`);
    /// `path` names it in messages and anchors `scenarios_dir`.
    pub fn parse(text: &str, path: &Path) -> Result<Resolved, ConfigError> {
        let file: SilFile = toml::from_str(text).map_err(|source| ConfigError::Parse {
            path: path.to_owned(),
            source,
        })?;
        plyfollow_io::config::Config::parse(text, path)?;
        let mut config = file.sim;
        config.cell = file.cell;
        config.resolve(path)
    }

    /// Checks the values and resolves presets.
    pub fn resolve(self, path: &Path) -> Result<Resolved, ConfigError> {
        let invalid = |key: &str, problem: String| ConfigError::Invalid {
            path: path.to_owned(),
            key: if key == "cell" { key.to_owned() } else { format!("sim.{key}") },
            problem,
        };
        plyfollow_io::Keys::for_cell(&self.cell).map_err(|e| invalid("cell", e.to_string()))?;
        self.robot.validate().map_err(|e| invalid("robot", e.to_string()))?;
        let material = match &self.ply.custom_material {
            Some(m) => m.clone(),
            None => Material::preset(&self.ply.material).ok_or_else(|| {
                invalid(
                    "ply.material",
                    format!(
                        "unknown material {:?}; presets: {}",
                        self.ply.material,
                        Material::PRESET_NAMES.join(", ")
                    ),
                )
            })?,
        };
        material.validate().map_err(|e| invalid("ply.material", e.to_string()))?;
        let grasp = match &self.ply.custom_grasp {
            Some(g) => g.clone(),
            None => GraspConfig::preset(&self.ply.grasp)
                .ok_or_else(|| invalid("ply.grasp", format!("unknown grasp {:?}; presets: g1 … g9", self.ply.grasp)))?,
        };
        grasp.validate().map_err(|e| invalid("ply.grasp", e.to_string()))?;
        self.ply.model.validate().map_err(|e| invalid("ply.model", e.to_string()))?;
        let rest = self.ply.rest.unwrap_or(Deformation::new(0.0, material.rest_span_m, 0.0, 0.0, 0.0));
        if let Some(axis) = rest.first_non_finite() {
            return Err(invalid("ply.rest", format!("{axis} is not a finite number")));
        }
        let intrinsics = match &self.camera.intrinsics {
            Some(i) => *i,
            None => Intrinsics::preset(&self.camera.preset).map_err(|e| invalid("camera.preset", e.to_string()))?,
        };
        intrinsics.validate().map_err(|e| invalid("camera.intrinsics", e.to_string()))?;
        self.camera.sensor.validate().map_err(|e| invalid("camera.sensor", e.to_string()))?;
        let c = &self.camera;
        if !(c.rate_hz.is_finite() && c.rate_hz > 0.0 && c.rate_hz <= 200.0) {
            return Err(invalid("camera.rate_hz", format!("{} must be in (0, 200] Hz", c.rate_hz)));
        }
        if !(c.delay_ms.is_finite() && (0.0..=1000.0).contains(&c.delay_ms)) {
            return Err(invalid("camera.delay_ms", format!("{} must be in [0, 1000] ms", c.delay_ms)));
        }
        let eye = Point3::from(c.eye);
        let target = Point3::from(c.target);
        let flange_to_camera =
            camera::look_at(eye, target, Vector3::z()).map_err(|e| invalid("camera.eye / camera.target", e.to_string()))?;
        if !self.world.flange_to_r.is_finite() {
            return Err(invalid("world.flange_to_r", "not finite".to_owned()));
        }
        if !self.world.floor_z_m.is_finite() {
            return Err(invalid("world.floor_z_m", format!("{} is not finite", self.world.floor_z_m)));
        }
        if !(0.0..=1.0).contains(&self.world.floor_reflectivity) {
            return Err(invalid(
                "world.floor_reflectivity",
                format!("{} must be in [0, 1]", self.world.floor_reflectivity),
            ));
        }
        let d = &self.dataset;
        d.grid.validate().map_err(|e| invalid("dataset.grid", e.to_string()))?;
        if !(d.fraction.is_finite() && d.fraction > 0.0 && d.fraction <= 1.0) {
            return Err(invalid("dataset.fraction", format!("{} must be in (0, 1]", d.fraction)));
        }
        if d.shots == 0 || d.shots > 100 {
            return Err(invalid("dataset.shots", format!("{} must be in 1..=100", d.shots)));
        }
        if d.grasps.is_empty() {
            return Err(invalid("dataset.grasps", "empty: name at least one of g1 … g9".to_owned()));
        }
        for g in &d.grasps {
            if GraspConfig::preset(g).is_none() {
                return Err(invalid("dataset.grasps", format!("unknown grasp {g:?}; presets: g1 … g9")));
            }
        }
        if d.chunk_poses == 0 {
            return Err(invalid("dataset.chunk_poses", "must be at least 1".to_owned()));
        }
        for (key, v, lo, hi) in [
            ("dataset.move_time_s", d.move_time_s, 0.0, 10.0),
            ("dataset.settle_max_s", d.settle_max_s, 0.0, 60.0),
            ("dataset.settle_speed_m_s", d.settle_speed_m_s, 1e-6, 1.0),
            ("dataset.floor_z_jitter_m", d.floor_z_jitter_m, 0.0, 0.5),
            ("dataset.shared_roll_deg", d.shared_roll_deg, 0.0, 45.0),
            ("dataset.camera_offset_jitter_m", d.camera_offset_jitter_m, 0.0, 0.1),
            ("dataset.camera_angle_jitter_deg", d.camera_angle_jitter_deg, 0.0, 15.0),
            ("dataset.flying_pixels_up_to", d.flying_pixels_up_to, 0.0, 1.0),
            ("dataset.body_jitter_m", d.body_jitter_m, 0.0, 0.3),
            ("dataset.ply_width_jitter", d.ply_width_jitter, 0.0, 0.3),
        ] {
            if !(v.is_finite() && v >= lo && v <= hi) {
                return Err(invalid(key, format!("{v} must be in [{lo}, {hi}]")));
            }
        }
        let base = path.parent().unwrap_or(Path::new("."));
        let scenarios_dir = base.join(&self.scenarios_dir);
        Ok(Resolved {
            scenarios_dir,
            material,
            grasp,
            rest,
            intrinsics,
            flange_to_camera,
            flange_to_r: self.world.flange_to_r.to_isometry(),
            path: path.to_owned(),
            config: self,
        })
    }
}
