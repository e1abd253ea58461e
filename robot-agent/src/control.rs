//! The control loop: one thread, one tick per period, on an absolute schedule.
//!
//! Each tick: advance the robot (simulated time), read the joints, take what arrived (Control,
//! Instruction, chunks), pick the action (executor, hold, home or e-stop by mode), run the
//! safety filter, command the joints, then hand joint_state / command / status / events to the
//! publisher queue and the new context to the requester. Nothing here waits on the network,
//! JPEG encoding, the policy or disk: every hand-off is a `try_send` or a short lock.
//! A tick that starts late by more than a period skips the missed slots (counted as overruns)
//! instead of bursting to catch up.

use crate::backend::Backend;
use crate::clock::Clock;
use crate::executor::{ChunkExecutor, HoldReason, Tick};
use crate::mode::{self, Effect, Mode};
use crate::publish::{EventSink, Outbox, Outgoing};
use crate::requester::{Delivered, RequestContext, RequestStats};
use crate::robot::{JointReading, Robot};
use crate::safety::{Intervention, SafetyFilter};
use crate::stats::{Counters, Window};
use schemas::embodiment::Embodiment;
use schemas::messages::{
    AgentStatus, CommandSource, Control, ControlCommand, EventKind, HeaderSource, Instruction,
    JointCommand, JointState, Severity, StageTimings,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Messages for the control loop from the subscribers.
#[derive(Debug, Clone)]
pub enum Inbound {
    Control(Control),
    Instruction(Instruction),
}

/// Tick-start lateness histogram over a whole run: 10 µs buckets up to 1 s.
#[derive(Debug, Clone)]
pub struct LatenessHistogram {
    buckets: Vec<u64>,
    max_us: f64,
    count: u64,
}

const BUCKET_US: f64 = 10.0;

impl Default for LatenessHistogram {
    fn default() -> Self {
        LatenessHistogram {
            buckets: vec![0; 100_000],
            max_us: 0.0,
            count: 0,
        }
    }
}

impl LatenessHistogram {
    pub fn record(&mut self, us: f64) {
        let i = ((us.max(0.0) / BUCKET_US) as usize).min(self.buckets.len() - 1);
        self.buckets[i] += 1;
        self.max_us = self.max_us.max(us);
        self.count += 1;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_us(&self) -> f64 {
        self.max_us
    }

    /// Upper edge of the bucket holding quantile `q` (resolution 10 µs).
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let target = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= target {
                return ((i + 1) as f64 * BUCKET_US).min(self.max_us.max(BUCKET_US));
            }
        }
        self.max_us
    }
}

/// Timing of the loop over its whole run (for `robot-agent bench`).
#[derive(Debug, Clone, Default)]
pub struct LoopReport {
    pub ticks: u64,
    pub overruns: u64,
    /// Tick-start lateness against the schedule.
    pub lateness: LatenessHistogram,
    /// Time from tick start to the end of the tick's work, µs.
    pub work_us: LatenessHistogram,
}

/// What the loop shares with the rest of the agent.
pub struct LoopLinks {
    pub inbound: Receiver<Inbound>,
    pub chunks: Receiver<Delivered>,
    pub outbox: Outbox,
    pub events: Arc<EventSink>,
    pub counters: Arc<Counters>,
    pub context: Arc<Mutex<RequestContext>>,
    pub request_stats: Arc<Mutex<RequestStats>>,
    pub status: Arc<Mutex<AgentStatus>>,
    pub report: Arc<Mutex<LoopReport>>,
    pub stop: Arc<AtomicBool>,
}

/// Loop settings.
pub struct LoopSettings {
    pub robot_id: String,
    pub rate_hz: f64,
    pub status_every_ticks: u64,
    pub homing_speed: f32,
    pub realtime_priority: i32,
    pub autostart: bool,
    pub instruction: Option<String>,
}

/// Ticks between lateness samples in the status window (a 10 s window at 25 Hz).
const STATUS_WINDOW: usize = 250;
/// Inbound messages handled per tick at most, so a flood cannot stretch a tick.
const MAX_INBOUND_PER_TICK: usize = 16;

/// The loop's state; [`ControlLoop::run`] drives it on the calling thread.
pub struct ControlLoop {
    backend: Backend,
    robot: Arc<dyn Robot>,
    embodiment: Embodiment,
    executor: ChunkExecutor,
    safety: SafetyFilter,
    clock: Arc<dyn Clock>,
    settings: LoopSettings,
    links: LoopLinks,
    mode: Mode,
    period: Duration,
    last_command: Vec<f32>,
    last_reading: Option<JointReading>,
    /// Whether this tick's joint reading succeeded.
    state_ok: bool,
    /// Whether `last_command` has been set from a measured pose (never command before).
    holding_measured: bool,
    episode_id: u64,
    instruction_id: u64,
    instruction: Option<String>,
    chunks_handled: u64,
    last_timings: Option<StageTimings>,
    task_success: bool,
    lateness: Window,
    tick_starts: Window,
    ticks: u64,
    out: Vec<f32>,
    interventions: Vec<Intervention>,
    h_state: HeaderSource,
    h_command: HeaderSource,
    h_status: HeaderSource,
    /// Accepted chunks are republished under the agent's own header (its clock, its sequence),
    /// so a recording measures their round trip on one clock.
    h_chunk: HeaderSource,
}

impl ControlLoop {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        backend: Backend,
        embodiment: Embodiment,
        executor: ChunkExecutor,
        safety: SafetyFilter,
        clock: Arc<dyn Clock>,
        settings: LoopSettings,
        links: LoopLinks,
    ) -> Self {
        let period = Duration::from_secs_f64(1.0 / settings.rate_hz);
        let id = settings.robot_id.clone();
        let instruction = settings.instruction.clone();
        ControlLoop {
            robot: backend.robot(),
            backend,
            last_command: safety.home(),
            embodiment,
            executor,
            safety,
            clock,
            links,
            mode: Mode::Idle,
            period,
            last_reading: None,
            state_ok: false,
            holding_measured: false,
            episode_id: 0,
            instruction_id: 0,
            instruction,
            chunks_handled: 0,
            last_timings: None,
            task_success: false,
            lateness: Window::new(STATUS_WINDOW),
            tick_starts: Window::new(STATUS_WINDOW),
            ticks: 0,
            out: Vec::new(),
            interventions: Vec::new(),
            h_state: HeaderSource::new(id.clone()),
            h_command: HeaderSource::new(id.clone()),
            h_chunk: HeaderSource::new(id.clone()),
            h_status: HeaderSource::new(id),
            settings,
        }
    }

    fn event(&self, kind: EventKind, severity: Severity, reason: &str, message: impl Into<String>) {
        self.links.events.emit(kind, severity, reason, "", message);
    }

    /// Measured joints in command units (the e-stop hold and the start-up hold).
    fn measured_command(&self) -> Vec<f32> {
        match &self.last_reading {
            Some(r) => self
                .embodiment
                .joints
                .iter()
                .zip(&r.positions)
                .map(|(j, &p)| j.state_to_command(p))
                .collect(),
            None => self.last_command.clone(),
        }
    }

    /// Holds where the arm is now: the reference for every later velocity clamp.
    /// Without a reading there is nothing safe to hold: the loop does not command at all
    /// until the first one arrives.
    fn hold_measured(&mut self) {
        if self.last_reading.is_some() {
            let measured = self.measured_command();
            self.last_command = self.safety.clamp_pose(&measured);
            self.holding_measured = true;
        }
    }

    /// Reads the joints; `state_ok` says whether this tick has a fresh reading.
    fn read_state(&mut self) {
        self.state_ok = false;
        match self.robot.read_state() {
            Ok(r) if r.positions.len() == self.embodiment.dims() => {
                self.last_reading = Some(r);
                self.state_ok = true;
            }
            Ok(r) => {
                self.links.counters.incr("robot_error.state_length");
                self.event(
                    EventKind::BadMessage,
                    Severity::Error,
                    "state_length",
                    format!(
                        "robot reported {} joint positions, expected {}",
                        r.positions.len(),
                        self.embodiment.dims()
                    ),
                );
            }
            Err(e) => {
                self.links.counters.incr("robot_error.read_state");
                self.event(
                    EventKind::BadMessage,
                    Severity::Error,
                    "read_state",
                    format!("reading the joints failed: {e}"),
                );
            }
        }
    }

    /// Runs until `stop` is set.
    pub fn run(mut self) {
        if let Err(e) = crate::priority::set_realtime(self.settings.realtime_priority) {
            self.links.counters.incr("control_realtime_failed");
            tracing::warn!("control thread runs without real-time priority: {e}");
        }
        self.read_state();
        self.hold_measured();
        if self.settings.autostart {
            self.apply_control(ControlCommand::Start);
        }
        let start = Instant::now();
        let mut k: u64 = 0;
        let mut last_k: Option<u64> = None;
        let mut overruns = 0;
        while !self.links.stop.load(Ordering::Relaxed) {
            let scheduled = start + self.period.mul_f64(k as f64);
            let now = Instant::now();
            if scheduled > now {
                std::thread::sleep(scheduled - now);
            }
            let began = Instant::now();
            let late = began.saturating_duration_since(scheduled);
            if late >= self.period {
                // Skip the slots this tick overran; the next scheduled tick is in the future.
                let skip = (late.as_nanos() / self.period.as_nanos()) as u64;
                overruns += skip;
                self.links.counters.add("tick_overrun", skip);
                k += skip;
            }
            let steps = last_k.map_or(1, |l| k - l);
            last_k = Some(k);
            self.robot.advance(self.period * steps as u32);
            let late_us = late.as_secs_f64() * 1e6;
            self.lateness.push(late_us);
            self.tick_starts
                .push(began.duration_since(start).as_secs_f64());
            self.tick();
            let work_us = began.elapsed().as_secs_f64() * 1e6;
            {
                let mut report = self.links.report.lock().unwrap_or_else(|p| p.into_inner());
                report.ticks += 1;
                report.overruns = overruns;
                report.lateness.record(late_us);
                report.work_us.record(work_us);
            }
            k += 1;
        }
    }

    fn tick(&mut self) {
        self.ticks += 1;
        self.read_state();
        let now_ns = self.clock.now_ns();
        self.drain_inbound(now_ns);
        if !self.holding_measured {
            self.hold_measured();
        }
        if !self.holding_measured {
            self.links.counters.incr("tick_without_state");
            self.update_context(now_ns);
            return;
        }
        let measured = self.measured_command();
        // A tick without a fresh reading holds: chunk actions assume a known arm state.
        let (target, source, request_id) = if self.state_ok || self.mode == Mode::Estop {
            self.choose_target(now_ns)
        } else {
            (self.last_command.clone(), CommandSource::Hold, 0)
        };
        let latched = self.safety.apply(
            &target,
            &self.last_command,
            &measured,
            &mut self.out,
            &mut self.interventions,
        );
        let source = if latched {
            CommandSource::Estop
        } else {
            source
        };
        let clamped = !self.interventions.is_empty();
        self.report_interventions();
        if let Err(e) = self.robot.command(&self.out) {
            self.links.counters.incr("robot_error.command");
            self.event(
                EventKind::BadMessage,
                Severity::Error,
                "command",
                format!("commanding the joints failed: {e}"),
            );
        }
        self.last_command.clone_from(&self.out);
        if self.mode == Mode::Homing && self.at_home() {
            self.set_mode(Mode::Idle, "home reached");
        }
        self.publish_tick(source, request_id, clamped);
        self.update_context(now_ns);
        self.check_success();
        if self.ticks.is_multiple_of(self.settings.status_every_ticks) {
            self.publish_status(now_ns);
        }
    }

    fn drain_inbound(&mut self, now_ns: u64) {
        for _ in 0..MAX_INBOUND_PER_TICK {
            match self.links.inbound.try_recv() {
                Ok(Inbound::Control(c)) => match ControlCommand::try_from(c.command) {
                    Ok(cmd) => self.apply_control(cmd),
                    Err(_) => self.links.counters.incr("control_unknown"),
                },
                Ok(Inbound::Instruction(i)) => self.apply_instruction(i),
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        for _ in 0..MAX_INBOUND_PER_TICK {
            match self.links.chunks.try_recv() {
                Ok(d) => self.accept_chunk(d, now_ns),
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
    }

    fn set_mode(&mut self, mode: Mode, why: &str) {
        if mode != self.mode {
            let message = format!("{} -> {} ({why})", self.mode.name(), mode.name());
            self.mode = mode;
            self.links.counters.incr(&format!("mode.{}", mode.name()));
            let severity = if mode == Mode::Estop {
                Severity::Error
            } else {
                Severity::Info
            };
            self.event(EventKind::ModeChange, severity, mode.name(), message);
        }
    }

    fn apply_control(&mut self, cmd: ControlCommand) {
        let now_ns = self.clock.now_ns();
        let name = mode::command_name(cmd);
        match mode::transition(self.mode, cmd) {
            Ok((next, effect)) => {
                match effect {
                    Effect::NewEpisode => {
                        self.episode_id += 1;
                        if let Err(e) = self.backend.new_episode(self.episode_id) {
                            self.links.counters.incr("episode_reset_failed");
                            self.event(
                                EventKind::BadMessage,
                                Severity::Error,
                                "episode_reset",
                                format!("new episode: {e}"),
                            );
                        }
                        self.read_state();
                        self.hold_measured();
                        self.executor.start_episode(self.episode_id, now_ns);
                        self.executor.set_instruction(self.instruction_id);
                        self.task_success = false;
                    }
                    Effect::Resume => self.executor.feed_watchdog(now_ns),
                    Effect::Hold | Effect::Home => self.executor.clear(),
                    Effect::LatchEstop => {
                        self.executor.clear();
                        self.safety.latch_estop(format!("{name} command"));
                        self.links.counters.incr("estop");
                        self.links.events.emit(
                            EventKind::Estop,
                            Severity::Error,
                            "estop",
                            "",
                            "e-stop latched; reset to clear",
                        );
                    }
                    Effect::Reset => {
                        self.executor.clear();
                        self.safety.reset_estop();
                        // Continue from where the arm is, not from the pre-stop command.
                        self.hold_measured();
                    }
                }
                self.set_mode(next, name);
            }
            Err(refused) => {
                self.links.counters.incr(&format!("control_refused.{name}"));
                self.event(
                    EventKind::ModeChange,
                    Severity::Warning,
                    "refused",
                    refused.to_string(),
                );
            }
        }
    }

    fn apply_instruction(&mut self, i: Instruction) {
        if i.instruction_id == self.instruction_id
            && self.instruction.as_deref() == Some(i.text.as_str())
        {
            return;
        }
        self.instruction_id = i.instruction_id;
        self.executor.set_instruction(i.instruction_id);
        self.links.counters.incr("instructions");
        self.event(
            EventKind::Instruction,
            Severity::Info,
            "instruction",
            format!("instruction {}: {}", i.instruction_id, i.text),
        );
        self.instruction = Some(i.text);
    }

    fn accept_chunk(&mut self, d: Delivered, now_ns: u64) {
        self.chunks_handled += 1;
        let reject = |this: &mut Self, reason: &str, message: String| {
            this.links
                .counters
                .incr(&format!("chunk_rejected.{reason}"));
            this.event(EventKind::ChunkRejected, Severity::Warning, reason, message);
        };
        if self.mode != Mode::Running {
            return reject(
                self,
                "not_running",
                format!(
                    "chunk {} arrived while {}",
                    d.chunk.request_id,
                    self.mode.name()
                ),
            );
        }
        if let Err(e) = self.safety.check_chunk(&d.chunk) {
            return reject(
                self,
                e.reason(),
                format!("chunk {}: {e}", d.chunk.request_id),
            );
        }
        match self.executor.accept(&d.chunk, now_ns, &self.last_command) {
            Ok(a) => {
                self.links.counters.incr("chunk_accepted");
                self.links
                    .counters
                    .add("chunk_steps_dropped_late", a.dropped_past as u64);
                self.last_timings = d.chunk.timings;
                let mut chunk = d.chunk;
                chunk.header = Some(self.h_chunk.next());
                self.links.outbox.send(Outgoing::Chunk(chunk));
            }
            Err(e) => reject(
                self,
                e.reason(),
                format!("chunk {}: {e}", d.chunk.request_id),
            ),
        }
    }

    fn choose_target(&mut self, now_ns: u64) -> (Vec<f32>, CommandSource, u64) {
        match self.mode {
            Mode::Running => match self.executor.tick(now_ns) {
                Tick::Act {
                    values, request_id, ..
                } => (values, CommandSource::Chunk, request_id),
                Tick::Hold { reason, first } => {
                    match reason {
                        HoldReason::Starved => {
                            self.links.counters.incr("starved_ticks");
                            if first {
                                self.event(
                                    EventKind::Starvation,
                                    Severity::Warning,
                                    "starved",
                                    "action queue empty: holding",
                                );
                            }
                        }
                        HoldReason::Watchdog => {
                            if first {
                                self.links.counters.incr("watchdog");
                                let ms = self.executor.config().watchdog_ns / 1_000_000;
                                self.event(
                                    EventKind::Watchdog,
                                    Severity::Error,
                                    "watchdog",
                                    format!("no chunk for {ms} ms: holding"),
                                );
                            }
                        }
                    }
                    (self.last_command.clone(), CommandSource::Hold, 0)
                }
            },
            Mode::Homing => {
                let home = self.safety.home();
                let target = (0..home.len())
                    .map(|i| {
                        let step = self.safety.max_step(i) * self.settings.homing_speed;
                        let prev = self.last_command[i];
                        prev + (home[i] - prev).clamp(-step, step)
                    })
                    .collect();
                (target, CommandSource::Home, 0)
            }
            Mode::Estop => (self.measured_command(), CommandSource::Estop, 0),
            Mode::Idle | Mode::Paused | Mode::Stopped => {
                (self.last_command.clone(), CommandSource::Hold, 0)
            }
        }
    }

    fn at_home(&self) -> bool {
        let home = self.safety.home();
        self.last_command
            .iter()
            .zip(&home)
            .all(|(c, h)| (c - h).abs() <= 1e-4)
    }

    fn report_interventions(&mut self) {
        for iv in self.interventions.drain(..) {
            let reason = iv.kind.reason();
            self.links.counters.incr(&format!("safety.{reason}"));
            let joint = &self.embodiment.joints[iv.joint].name;
            self.links.events.emit(
                EventKind::SafetyClamp,
                Severity::Warning,
                reason,
                joint,
                format!(
                    "{joint}: {reason}: requested {}, sent {}",
                    iv.requested, iv.applied
                ),
            );
        }
    }

    fn publish_tick(&mut self, source: CommandSource, request_id: u64, clamped: bool) {
        let names = self.embodiment.joint_names();
        if let Some(r) = &self.last_reading {
            self.links.outbox.send(Outgoing::JointState(JointState {
                header: Some(self.h_state.next()),
                names: names.clone(),
                position: r.positions.clone(),
                velocity: if r.velocities.len() == names.len() {
                    r.velocities.clone()
                } else {
                    Vec::new()
                },
            }));
        }
        self.links.outbox.send(Outgoing::Command(JointCommand {
            header: Some(self.h_command.next()),
            names,
            position: self.out.clone(),
            source: source as i32,
            request_id,
            clamped,
        }));
    }

    fn update_context(&mut self, now_ns: u64) {
        let mut ctx = self.links.context.lock().unwrap_or_else(|p| p.into_inner());
        ctx.running = self.mode == Mode::Running && self.state_ok;
        ctx.queue_remaining = Duration::from_nanos(self.executor.remaining_ns(now_ns));
        if let Some(r) = &self.last_reading {
            ctx.state.clone_from(&r.positions);
            ctx.state_stamp_ns = r.stamp_ns;
        }
        ctx.instruction_id = self.instruction_id;
        ctx.instruction.clone_from(&self.instruction);
        ctx.episode_id = self.episode_id;
        ctx.chunks_handled = self.chunks_handled;
    }

    fn check_success(&mut self) {
        if self.mode != Mode::Running || self.task_success {
            return;
        }
        if self.backend.task_success() == Some(true) {
            self.task_success = true;
            self.links.counters.incr("task_success");
            self.event(
                EventKind::TaskSuccess,
                Severity::Info,
                "task_success",
                format!("episode {}: task succeeded", self.episode_id),
            );
        }
    }

    fn publish_status(&mut self, now_ns: u64) {
        let [p50, p99] = self.lateness.quantiles([0.5, 0.99]).unwrap_or([0.0; 2]);
        let loop_hz = match (
            self.tick_starts.len(),
            self.tick_starts.max(),
            self.tick_starts.quantiles([0.0]),
        ) {
            (n, Some(last), Some([first])) if n > 1 && last > first => {
                (n - 1) as f64 / (last - first)
            }
            _ => 0.0,
        };
        let c = self.executor.counters();
        let (rtt, req) = {
            let s = self
                .links
                .request_stats
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            (
                s.rtt_p50_p95(),
                (s.sent, s.failed, s.timed_out, s.last_service.clone()),
            )
        };
        let counters = &self.links.counters;
        let status = AgentStatus {
            header: Some(self.h_status.next()),
            mode: self.mode.to_wire() as i32,
            embodiment: self.embodiment.name.clone(),
            rate_hz: self.settings.rate_hz as f32,
            loop_hz: loop_hz as f32,
            jitter_p50_us: p50 as f32,
            jitter_p99_us: p99 as f32,
            jitter_max_us: self.lateness.max().unwrap_or(0.0) as f32,
            queue_depth: self.executor.depth() as u32,
            queue_seconds: self.executor.remaining_ns(now_ns) as f32 / 1e9,
            ticks: self.ticks,
            starved_ticks: c.starved_ticks,
            requests_sent: req.0,
            requests_failed: req.1,
            requests_timed_out: req.2,
            chunks_accepted: c.accepted,
            chunks_rejected: counters.sum_prefix("chunk_rejected."),
            safety_interventions: counters.sum_prefix("safety."),
            rtt_p50_ms: rtt.map_or(0.0, |r| r.0 as f32),
            rtt_p95_ms: rtt.map_or(0.0, |r| r.1 as f32),
            last_timings: self.last_timings,
            last_service_id: req.3,
            instruction: self.instruction.clone().unwrap_or_default(),
            instruction_id: self.instruction_id,
            episode_id: self.episode_id,
            estop_latched: self.safety.estop_latched(),
            counters: counters.snapshot(),
            task_success: self.task_success,
        };
        *self.links.status.lock().unwrap_or_else(|p| p.into_inner()) = status.clone();
        self.links.outbox.send(Outgoing::Status(status));
    }
}
