//! Tests of the ply cloth model: configuration checks, the rest shape (symmetry, sag against the
//! catenary), material differences, the direction of the response to each deformation component,
//! determinism and stability under fast moves and over-stretch.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use plyfollow_world::ply::{GraspConfig, Material, Ply, PlyConfig, PlyError};

const SETTLE_MAX_S: f64 = 8.0;
const SETTLE_TOL_M_S: f64 = 1e-3;

/// R in W: somewhere in front of the robot, at table height, yawed (so W and R differ).
fn robot_pose() -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(0.5, -0.2, 1.0), UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3))
}

/// H in W for a deformation state (x, y, z, ry, rz) of H in R.
fn human_pose(r: &Isometry3<f64>, x: f64, y: f64, z: f64, ry: f64, rz: f64) -> Isometry3<f64> {
    r * Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(0.0, ry, rz))
}

fn preset(name: &str) -> Material {
    Material::preset(name).expect("preset exists")
}

fn g5() -> GraspConfig {
    GraspConfig::preset("g5").expect("preset exists")
}

/// A ply built and settled at the deformation state (x, y, z, ry, rz); panics if it does not settle.
fn settled(material: &Material, grasp: &GraspConfig, d: [f64; 5]) -> Ply {
    let r = robot_pose();
    let h = human_pose(&r, d[0], d[1], d[2], d[3], d[4]);
    let mut ply = Ply::new(material, grasp, &PlyConfig::default(), &r, &h).expect("valid ply");
    let report = ply.settle(&r, &h, SETTLE_MAX_S, SETTLE_TOL_M_S).expect("valid settle");
    assert!(report.converged, "{} at {d:?} did not settle: {report:?}", material.name);
    ply
}

/// Vertex `(iu, iv)` in R.
fn in_r(ply: &Ply, iu: usize, iv: usize) -> Point3<f64> {
    robot_pose().inverse() * ply.vertices()[ply.index(iu, iv)]
}

fn mid_col(ply: &Ply) -> usize {
    (ply.grid().0 - 1) / 2
}

/// The lowest z (in R) of the mid-line, u = 0.
fn midline_min_z(ply: &Ply) -> f64 {
    (0..ply.grid().1)
        .map(|iv| in_r(ply, mid_col(ply), iv).z)
        .fold(f64::INFINITY, f64::min)
}

/// The arc length of a grid column.
fn column_length(ply: &Ply, iu: usize) -> f64 {
    (1..ply.grid().1).map(|iv| (in_r(ply, iu, iv) - in_r(ply, iu, iv - 1)).norm()).sum()
}

/// The catenary's sag for a chain of length `length` over a level span `span`.
fn catenary_sag(span: f64, length: f64) -> f64 {
    // sinh(k)/k = length/span with k = span/(2a); sag = a(cosh k - 1).
    let (mut lo, mut hi) = (1e-6_f64, 20.0_f64);
    for _ in 0..200 {
        let k = 0.5 * (lo + hi);
        if k.sinh() / k < length / span {
            lo = k;
        } else {
            hi = k;
        }
    }
    let k = 0.5 * (lo + hi);
    let a = span / (2.0 * k);
    a * (k.cosh() - 1.0)
}

/// Shear angles (radians) of all cells: the angle between the cell's u and v directions minus 90°.
fn shear_angles(ply: &Ply) -> Vec<f64> {
    let (nu, nv) = ply.grid();
    let v = ply.vertices();
    let mut out = Vec::new();
    for iv in 0..nv - 1 {
        for iu in 0..nu - 1 {
            let a = v[ply.index(iu, iv)];
            let b = v[ply.index(iu + 1, iv)];
            let c = v[ply.index(iu + 1, iv + 1)];
            let d = v[ply.index(iu, iv + 1)];
            let eu = ((b - a) + (c - d)).normalize();
            let ev = ((d - a) + (c - b)).normalize();
            out.push(eu.dot(&ev).clamp(-1.0, 1.0).asin());
        }
    }
    out
}

fn rms(values: &[f64]) -> f64 {
    (values.iter().map(|g| g * g).sum::<f64>() / values.len() as f64).sqrt()
}

/// `material` with the prepreg's dimensions and rest span.
fn with_prepreg_geometry(material: &Material) -> Material {
    let p = preset("prepreg");
    Material {
        width_m: p.width_m,
        length_m: p.length_m,
        rest_span_m: p.rest_span_m,
        ..material.clone()
    }
}

// ---------------------------------------------------------------------------------------------
// Configuration.

#[test]
fn presets_validate_and_have_the_documented_values() {
    for name in Material::PRESET_NAMES {
        let m = preset(name);
        assert_eq!(m.name, name);
        m.validate().expect("preset validates");
        assert!(m.length_m > m.rest_span_m, "{name}: the ply must hang with slack");
    }
    let p = preset("prepreg");
    assert_eq!(
        (p.width_m, p.length_m, p.thickness_m, p.rest_span_m, p.reflectivity),
        (0.60, 0.90, 0.45e-3, 0.60, 0.5)
    );
    let s = preset("prepreg_stiff");
    assert!(s.bend_stiffness_n_m > p.bend_stiffness_n_m && s.areal_mass_kg_m2 > p.areal_mass_kg_m2);
    assert!(s.reflectivity > p.reflectivity);
    let c = preset("cotton");
    assert_eq!((c.width_m, c.length_m, c.rest_span_m, c.reflectivity), (0.38, 1.30, 1.05, 0.0));
    assert!(c.bend_stiffness_n_m < 0.05 * p.bend_stiffness_n_m && c.shear_stiffness_n_m < 0.05 * p.shear_stiffness_n_m);
    assert!(c.areal_mass_kg_m2 < p.areal_mass_kg_m2);
    assert!(Material::preset("kevlar").is_none());

    let grasps = GraspConfig::presets();
    assert_eq!(grasps.len(), 9);
    for (k, g) in grasps.iter().enumerate() {
        assert_eq!(g.name, format!("g{}", k + 1));
        g.validate().expect("preset grasp validates");
        assert_eq!(g.spacing, GraspConfig::PRESET_SPACINGS[k / 3]);
        assert_eq!(g.offset, GraspConfig::PRESET_OFFSETS[k % 3]);
    }
    let g1 = GraspConfig::preset("g1").expect("g1");
    assert_eq!((g1.spacing, g1.offset), (0.33, -0.15));
    assert_eq!((g5().spacing, g5().offset), (0.50, 0.0));
    let g9 = GraspConfig::preset("g9").expect("g9");
    assert_eq!((g9.spacing, g9.offset), (0.67, 0.15));
    assert!(GraspConfig::preset("g10").is_none());
    assert_eq!(g9.hands_u_m(0.6), ((0.15 - 0.335) * 0.6, (0.15 + 0.335) * 0.6));
    PlyConfig::default().validate().expect("default config validates");
}

#[test]
fn bad_materials_name_the_field_and_value() {
    type Spoil = fn(&mut Material);
    let cases: [(&str, Spoil); 6] = [
        ("width_m", |m| m.width_m = -0.6),
        ("length_m", |m| m.length_m = f64::NAN),
        ("areal_mass_kg_m2", |m| m.areal_mass_kg_m2 = 0.0),
        ("bend_stiffness_n_m", |m| m.bend_stiffness_n_m = -1.0),
        ("reflectivity", |m| m.reflectivity = 1.5),
        ("damping_per_s", |m| m.damping_per_s = f64::INFINITY),
    ];
    for (field, spoil) in cases {
        let mut m = preset("prepreg");
        spoil(&mut m);
        let err = m.validate().expect_err("must be rejected");
        match &err {
            PlyError::InvalidMaterial { field: f, name, .. } => {
                assert_eq!(*f, field);
                assert_eq!(name, "prepreg");
            }
            other => panic!("wrong error {other:?}"),
        }
        let text = err.to_string();
        assert!(text.contains(field), "{text}");
        // Ply::new refuses it too.
        let r = robot_pose();
        let h = human_pose(&r, 0.0, 0.6, 0.0, 0.0, 0.0);
        assert!(matches!(
            Ply::new(&m, &g5(), &PlyConfig::default(), &r, &h),
            Err(PlyError::InvalidMaterial { .. })
        ));
    }
    let mut m = preset("prepreg");
    m.width_m = -0.6;
    assert!(m.validate().expect_err("negative").to_string().contains("-0.6"));
}

#[test]
fn bad_grasps_and_configs_name_the_value() {
    let off_ply = GraspConfig {
        name: "wide".into(),
        spacing: 0.8,
        offset: 0.2,
    };
    match off_ply.validate() {
        Err(PlyError::InvalidGrasp { field, value, .. }) => {
            assert_eq!(field, "|offset| + spacing/2");
            assert!((value - 0.6).abs() < 1e-12);
        }
        other => panic!("wrong result {other:?}"),
    }
    let h_outside = GraspConfig {
        name: "aside".into(),
        spacing: 0.2,
        offset: 0.3,
    };
    assert!(matches!(h_outside.validate(), Err(PlyError::InvalidGrasp { field: "offset", value, .. }) if value == 0.3));
    let nan = GraspConfig {
        name: "nan".into(),
        spacing: f64::NAN,
        offset: 0.0,
    };
    assert!(matches!(nan.validate(), Err(PlyError::InvalidGrasp { field: "spacing", .. })));
    let err = off_ply.validate().expect_err("off the ply").to_string();
    assert!(err.contains("wide") && err.contains("0.6"), "{err}");

    let bad_cell = PlyConfig {
        cell_size_m: 0.0,
        ..PlyConfig::default()
    };
    assert!(matches!(
        bad_cell.validate(),
        Err(PlyError::InvalidConfig { field: "cell_size_m", .. })
    ));
    let bad_iter = PlyConfig {
        iterations: 0,
        ..PlyConfig::default()
    };
    assert!(matches!(
        bad_iter.validate(),
        Err(PlyError::InvalidConfig { field: "iterations", .. })
    ));
    let bad_sub = PlyConfig {
        max_substep_s: f64::NAN,
        ..PlyConfig::default()
    };
    assert!(matches!(
        bad_sub.validate(),
        Err(PlyError::InvalidConfig {
            field: "max_substep_s",
            ..
        })
    ));
}

#[test]
fn serde_round_trip_and_unknown_fields() {
    for name in Material::PRESET_NAMES {
        let m = preset(name);
        let text = toml::to_string(&m).expect("serialises");
        let back: Material = toml::from_str(&text).expect("parses");
        assert_eq!(back, m);
        let extra = format!("{text}\ncolour = \"black\"\n");
        assert!(toml::from_str::<Material>(&extra).is_err(), "unknown field must be rejected");
    }
    let g: GraspConfig = toml::from_str("name = \"g5\"\nspacing = 0.5\noffset = 0.0\n").expect("parses");
    assert_eq!(g, g5());
    assert!(toml::from_str::<GraspConfig>("name = \"x\"\nspacing = 0.5\noffset = 0.0\nhands = 2\n").is_err());
    // PlyConfig fills missing fields from Default.
    let c: PlyConfig = toml::from_str("cell_size_m = 0.05\n").expect("parses");
    assert_eq!(
        c,
        PlyConfig {
            cell_size_m: 0.05,
            ..PlyConfig::default()
        }
    );
    assert!(toml::from_str::<PlyConfig>("cell_size = 0.05\n").is_err());
}

#[test]
fn bad_step_input_is_an_error_and_changes_nothing() {
    let r = robot_pose();
    let h = human_pose(&r, 0.0, 0.6, 0.0, 0.0, 0.0);
    let mut ply = Ply::new(&preset("prepreg"), &g5(), &PlyConfig::default(), &r, &h).expect("valid");
    for _ in 0..10 {
        ply.step(0.002, &r, &h).expect("valid step");
    }
    let before: Vec<Point3<f64>> = ply.vertices().to_vec();
    let (t0, s0) = (ply.time_s(), ply.max_speed());
    let nan_pose = Isometry3::from_parts(Translation3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity());
    assert!(matches!(
        ply.step(0.002, &nan_pose, &h),
        Err(PlyError::NonFinitePose { which: "robot", .. })
    ));
    assert!(matches!(
        ply.step(0.002, &r, &nan_pose),
        Err(PlyError::NonFinitePose { which: "human", .. })
    ));
    for dt in [f64::NAN, 0.0, -0.002, f64::INFINITY, 5.0] {
        assert!(matches!(ply.step(dt, &r, &h), Err(PlyError::InvalidTimeStep { .. })), "dt {dt}");
    }
    assert!(matches!(
        ply.settle(&r, &h, f64::NAN, 1e-3),
        Err(PlyError::InvalidSettle { field: "max_time_s", .. })
    ));
    assert!(matches!(
        ply.settle(&r, &h, 1.0, -1.0),
        Err(PlyError::InvalidSettle {
            field: "speed_tol_m_s",
            ..
        })
    ));
    assert!(matches!(ply.settle(&nan_pose, &h, 1.0, 1e-3), Err(PlyError::NonFinitePose { .. })));
    assert_eq!(ply.vertices(), &before[..]);
    assert_eq!((ply.time_s(), ply.max_speed()), (t0, s0));
    assert!(Ply::new(&preset("prepreg"), &g5(), &PlyConfig::default(), &nan_pose, &h).is_err());
}

// ---------------------------------------------------------------------------------------------
// Mesh and held particles.

#[test]
fn mesh_indices_winding_and_held_particles() {
    let m = preset("prepreg");
    let ply = settled(&m, &g5(), [0.0, 0.6, 0.0, 0.0, 0.0]);
    let (nu, nv) = ply.grid();
    assert_eq!(nu % 2, 1, "u = 0 must be a grid column");
    assert_eq!((nu, nv), (21, 31));
    assert_eq!(ply.vertices().len(), nu * nv);
    assert_eq!(ply.index(3, 2), 2 * nu + 3);
    assert_eq!(ply.material_coords(0, nv - 1), (-0.3, 0.9));
    let tris = ply.triangles();
    assert_eq!(tris.len(), 2 * (nu - 1) * (nv - 1));
    assert!(tris.iter().flatten().all(|&i| (i as usize) < nu * nv));
    // Winding: a ply built with H beyond its length starts flat in R's x-y plane; there every
    // triangle's normal is R's +z.
    let r = robot_pose();
    let rz = r.rotation * Vector3::z();
    let flat = Ply::new(&m, &g5(), &PlyConfig::default(), &r, &human_pose(&r, 0.0, 1.0, 0.0, 0.0, 0.0)).expect("valid");
    let fv = flat.vertices();
    for t in flat.triangles() {
        let n = (fv[t[1] as usize] - fv[t[0] as usize])
            .cross(&(fv[t[2] as usize] - fv[t[0] as usize]))
            .normalize();
        assert!(n.dot(&rz) > 1.0 - 1e-9, "triangle {t:?} normal {n:?}");
    }
    let mut normals = Vec::new();
    ply.vertex_normals_into(&mut normals);
    assert_eq!(normals.len(), nu * nv);
    // Hanging: the normal at the deepest point points up.
    assert!(normals[ply.index(mid_col(&ply), (nv - 1) / 2)].dot(&rz) > 0.9);
    let v = ply.vertices();

    // Held particles: the gripper holds |u| <= 0.15 on the robot's edge, the hands (g5: ±0.15)
    // the person's edge; they sit exactly on the frames.
    let h = human_pose(&r, 0.0, 0.6, 0.0, 0.0, 0.0);
    for iu in 0..nu {
        let (u, _) = ply.material_coords(iu, 0);
        let robot_held = ply.is_held(ply.index(iu, 0));
        assert_eq!(robot_held, u.abs() <= 0.15 + 1e-9, "robot edge u = {u}");
        if robot_held {
            assert!((v[ply.index(iu, 0)] - r * Point3::new(u, 0.0, 0.0)).norm() < 1e-12);
        }
        let human_held = ply.is_held(ply.index(iu, nv - 1));
        assert_eq!(human_held, u.abs() <= 0.15 + 1e-9, "person edge u = {u}");
        if human_held {
            assert!((v[ply.index(iu, nv - 1)] - h * Point3::new(u, 0.0, 0.0)).norm() < 1e-12);
        }
        assert!(!ply.is_held(ply.index(iu, nv / 2)));
    }
    // An off-centre grasp holds the columns between its hands: g1 = [-0.249, 0.009] · ... of 0.6.
    let g1 = GraspConfig::preset("g1").expect("g1");
    let ply1 = Ply::new(&m, &g1, &PlyConfig::default(), &r, &h).expect("valid");
    let held_u: Vec<f64> = (0..nu)
        .filter(|&iu| ply1.is_held(ply1.index(iu, nv - 1)))
        .map(|iu| ply1.material_coords(iu, 0).0)
        .collect();
    let (lo, hi) = g1.hands_u_m(0.6);
    assert!(held_u.iter().all(|&u| u >= lo - 1e-9 && u <= hi + 1e-9));
    assert_eq!(held_u.len(), 7, "{held_u:?} between {lo} and {hi}");
}

#[test]
fn one_long_step_interpolates_the_frames_like_many_short_ones() {
    // A 0.1 s step that moves and turns H (5 cm, 0.2 rad) interpolates the grasp poses over its
    // substeps: it ends where fifty 2 ms steps along the same straight-line motion end, and the
    // held particles sit on the new frame.
    let m = preset("prepreg");
    let r = robot_pose();
    let start = settled(&m, &g5(), [0.0, 0.6, 0.0, 0.0, 0.0]);
    let (x1, rz1) = (0.05, 0.2);
    let mut one = start.clone();
    let h_end = human_pose(&r, x1, 0.6, 0.0, 0.0, rz1);
    one.step(0.1, &r, &h_end).expect("valid step");
    let mut many = start.clone();
    for k in 1..=50 {
        let f = k as f64 / 50.0;
        many.step(0.002, &r, &human_pose(&r, x1 * f, 0.6, 0.0, 0.0, rz1 * f))
            .expect("valid step");
    }
    let worst = one
        .vertices()
        .iter()
        .zip(many.vertices())
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(worst < 1e-3, "one long step differs from many short ones by {worst} m");
    // Against a teleport: the free particles next to the person's edge lag behind it.
    let (_, nv) = one.grid();
    let mc = mid_col(&one);
    assert!((one.vertices()[one.index(mc, nv - 1)] - Point3::from(h_end.translation.vector)).norm() < 1e-12);
    assert_eq!(one.grasp_poses(), (r, h_end));
    assert!(one.max_speed() < 2.0, "speed {}", one.max_speed());
    assert!((one.time_s() - start.time_s() - 0.1).abs() < 1e-12);
}

// ---------------------------------------------------------------------------------------------
// The rest shape.

#[test]
fn rest_shape_is_symmetric_sags_like_a_catenary_and_keeps_its_length() {
    for name in ["prepreg", "prepreg_stiff", "cotton"] {
        let m = preset(name);
        let r = robot_pose();
        let h = human_pose(&r, 0.0, m.rest_span_m, 0.0, 0.0, 0.0);
        let mut ply = Ply::new(&m, &g5(), &PlyConfig::default(), &r, &h).expect("valid");
        let report = ply.settle(&r, &h, SETTLE_MAX_S, SETTLE_TOL_M_S).expect("valid");
        assert!(report.converged && report.time_s < 4.0, "{name}: {report:?}");
        assert!(ply.vertices().iter().all(|p| p.coords.iter().all(|c| c.is_finite())));
        let (nu, nv) = ply.grid();

        // Mirror symmetry about R's x = 0 plane: everywhere within 3 mm for the prepregs; limp
        // cotton's free flaps beside the hands fold over one way or the other, so there only the
        // part between the hands is held to 4 mm (and the whole to the flaps' width, 9.5 cm).
        let (mut worst_all, mut worst_centre) = (0.0_f64, 0.0_f64);
        let (_, hand) = g5().hands_u_m(m.width_m);
        for iv in 0..nv {
            for iu in 0..nu {
                let a = in_r(&ply, iu, iv);
                let b = in_r(&ply, nu - 1 - iu, iv);
                let e = (a - Point3::new(-b.x, b.y, b.z)).norm();
                worst_all = worst_all.max(e);
                if ply.material_coords(iu, iv).0.abs() <= hand + 1e-9 {
                    worst_centre = worst_centre.max(e);
                }
            }
        }
        if name == "cotton" {
            assert!(
                worst_centre < 0.004 && worst_all < 0.095,
                "{name}: mirror error {worst_centre} / {worst_all} m"
            );
        } else {
            assert!(worst_all < 0.003, "{name}: mirror error {worst_all} m");
        }

        // The mid-line sags below the chord (z = 0 in R); the deepest point is mid-span; the sag
        // is the catenary's within 1.5 cm (clamped ends and bending stiffness deepen it a little).
        let sag = -midline_min_z(&ply);
        let cat = catenary_sag(m.rest_span_m, m.length_m);
        assert!(sag > 0.1, "{name}: sag {sag}");
        assert!((sag - cat).abs() < 0.015, "{name}: sag {sag} vs catenary {cat}");
        let lowest = (0..nv).min_by(|&a, &b| in_r(&ply, mid_col(&ply), a).z.total_cmp(&in_r(&ply, mid_col(&ply), b).z));
        assert!(
            lowest.is_some_and(|iv| iv.abs_diff((nv - 1) / 2) <= 1),
            "{name}: lowest at {lowest:?}"
        );
        for iv in 1..nv - 1 {
            assert!(in_r(&ply, mid_col(&ply), iv).z < 0.0, "{name}: mid-line above the chord at {iv}");
        }
        // Practically inextensible under its own weight: the mid-line keeps its length.
        let len = column_length(&ply, mid_col(&ply));
        assert!((len - m.length_m).abs() < 0.005 * m.length_m, "{name}: mid-line length {len}");
    }
}

#[test]
fn the_shape_in_r_does_not_depend_on_where_r_is() {
    // Same deformation state with R yawed and moved in W: the same shape in R (gravity is along
    // R's -z in both).
    let m = preset("prepreg");
    let a = settled(&m, &g5(), [0.03, 0.6, 0.0, 0.0, 0.1]);
    let r2 = Isometry3::from_parts(Translation3::new(-0.3, 0.4, 0.7), UnitQuaternion::from_euler_angles(0.0, 0.0, -1.2));
    let h2 = r2 * Isometry3::from_parts(Translation3::new(0.03, 0.6, 0.0), UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1));
    let mut b = Ply::new(&m, &g5(), &PlyConfig::default(), &r2, &h2).expect("valid");
    assert!(b.settle(&r2, &h2, SETTLE_MAX_S, SETTLE_TOL_M_S).expect("valid").converged);
    let worst = a
        .vertices()
        .iter()
        .zip(b.vertices())
        .map(|(pa, pb)| (robot_pose().inverse() * pa - r2.inverse() * pb).norm())
        .fold(0.0, f64::max);
    assert!(worst < 0.003, "shape differs by {worst} m");
}

// ---------------------------------------------------------------------------------------------
// Materials.

#[test]
fn cotton_sags_and_shears_more_than_prepreg_in_the_same_geometry() {
    let prepreg = preset("prepreg");
    let stiff = preset("prepreg_stiff");
    let cotton = with_prepreg_geometry(&preset("cotton"));
    let rest = [0.0, 0.6, 0.0, 0.0, 0.0];

    // Sag of the unsupported parts: the robot's edge outside the 30 cm gripper (15 cm flaps on
    // either side) droops more the less bending stiffness the ply has.
    let flap_droop = |ply: &Ply| {
        let (nu, _) = ply.grid();
        let flap: Vec<f64> = (0..nu)
            .filter(|&iu| !ply.is_held(ply.index(iu, 0)))
            .map(|iu| -in_r(ply, iu, 0).z)
            .collect();
        flap.iter().sum::<f64>() / flap.len() as f64
    };
    let corner_droop = |ply: &Ply| -in_r(ply, 0, 0).z.min(in_r(ply, ply.grid().0 - 1, 0).z);
    let (p, s, c) = (
        settled(&prepreg, &g5(), rest),
        settled(&stiff, &g5(), rest),
        settled(&cotton, &g5(), rest),
    );
    let (dp, ds, dc) = (flap_droop(&p), flap_droop(&s), flap_droop(&c));
    assert!(ds < dp && dp < dc, "flap droop stiff {ds} < prepreg {dp} < cotton {dc}");
    assert!(dc > 1.5 * dp, "cotton's flaps must droop visibly more: {dc} vs {dp}");
    assert!(corner_droop(&c) > corner_droop(&p) + 0.02);
    // The mid-span sag: both near the catenary, cotton at least as deep.
    assert!(-midline_min_z(&c) > -midline_min_z(&p) - 0.002);

    // H displaced by 0.1 m along x: the shear. The prepreg accommodates it almost without shear
    // (it twists and swings as a near-isometric sheet); the cotton shears, strongly and locally.
    let shifted = [0.1, 0.6, 0.0, 0.0, 0.0];
    let (ps, cs) = (settled(&prepreg, &g5(), shifted), settled(&cotton, &g5(), shifted));
    let (gp, gc) = (shear_angles(&ps), shear_angles(&cs));
    let (rms_p, rms_c) = (rms(&gp), rms(&gc));
    let max_p = gp.iter().fold(0.0_f64, |m, g| m.max(g.abs()));
    let max_c = gc.iter().fold(0.0_f64, |m, g| m.max(g.abs()));
    assert!(rms_c > 4.0 * rms_p, "rms shear cotton {rms_c} vs prepreg {rms_p} rad");
    assert!(
        max_c > 5.0 * max_p && max_c > 10f64.to_radians(),
        "max shear cotton {max_c} vs prepreg {max_p} rad"
    );
    // And the shift itself makes the cotton shear more than it does at rest.
    assert!(rms_c > rms(&shear_angles(&c)));
}

// ---------------------------------------------------------------------------------------------
// Directions of the response.

#[test]
fn stepping_back_lifts_the_ply_towards_the_chord_and_makes_it_taut() {
    let m = preset("prepreg");
    let sags: Vec<f64> = [0.495, 0.6, 0.705, 0.8]
        .iter()
        .map(|&y| -midline_min_z(&settled(&m, &g5(), [0.0, y, 0.0, 0.0, 0.0])))
        .collect();
    for w in sags.windows(2) {
        assert!(w[1] < w[0] - 0.02, "sag must shrink as H steps back: {sags:?}");
    }
    // Beyond the ply's length (span = length + 0.105): taut, practically on the chord.
    let taut = settled(&m, &g5(), [0.0, m.length_m + 0.105, 0.0, 0.0, 0.0]);
    let sag = -midline_min_z(&taut);
    assert!(sag < 0.01, "taut sag {sag}");
    assert!(column_length(&taut, mid_col(&taut)) > m.length_m, "the taut ply is stretched");
}

#[test]
fn lifting_the_persons_end_raises_it() {
    let m = preset("prepreg");
    let rest = settled(&m, &g5(), [0.0, 0.6, 0.0, 0.0, 0.0]);
    let up = settled(&m, &g5(), [0.0, 0.6, 0.105, 0.0, 0.0]);
    let down = settled(&m, &g5(), [0.0, 0.6, -0.105, 0.0, 0.0]);
    let nv = rest.grid().1;
    let mc = mid_col(&rest);
    for iv in [nv / 2, 3 * nv / 4, nv - 3] {
        assert!(in_r(&up, mc, iv).z > in_r(&rest, mc, iv).z + 0.02, "iv {iv}");
        assert!(in_r(&down, mc, iv).z < in_r(&rest, mc, iv).z - 0.02, "iv {iv}");
    }
    // The lowest point moves towards the lower end.
    let argmin = |p: &Ply| (0..nv).min_by(|&a, &b| in_r(p, mc, a).z.total_cmp(&in_r(p, mc, b).z)).unwrap_or(0);
    assert!(argmin(&up) < argmin(&rest) && argmin(&rest) < argmin(&down));
}

#[test]
fn a_sideways_step_shifts_the_midline_sideways() {
    let m = preset("prepreg");
    let mean_x = |p: &Ply| (0..p.grid().1).map(|iv| in_r(p, mid_col(p), iv).x).sum::<f64>() / p.grid().1 as f64;
    let plus = settled(&m, &g5(), [0.105, 0.6, 0.0, 0.0, 0.0]);
    let minus = settled(&m, &g5(), [-0.105, 0.6, 0.0, 0.0, 0.0]);
    assert!(mean_x(&plus) > 0.03, "{}", mean_x(&plus));
    assert!(mean_x(&minus) < -0.03, "{}", mean_x(&minus));
    // Monotone from the robot's edge (x = 0) to the person's (x = 0.105).
    let nv = plus.grid().1;
    for iv in 1..nv {
        assert!(
            in_r(&plus, mid_col(&plus), iv).x > in_r(&plus, mid_col(&plus), iv - 1).x - 1e-3,
            "iv {iv}"
        );
    }
}

#[test]
fn rotating_the_persons_edge_twists_the_ply() {
    let m = preset("prepreg");
    let rest = settled(&m, &g5(), [0.0, 0.6, 0.0, 0.0, 0.0]);
    let (nu, nv) = rest.grid();
    let (left, right) = (0, nu - 1);
    // rz = +20°: the person's +u end comes towards +y, the -u end towards -y (the free corners
    // too); the -u side gets more slack and sags deeper.
    let rz = settled(&m, &g5(), [0.0, 0.6, 0.0, 0.0, 20f64.to_radians()]);
    let edge = nv - 1;
    assert!(in_r(&rz, right, edge).y > in_r(&rest, right, edge).y + 0.03);
    assert!(in_r(&rz, left, edge).y < in_r(&rest, left, edge).y - 0.03);
    assert!(in_r(&rz, left, nv / 2).z < in_r(&rz, right, nv / 2).z - 0.005);
    // ry = +20° (about R's y): the +u end goes down, the -u end up.
    let ry = settled(&m, &g5(), [0.0, 0.6, 0.0, 20f64.to_radians(), 0.0]);
    assert!(in_r(&ry, right, edge).z < in_r(&rest, right, edge).z - 0.03);
    assert!(in_r(&ry, left, edge).z > in_r(&rest, left, edge).z + 0.03);
    // The tilt carries into the ply: at 3/4 of the length the +u side is lower.
    assert!(in_r(&ry, right, 3 * nv / 4).z < in_r(&ry, left, 3 * nv / 4).z);
}

// ---------------------------------------------------------------------------------------------
// Determinism and stability.

/// The person's trajectory in R: a trapezoidal-velocity move (0.5 m/s, 2 m/s²) through the
/// corners of the paper's envelope, with rotations at 1 rad/s; `t` in seconds.
fn script(t: f64, span: f64) -> [f64; 5] {
    // Piecewise: each leg moves one component by ±0.105 m (or ±20°) and back.
    let legs: [(usize, f64); 8] = [
        (0, 0.105),
        (0, -0.105),
        (1, 0.105),
        (1, -0.105),
        (2, 0.105),
        (2, -0.105),
        (3, 0.35),
        (4, -0.35),
    ];
    let (v_max, a_max) = (0.5, 2.0);
    let mut d = [0.0, span, 0.0, 0.0, 0.0];
    let mut t_left = t;
    for (axis, amp) in legs {
        // Rotations: 1 rad/s, 4 rad/s² so the leg timing is like the translations'.
        let (v, a) = if axis >= 3 { (1.0, 4.0) } else { (v_max, a_max) };
        let dist = amp.abs();
        let t_acc = v / a;
        let t_move = dist / v + t_acc; // trapezoid duration (dist > v²/a here)
        let pos = |s: f64| {
            if s <= 0.0 {
                0.0
            } else if s < t_acc {
                0.5 * a * s * s
            } else if s < t_move - t_acc {
                0.5 * a * t_acc * t_acc + v * (s - t_acc)
            } else if s < t_move {
                dist - 0.5 * a * (t_move - s).powi(2)
            } else {
                dist
            }
        };
        let leg = 2.0 * t_move;
        if t_left < leg {
            let out = if t_left < t_move {
                pos(t_left)
            } else {
                dist - pos(t_left - t_move)
            };
            d[axis] += out * amp.signum();
            return d;
        }
        t_left -= leg;
    }
    d
}

fn run_script(material: &Material, seconds: f64, robot_moves: bool) -> (Ply, f64, f64) {
    let r0 = robot_pose();
    let robot_at = |t: f64| {
        if robot_moves {
            // The robot walks along W's x at 0.3 m/s and yaws slowly.
            Isometry3::from_parts(
                Translation3::new(0.3 * t, 0.0, 0.0),
                UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2 * t),
            ) * r0
        } else {
            r0
        }
    };
    let at = |t: f64| {
        let d = script(t, material.rest_span_m);
        let r = robot_at(t);
        (r, human_pose(&r, d[0], d[1], d[2], d[3], d[4]))
    };
    let (r, h) = at(0.0);
    let mut ply = Ply::new(material, &g5(), &PlyConfig::default(), &r, &h).expect("valid");
    assert!(ply.settle(&r, &h, SETTLE_MAX_S, SETTLE_TOL_M_S).expect("valid").converged);
    let dt = 0.002;
    let (mut max_speed, mut max_reach) = (0.0_f64, 0.0_f64);
    let steps = (seconds / dt).round() as usize;
    for k in 1..=steps {
        let (r, h) = at(k as f64 * dt);
        ply.step(dt, &r, &h).expect("stable step");
        max_speed = max_speed.max(ply.max_speed());
        let reach = ply.vertices().iter().map(|p| (r.inverse() * p).coords.norm()).fold(0.0, f64::max);
        max_reach = max_reach.max(reach);
    }
    (ply, max_speed, max_reach)
}

#[test]
fn identical_runs_are_bit_identical() {
    let m = preset("prepreg");
    let (a, _, _) = run_script(&m, 1.5, true);
    let (b, _, _) = run_script(&m, 1.5, true);
    assert_eq!(a.vertices(), b.vertices());
    assert_eq!(a.velocities(), b.velocities());
}

#[test]
fn fast_moves_through_the_envelope_stay_stable() {
    // The whole script is about 8.5 s: every translation leg ±0.105 m at 0.5 m/s, 2 m/s², the
    // rotations ±20°; the robot walks and turns at the same time.
    for name in ["prepreg", "cotton"] {
        let m = preset(name);
        let (ply, max_speed, max_reach) = run_script(&m, 8.5, true);
        assert!(ply.vertices().iter().all(|p| p.coords.iter().all(|c| c.is_finite())), "{name}");
        assert!(max_speed < 4.0, "{name}: max particle speed {max_speed} m/s");
        assert!(max_reach < m.length_m + 0.2, "{name}: a vertex {max_reach} m from R");
    }
}

#[test]
fn over_stretching_does_not_explode() {
    let m = preset("prepreg");
    let r = robot_pose();
    let reach = |ply: &Ply| ply.vertices().iter().map(|p| (r.inverse() * p).coords.norm()).fold(0.0, f64::max);
    // H steps back at up to 0.5 m/s with ±2 m/s² accelerations, then holds.
    let pull = |ply: &mut Ply, from: f64, to: f64, hold_s: f64| {
        let dt = 0.002;
        let (mut y, mut v) = (from, 0.0_f64);
        let mut max_speed = 0.0_f64;
        let steps = (((to - from) / 0.5 + 0.25 + hold_s) / dt).round() as usize;
        for _ in 0..steps {
            v = (v + 2.0 * dt).min(0.5).min((2.0 * 2.0 * (to - y)).max(0.0).sqrt());
            y = (y + v * dt).min(to);
            ply.step(dt, &r, &human_pose(&r, 0.0, y, 0.0, 0.0, 0.0)).expect("stable");
            max_speed = max_speed.max(ply.max_speed());
            assert!(reach(ply) < m.length_m + 0.2, "reach {}", reach(ply));
        }
        max_speed
    };
    // Pulled to the envelope's far end (0.705 m): still slack, smooth.
    let mut ply = settled(&m, &g5(), [0.0, 0.6, 0.0, 0.0, 0.0]);
    let v = pull(&mut ply, 0.6, 0.705, 1.0);
    assert!(v < 1.5, "max speed {v} m/s pulling to 0.705 m");
    // On to 0.105 m beyond the ply's length: it snaps taut (the inextensible sheet whips its
    // free corners), stays bounded and calms down while held there.
    let v = pull(&mut ply, 0.705, m.length_m + 0.105, 0.0);
    assert!(v < 15.0, "max speed {v} m/s while snapping taut");
    let v_hold = pull(&mut ply, m.length_m + 0.105, m.length_m + 0.105, 3.0);
    assert!(
        v_hold < 15.0 && ply.max_speed() < 1.0,
        "still {} m/s after 3 s held taut",
        ply.max_speed()
    );
    assert!(ply.vertices().iter().all(|p| p.coords.iter().all(|c| c.is_finite())));
    // The corners of the envelope with the largest rotations and the widest grasp, and beyond.
    for d in [
        [0.105, 0.705, 0.105, 0.35, 0.35],
        [-0.105, 0.705, -0.105, -0.35, -0.35],
        [0.105, 1.005, 0.105, 0.35, -0.35],
    ] {
        let p = settled(&m, &GraspConfig::preset("g9").expect("g9"), d);
        assert!(reach(&p) < m.length_m + 0.2, "{d:?}");
    }
}
