//! Synthetic dataset generation: counts, labels on the grid, determinism across runs and thread
//! counts, resuming after an interruption, and refusing to mix settings.
#![allow(clippy::unwrap_used)]

use crate::common;

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use plyfollow_world::camera::DepthImage;
use plyfollow_world::config::{DatasetSection, Resolved};
use plyfollow_world::dataset::grid::AxisRange;
use plyfollow_world::dataset::{self, DatasetError, RunOptions};

fn tiny(threads: usize) -> Resolved {
    tiny_with(threads, 0.2)
}

fn tiny_with(threads: usize, floor_jitter_m: f64) -> Resolved {
    common::with(|c| {
        c.dataset.floor_z_jitter_m = floor_jitter_m;
        c.camera.preset = "nfov_2x2binned".into();
        let d = &mut c.dataset;
        d.grid.x = AxisRange::symmetric(0.03, 0.06); // 2 values
        d.grid.y = AxisRange {
            min: 0.0,
            max: 0.03,
            step: 0.03,
        }; // 2
        d.grid.z = AxisRange::symmetric(0.0, 0.03); // 1
        d.grid.ry_deg = AxisRange::symmetric(0.0, 5.0); // 1
        d.grid.rz_deg = AxisRange::symmetric(5.0, 10.0); // 2
        d.fraction = 0.5; // 4 of 8 poses
        d.shots = 2;
        d.grasps = vec!["g1".into(), "g9".into()];
        d.chunk_poses = 2; // 2 units per grasp
        d.settle_max_s = 0.3;
        d.threads = threads;
    })
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut m = BTreeMap::new();
    for grasp in fs::read_dir(dir.join("frames")).unwrap() {
        for f in fs::read_dir(grasp.unwrap().path()).unwrap() {
            let p = f.unwrap().path();
            m.insert(p.strip_prefix(dir).unwrap().display().to_string(), fs::read(&p).unwrap());
        }
    }
    m.insert("labels.csv".into(), fs::read(dir.join("labels.csv")).unwrap());
    m.insert("dataset.toml".into(), fs::read(dir.join("dataset.toml")).unwrap());
    m
}

#[test]
fn a_dataset_has_the_counts_the_labels_and_the_frames_it_says() {
    let cfg = tiny(2);
    let dir = tempdir("counts");
    let r = dataset::generate(&cfg, &dir, RunOptions::default()).unwrap();
    assert_eq!((r.units, r.units_done, r.frames_total, r.frames_written), (4, 4, 16, 16));
    assert!(r.complete);
    let rows = dataset::read_labels(&dir).unwrap();
    assert_eq!(rows.len(), 16);
    assert_eq!(
        dataset::summary(&rows).into_iter().collect::<Vec<_>>(),
        vec![("g1".into(), 8), ("g9".into(), 8)]
    );
    let text = fs::read_to_string(dir.join("labels.csv")).unwrap();
    assert!(text.starts_with("frame,grasp,pose,shot,x,y,z,ry,rz\n"));
    let grid = cfg.config.dataset.grid;
    for row in &rows {
        let (frame, d) = (&row.frame, &row.deformation);
        assert!(row.shot < 2);
        // The label is the grid pose: rest + offsets.
        assert_eq!(*d, grid.deformation(row.pose as usize, &cfg.rest));
        assert!([-0.03, 0.03].iter().any(|x| (d.x - x).abs() < 1e-12));
        let img = DepthImage::read_png(dir.join(frame)).unwrap();
        assert_eq!((img.width, img.height), (320, 288));
        assert!(img.valid_count() > 10_000, "{frame} shows the ply");
    }
    // Two shots of one pose differ only by noise.
    let a = DepthImage::read_png(dir.join(&rows[0].frame)).unwrap();
    let b = DepthImage::read_png(dir.join(&rows[1].frame)).unwrap();
    assert_eq!((rows[0].pose, rows[0].shot, rows[1].shot), (rows[1].pose, 0, 1));
    assert_ne!(a.data, b.data);
    let man: dataset::DatasetManifest = toml::from_str(&fs::read_to_string(dir.join("dataset.toml")).unwrap()).unwrap();
    assert_eq!((man.poses.grid_poses, man.poses.poses_per_grasp, man.poses.shots), (8, 4, 2));
    assert_eq!(man.grasps.len(), 2);
    assert_eq!(man.camera.intrinsics.width, 320);
}

#[test]
fn generation_is_deterministic_for_any_thread_count_and_resumes_without_loss() {
    let one = tempdir("one-thread");
    dataset::generate(&tiny(1), &one, RunOptions::default()).unwrap();
    let two = tempdir("two-threads");
    dataset::generate(&tiny(2), &two, RunOptions::default()).unwrap();
    let reference = files(&one);
    assert!(files(&two) == reference, "1 and 2 threads write the same bytes");

    // Interrupted after one unit, then resumed.
    let part = tempdir("resumed");
    let r = dataset::generate(
        &tiny(1),
        &part,
        RunOptions {
            max_units: Some(1),
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert!(!r.complete && r.units_done == 1 && !part.join("labels.csv").exists());
    // A torn frame left behind by a kill is overwritten, not counted.
    fs::write(part.join("frames/g9/999999-0.png.tmp"), b"torn").unwrap();
    let r = dataset::generate(&tiny(2), &part, RunOptions::default()).unwrap();
    assert_eq!((r.units_resumed, r.units_done, r.frames_written), (1, 3, 12));
    assert!(r.complete);
    fs::remove_file(part.join("frames/g9/999999-0.png.tmp")).unwrap();
    assert!(files(&part) == reference, "a resumed dataset is the same as an uninterrupted one");
    // Running again on a complete dataset does nothing.
    let r = dataset::generate(&tiny(2), &part, RunOptions::default()).unwrap();
    assert_eq!((r.units_done, r.frames_written, r.units_resumed), (0, 0, 4));
}

#[test]
fn resuming_with_other_settings_is_refused_naming_the_key() {
    let dir = tempdir("mismatch");
    dataset::generate(
        &tiny(2),
        &dir,
        RunOptions {
            max_units: Some(1),
            ..RunOptions::default()
        },
    )
    .unwrap();
    let mut other = tiny(2).config;
    other.dataset.shots = 3;
    let other = other.resolve(&common::config_dir().join("sim.toml")).unwrap();
    let e = dataset::generate(&other, &dir, RunOptions::default()).unwrap_err();
    assert!(matches!(&e, DatasetError::Mismatch { key, .. } if key == "poses.shots"), "{e}");
    assert!(e.to_string().contains("dataset.toml"), "{e}");
}

/// The median depth (mm) of the pixels beyond 1.1 m: the floor (the ply is nearer).
fn floor_depth_mm(path: &Path) -> f64 {
    let img = DepthImage::read_png(path).unwrap();
    let mut far: Vec<u16> = img.data.iter().copied().filter(|&d| d > 1100).collect();
    assert!(far.len() > 1000, "{} shows the floor ({} far pixels)", path.display(), far.len());
    far.sort_unstable();
    f64::from(far[far.len() / 2])
}

#[test]
fn the_floor_height_varies_per_frame_when_asked_and_is_recorded() {
    let fixed = tempdir("floor-fixed");
    dataset::generate(&tiny_with(2, 0.0), &fixed, RunOptions::default()).unwrap();
    let jittered = tempdir("floor-jittered");
    dataset::generate(&tiny(2), &jittered, RunOptions::default()).unwrap();
    let rows = dataset::read_labels(&fixed).unwrap();
    assert_eq!(rows, dataset::read_labels(&jittered).unwrap(), "the same poses and labels");
    // Two shots of one pose: the same floor without jitter (noise only), different floors with.
    let (mut same, mut moved) = (0, 0);
    for pair in rows.chunks(2) {
        let d = |dir: &Path| (floor_depth_mm(&dir.join(&pair[0].frame)) - floor_depth_mm(&dir.join(&pair[1].frame))).abs();
        assert!(
            d(&fixed) < 5.0,
            "without jitter the floor stays put: {} mm between shots",
            d(&fixed)
        );
        same += 1;
        if d(&jittered) > 10.0 {
            moved += 1;
        }
    }
    assert!(
        moved * 4 >= same * 3,
        "with ±0.2 m the floor moved between shots in only {moved} of {same} poses"
    );
    let man = |dir: &Path| -> dataset::DatasetManifest { toml::from_str(&fs::read_to_string(dir.join("dataset.toml")).unwrap()).unwrap() };
    assert_eq!(man(&fixed).extra.acquisition.floor_z_jitter_m, 0.0);
    assert_eq!(man(&jittered).extra.acquisition.floor_z_jitter_m, 0.2);
    // A manifest from before the key existed still reads (as one floor height).
    let old = fs::read_to_string(fixed.join("dataset.toml"))
        .unwrap()
        .replace("floor_z_jitter_m = 0.0\n", "");
    assert!(!old.contains("floor_z_jitter_m"));
    let old: dataset::DatasetManifest = toml::from_str(&old).unwrap();
    assert_eq!(old.extra.acquisition.floor_z_jitter_m, 0.0);
}

/// The floor's slant across the image: the median depth (mm) of its pixels in the left half
/// minus that in the right half.
fn floor_slant_mm(path: &Path) -> f64 {
    let img = DepthImage::read_png(path).unwrap();
    let half = |left: bool| {
        let mut far: Vec<u16> = (0..img.height)
            .flat_map(|v| (0..img.width).map(move |u| (u, v)))
            .filter(|&(u, _)| (u < img.width / 2) == left)
            .filter_map(|(u, v)| img.get(u, v))
            .filter(|&d| d > 1100)
            .collect();
        assert!(far.len() > 500, "{} shows the floor on both sides", path.display());
        far.sort_unstable();
        f64::from(far[far.len() / 2])
    };
    half(true) - half(false)
}

/// The tiny dataset (one floor height) with `edit` applied to its `[dataset]` table, generated
/// into a fresh `tempdir(name)`.
fn tiny_edited(name: &str, edit: impl FnOnce(&mut DatasetSection)) -> std::path::PathBuf {
    let dir = tempdir(name);
    let mut cfg = tiny_with(2, 0.0).config;
    edit(&mut cfg.dataset);
    let cfg = cfg.resolve(&common::config_dir().join("sim.toml")).unwrap();
    dataset::generate(&cfg, &dir, RunOptions::default()).unwrap();
    dir
}

#[test]
fn the_dataset_randomisations_change_frames_not_labels_and_are_recorded() {
    let level = tempdir("roll-level");
    dataset::generate(&tiny_with(2, 0.0), &level, RunOptions::default()).unwrap();
    let rolled = tiny_edited("roll-shared", |d| {
        d.shared_roll_deg = 20.0;
    });
    let rows = dataset::read_labels(&level).unwrap();
    assert_eq!(rows, dataset::read_labels(&rolled).unwrap(), "the same poses and labels");
    // The same pose, level and rolled: the floor's slant in the image changes by the roll (the
    // camera rolls with the pair), while two shots of one level pose differ by noise only.
    let mut shots = 0.0f64;
    let mut rolls = Vec::new();
    for pair in rows.chunks(2) {
        let slant = |dir: &Path, k: usize| floor_slant_mm(&dir.join(&pair[k].frame));
        shots = shots.max((slant(&level, 0) - slant(&level, 1)).abs());
        rolls.push((slant(&rolled, 0) - slant(&level, 0)).abs());
    }
    let mean_roll = rolls.iter().sum::<f64>() / rolls.len() as f64;
    assert!(shots < 10.0, "two shots of a level pose: slants {shots:.1} mm apart");
    assert!(
        mean_roll > 50.0,
        "rolled against level: slants {mean_roll:.1} mm apart on average: {rolls:?}"
    );
    let man = |dir: &Path| -> dataset::DatasetManifest { toml::from_str(&fs::read_to_string(dir.join("dataset.toml")).unwrap()).unwrap() };
    assert_eq!(man(&level).extra.acquisition.shared_roll_deg, 0.0);
    assert_eq!(man(&rolled).extra.acquisition.shared_roll_deg, 20.0);
    // The mounting error moves the camera per frame: every frame changes, the labels do not.
    let jittered = tiny_edited("mount-jitter", |d| {
        d.camera_offset_jitter_m = 0.01;
        d.camera_angle_jitter_deg = 2.0;
    });
    assert_eq!(rows, dataset::read_labels(&jittered).unwrap());
    let changed = rows
        .iter()
        .filter(|r| fs::read(level.join(&r.frame)).unwrap() != fs::read(jittered.join(&r.frame)).unwrap())
        .count();
    assert_eq!(changed, rows.len(), "every frame's mounting differs");
    assert_eq!(man(&jittered).extra.acquisition.camera_angle_jitter_deg, 2.0);
    // Flying pixels at a per-frame probability: frames change at the ply's edges only.
    let flying = tiny_edited("flying", |d| {
        d.flying_pixels_up_to = 0.5;
    });
    assert_eq!(rows, dataset::read_labels(&flying).unwrap());
    let mut shares = Vec::new();
    for r in &rows {
        let (a, b) = (
            DepthImage::read_png(level.join(&r.frame)).unwrap(),
            DepthImage::read_png(flying.join(&r.frame)).unwrap(),
        );
        let differ = a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count();
        shares.push(differ as f64 / a.data.len() as f64);
    }
    assert!(shares.iter().all(|s| *s < 0.05), "only edge pixels change: {shares:?}");
    let changed = shares.iter().filter(|s| **s > 0.0).count();
    assert!(changed * 10 >= rows.len() * 9, "{changed} of {} frames changed", rows.len());
    assert_eq!(man(&flying).extra.acquisition.flying_pixels_up_to, 0.5);
    // Another person per pose, another ply width per unit: frames change, labels do not.
    let body = tiny_edited("body", |d| {
        d.body_jitter_m = 0.15;
        d.body_visible = true;
    });
    let still = tiny_edited("body-still", |d| {
        d.body_visible = true;
    });
    let width = tiny_edited("width", |d| {
        d.ply_width_jitter = 0.1;
    });
    for (dir, reference, what) in [(&body, &still, "body"), (&width, &level, "width")] {
        assert_eq!(rows, dataset::read_labels(dir).unwrap(), "{what}: the same labels");
        let changed = rows
            .iter()
            .filter(|r| fs::read(reference.join(&r.frame)).unwrap() != fs::read(dir.join(&r.frame)).unwrap())
            .count();
        assert_eq!(changed, rows.len(), "{what}: every frame differs");
    }
    assert_eq!(man(&body).extra.acquisition.body_jitter_m, 0.15);
    assert_eq!(man(&width).extra.acquisition.ply_width_jitter, 0.1);
    // docs/design.md §8 names every acquisition key the simulator writes.
    let design = fs::read_to_string(common::config_dir().join("../docs/design.md")).unwrap();
    let acquisition = toml::Value::try_from(&man(&width).extra.acquisition).unwrap();
    for key in acquisition.as_table().unwrap().keys() {
        let named = [
            "move_time_s",
            "settle_max_s",
            "settle_speed_m_s",
            "chunk_poses",
            "body_visible",
            "floor_z_m",
        ]
        .contains(&key.as_str())
            || design.contains(&format!("`{key}`"));
        assert!(named, "docs/design.md does not name acquisition.{key}");
    }
    // Out of range: the error names the key.
    let mut bad = tiny_with(2, 0.0).config;
    bad.dataset.shared_roll_deg = 90.0;
    let e = bad.resolve(&common::config_dir().join("sim.toml")).unwrap_err();
    assert!(e.to_string().contains("dataset.shared_roll_deg"), "{e}");
    for d in [level, rolled, jittered, flying, body, still, width] {
        let _ = fs::remove_dir_all(d);
    }
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("plyfollow-dataset-test-{}-{name}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}
