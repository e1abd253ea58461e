//! `operator-console demo`: the whole stack on one machine, in one process.
//!
//! A policy service (the small built-in model with random weights unless a `policy.toml` is
//! given), the simulated ALOHA agent and this console, each on its own Zenoh session joined
//! over loopback TCP exactly as separate machines would be, with the session recorded to
//! `sessions/<UTC time>.mcap`. The TUI opens on the robot; `--headless` runs for a fixed time
//! and prints a summary instead.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use policy_service::serve::config::ConfigError as ServeConfigError;
use policy_service::serve::{ServeConfig, Service};
use robot_agent::config::{AgentConfig, BackendConfig, ConfigError as AgentConfigError};
use robot_agent::Agent;
use schemas::messages::{AgentStatus, PolicyStatus};
use schemas::transport::{free_local_port, ZenohSettings};
use zenoh::Wait;

use crate::record::{record_path, RecordError, RecordOptions, RecordTarget, Recorder};
use crate::review::{review, ReviewError};
use crate::tui::{self, TuiError, TuiOptions};
use crate::zenoh_config::{self, ZenohConfigError};

/// The agent config the demo starts from (the sim config shipped with the agent).
const SIM_CONFIG: &str = include_str!("../../robot-agent/configs/sim_aloha.toml");

/// Seconds after the first accepted chunk that count as warm-up (cold caches, first RTTs).
const WARM_UP_S: f64 = 5.0;

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// No TUI: run for `duration` and print a summary.
    pub headless: bool,
    /// Headless run time.
    pub duration: Duration,
    /// The recording (default: `sessions/<UTC time>.mcap`).
    pub out: Option<PathBuf>,
    /// Sim task: `lift_{red,green,blue}_{left,right}` or `handover_right_to_left`.
    pub task: String,
    pub seed: u64,
    /// Which policy the demo's service runs.
    pub policy: DemoPolicy,
    /// Serve the live topics to the Foxglove app.
    pub foxglove_ws: Option<SocketAddr>,
}

/// The policy a demo serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DemoPolicy {
    /// The policy trained in this repository ([`SHIPPED_POLICY`], see its `MODEL.md`).
    Shipped,
    /// The small model with untrained random weights.
    RandomWeights,
    /// Any `policy.toml` (a `train` run's, official RDT weights).
    Config(PathBuf),
}

/// The shipped policy's serving config, in the source tree this console was built from.
pub const SHIPPED_POLICY: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../policy-service/models/sim-lift/policy.toml"
);

/// Why the demo could not run.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    #[error("finding free loopback ports: {0}")]
    Ports(std::io::Error),
    #[error("policy config: {0}")]
    PolicyConfig(#[from] ServeConfigError),
    #[error(
        "the shipped policy {} is missing (a source checkout has it); \
         pass --random-weights or --policy-config FILE",
        .0.display()
    )]
    NoShippedPolicy(PathBuf),
    #[error("starting the policy service: {0}")]
    Policy(String),
    #[error("agent config: {0}")]
    AgentConfig(#[from] AgentConfigError),
    #[error("starting the robot agent: {0}")]
    Agent(String),
    #[error("the console's session: {0}")]
    Zenoh(#[from] ZenohConfigError),
    #[error("creating {path}: {source}")]
    SessionsDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Tui(#[from] TuiError),
    #[error(transparent)]
    Review(#[from] ReviewError),
}

/// What a headless demo measured.
#[derive(Debug, Clone)]
pub struct DemoSummary {
    pub file: PathBuf,
    pub duration_s: f64,
    pub model_id: String,
    pub trained: bool,
    pub chunks_accepted: u64,
    pub chunks_rejected: u64,
    pub rtt_p50_ms: f32,
    pub rtt_p95_ms: f32,
    /// Starved ticks after the warm-up (the first accepted chunk plus 5 s).
    pub starved_after_warmup: u64,
    pub starved_total: u64,
    pub safety_interventions: u64,
    pub loop_hz: f32,
    pub jitter_p99_us: f32,
    pub task_success: bool,
    /// The simulator's verdict on the episode (`running`, `success`, `wrong_arm`, `wrong_cube`).
    pub outcome: String,
    /// Seconds from the start of the run to the verdict (none while still running).
    pub outcome_at_s: Option<f64>,
    pub recorded_messages: u64,
    pub recorded_bytes: u64,
    pub recorder_drops: u64,
}

impl std::fmt::Display for DemoSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let weights = if self.trained {
            "trained weights"
        } else {
            "RANDOM weights: untrained, the motion is not a policy's"
        };
        writeln!(f, "demo summary ({:.1} s)", self.duration_s)?;
        writeln!(f, "  policy            {} ({weights})", self.model_id)?;
        writeln!(
            f,
            "  chunks            {} accepted, {} rejected",
            self.chunks_accepted, self.chunks_rejected
        )?;
        writeln!(
            f,
            "  round trip        p50 {:.1} ms, p95 {:.1} ms",
            self.rtt_p50_ms, self.rtt_p95_ms
        )?;
        writeln!(
            f,
            "  starved ticks     {} after warm-up ({} in all)",
            self.starved_after_warmup, self.starved_total
        )?;
        writeln!(
            f,
            "  safety            {} interventions",
            self.safety_interventions
        )?;
        writeln!(
            f,
            "  control loop      {:.2} Hz, jitter p99 {:.0} us",
            self.loop_hz, self.jitter_p99_us
        )?;
        let at = self
            .outcome_at_s
            .map(|t| format!(" at {t:.1} s"))
            .unwrap_or_default();
        writeln!(
            f,
            "  task              {}{at} (success {})",
            self.outcome, self.task_success
        )?;
        write!(
            f,
            "  file              {} ({} messages, {:.1} MB, {} dropped)",
            self.file.display(),
            self.recorded_messages,
            self.recorded_bytes as f64 / 1e6,
            self.recorder_drops
        )
    }
}

/// Starts everything; with the TUI, returns when the operator quits.
pub fn run(options: &DemoOptions) -> Result<Option<DemoSummary>, DemoError> {
    let policy_port = free_local_port().map_err(DemoError::Ports)?;
    let agent_port = free_local_port().map_err(DemoError::Ports)?;

    let mut agent_config =
        AgentConfig::from_toml(SIM_CONFIG, Path::new("built-in sim_aloha.toml"))?;
    agent_config.autostart = true;
    let BackendConfig::Sim(sim) = &mut agent_config.backend;
    sim.task = options.task.clone();
    sim.seed = options.seed;
    // The resolution the shipped policy's demonstrations were recorded at (its MODEL.md), which
    // also keeps three cameras' render + JPEG well inside the tick on a small machine.
    (sim.width, sim.height) = crate::collect::CAMERA_SIZE;
    agent_config.zenoh = ZenohSettings::loopback(Some(agent_port), &[policy_port]);
    let robot = agent_config.robot_id.clone();
    let out = match &options.out {
        Some(p) => p.clone(),
        None => default_session_path(Path::new("sessions"), &robot)?,
    };

    let mut serve = match &options.policy {
        DemoPolicy::Shipped => {
            let path = Path::new(SHIPPED_POLICY);
            if !path.exists() {
                return Err(DemoError::NoShippedPolicy(path.to_path_buf()));
            }
            ServeConfig::load(path)?
        }
        DemoPolicy::Config(path) => ServeConfig::load(path)?,
        DemoPolicy::RandomWeights => {
            ServeConfig::random("demo", policy_service::serve::small::NAME)
        }
    };
    serve.zenoh = ZenohSettings::loopback(Some(policy_port), &[]);
    eprintln!(
        "demo: starting policy service {:?} ({})",
        serve.service_id,
        serve.model_id()
    );
    let service = Service::start(serve).map_err(|e| DemoError::Policy(e.to_string()))?;
    eprintln!(
        "demo: starting simulated robot {robot:?} (task {})",
        options.task
    );
    let agent = Agent::start(agent_config).map_err(|e| DemoError::Agent(e.to_string()))?;

    let session = zenoh_config::open(&ZenohSettings::loopback(None, &[policy_port, agent_port]))?;

    let summary = if options.headless {
        Some(run_headless(
            options, &session, &robot, &out, &agent, &service,
        )?)
    } else {
        tui::run(
            &session,
            TuiOptions {
                robot: Some(robot),
                record: RecordTarget::File(out.clone()),
                foxglove_ws: options.foxglove_ws,
                ..TuiOptions::default()
            },
        )?;
        eprintln!("demo: session recorded to {}", out.display());
        None
    };
    let _ = session.close().wait();
    agent.stop();
    service.stop();
    Ok(summary)
}

fn run_headless(
    options: &DemoOptions,
    session: &zenoh::Session,
    robot: &str,
    out: &Path,
    agent: &robot_agent::AgentHandle,
    service: &policy_service::serve::ServiceHandle,
) -> Result<DemoSummary, DemoError> {
    let info = service.status();
    let mut record = RecordOptions::new(robot, out);
    record.metadata.insert("demo".into(), "true".into());
    record.metadata.insert("task".into(), options.task.clone());
    record
        .metadata
        .insert("seed".into(), options.seed.to_string());
    let recorder = Recorder::start(session, record)?;
    let started = Instant::now();
    let mut warm: Option<(Instant, u64)> = None;
    let mut last_print = Instant::now();
    let mut outcome_at_s = None;
    while started.elapsed() < options.duration {
        std::thread::sleep(Duration::from_millis(100));
        let status = agent.status();
        if outcome_at_s.is_none() && !matches!(status.outcome.as_str(), "" | "running") {
            outcome_at_s = Some(started.elapsed().as_secs_f64());
            eprintln!("demo: episode {} {}", status.episode_id, status.outcome);
        }
        if warm.is_none() && status.chunks_accepted > 0 {
            warm = Some((Instant::now(), status.starved_ticks));
        }
        if let Some((t, _)) = warm {
            if t.elapsed().as_secs_f64() < WARM_UP_S {
                warm = Some((t, status.starved_ticks));
            }
        }
        if last_print.elapsed() >= Duration::from_secs(5) {
            last_print = Instant::now();
            eprintln!("demo: {}", progress_line(started.elapsed(), &status));
        }
    }
    let status = agent.status();
    let report = agent.loop_report();
    let recorded = recorder.stop()?;
    Ok(DemoSummary {
        outcome_at_s,
        ..summarise(
            &status,
            &info,
            warm.map(|(_, starved)| starved),
            &recorded.stats,
            started.elapsed(),
            report.lateness.quantile_us(0.99) as f32,
        )
    })
}

fn progress_line(elapsed: Duration, s: &AgentStatus) -> String {
    format!(
        "{:>5.1} s  chunks {} accepted / {} rejected  queue {:.2} s  rtt p95 {:.0} ms  starved {}  episode {} {}",
        elapsed.as_secs_f64(),
        s.chunks_accepted,
        s.chunks_rejected,
        s.queue_seconds,
        s.rtt_p95_ms,
        s.starved_ticks,
        s.episode_id,
        s.outcome
    )
}

fn summarise(
    status: &AgentStatus,
    policy: &PolicyStatus,
    starved_at_warm: Option<u64>,
    recorded: &crate::record::RecordStats,
    elapsed: Duration,
    jitter_p99_us: f32,
) -> DemoSummary {
    DemoSummary {
        file: recorded.file.clone(),
        duration_s: elapsed.as_secs_f64(),
        model_id: policy.model_id.clone(),
        trained: policy.trained,
        chunks_accepted: status.chunks_accepted,
        chunks_rejected: status.chunks_rejected,
        rtt_p50_ms: status.rtt_p50_ms,
        rtt_p95_ms: status.rtt_p95_ms,
        starved_after_warmup: starved_at_warm
            .map(|w| status.starved_ticks.saturating_sub(w))
            .unwrap_or(status.starved_ticks),
        starved_total: status.starved_ticks,
        safety_interventions: status.safety_interventions,
        loop_hz: status.loop_hz,
        jitter_p99_us,
        task_success: status.task_success,
        outcome: status.outcome.clone(),
        outcome_at_s: None,
        recorded_messages: recorded.messages,
        recorded_bytes: recorded.bytes,
        recorder_drops: recorded.dropped,
    }
}

/// `DIR/rdt-<robot>-<UTC time>.mcap` (the TUI's naming), creating DIR.
fn default_session_path(dir: &Path, robot: &str) -> Result<PathBuf, DemoError> {
    std::fs::create_dir_all(dir).map_err(|source| DemoError::SessionsDir {
        path: dir.to_path_buf(),
        source,
    })?;
    Ok(record_path(
        &RecordTarget::Auto(dir.to_path_buf()),
        robot,
        0,
        schemas::time::now_ns(),
    ))
}

/// Reviews the recording a headless demo wrote (the same review `operator-console review` prints).
pub fn review_recording(path: &Path) -> Result<String, DemoError> {
    Ok(review(path, None)?.to_string())
}
