//! Training samples from recorded sessions, exactly as the policy sees them at inference.
//!
//! A session (from `collect` or any live recording that has commands) is read into per-topic
//! time series on the robot's clock (each message's header stamp). Every control tick the agent
//! ran becomes one sample: the state read that tick, the two newest frames of each camera at
//! that moment (t-1 and t, the agent's own `latest_two` rule), the instruction in force, and the
//! next 64 commands, mapped into the unified action space through the embodiment file; a window
//! that runs past the end of the segment repeats its last action, as the official pipeline pads.
//!
//! The sample is then built the way the service builds a request: an `InferenceRequest` message
//! goes through the service's own `Preparer` (validation, unified state and mask, JPEG decode,
//! pad-to-square, resize) and the service's own frozen encoders ([`ConditionEncoders`]). Nothing
//! is silently dropped: every tick that yields no sample is counted under a reason.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use policy_service::serve::config::ServeConfig;
use policy_service::serve::model::{ConditionEncoders, EncodedConditions, ModelError};
use policy_service::serve::request::{Embodiments, PreparedRequest, Preparer, RequestError};
use policy_service::train::{NullConditions, TrainSample};
use schemas::codec::{decode_bytes, DecodeError};
use schemas::embodiment::Embodiment;
use schemas::keys::Key;
use schemas::messages::{
    AgentStatus, CameraImage, CommandSource, Header, InferenceRequest, JointCommand, JointState,
    Mode,
};

use crate::record::reader::{End, FileRecord, ReadError, SessionReader};

/// Actions per sample: RDT's chunk length.
pub const HORIZON: usize = 64;

/// Why a dataset could not be built.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("{file}: {topic} message {index}: {source}")]
    Decode {
        file: PathBuf,
        topic: String,
        index: usize,
        source: DecodeError,
    },
    #[error("{file}: {what}")]
    Content { file: PathBuf, what: String },
    #[error("{file}: embodiment {name:?}: {message}")]
    Embodiment {
        file: PathBuf,
        name: String,
        message: String,
    },
    #[error("{file}: tick at {stamp_ns} ns: {source}")]
    Prepare {
        file: PathBuf,
        stamp_ns: u64,
        source: RequestError,
    },
    #[error("encoders: {0}")]
    Model(#[from] ModelError),
}

/// One camera frame as recorded.
#[derive(Debug, Clone)]
struct Frame {
    stamp_ns: u64,
    jpeg: Vec<u8>,
}

/// What a session holds that a sample needs, in stamp order per topic.
#[derive(Debug, Default)]
pub struct Recorded {
    pub path: PathBuf,
    pub robot: String,
    cameras: BTreeMap<String, Vec<Frame>>,
    states: Vec<(u64, Vec<f32>)>,
    commands: Vec<(u64, JointCommand)>,
    statuses: Vec<(u64, AgentStatus)>,
    /// The file's metadata records, by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Whether the file was closed properly (a cut file is read up to the cut).
    pub complete: bool,
}

impl Recorded {
    /// Reads every message the dataset uses; a message that does not decode is an error naming
    /// the file, topic and index (a corrupt demonstration must not train a policy quietly).
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let mut out = Recorded {
            path: path.to_path_buf(),
            ..Recorded::default()
        };
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        let mut reader = SessionReader::open(path)?;
        for record in reader.by_ref() {
            let m = match record {
                FileRecord::Metadata(md) => {
                    out.metadata.insert(md.name, md.metadata);
                    continue;
                }
                FileRecord::Message(m) => m,
            };
            let topic = m.channel.topic.clone();
            let index = counts.entry(topic.clone()).or_default();
            *index += 1;
            let err = |source| DatasetError::Decode {
                file: path.to_path_buf(),
                topic: topic.clone(),
                index: *index - 1,
                source,
            };
            let Ok(key) = Key::parse(&topic) else {
                continue;
            };
            let t = m.publish_time;
            match key {
                Key::Camera { robot, camera } => {
                    let img = decode_bytes::<foxglove::messages::CompressedImage>(&m.data)
                        .map_err(err)?;
                    out.robot = robot;
                    out.cameras.entry(camera).or_default().push(Frame {
                        stamp_ns: t,
                        jpeg: img.data.to_vec(),
                    });
                }
                Key::JointState { robot } => {
                    let js = decode_bytes::<JointState>(&m.data).map_err(err)?;
                    out.robot = robot;
                    out.states.push((t, js.position));
                }
                Key::Command { .. } => {
                    let jc = decode_bytes::<JointCommand>(&m.data).map_err(err)?;
                    out.commands.push((t, jc));
                }
                Key::Status { .. } => {
                    let s = decode_bytes::<AgentStatus>(&m.data).map_err(err)?;
                    out.statuses.push((t, s));
                }
                _ => {}
            }
        }
        out.complete = *reader.end() == End::Complete;
        for frames in out.cameras.values_mut() {
            frames.sort_by_key(|f| f.stamp_ns);
        }
        out.states.sort_by_key(|s| s.0);
        out.commands.sort_by_key(|c| c.0);
        out.statuses.sort_by_key(|s| s.0);
        Ok(out)
    }

    /// The embodiment the agent reported (every status names it).
    pub fn embodiment_name(&self) -> Option<&str> {
        self.statuses
            .iter()
            .map(|(_, s)| s.embodiment.as_str())
            .find(|e| !e.is_empty())
    }

    /// How far each joint was commanded over the session: the sum of |change| between
    /// consecutive commands, native joint order.
    pub fn commanded_path(&self) -> Vec<f64> {
        let mut path: Vec<f64> = Vec::new();
        for pair in self.commands.windows(2) {
            let (a, b) = (&pair[0].1.position, &pair[1].1.position);
            path.resize(path.len().max(a.len().min(b.len())), 0.0);
            for (p, (x, y)) in path.iter_mut().zip(a.iter().zip(b)) {
                *p += f64::from((y - x).abs());
            }
        }
        path
    }

    /// Whether the file's `episode` record (written by `collect` and `eval`) marks it failed.
    pub fn failed_episode(&self) -> bool {
        self.metadata
            .get(crate::collect::EPISODE_METADATA)
            .and_then(|m| m.get("success"))
            .is_some_and(|s| s == "false")
    }

    /// The control rate the agent reported.
    pub fn control_hz(&self) -> Option<f32> {
        self.statuses
            .iter()
            .map(|(_, s)| s.rate_hz)
            .find(|&r| r.is_finite() && r > 0.0)
    }

    /// Every `stride`-th tick the agent ran a policy (or the expert) with an instruction in
    /// force, as the agent asked the policy about it: the request it would have sent and the
    /// commands it executed next. Ticks that give none are counted in `report` under a reason,
    /// and the `t` frames' lag behind their tick is summarised there.
    pub fn ticks(
        &self,
        embodiment: &Embodiment,
        control_hz: f32,
        stride: usize,
        report: &mut SessionReport,
    ) -> Vec<RecordedTick> {
        let mut lags: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut out = Vec::new();
        let mut kept = 0usize;
        for seg in running_segments(self, report) {
            for k in seg.clone() {
                let stamp = self.commands[k].0;
                let Some(state) = Recorded::at(&self.states, stamp) else {
                    *report
                        .skipped
                        .entry(SkipReason::NoState.name())
                        .or_default() += 1;
                    continue;
                };
                let status = Recorded::at(&self.statuses, stamp);
                let instruction = status.map(|s| s.instruction.clone()).unwrap_or_default();
                if instruction.is_empty() {
                    *report
                        .skipped
                        .entry(SkipReason::NoInstruction.name())
                        .or_default() += 1;
                    continue;
                }
                if !kept.is_multiple_of(stride.max(1)) {
                    kept += 1;
                    *report.skipped.entry(SkipReason::Stride.name()).or_default() += 1;
                    continue;
                }
                kept += 1;
                let executed: Vec<f32> = (0..HORIZON)
                    .flat_map(|i| {
                        let j = (k + i).min(seg.end - 1);
                        self.commands[j].1.position.clone()
                    })
                    .collect();
                let images = frames_at(self, embodiment, stamp, &mut lags);
                out.push(RecordedTick {
                    index: k,
                    request: InferenceRequest {
                        header: Some(Header::new(&self.robot, k as u64, stamp)),
                        request_id: k as u64 + 1,
                        embodiment: embodiment.name.clone(),
                        state: state.clone(),
                        state_stamp_ns: stamp,
                        control_hz,
                        instruction,
                        images,
                        ..Default::default()
                    },
                    executed,
                });
            }
        }
        report.frame_lag_ms = lags
            .into_iter()
            .map(|(cam, v)| {
                let q = schemas::stats::quantiles(&v, &[0.5, 1.0]).unwrap_or_default();
                (
                    cam,
                    (
                        q.first().copied().unwrap_or(0.0),
                        q.get(1).copied().unwrap_or(0.0),
                    ),
                )
            })
            .collect();
        out
    }

    /// The newest entry of `series` stamped at or before `t`.
    fn at<T>(series: &[(u64, T)], t: u64) -> Option<&T> {
        let n = series.partition_point(|(s, _)| *s <= t);
        n.checked_sub(1).map(|i| &series[i].1)
    }
}

/// One recorded tick: what the agent would have asked the policy, and what it then did.
#[derive(Debug, Clone)]
pub struct RecordedTick {
    /// Index of the tick's command in the session.
    pub index: usize,
    /// The request the agent's requester would have sent at this tick.
    pub request: InferenceRequest,
    /// The next [`HORIZON`] commands executed, native joint order (`HORIZON x dof`), the tail
    /// past the end of the running segment repeating the last command.
    pub executed: Vec<f32>,
}

/// Why a recorded tick gave no sample (counted, never silent).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum SkipReason {
    /// The agent was not running (idle, paused, stopped, homing, e-stop) or no status yet.
    NotRunning,
    /// Homing or e-stop commands are not demonstrations.
    NotPolicyCommand,
    /// No state had been read yet.
    NoState,
    /// No instruction was in force.
    NoInstruction,
    /// `stride` left it out.
    Stride,
    /// The file's `episode` record says the episode failed: a failed demonstration does not
    /// teach the task.
    FailedEpisode,
}

impl SkipReason {
    pub fn name(self) -> &'static str {
        match self {
            SkipReason::NotRunning => "not_running",
            SkipReason::NotPolicyCommand => "not_policy_command",
            SkipReason::NoState => "no_state",
            SkipReason::NoInstruction => "no_instruction",
            SkipReason::Stride => "stride",
            SkipReason::FailedEpisode => "failed_episode",
        }
    }
}

/// How a session was turned into samples.
#[derive(Debug, Clone, Default)]
pub struct SessionReport {
    pub file: PathBuf,
    /// The embodiment the agent reported, which mapped the session's states and commands.
    pub embodiment: String,
    pub ticks: usize,
    pub samples: usize,
    pub skipped: BTreeMap<&'static str, usize>,
    /// Frames older than their tick, per camera: how far the `t` frame lags the state, in ms
    /// (p50, max), the sub-tick differences nearest-earlier resampling introduces.
    pub frame_lag_ms: BTreeMap<String, (f64, f64)>,
}

/// Samples of one session (one file is one split unit: validation holds out whole files).
#[derive(Debug)]
pub struct SessionSamples {
    pub report: SessionReport,
    pub samples: Vec<TrainSample>,
}

/// One tick's inputs before encoding.
struct Pending {
    request: PreparedRequest,
    state_mask: Vec<f32>,
    actions: Vec<f32>,
}

/// Builds samples with one service config's preprocessing and frozen encoders.
pub struct SampleBuilder {
    preparer: Preparer,
    encoders: ConditionEncoders,
    /// Keep every `stride`-th tick (1 = all).
    pub stride: usize,
    /// Encoder batch size.
    pub batch: usize,
}

impl SampleBuilder {
    /// The preprocessing and encoders `cfg` serves with, shaped for the model it names.
    pub fn new(cfg: &ServeConfig) -> Result<Self, DatasetError> {
        let encoders = ConditionEncoders::from_config(cfg)?;
        let embodiments =
            Embodiments::load(&cfg.embodiments).map_err(|e| DatasetError::Content {
                file: e.path.clone(),
                what: e.to_string(),
            })?;
        let preparer = Preparer::new(
            embodiments,
            cfg.limits.clone(),
            encoders.image_preprocessor().clone(),
            0,
        );
        Ok(SampleBuilder {
            preparer,
            encoders,
            stride: 1,
            batch: 32,
        })
    }

    /// What condition dropout substitutes: the empty instruction and the grey missing-camera
    /// frames, through the same encoders.
    pub fn null_conditions(&self, embodiment: &str) -> Result<NullConditions, DatasetError> {
        let e = self
            .preparer
            .embodiments
            .get(embodiment)
            .cloned()
            .ok_or_else(|| DatasetError::Content {
                file: PathBuf::new(),
                what: format!("embodiment {embodiment:?} is not known to the service config"),
            })?;
        let req = InferenceRequest {
            header: Some(Header::new("dataset", 0, 1)),
            embodiment: e.name.clone(),
            state: e.home_state(),
            state_stamp_ns: 1,
            control_hz: e.control_hz as f32,
            instruction: String::new(),
            images: e
                .cameras
                .iter()
                .flat_map(|c| {
                    (0..2).map(move |h| CameraImage {
                        camera: c.clone(),
                        history_index: h,
                        missing: true,
                        ..Default::default()
                    })
                })
                .collect(),
            ..Default::default()
        };
        let prepared =
            self.preparer
                .prepare(req, 1, 0)
                .map_err(|source| DatasetError::Prepare {
                    file: PathBuf::new(),
                    stamp_ns: 0,
                    source,
                })?;
        let EncodedConditions {
            img_tokens,
            lang_tokens,
            lang_len,
        } = self
            .encoders
            .encode(&[&prepared])?
            .pop()
            .ok_or_else(|| DatasetError::Content {
                file: PathBuf::new(),
                what: "the encoders returned nothing".into(),
            })?;
        Ok(NullConditions {
            img_tokens,
            lang_tokens,
            lang_len,
        })
    }

    /// Every sample of one session file.
    pub fn session(&self, path: &Path) -> Result<SessionSamples, DatasetError> {
        let rec = Recorded::read(path)?;
        let content = |what: String| DatasetError::Content {
            file: path.to_path_buf(),
            what,
        };
        let name = rec
            .embodiment_name()
            .ok_or_else(|| content("no agent status names the embodiment".into()))?
            .to_string();
        let embodiment: Arc<Embodiment> = self
            .preparer
            .embodiments
            .get(&name)
            .cloned()
            .ok_or_else(|| DatasetError::Embodiment {
                file: path.to_path_buf(),
                name: name.clone(),
                message: format!(
                    "not known to the service config (known: {})",
                    self.preparer.embodiments.names().join(", ")
                ),
            })?;
        let control_hz = rec.control_hz().unwrap_or(embodiment.control_hz as f32);
        let mut report = SessionReport {
            file: path.to_path_buf(),
            embodiment: name.clone(),
            ticks: rec.commands.len(),
            ..SessionReport::default()
        };
        if rec.failed_episode() {
            report
                .skipped
                .insert(SkipReason::FailedEpisode.name(), rec.commands.len());
            return Ok(SessionSamples {
                report,
                samples: Vec::new(),
            });
        }
        let mut pending = Vec::new();
        for tick in rec.ticks(&embodiment, control_hz, self.stride, &mut report) {
            let stamp = tick.request.state_stamp_ns;
            let actions = embodiment
                .native_to_unified_chunk(&tick.executed)
                .map_err(|e| content(format!("commands at {stamp} ns: {e}")))?;
            let request = self
                .preparer
                .prepare(tick.request, 1, 0)
                .map_err(|source| DatasetError::Prepare {
                    file: path.to_path_buf(),
                    stamp_ns: stamp,
                    source,
                })?;
            pending.push(Pending {
                state_mask: request.mask.clone(),
                request,
                actions,
            });
        }
        let mut samples = Vec::with_capacity(pending.len());
        for group in pending.chunks(self.batch.max(1)) {
            let refs: Vec<&PreparedRequest> = group.iter().map(|p| &p.request).collect();
            let encoded = self.encoders.encode(&refs)?;
            for (p, e) in group.iter().zip(encoded) {
                samples.push(TrainSample {
                    img_tokens: e.img_tokens,
                    lang_tokens: e.lang_tokens,
                    lang_len: e.lang_len,
                    state: p.request.unified_state.clone(),
                    state_mask: p.state_mask.clone(),
                    actions: p.actions.clone(),
                    ctrl_freq: p.request.control_hz,
                });
            }
        }
        report.samples = samples.len();
        Ok(SessionSamples { report, samples })
    }
}

/// Index ranges of consecutive commands issued while the agent was running a policy (or the
/// expert): a sample's action window never crosses out of its segment.
fn running_segments(rec: &Recorded, report: &mut SessionReport) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start: Option<usize> = None;
    let mut episode = None;
    for (k, (stamp, cmd)) in rec.commands.iter().enumerate() {
        let status = Recorded::at(&rec.statuses, *stamp);
        let running = status.is_some_and(|s| s.mode == Mode::Running as i32);
        let policy = !matches!(
            CommandSource::try_from(cmd.source),
            Ok(CommandSource::Home | CommandSource::Estop)
        );
        let this_episode = status.map(|s| s.episode_id);
        let ok = running && policy;
        if !running {
            *report
                .skipped
                .entry(SkipReason::NotRunning.name())
                .or_default() += 1;
        } else if !policy {
            *report
                .skipped
                .entry(SkipReason::NotPolicyCommand.name())
                .or_default() += 1;
        }
        let boundary = ok && start.is_some() && this_episode != episode;
        if (!ok || boundary) && start.is_some() {
            out.push(start.take().unwrap_or(0)..k);
        }
        if ok && start.is_none() {
            start = Some(k);
            episode = this_episode;
        }
    }
    if let Some(s) = start {
        out.push(s..rec.commands.len());
    }
    out
}

/// Each camera's two newest frames at `t` (the t frame is the newest stamped at or before it),
/// as the agent's request would carry them; a camera with no frame yet is marked missing.
fn frames_at(
    rec: &Recorded,
    embodiment: &Embodiment,
    t: u64,
    lags: &mut BTreeMap<String, Vec<f64>>,
) -> Vec<CameraImage> {
    let mut out = Vec::with_capacity(2 * embodiment.cameras.len());
    for cam in &embodiment.cameras {
        let frames = rec.cameras.get(cam).map(Vec::as_slice).unwrap_or(&[]);
        let n = frames.partition_point(|f| f.stamp_ns <= t);
        let newest = n.checked_sub(1).map(|i| &frames[i]);
        let older = n.checked_sub(2).map(|i| &frames[i]);
        if let Some(f) = newest {
            lags.entry(cam.clone())
                .or_default()
                .push((t - f.stamp_ns) as f64 * 1e-6);
        }
        for (h, f) in [(0u32, older), (1, newest)] {
            out.push(match f {
                Some(f) => CameraImage {
                    camera: cam.clone(),
                    history_index: h,
                    missing: false,
                    stamp_ns: f.stamp_ns,
                    format: "jpeg".into(),
                    data: f.jpeg.clone(),
                },
                None => CameraImage {
                    camera: cam.clone(),
                    history_index: h,
                    missing: true,
                    ..Default::default()
                },
            });
        }
    }
    out
}

/// Samples from every session file under `paths` (files, or folders searched for `.mcap`).
pub fn session_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, DatasetError> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let rd = std::fs::read_dir(p).map_err(|e| DatasetError::Content {
                file: p.clone(),
                what: e.to_string(),
            })?;
            let mut files: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "mcap"))
                .collect();
            files.sort();
            out.extend(files);
        } else if p.is_file() {
            out.push(p.clone());
        } else {
            return Err(DatasetError::Content {
                file: p.clone(),
                what: "no such file or folder".into(),
            });
        }
    }
    if out.is_empty() {
        return Err(DatasetError::Content {
            file: paths.first().cloned().unwrap_or_default(),
            what: "no .mcap session files".into(),
        });
    }
    Ok(out)
}
