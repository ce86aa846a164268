//! `plyfollow-data acquire` end to end against the simulated cell: the real UR bridge over
//! Modbus TCP drives the emulated controller, the simulator's camera publishes real depth
//! frames on Zenoh, the person stands still holding their edge (the paper's fixed frame). An
//! interrupted acquisition resumes without duplicating or losing frames, the robot really is at
//! each label's pose (the simulator's true deformation agrees), and the result is a dataset the
//! other tools read.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::time::Duration;

use plyfollow_core::Deformation;
use plyfollow_io::ZenohArgs;
use plyfollow_sim::cell::{CellOptions, SilCell, free_port, shipped_config};
use plyfollow_tools::dataset::acquire::{self, AcquireSettings, RunOptions};
use plyfollow_tools::dataset::grid::{AxisRange, PoseGrid};
use plyfollow_tools::dataset::{DatasetInfo, read_labels};

fn settings(rest: Deformation) -> AcquireSettings {
    AcquireSettings {
        grid: PoseGrid {
            x: AxisRange::symmetric(0.03, 0.03),
            y: AxisRange::symmetric(0.0, 0.03),
            z: AxisRange {
                min: 0.0,
                max: 0.03,
                step: 0.03,
            },
            ry_deg: AxisRange::symmetric(0.0, 5.0),
            rz_deg: AxisRange {
                min: 0.0,
                max: 5.0,
                step: 5.0,
            },
        },
        rest,
        fraction: 0.5,
        seed: 2,
        grasp: "g5".into(),
        shots: 2,
        settle_s: 0.3,
        max_speed_m_s: 0.15,
        ..AcquireSettings::default()
    }
}

fn close(a: Deformation, b: Deformation) -> bool {
    let e = a.minus(&b).to_array();
    e[..3].iter().all(|v| v.abs() < 0.004) && e[3..].iter().all(|v| v.abs() < 0.6f64.to_radians())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_acquisition_resumes_and_labels_the_poses_the_robot_reached() {
    async fn attempt() {
        let port = free_port().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut cell = SilCell::start(CellOptions {
            scenario: Some("stand_still".into()),
            cell: Some("acq".into()),
            zenoh: ZenohArgs::listen_on(&endpoint),
            render: Some(true),
            ..CellOptions::new(shipped_config())
        })
        .await
        .unwrap();
        // Acquisition is the only commander: the control node stops (its final zero command).
        cell.stop_control().await;
        let rest = cell.config.config.core.reference;
        let keys = cell.keys.clone();
        let session = ZenohArgs::connect_to(&endpoint).open().await.unwrap();
        let out = std::env::temp_dir().join(format!("plyfollow-acquire-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let s = settings(rest);
        let (_stop_tx, stop) = tokio::sync::watch::channel(false);

        // First run: interrupted after 3 poses.
        let first = acquire::acquire(
            &session,
            &keys,
            &s,
            &out,
            &RunOptions {
                cell: "acq".into(),
                progress: false,
                max_poses: Some(3),
            },
            stop.clone(),
        )
        .await
        .unwrap();
        assert_eq!(
            (first.poses, first.recorded, first.frames_written, first.complete),
            (6, 3, 6, false)
        );
        assert!(!out.join("labels.csv").exists());
        // The robot stands at the third pose: the simulator's true deformation is that label.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let journal = std::fs::read_to_string(out.join("parts/g5.csv")).unwrap();
        let last: Vec<f64> = journal
            .lines()
            .last()
            .unwrap()
            .split(',')
            .skip(4)
            .map(|v| v.parse().unwrap())
            .collect();
        let label = Deformation::new(last[0], last[1], last[2], last[3], last[4]);
        let truth = cell.record().last_truth().unwrap();
        assert!(close(truth, label), "true {truth:?}, label {label:?}");

        // Second run: resumes the other 3, writes labels.csv.
        let second = acquire::acquire(
            &session,
            &keys,
            &s,
            &out,
            &RunOptions {
                cell: "acq".into(),
                progress: false,
                max_poses: None,
            },
            stop.clone(),
        )
        .await
        .unwrap();
        assert_eq!(
            (second.resumed, second.recorded, second.frames_written, second.complete),
            (3, 3, 6, true)
        );
        tokio::time::sleep(Duration::from_millis(300)).await;
        let info = DatasetInfo::read(&out).unwrap();
        let labels = read_labels(&info.labels).unwrap();
        assert_eq!(labels.len(), 12, "6 poses × 2 shots, none twice");
        let frames: BTreeSet<&str> = labels.iter().map(|l| l.frame.as_str()).collect();
        assert_eq!(frames.len(), 12);
        for l in &labels {
            assert!(out.join(&l.frame).exists(), "{}", l.frame);
            // Each label is the grid's deformation of its pose.
            let want = s.grid.deformation(l.pose as usize, &rest);
            assert!(close(l.deformation, want) && l.deformation.minus(&want).to_array().iter().all(|v| v.abs() < 1e-9));
        }
        let png = plyfollow_io::depth_png::read(out.join(&labels[0].frame)).unwrap();
        assert!(png.data.iter().filter(|v| **v > 0).count() > 1000, "the ply is in view");
        let stray: Vec<_> = walk(&out)
            .into_iter()
            .filter(|p| p.to_string_lossy().ends_with(".partial"))
            .collect();
        assert!(stray.is_empty(), "{stray:?}");
        // And the robot is at the last label's pose.
        let last = labels.last().unwrap().deformation;
        let truth = cell.record().last_truth().unwrap();
        assert!(close(truth, last), "true {truth:?}, label {last:?}");

        // Other settings into the same folder are refused, naming the key.
        let other = AcquireSettings { shots: 3, ..s.clone() };
        let e = acquire::acquire(&session, &keys, &other, &out, &RunOptions::default(), stop)
            .await
            .unwrap_err()
            .to_string();
        assert!(e.contains("shots differs"), "{e}");
        let _ = session.close().await;
        cell.shutdown().await.unwrap();
        std::fs::remove_dir_all(&out).ok();
    }
    plyfollow_tests::retry_if_the_machine_froze(attempt).await;
}

fn walk(dir: &std::path::Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            v.extend(walk(&p));
        } else {
            v.push(p);
        }
    }
    v
}
