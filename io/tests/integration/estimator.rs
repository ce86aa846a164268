//! The tract estimator on real ONNX fixture files (io/tests/fixtures, made by make_fixtures.py):
//! exact answers, the ensemble's mean and spread, and every error path.
#![allow(clippy::unwrap_used)]

use std::fs;
use std::path::{Path, PathBuf};

use plyfollow_io::estimator::{Estimator, EstimatorError};

use crate::common;
use common::{MEMBERS, close, expected, fixtures};

/// A depth image whose mean is `mean`, alternating ±0.25 around it (dyadic means keep the
/// graph's f32 sum exact, so the answers are exact to f32 rounding).
fn input(mean: f32) -> Vec<f32> {
    (0..224 * 224).map(|i| mean + if i % 2 == 0 { 0.25 } else { -0.25 }).collect()
}

#[test]
fn a_single_model_gives_the_exact_de_normalised_answer() {
    let mut e = Estimator::load_dir(&fixtures().join("single")).unwrap();
    assert_eq!((e.members(), e.input_shape()), (1, [1, 1, 224, 224]));
    assert_eq!(e.card().unwrap().name, "fixture-single");
    for mean in [0.5f32, 1.0, 1.375] {
        let est = e.estimate(&input(mean)).unwrap();
        let want = expected(0, f64::from(mean));
        assert!(close(est.value.to_array(), want, 1e-6), "{:?} vs {want:?}", est.value);
        assert_eq!(est.spread.to_array(), [0.0; 5]);
    }
}

#[test]
fn an_ensemble_returns_the_mean_and_the_spread_and_parallel_equals_serial() {
    let mut e = Estimator::load_dir(&fixtures().join("ensemble")).unwrap();
    assert_eq!(e.members(), 3);
    let mean = 0.75;
    let per: Vec<[f64; 5]> = (0..3).map(|m| expected(m, mean)).collect();
    let mu: [f64; 5] = core::array::from_fn(|i| per.iter().map(|p| p[i]).sum::<f64>() / 3.0);
    let sd: [f64; 5] = core::array::from_fn(|i| (per.iter().map(|p| (p[i] - mu[i]).powi(2)).sum::<f64>() / 3.0).sqrt());
    let par = e.estimate(&input(mean as f32)).unwrap();
    assert!(close(par.value.to_array(), mu, 1e-6), "{:?} vs {mu:?}", par.value);
    assert!(close(par.spread.to_array(), sd, 1e-6), "{:?} vs {sd:?}", par.spread);
    assert!(
        par.spread.x > 0.001 && par.spread.y == 0.0,
        "members differ on x, agree on y: {:?}",
        par.spread
    );
    for (m, got) in par.members.iter().enumerate() {
        assert!(close(got.to_array(), per[m], 1e-6));
    }
    let ser = e.estimate_serial(&input(mean as f32)).unwrap();
    assert_eq!(par.value, ser.value);
    assert_eq!(par.spread, ser.spread);
    // One at a time (the perception node's default) runs them on this thread: the same answer.
    e.set_max_parallel(1);
    assert_eq!(e.max_parallel(), 1);
    let one = e.estimate(&input(mean as f32)).unwrap();
    assert_eq!((one.value, one.spread), (par.value, par.spread));
    e.set_max_parallel(3);
    // Many frames in a row through the workers stay in order.
    for k in 0..20 {
        let m = 0.5 + k as f32 * 0.0625;
        let est = e.estimate(&input(m)).unwrap();
        assert!((est.members[1].x - expected(1, f64::from(m))[0]).abs() < 1e-6);
    }
}

#[test]
fn a_bare_onnx_file_passes_its_outputs_through() {
    let mut e = Estimator::load_bare(&fixtures().join("bare.onnx"), [1, 1, 224, 224]).unwrap();
    assert!(e.card().is_none());
    let est = e.estimate(&input(1.0)).unwrap();
    let (a, b) = MEMBERS[0];
    let raw: [f64; 5] = core::array::from_fn(|i| a[i] + b[i]);
    assert!(close(est.value.to_array(), raw, 1e-6), "{:?}", est.value);
    let e = Estimator::load_bare(&fixtures().join("bare.onnx"), [1, 1, 100, 100]);
    assert!(matches!(e, Err(EstimatorError::Mismatch { field: "input.shape", .. })));
}

/// A model folder in a temporary directory: `card` as model.toml and the given members.
fn folder(name: &str, card: &str, members: &[(&str, &Path)]) -> PathBuf {
    let d = std::env::temp_dir().join(format!("plyfollow-estimator-{}-{name}", std::process::id()));
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    fs::write(d.join("model.toml"), card).unwrap();
    for (to, from) in members {
        fs::copy(from, d.join(to)).unwrap();
    }
    d
}

fn card() -> String {
    fs::read_to_string(fixtures().join("single/model.toml")).unwrap()
}

fn load_err(name: &str, card: &str, onnx: &str) -> (EstimatorError, String) {
    let broken = fixtures().join("broken").join(onnx);
    let d = folder(name, card, &[("model.onnx", &broken)]);
    let e = match Estimator::load_dir(&d) {
        Err(e) => e,
        Ok(_) => panic!("{name}: loaded"),
    };
    let msg = e.to_string();
    (e, msg)
}

#[test]
fn every_mismatch_and_broken_file_is_an_error_naming_the_file_and_the_field() {
    let (e, m) = load_err("name", &card(), "wrong_input_name.onnx");
    assert!(
        matches!(e, EstimatorError::Mismatch { field: "input.name", .. }) && m.contains("model.onnx") && m.contains("image"),
        "{m}"
    );
    let (e, m) = load_err("shape", &card(), "wrong_input_shape.onnx");
    assert!(
        matches!(e, EstimatorError::Mismatch { field: "input.shape", .. }) && m.contains("128"),
        "{m}"
    );
    let (e, m) = load_err("output", &card(), "wrong_output_shape.onnx");
    assert!(
        matches!(e, EstimatorError::Mismatch { field: "output", .. }) && m.contains("[1, 5]"),
        "{m}"
    );
    let (e, m) = load_err("truncated", &card(), "truncated.onnx");
    assert!(matches!(e, EstimatorError::Onnx { .. }) && m.contains("model.onnx"), "{m}");
    let (e, m) = load_err("not-onnx", &card(), "not_onnx.onnx");
    assert!(matches!(e, EstimatorError::Onnx { .. }) && m.contains("model.onnx"), "{m}");

    let good = fixtures().join("single/model.onnx");
    let d = folder(
        "unknown-field",
        &format!("{}\nlearning_rate = 0.1\n", card()),
        &[("model.onnx", &good)],
    );
    let m = plyfollow_io::error_report(&Estimator::load_dir(&d).err().unwrap());
    assert!(m.contains("model.toml") && m.contains("learning_rate"), "{m}");
    let d = folder(
        "bad-order",
        &card().replace("\"ry\", \"rz\"]", "\"rz\", \"ry\"]"),
        &[("model.onnx", &good)],
    );
    let m = Estimator::load_dir(&d).err().unwrap().to_string();
    assert!(m.contains("output.order"), "{m}");
    // A zero scale (a dataset without range on that axis) would pin the output to its offset.
    let d = folder(
        "zero-scale",
        &card().replace(
            "scale = [0.105, 0.105, 0.105, 0.349, 0.349]",
            "scale = [0.105, 0.105, 0.0, 0.349, 0.349]",
        ),
        &[("model.onnx", &good)],
    );
    let m = Estimator::load_dir(&d).err().unwrap().to_string();
    assert!(m.contains("output.scale") && m.contains("0 for z"), "{m}");
    let d = folder(
        "card-name",
        &card().replace("name = \"depth\"", "name = \"input\""),
        &[("model.onnx", &good)],
    );
    let m = Estimator::load_dir(&d).err().unwrap().to_string();
    assert!(
        m.contains("input.name") && m.contains("\"input\"") && m.contains("\"depth\""),
        "{m}"
    );
    let d = folder(
        "missing",
        &format!("members = [\"a.onnx\", \"b.onnx\"]\n{}", card()),
        &[("a.onnx", &good)],
    );
    let e = Estimator::load_dir(&d).err().unwrap();
    assert!(
        matches!(&e, EstimatorError::MissingMember { path, .. } if path.ends_with("b.onnx")),
        "{e}"
    );
    let d = folder("no-card", &card(), &[]);
    fs::remove_file(d.join("model.toml")).unwrap();
    let m = Estimator::load_dir(&d).err().unwrap().to_string();
    assert!(m.contains("model.toml"), "{m}");
}

#[test]
fn a_nan_output_and_a_wrong_input_size_are_errors_for_that_frame() {
    let nan = fixtures().join("broken/nan_output.onnx");
    let d = folder("nan", &card(), &[("model.onnx", &nan)]);
    let mut e = Estimator::load_dir(&d).unwrap();
    let err = e.estimate(&input(1.0)).unwrap_err();
    assert!(matches!(err, EstimatorError::NonFinite { .. }), "{err}");
    // log(mean - 10) is finite for a mean above 10 m: the same model then answers.
    assert!(e.estimate(&input(12.0)).is_ok());
    let err = e.estimate(&[1.0; 100]).unwrap_err();
    assert!(
        matches!(
            err,
            EstimatorError::InputLength {
                found: 100,
                expected: 50176,
                ..
            }
        ),
        "{err}"
    );
}
