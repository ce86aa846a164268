//! Scheduling of the nodes' threads on one machine: the control loop asks for real-time
//! scheduling (`SCHED_FIFO`), perception's workers step aside (`SCHED_BATCH` at the lowest
//! nice level), so that inference keeping every core busy does not make the control loop late.
//! Both are requests: without the privilege (`CAP_SYS_NICE`, or an `rtprio` limit) real-time
//! scheduling is refused, and the caller says so in its log.

use thread_priority::{
    NormalThreadSchedulePolicy, RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    set_thread_priority_and_policy, thread_native_id,
};

/// Puts the calling thread under `SCHED_FIFO` at `priority` (1–99).
pub fn realtime_current_thread(priority: u8) -> Result<(), String> {
    let value = ThreadPriorityValue::try_from(priority.clamp(1, 99)).map_err(|e| format!("priority {priority}: {e:?}"))?;
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(|e| format!("SCHED_FIFO {priority} refused ({e:?}); needs CAP_SYS_NICE or an rtprio limit"))
}

/// Puts the calling thread under `SCHED_BATCH` at the lowest nice level (background work).
pub fn background_current_thread() -> Result<(), String> {
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Min,
        ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Batch),
    )
    .map_err(|e| format!("SCHED_BATCH refused ({e:?})"))
}
