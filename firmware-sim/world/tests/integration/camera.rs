//! Tests of the simulated depth camera (analytic scenes).

#![allow(clippy::unwrap_used)]

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use plyfollow_world::camera::{
    CameraError, DepthImage, Intrinsics, Mesh, OwnedMesh, PRESET_NAMES, Renderer, SensorModel, Surface, look_at,
};

fn nfov() -> Intrinsics {
    Intrinsics::preset("nfov_2x2binned").unwrap()
}

fn wfov() -> Intrinsics {
    Intrinsics::preset("wfov_2x2binned").unwrap()
}

/// A rectangle of half sizes (hx, hy) in the x-y plane of `pose`.
fn rect(pose: &Isometry3<f64>, hx: f64, hy: f64, surface: Surface) -> OwnedMesh {
    OwnedMesh::quad(
        [
            pose * Point3::new(-hx, -hy, 0.0),
            pose * Point3::new(hx, -hy, 0.0),
            pose * Point3::new(hx, hy, 0.0),
            pose * Point3::new(-hx, hy, 0.0),
        ],
        surface,
    )
}

/// A rectangle perpendicular to the optical axis of an identity camera at depth `z`.
fn wall(z: f64, half: f64, surface: Surface) -> OwnedMesh {
    rect(&Isometry3::translation(0.0, 0.0, z), half, half, surface)
}

/// A plane through (0, 0, 1) in the camera frame, rotated by `deg` about the camera x axis.
fn tilted_pose(deg: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 1.0),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), deg.to_radians()),
    )
}

/// The incidence angle (degrees) of the ray through pixel (u, v) on a plane of normal `n`.
fn incidence_deg(intr: &Intrinsics, u: u32, v: u32, n: &Vector3<f64>) -> f64 {
    let r = intr.back_project(f64::from(u), f64::from(v), 1.0).coords;
    (n.dot(&r).abs() / (n.norm() * r.norm())).acos().to_degrees()
}

fn render(intr: Intrinsics, pose: &Isometry3<f64>, meshes: &[&OwnedMesh], sensor: &SensorModel, seed: u64) -> (Renderer, DepthImage) {
    let mut r = Renderer::new(intr).unwrap();
    let mut img = r.new_image();
    let meshes: Vec<Mesh> = meshes.iter().map(|m| m.as_mesh()).collect();
    r.render(pose, &meshes, sensor, seed, &mut img).unwrap();
    (r, img)
}

fn pixels(intr: &Intrinsics) -> impl Iterator<Item = (u32, u32)> + use<> {
    let (w, h) = (intr.width, intr.height);
    (0..h).flat_map(move |v| (0..w).map(move |u| (u, v)))
}

// --------------------------------------------------------------------------------------------------
// Intrinsics, look_at
// --------------------------------------------------------------------------------------------------

#[test]
fn presets_validate_and_unknown_is_an_error() {
    for name in PRESET_NAMES {
        let i = Intrinsics::preset(name).unwrap();
        i.validate().unwrap();
        assert_eq!(i.fx, 252.0);
        Renderer::new(i).unwrap();
    }
    let n = nfov();
    assert_eq!((n.width, n.height), (320, 288));
    let w = wfov();
    assert_eq!((w.width, w.height), (512, 512));
    for name in PRESET_NAMES {
        let s = SensorModel::azure_kinect(name).unwrap();
        s.validate().unwrap();
        assert!(s.min_range_m < 0.6 && s.max_range_m > 2.5);
    }
    assert_eq!(SensorModel::azure_kinect("wfov_2x2binned").unwrap(), SensorModel::default());
    assert!(SensorModel::azure_kinect("nfov_unbinned").is_err());
    let err = Intrinsics::preset("nfov_unbinned").unwrap_err();
    assert!(matches!(err, CameraError::UnknownPreset { .. }));
    assert!(err.to_string().contains("nfov_unbinned"));
}

#[test]
fn bad_intrinsics_name_the_field() {
    let good = nfov();
    let cases: [(Intrinsics, &str); 7] = [
        (Intrinsics { fx: 0.0, ..good }, "fx"),
        (Intrinsics { fx: -252.0, ..good }, "fx"),
        (Intrinsics { fy: f64::NAN, ..good }, "fy"),
        (Intrinsics { width: 0, ..good }, "width"),
        (Intrinsics { height: 0, ..good }, "height"),
        (Intrinsics { cx: f64::INFINITY, ..good }, "cx"),
        (Intrinsics { cy: f64::NAN, ..good }, "cy"),
    ];
    for (intr, name) in cases {
        let err = intr.validate().unwrap_err();
        match &err {
            CameraError::InvalidIntrinsics { field, .. } => assert_eq!(*field, name),
            other => panic!("unexpected {other:?}"),
        }
        assert!(err.to_string().contains(name), "{err}");
        assert!(Renderer::new(intr).is_err());
    }
}

#[test]
fn intrinsics_serde_round_trip_and_unknown_field() {
    let i = wfov();
    let text = toml::to_string(&i).unwrap();
    let back: Intrinsics = toml::from_str(&text).unwrap();
    assert_eq!(back, i);
    let bad = format!("{text}\nk1 = 0.1\n");
    assert!(toml::from_str::<Intrinsics>(&bad).is_err());
}

#[test]
fn project_and_back_project_are_inverse() {
    let i = nfov();
    let p = Point3::new(0.1, -0.05, 0.8);
    let px = i.project(&p).unwrap();
    assert!((px.x - (252.0 * 0.125 + 159.5)).abs() < 1e-12);
    assert!((px.y - (252.0 * -0.0625 + 143.5)).abs() < 1e-12);
    let q = i.back_project(px.x, px.y, 0.8);
    assert!((q - p).norm() < 1e-12);
    assert!(i.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
}

#[test]
fn look_at_builds_an_opencv_pose() {
    let eye = Point3::new(1.0, 2.0, 3.0);
    let pose = look_at(eye, Point3::new(1.0, 2.0, 0.0), Vector3::new(0.0, 1.0, 0.0)).unwrap();
    // z forward (down in W), y down in the image = −up, x right.
    assert!((pose * Point3::new(0.0, 0.0, 1.0) - Point3::new(1.0, 2.0, 2.0)).norm() < 1e-12);
    assert!((pose.rotation * Vector3::y() - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    assert!((pose.rotation * Vector3::x() - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
    assert!(look_at(eye, eye, Vector3::z()).is_err());
    assert!(look_at(eye, Point3::new(1.0, 2.0, 0.0), Vector3::z()).is_err());
    assert!(look_at(Point3::new(f64::NAN, 0.0, 0.0), Point3::origin(), Vector3::z()).is_err());
}

// --------------------------------------------------------------------------------------------------
// Geometry
// --------------------------------------------------------------------------------------------------

#[test]
fn perpendicular_plane_reproduces_its_distance_on_every_pixel() {
    for intr in [nfov(), wfov()] {
        for z in [1.0, 1.537, 0.3127] {
            let plane = wall(z, 5.0, Surface::MATTE);
            let (_, img) = render(intr, &Isometry3::identity(), &[&plane], &SensorModel::ideal(), 0);
            let want = z * 1000.0;
            for (u, v) in pixels(&intr) {
                let d = f64::from(img.get(u, v).unwrap());
                assert!((d - want).abs() <= 0.5 + 1e-9, "({u}, {v}): {d} vs {want}");
            }
        }
    }
}

#[test]
fn perpendicular_plane_from_a_general_pose() {
    // The same plane at 1.537 m in front of a camera that is placed and turned arbitrarily in W.
    let intr = wfov();
    let cam = Isometry3::from_parts(Translation3::new(0.4, -1.2, 2.3), UnitQuaternion::from_euler_angles(0.7, -0.4, 2.1));
    let plane = rect(&(cam * Isometry3::translation(0.0, 0.0, 1.537)), 4.0, 4.0, Surface::MATTE);
    let (_, img) = render(intr, &cam, &[&plane], &SensorModel::ideal(), 0);
    assert!(
        img.data.iter().all(|&d| d == 1537),
        "{:?}",
        img.data.iter().filter(|&&d| d != 1537).count()
    );
}

#[test]
fn tilted_plane_reproduces_the_analytic_depth() {
    let intr = nfov();
    let pose = tilted_pose(30.0);
    let n = pose.rotation * Vector3::z();
    let plane = rect(&pose, 5.0, 5.0, Surface::MATTE);
    let (_, img) = render(intr, &Isometry3::identity(), &[&plane], &SensorModel::ideal(), 0);
    let mut max_err: f64 = 0.0;
    for (u, v) in pixels(&intr) {
        // The plane n·p = n·(0, 0, 1) along the ray (x', y', 1) · z.
        let r = intr.back_project(f64::from(u), f64::from(v), 1.0).coords;
        let z = n.z / n.dot(&r);
        let d = f64::from(img.get(u, v).unwrap());
        max_err = max_err.max((d - z * 1000.0).abs());
    }
    assert!(max_err <= 0.5 + 1e-6, "max error {max_err} mm");
}

#[test]
fn partially_seen_plane_leaves_the_rest_empty() {
    // Edges half-way between pixel centres: columns 101..=200 and rows 51..=120 are covered.
    let intr = nfov();
    let z = 1.2;
    let x = |u: f64| (u - intr.cx) / intr.fx * z;
    let y = |v: f64| (v - intr.cy) / intr.fy * z;
    let plane = OwnedMesh::quad(
        [
            Point3::new(x(100.5), y(50.5), z),
            Point3::new(x(200.5), y(50.5), z),
            Point3::new(x(200.5), y(120.5), z),
            Point3::new(x(100.5), y(120.5), z),
        ],
        Surface::MATTE,
    );
    let (r, img) = render(intr, &Isometry3::identity(), &[&plane], &SensorModel::ideal(), 0);
    for (u, v) in pixels(&intr) {
        let inside = (101..=200).contains(&u) && (51..=120).contains(&v);
        let want = if inside { 1200 } else { 0 };
        assert_eq!(img.get(u, v).unwrap(), want, "({u}, {v})");
        assert_eq!(r.mesh_at(u, v), inside.then_some(0));
    }
    assert_eq!(img.valid_count(), 100 * 70);
}

#[test]
fn plane_crossing_the_near_plane_is_clipped_without_artefacts() {
    // A floor 0.3 m below the camera (camera y is down) from 5 m behind to 5 m in front of it.
    let intr = wfov();
    let floor = OwnedMesh::quad(
        [
            Point3::new(-20.0, 0.3, -5.0),
            Point3::new(20.0, 0.3, -5.0),
            Point3::new(20.0, 0.3, 5.0),
            Point3::new(-20.0, 0.3, 5.0),
        ],
        Surface::MATTE,
    );
    let (_, img) = render(intr, &Isometry3::identity(), &[&floor], &SensorModel::ideal(), 0);
    let mut checked = 0;
    for (u, v) in pixels(&intr) {
        let r = intr.back_project(f64::from(u), f64::from(v), 1.0);
        let d = f64::from(img.get(u, v).unwrap());
        if r.y <= 0.0 {
            assert_eq!(d, 0.0, "({u}, {v}) above the horizon");
            continue;
        }
        let z = 0.3 / r.y;
        if z > 5.001 {
            assert_eq!(d, 0.0, "({u}, {v}) beyond the far edge");
        } else if z < 4.999 {
            assert!((d - z * 1000.0).abs() <= 0.5 + 1e-6, "({u}, {v}): {d} vs {}", z * 1000.0);
            checked += 1;
        }
    }
    assert!(checked > 50_000, "{checked}");
}

#[test]
fn small_cuboid_appears_where_the_intrinsics_predict() {
    let intr = nfov();
    let cam = look_at(Point3::new(0.5, -0.3, 1.4), Point3::new(0.2, 0.4, 0.0), Vector3::z()).unwrap();
    for p_c in [
        Point3::new(0.1, -0.05, 0.8),
        Point3::new(-0.23, 0.17, 1.1),
        Point3::new(0.0, 0.0, 0.6),
    ] {
        let half = 0.004;
        let cube = OwnedMesh::cuboid(
            &Isometry3::from_parts((cam * p_c).coords.into(), cam.rotation),
            Vector3::repeat(half),
            Surface::MATTE,
        );
        let (_, img) = render(intr, &cam, &[&cube], &SensorModel::ideal(), 0);
        let want = intr.project(&p_c).unwrap();
        let (mut su, mut sv, mut n) = (0.0, 0.0, 0.0);
        for (u, v) in pixels(&intr) {
            let d = img.get(u, v).unwrap();
            if d != 0 {
                // The faces seen lie between z − half and z + half.
                assert!((f64::from(d) - p_c.z * 1000.0).abs() <= half * 1000.0 + 0.5, "{d}");
                su += f64::from(u);
                sv += f64::from(v);
                n += 1.0;
            }
        }
        assert!(n >= 1.0);
        let (cu, cv) = (su / n, sv / n);
        assert!(
            (cu - want.x).abs() <= 0.5 && (cv - want.y).abs() <= 0.5,
            "centroid ({cu}, {cv}) vs {want}"
        );
        let (pu, pv) = (want.x.round() as u32, want.y.round() as u32);
        assert_ne!(img.get(pu, pv).unwrap(), 0);
    }
}

#[test]
fn cuboid_has_12_outward_triangles() {
    let pose = Isometry3::from_parts(Translation3::new(1.0, 2.0, 3.0), UnitQuaternion::from_euler_angles(0.3, 0.2, 0.1));
    let c = OwnedMesh::cuboid(&pose, Vector3::new(0.1, 0.2, 0.3), Surface::MATTE);
    assert_eq!(c.vertices.len(), 8);
    assert_eq!(c.triangles.len(), 12);
    let centre = Point3::new(1.0, 2.0, 3.0);
    for t in &c.triangles {
        let [a, b, d] = t.map(|i| c.vertices[i as usize]);
        let n = (b - a).cross(&(d - a));
        let centroid = Point3::from((a.coords + b.coords + d.coords) / 3.0);
        assert!(n.dot(&(centroid - centre)) > 0.0, "{t:?}");
    }
}

#[test]
fn nearer_plane_wins_the_z_buffer_in_either_order() {
    let intr = nfov();
    let far = wall(1.2, 5.0, Surface::MATTE);
    let near = wall(1.0, 0.2, Surface::MATTE);
    for order in [[&far, &near], [&near, &far]] {
        let (_, img) = render(intr, &Isometry3::identity(), &order, &SensorModel::ideal(), 0);
        // The near square covers |x'|, |y'| ≤ 0.2 m / 1 m.
        for (u, v) in pixels(&intr) {
            let r = intr.back_project(f64::from(u), f64::from(v), 1.0);
            let d = img.get(u, v).unwrap();
            if r.x.abs() < 0.199 && r.y.abs() < 0.199 {
                assert_eq!(d, 1000);
            } else if r.x.abs() > 0.201 || r.y.abs() > 0.201 {
                assert_eq!(d, 1200);
            }
        }
    }
}

// --------------------------------------------------------------------------------------------------
// Sensor model
// --------------------------------------------------------------------------------------------------

#[test]
fn range_window_blanks_near_and_far_surfaces() {
    let intr = nfov();
    let sensor = SensorModel {
        min_range_m: 0.5,
        max_range_m: 1.5,
        ..SensorModel::ideal()
    };
    for (z, seen) in [(0.49, false), (0.51, true), (1.49, true), (1.51, false), (0.2, false), (3.0, false)] {
        let (_, img) = render(intr, &Isometry3::identity(), &[&wall(z, 5.0, Surface::MATTE)], &sensor, 1);
        let n = img.valid_count();
        if seen {
            assert_eq!(n, img.data.len(), "z = {z}");
        } else {
            assert_eq!(n, 0, "z = {z}");
        }
    }
    // The default window is the Azure Kinect WFOV 2×2 binned one.
    let d = SensorModel::default();
    let (_, img) = render(intr, &Isometry3::identity(), &[&wall(0.2, 5.0, Surface::MATTE)], &d, 1);
    assert_eq!(img.valid_count(), 0);
    let (_, img) = render(intr, &Isometry3::identity(), &[&wall(3.0, 5.0, Surface::MATTE)], &d, 1);
    assert_eq!(img.valid_count(), 0);
}

#[test]
fn noise_matches_sigma_and_is_unbiased() {
    let intr = nfov();
    let sensor = SensorModel::default();
    for z in [1.0, 2.0] {
        let (_, img) = render(intr, &Isometry3::identity(), &[&wall(z, 5.0, Surface::MATTE)], &sensor, 42);
        assert_eq!(img.valid_count(), img.data.len(), "a matte wall loses no pixel");
        let n = img.data.len() as f64;
        let mean = img.data.iter().map(|&d| f64::from(d)).sum::<f64>() / n;
        let var = img.data.iter().map(|&d| (f64::from(d) - mean).powi(2)).sum::<f64>() / (n - 1.0);
        // Quantisation to 1 mm adds a variance of 1/12 mm².
        let want = (sensor.sigma_mm(z).powi(2) + 1.0 / 12.0).sqrt();
        let std = var.sqrt();
        assert!((mean - z * 1000.0).abs() < 1.0, "mean {mean} at {z} m");
        assert!((std / want - 1.0).abs() < 0.05, "std {std} vs {want} at {z} m");
    }
}

#[test]
fn noise_is_deterministic_in_the_seed() {
    let intr = wfov();
    let wall = wall(1.3, 5.0, Surface { reflectivity: 0.5 });
    let (_, a) = render(intr, &tilted_pose(0.0), &[&wall], &SensorModel::default(), 7);
    let (_, b) = render(intr, &tilted_pose(0.0), &[&wall], &SensorModel::default(), 7);
    let (_, c) = render(intr, &tilted_pose(0.0), &[&wall], &SensorModel::default(), 8);
    assert_eq!(a, b);
    let differ = a.data.iter().zip(&c.data).filter(|(x, y)| x != y).count();
    assert!(differ > a.data.len() / 2, "{differ}");
    // A reused renderer gives the same image as a fresh one.
    let mut r = Renderer::new(intr).unwrap();
    let mut img = r.new_image();
    let meshes = [wall.as_mesh()];
    r.render(&tilted_pose(0.0), &meshes, &SensorModel::default(), 8, &mut img).unwrap();
    r.render(&tilted_pose(0.0), &meshes, &SensorModel::default(), 7, &mut img).unwrap();
    assert_eq!(img, a);
}

#[test]
fn grazing_incidence_loses_pixels() {
    let intr = wfov();
    let sensor = SensorModel {
        grazing_angle_deg: 80.0,
        grazing_band_deg: 4.0,
        ..SensorModel::ideal()
    };
    let pose = tilted_pose(80.0);
    let n = pose.rotation * Vector3::z();
    let plane = rect(&pose, 3.0, 3.0, Surface::MATTE);
    let (r, img) = render(intr, &Isometry3::identity(), &[&plane], &sensor, 3);
    let (mut lost, mut kept) = (0, 0);
    for (u, v) in pixels(&intr) {
        if r.mesh_at(u, v).is_none() {
            continue;
        }
        let theta = incidence_deg(&intr, u, v, &n);
        let d = img.get(u, v).unwrap();
        if theta > 82.01 {
            assert_eq!(d, 0, "({u}, {v}) at {theta}°");
            lost += 1;
        } else if theta < 77.99 {
            assert_ne!(d, 0, "({u}, {v}) at {theta}°");
            kept += 1;
        }
    }
    assert!(lost > 1000 && kept > 1000, "lost {lost}, kept {kept}");
    // Head-on, nothing is lost.
    let (_, img) = render(intr, &Isometry3::identity(), &[&wall(1.0, 5.0, Surface::MATTE)], &sensor, 3);
    assert_eq!(img.valid_count(), img.data.len());
}

#[test]
fn dark_spots_grow_with_reflectivity_and_form_blobs() {
    let intr = wfov();
    let sensor = SensorModel {
        dark_spot_strength: 0.6,
        dark_spot_start_deg: 25.0,
        dark_spot_full_deg: 65.0,
        ..SensorModel::ideal()
    };
    let pose = tilted_pose(55.0);
    let mut lost_fraction = Vec::new();
    let mut last: Option<DepthImage> = None;
    for refl in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let plane = rect(&pose, 3.0, 3.0, Surface { reflectivity: refl });
        let (r, img) = render(intr, &Isometry3::identity(), &[&plane], &sensor, 11);
        let hit = pixels(&intr).filter(|&(u, v)| r.mesh_at(u, v).is_some()).count();
        let lost = pixels(&intr)
            .filter(|&(u, v)| r.mesh_at(u, v).is_some() && img.get(u, v) == Some(0))
            .count();
        lost_fraction.push(lost as f64 / hit as f64);
        // Lost pixels only grow with reflectivity (same seed, same noise field).
        if let Some(prev) = &last {
            assert!(prev.data.iter().zip(&img.data).all(|(p, q)| *p != 0 || *q == 0));
        }
        last = Some(img);
    }
    assert_eq!(lost_fraction[0], 0.0, "a matte plane loses nothing");
    // The field is close to uniform: the lost fraction is about the mean drop probability.
    let n = pose.rotation * Vector3::z();
    let (cs, cf) = (25f64.to_radians().cos(), 65f64.to_radians().cos());
    let smooth = |t: f64| {
        let t = t.clamp(0.0, 1.0);
        t * t * (3.0 - 2.0 * t)
    };
    let p: Vec<f64> = pixels(&intr)
        .filter(|&(u, v)| intr.back_project(f64::from(u), f64::from(v), 1.0).coords.dot(&n) > 0.0)
        .map(|(u, v)| 0.6 * smooth((cs - incidence_deg(&intr, u, v, &n).to_radians().cos()) / (cs - cf)))
        .collect();
    let mean_p = p.iter().sum::<f64>() / p.len() as f64;
    for (k, f) in lost_fraction.iter().enumerate() {
        let want = 0.25 * k as f64 * mean_p;
        assert!(
            (f - want).abs() < 0.06,
            "reflectivity {}: lost {f}, expected about {want}",
            0.25 * k as f64
        );
    }
    for w in lost_fraction.windows(2) {
        assert!(w[1] > w[0], "{lost_fraction:?}");
    }
    assert!(lost_fraction[4] > 0.2, "{lost_fraction:?}");

    // Blobs: a lost pixel's right neighbour is lost much more often than a random pixel.
    let img = last.unwrap();
    let (w, h) = (intr.width, intr.height);
    let (mut pairs, mut both) = (0.0, 0.0);
    for v in 0..h {
        for u in 0..w - 1 {
            if img.get(u, v) == Some(0) && img.get(u + 1, v).is_some() {
                pairs += 1.0;
                if img.get(u + 1, v) == Some(0) {
                    both += 1.0;
                }
            }
        }
    }
    let p_lost = img.data.iter().filter(|&&d| d == 0).count() as f64 / img.data.len() as f64;
    assert!(both / pairs > 0.9 && p_lost < 0.8, "{} vs {p_lost}", both / pairs);
}

#[test]
fn flying_pixels_mix_depths_only_at_edges() {
    // A near square (1.0 m) in front of a far wall (1.5 m): the edge pixels of the square and of
    // the wall around it are the only ones whose neighbours jump by more than 5 cm.
    let intr = nfov();
    let far = wall(1.5, 5.0, Surface::MATTE);
    let near = wall(1.0, 0.2, Surface::MATTE);
    let (_, clean) = render(intr, &Isometry3::identity(), &[&far, &near], &SensorModel::ideal(), 3);
    let edge = |u: u32, v: u32| {
        let d = clean.get(u, v).unwrap();
        [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)].iter().any(|(du, dv)| {
            let (nu, nv) = (i64::from(u) + du, i64::from(v) + dv);
            nu >= 0
                && nv >= 0
                && clean
                    .get(nu as u32, nv as u32)
                    .is_some_and(|n| (i32::from(n) - i32::from(d)).abs() > 50)
        })
    };
    let edges = pixels(&intr).filter(|&(u, v)| edge(u, v)).count();
    assert!(edges > 100, "the scene has depth edges: {edges}");
    for p in [0.0, 0.5, 1.0] {
        let sensor = SensorModel {
            flying_pixel_probability: p,
            ..SensorModel::ideal()
        };
        let (_, img) = render(intr, &Isometry3::identity(), &[&far, &near], &sensor, 3);
        let (mut mixed, mut on_edges) = (0usize, 0usize);
        for (u, v) in pixels(&intr) {
            let (a, b) = (clean.get(u, v).unwrap(), img.get(u, v).unwrap());
            if a != b {
                mixed += 1;
                assert!(edge(u, v), "pixel ({u}, {v}) is not at an edge but read {b} for {a}");
                assert!((1000..=1500).contains(&b), "a mixed depth lies between the two surfaces: {b}");
            } else if edge(u, v) {
                on_edges += 1;
            }
        }
        let share = mixed as f64 / edges as f64;
        // A draw can land within a millimetre of the pixel's own depth (about 1 in 500).
        assert!((share - p).abs() < 0.08, "p = {p}: {mixed} of {edges} edge pixels mixed");
        if p == 0.0 {
            assert_eq!(img.data, clean.data, "off by default: the image is untouched");
        }
        assert_eq!(mixed + on_edges, edges);
    }
}

#[test]
fn sensor_model_validation_names_the_field() {
    SensorModel::default().validate().unwrap();
    SensorModel::ideal().validate().unwrap();
    let d = SensorModel::default();
    let cases: [(SensorModel, &str); 11] = [
        (SensorModel { min_range_m: -0.1, ..d }, "min_range_m"),
        (SensorModel { max_range_m: 0.1, ..d }, "max_range_m"),
        (SensorModel { max_range_m: 70.0, ..d }, "max_range_m"),
        (SensorModel { noise_a_mm: f64::NAN, ..d }, "noise_a_mm"),
        (
            SensorModel {
                noise_b_mm_per_m2: -1.0,
                ..d
            },
            "noise_b_mm_per_m2",
        ),
        (
            SensorModel {
                grazing_angle_deg: 95.0,
                ..d
            },
            "grazing_angle_deg",
        ),
        (
            SensorModel {
                dark_spot_full_deg: 20.0,
                ..d
            },
            "dark_spot_full_deg",
        ),
        (
            SensorModel {
                dark_spot_strength: 1.5,
                ..d
            },
            "dark_spot_strength",
        ),
        (
            SensorModel {
                dark_spot_cell_px: 0.0,
                ..d
            },
            "dark_spot_cell_px",
        ),
        (
            SensorModel {
                flying_pixel_probability: 1.5,
                ..d
            },
            "flying_pixel_probability",
        ),
        (
            SensorModel {
                flying_pixel_min_jump_m: 0.0,
                ..d
            },
            "flying_pixel_min_jump_m",
        ),
    ];
    let mut r = Renderer::new(nfov()).unwrap();
    let mut img = r.new_image();
    for (s, name) in cases {
        let err = s.validate().unwrap_err();
        assert!(
            matches!(&err, CameraError::InvalidSensorModel { field, .. } if *field == name),
            "{err:?}"
        );
        assert!(err.to_string().contains(name));
        assert!(r.render(&Isometry3::identity(), &[], &s, 0, &mut img).is_err());
    }
    // Partial TOML tables take the defaults; unknown keys are rejected.
    let s: SensorModel = toml::from_str("noise_a_mm = 1.0").unwrap();
    assert_eq!(s, SensorModel { noise_a_mm: 1.0, ..d });
    assert!(toml::from_str::<SensorModel>("noise_c = 1.0").is_err());
    let back: SensorModel = toml::from_str(&toml::to_string(&d).unwrap()).unwrap();
    assert_eq!(back, d);
}

#[test]
fn bad_scene_input_is_an_error() {
    let intr = nfov();
    let mut r = Renderer::new(intr).unwrap();
    let mut img = r.new_image();
    let s = SensorModel::default();
    let id = Isometry3::identity();
    let verts = [
        Point3::new(0.0, 0.0, 1.0),
        Point3::new(1.0, 0.0, 1.0),
        Point3::new(0.0, f64::NAN, 1.0),
    ];
    let m = Mesh {
        vertices: &verts,
        triangles: &[[0, 1, 2]],
        surface: Surface::MATTE,
    };
    assert!(matches!(
        r.render(&id, &[m], &s, 0, &mut img),
        Err(CameraError::NonFiniteVertex { mesh: 0, vertex: 2, .. })
    ));
    let m = Mesh {
        vertices: &verts[..2],
        triangles: &[[0, 1, 2]],
        surface: Surface::MATTE,
    };
    assert!(matches!(
        r.render(&id, &[m], &s, 0, &mut img),
        Err(CameraError::VertexIndexOutOfRange { index: 2, .. })
    ));
    let m = Mesh {
        vertices: &verts[..2],
        triangles: &[],
        surface: Surface { reflectivity: 1.5 },
    };
    assert!(matches!(
        r.render(&id, &[m], &s, 0, &mut img),
        Err(CameraError::InvalidReflectivity { .. })
    ));
    let bad_pose = Isometry3::translation(f64::NAN, 0.0, 0.0);
    assert!(matches!(
        r.render(&bad_pose, &[], &s, 0, &mut img),
        Err(CameraError::NonFinitePose { .. })
    ));
    let mut small = DepthImage::new(10, 10);
    assert!(matches!(
        r.render(&id, &[], &s, 0, &mut small),
        Err(CameraError::ImageSizeMismatch { .. })
    ));
}

// --------------------------------------------------------------------------------------------------
// PNG
// --------------------------------------------------------------------------------------------------

fn temp_path(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("plyfollow-camera-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn png_round_trip_is_exact() {
    let (w, h) = (37u32, 23u32);
    let data: Vec<u16> = (0..w * h)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 16) as u16)
        .chain([0, 65535])
        .skip(2)
        .collect();
    let mut img = DepthImage { width: w, height: h, data };
    img.data[0] = 0;
    img.data[1] = 65535;
    img.data[2] = 1;
    img.data[3] = 256;
    let path = temp_path("round_trip.png");
    img.write_png(&path).unwrap();
    let back = DepthImage::read_png(&path).unwrap();
    assert_eq!(back, img);
    // A rendered frame too.
    let (_, frame) = render(
        nfov(),
        &tilted_pose(30.0),
        &[&wall(1.2, 3.0, Surface::MATTE)],
        &SensorModel::default(),
        5,
    );
    frame.write_png(&path).unwrap();
    assert_eq!(DepthImage::read_png(&path).unwrap(), frame);
}

#[test]
fn colour_png_has_the_image_size_and_black_holes() {
    let (_, mut frame) = render(
        wfov(),
        &Isometry3::identity(),
        &[&rect(&tilted_pose(40.0), 0.5, 0.5, Surface::MATTE)],
        &SensorModel::default(),
        5,
    );
    frame.data[0] = 0;
    let path = temp_path("colour.png");
    frame.write_colour_png(&path, 500, 2000).unwrap();
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (512, 512));
    assert_eq!((info.color_type, info.bit_depth), (png::ColorType::Rgb, png::BitDepth::Eight));
    assert_eq!(&buf[..3], &[0, 0, 0]);
    // The centre sees the plane: not black.
    let c = (256 * 512 + 256) * 3;
    assert_ne!(&buf[c..c + 3], &[0, 0, 0]);
    assert!(matches!(
        frame.write_colour_png(&path, 900, 900),
        Err(CameraError::InvalidColourRange { .. })
    ));
}

#[test]
fn reading_a_bad_file_names_the_path() {
    let text = temp_path("not_a_png.png");
    std::fs::write(&text, "hello").unwrap();
    let err = DepthImage::read_png(&text).unwrap_err();
    assert!(matches!(err, CameraError::PngDecode { .. }), "{err:?}");
    assert!(err.to_string().contains("not_a_png.png"), "{err}");

    let eight = temp_path("eight_bit.png");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&eight).unwrap());
        let mut enc = png::Encoder::new(file, 4, 2);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[0; 8]).unwrap();
    }
    let err = DepthImage::read_png(&eight).unwrap_err();
    assert!(matches!(err, CameraError::PngFormat { .. }), "{err:?}");
    assert!(err.to_string().contains("eight_bit.png"), "{err}");

    let missing = temp_path("missing.png");
    let err = DepthImage::read_png(&missing).unwrap_err();
    assert!(
        matches!(err, CameraError::Io { .. }) && err.to_string().contains("missing.png"),
        "{err}"
    );

    let bad = DepthImage {
        width: 4,
        height: 4,
        data: vec![0; 3],
    };
    assert!(matches!(
        bad.write_png(temp_path("bad.png")),
        Err(CameraError::ImageDataLength { .. })
    ));
}
