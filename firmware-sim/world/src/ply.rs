//! Cloth model of the ply held between the robot's gripper and the person's hands.
//!
//! The ply is a regular grid of particles in material coordinates `(u, v)`: `u` runs along the held
//! edges from the edge's centre (R's and H's `x`), `v` from the robot's edge (`v = 0`) to the
//! person's edge (`v = length`). It is simulated with XPBD ("extended position-based dynamics",
//! Macklin et al. 2016) in the "small steps" form (Macklin et al. 2019): short substeps (0.5 ms by
//! default) with one Gauss-Seidel pass each. Constraints:
//!
//! - **stretch**: distance constraints between grid neighbours along `u` and `v`;
//! - **shear**: at one corner of every cell the dot product of the cell's two edges (≈ γ·du·dv for
//!   a shear strain γ). Unlike diagonal springs it does not resist stretch, so an over-stretched
//!   ply (stretch constraints that cannot all be met) does not fight its shear constraints and
//!   jitter;
//! - **bend**: the discrete curvature `x[i-1] - 2 x[i] + x[i+1]` of every three consecutive
//!   particles along a grid line is driven to zero (a linear, isometric bending model: solved
//!   exactly per constraint, no square root).
//!
//! The compliances come from continuum constants per unit width (see [`Material`]), so the
//! behaviour depends little on the cell size. Held particles follow the grasp frames rigidly: on
//! the robot's edge those under the gripper, on the person's edge those between the hands (the
//! paper: "the portion of material between them can be considered rigid"). Both grips also clamp
//! the ply's tangent (a held "ghost" particle one cell outside the ply enters the bending
//! constraints), so the ply leaves the gripper along R's `+y` and the hands along H's `-y`, bending
//! into the drape within about a bending length; [`PlyConfig::clamp_robot_edge`] and
//! [`PlyConfig::clamp_person_edge`] switch that off.
//!
//! Forces: gravity `(0, 0, -9.81)` m/s² in W, a linear velocity damping
//! ([`Material::damping_per_s`]) and quadratic air drag on the velocity normal to the sheet
//! ([`Material::air_drag_coefficient`]). There is no collision, neither with the world nor with
//! itself.
//!
//! Constraints are stored in colour groups (no two constraints of a group share a particle), which
//! lets the CPU overlap consecutive projections; the sweep order is fixed. Everything is
//! deterministic: no threads, no clock, no randomness.
//!
//! Behaviour worth knowing: the ply is practically inextensible, so driving the grasps farther
//! apart than its length makes the stretch constraints infeasible; the ply then lies taut on the
//! chord and stays bounded, but snapping taut at speed whips the free corners (several m/s for a
//! moment, decaying with the damping), as an inextensible sheet would.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Gravity in the world frame W, m/s².
pub const GRAVITY_M_S2: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

/// Density of air, kg/m³ (for [`Material::air_drag_coefficient`]).
pub const AIR_DENSITY_KG_M3: f64 = 1.2;

/// The largest `dt_s` one [`Ply::step`] call accepts, seconds (bounds the work per call).
pub const MAX_STEP_S: f64 = 1.0;

/// The step length [`Ply::settle`] advances by, seconds.
pub const SETTLE_STEP_S: f64 = 0.002;

/// How long the maximum particle speed must stay below the tolerance for [`Ply::settle`] to call
/// the ply settled, seconds.
pub const SETTLE_WINDOW_S: f64 = 0.1;

/// The most particles a grid may have (bounds memory and work per step).
pub const MAX_PARTICLES: usize = 100_000;

/// Errors of the ply model. Every variant names the offending value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlyError {
    /// A [`Material`] field is out of range or not finite.
    #[error("material `{name}`: field `{field}` = {value} is invalid ({reason})")]
    InvalidMaterial {
        /// The material's name.
        name: String,
        /// The field's name.
        field: &'static str,
        /// The value found.
        value: f64,
        /// What the value must be.
        reason: &'static str,
    },
    /// A [`GraspConfig`] field is out of range or not finite.
    #[error("grasp `{name}`: field `{field}` = {value} is invalid ({reason})")]
    InvalidGrasp {
        /// The grasp configuration's name.
        name: String,
        /// The field's name (or an expression of fields, e.g. `|offset| + spacing/2`).
        field: &'static str,
        /// The value found.
        value: f64,
        /// What the value must be.
        reason: &'static str,
    },
    /// A [`PlyConfig`] field is out of range or not finite (or the grid it gives is unusable).
    #[error("ply config: field `{field}` = {value} is invalid ({reason})")]
    InvalidConfig {
        /// The field's name.
        field: &'static str,
        /// The value found.
        value: f64,
        /// What the value must be.
        reason: &'static str,
    },
    /// A grasp pose has a non-finite translation or rotation.
    #[error("the {which} grasp pose is not finite: translation {translation:?}, rotation (quaternion ijkw) {rotation:?}")]
    NonFinitePose {
        /// `"robot"` or `"human"`.
        which: &'static str,
        /// The translation found, metres.
        translation: [f64; 3],
        /// The rotation found as a quaternion `[i, j, k, w]`.
        rotation: [f64; 4],
    },
    /// The time step is not finite, not positive or longer than [`MAX_STEP_S`].
    #[error("time step dt_s = {dt_s} is invalid (must be finite, > 0 and <= {max_s} s)")]
    InvalidTimeStep {
        /// The step found, seconds.
        dt_s: f64,
        /// The longest step allowed, seconds.
        max_s: f64,
    },
    /// A [`Ply::settle`] argument is invalid.
    #[error("settle: `{field}` = {value} is invalid (must be finite and > 0)")]
    InvalidSettle {
        /// The argument's name.
        field: &'static str,
        /// The value found.
        value: f64,
    },
    /// The simulation produced a non-finite position; the step was undone.
    #[error("the ply simulation diverged at t = {time_s} s (particle {particle}); the step was undone")]
    Diverged {
        /// Virtual time at the start of the failed step, seconds.
        time_s: f64,
        /// The first particle found non-finite.
        particle: usize,
    },
}

/// Mechanical and visual properties of a ply. Stiffnesses are continuum constants per unit width,
/// so they do not depend on the simulation's cell size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    /// Name (e.g. `"prepreg"`).
    pub name: String,
    /// Size along the held edges (R's and H's `x`), metres.
    pub width_m: f64,
    /// Size from the robot's edge to the person's edge (R's `y` at rest), metres.
    pub length_m: f64,
    /// Thickness, metres (the renderer may use it; the physics uses the constants below).
    pub thickness_m: f64,
    /// Mass per area, kg/m².
    pub areal_mass_kg_m2: f64,
    /// In-plane tensile (membrane) stiffness `E·t`, N/m. Real plies are practically inextensible;
    /// values above about 1e5 N/m all behave as inextensible at the default substep.
    pub stretch_stiffness_n_m: f64,
    /// In-plane shear stiffness `G·t`, N/m (a shear strain γ stores `G·t·γ²/2` per area).
    pub shear_stiffness_n_m: f64,
    /// Bending rigidity, N·m (moment per unit width per unit curvature; a curvature κ stores
    /// `B·κ²/2` per area). The cantilever "bending length" is `(B / (areal_mass·g))^(1/3)`.
    pub bend_stiffness_n_m: f64,
    /// Linear velocity damping rate, 1/s (air drag and internal friction in one number: a particle
    /// moving at speed `s` feels a deceleration `damping_per_s · s`).
    pub damping_per_s: f64,
    /// Drag coefficient of the sheet for air flowing normal to it (≈ 1.2 for a flat plate; 0: no
    /// air drag). A particle moving at `v_n` along the surface normal feels a deceleration
    /// `ρ_air · C_d · v_n² / (2 · areal_mass)`; this is what calms a light ply's flapping corners.
    pub air_drag_coefficient: f64,
    /// Specular reflectivity 0..1 for the depth camera (0: matte, no dropout; 1: mirror-like,
    /// dark spots where the ply is inclined to the camera).
    pub reflectivity: f64,
    /// The rest span: the `y` of H in R at the reference deformation state, metres. It is shorter
    /// than `length_m`, so the ply hangs with slack.
    pub rest_span_m: f64,
}

impl Material {
    /// The names [`Material::preset`] knows.
    pub const PRESET_NAMES: [&'static str; 4] = ["prepreg", "prepreg_stiff", "cotton", "cotton_60x90"];

    /// A preset by name: `"prepreg"` (the paper's 60×90 cm, 0.45 mm carbon-fibre prepreg, rest
    /// span 0.60 m), `"prepreg_stiff"` (a stiffer, heavier, more reflective prepreg of the same
    /// size), `"cotton"` (the 38×130 cm cotton fabric, rest span 1.05 m), `"cotton_60x90"` (that
    /// cotton cut to the prepreg's 60×90 cm with its 0.60 m rest span: the paper's Sec. 3.6 tests
    /// its prepreg model on a cotton ply of the same dimensions). `None` for other names.
    ///
    /// The areal masses follow from thickness × density (≈ 1.4 g/cm³ for uncured prepreg, a
    /// 150 g/m² cotton); the bending rigidities from a cantilever bending length of 7 cm
    /// (prepreg), 11 cm (prepreg_stiff) and 1.5 cm (cotton); the shear stiffnesses are of the order
    /// of KES measurements (cotton ≈ 30 N/m).
    #[must_use]
    pub fn preset(name: &str) -> Option<Material> {
        let bend = |areal: f64, bending_length_m: f64| areal * 9.81 * bending_length_m.powi(3);
        match name {
            "prepreg" => Some(Material {
                name: "prepreg".into(),
                width_m: 0.60,
                length_m: 0.90,
                thickness_m: 0.45e-3,
                areal_mass_kg_m2: 0.60,
                stretch_stiffness_n_m: 5.0e6,
                shear_stiffness_n_m: 2.0e3,
                bend_stiffness_n_m: bend(0.60, 0.07),
                damping_per_s: 1.0,
                air_drag_coefficient: 1.2,
                reflectivity: 0.5,
                rest_span_m: 0.60,
            }),
            "prepreg_stiff" => Some(Material {
                name: "prepreg_stiff".into(),
                width_m: 0.60,
                length_m: 0.90,
                thickness_m: 0.65e-3,
                areal_mass_kg_m2: 0.90,
                stretch_stiffness_n_m: 1.0e7,
                shear_stiffness_n_m: 1.0e4,
                bend_stiffness_n_m: bend(0.90, 0.11),
                damping_per_s: 1.0,
                air_drag_coefficient: 1.2,
                reflectivity: 0.8,
                rest_span_m: 0.60,
            }),
            "cotton" => Some(Material {
                name: "cotton".into(),
                width_m: 0.38,
                length_m: 1.30,
                thickness_m: 0.30e-3,
                areal_mass_kg_m2: 0.15,
                stretch_stiffness_n_m: 5.0e3,
                shear_stiffness_n_m: 30.0,
                bend_stiffness_n_m: bend(0.15, 0.015),
                damping_per_s: 2.0,
                air_drag_coefficient: 1.2,
                reflectivity: 0.0,
                rest_span_m: 1.05,
            }),
            "cotton_60x90" => Some(Material {
                name: "cotton_60x90".into(),
                width_m: 0.60,
                length_m: 0.90,
                rest_span_m: 0.60,
                ..Material::preset("cotton")?
            }),
            _ => None,
        }
    }

    /// Checks every field; the error names the first bad field and its value.
    pub fn validate(&self) -> Result<(), PlyError> {
        let err = |field: &'static str, value: f64, reason: &'static str| {
            Err(PlyError::InvalidMaterial {
                name: self.name.clone(),
                field,
                value,
                reason,
            })
        };
        let positive: [(&'static str, f64); 6] = [
            ("width_m", self.width_m),
            ("length_m", self.length_m),
            ("thickness_m", self.thickness_m),
            ("areal_mass_kg_m2", self.areal_mass_kg_m2),
            ("stretch_stiffness_n_m", self.stretch_stiffness_n_m),
            ("rest_span_m", self.rest_span_m),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return err(field, value, "must be finite and > 0");
            }
        }
        let non_negative: [(&'static str, f64); 4] = [
            ("shear_stiffness_n_m", self.shear_stiffness_n_m),
            ("bend_stiffness_n_m", self.bend_stiffness_n_m),
            ("damping_per_s", self.damping_per_s),
            ("air_drag_coefficient", self.air_drag_coefficient),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return err(field, value, "must be finite and >= 0");
            }
        }
        if !(0.0..=1.0).contains(&self.reflectivity) {
            return err("reflectivity", self.reflectivity, "must be in 0..=1");
        }
        Ok(())
    }
}

/// Where the person holds their edge of the ply, as fractions of the ply's width: the hands are at
/// `u = (offset ± spacing/2) · width` along the edge, `u = 0` being the edge's centre (H's origin).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspConfig {
    /// Name (e.g. `"g5"`).
    pub name: String,
    /// Distance between the hands, fraction of the ply width (0..=1).
    pub spacing: f64,
    /// Position of the midpoint between the hands, fraction of the ply width from the edge's
    /// centre (positive towards `+x`).
    pub offset: f64,
}

impl GraspConfig {
    /// The hand spacings of [`GraspConfig::presets`] (narrow, medium, wide), fractions of the width.
    pub const PRESET_SPACINGS: [f64; 3] = [0.33, 0.50, 0.67];
    /// The offsets of [`GraspConfig::presets`] (left, centre, right), fractions of the width.
    pub const PRESET_OFFSETS: [f64; 3] = [-0.15, 0.0, 0.15];

    /// The nine grasp configurations of the paper's Fig. 6 as a 3×3 grid, named `"g1"`..`"g9"`
    /// row-major: rows are the spacings (narrow, medium, wide), columns the offsets (left, centre,
    /// right); `g1` = narrow/left, `g5` = medium/centre, `g9` = wide/right.
    #[must_use]
    pub fn presets() -> Vec<GraspConfig> {
        let mut out = Vec::with_capacity(9);
        for (row, spacing) in Self::PRESET_SPACINGS.iter().enumerate() {
            for (col, offset) in Self::PRESET_OFFSETS.iter().enumerate() {
                out.push(GraspConfig {
                    name: format!("g{}", row * 3 + col + 1),
                    spacing: *spacing,
                    offset: *offset,
                });
            }
        }
        out
    }

    /// One of [`GraspConfig::presets`] by name, `None` for other names.
    #[must_use]
    pub fn preset(name: &str) -> Option<GraspConfig> {
        Self::presets().into_iter().find(|g| g.name == name)
    }

    /// Checks that the hands lie on the ply (`|offset| + spacing/2 <= 0.5`) and H's origin between
    /// them (`|offset| <= spacing/2`); the error names the bad value.
    pub fn validate(&self) -> Result<(), PlyError> {
        const TOL: f64 = 1e-9;
        let err = |field: &'static str, value: f64, reason: &'static str| {
            Err(PlyError::InvalidGrasp {
                name: self.name.clone(),
                field,
                value,
                reason,
            })
        };
        if !(self.spacing.is_finite() && self.spacing > 0.0 && self.spacing <= 1.0) {
            return err("spacing", self.spacing, "must be finite and in (0, 1]");
        }
        if !self.offset.is_finite() {
            return err("offset", self.offset, "must be finite");
        }
        let outer = self.offset.abs() + 0.5 * self.spacing;
        if outer > 0.5 + TOL {
            return err("|offset| + spacing/2", outer, "a hand is off the ply: must be <= 0.5");
        }
        if self.offset.abs() > 0.5 * self.spacing + TOL {
            return err(
                "offset",
                self.offset,
                "H's origin (u = 0) must lie between the hands: |offset| <= spacing/2",
            );
        }
        Ok(())
    }

    /// The hands' positions `(u_left, u_right)` along the edge for a ply of width `width_m`, metres.
    #[must_use]
    pub fn hands_u_m(&self, width_m: f64) -> (f64, f64) {
        (
            (self.offset - 0.5 * self.spacing) * width_m,
            (self.offset + 0.5 * self.spacing) * width_m,
        )
    }

    /// The hands' points in W for H at `human_grasp` (on H's x axis, at [`GraspConfig::hands_u_m`]).
    #[must_use]
    pub fn hands_w(&self, width_m: f64, human_grasp: &Isometry3<f64>) -> [Point3<f64>; 2] {
        let (l, r) = self.hands_u_m(width_m);
        [human_grasp * Point3::new(l, 0.0, 0.0), human_grasp * Point3::new(r, 0.0, 0.0)]
    }
}

/// Numerical settings of the ply model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlyConfig {
    /// Target cell size, metres; the grid has an odd number of columns (so `u = 0` is a grid
    /// line) and cells as close to this as the ply's size allows.
    pub cell_size_m: f64,
    /// Width of the gripper's jaws on the robot's edge, centred at `u = 0`, metres (clamped to the
    /// ply's width). Particles with `|u| <= gripper_width_m / 2` are held.
    pub gripper_width_m: f64,
    /// Longest substep, seconds; every [`Ply::step`] is split into equal substeps no longer than
    /// this.
    pub max_substep_s: f64,
    /// Solver iterations per substep (XPBD "small steps": 1 with short substeps).
    pub iterations: u32,
    /// Extra velocity damping while [`Ply::settle`] runs, 1/s (the static shape does not depend
    /// on damping; this only makes settling quicker).
    pub settle_damping_per_s: f64,
    /// Whether the gripper clamps the ply's tangent (the ply leaves the jaws along R's `+y`).
    pub clamp_robot_edge: bool,
    /// Whether the hands clamp the ply's tangent (the ply leaves the hands along H's `-y`).
    pub clamp_person_edge: bool,
}

impl Default for PlyConfig {
    fn default() -> Self {
        PlyConfig {
            cell_size_m: 0.03,
            gripper_width_m: 0.30,
            max_substep_s: 0.0005,
            iterations: 1,
            settle_damping_per_s: 8.0,
            clamp_robot_edge: true,
            clamp_person_edge: true,
        }
    }
}

impl PlyConfig {
    /// Checks every field; the error names the first bad field and its value.
    pub fn validate(&self) -> Result<(), PlyError> {
        let err = |field: &'static str, value: f64, reason: &'static str| Err(PlyError::InvalidConfig { field, value, reason });
        if !(self.cell_size_m.is_finite() && (0.002..=1.0).contains(&self.cell_size_m)) {
            return err("cell_size_m", self.cell_size_m, "must be in 0.002..=1.0");
        }
        if !(self.gripper_width_m.is_finite() && self.gripper_width_m > 0.0) {
            return err("gripper_width_m", self.gripper_width_m, "must be finite and > 0");
        }
        if !(self.max_substep_s.is_finite() && (1e-5..=0.01).contains(&self.max_substep_s)) {
            return err("max_substep_s", self.max_substep_s, "must be in 1e-5..=0.01");
        }
        if !(1..=100).contains(&self.iterations) {
            return err("iterations", f64::from(self.iterations), "must be in 1..=100");
        }
        if !(self.settle_damping_per_s.is_finite() && self.settle_damping_per_s >= 0.0) {
            return err("settle_damping_per_s", self.settle_damping_per_s, "must be finite and >= 0");
        }
        Ok(())
    }
}

/// The outcome of [`Ply::settle`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SettleReport {
    /// Virtual time simulated, seconds.
    pub time_s: f64,
    /// The largest particle speed at the end, m/s.
    pub max_speed_m_s: f64,
    /// Whether the largest speed stayed below the tolerance for [`SETTLE_WINDOW_S`] before
    /// `max_time_s` ran out.
    pub converged: bool,
}

/// A distance constraint between two particles.
#[derive(Debug, Clone, Copy)]
struct Distance {
    i: u32,
    j: u32,
    rest_m: f64,
    /// Compliance (1 / spring constant), m/N.
    compliance: f64,
}

/// A shear constraint `(x[p] - x[o])·(x[q] - x[o]) · norm = 0` at corner `o` of a cell.
#[derive(Debug, Clone, Copy)]
struct Shear {
    o: u32,
    p: u32,
    q: u32,
    /// Compliance of the (dimensionless) constraint, 1/(N·m).
    compliance: f64,
    /// `1 / (du·dv)`, 1/m².
    norm: f64,
}

/// A bending constraint `x[i] - 2 x[j] + x[k] = 0`.
#[derive(Debug, Clone, Copy)]
struct Bend {
    i: u32,
    j: u32,
    k: u32,
    /// Compliance per component, m/N.
    compliance: f64,
}

/// Where a held particle sits in its grasp frame.
#[derive(Debug, Clone, Copy)]
struct Held {
    particle: u32,
    local: Point3<f64>,
    robot: bool,
}

/// The simulated ply. Create with [`Ply::new`], advance with [`Ply::step`] or [`Ply::settle`], read
/// the surface with [`Ply::vertices`] and [`Ply::triangles`].
#[derive(Debug, Clone)]
pub struct Ply {
    material: Material,
    grasp: GraspConfig,
    config: PlyConfig,
    nu: usize,
    nv: usize,
    du_m: f64,
    dv_m: f64,
    /// Positions in W: the `nu·nv` grid particles, then the ghost particles of the clamps.
    x: Vec<Point3<f64>>,
    x_prev: Vec<Point3<f64>>,
    vel: Vec<Vector3<f64>>,
    /// Unit normals of the grid particles, refreshed at the start of every step.
    normals: Vec<Vector3<f64>>,
    inv_mass: Vec<f64>,
    held_mask: Vec<bool>,
    held: Vec<Held>,
    distances: Vec<Distance>,
    shears: Vec<Shear>,
    bends: Vec<Bend>,
    lambda_dist: Vec<f64>,
    lambda_shear: Vec<f64>,
    lambda_bend: Vec<Vector3<f64>>,
    triangles: Vec<[u32; 3]>,
    robot_pose: Isometry3<f64>,
    human_pose: Isometry3<f64>,
    time_s: f64,
    max_speed_m_s: f64,
    // Backup for undoing a diverged step.
    backup_x: Vec<Point3<f64>>,
    backup_vel: Vec<Vector3<f64>>,
}

fn check_pose(which: &'static str, pose: &Isometry3<f64>) -> Result<(), PlyError> {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion().coords;
    if t.iter().all(|c| c.is_finite()) && q.iter().all(|c| c.is_finite()) {
        Ok(())
    } else {
        Err(PlyError::NonFinitePose {
            which,
            translation: [t.x, t.y, t.z],
            rotation: [q.x, q.y, q.z, q.w],
        })
    }
}

/// Translation lerp and quaternion nlerp (shortest path); exact at `t = 0` and `t = 1`.
fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    if t >= 1.0 {
        return *b;
    }
    let tr = a.translation.vector.lerp(&b.translation.vector, t);
    let qa = a.rotation.quaternion().coords;
    let mut qb = b.rotation.quaternion().coords;
    if qa.dot(&qb) < 0.0 {
        qb = -qb;
    }
    // |qa·(1-t) + qb·t| >= 1/sqrt(2) since qa·qb >= 0: never degenerate.
    let q = UnitQuaternion::from_quaternion(Quaternion::from(qa.lerp(&qb, t)));
    Isometry3::from_parts(Translation3::from(tr), q)
}

/// A parabolic drape from `p0` to `p1` of arc length `length` (straight if the chord is longer),
/// sagging along gravity; returns `n` points equally spaced in arc length.
fn drape(p0: &Point3<f64>, p1: &Point3<f64>, length: f64, n: usize) -> Vec<Point3<f64>> {
    const SEG: usize = 64;
    let chord = p1 - p0;
    let chord_len = chord.norm();
    let down = GRAVITY_M_S2.normalize();
    let sag_dir = if chord_len > 1e-9 {
        let c = chord / chord_len;
        let perp = down - c * c.dot(&down);
        if perp.norm() > 1e-6 { perp.normalize() } else { Vector3::x() }
    } else {
        down
    };
    let curve = |a: f64, t: f64| p0 + chord * t + sag_dir * (4.0 * a * t * (1.0 - t));
    let arc = |a: f64| {
        let mut s = 0.0;
        let mut prev = curve(a, 0.0);
        for k in 1..=SEG {
            let p = curve(a, k as f64 / SEG as f64);
            s += (p - prev).norm();
            prev = p;
        }
        s
    };
    let mut a = 0.0;
    if chord_len < length {
        let (mut lo, mut hi) = (0.0, length);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if arc(mid) < length {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        a = 0.5 * (lo + hi);
    }
    // Arc-length table, then equal spacing.
    let pts: Vec<Point3<f64>> = (0..=SEG).map(|k| curve(a, k as f64 / SEG as f64)).collect();
    let mut cum = vec![0.0; SEG + 1];
    for k in 1..=SEG {
        cum[k] = cum[k - 1] + (pts[k] - pts[k - 1]).norm();
    }
    let total = cum[SEG];
    let mut out = Vec::with_capacity(n);
    let mut seg = 0;
    for i in 0..n {
        let s = total * i as f64 / (n - 1) as f64;
        while seg + 1 < SEG && cum[seg + 1] < s {
            seg += 1;
        }
        let span = cum[seg + 1] - cum[seg];
        let f = if span > 0.0 { ((s - cum[seg]) / span).clamp(0.0, 1.0) } else { 0.0 };
        out.push(pts[seg] + (pts[seg + 1] - pts[seg]) * f);
    }
    out
}

/// One Gauss-Seidel pass over distance constraints (XPBD; `accumulate` keeps the multipliers for
/// several iterations per substep).
fn solve_distances<'a>(
    x: &mut [Point3<f64>],
    w: &[f64],
    constraints: impl Iterator<Item = (&'a Distance, &'a mut f64)>,
    inv_h2: f64,
    accumulate: bool,
) {
    for (c, lambda) in constraints {
        let (i, j) = (c.i as usize, c.j as usize);
        let d = x[i] - x[j];
        let len = d.norm();
        if len < 1e-12 {
            continue;
        }
        let alpha = c.compliance * inv_h2;
        let (wi, wj) = (w[i], w[j]);
        let dl = if accumulate {
            let dl = (c.rest_m - len - alpha * *lambda) / (wi + wj + alpha);
            *lambda += dl;
            dl
        } else {
            (c.rest_m - len) / (wi + wj + alpha)
        };
        let corr = d * (dl / len);
        x[i] += corr * wi;
        x[j] -= corr * wj;
    }
}

/// One Gauss-Seidel pass over shear constraints.
fn solve_shears<'a>(
    x: &mut [Point3<f64>],
    w: &[f64],
    constraints: impl Iterator<Item = (&'a Shear, &'a mut f64)>,
    inv_h2: f64,
    accumulate: bool,
) {
    for (c, lambda) in constraints {
        let (o, p, q) = (c.o as usize, c.p as usize, c.q as usize);
        let e1 = x[p] - x[o];
        let e2 = x[q] - x[o];
        let value = e1.dot(&e2) * c.norm;
        // Gradients: ∂/∂p = e2·norm, ∂/∂q = e1·norm, ∂/∂o = -(e1 + e2)·norm.
        let gp = e2 * c.norm;
        let gq = e1 * c.norm;
        let go = -(gp + gq);
        let (wo, wp, wq) = (w[o], w[p], w[q]);
        let alpha = c.compliance * inv_h2;
        let denom = wo * go.norm_squared() + wp * gp.norm_squared() + wq * gq.norm_squared() + alpha;
        if denom <= 0.0 {
            continue;
        }
        let dl = if accumulate {
            let dl = (-value - alpha * *lambda) / denom;
            *lambda += dl;
            dl
        } else {
            -value / denom
        };
        x[o] += go * (wo * dl);
        x[p] += gp * (wp * dl);
        x[q] += gq * (wq * dl);
    }
}

/// One Gauss-Seidel pass over the (linear) bending constraints.
fn solve_bends<'a>(
    x: &mut [Point3<f64>],
    w: &[f64],
    constraints: impl Iterator<Item = (&'a Bend, &'a mut Vector3<f64>)>,
    inv_h2: f64,
    accumulate: bool,
) {
    for (c, lambda) in constraints {
        let (i, j, k) = (c.i as usize, c.j as usize, c.k as usize);
        let cv = x[i].coords - x[j].coords * 2.0 + x[k].coords;
        let alpha = c.compliance * inv_h2;
        let (wi, wj, wk) = (w[i], w[j], w[k]);
        let denom = wi + 4.0 * wj + wk + alpha;
        let dl = if accumulate {
            let dl = (-cv - *lambda * alpha) / denom;
            *lambda += dl;
            dl
        } else {
            -cv / denom
        };
        x[i] += dl * wi;
        x[j] -= dl * (2.0 * wj);
        x[k] += dl * wk;
    }
}

/// The particle grid of a ply being built: `nu` columns across (odd, symmetric about u = 0),
/// `nv` rows along, spacings `du` and `dv`. Particle `(iu, iv)` has index `iv·nu + iu`; the
/// clamps' ghost particles come after the grid.
struct Grid {
    nu: usize,
    nv: usize,
    half_cols: usize,
    du: f64,
    dv: f64,
}

/// A ghost particle of a clamp and the held grid particle it sits behind.
type Ghost = (usize, usize);

impl Grid {
    fn new(material: &Material, config: &PlyConfig) -> Result<Grid, PlyError> {
        // Cells per side, capped before the conversion so a huge ply cannot overflow the sizes.
        let cells = |size_m: f64| (size_m / config.cell_size_m).round().min(MAX_PARTICLES as f64) as usize;
        let half_cols = cells(0.5 * material.width_m).max(1);
        let nu = 2 * half_cols + 1;
        let nv = cells(material.length_m).max(2) + 1;
        if nu.saturating_mul(nv) > MAX_PARTICLES {
            return Err(PlyError::InvalidConfig {
                field: "cell_size_m",
                value: config.cell_size_m,
                reason: "too small for this ply: more than MAX_PARTICLES particles",
            });
        }
        Ok(Grid {
            nu,
            nv,
            half_cols,
            du: material.width_m / (nu - 1) as f64,
            dv: material.length_m / (nv - 1) as f64,
        })
    }

    fn idx(&self, iu: usize, iv: usize) -> usize {
        iv * self.nu + iu
    }

    fn u_of(&self, iu: usize) -> f64 {
        (iu as f64 - self.half_cols as f64) * self.du
    }

    fn len(&self) -> usize {
        self.nu * self.nv
    }

    /// The columns the robot's gripper holds (row 0) and the person's hands hold (row nv − 1).
    fn held_columns(&self, material: &Material, grasp: &GraspConfig, config: &PlyConfig) -> (Vec<usize>, Vec<usize>) {
        const TOL: f64 = 1e-9;
        let grip_half = 0.5 * config.gripper_width_m.min(material.width_m);
        let (hand_lo, hand_hi) = grasp.hands_u_m(material.width_m);
        let mut robot_cols: Vec<usize> = (0..self.nu).filter(|&iu| self.u_of(iu).abs() <= grip_half + TOL).collect();
        let mut human_cols: Vec<usize> = (0..self.nu)
            .filter(|&iu| self.u_of(iu) >= hand_lo - TOL && self.u_of(iu) <= hand_hi + TOL)
            .collect();
        // A grip narrower than a cell still holds the column at u = 0.
        if robot_cols.is_empty() {
            robot_cols.push(self.half_cols);
        }
        if human_cols.is_empty() {
            human_cols.push(self.half_cols);
        }
        (robot_cols, human_cols)
    }

    /// The held particles and the mask of held grid particles.
    fn held(&self, robot_cols: &[usize], human_cols: &[usize]) -> (Vec<Held>, Vec<bool>) {
        let mut held = Vec::new();
        let mut held_mask = vec![false; self.len()];
        for (cols, iv, robot) in [(robot_cols, 0, true), (human_cols, self.nv - 1, false)] {
            for &iu in cols {
                held.push(Held {
                    particle: self.idx(iu, iv) as u32,
                    local: Point3::new(self.u_of(iu), 0.0, 0.0),
                    robot,
                });
                held_mask[self.idx(iu, iv)] = true;
            }
        }
        (held, held_mask)
    }

    /// Inverse masses: each particle carries its share of the cell areas around it (half on
    /// the edges); held particles have none (infinite mass).
    fn inverse_masses(&self, material: &Material, held_mask: &[bool]) -> Vec<f64> {
        let (nu, nv) = (self.nu, self.nv);
        let mut inv_mass: Vec<f64> = vec![0.0; self.len()];
        for iv in 0..nv {
            for iu in 0..nu {
                let fu = if iu == 0 || iu == nu - 1 { 0.5 } else { 1.0 };
                let fv = if iv == 0 || iv == nv - 1 { 0.5 } else { 1.0 };
                let m = material.areal_mass_kg_m2 * self.du * self.dv * fu * fv;
                let i = self.idx(iu, iv);
                inv_mass[i] = if held_mask[i] { 0.0 } else { 1.0 / m };
            }
        }
        inv_mass
    }

    /// The initial drape, column by column.
    fn drape(&self, material: &Material, robot_grasp: &Isometry3<f64>, human_grasp: &Isometry3<f64>) -> Vec<Point3<f64>> {
        let mut x = vec![Point3::origin(); self.len()];
        for iu in 0..self.nu {
            let local = Point3::new(self.u_of(iu), 0.0, 0.0);
            let col = drape(&(robot_grasp * local), &(human_grasp * local), material.length_m, self.nv);
            for (iv, p) in col.into_iter().enumerate() {
                x[self.idx(iu, iv)] = p;
            }
        }
        x
    }

    /// Ghost particles of the clamps: one cell outside the ply behind each held particle,
    /// appended to `held`, `x` and `inv_mass`.
    #[allow(clippy::too_many_arguments)]
    fn clamp_ghosts(
        &self,
        config: &PlyConfig,
        robot_cols: &[usize],
        human_cols: &[usize],
        robot_grasp: &Isometry3<f64>,
        human_grasp: &Isometry3<f64>,
        held: &mut Vec<Held>,
        x: &mut Vec<Point3<f64>>,
        inv_mass: &mut Vec<f64>,
    ) -> Vec<Ghost> {
        let mut ghosts = Vec::new();
        let edges = [
            (config.clamp_robot_edge, robot_cols, -self.dv, robot_grasp, 0, true),
            (config.clamp_person_edge, human_cols, self.dv, human_grasp, self.nv - 1, false),
        ];
        for (clamped, cols, v, pose, iv, robot) in edges {
            if !clamped {
                continue;
            }
            for &iu in cols {
                let gi = x.len();
                let local = Point3::new(self.u_of(iu), v, 0.0);
                held.push(Held {
                    particle: gi as u32,
                    local,
                    robot,
                });
                x.push(pose * local);
                inv_mass.push(0.0);
                ghosts.push((gi, self.idx(iu, iv)));
            }
        }
        ghosts
    }

    /// Strip widths across a row (`strip_u`) and along a column (`strip_v`): halved on the
    /// boundary rows and columns.
    fn strip_u(&self, iv: usize) -> f64 {
        if iv == 0 || iv == self.nv - 1 { 0.5 * self.dv } else { self.dv }
    }

    fn strip_v(&self, iu: usize) -> f64 {
        if iu == 0 || iu == self.nu - 1 { 0.5 * self.du } else { self.du }
    }

    /// Stretch constraints along the grid lines. Constraints come in colour groups that share
    /// no particle, so the solver's consecutive updates are independent (faster, and the order
    /// within a group does not matter).
    fn distances(&self, material: &Material, w: &[f64]) -> Vec<Distance> {
        let (nu, nv, du, dv) = (self.nu, self.nv, self.du, self.dv);
        let stretch = material.stretch_stiffness_n_m;
        let mut distances = Vec::new();
        let mut push_dist = |i: usize, j: usize, rest_m: f64, k: f64| {
            if w[i] + w[j] > 0.0 {
                distances.push(Distance {
                    i: i as u32,
                    j: j as u32,
                    rest_m,
                    compliance: 1.0 / k,
                });
            }
        };
        for parity in 0..2 {
            for iv in 0..nv {
                for iu in (parity..nu - 1).step_by(2) {
                    push_dist(self.idx(iu, iv), self.idx(iu + 1, iv), du, stretch * self.strip_u(iv) / du);
                }
            }
        }
        for parity in 0..2 {
            for iv in (parity..nv - 1).step_by(2) {
                for iu in 0..nu {
                    push_dist(self.idx(iu, iv), self.idx(iu, iv + 1), dv, stretch * self.strip_v(iu) / dv);
                }
            }
        }
        distances
    }

    /// Shear: at one corner of every cell, the dot product of the cell's edges, which is
    /// ≈ γ·du·dv for a shear strain γ and does not change under stretch (so an over-stretched
    /// ply does not fight its shear constraints). With the four edges this makes every cell
    /// rigid in its plane. It stores the cell's shear energy G·t·γ²·du·dv/2. The corner
    /// alternates like a checkerboard (mirror-symmetric in u for odd nu).
    fn shears(&self, material: &Material, w: &[f64]) -> Vec<Shear> {
        let (nu, nv, du, dv) = (self.nu, self.nv, self.du, self.dv);
        let shear = material.shear_stiffness_n_m;
        let mut shears = Vec::new();
        if shear <= 0.0 {
            return shears;
        }
        let compliance = 1.0 / (shear * du * dv);
        let norm = 1.0 / (du * dv);
        let mut push_shear = |o: usize, p: usize, q: usize| {
            if w[o] + w[p] + w[q] > 0.0 {
                shears.push(Shear {
                    o: o as u32,
                    p: p as u32,
                    q: q as u32,
                    compliance,
                    norm,
                });
            }
        };
        for (pu, pv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            for iv in (pv..nv - 1).step_by(2) {
                for iu in (pu..nu - 1).step_by(2) {
                    let (a, b, c, d) = (
                        self.idx(iu, iv),
                        self.idx(iu + 1, iv),
                        self.idx(iu + 1, iv + 1),
                        self.idx(iu, iv + 1),
                    );
                    if (iu + iv) % 2 == 0 {
                        push_shear(a, b, d);
                    } else {
                        push_shear(b, c, a);
                    }
                }
            }
        }
        shears
    }

    /// Bending along the grid lines (centres three apart share no particle), then the clamps.
    fn bends(&self, material: &Material, w: &[f64], ghosts: &[Ghost]) -> Vec<Bend> {
        let (nu, nv, du, dv) = (self.nu, self.nv, self.du, self.dv);
        let bend = material.bend_stiffness_n_m;
        let mut bends = Vec::new();
        if bend <= 0.0 {
            return bends;
        }
        let mut push_bend = |i: usize, j: usize, k: usize, compliance: f64| {
            if w[i] + w[j] + w[k] > 0.0 {
                bends.push(Bend {
                    i: i as u32,
                    j: j as u32,
                    k: k as u32,
                    compliance,
                });
            }
        };
        for colour in 0..3 {
            for iv in 0..nv {
                for iu in (1 + colour..nu - 1).step_by(3) {
                    push_bend(
                        self.idx(iu - 1, iv),
                        self.idx(iu, iv),
                        self.idx(iu + 1, iv),
                        du.powi(3) / (bend * self.strip_u(iv)),
                    );
                }
            }
        }
        for colour in 0..3 {
            for iv in (1 + colour..nv - 1).step_by(3) {
                for iu in 0..nu {
                    push_bend(
                        self.idx(iu, iv - 1),
                        self.idx(iu, iv),
                        self.idx(iu, iv + 1),
                        dv.powi(3) / (bend * self.strip_v(iu)),
                    );
                }
            }
        }
        for &(gi, hi) in ghosts {
            let iu = hi % nu;
            let inner = if hi / nu == 0 { self.idx(iu, 1) } else { self.idx(iu, nv - 2) };
            push_bend(gi, hi, inner, dv.powi(3) / (bend * self.strip_v(iu)));
        }
        bends
    }

    /// Triangles, two per cell, counter-clockwise seen from R's +z at rest (normal = ∂u × ∂v);
    /// the diagonal alternates like a checkerboard so the mesh is mirror-symmetric in u.
    fn triangles(&self) -> Vec<[u32; 3]> {
        let (nu, nv) = (self.nu, self.nv);
        let mut triangles = Vec::with_capacity(2 * (nu - 1) * (nv - 1));
        for iv in 0..nv - 1 {
            for iu in 0..nu - 1 {
                let a = self.idx(iu, iv) as u32;
                let b = self.idx(iu + 1, iv) as u32;
                let c = self.idx(iu + 1, iv + 1) as u32;
                let d = self.idx(iu, iv + 1) as u32;
                if (iu + iv) % 2 == 0 {
                    triangles.push([a, b, c]);
                    triangles.push([a, c, d]);
                } else {
                    triangles.push([a, b, d]);
                    triangles.push([b, c, d]);
                }
            }
        }
        triangles
    }
}

impl Ply {
    /// Builds the ply between the robot's grasp frame R (`robot_grasp`, pose of R in W) and the
    /// person's grasp frame H (`human_grasp`, pose of H in W), starting from a parabolic drape
    /// between the two edges (so [`Ply::settle`] is quick). Validates all inputs.
    pub fn new(
        material: &Material,
        grasp: &GraspConfig,
        config: &PlyConfig,
        robot_grasp: &Isometry3<f64>,
        human_grasp: &Isometry3<f64>,
    ) -> Result<Ply, PlyError> {
        material.validate()?;
        grasp.validate()?;
        config.validate()?;
        check_pose("robot", robot_grasp)?;
        check_pose("human", human_grasp)?;

        let g = Grid::new(material, config)?;
        let (robot_cols, human_cols) = g.held_columns(material, grasp, config);
        let (mut held, held_mask) = g.held(&robot_cols, &human_cols);
        let mut inv_mass = g.inverse_masses(material, &held_mask);
        let mut x = g.drape(material, robot_grasp, human_grasp);
        let ghosts = g.clamp_ghosts(
            config,
            &robot_cols,
            &human_cols,
            robot_grasp,
            human_grasp,
            &mut held,
            &mut x,
            &mut inv_mass,
        );
        let distances = g.distances(material, &inv_mass);
        let shears = g.shears(material, &inv_mass);
        let bends = g.bends(material, &inv_mass, &ghosts);
        let triangles = g.triangles();
        let Grid { nu, nv, du, dv, .. } = g;

        let n_all = x.len();
        Ok(Ply {
            material: material.clone(),
            grasp: grasp.clone(),
            config: config.clone(),
            nu,
            nv,
            du_m: du,
            dv_m: dv,
            x_prev: x.clone(),
            backup_x: x.clone(),
            x,
            vel: vec![Vector3::zeros(); n_all],
            normals: vec![Vector3::zeros(); n_all],
            backup_vel: vec![Vector3::zeros(); n_all],
            inv_mass,
            held_mask,
            held,
            lambda_dist: vec![0.0; distances.len()],
            distances,
            lambda_shear: vec![0.0; shears.len()],
            shears,
            lambda_bend: vec![Vector3::zeros(); bends.len()],
            bends,
            triangles,
            robot_pose: *robot_grasp,
            human_pose: *human_grasp,
            time_s: 0.0,
            max_speed_m_s: 0.0,
        })
    }

    /// Advances the ply by `dt_s` seconds (split into substeps no longer than
    /// [`PlyConfig::max_substep_s`]) while the grasp frames move from the poses of the previous
    /// call (or [`Ply::new`]) to `robot_grasp` and `human_grasp` (translation interpolated
    /// linearly, rotation along the shortest arc). Bad input (non-finite poses, `dt_s` not in
    /// `(0, MAX_STEP_S]`) gives an error and leaves the state unchanged; so does a diverged step.
    pub fn step(&mut self, dt_s: f64, robot_grasp: &Isometry3<f64>, human_grasp: &Isometry3<f64>) -> Result<(), PlyError> {
        self.step_with_damping(dt_s, robot_grasp, human_grasp, self.material.damping_per_s)
    }

    fn step_with_damping(
        &mut self,
        dt_s: f64,
        robot_grasp: &Isometry3<f64>,
        human_grasp: &Isometry3<f64>,
        damping_per_s: f64,
    ) -> Result<(), PlyError> {
        if !(dt_s.is_finite() && dt_s > 0.0 && dt_s <= MAX_STEP_S) {
            return Err(PlyError::InvalidTimeStep { dt_s, max_s: MAX_STEP_S });
        }
        check_pose("robot", robot_grasp)?;
        check_pose("human", human_grasp)?;
        self.backup_x.copy_from_slice(&self.x);
        self.backup_vel.copy_from_slice(&self.vel);

        let n_sub = ((dt_s / self.config.max_substep_s) - 1e-9).ceil().max(1.0) as usize;
        let h = dt_s / n_sub as f64;
        let inv_h = 1.0 / h;
        let inv_h2 = inv_h * inv_h;
        let damp = 1.0 / (1.0 + damping_per_s * h);
        // Quadratic drag: deceleration c·|v_n|·v_n with c = ρ_air·C_d / (2·areal mass), 1/m.
        let drag_h = AIR_DENSITY_KG_M3 * self.material.air_drag_coefficient / (2.0 * self.material.areal_mass_kg_m2) * h;
        if drag_h > 0.0 {
            let mut normals = std::mem::take(&mut self.normals);
            self.vertex_normals_into(&mut normals);
            self.normals = normals;
        }
        let gdt = GRAVITY_M_S2 * h;
        let (r0, h0) = (self.robot_pose, self.human_pose);

        for s in 1..=n_sub {
            let t = s as f64 / n_sub as f64;
            let r = interpolate(&r0, robot_grasp, t);
            let hp = interpolate(&h0, human_grasp, t);
            // Predict: gravity, linear damping, quadratic air drag on the normal velocity (the
            // normals from the start of the step; ghosts are all held, so they are skipped).
            self.x_prev.copy_from_slice(&self.x);
            for (((x, v), &w), n) in self
                .x
                .iter_mut()
                .zip(self.vel.iter_mut())
                .zip(self.inv_mass.iter())
                .zip(self.normals.iter())
            {
                if w > 0.0 {
                    *v = (*v + gdt) * damp;
                    let vn = v.dot(n);
                    *v -= *n * (vn - vn / (1.0 + drag_h * vn.abs()));
                    *x += *v * h;
                }
            }
            for hd in &self.held {
                let pose = if hd.robot { &r } else { &hp };
                self.x[hd.particle as usize] = pose * hd.local;
            }
            // Solve, always in the same order (alternating the sweep direction between substeps
            // makes the inertial extrapolation unstable).
            let iterations = self.config.iterations;
            let accumulate = iterations > 1;
            if accumulate {
                self.lambda_dist.fill(0.0);
                self.lambda_shear.fill(0.0);
                self.lambda_bend.fill(Vector3::zeros());
            }
            for _ in 0..iterations {
                let x = &mut self.x;
                let w = &self.inv_mass;
                solve_distances(x, w, self.distances.iter().zip(self.lambda_dist.iter_mut()), inv_h2, accumulate);
                solve_shears(x, w, self.shears.iter().zip(self.lambda_shear.iter_mut()), inv_h2, accumulate);
                solve_bends(x, w, self.bends.iter().zip(self.lambda_bend.iter_mut()), inv_h2, accumulate);
            }
            // Velocities.
            for ((v, x), xp) in self.vel.iter_mut().zip(self.x.iter()).zip(self.x_prev.iter()) {
                *v = (x - xp) * inv_h;
            }
        }

        let n_grid = self.nu * self.nv;
        let mut max_sq: f64 = 0.0;
        for (i, (x, v)) in self.x.iter().zip(self.vel.iter()).enumerate() {
            let sq = v.norm_squared();
            if !(sq.is_finite() && x.coords.iter().all(|c| c.is_finite())) {
                self.x.copy_from_slice(&self.backup_x);
                self.vel.copy_from_slice(&self.backup_vel);
                return Err(PlyError::Diverged {
                    time_s: self.time_s,
                    particle: i,
                });
            }
            if i < n_grid {
                max_sq = max_sq.max(sq);
            }
        }
        self.max_speed_m_s = max_sq.sqrt();
        self.robot_pose = *robot_grasp;
        self.human_pose = *human_grasp;
        self.time_s += dt_s;
        Ok(())
    }

    /// Holds the grasp frames at `robot_grasp` and `human_grasp` (reached during the first
    /// [`SETTLE_STEP_S`] step) and steps with extra damping ([`PlyConfig::settle_damping_per_s`])
    /// until the largest particle speed has stayed below `speed_tol_m_s` for [`SETTLE_WINDOW_S`],
    /// or `max_time_s` of virtual time has passed.
    pub fn settle(
        &mut self,
        robot_grasp: &Isometry3<f64>,
        human_grasp: &Isometry3<f64>,
        max_time_s: f64,
        speed_tol_m_s: f64,
    ) -> Result<SettleReport, PlyError> {
        if !(max_time_s.is_finite() && max_time_s > 0.0) {
            return Err(PlyError::InvalidSettle {
                field: "max_time_s",
                value: max_time_s,
            });
        }
        if !(speed_tol_m_s.is_finite() && speed_tol_m_s > 0.0) {
            return Err(PlyError::InvalidSettle {
                field: "speed_tol_m_s",
                value: speed_tol_m_s,
            });
        }
        check_pose("robot", robot_grasp)?;
        check_pose("human", human_grasp)?;
        let damping = self.material.damping_per_s + self.config.settle_damping_per_s;
        let mut elapsed = 0.0;
        let mut calm = 0.0;
        while elapsed < max_time_s - 1e-12 {
            let dt = SETTLE_STEP_S.min(max_time_s - elapsed);
            self.step_with_damping(dt, robot_grasp, human_grasp, damping)?;
            elapsed += dt;
            if self.max_speed_m_s < speed_tol_m_s {
                calm += dt;
                if calm >= SETTLE_WINDOW_S - 1e-12 {
                    return Ok(SettleReport {
                        time_s: elapsed,
                        max_speed_m_s: self.max_speed_m_s,
                        converged: true,
                    });
                }
            } else {
                calm = 0.0;
            }
        }
        Ok(SettleReport {
            time_s: elapsed,
            max_speed_m_s: self.max_speed_m_s,
            converged: false,
        })
    }

    /// The grid particles' positions in W, `nu·nv` of them, indexed by [`Ply::index`].
    #[must_use]
    pub fn vertices(&self) -> &[Point3<f64>] {
        &self.x[..self.nu * self.nv]
    }

    /// The grid particles' velocities in W (m/s), indexed like [`Ply::vertices`].
    #[must_use]
    pub fn velocities(&self) -> &[Vector3<f64>] {
        &self.vel[..self.nu * self.nv]
    }

    /// Triangles over [`Ply::vertices`], two per grid cell, all wound counter-clockwise seen from
    /// the side R's `+z` points to at rest (the right-hand normal is `∂x/∂u × ∂x/∂v`).
    #[must_use]
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// The grid size `(nu, nv)`: `nu` particles along the held edges (odd, so `u = 0` is a grid
    /// column), `nv` from the robot's edge to the person's.
    #[must_use]
    pub fn grid(&self) -> (usize, usize) {
        (self.nu, self.nv)
    }

    /// The index into [`Ply::vertices`] of grid particle `(iu, iv)`: `iv · nu + iu`, unchecked.
    /// `iu = 0` is the `-x` side, `iv = 0` the robot's edge.
    #[must_use]
    pub fn index(&self, iu: usize, iv: usize) -> usize {
        iv * self.nu + iu
    }

    /// The material coordinates `(u, v)` of grid particle `(iu, iv)`, metres: `u` along the edge
    /// from its centre, `v` from the robot's edge.
    #[must_use]
    pub fn material_coords(&self, iu: usize, iv: usize) -> (f64, f64) {
        ((iu as f64 - ((self.nu - 1) / 2) as f64) * self.du_m, iv as f64 * self.dv_m)
    }

    /// Whether the particle with this index follows a grasp frame (false for out-of-range indices).
    #[must_use]
    pub fn is_held(&self, index: usize) -> bool {
        self.held_mask.get(index).copied().unwrap_or(false)
    }

    /// The largest particle speed after the last step, m/s (0 before the first step).
    #[must_use]
    pub fn max_speed(&self) -> f64 {
        self.max_speed_m_s
    }

    /// Virtual time simulated so far, seconds.
    #[must_use]
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The grasp poses (R in W, H in W) the ply was last stepped to.
    #[must_use]
    pub fn grasp_poses(&self) -> (Isometry3<f64>, Isometry3<f64>) {
        (self.robot_pose, self.human_pose)
    }

    /// The material.
    #[must_use]
    pub fn material(&self) -> &Material {
        &self.material
    }

    /// The person's grasp configuration.
    #[must_use]
    pub fn grasp(&self) -> &GraspConfig {
        &self.grasp
    }

    /// The numerical settings.
    #[must_use]
    pub fn config(&self) -> &PlyConfig {
        &self.config
    }

    /// Area-weighted vertex normals (unit, on the side of [`Ply::triangles`]' winding) written into
    /// `out`, which is resized to the vertex count.
    pub fn vertex_normals_into(&self, out: &mut Vec<Vector3<f64>>) {
        let verts = self.vertices();
        out.clear();
        out.resize(verts.len(), Vector3::zeros());
        for t in &self.triangles {
            let (a, b, c) = (t[0] as usize, t[1] as usize, t[2] as usize);
            let n = (verts[b] - verts[a]).cross(&(verts[c] - verts[a]));
            out[a] += n;
            out[b] += n;
            out[c] += n;
        }
        for n in out.iter_mut() {
            let len = n.norm();
            *n = if len > 0.0 { *n / len } else { Vector3::z() };
        }
    }
}
