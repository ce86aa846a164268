//! The running control loop allocates nothing: its own test binary, whose global allocator
//! (`allocation-counter`'s, which counts per thread) sees every allocation on the measured
//! thread. Inputs keep flowing through the real queues, the supervisor changes mode, faults and
//! resets, and status windows close, all inside the measurement.
//!
//! Why that crate: the workspace forbids `unsafe_code`, and `forbid` cannot be lifted by an
//! `allow` in a test file, so our code cannot `unsafe impl GlobalAlloc`. `allocation-counter`
//! brings the counting allocator (its `unsafe` stays in the dependency) and counts only the
//! calling thread, so Zenoh's or the test harness's threads do not disturb the count.
#![allow(clippy::unwrap_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration as StdDuration;

use allocation_counter::{measure, opt_out};
use plyfollow_core::{Deformation, Duration, Estimate, Instant, Mode, Operator, Params, PerAxis, PoseVec, RobotState};
use plyfollow_io::{Clock, CommandMode, ControlLoop, ControlOptions, LoopPorts, TwistCommand};

fn robot(at: Instant) -> RobotState {
    RobotState {
        measured: at,
        flange: PoseVec {
            translation: [0.4, 0.0, 0.3],
            rotation_vector: [0.0; 3],
        },
        running: true,
        protective_stop: false,
        emergency_stop: false,
        safety_mode: plyfollow_core::SafetyMode::Normal,
        follower_taking: true,
        executing: true,
        joints: None,
    }
}

fn estimate(captured: Instant) -> Estimate {
    Estimate {
        captured,
        value: Deformation::new(0.0, 0.70, 0.0, 0.0, 0.0),
        spread: PerAxis::default(),
    }
}

#[test]
fn the_counter_sees_an_allocation_on_the_measured_thread() {
    let here = measure(|| {
        std::hint::black_box(Box::new(7u64));
    });
    assert_eq!(here.count_total, 1, "the counting allocator is not installed");
    let there = std::thread::spawn(|| {
        measure(|| {
            std::hint::black_box(vec![0u8; 100]);
        })
    })
    .join()
    .unwrap();
    assert_eq!(there.count_total, 1);
    assert_eq!(there.bytes_total, 100);
}

/// Pops everything the loop produced (outside the measurement: popping does not allocate, but the
/// claim is about the loop).
fn drain(ports: &LoopPorts, commands: &mut Vec<TwistCommand>, windows: &mut usize, events: &mut usize) {
    opt_out(|| {
        while let Some(c) = ports.pop_command() {
            commands.push(c);
        }
        while ports.pop_window().is_some() {
            *windows += 1;
        }
        while ports.pop_event().is_some() {
            *events += 1;
        }
    });
}

struct Rig {
    lp: ControlLoop,
    ports: LoopPorts,
    now: Instant,
    commands: Vec<TwistCommand>,
    windows: usize,
    events: usize,
}

const T0: Instant = Instant::from_secs(10);

impl Rig {
    /// Tick `k` (8 ms apart), with a robot state each tick and an estimate every fourth.
    fn tick(&mut self, k: u64, with_estimates: bool) {
        self.now = T0 + Duration::from_micros(k * 8_000);
        let now = self.now;
        self.ports.push_robot_state(now, robot(now - Duration::from_micros(1_000)));
        if with_estimates && k.is_multiple_of(4) {
            self.ports.push_estimate(now, estimate(now - Duration::from_millis(30)));
        }
        self.lp.run_once(now);
        drain(&self.ports, &mut self.commands, &mut self.windows, &mut self.events);
    }

    fn ticks(&mut self, ks: std::ops::Range<u64>, with_estimates: bool) {
        for k in ks {
            self.tick(k, with_estimates);
        }
    }

    fn operator(&self, op: Operator) {
        self.ports.push_operator(self.now, op);
    }
}

#[test]
fn run_once_allocates_nothing_while_following_holding_faulting_and_resetting() {
    let options = ControlOptions {
        status_period: StdDuration::from_millis(100),
        ..ControlOptions::default()
    };
    let (lp, ports) = ControlLoop::new(Params::default(), &options).unwrap();
    let mut r = Rig {
        lp,
        ports,
        now: T0,
        commands: Vec::with_capacity(2_000),
        windows: 0,
        events: 0,
    };
    // Warm-up, outside the measurement: a few ticks and an enable.
    r.ticks(0..20, true);
    r.operator(Operator::Enable);
    r.ticks(20..40, true);
    assert_eq!(r.lp.controller().mode(), Mode::Following);

    let info = measure(|| {
        // Following with estimates flowing.
        r.ticks(40..300, true);
        // Estimates stop: Holding, then the EstimateTimeout fault.
        r.ticks(300..500, false);
        // Estimates again; reset, enable, a new reference, an operator stop, reset and enable.
        r.ticks(500..520, true);
        r.operator(Operator::Reset);
        r.operator(Operator::Enable);
        r.ticks(520..540, true);
        r.operator(Operator::SetReference(Deformation::new(0.0, 0.65, 0.0, 0.0, 0.0)));
        r.ticks(540..600, true);
        r.operator(Operator::Stop);
        r.ticks(600..650, true);
        r.operator(Operator::Reset);
        r.operator(Operator::Enable);
        r.ticks(650..700, true);
    });
    assert_eq!(info.count_total, 0, "the loop allocated: {info:?}");

    // The measured ticks did the work claimed.
    let at = |seq: u64| *r.commands.iter().find(|c| c.seq == seq).unwrap();
    assert!(r.commands.len() >= 700, "{}", r.commands.len());
    assert!(at(200).twist[1] > 0.0 && at(200).mode == CommandMode::Follow, "{:?}", at(200));
    assert_eq!(at(500).twist, [0.0; 6], "the estimate timeout ramped the command to zero");
    assert_eq!(at(500).mode, CommandMode::Stop);
    assert_eq!(
        r.lp.controller().mode(),
        Mode::Following,
        "reset and enable after the operator stop"
    );
    assert_eq!(r.lp.controller().reference().y, 0.65);
    assert!(r.windows >= 50, "status windows closed: {}", r.windows);
    assert!(r.events >= 8, "mode changes and faults: {}", r.events);
    let c = r.ports.counters();
    assert_eq!(c.ticks, 700);
    assert_eq!(c.operator_commands, 7);
    assert_eq!((c.input_overflow, c.output_overflow, c.events_dropped), (0, 0, 0));
}

#[test]
fn the_paced_loop_allocates_nothing_on_its_thread() {
    // 2 ms ticks: a few hundred of them in about a second.
    let params = Params {
        control_period_us: Duration::from_micros(2_000),
        ..Params::default()
    };
    let clock = Clock::new();
    let options = ControlOptions {
        status_period: StdDuration::from_millis(50),
        clock,
        ..ControlOptions::default()
    };
    let (mut lp, ports) = ControlLoop::new(params, &options).unwrap();
    let feeding = Arc::new(AtomicBool::new(true));
    let feeder = {
        let (ports, feeding) = (ports.clone(), feeding.clone());
        std::thread::spawn(move || {
            let mut k = 0u64;
            while feeding.load(Ordering::Relaxed) {
                let now = clock.now();
                ports.push_robot_state(now, robot(now));
                if k.is_multiple_of(4) {
                    ports.push_estimate(now, estimate(now - Duration::from_millis(20)));
                }
                if k == 20 {
                    ports.push_operator(now, Operator::Enable);
                }
                k += 1;
                std::thread::sleep(StdDuration::from_millis(2));
            }
        })
    };
    let control = std::thread::spawn(move || {
        let mut stats = None;
        let info = measure(|| stats = Some(lp.run()));
        (info, stats.unwrap(), lp.controller().mode())
    });
    // Consume what the loop publishes, as the publisher thread would, until enough ticks ran.
    let (mut commands, mut windows) = (Vec::new(), 0);
    let start = std::time::Instant::now();
    while ports.counters().ticks < 400 {
        assert!(start.elapsed() < StdDuration::from_secs(60), "the loop is not ticking");
        while let Some(c) = ports.pop_command() {
            commands.push(c);
        }
        while ports.pop_window().is_some() {
            windows += 1;
        }
        while ports.pop_event().is_some() {}
        std::thread::sleep(StdDuration::from_millis(5));
    }
    ports.request_stop();
    let (info, stats, mode) = control.join().unwrap();
    feeding.store(false, Ordering::Relaxed);
    feeder.join().unwrap();
    while let Some(c) = ports.pop_command() {
        commands.push(c);
    }
    assert_eq!(info.count_total, 0, "the control thread allocated: {info:?}");
    assert!(stats.ticks >= 400, "{stats:?}");
    assert!(windows >= 1);
    assert_eq!(mode, Mode::Following);
    assert!(commands.iter().any(|c| c.mode == CommandMode::Follow && c.twist[1] > 0.0));
    let last = commands.last().unwrap();
    assert_eq!((last.mode, last.twist), (CommandMode::Stop, [0.0; 6]), "the final command");
    assert!(ports.is_done());
}
