//! Training samples from recorded sessions and datasets, exactly as the policy sees them at
//! inference.
//!
//! A session (from `collect` or any live recording that has commands) is read into per-topic
//! time series on the robot's clock (each message's header stamp) and cut into [`Episode`]s:
//! each running segment with one instruction, one row per control tick the agent ran, holding
//! the state read that tick, the command executed and each camera's nearest earlier frame. A
//! LeRobotDataset or an HDF5 episode ([`crate::formats`]) becomes the same rows. Every row then
//! becomes one sample: the row's state, the t-1 and t frames of each camera (the previous row's
//! and this row's, the official loader's history), the instruction, and the next 64 actions,
//! mapped into the unified action space through the embodiment file; a window that runs past
//! the end of the episode repeats its last action, as the official pipeline pads.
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
    ActionChunk, AgentStatus, CameraImage, CommandSource, Header, InferenceRequest, JointCommand,
    JointState, Mode,
};

use crate::formats::{self, FormatError};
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
    /// A LeRobotDataset or HDF5 episode that could not be read (boxed: it is large).
    #[error(transparent)]
    Format(Box<FormatError>),
}

impl From<FormatError> for DatasetError {
    fn from(e: FormatError) -> Self {
        match e {
            FormatError::Dataset(d) => d,
            other => DatasetError::Format(Box::new(other)),
        }
    }
}

/// One camera frame as recorded (shared: consecutive rows often hold the same frame).
#[derive(Debug, Clone)]
pub struct Frame {
    /// Capture stamp on the robot's clock.
    pub stamp_ns: u64,
    pub jpeg: Arc<[u8]>,
}

/// One control tick of an episode: what the agent read and commanded, and each camera's newest
/// frame at that moment (nearest earlier), in the embodiment's camera order.
#[derive(Debug, Clone)]
pub struct Row {
    /// The tick's index in its source (a session's command index, or a dataset's frame index).
    pub index: usize,
    /// The tick on the robot's clock.
    pub stamp_ns: u64,
    /// Native joint positions, state units.
    pub state: Vec<f32>,
    /// The native command executed at this tick.
    pub action: Vec<f32>,
    /// `None`: that camera had no frame yet.
    pub frames: Vec<Option<Frame>>,
}

/// One episode on the control-rate grid (one row per tick, one instruction): the form every
/// source takes, a session's running segment as much as a LeRobotDataset episode or an HDF5
/// file, so all of them become samples through [`Episode::ticks`].
#[derive(Debug, Clone)]
pub struct Episode {
    /// The file it came from.
    pub source: PathBuf,
    /// The robot that recorded it (`dataset` for an imported one).
    pub robot: String,
    pub embodiment: String,
    pub control_hz: f32,
    pub instruction: String,
    /// Camera names, the order of each row's `frames`.
    pub cameras: Vec<String>,
    pub rows: Vec<Row>,
}

/// Which rows of an episode become samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickSampling {
    /// Every `stride`-th row (1 = all), counted across a source's episodes.
    pub stride: usize,
    /// Besides, every row of each episode's first `dense_first_s` seconds: where a policy
    /// decides which cube and which arm, a short stretch the stride would otherwise thin.
    pub dense_first_s: f32,
    /// Only rows of each episode's first `only_first_s` seconds (`None`: the whole episode).
    pub only_first_s: Option<f32>,
}

impl TickSampling {
    /// Every `stride`-th row and nothing more.
    pub fn every(stride: usize) -> Self {
        TickSampling {
            stride,
            dense_first_s: 0.0,
            only_first_s: None,
        }
    }
}

impl Episode {
    /// The rows `sampling` keeps (the stride counting on from `kept`, the rows earlier
    /// episodes of the source already passed) as the request the agent's requester would have
    /// sent and the next [`HORIZON`] actions, the tail past the episode's end repeating its
    /// last action (as the official pipeline pads). The t-1 frame is the previous row's frame,
    /// the first row's own for the first row (the official loader's padding).
    pub fn ticks(
        &self,
        sampling: TickSampling,
        kept: &mut usize,
        report: &mut SessionReport,
    ) -> Vec<RecordedTick> {
        let n = self.rows.len();
        let rows_in =
            |s: f32| (f64::from(s.max(0.0)) * f64::from(self.control_hz)).round() as usize;
        let dense = rows_in(sampling.dense_first_s);
        let window = sampling.only_first_s.map_or(usize::MAX, rows_in);
        let mut out = Vec::new();
        for (k, row) in self.rows.iter().enumerate() {
            let take = k < dense || kept.is_multiple_of(sampling.stride.max(1));
            *kept += 1;
            let skip = if k >= window {
                Some(SkipReason::AfterWindow)
            } else {
                (!take).then_some(SkipReason::Stride)
            };
            if let Some(reason) = skip {
                *report.skipped.entry(reason.name()).or_default() += 1;
                continue;
            }
            let executed: Vec<f32> = (0..HORIZON)
                .flat_map(|i| self.rows[(k + i).min(n - 1)].action.iter().copied())
                .collect();
            let previous = &self.rows[k.saturating_sub(1)];
            let mut images = Vec::with_capacity(2 * self.cameras.len());
            for (c, cam) in self.cameras.iter().enumerate() {
                let newest = row.frames.get(c).and_then(Option::as_ref);
                let older = previous.frames.get(c).and_then(Option::as_ref).or(newest);
                for (h, f) in [(0u32, older), (1, newest)] {
                    images.push(camera_image(cam, h, f));
                }
            }
            out.push(RecordedTick {
                index: row.index,
                request: InferenceRequest {
                    header: Some(Header::new(&self.robot, row.index as u64, row.stamp_ns)),
                    request_id: row.index as u64 + 1,
                    embodiment: self.embodiment.clone(),
                    state: row.state.clone(),
                    state_stamp_ns: row.stamp_ns,
                    control_hz: self.control_hz,
                    instruction: self.instruction.clone(),
                    images,
                    ..Default::default()
                },
                executed,
            });
        }
        out
    }
}

/// A recorded frame as a request carries it, or the missing-camera marker.
fn camera_image(camera: &str, history_index: u32, frame: Option<&Frame>) -> CameraImage {
    match frame {
        Some(f) => CameraImage {
            camera: camera.to_string(),
            history_index,
            missing: false,
            stamp_ns: f.stamp_ns,
            format: "jpeg".into(),
            data: f.jpeg.to_vec(),
        },
        None => CameraImage {
            camera: camera.to_string(),
            history_index,
            missing: true,
            ..Default::default()
        },
    }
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
    /// Each frame's bytes by (camera, capture stamp): how a recorded request names its frames.
    captured: BTreeMap<(String, u64), Arc<[u8]>>,
    /// The requests the agent sent (image bytes left out) and the chunks it accepted.
    requests: Vec<InferenceRequest>,
    chunks: Vec<ActionChunk>,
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
                    let jpeg: Arc<[u8]> = Arc::from(&img.data[..]);
                    if let Some(captured) = img.timestamp {
                        out.captured
                            .insert((camera.clone(), captured.total_nanos()), jpeg.clone());
                    }
                    out.cameras
                        .entry(camera)
                        .or_default()
                        .push(Frame { stamp_ns: t, jpeg });
                }
                Key::Request { .. } => {
                    out.requests
                        .push(decode_bytes::<InferenceRequest>(&m.data).map_err(err)?);
                }
                Key::Chunk { .. } => {
                    out.chunks
                        .push(decode_bytes::<ActionChunk>(&m.data).map_err(err)?);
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

    /// The session's episodes on its control ticks: each running segment (policy or expert
    /// commands while the agent ran, one agent episode), cut where the instruction changes.
    /// Each row is one command tick with the state and every camera's newest frame at or before
    /// it (nearest earlier); ticks without a state or an instruction are counted in `report`,
    /// and the frames' lag behind their tick is summarised there.
    pub fn episodes(
        &self,
        embodiment: &Embodiment,
        control_hz: f32,
        report: &mut SessionReport,
    ) -> Vec<Episode> {
        let mut lags: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut out: Vec<Episode> = Vec::new();
        for seg in running_segments(self, report) {
            let mut current: Option<Episode> = None;
            for k in seg {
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
                if current
                    .as_ref()
                    .is_some_and(|e| e.instruction != instruction)
                {
                    out.extend(current.take());
                }
                let episode = current.get_or_insert_with(|| Episode {
                    source: self.path.clone(),
                    robot: self.robot.clone(),
                    embodiment: embodiment.name.clone(),
                    control_hz,
                    instruction,
                    cameras: embodiment.cameras.clone(),
                    rows: Vec::new(),
                });
                let frames = embodiment
                    .cameras
                    .iter()
                    .map(|cam| {
                        let frames = self.cameras.get(cam).map(Vec::as_slice).unwrap_or(&[]);
                        let n = frames.partition_point(|f| f.stamp_ns <= stamp);
                        let f = n.checked_sub(1).map(|i| frames[i].clone());
                        if let Some(f) = &f {
                            lags.entry(cam.clone())
                                .or_default()
                                .push((stamp - f.stamp_ns) as f64 * 1e-6);
                        }
                        f
                    })
                    .collect();
                episode.rows.push(Row {
                    index: k,
                    stamp_ns: stamp,
                    state: state.clone(),
                    action: self.commands[k].1.position.clone(),
                    frames,
                });
            }
            out.extend(current);
        }
        report.frame_lag_ms = lags
            .into_iter()
            .map(|(cam, v)| (cam, p50_max(&v)))
            .collect();
        out
    }

    /// The ticks of [`Recorded::episodes`] that `sampling` keeps, as the agent asked the policy
    /// about them: the request it would have sent and the commands it executed next.
    pub fn ticks(
        &self,
        embodiment: &Embodiment,
        control_hz: f32,
        sampling: TickSampling,
        report: &mut SessionReport,
    ) -> Vec<RecordedTick> {
        let mut kept = 0;
        self.episodes(embodiment, control_hz, report)
            .iter()
            .flat_map(|e| e.ticks(sampling, &mut kept, report))
            .collect()
    }

    /// Each request the agent sent and accepted a chunk for, rebuilt as it went out (its frames'
    /// bytes found on the camera keys by capture stamp) with the seed the service sampled it
    /// with, beside the chunk the agent accepted. Requests that cannot be rebuilt exactly are
    /// counted in `skipped` by reason, never replayed approximately: `no_accepted_chunk`,
    /// `seed_not_recorded` (a service that does not echo its seed), `frame_before_recording`
    /// (the request's frame predates the recording) and `frame_not_recorded` (a gap in it).
    pub fn answered_requests(
        &self,
        skipped: &mut BTreeMap<String, usize>,
    ) -> Vec<(InferenceRequest, ActionChunk)> {
        let mut skip = |reason: &str| *skipped.entry(reason.to_string()).or_default() += 1;
        // Request ids start again with each agent run a recording spans; the observation
        // stamp the chunk echoes tells the runs apart.
        let chunks: BTreeMap<(u64, u64), &ActionChunk> = (self.chunks.iter())
            .map(|c| ((c.request_id, c.state_stamp_ns), c))
            .collect();
        let mut out = Vec::new();
        'requests: for request in &self.requests {
            let Some(chunk) = chunks.get(&(request.request_id, request.state_stamp_ns)) else {
                skip("no_accepted_chunk");
                continue;
            };
            if chunk.noise_seed == 0 {
                skip("seed_not_recorded");
                continue;
            }
            let mut request = request.clone();
            for image in request.images.iter_mut().filter(|i| !i.missing) {
                let key = (image.camera.clone(), image.stamp_ns);
                if let Some(jpeg) = self.captured.get(&key) {
                    image.data = jpeg.to_vec();
                    continue;
                }
                // A frame captured before the recorder's first one of that camera is expected
                // at the start; one missing inside the recording is a loss.
                let first = (self.captured.range((key.0.clone(), 0)..).next())
                    .filter(|((camera, _), _)| *camera == key.0)
                    .map(|((_, stamp), _)| *stamp);
                skip(match first {
                    Some(first) if first < key.1 => "frame_not_recorded",
                    _ => "frame_before_recording",
                });
                continue 'requests;
            }
            request.noise_seed = chunk.noise_seed;
            // Replayed now, the recorded deadlines mean nothing: the service must answer.
            request.queue_dry_in_ns = None;
            request.give_up_in_ns = 0;
            out.push((request, (*chunk).clone()));
        }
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
    /// Past the window of each episode's first seconds that was asked for.
    AfterWindow,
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
            SkipReason::AfterWindow => "after_window",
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
    /// Which ticks become samples (default: all).
    pub sampling: TickSampling,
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
            sampling: TickSampling::every(1),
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
        let (episodes, report) = session_episodes(path, &self.preparer.embodiments)?;
        self.samples(&episodes, report)
    }

    /// The samples of one split unit (a session file, a LeRobotDataset episode, an HDF5 file):
    /// its episodes' ticks through the service's preprocessing and encoders, the actions mapped
    /// into the unified space through the embodiment file.
    pub fn samples(
        &self,
        episodes: &[Episode],
        mut report: SessionReport,
    ) -> Result<SessionSamples, DatasetError> {
        let mut pending = Vec::new();
        let mut kept = 0;
        for episode in episodes {
            let embodiment = self.embodiment(episode)?;
            let content = |what: String| DatasetError::Content {
                file: episode.source.clone(),
                what,
            };
            for tick in episode.ticks(self.sampling, &mut kept, &mut report) {
                let stamp = tick.request.state_stamp_ns;
                let actions = embodiment
                    .native_to_unified_chunk(&tick.executed)
                    .map_err(|e| content(format!("actions at tick {}: {e}", tick.index)))?;
                let request = self
                    .preparer
                    .prepare(tick.request, 1, 0)
                    .map_err(|source| DatasetError::Prepare {
                        file: episode.source.clone(),
                        stamp_ns: stamp,
                        source,
                    })?;
                pending.push(Pending {
                    state_mask: request.mask.clone(),
                    request,
                    actions,
                });
            }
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

    /// The embodiment file an episode names, as the service config knows it.
    fn embodiment(&self, episode: &Episode) -> Result<Arc<Embodiment>, DatasetError> {
        self.preparer
            .embodiments
            .get(&episode.embodiment)
            .cloned()
            .ok_or_else(|| DatasetError::Embodiment {
                file: episode.source.clone(),
                name: episode.embodiment.clone(),
                message: format!(
                    "not known to the service config (known: {})",
                    self.preparer.embodiments.names().join(", ")
                ),
            })
    }

    /// The embodiments the samples are mapped with.
    pub fn embodiments(&self) -> &Embodiments {
        &self.preparer.embodiments
    }

    /// The samples of a source, one [`SessionSamples`] per split unit (a session file, a
    /// LeRobotDataset episode, an HDF5 file).
    pub fn source(&self, source: &Source) -> Result<Vec<SessionSamples>, DatasetError> {
        let embodiments = &self.preparer.embodiments;
        match source {
            Source::Session(p) => Ok(vec![self.session(p)?]),
            Source::LeRobot(dir) => formats::lerobot::read(dir, embodiments)?
                .into_iter()
                .map(|(episodes, report)| self.samples(&episodes, report))
                .collect(),
            Source::Hdf5(p) => {
                let (episodes, report) = formats::hdf5::read(p, embodiments)?;
                Ok(vec![self.samples(&episodes, report)?])
            }
        }
    }
}

/// One place training samples come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// A recorded session (`.mcap`).
    Session(PathBuf),
    /// A LeRobotDataset v3.0 folder (it has `meta/info.json`).
    LeRobot(PathBuf),
    /// One RDT / ALOHA HDF5 episode file.
    Hdf5(PathBuf),
}

/// What `train --data PATH...` reads: a `.hdf5` file is an episode, any other file a session;
/// a folder is a LeRobotDataset if it has `meta/info.json`, else its `.mcap` sessions and
/// every `.hdf5` episode below it.
pub fn sources(paths: &[PathBuf]) -> Result<Vec<Source>, DatasetError> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() && formats::lerobot::is_dataset(p) {
            out.push(Source::LeRobot(p.clone()));
        } else if p.is_dir() {
            let sessions = session_files(std::slice::from_ref(p)).unwrap_or_default();
            let episodes = formats::hdf5::episode_files(p)?;
            if sessions.is_empty() && episodes.is_empty() {
                return Err(DatasetError::Content {
                    file: p.clone(),
                    what: "no .mcap sessions, .hdf5 episodes or LeRobotDataset (meta/info.json)"
                        .into(),
                });
            }
            out.extend(sessions.into_iter().map(Source::Session));
            out.extend(episodes.into_iter().map(Source::Hdf5));
        } else if p.extension().is_some_and(|x| x == "hdf5") {
            out.push(Source::Hdf5(p.clone()));
        } else {
            out.extend(
                session_files(std::slice::from_ref(p))?
                    .into_iter()
                    .map(Source::Session),
            );
        }
    }
    Ok(out)
}

/// A session file's episodes and how they were cut: an episode file marked failed gives none
/// (counted as `failed_episode`), a failed demonstration does not teach the task.
pub fn session_episodes(
    path: &Path,
    embodiments: &Embodiments,
) -> Result<(Vec<Episode>, SessionReport), DatasetError> {
    let rec = Recorded::read(path)?;
    let name = rec
        .embodiment_name()
        .ok_or_else(|| DatasetError::Content {
            file: path.to_path_buf(),
            what: "no agent status names the embodiment".into(),
        })?
        .to_string();
    let embodiment = embodiments
        .get(&name)
        .cloned()
        .ok_or_else(|| DatasetError::Embodiment {
            file: path.to_path_buf(),
            name: name.clone(),
            message: format!("not known (known: {})", embodiments.names().join(", ")),
        })?;
    let control_hz = rec.control_hz().unwrap_or(embodiment.control_hz as f32);
    let mut report = SessionReport {
        file: path.to_path_buf(),
        embodiment: name,
        ticks: rec.commands.len(),
        ..SessionReport::default()
    };
    if rec.failed_episode() {
        report
            .skipped
            .insert(SkipReason::FailedEpisode.name(), rec.commands.len());
        return Ok((Vec::new(), report));
    }
    let episodes = rec.episodes(&embodiment, control_hz, &mut report);
    Ok((episodes, report))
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

/// The median and the maximum of `v` (zeros when empty).
pub fn p50_max(v: &[f64]) -> (f64, f64) {
    let q = schemas::stats::quantiles(v, &[0.5, 1.0]).unwrap_or_default();
    (
        q.first().copied().unwrap_or(0.0),
        q.get(1).copied().unwrap_or(0.0),
    )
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The dense head is per episode and on top of the stride, which keeps counting across
    /// episodes as before.
    #[test]
    fn dense_first_seconds_keep_every_tick_of_each_episode_head() {
        let episode = |rows: usize| Episode {
            source: PathBuf::from("e.mcap"),
            robot: "r".into(),
            embodiment: "aloha".into(),
            control_hz: 10.0,
            instruction: "lift".into(),
            cameras: Vec::new(),
            rows: (0..rows)
                .map(|index| Row {
                    index,
                    stamp_ns: index as u64,
                    state: vec![0.0],
                    action: vec![index as f32],
                    frames: Vec::new(),
                })
                .collect(),
        };
        let sampling = TickSampling {
            stride: 4,
            dense_first_s: 0.3,
            only_first_s: None,
        };
        let (mut kept, mut report) = (0, SessionReport::default());
        let first: Vec<usize> = episode(10)
            .ticks(sampling, &mut kept, &mut report)
            .iter()
            .map(|t| t.index)
            .collect();
        assert_eq!(first, [0, 1, 2, 4, 8]);
        // The second episode starts at kept = 10: its stride rows are 2 and 6 (kept 12, 16).
        let second: Vec<usize> = episode(8)
            .ticks(sampling, &mut kept, &mut report)
            .iter()
            .map(|t| t.index)
            .collect();
        assert_eq!(second, [0, 1, 2, 6]);
        assert_eq!(report.skipped.get("stride"), Some(&9));
        let (mut kept, mut plain) = (0, SessionReport::default());
        let strided = episode(10).ticks(TickSampling::every(4), &mut kept, &mut plain);
        assert_eq!(
            strided.iter().map(|t| t.index).collect::<Vec<_>>(),
            [0, 4, 8]
        );
    }

    #[test]
    fn answered_requests_pair_each_request_with_its_own_chunk_across_agent_runs() {
        let image = |stamp_ns| CameraImage {
            camera: "exterior".into(),
            stamp_ns,
            format: "jpeg".into(),
            ..Default::default()
        };
        let request = |stamp_ns| InferenceRequest {
            request_id: 1,
            state_stamp_ns: stamp_ns,
            images: vec![image(stamp_ns)],
            give_up_in_ns: 500,
            ..Default::default()
        };
        let chunk = |stamp_ns, value| ActionChunk {
            request_id: 1,
            state_stamp_ns: stamp_ns,
            noise_seed: stamp_ns,
            values: vec![value],
            ..Default::default()
        };
        // Agent runs that each sent a request 1: two replayable, one whose frame is missing
        // inside the recording, one whose frame predates it.
        let stamps = [100, 200, 150, 50];
        let rec = Recorded {
            requests: stamps.map(request).to_vec(),
            chunks: (stamps.iter().zip(1..))
                .map(|(&s, v)| chunk(s, v as f32))
                .collect(),
            captured: [100u64, 200]
                .map(|s| (("exterior".to_string(), s), Arc::from(&b"jpeg"[..])))
                .into(),
            ..Recorded::default()
        };
        let mut skipped = BTreeMap::new();
        let replays = rec.answered_requests(&mut skipped);
        let pairs: Vec<(u64, f32, u64)> = (replays.iter())
            .map(|(r, c)| (r.state_stamp_ns, c.values[0], r.noise_seed))
            .collect();
        assert_eq!(pairs, [(100, 1.0, 100), (200, 2.0, 200)]);
        assert!(replays
            .iter()
            .all(|(r, _)| r.give_up_in_ns == 0 && r.images[0].data == b"jpeg"));
        let reasons: Vec<(&str, usize)> = skipped.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        assert_eq!(
            reasons,
            [("frame_before_recording", 1), ("frame_not_recorded", 1)]
        );
    }
}
