//! `operator-console collect`: scripted demonstrations recorded as ordinary sessions.
//!
//! For each (task, seed) the simulated agent starts in expert mode (`[backend] expert = true`):
//! its control loop plays the simulator's scripted expert through the same path a policy's
//! chunks take (safety filter, `command` topic, cameras, status, events), in real time at the
//! control rate. The console side is exactly `operator-console record` plus the operator's
//! keys: a recorder subscribed over Zenoh, the instruction and Start/Stop published on the
//! agent's keys. So a demonstration is a session a live robot could have produced, and the
//! dataset reader needs no second format. Each file ends with an `episode` metadata record
//! (task, instruction, seed, outcome, expert, resolution) and `index.json` lists them all.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use robot_agent::config::{AgentConfig, BackendConfig, ConfigError as AgentConfigError};
use robot_agent::executor::BlendKind;
use robot_agent::robot::TaskOutcome;
use robot_agent::safety::InterventionKind;
use robot_agent::sim::tasks::Task;
use robot_agent::{Agent, AgentHandle};
use schemas::transport::{free_local_port, ZenohSettings};
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use crate::commands::{CommandError, Commander, ControlVerb};
use crate::record::{RecordError, RecordOptions, Recorder};
use crate::zenoh_config::{self, ZenohConfigError};

/// The agent config collection starts from (the sim config shipped with the agent).
/// Camera resolution of demonstrations, evaluations and the demo (the CLI's defaults): the
/// policy sees 96 px, and 320 x 240 keeps three cameras' render + JPEG inside the tick.
pub const CAMERA_SIZE: (u32, u32) = (320, 240);

const SIM_CONFIG: &str = include_str!("../../robot-agent/configs/sim_aloha.toml");
/// Name of the metadata record each episode file ends with.
pub const EPISODE_METADATA: &str = "episode";
/// What `expert` says in the metadata: which demonstrator made the episode.
pub const EXPERT_NAME: &str = "scripted";
/// How long to wait for the agent to subscribe to its keys.
const LISTENER_TIMEOUT: Duration = Duration::from_secs(10);
/// How often the outcome is polled (the agent publishes status at 4 Hz; its in-process status
/// is fresher).
const POLL: Duration = Duration::from_millis(20);
/// After Stop, time for the last status and events to reach the recorder.
const SETTLE: Duration = Duration::from_millis(300);

/// What plays each episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Driver {
    /// The simulator's scripted expert, in the agent's expert mode (demonstrations).
    Expert,
    /// A policy service listening on this loopback port, through the normal requester and
    /// chunk executor (closed-loop evaluation); `name` is what the records say played.
    Policy {
        port: u16,
        name: String,
        execution: Execution,
    },
}

/// What an evaluation changes in the sim config's chunk execution; `None` keeps its value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Execution {
    /// `[executor] blend`: how a new chunk merges into the queue.
    pub blend: Option<BlendKind>,
    /// `[requester] margin_ms`: how early the next chunk is asked for (a larger margin asks
    /// sooner, so each chunk plays for a shorter time before the next one replaces it).
    pub request_margin_ms: Option<u64>,
}

impl Driver {
    /// What episode records and metadata name as the player.
    pub fn name(&self) -> &str {
        match self {
            Driver::Expert => EXPERT_NAME,
            Driver::Policy { name, .. } => name,
        }
    }
}

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectOptions {
    pub driver: Driver,
    /// With [`Driver::Expert`]: radius (m) of the expert's deliberate first pre-grasp error,
    /// corrected on the way down, so demonstrations show recoveries (0: the expert aims true).
    pub pregrasp_jitter_m: f64,
    pub tasks: Vec<Task>,
    pub episodes_per_task: u64,
    /// Episode `i` (0-based) of every task uses seed `seed_base + i`.
    pub seed_base: u64,
    pub out: PathBuf,
    /// Camera resolution of the simulator.
    pub width: u32,
    pub height: u32,
    /// An episode that has not succeeded by then ends as `timed_out`.
    pub time_limit: Duration,
    /// How long a success is kept recording, so the held state is in the file.
    pub hold: Duration,
}

/// Why collection stopped.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error("unknown task {name:?} in --tasks; known: all, {known}")]
    UnknownTask { name: String, known: String },
    #[error("--tasks names no task")]
    NoTasks,
    #[error("creating {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "{path} exists; collect never overwrites an episode (choose another --out or --seed-base)"
    )]
    Exists { path: PathBuf },
    #[error("finding a free loopback port: {0}")]
    Ports(std::io::Error),
    #[error("agent config: {0}")]
    AgentConfig(#[from] AgentConfigError),
    #[error("starting the robot agent: {0}")]
    Agent(String),
    #[error("the console's session: {0}")]
    Zenoh(#[from] ZenohConfigError),
    #[error(transparent)]
    Command(#[from] CommandError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("writing {path}: {message}")]
    Index { path: PathBuf, message: String },
}

/// How one episode ended: the simulator's verdict, or the caller's time limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeOutcome {
    Success,
    WrongArm,
    WrongCube,
    TimedOut,
}

impl EpisodeOutcome {
    pub fn name(self) -> &'static str {
        match self {
            EpisodeOutcome::Success => "success",
            EpisodeOutcome::WrongArm => "wrong_arm",
            EpisodeOutcome::WrongCube => "wrong_cube",
            EpisodeOutcome::TimedOut => "timed_out",
        }
    }

    /// The decided outcome an AgentStatus reports (`None` while running or unjudged).
    pub fn from_status(outcome: &str) -> Option<Self> {
        [
            (TaskOutcome::Success, EpisodeOutcome::Success),
            (TaskOutcome::WrongArm, EpisodeOutcome::WrongArm),
            (TaskOutcome::WrongCube, EpisodeOutcome::WrongCube),
        ]
        .into_iter()
        .find(|(o, _)| o.name() == outcome)
        .map(|(_, e)| e)
    }
}

/// One recorded episode, as `index.json` lists it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub task: String,
    pub instruction: String,
    pub seed: u64,
    pub outcome: EpisodeOutcome,
    pub success: bool,
    /// Seconds from Start to the decided outcome (absent when timed out).
    pub time_to_outcome_s: Option<f64>,
    /// Seconds from Start to Stop.
    pub duration_s: f64,
    pub expert: String,
    /// Safety-filter interventions and starved ticks over the episode (from the agent status).
    pub safety_interventions: u64,
    /// The interventions by kind (`InterventionKind::reason`: gripper_range, velocity_limit,
    /// ...), from the agent's `safety.*` counters; they sum to `safety_interventions`.
    pub safety_by_kind: BTreeMap<String, u64>,
    pub starved_ticks: u64,
    pub width: u32,
    pub height: u32,
    /// The file, relative to the output directory.
    pub file: String,
    pub messages: u64,
    pub dropped: u64,
}

/// `all` or comma-separated task names.
pub fn parse_tasks(spec: &str) -> Result<Vec<Task>, CollectError> {
    if spec.trim() == "all" {
        return Ok(Task::ALL.to_vec());
    }
    let tasks = spec
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|name| {
            name.parse::<Task>().map_err(|_| CollectError::UnknownTask {
                name: name.to_string(),
                known: Task::ALL.map(Task::name).join(", "),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    if tasks.is_empty() {
        return Err(CollectError::NoTasks);
    }
    Ok(tasks)
}

/// `DIR/<task>_s<seed>.mcap`.
pub fn episode_file(task: Task, seed: u64) -> String {
    format!("{}_s{seed}.mcap", task.name())
}

/// Records every episode in turn, calling `progress` after each, and writes `index.json`.
pub fn run(
    options: &CollectOptions,
    mut progress: impl FnMut(&EpisodeRecord),
) -> Result<Vec<EpisodeRecord>, CollectError> {
    std::fs::create_dir_all(&options.out).map_err(|source| CollectError::Io {
        path: options.out.clone(),
        source,
    })?;
    let mut records = Vec::new();
    for &task in &options.tasks {
        for i in 0..options.episodes_per_task {
            let seed = options.seed_base.wrapping_add(i);
            let record = episode(options, task, seed)?;
            progress(&record);
            records.push(record);
            // Rewritten after every episode, so an interrupted run still lists what it made.
            write_index(&options.out, &records)?;
        }
    }
    Ok(records)
}

fn write_index(dir: &Path, records: &[EpisodeRecord]) -> Result<(), CollectError> {
    let path = dir.join("index.json");
    let text =
        serde_json::to_string_pretty(&serde_json::json!({ "episodes": records })).map_err(|e| {
            CollectError::Index {
                path: path.clone(),
                message: e.to_string(),
            }
        })?;
    std::fs::write(&path, text).map_err(|e| CollectError::Index {
        path,
        message: e.to_string(),
    })
}

/// The agent config for one expert episode, listening on `port`.
fn agent_config(
    options: &CollectOptions,
    task: Task,
    seed: u64,
    port: u16,
) -> Result<AgentConfig, CollectError> {
    let mut config = AgentConfig::from_toml(SIM_CONFIG, Path::new("built-in sim_aloha.toml"))?;
    config.autostart = false;
    config.instruction = Some(task.instruction().to_string());
    let BackendConfig::Sim(sim) = &mut config.backend;
    sim.task = task.name().to_string();
    sim.seed = seed;
    sim.width = options.width;
    sim.height = options.height;
    match &options.driver {
        Driver::Expert => {
            sim.expert = true;
            sim.expert_pregrasp_jitter_m = options.pregrasp_jitter_m;
            config.zenoh = ZenohSettings::loopback(Some(port), &[]);
        }
        Driver::Policy {
            port: policy,
            execution,
            ..
        } => {
            config.zenoh = ZenohSettings::loopback(Some(port), &[*policy]);
            if let Some(blend) = execution.blend {
                config.executor.blend = blend;
            }
            if let Some(margin) = execution.request_margin_ms {
                config.requester.margin_ms = margin;
            }
        }
    }
    Ok(config)
}

/// One episode: agent up, recorder on, instruction and Start sent, run to the outcome (plus the
/// hold after a success) or the time limit, Stop, metadata, everything down.
fn episode(options: &CollectOptions, task: Task, seed: u64) -> Result<EpisodeRecord, CollectError> {
    let file = episode_file(task, seed);
    let path = options.out.join(&file);
    if path.exists() {
        return Err(CollectError::Exists { path });
    }
    let port = free_local_port().map_err(CollectError::Ports)?;
    let config = agent_config(options, task, seed, port)?;
    let robot = config.robot_id.clone();
    let agent = Agent::start(config).map_err(|e| CollectError::Agent(e.to_string()))?;
    let session = zenoh_config::open(&ZenohSettings::loopback(None, &[port]))?;
    let result = record_episode(options, task, seed, &robot, &path, &session, &agent);
    let status = agent.status();
    let safety_by_kind: BTreeMap<String, u64> = InterventionKind::ALL
        .iter()
        .map(|k| (k.reason().to_string(), agent.counter(k.counter())))
        .collect();
    let _ = session.close().wait();
    agent.stop();
    let (outcome, time_to_outcome_s, duration_s, stats) = result?;
    Ok(EpisodeRecord {
        task: task.name().to_string(),
        instruction: task.instruction().to_string(),
        seed,
        outcome,
        success: outcome == EpisodeOutcome::Success,
        time_to_outcome_s,
        duration_s,
        expert: options.driver.name().to_string(),
        width: options.width,
        height: options.height,
        file,
        messages: stats.messages,
        dropped: stats.dropped,
        safety_interventions: safety_by_kind.values().sum(),
        safety_by_kind,
        starved_ticks: status.starved_ticks,
    })
}

type Recorded = (EpisodeOutcome, Option<f64>, f64, crate::record::RecordStats);

fn record_episode(
    options: &CollectOptions,
    task: Task,
    seed: u64,
    robot: &str,
    path: &Path,
    session: &zenoh::Session,
    agent: &AgentHandle,
) -> Result<Recorded, CollectError> {
    let mut record = RecordOptions::new(robot, path);
    record.metadata.insert("collect".into(), "true".into());
    record.metadata.insert("task".into(), task.name().into());
    record.metadata.insert("seed".into(), seed.to_string());
    let recorder = Recorder::start(session, record)?;
    let mut commander = Commander::new(session);
    commander.deliver_instruction(robot, task.instruction(), LISTENER_TIMEOUT)?;
    commander.deliver_control(robot, ControlVerb::Start, LISTENER_TIMEOUT)?;
    let started = Instant::now();
    let mut decided: Option<(EpisodeOutcome, Instant)> = None;
    loop {
        std::thread::sleep(POLL);
        let status = agent.status();
        // Only this episode's verdict counts (the status before Start belongs to none).
        if decided.is_none() && status.episode_id >= 1 {
            if let Some(o) = EpisodeOutcome::from_status(&status.outcome) {
                decided = Some((o, Instant::now()));
            }
        }
        match decided {
            Some((EpisodeOutcome::Success, at)) if at.elapsed() >= options.hold => break,
            Some((EpisodeOutcome::Success, _)) => {}
            Some(_) => break,
            None if started.elapsed() >= options.time_limit => break,
            None => {}
        }
    }
    commander.deliver_control(robot, ControlVerb::Stop, LISTENER_TIMEOUT)?;
    let duration_s = started.elapsed().as_secs_f64();
    std::thread::sleep(SETTLE);
    let (outcome, time_to_outcome_s) = match decided {
        Some((o, at)) => (o, Some(at.duration_since(started).as_secs_f64())),
        None => (EpisodeOutcome::TimedOut, None),
    };
    let mut meta = BTreeMap::new();
    meta.insert("task".into(), task.name().to_string());
    meta.insert("instruction".into(), task.instruction().to_string());
    meta.insert("seed".into(), seed.to_string());
    meta.insert("outcome".into(), outcome.name().to_string());
    meta.insert(
        "success".into(),
        (outcome == EpisodeOutcome::Success).to_string(),
    );
    if let Some(t) = time_to_outcome_s {
        meta.insert("time_to_outcome_s".into(), format!("{t:.3}"));
    }
    meta.insert("expert".into(), options.driver.name().into());
    if options.driver == Driver::Expert {
        meta.insert(
            "pregrasp_jitter_m".into(),
            options.pregrasp_jitter_m.to_string(),
        );
    }
    meta.insert("width".into(), options.width.to_string());
    meta.insert("height".into(), options.height.to_string());
    meta.insert(
        "loop_hz_measured".into(),
        agent.status().loop_hz.to_string(),
    );
    let summary = recorder.stop_with_metadata(vec![(EPISODE_METADATA.to_string(), meta)])?;
    Ok((outcome, time_to_outcome_s, duration_s, summary.stats))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(execution: Execution) -> CollectOptions {
        CollectOptions {
            driver: Driver::Policy {
                port: 7000,
                name: "p".into(),
                execution,
            },
            pregrasp_jitter_m: 0.0,
            tasks: vec![Task::LiftRedLeft],
            episodes_per_task: 1,
            seed_base: 0,
            out: PathBuf::new(),
            width: 160,
            height: 120,
            time_limit: Duration::from_secs(1),
            hold: Duration::ZERO,
        }
    }

    /// An evaluation's execution changes only what it names; the rest stays the sim config's.
    #[test]
    fn an_evaluation_execution_overrides_the_sim_config() {
        let sim = AgentConfig::from_toml(SIM_CONFIG, Path::new("sim")).unwrap();
        let config = |execution| agent_config(&options(execution), Task::LiftRedLeft, 1, 7001);
        let kept = config(Execution::default()).unwrap();
        assert_eq!(kept.executor.blend, sim.executor.blend);
        assert_eq!(kept.requester.margin_ms, sim.requester.margin_ms);
        let changed = config(Execution {
            blend: Some(BlendKind::Ensemble),
            request_margin_ms: Some(2400),
        })
        .unwrap();
        assert_eq!(changed.executor.blend, BlendKind::Ensemble);
        assert_eq!(changed.requester.margin_ms, 2400);
        assert_ne!(sim.requester.margin_ms, 2400);
    }
}
