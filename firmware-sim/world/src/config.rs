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
