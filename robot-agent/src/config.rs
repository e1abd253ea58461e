//! The agent's TOML config file: parsed strictly (unknown fields are errors) and validated,
//! naming the field that is wrong. [`REFERENCE`] documents every option (`robot-agent --help`).

use crate::executor::{Blend, BlendKind, ExecutorConfig};
use crate::safety::{SafetyFilter, SafetyOverrides};
use schemas::config_file::{self, ConfigFileError};
use schemas::embodiment::{Embodiment, EmbodimentError};
use schemas::transport::ZenohSettings;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Every option of the config file, for `--help`.
pub const REFERENCE: &str = r#"CONFIG FILE (TOML; unknown keys are errors; paths are relative to the file)
  robot_id = "aloha_sim"          robot id in every key (rdt/<robot_id>/...), [A-Za-z0-9_-]
  embodiment = "agilex_aloha"     built-in embodiment name or path to an embodiment TOML
  instruction = "..."             initial instruction (default: the sim task's instruction)
  autostart = false               start running (new episode) without waiting for a Control start

  [backend]
  kind = "sim"                    the built-in simulator (the only backend so far)
  task = "lift_red_left"          lift_{red,green,blue}_{left,right} | handover_right_to_left;
                                  every lift task shares one scene distribution, so only the
                                  instruction says which cube and arm; an accepted instruction
                                  that names a task ("lift the green cube with the left arm")
                                  switches the task being scored
  seed = 0                        scene randomisation seed: cube poses, camera and light jitter
                                  (same seed, same episode); episode n uses seed + n - 1
  width = 640                     camera resolution
  height = 480
  expert = false                  expert mode: while running, each tick plays the simulator's
                                  scripted expert for the current task instead of policy chunks
                                  (no policy requests; cameras, state, command, status, events
                                  and the safety filter run as live): recording demonstrations
  expert_pregrasp_jitter_m = 0.0  expert mode: the expert aims its first pre-grasp up to this
                                  far (m, uniform over a disc, drawn per seed) from above the
                                  cube and corrects on the way down, so demonstrations show
                                  recoveries from a misplaced approach

  [control]
  rate_hz = 25.0                  control loop rate (default: the embodiment's control_hz)
  status_hz = 4.0                 AgentStatus rate, 2..=5 Hz recommended
  homing_speed = 0.5              fraction of each joint's velocity limit used to go home
  publish_queue = 256             messages buffered for the publisher thread before drops
  max_command_age_ms = 2000       Controls and Instructions stamped further than this from the
                                  agent's clock (either way) are refused and counted; so are
                                  those whose sequence number does not increase per sender.
                                  An e-stop is always taken
  realtime_priority = 10          SCHED_FIFO priority of the control thread (0 = normal
                                  scheduling); needs CAP_SYS_NICE or an rtprio limit, else
                                  the agent runs without it and counts control_realtime_failed

  [cameras]
  rate_hz = 25.0                  capture + publish rate per camera
  nice = 10                       niceness added to camera threads so rendering and encoding
                                  never delay the control thread (0 = leave as is)

  [executor]
  blend = "crossfade"             replace | crossfade | ensemble (ACT temporal ensembling) |
                                  rtc (real-time chunking: requests carry the queue as a
                                  committed prefix the policy continues; no blend)
  blend_steps = 8                 crossfade length in steps
  ensemble_m = 0.01               ACT weight decay m: the i-th prediction gets exp(-m*i)
  max_chunk_age_ms = 1500         reject replies whose observation is older than this
  watchdog_ms = 4000              no chunk accepted for this long while running: hold + event

  [requester]
  service = "any"                 policy service id, or "any" for rdt/policy/*/infer
  timeout_ms = 2000               per-request timeout; timed-out requests are counted, retried,
                                  and their late replies are never executed
  margin_ms = 200                 request when queued time < RTT p95 + margin
  initial_rtt_ms = 500            RTT assumed until warm replies are measured
  cold_start_replies = 1          first replies per service excluded from the RTT statistics
  max_chunk_steps = 256           longer replies are refused (RDT's chunks are 64 steps)
  max_in_flight = 1               concurrent requests
  retry_backoff_ms = 200          wait after a failed or timed-out request
  noise_seed = 0                  diffusion noise seed sent with requests (0 = service chooses)

  [safety]                        may only tighten the embodiment's limits
  velocity_scale = 1.0            scales every velocity limit, in (0, 1]
  [[safety.joints]]               per joint, in the embodiment's state units
  name = "left_gripper"
  position = [0.0, 4.0]
  velocity_max = 5.0

  [zenoh]                         (default: a peer with no endpoints and scouting off)
  config_file = "peer.json5"      a Zenoh JSON5 config file (TLS, access control, routers);
                                  the endpoints below are added to it
  listen = ["tcp/0.0.0.0:7447"]   endpoints to listen on
  connect = ["tcp/10.0.0.2:7447"] endpoints to connect to
  multicast_scouting = false      multicast discovery (off: name peers explicitly)
"#;

/// A config that cannot be used, naming where and what.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    File(#[from] ConfigFileError),
    #[error("{origin}: field `embodiment`: {source}")]
    Embodiment {
        origin: String,
        source: EmbodimentError,
    },
}

/// The whole file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    pub robot_id: String,
    #[serde(default = "default_embodiment")]
    pub embodiment: String,
    pub instruction: Option<String>,
    #[serde(default)]
    pub autostart: bool,
    pub backend: BackendConfig,
    #[serde(default)]
    pub control: ControlSection,
    #[serde(default)]
    pub cameras: CameraSection,
    #[serde(default)]
    pub executor: ExecutorSection,
    #[serde(default)]
    pub requester: RequesterSection,
    #[serde(default)]
    pub safety: SafetyOverrides,
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// The config file: named in errors, and relative paths inside it are taken from its
    /// folder.
    #[serde(skip)]
    pub file: PathBuf,
}

fn default_embodiment() -> String {
    "agilex_aloha".into()
}

/// `[backend]`: which robot to drive.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BackendConfig {
    Sim(SimBackend),
}

/// `[backend] kind = "sim"`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimBackend {
    #[serde(default = "default_task")]
    pub task: String,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_width")]
    pub width: u32,
    #[serde(default = "default_height")]
    pub height: u32,
    /// Expert mode (see [`REFERENCE`]).
    #[serde(default)]
    pub expert: bool,
    /// Expert mode: radius (m) of the expert's deliberate first pre-grasp error.
    #[serde(default)]
    pub expert_pregrasp_jitter_m: f64,
}

fn default_task() -> String {
    "lift_red_left".into()
}
fn default_width() -> u32 {
    640
}
fn default_height() -> u32 {
    480
}

/// `[control]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlSection {
    pub rate_hz: Option<f64>,
    pub status_hz: f64,
    pub homing_speed: f32,
    pub publish_queue: usize,
    pub realtime_priority: i32,
    pub max_command_age_ms: u64,
}

impl Default for ControlSection {
    fn default() -> Self {
        ControlSection {
            rate_hz: None,
            status_hz: 4.0,
            homing_speed: 0.5,
            publish_queue: 256,
            realtime_priority: 10,
            max_command_age_ms: 2000,
        }
    }
}

/// `[cameras]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSection {
    pub rate_hz: f64,
    pub nice: i32,
}

impl Default for CameraSection {
    fn default() -> Self {
        CameraSection {
            rate_hz: 25.0,
            nice: 10,
        }
    }
}

/// `[executor]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExecutorSection {
    pub blend: BlendKind,
    pub blend_steps: usize,
    pub ensemble_m: f32,
    pub max_chunk_age_ms: u64,
    pub watchdog_ms: u64,
}

impl Default for ExecutorSection {
    fn default() -> Self {
        ExecutorSection {
            blend: BlendKind::Crossfade,
            blend_steps: 8,
            ensemble_m: 0.01,
            max_chunk_age_ms: 1500,
            watchdog_ms: 4000,
        }
    }
}

/// `[requester]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RequesterSection {
    pub service: String,
    pub timeout_ms: u64,
    pub margin_ms: u64,
    pub initial_rtt_ms: u64,
    pub cold_start_replies: u32,
    pub max_chunk_steps: u32,
    pub max_in_flight: usize,
    pub retry_backoff_ms: u64,
    pub noise_seed: u64,
}

impl Default for RequesterSection {
    fn default() -> Self {
        RequesterSection {
            service: "any".into(),
            timeout_ms: 2000,
            margin_ms: 200,
            initial_rtt_ms: 500,
            cold_start_replies: 1,
            max_chunk_steps: 256,
            max_in_flight: 1,
            retry_backoff_ms: 200,
            noise_seed: 0,
        }
    }
}

/// A config checked against the embodiment, ready to run.
#[derive(Debug, Clone)]
pub struct Validated {
    pub embodiment: Embodiment,
    pub rate_hz: f64,
    pub executor: ExecutorConfig,
    pub safety: SafetyFilter,
    pub request_timeout: Duration,
    pub request_margin: Duration,
    pub initial_rtt: Duration,
    pub retry_backoff: Duration,
    /// `None` for any service (`rdt/policy/*/infer`).
    pub service: Option<String>,
    pub camera_period: Duration,
    pub status_every_ticks: u64,
}

impl AgentConfig {
    /// Reads, parses and validates a config file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let config = Self::from_toml(&config_file::read_text(path)?, path)?;
        config.validate()?;
        Ok(config)
    }

    /// Parses TOML text (not yet validated) read from `file`, which errors name and relative
    /// paths are taken from. Text from no file passes a bare name such as `<bench>`: its
    /// relative paths are then taken from the working directory.
    pub fn from_toml(text: &str, file: &Path) -> Result<Self, ConfigError> {
        let origin = file.display().to_string();
        let mut config: AgentConfig = config_file::parse_toml(text, &origin)?;
        config.file = file.to_path_buf();
        Ok(config)
    }

    fn field(&self, field: &str, message: impl Into<String>) -> ConfigError {
        ConfigFileError::field(&self.origin(), field, message).into()
    }

    fn origin(&self) -> String {
        self.file.display().to_string()
    }

    /// A path named in the file, relative to the file's folder.
    pub fn resolve_path(&self, p: &Path) -> PathBuf {
        config_file::relative_to_file(&self.file, p)
    }

    /// The embodiment named by `embodiment` (a built-in name or a file).
    pub fn load_embodiment(&self) -> Result<Embodiment, ConfigError> {
        let is_builtin = schemas::embodiment::BUILTIN
            .iter()
            .any(|(n, _)| *n == self.embodiment);
        let result = if is_builtin {
            Embodiment::builtin(&self.embodiment)
        } else {
            Embodiment::load(self.resolve_path(Path::new(&self.embodiment)))
        };
        result.map_err(|source| ConfigError::Embodiment {
            origin: self.origin(),
            source,
        })
    }

    /// Checks every field and derives the runtime settings.
    pub fn validate(&self) -> Result<Validated, ConfigError> {
        schemas::keys::joint_state(&self.robot_id)
            .map_err(|e| self.field("robot_id", e.to_string()))?;
        if let Some(text) = &self.instruction {
            if text.trim().is_empty() {
                return Err(self.field("instruction", "must not be empty (leave it out instead)"));
            }
        }
        let embodiment = self.load_embodiment()?;
        match &self.backend {
            BackendConfig::Sim(sim) => {
                if !(16..=4096).contains(&sim.width) || !(16..=4096).contains(&sim.height) {
                    return Err(self.field(
                        "backend.width",
                        format!(
                            "{}x{} is not a resolution in 16..=4096",
                            sim.width, sim.height
                        ),
                    ));
                }
                if sim.task.trim().is_empty() {
                    return Err(self.field("backend.task", "must not be empty"));
                }
                let jitter = sim.expert_pregrasp_jitter_m;
                if !(0.0..=0.1).contains(&jitter) {
                    return Err(self.field(
                        "backend.expert_pregrasp_jitter_m",
                        format!("{jitter} must be in 0..=0.1 m"),
                    ));
                }
            }
        }
        let c = &self.control;
        let rate_hz = c.rate_hz.unwrap_or(embodiment.control_hz);
        if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 1000.0) {
            return Err(self.field(
                "control.rate_hz",
                format!("{rate_hz} is not a rate in (0, 1000] Hz"),
            ));
        }
        if !(c.status_hz.is_finite() && c.status_hz > 0.0 && c.status_hz <= rate_hz) {
            return Err(self.field(
                "control.status_hz",
                format!("{} must be in (0, rate_hz = {rate_hz}]", c.status_hz),
            ));
        }
        if !(c.homing_speed.is_finite() && c.homing_speed > 0.0 && c.homing_speed <= 1.0) {
            return Err(self.field(
                "control.homing_speed",
                format!("{} must be in (0, 1]", c.homing_speed),
            ));
        }
        if !(0..=99).contains(&c.realtime_priority) {
            return Err(self.field(
                "control.realtime_priority",
                format!(
                    "{} must be in 0..=99 (0 = normal scheduling)",
                    c.realtime_priority
                ),
            ));
        }
        if !(50..=600_000).contains(&c.max_command_age_ms) {
            return Err(self.field(
                "control.max_command_age_ms",
                format!("{} must be in 50..=600000", c.max_command_age_ms),
            ));
        }
        if !(8..=65536).contains(&c.publish_queue) {
            return Err(self.field(
                "control.publish_queue",
                format!("{} must be in 8..=65536", c.publish_queue),
            ));
        }
        let cam = &self.cameras;
        if !(cam.rate_hz.is_finite() && cam.rate_hz > 0.0 && cam.rate_hz <= 120.0) {
            return Err(self.field(
                "cameras.rate_hz",
                format!("{} is not a rate in (0, 120] Hz", cam.rate_hz),
            ));
        }
        if !(0..=19).contains(&cam.nice) {
            return Err(self.field("cameras.nice", format!("{} must be in 0..=19", cam.nice)));
        }
        let e = &self.executor;
        let blend = match e.blend {
            BlendKind::Replace => Blend::Replace,
            BlendKind::Rtc => Blend::Rtc,
            BlendKind::Crossfade => {
                if !(1..=1000).contains(&e.blend_steps) {
                    return Err(self.field(
                        "executor.blend_steps",
                        format!("{} must be in 1..=1000", e.blend_steps),
                    ));
                }
                Blend::Crossfade {
                    steps: e.blend_steps,
                }
            }
            BlendKind::Ensemble => {
                if !(e.ensemble_m.is_finite() && e.ensemble_m >= 0.0) {
                    return Err(self.field(
                        "executor.ensemble_m",
                        format!("{} must be finite and >= 0", e.ensemble_m),
                    ));
                }
                Blend::Ensemble { m: e.ensemble_m }
            }
        };
        if e.max_chunk_age_ms == 0 {
            return Err(self.field("executor.max_chunk_age_ms", "must be positive"));
        }
        if e.watchdog_ms == 0 {
            return Err(self.field("executor.watchdog_ms", "must be positive"));
        }
        let r = &self.requester;
        let service = match r.service.as_str() {
            "any" | "*" => None,
            name => {
                schemas::keys::policy_infer(name)
                    .map_err(|err| self.field("requester.service", err.to_string()))?;
                Some(name.to_string())
            }
        };
        if r.timeout_ms == 0 {
            return Err(self.field("requester.timeout_ms", "must be positive"));
        }
        if !(1..=4096).contains(&r.max_chunk_steps) {
            return Err(self.field(
                "requester.max_chunk_steps",
                format!("{} must be in 1..=4096", r.max_chunk_steps),
            ));
        }
        if !(1..=8).contains(&r.max_in_flight) {
            return Err(self.field(
                "requester.max_in_flight",
                format!("{} must be in 1..=8", r.max_in_flight),
            ));
        }
        if r.initial_rtt_ms == 0 {
            return Err(self.field("requester.initial_rtt_ms", "must be positive"));
        }
        let safety = SafetyFilter::new(&embodiment, &self.safety, rate_hz)
            .map_err(|err| self.field(&err.field, err.message.clone()))?;
        self.zenoh_config()?;
        let status_every_ticks = (rate_hz / c.status_hz).round().max(1.0) as u64;
        Ok(Validated {
            executor: ExecutorConfig {
                dims: embodiment.dims(),
                rate_hz,
                blend,
                max_chunk_age_ns: e.max_chunk_age_ms * 1_000_000,
                watchdog_ns: e.watchdog_ms * 1_000_000,
            },
            embodiment,
            rate_hz,
            safety,
            request_timeout: Duration::from_millis(r.timeout_ms),
            request_margin: Duration::from_millis(r.margin_ms),
            initial_rtt: Duration::from_millis(r.initial_rtt_ms),
            retry_backoff: Duration::from_millis(r.retry_backoff_ms),
            service,
            camera_period: Duration::from_secs_f64(1.0 / cam.rate_hz),
            status_every_ticks,
        })
    }

    /// The Zenoh session config (`schemas::transport`), the config file resolved relative to
    /// this file.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, ConfigError> {
        let mut settings = self.zenoh.clone();
        settings.config_file = settings.config_file.map(|p| self.resolve_path(&p));
        settings.to_config().map_err(|e| {
            let field = match &e {
                schemas::transport::TransportError::File { .. } => "zenoh.config_file".to_string(),
                schemas::transport::TransportError::Setting { field, .. } => {
                    format!("zenoh.{field}")
                }
            };
            self.field(&field, e.to_string())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
robot_id = "r1"
[backend]
kind = "sim"
task = "lift_red_left"
[zenoh]
listen = ["tcp/127.0.0.1:0"]
"#;

    fn parse(text: &str) -> Result<Validated, ConfigError> {
        AgentConfig::from_toml(text, Path::new("agent.toml"))?.validate()
    }

    #[test]
    fn defaults_follow_the_embodiment() {
        let v = parse(GOOD).unwrap();
        assert_eq!(v.rate_hz, 25.0);
        assert_eq!(v.executor.dims, 14);
        assert_eq!(v.executor.blend, Blend::Crossfade { steps: 8 });
        assert_eq!(v.status_every_ticks, 6);
        assert_eq!(v.service, None);
        let rtc = parse(&format!("{GOOD}[executor]\nblend = \"rtc\"\n")).unwrap();
        assert_eq!(rtc.executor.blend, Blend::Rtc);
    }

    #[test]
    fn bad_fields_are_named() {
        let cases = [
            (
                GOOD.replace("robot_id = \"r1\"", "robot_id = \"r 1\""),
                "robot_id",
            ),
            (
                format!("{GOOD}[control]\nrate_hz = -3.0\n"),
                "control.rate_hz",
            ),
            (
                format!("{GOOD}[executor]\nblend = \"crossfade\"\nblend_steps = 0\n"),
                "executor.blend_steps",
            ),
            (
                format!("{GOOD}[requester]\nservice = \"a/b\"\n"),
                "requester.service",
            ),
            (
                format!("{GOOD}[safety]\nvelocity_scale = 2.0\n"),
                "safety.velocity_scale",
            ),
            (
                format!("{GOOD}[[safety.joints]]\nname = \"left_joint1\"\nvelocity_max = 9.0\n"),
                "safety.joints[0].velocity_max",
            ),
            (
                GOOD.replace("listen = [\"tcp/127.0.0.1:0\"]", "connect = [\"nonsense\"]"),
                "zenoh.connect",
            ),
            (
                format!("{GOOD}[cameras]\nrate_hz = 0.0\n"),
                "cameras.rate_hz",
            ),
        ];
        for (text, field) in cases {
            let err = parse(&text).unwrap_err().to_string();
            assert!(
                err.starts_with("agent.toml") && err.contains(&format!("`{field}`")),
                "{field}: {err}"
            );
        }
        for (text, needle) in [
            (format!("{GOOD}[executor]\nblend = \"average\"\n"), "blend"),
            (format!("{GOOD}[executor]\nwatchdog = 3\n"), "watchdog"),
            (GOOD.replace("kind = \"sim\"", "kind = \"piper\""), "piper"),
            (format!("{GOOD}[control]\nrate_hz = \"fast\"\n"), "rate_hz"),
        ] {
            let err = parse(&text).unwrap_err().to_string();
            assert!(
                err.starts_with("agent.toml") && err.contains(needle),
                "{needle}: {err}"
            );
        }
        let err = parse(&GOOD.replace(
            "robot_id = \"r1\"",
            "robot_id = \"r1\"\nembodiment = \"nope.toml\"",
        ))
        .unwrap_err();
        assert!(
            err.to_string().contains("`embodiment`") && err.to_string().contains("nope.toml"),
            "{err}"
        );
    }

    #[test]
    fn paths_are_relative_to_the_file() {
        let c = AgentConfig::from_toml(GOOD, Path::new("/etc/rdt/agent.toml")).unwrap();
        assert_eq!(
            c.resolve_path(Path::new("peer.json5")),
            Path::new("/etc/rdt/peer.json5")
        );
        let err = AgentConfig::from_toml(
            &GOOD.replace(
                "robot_id = \"r1\"",
                "robot_id = \"r1\"\nembodiment = \"e.toml\"",
            ),
            Path::new("/etc/rdt/agent.toml"),
        )
        .unwrap()
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("/etc/rdt/e.toml"), "{err}");
    }

    #[test]
    fn shipped_configs_are_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                AgentConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 1);
    }
}
