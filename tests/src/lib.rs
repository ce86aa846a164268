//! Helpers shared by plyfollow's end-to-end tests (`tests/tests/*.rs`): free loopback ports,
//! Zenoh sessions of their own, waiting for conditions with a deadline, and the emulated UR
//! controller served over real Modbus TCP and stepped in real time.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use plyfollow_io::ZenohArgs;
use plyfollow_world::ur::{self, LinkFaults, UrConfig, UrSim};

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> anyhow::Result<u16> {
    plyfollow_io::util::free_port().context("binding a free loopback port")
}

/// Two Zenoh peers connected to each other on a free loopback port: the first listens, the
/// second connects (multicast scouting off, so tests never see each other).
pub async fn zenoh_pair() -> anyhow::Result<(zenoh::Session, zenoh::Session)> {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
    let a = ZenohArgs::listen_on(&endpoint).open().await?;
    let b = ZenohArgs::connect_to(&endpoint).open().await?;
    Ok((a, b))
}

/// Polls `f` every 2 ms until it holds or `timeout` passes; whether it held.
pub async fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    loop {
        if f() {
            return true;
        }
        if Instant::now() >= end {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

pub use plyfollow_io::util::lock;

/// The emulated UR controller: its Modbus TCP server on a loopback port (a tokio task) and a
/// thread stepping it at its own rate with absolute deadlines, like `plyfollow-sim serve`.
pub struct UrRig {
    /// Where the server listens.
    pub addr: SocketAddr,
    /// The controller model (locked briefly by the server and the stepper).
    pub ur: Arc<Mutex<UrSim>>,
    /// The server's link faults (drop connections, refuse, latency).
    pub link: Arc<LinkFaults>,
    server: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
    stop: Arc<AtomicBool>,
    stepper: Option<JoinHandle<()>>,
}

impl UrRig {
    /// A controller with `config`, served on a free loopback port and stepped in real time.
    pub async fn start(config: &UrConfig) -> anyhow::Result<UrRig> {
        let sim = UrSim::new(config)?;
        let period = Duration::from_secs_f64(sim.period_s());
        let listener = ur::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let ur = Arc::new(Mutex::new(sim));
        let link = Arc::new(LinkFaults::new());
        let server = tokio::spawn(ur::serve(listener, ur.clone(), link.clone()));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, u) = (stop.clone(), ur.clone());
        let stepper = std::thread::Builder::new().name("ur-sim".into()).spawn(move || {
            let start = Instant::now();
            let mut k: u32 = 0;
            while !s.load(Ordering::SeqCst) {
                lock(&u).step();
                k += 1;
                let deadline = start + period * k;
                let now = Instant::now();
                if now < deadline {
                    std::thread::sleep(deadline - now);
                }
            }
        })?;
        Ok(UrRig {
            addr,
            ur,
            link,
            server: Some(server),
            stop,
            stepper: Some(stepper),
        })
    }

    /// The default e-Series controller (500 Hz).
    pub async fn default_controller() -> anyhow::Result<UrRig> {
        UrRig::start(&UrConfig::default()).await
    }

    /// Runs `f` on the controller model under its lock.
    pub fn sim<R>(&self, f: impl FnOnce(&mut UrSim) -> R) -> R {
        f(&mut lock(&self.ur))
    }

    /// Registers `first..first + count` as the controller holds them now.
    pub fn regs(&self, first: u16, count: u16) -> Vec<u16> {
        self.sim(|s| s.read_registers(first, count)).unwrap_or_default()
    }

    /// The controller goes away: the server stops accepting and every open connection ends. The
    /// controller model keeps running.
    pub async fn take_down(&mut self) {
        if let Some(s) = self.server.take() {
            s.abort();
            // Wait until the listener is really closed, then end the connections.
            let _ = s.await;
        }
        self.link.drop_connections();
    }

    /// The controller comes back on the same address (the same model, registers kept).
    pub async fn bring_up(&mut self) -> anyhow::Result<()> {
        let listener = ur::bind(&self.addr.to_string()).await?;
        self.server = Some(tokio::spawn(ur::serve(listener, self.ur.clone(), self.link.clone())));
        Ok(())
    }
}

impl Drop for UrRig {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(s) = self.server.take() {
            s.abort();
        }
        self.link.drop_connections();
        if let Some(t) = self.stepper.take() {
            let _ = t.join();
        }
    }
}

/// One check of the `follow_demo` scenario: at `at_s` (in the pause after a move) the ply is
/// back at rest and the TCP has moved about `by` along base axis `axis` (0, 1, 2: x, y, z;
/// 5: rz).
#[derive(Debug, Clone, Copy)]
pub struct DemoCheck {
    /// Scenario time of the check, s.
    pub at_s: f64,
    /// The move, in words.
    pub what: &'static str,
    /// The TCP axis (`[x, y, z, rx, ry, rz]`).
    pub axis: usize,
    /// How far the person moved along it (m or rad).
    pub by: f64,
}

/// `follow_demo`: step back +0.30 m y (2–6 s), sideways +0.20 m x (10–13 s), lift +0.10 m z
/// (17–19 s), turn +15° rz (23–25 s), each followed by a 4 s pause; checked 0.2 s before each
/// pause ends.
pub const FOLLOW_DEMO_CHECKS: [DemoCheck; 4] = [
    DemoCheck {
        at_s: 9.8,
        what: "step back",
        axis: 1,
        by: 0.30,
    },
    DemoCheck {
        at_s: 16.8,
        what: "sideways",
        axis: 0,
        by: 0.20,
    },
    DemoCheck {
        at_s: 22.8,
        what: "lift",
        axis: 2,
        by: 0.10,
    },
    DemoCheck {
        at_s: 28.8,
        what: "turn",
        axis: 5,
        by: std::f64::consts::PI / 12.0,
    },
];

/// `d − reference` as `[x, y, z, ry, rz]`.
pub fn err_of(d: plyfollow_core::Deformation, reference: plyfollow_core::Deformation) -> [f64; 5] {
    d.minus(&reference).to_array()
}

/// The deformation's error from rest in words: `ply − rest x … y … z … mm, ry …° rz …°`.
pub fn rest_error_words(e: [f64; 5]) -> String {
    format!(
        "ply − rest x {:+.1} y {:+.1} z {:+.1} mm, ry {:+.2}° rz {:+.2}°",
        e[0] * 1e3,
        e[1] * 1e3,
        e[2] * 1e3,
        e[3].to_degrees(),
        e[4].to_degrees()
    )
}

/// Whether `d` is within 2 cm / 3° of `reference` (the demo's tracking bound).
pub fn within_rest(d: plyfollow_core::Deformation, reference: plyfollow_core::Deformation) -> bool {
    let e = err_of(d, reference);
    e[..3].iter().all(|v| v.abs() <= 0.02) && e[3..].iter().all(|v| v.abs() <= 3f64.to_radians())
}

/// Logs of the nodes under test into the test's output (`RUST_LOG`, default the tools'); once
/// per test binary, later calls do nothing.
pub fn init_logs() {
    plyfollow_io::logs::init_for_tests();
}

/// A wake-up this late (of a thread sleeping [`FreezeWatch`]'s 5 ms) means the whole machine
/// stopped: half the core's 100 ms robot-state timeout.
pub const FREEZE: Duration = Duration::from_millis(50);

/// Watches for the machine itself stopping: a thread (under `SCHED_FIFO` 90 where allowed, so
/// above every node, the control loop's 50 included) sleeps 5 ms at a time and keeps the worst
/// lateness of its wake-ups. Nothing of plyfollow runs above it, so a late wake-up of
/// [`FREEZE`] or more says the machine (its virtual CPUs) stopped, not a node.
///
/// Why it exists: a virtual machine can stop all its virtual CPUs at once for around 100 ms (the
/// development VM does, see BENCHMARKS.md); a real-time test cannot tell such a stop from a
/// node that fell behind unless something above every node watches the clock.
pub struct FreezeWatch {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<(Duration, f64)>>,
    realtime: bool,
}

impl FreezeWatch {
    /// Starts watching.
    pub fn start() -> FreezeWatch {
        let stop = Arc::new(AtomicBool::new(false));
        let (s, (tx, rx)) = (stop.clone(), std::sync::mpsc::channel());
        let handle = std::thread::Builder::new()
            .name("freeze-watch".into())
            .spawn(move || {
                let _ = tx.send(plyfollow_io::sched::realtime_current_thread(90).is_ok());
                let (start, nap) = (Instant::now(), Duration::from_millis(5));
                let mut worst = (Duration::ZERO, 0.0);
                while !s.load(Ordering::Relaxed) {
                    let t = Instant::now();
                    std::thread::sleep(nap);
                    let late = t.elapsed().saturating_sub(nap);
                    if late > worst.0 {
                        worst = (late, start.elapsed().as_secs_f64());
                    }
                }
                worst
            })
            .ok();
        let realtime = handle.is_some() && rx.recv().unwrap_or(false);
        FreezeWatch { stop, handle, realtime }
    }

    /// Stops watching: the worst lateness seen and when (seconds after the start).
    pub fn finish(mut self) -> (Duration, f64) {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.take().and_then(|h| h.join().ok()).unwrap_or_default()
    }
}

impl Drop for FreezeWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Runs one real-time end-to-end scenario (`attempt` builds it: its own cell, its own ports) and
/// runs it again — at most three times in all — only when it failed *and* a [`FreezeWatch`]
/// saw the machine stop for [`FREEZE`] or more during it: a scenario in real time cannot say
/// anything about plyfollow across a stopped machine (the core's reaction, fault 105 on stale
/// robot state, is right, but it is not what these tests check). A failure without a freeze,
/// or on the last attempt, is the test's failure, with the freeze said beside it. Starts the
/// logs ([`init_logs`]) and names the scenario after the test (libtest's thread name).
pub async fn retry_if_the_machine_froze<F, Fut>(mut attempt: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    const ATTEMPTS: u32 = 3;
    init_logs();
    let thread = std::thread::current();
    let what = thread.name().unwrap_or("the scenario");
    for k in 1..=ATTEMPTS {
        let watch = FreezeWatch::start();
        let realtime = watch.realtime;
        let r = tokio::spawn(attempt()).await;
        let (worst, at) = watch.finish();
        let Err(e) = r else { return };
        if !e.is_panic() {
            panic!("{what}: attempt {k} did not finish: {e}");
        }
        let froze = worst >= FREEZE;
        let said = format!(
            "{what}: attempt {k} of {ATTEMPTS} failed; the freeze watch{} woke {:.1} ms late at most ({at:.2} s in)",
            if realtime {
                " (SCHED_FIFO 90)"
            } else {
                " (normal priority: SCHED_FIFO refused)"
            },
            worst.as_secs_f64() * 1e3
        );
        if froze && k < ATTEMPTS {
            eprintln!("{said}: the machine stopped, so the scenario runs again");
            continue;
        }
        eprintln!(
            "{said}{}",
            if froze {
                ": the machine stopped in every attempt"
            } else {
                ": no freeze, a real failure"
            }
        );
        std::panic::resume_unwind(e.into_panic());
    }
}
