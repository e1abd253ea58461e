//! AgentStatus assembly: the control loop's tick timing over a rolling window (jitter, loop
//! rate) and the snapshot of everything else the status message reports. The control loop
//! builds one every `status_every_ticks` ticks; nothing here waits or does I/O.

use crate::executor::ChunkExecutor;
use crate::mode::Mode;
use crate::requester::RequestStats;
use crate::stats::{Counters, Window};
use schemas::messages::{AgentStatus, HeaderSource, StageTimings};
use std::sync::Mutex;

/// Ticks in the status window (10 s at 25 Hz).
const STATUS_WINDOW: usize = 250;

/// Builds the loop's AgentStatus messages: keeps the tick timing they report and their header
/// sequence.
pub struct StatusBuilder {
    /// Tick-start lateness, µs.
    lateness: Window,
    /// Tick starts, seconds since the loop started (their spacing gives the loop rate).
    tick_starts: Window,
    headers: HeaderSource,
    /// The requester's statistics as last copied.
    requests: RequestsCopy,
    last_service: String,
}

#[derive(Debug, Clone, Copy, Default)]
struct RequestsCopy {
    rtt: Option<(f64, f64)>,
    sent: u64,
    failed: u64,
    timed_out: u64,
}

/// What the control loop knows at status time, besides the tick timing.
pub struct LoopSnapshot<'a> {
    pub mode: Mode,
    pub embodiment: &'a str,
    pub rate_hz: f64,
    pub ticks: u64,
    pub executor: &'a ChunkExecutor,
    pub now_ns: u64,
    pub last_timings: Option<StageTimings>,
    pub instruction: Option<&'a str>,
    pub instruction_id: u64,
    pub episode_id: u64,
    pub estop_latched: bool,
    pub task_success: bool,
    /// How the episode stands, where the robot judges it.
    pub outcome: Option<crate::robot::TaskOutcome>,
}

impl StatusBuilder {
    pub fn new(robot_id: impl Into<String>) -> Self {
        StatusBuilder {
            lateness: Window::new(STATUS_WINDOW),
            tick_starts: Window::new(STATUS_WINDOW),
            headers: HeaderSource::new(robot_id),
            requests: RequestsCopy::default(),
            last_service: String::new(),
        }
    }

    /// Records one tick: how late it started (µs) and when (s since the loop started).
    pub fn record_tick(&mut self, late_us: f64, start_s: f64) {
        self.lateness.push(late_us);
        self.tick_starts.push(start_s);
    }

    /// Ticks per second over the window (0 until two ticks are apart in time).
    fn loop_hz(&self) -> f64 {
        match (
            self.tick_starts.len(),
            self.tick_starts.max(),
            self.tick_starts.min(),
        ) {
            (n, Some(last), Some(first)) if n > 1 && last > first => {
                (n - 1) as f64 / (last - first)
            }
            _ => 0.0,
        }
    }

    /// The next AgentStatus, from the loop's snapshot, the requester's statistics (copied when
    /// their lock is free) and the agent's counters.
    pub fn build(
        &mut self,
        s: LoopSnapshot<'_>,
        requests: &Mutex<RequestStats>,
        counters: &Counters,
    ) -> AgentStatus {
        let [p50, p99] = self.lateness.quantiles([0.5, 0.99]).unwrap_or([0.0; 2]);
        // The requester's lock is never waited for: busy, the last copy is reported again.
        if let Ok(r) = requests.try_lock() {
            self.requests = RequestsCopy {
                rtt: r.rtt_p50_p95(),
                sent: r.sent,
                failed: r.failed,
                timed_out: r.timed_out,
            };
            self.last_service.clone_from(&r.last_service);
        }
        let RequestsCopy {
            rtt,
            sent,
            failed,
            timed_out,
        } = self.requests;
        let last_service = self.last_service.clone();
        let c = s.executor.counters();
        AgentStatus {
            header: Some(self.headers.next()),
            mode: s.mode.to_wire() as i32,
            embodiment: s.embodiment.to_string(),
            rate_hz: s.rate_hz as f32,
            loop_hz: self.loop_hz() as f32,
            jitter_p50_us: p50 as f32,
            jitter_p99_us: p99 as f32,
            jitter_max_us: self.lateness.max().unwrap_or(0.0) as f32,
            queue_depth: s.executor.depth() as u32,
            queue_seconds: s.executor.remaining_ns(s.now_ns) as f32 / 1e9,
            ticks: s.ticks,
            starved_ticks: c.starved_ticks,
            requests_sent: sent,
            requests_failed: failed,
            requests_timed_out: timed_out,
            chunks_accepted: c.accepted,
            chunks_rejected: counters.sum_prefix("chunk_rejected."),
            safety_interventions: counters.sum_prefix("safety."),
            rtt_p50_ms: rtt.map_or(0.0, |r| r.0 as f32),
            rtt_p95_ms: rtt.map_or(0.0, |r| r.1 as f32),
            last_timings: s.last_timings,
            last_service_id: last_service,
            instruction: s.instruction.unwrap_or_default().to_string(),
            instruction_id: s.instruction_id,
            episode_id: s.episode_id,
            estop_latched: s.estop_latched,
            // Filled in off this thread: by the publisher for the wire, by
            // `AgentHandle::status` for callers (a snapshot copies every counter's name).
            counters: Vec::new(),
            task_success: s.task_success,
            outcome: s.outcome.map_or("", |o| o.name()).to_string(),
        }
    }
}
