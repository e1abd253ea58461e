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

    /// Rebuilds `out` as the next AgentStatus, from the loop's snapshot, the requester's
    /// statistics (copied when their lock is free) and the agent's counters. `out` is a message
    /// the publisher handed back, so its strings' buffers are reused: nothing is allocated once
    /// they are large enough. Its `counters` are left for the publisher to fill (a snapshot
    /// copies every counter's name).
    pub fn build_into(
        &mut self,
        out: &mut AgentStatus,
        s: LoopSnapshot<'_>,
        requests: &Mutex<RequestStats>,
        counters: &Counters,
    ) {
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
        let c = s.executor.counters();
        self.headers
            .fill(out.header.get_or_insert_with(Default::default));
        out.mode = s.mode.to_wire() as i32;
        set(&mut out.embodiment, s.embodiment);
        out.rate_hz = s.rate_hz as f32;
        out.loop_hz = self.loop_hz() as f32;
        out.jitter_p50_us = p50 as f32;
        out.jitter_p99_us = p99 as f32;
        out.jitter_max_us = self.lateness.max().unwrap_or(0.0) as f32;
        out.queue_depth = s.executor.depth() as u32;
        out.queue_seconds = s.executor.remaining_ns(s.now_ns) as f32 / 1e9;
        out.ticks = s.ticks;
        out.starved_ticks = c.starved_ticks;
        out.requests_sent = sent;
        out.requests_failed = failed;
        out.requests_timed_out = timed_out;
        out.chunks_accepted = c.accepted;
        out.chunks_rejected = counters.sum_prefix("chunk_rejected.");
        out.safety_interventions = counters.sum_prefix("safety.");
        out.rtt_p50_ms = rtt.map_or(0.0, |r| r.0 as f32);
        out.rtt_p95_ms = rtt.map_or(0.0, |r| r.1 as f32);
        out.last_timings = s.last_timings;
        set(&mut out.last_service_id, &self.last_service);
        set(&mut out.instruction, s.instruction.unwrap_or_default());
        out.instruction_id = s.instruction_id;
        out.episode_id = s.episode_id;
        out.estop_latched = s.estop_latched;
        out.counters.clear();
        out.task_success = s.task_success;
        set(&mut out.outcome, s.outcome.map_or("", |o| o.name()));
    }
}

/// Sets `dst` to `src` in its own buffer.
fn set(dst: &mut String, src: &str) {
    dst.clear();
    dst.push_str(src);
}
