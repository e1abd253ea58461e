//! The control loop: one thread, one tick per period, on an absolute schedule.
//!
//! Each tick: advance the robot (simulated time), read the joints, take what arrived (Control,
//! Instruction, chunks), pick the action (executor, hold, home or e-stop by mode), run the
//! safety filter, command the joints, then hand joint_state / command / status / events to the
//! publisher queue and the new context to the requester. Nothing here waits on the network,
//! JPEG encoding, the policy or disk: every hand-off is a `try_send` or a short lock.
//! A tick that starts late by more than a period skips the missed slots (counted as overruns)
//! instead of bursting to catch up.

use crate::clock::{AgentClocks, WallJumps};
use crate::executor::{Blend, ChunkExecutor, HoldReason, Tick};
use crate::inbound::{InboundRx, Taken};
use crate::mode::{self, Effect, Mode};
use crate::publish::{LoopEvents, Outbox, Outgoing, TickRecord};
use crate::requester::{Delivered, RequestContext, RequestStats};
use crate::robot::{JointReading, Robot, TaskOutcome};
use crate::safety::{Intervention, SafetyFilter};
use crate::stats::{Counters, HoldRuns, LatenessHistogram};
use crate::status::{LoopSnapshot, StatusBuilder};
use schemas::embodiment::Embodiment;
use schemas::messages::{
    AgentStatus, CommandSource, ControlCommand, EventKind, HeaderSource, Instruction, Severity,
    StageTimings,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Timing of the loop over its whole run (for `robot-agent bench`).
#[derive(Debug, Clone, Default)]
pub struct LoopReport {
    pub ticks: u64,
    pub overruns: u64,
    /// Tick-start lateness against the schedule.
    pub lateness: LatenessHistogram,
    /// Time from tick start to the end of the tick's work, µs.
    pub work_us: LatenessHistogram,
    /// Ticks run but not in the histograms (a reader held the report for 256 ticks).
    pub unrecorded: u64,
    /// Runs of held ticks while running, for readers to take per window
    /// ([`HoldRuns::take_longest`]).
    pub holds: HoldRuns,
}

/// Tick timings not yet merged into the shared [`LoopReport`] because a reader held its lock.
#[derive(Debug)]
struct PendingTimings {
    /// (lateness, work) in µs.
    samples: [(f64, f64); 256],
    len: usize,
    /// Samples lost while the report stayed locked for 256 ticks.
    dropped: u64,
}

impl Default for PendingTimings {
    fn default() -> Self {
        PendingTimings {
            samples: [(0.0, 0.0); 256],
            len: 0,
            dropped: 0,
        }
    }
}

impl PendingTimings {
    fn push(&mut self, late_us: f64, work_us: f64) {
        match self.samples.get_mut(self.len) {
            Some(slot) => {
                *slot = (late_us, work_us);
                self.len += 1;
            }
            None => self.dropped += 1,
        }
    }

    fn merge_into(&mut self, report: &mut LoopReport) {
        for &(late_us, work_us) in &self.samples[..self.len] {
            report.ticks += 1;
            report.lateness.record(late_us);
            report.work_us.record(work_us);
        }
        report.unrecorded += std::mem::take(&mut self.dropped);
        self.len = 0;
    }
}

/// What the loop shares with the rest of the agent.
pub struct LoopLinks {
    /// E-stop latch, controls and instructions, each in its own lane.
    pub inbound: InboundRx,
    pub chunks: Receiver<Delivered>,
    pub outbox: Outbox,
    pub events: LoopEvents,
    pub counters: Arc<Counters>,
    pub context: Arc<Mutex<RequestContext>>,
    pub request_stats: Arc<Mutex<RequestStats>>,
    /// AgentStatus messages the publisher has sent, back for reuse.
    pub status_returns: Receiver<AgentStatus>,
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
    /// Expert mode: while running, each tick's target is the robot's scripted expert command
    /// ([`Robot::expert_command`]) instead of the chunk queue's.
    pub expert: bool,
}

/// Inbound messages handled per tick at most, so a flood cannot stretch a tick.
const MAX_INBOUND_PER_TICK: usize = 16;

/// A change of the wall-minus-monotonic offset beyond this between two status periods is a
/// step, not NTP slew (at most 0.5 ms per second).
const WALL_STEP: Duration = Duration::from_millis(100);

/// What the loop knows of the joints: the latest reading and the last command.
struct Joints {
    last_reading: Option<JointReading>,
    /// The buffers the next reading is read into (the previous kept reading's, reused).
    scratch_reading: JointReading,
    /// Whether this tick's joint reading succeeded.
    state_ok: bool,
    /// The last command sent (before the first, the measured pose to hold; empty until a
    /// valid reading arrived): the reference for every velocity clamp.
    last_command: Vec<f32>,
    /// Whether `last_command` has been set from a measured pose (never command before).
    holding_measured: bool,
    /// Where holds aim after a start or reset: the measured pose, reached from the last
    /// command through the velocity clamp (never by moving the reference). `None`: hold the
    /// last command. Cleared by the first chunk action.
    hold_target: Option<Vec<f32>>,
}

/// The episode the loop is in and the instruction it follows.
struct Episode {
    id: u64,
    instruction_id: u64,
    instruction: Option<String>,
    task_success: bool,
    /// The first decided outcome of this episode and instruction (Running until then).
    outcome: Option<TaskOutcome>,
}

/// The safety filter's output for the current tick, in buffers reused from tick to tick.
struct Filtered {
    /// The measured pose in command units, this tick.
    measured: Vec<f32>,
    /// What the tick asks for, before the filter.
    target: Vec<f32>,
    command: Vec<f32>,
    interventions: Vec<Intervention>,
}

/// Header sources of the messages the loop publishes (AgentStatus has its own, in
/// [`StatusBuilder`]; joint state and commands get theirs on the publisher thread).
struct Headers {
    /// Accepted chunks are republished under the agent's own header (its clock, its sequence),
    /// so a recording measures their round trip on one clock.
    chunk: HeaderSource,
}

/// The loop's state; [`ControlLoop::run`] drives it on the calling thread.
pub struct ControlLoop {
    robot: Arc<dyn Robot>,
    embodiment: Embodiment,
    executor: ChunkExecutor,
    safety: SafetyFilter,
    clocks: AgentClocks,
    wall_jumps: WallJumps,
    settings: LoopSettings,
    links: LoopLinks,
    period: Duration,
    mode: Mode,
    joints: Joints,
    episode: Episode,
    filtered: Filtered,
    ticks: u64,
    chunks_handled: u64,
    last_timings: Option<StageTimings>,
    headers: Headers,
    /// Reused every tick: what the publisher turns into joint_state and command.
    tick_record: TickRecord,
    status: StatusBuilder,
    /// Hold runs not yet merged into the shared [`LoopReport`].
    holds: HoldRuns,
}

impl ControlLoop {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        robot: Arc<dyn Robot>,
        embodiment: Embodiment,
        executor: ChunkExecutor,
        safety: SafetyFilter,
        clocks: AgentClocks,
        settings: LoopSettings,
        links: LoopLinks,
    ) -> Self {
        let period = Duration::from_secs_f64(1.0 / settings.rate_hz);
        let id = settings.robot_id.clone();
        let joints = embodiment.joints.len();
        ControlLoop {
            robot,
            joints: Joints {
                last_reading: None,
                scratch_reading: JointReading::default(),
                state_ok: false,
                last_command: Vec::new(),
                holding_measured: false,
                hold_target: None,
            },
            episode: Episode {
                id: 0,
                instruction_id: 0,
                instruction: settings.instruction.clone(),
                task_success: false,
                outcome: None,
            },
            filtered: Filtered {
                measured: Vec::new(),
                target: Vec::new(),
                command: Vec::new(),
                interventions: Vec::new(),
            },
            embodiment,
            executor,
            safety,
            clocks,
            wall_jumps: WallJumps::new(WALL_STEP),
            links,
            period,
            mode: Mode::Idle,
            ticks: 0,
            chunks_handled: 0,
            last_timings: None,
            headers: Headers {
                chunk: HeaderSource::new(id.clone()),
            },
            tick_record: TickRecord::new(joints),
            status: StatusBuilder::new(id),
            holds: HoldRuns::default(),
            settings,
        }
    }

    fn event(
        &mut self,
        kind: EventKind,
        severity: Severity,
        reason: &str,
        message: impl FnOnce() -> String,
    ) {
        self.links.events.emit(kind, severity, reason, "", message);
    }

    /// Measured joints in command units (the e-stop hold and the start-up hold).
    fn measured_command(&self) -> Vec<f32> {
        let mut out = Vec::new();
        self.measured_command_into(&mut out);
        out
    }

    /// [`Self::measured_command`] into a reused buffer.
    fn measured_command_into(&self, out: &mut Vec<f32>) {
        out.clear();
        match &self.joints.last_reading {
            Some(r) => out.extend(
                self.embodiment
                    .joints
                    .iter()
                    .zip(&r.positions)
                    .map(|(j, &p)| j.state_to_command(p)),
            ),
            None => out.extend_from_slice(&self.joints.last_command),
        }
    }

    /// Holds where the arm is now. Before the first command that pose becomes the reference
    /// for every later velocity clamp; after it, holds move there through the clamp. Without
    /// a valid reading there is nothing safe to hold: the loop does not command at all until
    /// the first one arrives.
    fn hold_measured(&mut self) {
        if self.joints.last_reading.is_some() {
            // Readings are checked before they are kept, so the pose is finite.
            if let Some(pose) = self.safety.clamp_pose(&self.measured_command()) {
                if !self.joints.holding_measured {
                    self.joints.last_command.clone_from(&pose);
                    self.joints.holding_measured = true;
                }
                self.joints.hold_target = Some(pose);
            }
        }
    }

    /// What a hold commands (before the safety filter's clamps), into `out`.
    fn hold_pose_into(&self, out: &mut Vec<f32>) {
        out.clear();
        out.extend_from_slice(
            self.joints
                .hold_target
                .as_deref()
                .unwrap_or(&self.joints.last_command),
        );
    }

    /// Reads the joints; `state_ok` says whether this tick has a fresh, valid reading.
    ///
    /// A reading of the wrong length, with a non-finite value or outside a joint's range (by
    /// more than the embodiment's `reading_tolerance`) is a fault: it is counted, reported and
    /// never kept, so every hold and e-stop stays on the last valid reading.
    fn read_state(&mut self) {
        self.joints.state_ok = false;
        let mut r = std::mem::take(&mut self.joints.scratch_reading);
        let read = self.robot.read_state_into(&mut r);
        // Whatever happens, one of the two readings' buffers goes back to be reused.
        match read {
            Ok(()) => match self.embodiment.check_reading(&r.positions) {
                Ok(()) => {
                    let previous = self.joints.last_reading.replace(r);
                    self.joints.scratch_reading = previous.unwrap_or_default();
                    self.joints.state_ok = true;
                }
                Err(e) => {
                    let reason = e.reason();
                    self.links.counters.incr(match reason {
                        "wrong_length" => "joint_fault.wrong_length",
                        "non_finite" => "joint_fault.non_finite",
                        _ => "joint_fault.out_of_range",
                    });
                    self.links.events.emit(
                        EventKind::JointFault,
                        Severity::Error,
                        reason,
                        e.joint(),
                        || format!("joint reading refused, holding the last command: {e}"),
                    );
                    self.joints.scratch_reading = r;
                }
            },
            Err(e) => {
                self.joints.scratch_reading = r;
                self.links.counters.incr("robot_error.read_state");
                self.event(EventKind::BadMessage, Severity::Error, "read_state", || {
                    format!("reading the joints failed: {e}")
                });
            }
        }
    }

    /// Runs until `stop` is set.
    pub fn run(mut self) {
        match crate::priority::set_realtime(self.settings.realtime_priority) {
            Err(e) => {
                // Loud: the loop's jitter bounds assume SCHED_FIFO (AgentStatus counts it too).
                self.links.counters.incr("control_realtime_failed");
                tracing::error!(
                    "SCHED_FIFO priority {} refused, the control thread runs without real-time \
                     priority: {e} (grant CAP_SYS_NICE or LimitRTPRIO, or set \
                     control.realtime_priority = 0 to ask for none)",
                    self.settings.realtime_priority
                );
            }
            Ok(()) if self.settings.realtime_priority > 0 => {
                if let Err(e) = crate::priority::lock_memory() {
                    self.links.counters.incr("control_mlockall_failed");
                    tracing::error!("mlockall refused, ticks may wait on page faults: {e}");
                }
            }
            Ok(()) => {}
        }
        self.read_state();
        self.hold_measured();
        if let Some(text) = self.settings.instruction.clone() {
            self.tell_robot(&text);
        }
        if self.settings.autostart {
            self.apply_control(ControlCommand::Start);
        }
        let start = Instant::now();
        let mut k: u64 = 0;
        let mut last_k: Option<u64> = None;
        let mut overruns = 0;
        let mut pending = PendingTimings::default();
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
            self.status
                .record_tick(late_us, began.duration_since(start).as_secs_f64());
            // Lateness behind the slot now being run (the skipped ones are gone).
            let slot = start + self.period.mul_f64(k as f64);
            self.tick(began.saturating_duration_since(slot));
            let work_us = began.elapsed().as_secs_f64() * 1e6;
            pending.push(late_us, work_us);
            // Never wait for a reader of the report: merge when its lock is free.
            if let Ok(mut report) = self.links.report.try_lock() {
                report.overruns = overruns;
                pending.merge_into(&mut report);
                self.holds.merge_into(&mut report.holds);
            }
            k += 1;
        }
    }

    /// One control tick, `late` after its slot in the schedule.
    fn tick(&mut self, late: Duration) {
        // The chunk step this tick plays is its slot's, whatever delays the tick: a tick that
        // runs late (or waits on a slow reading) plays its own step, not the next one, which
        // the next punctual tick would then find taken and hold as if starved. Slots the loop
        // skipped after an overrun are skipped steps.
        let slot_ns = self
            .clocks
            .timeline
            .now_ns()
            .saturating_sub(late.as_nanos() as u64);
        self.ticks += 1;
        // Controls first: a pending e-stop latches before anything else happens this tick.
        self.drain_controls();
        self.read_state();
        let now_ns = self.clocks.timeline.now_ns();
        // Chunks are merged as of the slot too, so the step this tick plays is still queued.
        self.drain_inbound(slot_ns);
        if !self.joints.holding_measured {
            self.hold_measured();
        }
        if !self.joints.holding_measured {
            self.links.counters.incr("tick_without_state");
            self.update_context(now_ns);
            return;
        }
        // The tick's buffers, taken out of `self` while it is borrowed and put back below.
        let mut measured = std::mem::take(&mut self.filtered.measured);
        self.measured_command_into(&mut measured);
        let mut target = std::mem::take(&mut self.filtered.target);
        // A tick without a fresh reading holds: chunk actions assume a known arm state.
        let (source, request_id) = if self.joints.state_ok || self.mode == Mode::Estop {
            self.choose_target(slot_ns, &measured, &mut target)
        } else {
            self.hold_pose_into(&mut target);
            (CommandSource::Hold, 0)
        };
        let applied = self.safety.apply(
            &target,
            &self.joints.last_command,
            &measured,
            &mut self.filtered.command,
            &mut self.filtered.interventions,
        );
        self.filtered.measured = measured;
        self.filtered.target = target;
        let latched = match applied {
            Ok(latched) => latched,
            Err(e) => {
                // Unreachable while `holding_measured` keeps a finite last command; if it is
                // ever reached, not commanding is the only safe output.
                self.links.counters.incr("safety.no_reference");
                self.event(
                    EventKind::SafetyClamp,
                    Severity::Error,
                    "no_reference",
                    || e.to_string(),
                );
                return;
            }
        };
        let source = if latched {
            CommandSource::Estop
        } else {
            source
        };
        self.holds.record(
            self.mode == Mode::Running && source == CommandSource::Hold,
            slot_ns,
            self.period.as_nanos() as u64,
        );
        let clamped = !self.filtered.interventions.is_empty();
        self.report_interventions();
        if let Err(e) = self.robot.command(&self.filtered.command) {
            self.links.counters.incr("robot_error.command");
            self.event(EventKind::BadMessage, Severity::Error, "command", || {
                format!("commanding the joints failed: {e}")
            });
        }
        self.joints.last_command.clone_from(&self.filtered.command);
        if self.mode == Mode::Homing && self.at_home() {
            self.set_mode(Mode::Idle, "home reached");
        }
        self.publish_tick(source, request_id, clamped);
        self.update_context(now_ns);
        self.check_outcome();
        if self.ticks.is_multiple_of(self.settings.status_every_ticks) {
            self.check_wall_clock(now_ns);
            self.publish_status(now_ns);
        }
    }

    /// Reports a step of the wall clock (NTP, an operator's `date -s`). The loop is unaffected,
    /// it runs on the monotonic timeline; what changes is how remote stamps are judged.
    fn check_wall_clock(&mut self, now_ns: u64) {
        let Some(step_ns) = self.wall_jumps.check(now_ns, self.clocks.wall.now_ns()) else {
            return;
        };
        self.links.counters.incr("clock.wall_step");
        self.event(EventKind::ClockStep, Severity::Warning, "wall_step", || {
            format!(
                "the wall clock stepped {:+.3} s; due times and the watchdog run on the \
                 monotonic clock and are unaffected, remote stamps are now judged by the new \
                 wall time",
                step_ns as f64 / 1e9
            )
        });
    }

    /// Applies the pending e-stop and queued controls in arrival order; a pending e-stop is
    /// always the first thing a tick takes.
    fn drain_controls(&mut self) {
        let mut budget = MAX_INBOUND_PER_TICK;
        while let Some(taken) = self.links.inbound.next_control() {
            match taken {
                Taken::Estop => self.apply_control(ControlCommand::Estop),
                Taken::Control(cmd) => self.apply_control(cmd),
                Taken::Superseded(cmd) => {
                    self.links.counters.incr("control_superseded");
                    self.event(
                        EventKind::CommandRefused,
                        Severity::Warning,
                        "superseded",
                        || {
                            format!(
                                "{} arrived before an e-stop: not applied",
                                mode::command_name(cmd)
                            )
                        },
                    );
                }
            }
            budget -= 1;
            if budget == 0 {
                break;
            }
        }
    }

    fn drain_inbound(&mut self, now_ns: u64) {
        for _ in 0..MAX_INBOUND_PER_TICK {
            match self.links.inbound.next_instruction() {
                Some(i) => self.apply_instruction(i),
                None => break,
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
            self.links.counters.incr(mode.counter());
            let severity = if mode == Mode::Estop {
                Severity::Error
            } else {
                Severity::Info
            };
            self.event(EventKind::ModeChange, severity, mode.name(), || message);
        }
    }

    fn apply_control(&mut self, cmd: ControlCommand) {
        let now_ns = self.clocks.timeline.now_ns();
        let name = mode::command_name(cmd);
        match mode::transition(self.mode, cmd) {
            Ok((next, effect)) => {
                match effect {
                    Effect::NewEpisode => {
                        self.episode.id += 1;
                        if let Err(e) = self.robot.new_episode(self.episode.id) {
                            self.links.counters.incr("episode_reset_failed");
                            self.event(
                                EventKind::BadMessage,
                                Severity::Error,
                                "episode_reset",
                                || format!("new episode: {e}"),
                            );
                        }
                        self.read_state();
                        self.hold_measured();
                        self.executor.start_episode(self.episode.id, now_ns);
                        self.executor.set_instruction(self.episode.instruction_id);
                        self.episode.task_success = false;
                        self.episode.outcome = None;
                    }
                    Effect::Resume => self.executor.feed_watchdog(now_ns),
                    Effect::Hold | Effect::Home => {
                        self.executor.clear();
                        self.joints.hold_target = None;
                    }
                    Effect::LatchEstop => {
                        self.executor.clear();
                        self.safety.latch_estop(format!("{name} command"));
                        self.links.counters.incr("estop");
                        self.links.events.emit(
                            EventKind::Estop,
                            Severity::Error,
                            "estop",
                            "",
                            || "e-stop latched; reset to clear".into(),
                        );
                    }
                    Effect::Reset => {
                        self.executor.clear();
                        self.safety.reset_estop();
                        // Continue toward where the arm is, not from the pre-stop command.
                        self.hold_measured();
                    }
                }
                self.set_mode(next, name);
            }
            Err(refused) => {
                self.links.counters.incr(&format!("control_refused.{name}"));
                self.event(EventKind::ModeChange, Severity::Warning, "refused", || {
                    refused.to_string()
                });
            }
        }
    }

    fn apply_instruction(&mut self, i: Instruction) {
        if i.instruction_id == self.episode.instruction_id
            && self.episode.instruction.as_deref() == Some(i.text.as_str())
        {
            return;
        }
        self.episode.instruction_id = i.instruction_id;
        self.executor.set_instruction(i.instruction_id);
        self.links.counters.incr("instructions");
        self.event(
            EventKind::Instruction,
            Severity::Info,
            "instruction",
            || format!("instruction {}: {}", i.instruction_id, i.text),
        );
        self.tell_robot(&i.text);
        self.episode.instruction = Some(i.text);
    }

    /// Passes an accepted instruction to the robot, so a simulator scores its goal; a new goal
    /// starts a fresh judgement. Text the robot cannot score keeps its goal and is reported.
    fn tell_robot(&mut self, text: &str) {
        match self.robot.set_instruction(text) {
            Ok(()) => {
                self.episode.task_success = false;
                self.episode.outcome = None;
            }
            Err(e) => {
                self.links.counters.incr("instruction_unscored");
                self.event(
                    EventKind::Instruction,
                    Severity::Warning,
                    "instruction_unscored",
                    || format!("the robot keeps its current goal: {e}"),
                );
            }
        }
    }

    fn accept_chunk(&mut self, d: Delivered, now_ns: u64) {
        self.chunks_handled += 1;
        let reject = |this: &mut Self, reason: &str, message: String| {
            this.links
                .counters
                .incr(&format!("chunk_rejected.{reason}"));
            this.event(EventKind::ChunkRejected, Severity::Warning, reason, || {
                message
            });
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
        match self
            .executor
            .accept(&d.chunk, now_ns, &self.joints.last_command)
        {
            Ok(a) => {
                self.links.counters.incr("chunk_accepted");
                self.links
                    .counters
                    .add("chunk_steps_dropped_late", a.dropped_past as u64);
                self.last_timings = d.chunk.timings;
                let mut chunk = d.chunk;
                // The service's header becomes the agent's, in the same buffers.
                self.headers
                    .chunk
                    .fill(chunk.header.get_or_insert_with(Default::default));
                self.links.outbox.send(Outgoing::Chunk(chunk));
            }
            Err(e) => reject(
                self,
                e.reason(),
                format!("chunk {}: {e}", d.chunk.request_id),
            ),
        }
    }

    /// This tick's target into `target` (reused), and where it comes from; `slot_ns` is the
    /// tick's slot in the schedule, on the agent's timeline.
    fn choose_target(
        &mut self,
        slot_ns: u64,
        measured: &[f32],
        target: &mut Vec<f32>,
    ) -> (CommandSource, u64) {
        match self.mode {
            Mode::Running if self.settings.expert => match self.robot.expert_command() {
                Some(values) => {
                    *target = values;
                    (CommandSource::Expert, 0)
                }
                None => {
                    self.links.counters.incr("expert_unavailable");
                    target.clone_from(&self.joints.last_command);
                    (CommandSource::Hold, 0)
                }
            },
            Mode::Running => match self.executor.tick(slot_ns) {
                Tick::Act {
                    values, request_id, ..
                } => {
                    self.joints.hold_target = None;
                    target.clone_from(&values);
                    self.executor.recycle(values);
                    (CommandSource::Chunk, request_id)
                }
                Tick::Hold { reason, first } => {
                    match reason {
                        HoldReason::Starved => {
                            self.links.counters.incr("starved_ticks");
                            if first {
                                self.event(
                                    EventKind::Starvation,
                                    Severity::Warning,
                                    "starved",
                                    || "action queue empty: holding".into(),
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
                                    || format!("no chunk for {ms} ms: holding"),
                                );
                            }
                        }
                    }
                    self.hold_pose_into(target);
                    (CommandSource::Hold, 0)
                }
            },
            Mode::Homing => {
                target.clear();
                target.extend(self.safety.homes().enumerate().map(|(i, home)| {
                    let step = self.safety.max_step(i) * self.settings.homing_speed;
                    let prev = self.joints.last_command[i];
                    prev + (home - prev).clamp(-step, step)
                }));
                (CommandSource::Home, 0)
            }
            Mode::Estop => {
                target.clear();
                target.extend_from_slice(measured);
                (CommandSource::Estop, 0)
            }
            Mode::Idle | Mode::Paused | Mode::Stopped => {
                self.hold_pose_into(target);
                (CommandSource::Hold, 0)
            }
        }
    }

    fn at_home(&self) -> bool {
        let home = self.safety.home();
        self.joints
            .last_command
            .iter()
            .zip(&home)
            .all(|(c, h)| (c - h).abs() <= 1e-4)
    }

    fn report_interventions(&mut self) {
        for iv in self.filtered.interventions.drain(..) {
            let reason = iv.kind.reason();
            self.links.counters.incr(iv.kind.counter());
            let joint = &self.embodiment.joints[iv.joint].name;
            self.links.events.emit(
                EventKind::SafetyClamp,
                Severity::Warning,
                reason,
                joint,
                || {
                    format!(
                        "{joint}: {reason}: requested {}, sent {}",
                        iv.requested, iv.applied
                    )
                },
            );
        }
    }

    fn publish_tick(&mut self, source: CommandSource, request_id: u64, clamped: bool) {
        let t = &mut self.tick_record;
        let n = t.joints;
        t.stamp_ns = schemas::time::now_ns();
        t.has_state = false;
        t.has_velocity = false;
        if let Some(r) = &self.joints.last_reading {
            if r.positions.len() == n {
                t.position[..n].copy_from_slice(&r.positions);
                t.has_state = true;
                if r.velocities.len() == n {
                    t.velocity[..n].copy_from_slice(&r.velocities);
                    t.has_velocity = true;
                }
            }
        }
        let command = &self.filtered.command;
        t.command[..n.min(command.len())].copy_from_slice(&command[..n.min(command.len())]);
        t.source = source;
        t.request_id = request_id;
        t.clamped = clamped;
        self.links.outbox.send(Outgoing::Tick(*t));
    }

    /// Hands the requester what it needs for the next request. It never waits: if the
    /// requester is copying the context right now, this tick skips and the next one updates.
    fn update_context(&mut self, now_ns: u64) {
        let Ok(mut ctx) = self.links.context.try_lock() else {
            self.links.counters.incr("context_busy");
            return;
        };
        ctx.running = self.mode == Mode::Running && self.joints.state_ok;
        ctx.queue_remaining = Duration::from_nanos(self.executor.remaining_ns(now_ns));
        if let Some(r) = &self.joints.last_reading {
            ctx.state.clone_from(&r.positions);
            ctx.state_stamp_ns = r.stamp_ns;
        }
        if self.executor.config().blend == Blend::Rtc {
            ctx.prefix_steps = self
                .executor
                .prefix_into(ctx.state_stamp_ns, &mut ctx.prefix);
        }
        ctx.instruction_id = self.episode.instruction_id;
        ctx.instruction.clone_from(&self.episode.instruction);
        ctx.episode_id = self.episode.id;
        ctx.chunks_handled = self.chunks_handled;
    }

    /// Reports the episode's first decided outcome once: success, or the failure (wrong arm,
    /// wrong cube) a policy caused.
    fn check_outcome(&mut self) {
        if self.mode != Mode::Running || self.episode.outcome.is_some_and(TaskOutcome::is_decided) {
            return;
        }
        let Some(outcome) = self.robot.task_outcome() else {
            return;
        };
        self.episode.outcome = Some(outcome);
        match outcome {
            TaskOutcome::Running => {}
            TaskOutcome::Success => {
                self.episode.task_success = true;
                self.links.counters.incr("task_success");
                let episode = self.episode.id;
                self.event(
                    EventKind::TaskSuccess,
                    Severity::Info,
                    "task_success",
                    || format!("episode {episode}: task succeeded"),
                );
            }
            TaskOutcome::WrongArm | TaskOutcome::WrongCube => {
                self.links
                    .counters
                    .incr(&format!("task_failure.{}", outcome.name()));
                let episode = self.episode.id;
                self.event(
                    EventKind::TaskFailure,
                    Severity::Warning,
                    outcome.name(),
                    || format!("episode {episode}: task failed ({outcome})"),
                );
            }
        }
    }

    fn publish_status(&mut self, now_ns: u64) {
        let snapshot = LoopSnapshot {
            mode: self.mode,
            embodiment: &self.embodiment.name,
            rate_hz: self.settings.rate_hz,
            ticks: self.ticks,
            executor: &self.executor,
            now_ns,
            last_timings: self.last_timings,
            instruction: self.episode.instruction.as_deref(),
            instruction_id: self.episode.instruction_id,
            episode_id: self.episode.id,
            estop_latched: self.safety.estop_latched(),
            task_success: self.episode.task_success,
            outcome: self.episode.outcome,
        };
        // A message the publisher is done with, rebuilt in place.
        let mut status = self.links.status_returns.try_recv().unwrap_or_default();
        self.status.build_into(
            &mut status,
            snapshot,
            &self.links.request_stats,
            &self.links.counters,
        );
        self.links.outbox.send(Outgoing::Status(status));
    }
}
