//! The whole agent on its own threads: [`Agent::start`] opens the Zenoh session and starts the
//! control loop, the camera threads, the requester and the publisher; the returned
//! [`AgentHandle`] stops them all (on [`AgentHandle::stop`] or drop). The binary is a thin
//! wrapper around this, and an in-process demo can run several agents side by side.

use crate::backend::{self, BackendError};
use crate::camera::{CameraThread, FrameStore};
use crate::clock::{AgentClocks, Clock};
use crate::config::{AgentConfig, BackendConfig, ConfigError, Validated};
use crate::control::{ControlLoop, LoopLinks, LoopReport, LoopSettings};
use crate::executor::{Blend, ChunkExecutor};
use crate::inbound::{self, Admission, InboundTx, Undelivered};
use crate::publish::{EventSink, LoopEvents, Outbox, Publisher, StatusShare, MAX_JOINTS};
use crate::requester::{self, RequestContext, RequestStats, RequesterLinks, RequesterSettings};
use crate::robot::Robot;
use crate::stats::Counters;
use schemas::codec::{self, WireMessage};
use schemas::keys;
use schemas::messages::{
    AgentStatus, Control, ControlCommand, Counter, EventKind, Instruction, Severity,
};
use schemas::transport::ZenohError;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use zenoh::Wait;

/// Why the agent could not start.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Backend(#[from] BackendError),
    #[error("the robot's embodiment ({robot}) does not match the config's ({config})")]
    EmbodimentMismatch { robot: String, config: String },
    #[error("embodiment {name} has {joints} joints; the agent handles at most {max}")]
    TooManyJoints {
        name: String,
        joints: usize,
        max: usize,
    },
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error(transparent)]
    Key(#[from] keys::KeyError),
    #[error("cannot start the {name} thread: {message}")]
    Thread { name: String, message: String },
}

/// Entry points.
pub struct Agent;

impl Agent {
    /// Validates `config`, builds the robot its `[backend]` names and starts everything.
    pub fn start(config: AgentConfig) -> Result<AgentHandle, AgentError> {
        let v = config.validate()?;
        let robot = backend::robot_from_config(&config, &v.embodiment)?;
        Self::start_validated(config, v, robot, AgentClocks::default())
    }

    /// Starts the agent on a given robot (a hardware driver, a prepared simulator).
    pub fn start_with_robot(
        config: AgentConfig,
        robot: Arc<dyn Robot>,
    ) -> Result<AgentHandle, AgentError> {
        Self::start_with_clocks(config, robot, AgentClocks::default())
    }

    /// As [`Agent::start_with_robot`], with the clocks: the timeline the executor compares due
    /// times against (it must agree with the robot's joint-reading stamps) and the wall clock
    /// remote stamps are judged by.
    pub fn start_with_clocks(
        config: AgentConfig,
        robot: Arc<dyn Robot>,
        clocks: AgentClocks,
    ) -> Result<AgentHandle, AgentError> {
        let v = config.validate()?;
        Self::start_validated(config, v, robot, clocks)
    }

    /// Starts everything from a config `v` was validated from.
    fn start_validated(
        config: AgentConfig,
        v: Validated,
        robot: Arc<dyn Robot>,
        clocks: AgentClocks,
    ) -> Result<AgentHandle, AgentError> {
        if robot.embodiment().joint_names() != v.embodiment.joint_names()
            || robot.embodiment().cameras != v.embodiment.cameras
        {
            return Err(AgentError::EmbodimentMismatch {
                robot: robot.embodiment().name.clone(),
                config: v.embodiment.name.clone(),
            });
        }
        if v.embodiment.joints.len() > MAX_JOINTS {
            return Err(AgentError::TooManyJoints {
                name: v.embodiment.name.clone(),
                joints: v.embodiment.joints.len(),
                max: MAX_JOINTS,
            });
        }
        let robot_id = config.robot_id.clone();
        let session = zenoh::open(config.zenoh_config()?)
            .wait()
            .map_err(ZenohError::doing("opening the session"))?;
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(Counters::new());
        let (outbox, out_rx) = Outbox::new(config.control.publish_queue, counters.clone());
        let events = Arc::new(EventSink::new(outbox.clone(), &robot_id));
        let mut handle = AgentHandle {
            stop: stop.clone(),
            threads: Vec::new(),
            publisher: None,
            subscribers: Vec::new(),
            token: Arc::new(Mutex::new(None)),
            failure: Arc::new(Mutex::new(None)),
            session: Some(session.clone()),
            status: Arc::new(Mutex::new(AgentStatus::default())),
            report: Arc::new(Mutex::new(LoopReport::default())),
            counters: counters.clone(),
            inbound: None,
            robot_id: robot_id.clone(),
        };
        // Two AgentStatus messages circulate between the loop and the publisher.
        let (status_returns_tx, status_returns) = std::sync::mpsc::sync_channel(2);
        handle.publisher = Some(
            Publisher::spawn(
                &session,
                &robot_id,
                v.embodiment.joint_names(),
                out_rx,
                counters.clone(),
                StatusShare {
                    latest: handle.status.clone(),
                    returns: status_returns_tx,
                },
                stop.clone(),
            )
            .map_err(ZenohError::doing("declaring publishers"))?,
        );
        let alive = keys::robot_alive(&robot_id)?;
        *lock(&handle.token) = Some(
            session
                .liveliness()
                .declare_token(alive)
                .wait()
                .map_err(ZenohError::doing("liveliness token"))?,
        );

        let frames = Arc::new(FrameStore::new(&v.embodiment.cameras));
        for (index, name) in v.embodiment.cameras.iter().enumerate() {
            let cam = CameraThread {
                index,
                name: name.clone(),
                period: v.camera_period,
                nice: config.cameras.nice,
                robot: robot.clone(),
                frames: frames.clone(),
                counters: counters.clone(),
                events: events.clone(),
                stop: stop.clone(),
                robot_id: robot_id.clone(),
            };
            handle.threads.push(
                cam.spawn(&session)
                    .map_err(ZenohError::doing(format!("camera {name}")))?,
            );
        }

        let (inbound_tx, inbound_rx) = inbound::channel(64);
        handle.inbound = Some(inbound_tx.clone());
        let max_age_ns = config.control.max_command_age_ms.saturating_mul(1_000_000);
        let lane = Lane {
            counters: counters.clone(),
            events: events.clone(),
            max_age_ns,
            wall: clocks.wall.clone(),
        };
        let tx = inbound_tx.clone();
        handle.subscribers.push(lane.subscribe::<Control>(
            &session,
            keys::control(&robot_id),
            "control",
            // An e-stop is never refused: latching is always safe.
            |c| c.command == ControlCommand::Estop as i32,
            move |c: Control| match ControlCommand::try_from(c.command) {
                Ok(cmd) => tx.control(cmd).map_err(Some),
                Err(_) => Err(None),
            },
        )?);
        let tx = inbound_tx;
        handle.subscribers.push(lane.subscribe::<Instruction>(
            &session,
            keys::instruction(&robot_id),
            "instruction",
            |_| false,
            move |i| tx.instruction(i).map_err(Some),
        )?);

        let context = Arc::new(Mutex::new(RequestContext::default()));
        let request_stats = Arc::new(Mutex::new(RequestStats::default()));
        let (chunk_tx, chunk_rx) = mpsc::sync_channel(4);
        let selector = match &v.service {
            Some(s) => keys::policy_infer(s)?,
            None => keys::ANY_POLICY_INFER.to_string(),
        };
        let r = &config.requester;
        let settings = RequesterSettings {
            robot_id: robot_id.clone(),
            embodiment: v.embodiment.name.clone(),
            control_hz: v.rate_hz as f32,
            selector,
            timeout: v.request_timeout,
            max_chunk_age: std::time::Duration::from_nanos(v.executor.max_chunk_age_ns),
            margin: v.request_margin,
            initial_rtt: v.initial_rtt,
            cold_start_replies: r.cold_start_replies,
            max_chunk_steps: r.max_chunk_steps,
            max_in_flight: r.max_in_flight,
            retry_backoff: v.retry_backoff,
            noise_seed: r.noise_seed,
            prefix: (v.executor.blend == Blend::Rtc).then(|| Arc::new(v.embodiment.clone())),
        };
        let links = RequesterLinks {
            context: context.clone(),
            stats: request_stats.clone(),
            frames,
            deliver: chunk_tx,
            counters: counters.clone(),
            events: events.clone(),
            outbox: outbox.clone(),
            stop: stop.clone(),
        };
        // Expert mode never asks a policy: its commands come from the robot itself.
        let BackendConfig::Sim(sim) = &config.backend;
        let expert = sim.expert;
        if !expert {
            handle
                .threads
                .push(
                    requester::spawn(session.clone(), settings, links).map_err(|e| {
                        AgentError::Thread {
                            name: "requester".into(),
                            message: e.to_string(),
                        }
                    })?,
                );
        }

        let instruction = config
            .instruction
            .clone()
            .or_else(|| robot.default_instruction());
        let control = ControlLoop::new(
            robot,
            v.embodiment.clone(),
            ChunkExecutor::new(v.executor.clone()),
            v.safety.clone(),
            clocks,
            LoopSettings {
                robot_id: robot_id.clone(),
                rate_hz: v.rate_hz,
                status_every_ticks: v.status_every_ticks,
                homing_speed: config.control.homing_speed,
                realtime_priority: config.control.realtime_priority,
                autostart: config.autostart,
                instruction,
                expert,
            },
            LoopLinks {
                inbound: inbound_rx,
                chunks: chunk_rx,
                events: LoopEvents::new(outbox.clone(), &robot_id),
                outbox,
                counters,
                context,
                request_stats,
                status_returns,
                report: handle.report.clone(),
                stop,
            },
        );
        let death = ControlDeath {
            token: handle.token.clone(),
            failure: handle.failure.clone(),
            stop: handle.stop.clone(),
        };
        handle.threads.push(
            std::thread::Builder::new()
                .name("control".into())
                .spawn(move || {
                    let run =
                        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| control.run()));
                    if let Err(payload) = run {
                        death.record(&*payload);
                    }
                })
                .map_err(|e| AgentError::Thread {
                    name: "control".into(),
                    message: e.to_string(),
                })?,
        );
        Ok(handle)
    }
}

/// What a panicking control thread takes down with it: nothing may carry on as if the robot
/// were controlled, so it withdraws the liveliness token (consoles see the robot go), stops
/// every other thread and leaves the reason for [`AgentHandle::failure`] (the binary exits
/// non-zero on it, so a supervisor restarts the agent).
struct ControlDeath {
    token: Arc<Mutex<Option<zenoh::liveliness::LivelinessToken>>>,
    failure: Arc<Mutex<Option<String>>>,
    stop: Arc<AtomicBool>,
}

impl ControlDeath {
    fn record(&self, payload: &(dyn std::any::Any + Send)) {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".into());
        tracing::error!("the control thread died ({message}): withdrawing liveliness, stopping");
        if let Some(t) = lock(&self.token).take() {
            let _ = t.undeclare().wait();
        }
        *lock(&self.failure) = Some(format!("control thread panicked: {message}"));
        self.stop.store(true, Ordering::SeqCst);
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// What the console -> agent subscribers share: where they count and report.
struct Lane {
    counters: Arc<Counters>,
    events: Arc<EventSink>,
    max_age_ns: u64,
    /// Remote stamps are wall-clock stamps of other machines.
    wall: Arc<dyn Clock>,
}

impl Lane {
    /// Subscribes to a console -> agent key. Each message is decoded, then (unless `exempt`)
    /// admitted on stamp and per-sender sequence ([`Admission`]), then handed to `deliver`.
    /// Every failure is counted (`decode_error.<topic>.<reason>`,
    /// `command_refused.<topic>.<reason>`, `inbound_dropped.<topic>`, `<topic>_unknown`)
    /// and reported as an event; nothing is dropped silently.
    fn subscribe<M: WireMessage + Send + 'static>(
        &self,
        session: &zenoh::Session,
        key: Result<String, keys::KeyError>,
        topic: &'static str,
        exempt: fn(&M) -> bool,
        deliver: impl Fn(M) -> Result<(), Option<Undelivered>> + Send + Sync + 'static,
    ) -> Result<zenoh::pubsub::Subscriber<()>, AgentError> {
        let key = key?;
        let counters = self.counters.clone();
        let events = self.events.clone();
        let wall = self.wall.clone();
        // Only this callback touches it: Zenoh calls one subscriber's callback at a time.
        let admission = Mutex::new(Admission::new(self.max_age_ns));
        let subscriber = session
            .declare_subscriber(key)
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let msg = match codec::decode::<M>(&bytes, sample.encoding()) {
                    Ok(msg) => msg,
                    Err(e) => {
                        counters.incr(&format!("decode_error.{topic}.{}", e.reason()));
                        events.emit(
                            EventKind::BadMessage,
                            Severity::Warning,
                            e.reason(),
                            "",
                            format!("bad {topic} message: {e}"),
                        );
                        return;
                    }
                };
                if !exempt(&msg) {
                    // The codec guarantees a header on every console message.
                    let header = msg.header().cloned().unwrap_or_default();
                    let checked = admission
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .check(&header, wall.now_ns());
                    if let Err(r) = checked {
                        counters.incr(&format!("command_refused.{topic}.{}", r.reason()));
                        events.emit(
                            EventKind::CommandRefused,
                            Severity::Warning,
                            r.reason(),
                            "",
                            format!("{topic} refused: {r}"),
                        );
                        return;
                    }
                }
                match deliver(msg) {
                    Ok(()) => {}
                    Err(Some(Undelivered::Full)) => {
                        counters.incr(&format!("inbound_dropped.{topic}"));
                        events.emit(
                            EventKind::CommandRefused,
                            Severity::Error,
                            "queue_full",
                            "",
                            format!("{topic} dropped: the control loop's queue is full"),
                        );
                    }
                    // Shutting down: the loop is gone.
                    Err(Some(Undelivered::Closed)) => {}
                    Err(None) => counters.incr(&format!("{topic}_unknown")),
                }
            })
            .wait()
            .map_err(ZenohError::doing(format!("subscribing to {topic}")))?;
        Ok(subscriber)
    }
}

/// A running agent. Dropping it stops every thread and closes the session.
pub struct AgentHandle {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    publisher: Option<JoinHandle<()>>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    token: Arc<Mutex<Option<zenoh::liveliness::LivelinessToken>>>,
    /// Why the agent stopped on its own (the control thread died), if it did.
    failure: Arc<Mutex<Option<String>>>,
    session: Option<zenoh::Session>,
    status: Arc<Mutex<AgentStatus>>,
    report: Arc<Mutex<LoopReport>>,
    counters: Arc<Counters>,
    inbound: Option<InboundTx>,
    robot_id: String,
}

impl AgentHandle {
    pub fn robot_id(&self) -> &str {
        &self.robot_id
    }

    /// The latest AgentStatus the control loop built (default before the first).
    pub fn status(&self) -> AgentStatus {
        let mut status = self
            .status
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        status.counters = self.counters.snapshot();
        status
    }

    /// Loop timing over the whole run.
    pub fn loop_report(&self) -> LoopReport {
        self.report
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The longest hold of the robot while running (a run of held ticks) since the last call,
    /// or the one still going if longer; see [`crate::stats::HoldRuns`].
    pub fn take_longest_hold(&self) -> Option<crate::stats::HoldRun> {
        self.report
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .holds
            .take_longest()
    }

    /// Why the agent stopped by itself, if it did: the control thread panicked. The agent is
    /// then no longer alive on the network and the process should exit non-zero.
    pub fn failure(&self) -> Option<String> {
        lock(&self.failure).clone()
    }

    /// Every counter, by name.
    pub fn counters(&self) -> Vec<Counter> {
        self.counters.snapshot()
    }

    /// One counter.
    pub fn counter(&self, name: &str) -> u64 {
        self.counters.get(name)
    }

    /// Sends a Control command in-process: the lanes of one received over Zenoh, without the
    /// stamp and sequence checks (an in-process caller is the agent's own code). Returns false
    /// if the control queue is full.
    pub fn control(&self, command: ControlCommand) -> bool {
        self.inbound
            .as_ref()
            .is_some_and(|tx| tx.control(command).is_ok())
    }

    /// The agent's Zenoh session (for in-process tools that want to share it).
    pub fn session(&self) -> Option<&zenoh::Session> {
        self.session.as_ref()
    }

    /// Stops every thread, undeclares everything and closes the session.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        // The publisher goes last so the final events and status get out.
        if let Some(p) = self.publisher.take() {
            let _ = p.join();
        }
        self.subscribers.clear();
        self.inbound = None;
        if let Some(t) = lock(&self.token).take() {
            let _ = t.undeclare().wait();
        }
        if let Some(s) = self.session.take() {
            let _ = s.close().wait();
        }
    }
}

impl Drop for AgentHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}
