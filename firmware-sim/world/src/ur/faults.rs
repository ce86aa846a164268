//! Fault injection: link faults shared with the server, and a schedule in virtual time.

use std::collections::HashMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::task::Waker;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{UrError, UrSim};

/// A fault, as written in a schedule: `{ kind = "latency", ms = 50 }`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Fault {
    /// New connections are accepted and closed at once (a client's connect may succeed, its
    /// first request fails). Existing connections stay.
    RefuseConnections,
    /// Every open connection is closed once (an instant; no duration).
    DropConnections,
    /// Each request is answered after this many extra milliseconds (the request is applied
    /// after the delay). Overlapping latency faults: the largest active one counts.
    Latency {
        /// Delay per request, ms (≤ 60000).
        ms: u64,
    },
    /// Reads return the snapshot taken when the freeze began; writes are acknowledged and
    /// discarded.
    FreezeRegisters,
    /// A protective stop; ending it (duration) unlocks it, as an operator would.
    ProtectiveStop,
    /// The emergency stop is pressed; ending it releases it.
    EmergencyStop,
    /// The follower program stops (the robot halts, blocks are not consumed); ending it restarts
    /// the program (F0).
    StopFollower,
    /// A safeguard stop (safety mode 5: a light curtain or a door input opened): the robot halts
    /// and the program stops, with neither 261 nor 262 set; ending it releases it.
    SafeguardStop,
    /// An operator unlocks a latched protective stop (an instant; no duration).
    UnlockProtectiveStop,
}

impl Fault {
    fn is_instant(self) -> bool {
        matches!(self, Fault::DropConnections | Fault::UnlockProtectiveStop)
    }

    fn same_kind(self, other: Fault) -> bool {
        core::mem::discriminant(&self) == core::mem::discriminant(&other)
    }
}

/// A fault at a virtual time, lasting `duration_s` (absent: until the run ends or it is cleared
/// through the API).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimedFault {
    /// When the fault begins, seconds of virtual time (≥ 0).
    pub at_s: f64,
    /// The fault.
    pub fault: Fault,
    /// How long it lasts, seconds (> 0); must be absent for instant faults.
    #[serde(default)]
    pub duration_s: Option<f64>,
}

/// A fault that began or ended during [`FaultSchedule::apply`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultEvent {
    /// Scheduled time of the transition, seconds.
    pub at_s: f64,
    /// The fault.
    pub fault: Fault,
    /// `true` when it began, `false` when it ended.
    pub began: bool,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct EntryState {
    began: bool,
    ended: bool,
}

/// A list of timed faults (serialised as a plain list) and their progress.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct FaultSchedule {
    entries: Vec<TimedFault>,
    #[serde(skip)]
    state: Vec<EntryState>,
}

impl FaultSchedule {
    /// A validated schedule.
    pub fn new(entries: Vec<TimedFault>) -> Result<FaultSchedule, UrError> {
        let s = FaultSchedule {
            state: vec![EntryState::default(); entries.len()],
            entries,
        };
        s.validate()?;
        Ok(s)
    }

    /// The entries.
    #[must_use]
    pub fn entries(&self) -> &[TimedFault] {
        &self.entries
    }

    /// Checks every entry; the error names the entry and the field.
    pub fn validate(&self) -> Result<(), UrError> {
        for (index, e) in self.entries.iter().enumerate() {
            let bad = |field, value: String, reason| UrError::InvalidFault {
                index,
                field,
                value,
                reason,
            };
            if !(e.at_s.is_finite() && e.at_s >= 0.0) {
                return Err(bad("at_s", format!("{}", e.at_s), "must be finite and ≥ 0"));
            }
            if let Some(d) = e.duration_s {
                if !(d.is_finite() && d > 0.0) {
                    return Err(bad("duration_s", format!("{d}"), "must be finite and > 0"));
                }
                if e.fault.is_instant() {
                    return Err(bad("duration_s", format!("{d}"), "this fault is an instant and takes no duration"));
                }
            }
            if let Fault::Latency { ms } = e.fault
                && ms > 60_000
            {
                return Err(bad("ms", format!("{ms}"), "latency must be ≤ 60000 ms"));
            }
        }
        Ok(())
    }

    /// Applies every transition due by virtual time `now_s` (in time order, ends before begins at
    /// the same instant) to the controller and the link; returns them. A fault whose whole
    /// interval passed since the last call still begins and ends (instants still happen once).
    pub fn apply(&mut self, now_s: f64, ur: &mut UrSim, link: &LinkFaults) -> Vec<FaultEvent> {
        if self.state.len() != self.entries.len() {
            self.state = vec![EntryState::default(); self.entries.len()];
        }
        let mut due: Vec<(f64, bool, usize)> = Vec::new();
        for (i, (e, st)) in self.entries.iter().zip(self.state.iter()).enumerate() {
            if !st.began && e.at_s <= now_s {
                due.push((e.at_s, true, i));
            }
            if let Some(d) = e.duration_s
                && !st.ended
                && e.at_s + d <= now_s
            {
                due.push((e.at_s + d, false, i));
            }
        }
        due.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut events = Vec::with_capacity(due.len());
        for (at_s, begins, i) in due {
            let fault = self.entries[i].fault;
            if begins {
                self.state[i].began = true;
                if fault.is_instant() {
                    self.state[i].ended = true;
                }
                self.begin(fault, ur, link);
            } else {
                self.state[i].ended = true;
                self.end(fault, ur, link);
            }
            tracing::info!(at_s, ?fault, began = begins, "ur sim: fault");
            events.push(FaultEvent {
                at_s,
                fault,
                began: begins,
            });
        }
        events
    }

    fn active(&self, kind: Fault) -> impl Iterator<Item = Fault> + '_ {
        self.entries
            .iter()
            .zip(self.state.iter())
            .filter(move |(e, s)| s.began && !s.ended && e.fault.same_kind(kind))
            .map(|(e, _)| e.fault)
    }

    fn max_latency(&self) -> u64 {
        self.active(Fault::Latency { ms: 0 })
            .map(|f| if let Fault::Latency { ms } = f { ms } else { 0 })
            .max()
            .unwrap_or(0)
    }

    fn begin(&self, fault: Fault, ur: &mut UrSim, link: &LinkFaults) {
        match fault {
            Fault::RefuseConnections => link.set_refuse_connections(true),
            Fault::DropConnections => link.drop_connections(),
            Fault::Latency { .. } => link.set_latency(Duration::from_millis(self.max_latency())),
            Fault::FreezeRegisters => ur.set_registers_frozen(true),
            Fault::ProtectiveStop => ur.raise_protective_stop(),
            Fault::EmergencyStop => ur.set_emergency_stop(true),
            Fault::StopFollower => ur.set_follower_stopped(true),
            Fault::SafeguardStop => ur.set_safeguard_stop(true),
            Fault::UnlockProtectiveStop => {
                ur.unlock_protective_stop();
            }
        }
    }

    fn end(&self, fault: Fault, ur: &mut UrSim, link: &LinkFaults) {
        let others = self.active(fault).next().is_some();
        match fault {
            Fault::RefuseConnections => link.set_refuse_connections(others),
            Fault::Latency { .. } => link.set_latency(Duration::from_millis(self.max_latency())),
            Fault::FreezeRegisters if !others => ur.set_registers_frozen(false),
            Fault::ProtectiveStop if !others => {
                ur.unlock_protective_stop();
            }
            Fault::EmergencyStop if !others => ur.set_emergency_stop(false),
            Fault::StopFollower if !others => ur.set_follower_stopped(false),
            Fault::SafeguardStop if !others => ur.set_safeguard_stop(false),
            _ => {}
        }
    }
}

/// Link faults shared between the fault schedule and the Modbus server (lock-free flags, plus
/// the wakers of open connections so a drop closes idle ones at once).
#[derive(Debug, Default)]
pub struct LinkFaults {
    refuse: AtomicBool,
    latency_ms: AtomicU64,
    generation: AtomicU64,
    next_id: AtomicU64,
    refused: AtomicU64,
    wakers: Mutex<HashMap<u64, Waker>>,
}

impl LinkFaults {
    /// No faults.
    #[must_use]
    pub fn new() -> LinkFaults {
        LinkFaults::default()
    }

    /// Refuse (accept and close) new connections, or stop refusing.
    pub fn set_refuse_connections(&self, refuse: bool) {
        self.refuse.store(refuse, Ordering::SeqCst);
    }

    /// Whether new connections are refused.
    #[must_use]
    pub fn refuse_connections(&self) -> bool {
        self.refuse.load(Ordering::SeqCst)
    }

    /// Sets the extra delay per request (zero: none).
    pub fn set_latency(&self, latency: Duration) {
        self.latency_ms
            .store(u64::try_from(latency.as_millis()).unwrap_or(u64::MAX), Ordering::SeqCst);
    }

    /// The extra delay per request.
    #[must_use]
    pub fn latency(&self) -> Duration {
        Duration::from_millis(self.latency_ms.load(Ordering::SeqCst))
    }

    /// Closes every open connection once (connections opened afterwards are unaffected).
    pub fn drop_connections(&self) {
        self.generation.fetch_add(1, Ordering::SeqCst);
        let wakers: Vec<Waker> = match self.wakers.lock() {
            Ok(mut w) => w.drain().map(|(_, w)| w).collect(),
            Err(poisoned) => poisoned.into_inner().drain().map(|(_, w)| w).collect(),
        };
        for w in wakers {
            w.wake();
        }
    }

    /// Connections refused so far.
    #[must_use]
    pub fn refused_connections(&self) -> u64 {
        self.refused.load(Ordering::SeqCst)
    }

    /// How many times [`LinkFaults::drop_connections`] was called: a connection opened at one
    /// generation is dropped once it changes.
    #[must_use]
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::SeqCst)
    }

    pub(crate) fn register_connection(&self) -> u64 {
        self.next_id.fetch_add(1, Ordering::SeqCst)
    }

    pub(crate) fn unregister_connection(&self, id: u64) {
        if let Ok(mut w) = self.wakers.lock() {
            w.remove(&id);
        }
    }

    /// Counts a refused connection (a transport that carries the link refused one).
    pub fn note_refused(&self) {
        self.refused.fetch_add(1, Ordering::SeqCst);
    }

    pub(crate) fn park(&self, id: u64, waker: &Waker) {
        if let Ok(mut w) = self.wakers.lock() {
            match w.get_mut(&id) {
                Some(old) if old.will_wake(waker) => {}
                Some(old) => old.clone_from(waker),
                None => {
                    w.insert(id, waker.clone());
                }
            }
        }
    }
}
