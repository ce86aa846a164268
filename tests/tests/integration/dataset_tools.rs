//! The dataset tools end to end on real files: a small synthetic dataset from the simulator,
//! `prepare` (the deployment preprocessing into .npy), `split`, and `eval` with a real ONNX
//! ensemble (the estimator's fixture, whose outputs are affine in the mean depth, so every
//! number can be checked by hand).
#![allow(clippy::unwrap_used)]

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use plyfollow_core::DynamicMask;
use plyfollow_io::estimator::Estimator;
use plyfollow_io::perception::ModelInput;
use plyfollow_tools::dataset::prepare::{self, PrepareOptions};
use plyfollow_tools::dataset::split::{self, Set, SplitOptions};
use plyfollow_tools::dataset::{DatasetInfo, read_labels};
use plyfollow_tools::eval::{self, EvalError, EvalOptions};
use plyfollow_world::config::SimConfig;
use plyfollow_world::dataset::grid::AxisRange;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture_model() -> PathBuf {
    repo().join("io/tests/fixtures/ensemble")
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("plyfollow-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// 2 grasps × 8 poses × 2 shots of the 320×288 camera.
fn make_dataset(out: &Path) {
    let cfg_path = repo().join("config/sim.toml");
    let mut c = SimConfig::load(&cfg_path).unwrap().config;
    c.camera.preset = "nfov_2x2binned".into();
    let d = &mut c.dataset;
    d.grid.x = AxisRange::symmetric(0.03, 0.06);
    d.grid.y = AxisRange {
        min: 0.0,
        max: 0.03,
        step: 0.03,
    };
    d.grid.z = AxisRange::symmetric(0.0, 0.03);
    d.grid.ry_deg = AxisRange::symmetric(0.0, 5.0);
    d.grid.rz_deg = AxisRange::symmetric(5.0, 10.0);
    d.fraction = 1.0;
    d.shots = 2;
    d.grasps = vec!["g1".into(), "g9".into()];
    d.chunk_poses = 4;
    d.settle_max_s = 0.3;
    let resolved = c.resolve(&cfg_path).unwrap();
    let r = plyfollow_world::dataset::generate(&resolved, out, plyfollow_world::dataset::RunOptions::default()).unwrap();
    assert!(r.complete);
    assert_eq!(r.frames_total, 32);
}

fn npy_f32(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let f = npyz::NpyFile::new(BufReader::new(File::open(path).unwrap())).unwrap();
    let shape = f.shape().to_vec();
    (shape, f.into_vec::<f32>().unwrap())
}

#[test]
fn prepare_split_and_eval_give_the_deployed_pipelines_numbers() {
    let root = scratch("dataset-tools");
    let data = root.join("data");
    make_dataset(&data);
    let info = DatasetInfo::read(&data).unwrap();
    let labels = read_labels(&info.labels).unwrap();
    assert_eq!(info.grasps, ["g1", "g9"]);

    // prepare, with the fixture model's card as the preprocessing.
    let card = fixture_model().join("model.toml");
    let params = prepare::read_preprocess(&card).unwrap();
    let prep = root.join("prep");
    let report = prepare::prepare(
        &data,
        &params,
        &prep,
        PrepareOptions {
            threads: 2,
            progress: false,
        },
    )
    .unwrap();
    assert_eq!(report.manifest.frames, 32);
    assert_eq!(report.manifest.input_shape, [1, 1, 224, 224]);
    assert!(report.manifest.valid_fraction_min > 0.2, "{:?}", report.manifest);
    let (shape, inputs) = npy_f32(&prep.join("inputs.npy"));
    assert_eq!(shape, [32, 1, 224, 224]);
    let (lshape, lab) = npy_f32(&prep.join("labels.npy"));
    assert_eq!(lshape, [32, 5]);
    // Row i is labels.csv's row i: same label, and exactly the perception node's model input
    // for that frame.
    let mut input = ModelInput::new(params.clone(), 320, 288).unwrap();
    for (i, row) in labels.iter().enumerate() {
        let want = row.deformation.to_array().map(|v| v as f32);
        assert_eq!(&lab[i * 5..i * 5 + 5], &want, "labels row {i}");
        let png = plyfollow_io::depth_png::read(data.join(&row.frame)).unwrap();
        let (x, _) = input.run(&png.data, &DynamicMask::None).unwrap();
        assert!(
            inputs[i * 224 * 224..(i + 1) * 224 * 224] == *x,
            "inputs row {i} differs from the deployed preprocessing"
        );
    }
    // The envelope and resolution come from the grid: x ±0.03, y rest+[0, 0.03], rz ±5°.
    let m = &report.manifest;
    assert!((m.envelope_min.x + 0.03).abs() < 1e-12 && (m.envelope_max.y - (info.rest.y + 0.03)).abs() < 1e-12);
    assert!((m.resolution.rz - 10f64.to_radians()).abs() < 1e-12);
    let text = std::fs::read_to_string(prep.join("index.csv")).unwrap();
    assert_eq!(text.lines().count(), 33);
    assert!(text.starts_with("row,frame,grasp,pose,shot\n0,frames/"), "{text}");

    // split: g9 left out (unused grasp), all of g1's 8 labels used: 2 test (1/5, rounded), 6 in
    // five parts.
    let s = split::split(
        &labels,
        &SplitOptions {
            seed: 3,
            fraction: 1.0,
            grasps: vec!["g1".into()],
        },
    )
    .unwrap();
    assert_eq!(s.sizes.unused_grasp, (8, 16));
    assert_eq!(s.sizes.test, (2, 4));
    let split_path = data.join("split.csv");
    split::write(&s, &split_path).unwrap();
    let rows = split::read(&split_path).unwrap();

    // eval: the ensemble's errors are estimate − label on the prepared inputs (to 1 µm and
    // 1e-5°: tract's f32 mean over 50176 pixels is not bit-reproducible across runs).
    let mut est = Estimator::load_dir(&fixture_model()).unwrap();
    let (pm, _) = prepare::open(&prep).unwrap();
    eval::check_match(&est, &fixture_model(), &prep, &pm).unwrap();
    let ev = eval::evaluate(
        &mut est,
        &prep,
        &rows,
        &EvalOptions {
            sets: vec![Set::Test, Set::UnusedGrasp, Set::UnusedLabels],
            limit: None,
            progress: false,
        },
    )
    .unwrap();
    let models: Vec<(Set, &str, usize)> = ev.errors.iter().map(|e| (e.set, e.model.as_str(), e.samples.len())).collect();
    assert_eq!(
        models,
        [
            (Set::Test, "member 0", 4),
            (Set::Test, "member 1", 4),
            (Set::Test, "member 2", 4),
            (Set::Test, "ensemble", 4),
            (Set::UnusedGrasp, "member 0", 16),
            (Set::UnusedGrasp, "member 1", 16),
            (Set::UnusedGrasp, "member 2", 16),
            (Set::UnusedGrasp, "ensemble", 16),
        ],
        "unused_labels is empty and left out"
    );
    let test_rows: Vec<usize> = rows.iter().filter(|r| r.set == Set::Test).map(|r| r.row).collect();
    for (k, &row) in test_rows.iter().enumerate() {
        let e = est.estimate(&inputs[row * 224 * 224..(row + 1) * 224 * 224]).unwrap();
        let truth = labels[row].deformation.to_array();
        let v = e.value.to_array();
        let got = ev.errors[3].samples[k];
        let ex = (v[0] - truth[0]) * 1000.0;
        let ey = (v[1] - truth[1]) * 1000.0;
        let ez = (v[2] - truth[2]) * 1000.0;
        assert!(
            (got[1] - ex).abs() < 1e-3 && (got[2] - ey).abs() < 1e-3 && (got[3] - ez).abs() < 1e-3,
            "row {row}: {got:?}"
        );
        assert!(
            (got[0] - (ex * ex + ey * ey + ez * ez).sqrt()).abs() < 1e-3,
            "row {row}: {got:?} vs {ex} {ey} {ez}"
        );
        assert!((got[5] - (v[4] - truth[4]).to_degrees()).abs() < 1e-5);
        // The ensemble's spread per sample is the estimator's own (mm, degrees).
        let sp = ev.errors[3].spread[k];
        assert!(
            (sp[0] - e.spread.x * 1000.0).abs() < 1e-9 && (sp[4] - e.spread.rz.to_degrees()).abs() < 1e-9,
            "row {row}: {sp:?}"
        );
    }
    assert!(ev.errors[0].spread.is_empty(), "a member has no spread");
    let cal = plyfollow_tools::calibration::calibrate(&ev, [30.0, 30.0, 30.0, 5.0, 5.0]);
    assert_eq!(cal.rows.len(), 2 * 6, "two sets × six axes");
    let cal_png = root.join("calibration.png");
    plyfollow_tools::calibration::plot(&ev, &cal, "fixture", &cal_png).unwrap();
    assert!(std::fs::metadata(&cal_png).unwrap().len() > 10_000);
    let table = eval::summary(&ev);
    assert_eq!(table.len(), 8 * 6);
    let png = root.join("errors.png");
    eval::plot(&ev, "fixture", &png).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);

    // A split of another dataset is refused, naming the row.
    let mut wrong = rows.clone();
    wrong[5].frame = "frames/g1/999-0.png".into();
    let e = eval::evaluate(
        &mut est,
        &prep,
        &wrong,
        &EvalOptions {
            sets: vec![Set::Test],
            ..EvalOptions::default()
        },
    )
    .map(|_| ())
    .unwrap_err()
    .to_string();
    assert!(e.contains("row 5") && e.contains("another dataset"), "{e}");

    // A model trained with other preprocessing is refused, naming the field.
    let mut other = params.clone();
    other.max_depth_mm = 1500;
    let prep2 = root.join("prep2");
    prepare::prepare(&data, &other, &prep2, PrepareOptions::default()).unwrap();
    let (pm2, _) = prepare::open(&prep2).unwrap();
    let e = eval::check_match(&est, &fixture_model(), &prep2, &pm2).unwrap_err();
    assert!(matches!(e, EvalError::Mismatch { field: "preprocess", .. }), "{e}");
    assert!(e.to_string().contains("max_depth_mm = 1500"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn prepare_names_the_bad_frame_and_leaves_no_arrays() {
    let root = scratch("prepare-bad");
    let data = root.join("data");
    make_dataset(&data);
    let labels = read_labels(&data.join("labels.csv")).unwrap();
    std::fs::write(data.join(&labels[20].frame), b"not a png").unwrap();
    let params = prepare::read_preprocess(&fixture_model().join("model.toml")).unwrap();
    let prep = root.join("prep");
    let e = prepare::prepare(&data, &params, &prep, PrepareOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains(&labels[20].frame), "{e}");
    assert!(!prep.join("inputs.npy").exists() && !prep.join("prepare.toml").exists());
    let leftovers: Vec<_> = std::fs::read_dir(&prep).unwrap().collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // A [preprocess] table with an unknown key is refused, naming it.
    let bad = root.join("bad.toml");
    std::fs::write(&bad, "[preprocess]\noutput_width = 128\nout_height = 128\n").unwrap();
    let e = plyfollow_io::error_report(&prepare::read_preprocess(&bad).unwrap_err());
    assert!(e.contains("bad.toml") && e.contains("out_height"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}
