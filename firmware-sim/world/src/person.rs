//! The person: scripted trajectories of the human grasp frame H, and a body made of boxes.
//!
//! A scenario is a data file (`config/scenarios/<name>.toml`): a list of segments played one
//! after the other, each starting where the previous one ended. Offsets are relative to H's
//! pose at the start of the scenario (the rest pose), translations along the world axes (which at
//! rest are R's axes: `+y` is a step back, `+z` a lift) and rotations about H's origin: `rz` turns
//! about the vertical, `ry` tilts about the line towards the robot, composed as
//! `Rz(rz)·Ry(ry)` like the deformation state (docs/design.md §1).
//!
//! - `hold`: stand still for `duration_s`.
//! - `move`: a minimum-jerk move `by` an offset in `duration_s` (zero speed and acceleration at
//!   both ends, peak speed 1.875·distance/duration).
//! - `random_walk`: a seeded smooth wander around the segment's start pose (a sum of sines per
//!   axis, faded in and out with minimum-jerk windows so it starts and ends at rest there),
//!   scaled down until its peak speed is at most `max_speed_m_s`.
//!
//! Every segment is checked against what a person does: at most [`MAX_SPEED_M_S`] linear,
//! [`MAX_ANGULAR_SPEED_RAD_S`] angular, [`MAX_ACCEL_M_S2`] linear acceleration.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::camera::{OwnedMesh, Surface};

/// The fastest a scripted person walks, m/s.
pub const MAX_SPEED_M_S: f64 = 0.5;
/// The fastest a scripted person turns, rad/s.
pub const MAX_ANGULAR_SPEED_RAD_S: f64 = 1.0;
/// The hardest a scripted person accelerates, m/s².
pub const MAX_ACCEL_M_S2: f64 = 2.0;

/// An offset of H from its start pose: metres along the world axes, degrees about H's origin.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Offset {
    /// Along world x, metres.
    pub x: f64,
    /// Along world y, metres (+ = the person steps back).
    pub y: f64,
    /// Along world z, metres (+ = lift).
    pub z: f64,
    /// About the axis towards the robot, degrees.
    pub ry_deg: f64,
    /// About the vertical, degrees.
    pub rz_deg: f64,
}

impl Offset {
    fn to_array(self) -> [f64; 5] {
        [self.x, self.y, self.z, self.ry_deg.to_radians(), self.rz_deg.to_radians()]
    }
}

/// One piece of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Segment {
    /// Stand still.
    Hold {
        /// How long, seconds.
        duration_s: f64,
    },
    /// A minimum-jerk move by an offset.
    Move {
        /// How long, seconds.
        duration_s: f64,
        /// How far, relative to where the segment starts.
        by: Offset,
    },
    /// A seeded smooth wander that starts and ends at the segment's start pose.
    RandomWalk {
        /// How long, seconds.
        duration_s: f64,
        /// The seed.
        seed: u64,
        /// The excursion's scale on each axis: the walk is the mean of three sines, each
        /// starting from zero, so it reaches at most twice this (less once scaled to the speed).
        amplitude: Offset,
        /// The walk is scaled down until its peak linear speed is at most this, m/s.
        max_speed_m_s: f64,
    },
}

/// A scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Its name (the file stem).
    pub name: String,
    /// What the person does, in words.
    pub description: String,
    /// The segments, played in order; after the last one the person holds still.
    #[serde(rename = "segment")]
    pub segments: Vec<Segment>,
}

/// A scenario that cannot be played.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// No file for that name.
    #[error("unknown scenario {name:?} (no {path}); available: {available}")]
    Unknown {
        /// The name asked for.
        name: String,
        /// Where it was looked for.
        path: PathBuf,
        /// The scenarios in that folder.
        available: String,
    },
    /// The file could not be read.
    #[error("cannot read scenario {path}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid scenario.
    #[error("scenario {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (with line and key).
        message: String,
    },
    /// A segment asks for something a person does not do, or a bad number.
    #[error("scenario {name:?}, segment {index} ({kind}): {field} = {value}: {problem}")]
    Segment {
        /// The scenario.
        name: String,
        /// Index of the segment, from 0.
        index: usize,
        /// The segment's kind.
        kind: &'static str,
        /// The offending field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What is wrong.
        problem: &'static str,
    },
}

impl Scenario {
    /// Loads `<dir>/<name>.toml`.
    pub fn load(dir: &Path, name: &str) -> Result<Scenario, ScenarioError> {
        let path = dir.join(format!("{name}.toml"));
        if !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') || !path.is_file() {
            return Err(ScenarioError::Unknown {
                name: name.to_owned(),
                available: Self::available(dir).join(", "),
                path,
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|source| ScenarioError::Read {
            path: path.clone(),
            source,
        })?;
        Self::parse(&text, &path)
    }

    /// Parses a scenario from TOML text (`path` is for messages).
    pub fn parse(text: &str, path: &Path) -> Result<Scenario, ScenarioError> {
        let s: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        s.script()?;
        Ok(s)
    }

    /// The scenario names in `dir`, sorted.
    pub fn available(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let p = e.path();
                (p.extension().is_some_and(|x| x == "toml")).then(|| p.file_stem().map(|s| s.to_string_lossy().into_owned()))?
            })
            .collect();
        names.sort();
        names
    }

    /// Checks every segment and precomputes the trajectory.
    pub fn script(&self) -> Result<PersonScript, ScenarioError> {
        PersonScript::new(self)
    }

    /// Total duration of the segments, seconds.
    pub fn duration_s(&self) -> f64 {
        self.segments
            .iter()
            .map(|s| match s {
                Segment::Hold { duration_s } | Segment::Move { duration_s, .. } | Segment::RandomWalk { duration_s, .. } => *duration_s,
            })
            .sum()
    }
}

#[derive(Debug, Clone)]
enum Piece {
    Hold,
    Move { by: [f64; 5] },
    Walk { amp: [f64; 5], sines: Box<[[(f64, f64); 3]; 5]> },
}

#[derive(Debug, Clone)]
struct Compiled {
    start_s: f64,
    duration_s: f64,
    origin: [f64; 5],
    piece: Piece,
}

/// A scenario ready to be sampled at any time.
#[derive(Debug, Clone)]
pub struct PersonScript {
    name: String,
    pieces: Vec<Compiled>,
    end: [f64; 5],
    duration_s: f64,
}

fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

/// A window that rises 0→1 over the first `edge` of `[0, 1]` and falls back over the last.
fn window(tau: f64, edge: f64) -> f64 {
    min_jerk(tau / edge).min(min_jerk((1.0 - tau) / edge))
}

impl Compiled {
    fn offset_at(&self, t: f64) -> [f64; 5] {
        let tau = ((t - self.start_s) / self.duration_s).clamp(0.0, 1.0);
        let mut o = self.origin;
        match &self.piece {
            Piece::Hold => {}
            Piece::Move { by } => {
                let s = min_jerk(tau);
                for (oi, bi) in o.iter_mut().zip(by) {
                    *oi += bi * s;
                }
            }
            Piece::Walk { amp, sines } => {
                let local = tau * self.duration_s;
                let edge = (1.5 / self.duration_s).min(0.3);
                let w = window(tau, edge);
                for i in 0..5 {
                    let g: f64 = sines[i]
                        .iter()
                        .map(|(f, ph)| (2.0 * PI * f * local + ph).sin() - ph.sin())
                        .sum::<f64>()
                        / 3.0;
                    o[i] += amp[i] * w * g;
                }
            }
        }
        o
    }
}

impl PersonScript {
    fn new(s: &Scenario) -> Result<PersonScript, ScenarioError> {
        let mut pieces = Vec::with_capacity(s.segments.len());
        let mut at = 0.0;
        let mut origin = [0.0; 5];
        for (index, seg) in s.segments.iter().enumerate() {
            let err = |kind, field, value, problem| ScenarioError::Segment {
                name: s.name.clone(),
                index,
                kind,
                field,
                value,
                problem,
            };
            let (kind, duration_s, piece) = match seg {
                Segment::Hold { duration_s } => ("hold", *duration_s, Piece::Hold),
                Segment::Move { duration_s, by } => {
                    let by = by.to_array();
                    if let Some(v) = by.iter().find(|v| !v.is_finite()) {
                        return Err(err("move", "by", *v, "not a finite number"));
                    }
                    ("move", *duration_s, Piece::Move { by })
                }
                Segment::RandomWalk {
                    duration_s,
                    seed,
                    amplitude,
                    max_speed_m_s,
                } => {
                    if !(max_speed_m_s.is_finite() && *max_speed_m_s > 0.0 && *max_speed_m_s <= MAX_SPEED_M_S) {
                        return Err(err("random_walk", "max_speed_m_s", *max_speed_m_s, "must be in (0, 0.5] m/s"));
                    }
                    let amp = amplitude.to_array();
                    if let Some(v) = amp.iter().find(|v| !v.is_finite() || **v < 0.0) {
                        return Err(err("random_walk", "amplitude", *v, "must be finite and not negative"));
                    }
                    let mut rng = ChaCha8Rng::seed_from_u64(*seed);
                    let mut sines = [[(0.0, 0.0); 3]; 5];
                    for axis in &mut sines {
                        for sine in axis.iter_mut() {
                            *sine = (rng.random_range(0.05..0.25), rng.random_range(0.0..2.0 * PI));
                        }
                    }
                    (
                        "random_walk",
                        *duration_s,
                        Piece::Walk {
                            amp,
                            sines: Box::new(sines),
                        },
                    )
                }
            };
            if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= 3600.0) {
                return Err(err(kind, "duration_s", duration_s, "must be in (0, 3600] s"));
            }
            let mut c = Compiled {
                start_s: at,
                duration_s,
                origin,
                piece,
            };
            // Scale a walk down until it respects its speed bound.
            if let (Segment::RandomWalk { max_speed_m_s, .. }, Piece::Walk { amp, .. }) = (seg, &c.piece) {
                let peak = peak_rates(&c).0;
                if peak > *max_speed_m_s {
                    let k = max_speed_m_s / peak * 0.999;
                    let amp = amp.map(|a| a * k);
                    if let Piece::Walk { amp: a, .. } = &mut c.piece {
                        *a = amp;
                    }
                }
            }
            let (v, w, a) = peak_rates(&c);
            if v > MAX_SPEED_M_S + 1e-9 {
                return Err(err(
                    kind,
                    "duration_s",
                    duration_s,
                    "too short: peak speed above 0.5 m/s, faster than a person walks",
                ));
            }
            if w > MAX_ANGULAR_SPEED_RAD_S + 1e-9 {
                return Err(err(kind, "duration_s", duration_s, "too short: peak turn rate above 1 rad/s"));
            }
            if a > MAX_ACCEL_M_S2 + 1e-9 {
                return Err(err(kind, "duration_s", duration_s, "too short: peak acceleration above 2 m/s²"));
            }
            origin = c.offset_at(at + duration_s);
            at += duration_s;
            pieces.push(c);
        }
        Ok(PersonScript {
            name: s.name.clone(),
            pieces,
            end: origin,
            duration_s: at,
        })
    }

    /// The scenario's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// When the last segment ends, seconds.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The offset `[x, y, z, ry, rz]` (metres, radians) at `t_s` seconds from the start.
    pub fn offset_at(&self, t_s: f64) -> [f64; 5] {
        match self.pieces.iter().rev().find(|p| t_s >= p.start_s) {
            Some(p) if t_s <= p.start_s + p.duration_s => p.offset_at(t_s),
            Some(_) => self.end,
            None => self.pieces.first().map(|p| p.origin).unwrap_or([0.0; 5]),
        }
    }

    /// H's pose in W at `t_s`, given its pose `h0` at the start.
    pub fn pose_at(&self, t_s: f64, h0: &Isometry3<f64>) -> Isometry3<f64> {
        apply_offset(h0, self.offset_at(t_s))
    }
}

/// H moved by an offset `[x, y, z, ry, rz]` from `h0`: translation along the world axes,
/// rotation `Rz(rz)·Ry(ry)` about H's origin.
pub fn apply_offset(h0: &Isometry3<f64>, o: [f64; 5]) -> Isometry3<f64> {
    let rot = UnitQuaternion::from_euler_angles(0.0, o[3], o[4]);
    Isometry3::from_parts(
        Translation3::from(h0.translation.vector + Vector3::new(o[0], o[1], o[2])),
        rot * h0.rotation,
    )
}

/// Peak linear speed, angular speed and linear acceleration of a piece, sampled every 5 ms.
fn peak_rates(c: &Compiled) -> (f64, f64, f64) {
    let dt = 0.005;
    let n = (c.duration_s / dt).ceil() as usize;
    let at = |k: usize| c.offset_at(c.start_s + (k as f64 * dt).min(c.duration_s));
    let (mut v, mut w, mut a) = (0.0_f64, 0.0_f64, 0.0_f64);
    let mut prev_vel: Option<Vector3<f64>> = None;
    for k in 0..n {
        let (p0, p1) = (at(k), at(k + 1));
        let lin = Vector3::new(p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]) / dt;
        let ang = ((p1[3] - p0[3]).powi(2) + (p1[4] - p0[4]).powi(2)).sqrt() / dt;
        v = v.max(lin.norm());
        w = w.max(ang);
        if let Some(pv) = prev_vel {
            a = a.max((lin - pv).norm() / dt);
        }
        prev_vel = Some(lin);
    }
    (v, w, a)
}

/// The person's body: boxes for legs, torso, head and two arms reaching the hands.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Body {
    /// Height of H (the hands) above the floor at rest, metres: sets where the body stands.
    pub hand_height_m: f64,
    /// Distance from H to the front of the torso, metres (the person stands beyond their edge).
    pub torso_distance_m: f64,
    /// Whether to draw the body at all (the dataset rig has no person, only a frame).
    pub visible: bool,
}

impl Default for Body {
    fn default() -> Self {
        Body {
            hand_height_m: 1.0,
            torso_distance_m: 0.25,
            visible: true,
        }
    }
}

impl Body {
    /// The body's boxes for H at `h_w`, the hands at `hands_w`, the floor at height `floor_z`.
    /// The body stands upright (only H's turn about the vertical rotates it).
    pub fn meshes(&self, h_w: &Isometry3<f64>, hands_w: [Point3<f64>; 2], floor_z: f64) -> Vec<OwnedMesh> {
        if !self.visible {
            return Vec::new();
        }
        let skin = Surface { reflectivity: 0.1 };
        let (_, _, yaw) = h_w.rotation.euler_angles();
        let base = Isometry3::from_parts(
            Translation3::new(h_w.translation.x, h_w.translation.y, floor_z),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
        );
        let hip = self.hand_height_m.max(0.5);
        let d = self.torso_distance_m + 0.12;
        let part = |x: f64, y: f64, z: f64, hx: f64, hy: f64, hz: f64| {
            OwnedMesh::cuboid(&(base * Isometry3::translation(x, y, z)), Vector3::new(hx, hy, hz), skin)
        };
        let mut m = vec![
            part(-0.10, d, hip * 0.5 - 0.05, 0.08, 0.08, hip * 0.5 - 0.05),
            part(0.10, d, hip * 0.5 - 0.05, 0.08, 0.08, hip * 0.5 - 0.05),
            part(0.0, d, hip + 0.25, 0.20, 0.12, 0.33),
            part(0.0, d, hip + 0.72, 0.10, 0.11, 0.12),
        ];
        for (side, hand) in [-1.0, 1.0].into_iter().zip(hands_w) {
            let shoulder = base * Point3::new(side * 0.22, d - 0.05, hip + 0.50);
            let along = hand - shoulder;
            let len = along.norm();
            if len > 1e-3 {
                let rot = UnitQuaternion::rotation_between(&Vector3::z(), &along).unwrap_or_else(UnitQuaternion::identity);
                let mid = shoulder + along * 0.5;
                let pose = Isometry3::from_parts(Translation3::from(mid.coords), rot);
                m.push(OwnedMesh::cuboid(&pose, Vector3::new(0.045, 0.045, len * 0.5), skin));
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(text: &str) -> Result<Scenario, ScenarioError> {
        Scenario::parse(text, Path::new("test.toml"))
    }

    #[test]
    fn a_move_ends_where_it_says_and_holds_there() {
        let s = scenario(
            r#"name = "t"
description = "back"
[[segment]]
kind = "hold"
duration_s = 1.0
[[segment]]
kind = "move"
duration_s = 2.0
by = { y = 0.2, rz_deg = 10.0 }
"#,
        )
        .unwrap();
        let p = s.script().unwrap();
        assert_eq!(p.offset_at(0.5), [0.0; 5]);
        let end = p.offset_at(3.0);
        assert!((end[1] - 0.2).abs() < 1e-12 && (end[4] - 10f64.to_radians()).abs() < 1e-12);
        assert_eq!(p.offset_at(100.0), end);
        let mid = p.offset_at(2.0);
        assert!((mid[1] - 0.1).abs() < 1e-12, "min-jerk is half way at half time");
    }

    #[test]
    fn too_fast_moves_are_refused_with_the_segment_named() {
        let e = scenario("name = \"t\"\ndescription = \"x\"\n[[segment]]\nkind = \"move\"\nduration_s = 0.5\nby = { y = 1.0 }\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("segment 0") && e.contains("duration_s") && e.contains("0.5 m/s"), "{e}");
        let e = scenario("name = \"t\"\ndescription = \"x\"\n[[segment]]\nkind = \"jump\"\nduration_s = 1.0\n").unwrap_err();
        assert!(e.to_string().contains("jump"), "{e}");
    }

    #[test]
    fn a_random_walk_is_seeded_bounded_and_returns_home() {
        let text = "name = \"w\"\ndescription = \"x\"\n[[segment]]\nkind = \"random_walk\"\nduration_s = 30.0\nseed = 7\n\
                    max_speed_m_s = 0.3\namplitude = { x = 0.3, y = 0.3, z = 0.1, rz_deg = 15.0 }\n";
        let a = scenario(text).unwrap().script().unwrap();
        let b = scenario(text).unwrap().script().unwrap();
        for k in 0..300 {
            assert_eq!(a.offset_at(k as f64 * 0.1), b.offset_at(k as f64 * 0.1));
        }
        let (v, _, _) = peak_rates(&a.pieces[0]);
        assert!(v <= 0.3 + 1e-9, "{v}");
        let moved = (0..300).map(|k| a.offset_at(k as f64 * 0.1)[0].abs()).fold(0.0, f64::max);
        assert!(moved > 0.01, "the walk moves: {moved}");
        assert!(a.offset_at(30.0).iter().all(|v| v.abs() < 1e-9));
        let other = scenario(&text.replace("seed = 7", "seed = 8")).unwrap().script().unwrap();
        assert_ne!(a.offset_at(10.0), other.offset_at(10.0));
    }
}
