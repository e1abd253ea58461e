//! `operator-console review FILE`: what happened in a recorded session, from the file alone.
//!
//! Round trip of a chunk, always on the robot's clock (never across two hosts' clocks):
//! - when the republished chunk on `rdt/<robot>/chunk` carries the agent's own header
//!   (`robot_id` set), it was stamped at acceptance: round trip = `header.stamp_ns -
//!   state_stamp_ns` (the state the request was built from);
//! - when it carries the policy service's header (`robot_id` empty, the service's clock), the
//!   round trip ends at the first JointCommand that executes the chunk (same `request_id`,
//!   source CHUNK): observation to first action, at most one control period more than the
//!   reply's arrival.
//!
//! The service's `timings.total_ns` splits the round trip into service time and the rest
//! (network, queueing, decoding, waiting for the tick). The agent's rolling
//! `rtt_p50_ms`/`rtt_p95_ms` from its last status are shown beside.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use schemas::codec::decode_bytes;
use schemas::messages::{
    ActionChunk, AgentStatus, CommandSource, Control, ControlCommand, Event, EventKind,
    Instruction, JointCommand, JointState, Severity,
};
use serde::Serialize;

use crate::plot::{self, Canvas, Rect, Series};
use crate::record::metadata_names;
use crate::record::reader::{End, FileRecord, ReadError, SessionReader};

/// A review that could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum ReviewError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Plot(#[from] plot::PlotError),
    #[error("creating plot folder {path}: {source}")]
    PlotDir {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Messages on one topic.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TopicStats {
    pub topic: String,
    pub type_name: String,
    pub count: u64,
    pub bytes: u64,
    /// Messages per second between the topic's first and last message.
    pub rate_hz: f64,
    /// Messages missing by the senders' sequence numbers (lost before the recorder).
    pub sequence_gaps: u64,
    /// Messages that did not decode as their channel's type.
    pub decode_errors: u64,
}

/// p50 / p95 / max of a sample, nearest-rank.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Spread {
    pub n: usize,
    pub p50: f64,
    pub p95: f64,
    pub max: f64,
}

impl Spread {
    /// `None` for an empty sample.
    pub fn of(values: &[f64]) -> Option<Spread> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let rank = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Some(Spread {
            n: v.len(),
            p50: rank(0.50),
            p95: rank(0.95),
            max: v[v.len() - 1],
        })
    }
}

/// Something at a time in the session (seconds since its first message).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Timed {
    pub t_s: f64,
    pub what: String,
    pub detail: String,
}

/// Accepted chunks and their round trips (see the module docs).
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct ChunkReview {
    pub count: u64,
    pub round_trip_ms: Option<Spread>,
    pub service_ms: Option<Spread>,
    /// Round trip minus service time: network, queueing, decoding.
    pub transport_ms: Option<Spread>,
    /// Chunks whose stamps gave no usable round trip.
    pub without_round_trip: u64,
    /// How the round trips were measured: `agent_header`, `first_command` or both (see the
    /// module docs).
    pub round_trip_source: Vec<String>,
    /// The agent's own rolling figures from its last status.
    pub agent_rtt_p50_ms: Option<f32>,
    pub agent_rtt_p95_ms: Option<f32>,
    pub agent_chunks_accepted: u64,
    pub agent_chunks_rejected: u64,
}

/// Safety-related events and interventions.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct SafetyReview {
    /// Event counts by kind (`safety_clamp`, `estop`, `watchdog`...), all kinds.
    pub events_by_kind: BTreeMap<String, u64>,
    /// Events of the safety kinds (clamp, e-stop, watchdog, starvation), in time order.
    pub safety_events: Vec<Timed>,
    /// Commands the safety filter changed (`JointCommand.clamped`).
    pub clamped_commands: u64,
    /// The agent's own counter over the session.
    pub interventions: u64,
}

/// What was lost, and where.
#[derive(Debug, Clone, Serialize, PartialEq, Default)]
pub struct DropReview {
    /// Dropped by the recorder's queue (from the closing metadata; `None` if it never closed).
    pub recorder_dropped: Option<u64>,
    pub recorder_rejected: BTreeMap<String, u64>,
    /// Missing by sequence numbers, all topics.
    pub sequence_gaps: u64,
}

/// The whole review.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Review {
    pub file: PathBuf,
    /// Whether the file was closed properly (else: cut, see `cut`).
    pub complete: bool,
    pub cut: Option<String>,
    pub start_ns: u64,
    pub end_ns: u64,
    pub duration_s: f64,
    pub messages: u64,
    pub topics: Vec<TopicStats>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Instructions recorded on `rdt/<robot>/instruction` (what the console sent).
    pub instructions: Vec<Timed>,
    /// Instruction changes in the agent's status (what the robot worked on), which also
    /// covers instructions sent by a console whose messages this recording did not see.
    pub agent_instructions: Vec<Timed>,
    pub controls: Vec<Timed>,
    pub chunks: ChunkReview,
    pub ticks: u64,
    pub starved_ticks: u64,
    pub safety: SafetyReview,
    pub dropped: DropReview,
    pub plots: Vec<PathBuf>,
}

/// A counter that may restart (agent restart): sums the increases.
#[derive(Default)]
struct Counter {
    last: Option<u64>,
    total: u64,
}

impl Counter {
    fn observe(&mut self, v: u64) {
        if let Some(last) = self.last {
            self.total += if v >= last { v - last } else { v };
        }
        self.last = Some(v);
    }
}

#[derive(Default)]
struct TopicAcc {
    type_name: String,
    count: u64,
    bytes: u64,
    first: u64,
    last: u64,
    last_seq: Option<u32>,
    gaps: u64,
    decode_errors: u64,
}

/// What a round trip needs from a recorded chunk.
struct ChunkSeen {
    request_id: u64,
    state_stamp_ns: u64,
    /// The header's stamp when the agent wrote the header (robot clock), else `None`.
    agent_stamp_ns: Option<u64>,
    service_ns: Option<u64>,
}

/// Round trips of the recorded chunks (see the module docs).
#[derive(Default)]
struct RoundTrips {
    rtt_ms: Vec<f64>,
    service_ms: Vec<f64>,
    transport_ms: Vec<f64>,
    missing: u64,
    sources: std::collections::BTreeSet<&'static str>,
}

/// Per-joint time series for the plots.
#[derive(Default)]
struct JointSeries {
    measured: Vec<(f64, f64)>,
    commanded: Vec<(f64, f64)>,
}

#[derive(Default)]
struct Acc {
    start: Option<u64>,
    end: u64,
    messages: u64,
    topics: BTreeMap<String, TopicAcc>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    instructions: Vec<(u64, String, String)>,
    agent_instructions: Vec<(u64, String, String)>,
    controls: Vec<(u64, String)>,
    chunk_count: u64,
    chunks: Vec<ChunkSeen>,
    /// First CHUNK-sourced command stamp per request id (robot clock).
    first_command: HashMap<u64, u64>,
    last_status: Option<AgentStatus>,
    ticks: Counter,
    starved: Counter,
    interventions: Counter,
    accepted: Counter,
    rejected: Counter,
    queue_depth: Vec<(u64, f64)>,
    events_by_kind: BTreeMap<String, u64>,
    safety_events: Vec<(u64, String, String)>,
    clamped: u64,
    joints: Vec<(String, JointSeries)>,
    joint_index: HashMap<String, usize>,
    keep_series: bool,
}

fn short_name(full: &str, prefix: &str) -> String {
    full.strip_prefix(prefix)
        .unwrap_or(full)
        .to_ascii_lowercase()
}

impl Acc {
    fn joint(&mut self, name: &str) -> &mut JointSeries {
        let i = match self.joint_index.get(name) {
            Some(&i) => i,
            None => {
                self.joints.push((name.to_string(), JointSeries::default()));
                self.joint_index
                    .insert(name.to_string(), self.joints.len() - 1);
                self.joints.len() - 1
            }
        };
        &mut self.joints[i].1
    }

    fn message(&mut self, m: &mcap::Message<'_>) {
        let t = m.log_time;
        self.start = Some(self.start.map_or(t, |s| s.min(t)));
        self.end = self.end.max(t);
        self.messages += 1;
        let type_name = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        let topic = self.topics.entry(m.channel.topic.clone()).or_default();
        if topic.count == 0 {
            topic.first = t;
            topic.type_name = type_name.clone();
        }
        topic.count += 1;
        topic.bytes += m.data.len() as u64;
        topic.first = topic.first.min(t);
        topic.last = topic.last.max(t);
        if m.sequence != 0 {
            if let Some(prev) = topic.last_seq {
                if m.sequence > prev + 1 {
                    topic.gaps += u64::from(m.sequence - prev - 1);
                }
            }
            topic.last_seq = Some(m.sequence);
        }
        let ok = self.decode(&type_name, t, &m.data);
        if !ok {
            if let Some(topic) = self.topics.get_mut(&m.channel.topic) {
                topic.decode_errors += 1;
            }
        }
    }

    /// Folds one message into the review; false when it did not decode.
    fn decode(&mut self, type_name: &str, t: u64, data: &[u8]) -> bool {
        match type_name {
            "rdt.Instruction" => decode_bytes::<Instruction>(data)
                .map(|i| {
                    self.instructions
                        .push((t, format!("#{}", i.instruction_id), i.text))
                })
                .is_ok(),
            "rdt.Control" => decode_bytes::<Control>(data)
                .map(|c| {
                    let name = ControlCommand::try_from(c.command)
                        .map(|k| short_name(k.as_str_name(), "CONTROL_COMMAND_"))
                        .unwrap_or_else(|_| format!("command {}", c.command));
                    self.controls.push((t, name));
                })
                .is_ok(),
            "rdt.ActionChunk" => decode_bytes::<ActionChunk>(data)
                .map(|c| self.chunk(&c))
                .is_ok(),
            "rdt.AgentStatus" => decode_bytes::<AgentStatus>(data)
                .map(|s| self.status(t, s))
                .is_ok(),
            "rdt.Event" => decode_bytes::<Event>(data)
                .map(|e| self.event(t, &e))
                .is_ok(),
            "rdt.JointState" => decode_bytes::<JointState>(data)
                .map(|js| {
                    if self.keep_series {
                        for (name, &p) in js.names.iter().zip(&js.position) {
                            self.joint(name).measured.push((t as f64, p as f64));
                        }
                    }
                })
                .is_ok(),
            "rdt.JointCommand" => decode_bytes::<JointCommand>(data)
                .map(|jc| {
                    self.clamped += u64::from(jc.clamped);
                    let stamp = jc.header.as_ref().map(|h| h.stamp_ns).unwrap_or(0);
                    if jc.source == CommandSource::Chunk as i32 && jc.request_id != 0 && stamp > 0 {
                        let first = self.first_command.entry(jc.request_id).or_insert(stamp);
                        *first = (*first).min(stamp);
                    }
                    if self.keep_series {
                        for (name, &p) in jc.names.iter().zip(&jc.position) {
                            self.joint(name).commanded.push((t as f64, p as f64));
                        }
                    }
                })
                .is_ok(),
            "rdt.PolicyStatus" => decode_bytes::<schemas::messages::PolicyStatus>(data).is_ok(),
            "foxglove.CompressedImage" => {
                decode_bytes::<foxglove::messages::CompressedImage>(data).is_ok()
            }
            _ => true,
        }
    }

    fn chunk(&mut self, c: &ActionChunk) {
        self.chunk_count += 1;
        let agent_stamp_ns = c
            .header
            .as_ref()
            .filter(|h| !h.robot_id.is_empty())
            .map(|h| h.stamp_ns);
        self.chunks.push(ChunkSeen {
            request_id: c.request_id,
            state_stamp_ns: c.state_stamp_ns,
            agent_stamp_ns,
            service_ns: c.timings.as_ref().map(|t| t.total_ns).filter(|&n| n > 0),
        });
    }

    fn round_trips(&self) -> RoundTrips {
        let mut out = RoundTrips::default();
        for c in &self.chunks {
            let (end, source) = match c.agent_stamp_ns {
                Some(t) => (Some(t), "agent_header"),
                None => (
                    self.first_command.get(&c.request_id).copied(),
                    "first_command",
                ),
            };
            let Some(end) = end.filter(|&e| c.state_stamp_ns > 0 && e > c.state_stamp_ns) else {
                out.missing += 1;
                continue;
            };
            out.sources.insert(source);
            let rtt = (end - c.state_stamp_ns) as f64 * 1e-6;
            out.rtt_ms.push(rtt);
            if let Some(total) = c.service_ns {
                let service = total as f64 * 1e-6;
                out.service_ms.push(service);
                out.transport_ms.push((rtt - service).max(0.0));
            }
        }
        out
    }

    fn status(&mut self, t: u64, s: AgentStatus) {
        let changed = self
            .last_status
            .as_ref()
            .is_none_or(|l| l.instruction_id != s.instruction_id || l.instruction != s.instruction);
        if changed && !s.instruction.is_empty() {
            self.agent_instructions.push((
                t,
                format!("#{}", s.instruction_id),
                s.instruction.clone(),
            ));
        }
        self.ticks.observe(s.ticks);
        self.starved.observe(s.starved_ticks);
        self.interventions.observe(s.safety_interventions);
        self.accepted.observe(s.chunks_accepted);
        self.rejected.observe(s.chunks_rejected);
        self.queue_depth.push((t, s.queue_depth as f64));
        self.last_status = Some(s);
    }

    fn event(&mut self, t: u64, e: &Event) {
        let kind = EventKind::try_from(e.kind).unwrap_or(EventKind::Unspecified);
        let name = short_name(kind.as_str_name(), "EVENT_KIND_");
        *self.events_by_kind.entry(name.clone()).or_default() += 1;
        let safety = matches!(
            kind,
            EventKind::SafetyClamp | EventKind::Estop | EventKind::Watchdog | EventKind::Starvation
        );
        if safety {
            let severity = Severity::try_from(e.severity)
                .map(|s| short_name(s.as_str_name(), "SEVERITY_"))
                .unwrap_or_default();
            let mut detail = format!("[{severity}] {}", e.message);
            if !e.joint.is_empty() {
                detail.push_str(&format!(" (joint {})", e.joint));
            }
            self.safety_events.push((t, name, detail));
        }
    }
}

/// Reads `path` and summarises it; with `plot_dir`, writes the PNG plots there too.
pub fn review(path: &Path, plot_dir: Option<&Path>) -> Result<Review, ReviewError> {
    let mut reader = SessionReader::open(path)?;
    let mut acc = Acc {
        keep_series: plot_dir.is_some(),
        ..Default::default()
    };
    for record in reader.by_ref() {
        match record {
            FileRecord::Message(m) => acc.message(&m),
            FileRecord::Metadata(md) => {
                acc.metadata.insert(md.name, md.metadata);
            }
        }
    }
    let (complete, cut) = match reader.end() {
        End::Complete => (true, None),
        End::Cut {
            after_bytes,
            reason,
        } => (false, Some(format!("after {after_bytes} bytes: {reason}"))),
        End::Open => (false, Some("not read to the end".into())),
    };
    let start = acc.start.unwrap_or(0);
    let rel = |t: u64| t.saturating_sub(start) as f64 * 1e-9;
    let topics: Vec<TopicStats> = acc
        .topics
        .iter()
        .map(|(topic, a)| {
            let span = (a.last - a.first) as f64 * 1e-9;
            TopicStats {
                topic: topic.clone(),
                type_name: a.type_name.clone(),
                count: a.count,
                bytes: a.bytes,
                rate_hz: if a.count > 1 && span > 0.0 {
                    (a.count - 1) as f64 / span
                } else {
                    0.0
                },
                sequence_gaps: a.gaps,
                decode_errors: a.decode_errors,
            }
        })
        .collect();
    let recording = acc.metadata.get(metadata_names::RECORDING);
    let dropped = DropReview {
        recorder_dropped: recording
            .and_then(|m| m.get("dropped"))
            .and_then(|v| v.parse().ok()),
        recorder_rejected: recording
            .map(|m| {
                m.iter()
                    .filter_map(|(k, v)| {
                        Some((k.strip_prefix("rejected.")?.to_string(), v.parse().ok()?))
                    })
                    .collect()
            })
            .unwrap_or_default(),
        sequence_gaps: topics.iter().map(|t| t.sequence_gaps).sum(),
    };
    let timed = |v: &[(u64, String, String)]| -> Vec<Timed> {
        v.iter()
            .map(|(t, what, detail)| Timed {
                t_s: rel(*t),
                what: what.clone(),
                detail: detail.clone(),
            })
            .collect()
    };
    let last = acc.last_status.as_ref();
    let trips = acc.round_trips();
    let mut out = Review {
        file: path.to_path_buf(),
        complete,
        cut,
        start_ns: start,
        end_ns: acc.end,
        duration_s: rel(acc.end),
        messages: acc.messages,
        topics,
        metadata: acc.metadata.clone(),
        instructions: timed(&acc.instructions),
        agent_instructions: timed(&acc.agent_instructions),
        controls: acc
            .controls
            .iter()
            .map(|(t, name)| Timed {
                t_s: rel(*t),
                what: name.clone(),
                detail: String::new(),
            })
            .collect(),
        chunks: ChunkReview {
            count: acc.chunk_count,
            round_trip_ms: Spread::of(&trips.rtt_ms),
            service_ms: Spread::of(&trips.service_ms),
            transport_ms: Spread::of(&trips.transport_ms),
            without_round_trip: trips.missing,
            round_trip_source: trips.sources.iter().map(|s| s.to_string()).collect(),
            agent_rtt_p50_ms: last.map(|s| s.rtt_p50_ms),
            agent_rtt_p95_ms: last.map(|s| s.rtt_p95_ms),
            agent_chunks_accepted: acc.accepted.total,
            agent_chunks_rejected: acc.rejected.total,
        },
        ticks: acc.ticks.total,
        starved_ticks: acc.starved.total,
        safety: SafetyReview {
            events_by_kind: acc.events_by_kind.clone(),
            safety_events: timed(&acc.safety_events),
            clamped_commands: acc.clamped,
            interventions: acc.interventions.total,
        },
        dropped,
        plots: Vec::new(),
    };
    if let Some(dir) = plot_dir {
        out.plots = write_plots(&acc, &trips.rtt_ms, start, dir)?;
    }
    Ok(out)
}

/// Plot files written by `review --plot`.
pub const JOINTS_PNG: &str = "joints.png";
pub const ROUND_TRIP_PNG: &str = "round_trip.png";
pub const QUEUE_DEPTH_PNG: &str = "queue_depth.png";

fn write_plots(
    acc: &Acc,
    rtt_ms: &[f64],
    start: u64,
    dir: &Path,
) -> Result<Vec<PathBuf>, ReviewError> {
    std::fs::create_dir_all(dir).map_err(|source| ReviewError::PlotDir {
        path: dir.to_path_buf(),
        source,
    })?;
    let secs = |pts: &[(f64, f64)]| -> Vec<(f64, f64)> {
        pts.iter()
            .map(|&(t, v)| ((t - start as f64) * 1e-9, v))
            .collect()
    };
    let mut written = Vec::new();

    // Commanded vs measured, one panel per joint, two columns (the two arms of a bimanual robot).
    let cols = if acc.joints.len() > 1 { 2 } else { 1 };
    let rows = acc.joints.len().div_ceil(cols).max(1);
    let (pw, ph) = (560, 170);
    let mut c = Canvas::new((pw * cols) as u32, (ph * rows) as u32, plot::WHITE);
    for (i, (name, series)) in acc.joints.iter().enumerate() {
        let area = Rect {
            x: ((i % cols) * pw) as i32,
            y: ((i / cols) * ph) as i32,
            w: pw as i32,
            h: ph as i32,
        };
        let measured = secs(&series.measured);
        let commanded = secs(&series.commanded);
        plot::line_chart(
            &mut c,
            area,
            name,
            "TIME S",
            &[
                Series {
                    label: "MEASURED",
                    color: plot::BLUE,
                    points: &measured,
                },
                Series {
                    label: "COMMANDED",
                    color: plot::ORANGE,
                    points: &commanded,
                },
            ],
        );
    }
    if acc.joints.is_empty() {
        plot::line_chart(
            &mut c,
            Rect {
                x: 0,
                y: 0,
                w: pw as i32,
                h: ph as i32,
            },
            "JOINTS",
            "TIME S",
            &[],
        );
    }
    let p = dir.join(JOINTS_PNG);
    c.save_png(&p)?;
    written.push(p);

    let mut c = Canvas::new(640, 360, plot::WHITE);
    plot::histogram(
        &mut c,
        Rect {
            x: 0,
            y: 0,
            w: 640,
            h: 360,
        },
        &format!("CHUNK ROUND TRIP ({} CHUNKS)", rtt_ms.len()),
        "MS",
        rtt_ms,
        30,
    );
    let p = dir.join(ROUND_TRIP_PNG);
    c.save_png(&p)?;
    written.push(p);

    let depth: Vec<(f64, f64)> = acc
        .queue_depth
        .iter()
        .map(|&(t, d)| (t.saturating_sub(start) as f64 * 1e-9, d))
        .collect();
    let mut c = Canvas::new(800, 300, plot::WHITE);
    plot::line_chart(
        &mut c,
        Rect {
            x: 0,
            y: 0,
            w: 800,
            h: 300,
        },
        "ACTION QUEUE DEPTH",
        "TIME S",
        &[Series {
            label: "QUEUED ACTIONS",
            color: plot::GREEN,
            points: &depth,
        }],
    );
    let p = dir.join(QUEUE_DEPTH_PNG);
    c.save_png(&p)?;
    written.push(p);
    Ok(written)
}

fn spread(s: &Option<Spread>) -> String {
    match s {
        Some(s) => format!(
            "p50 {:.1}  p95 {:.1}  max {:.1} ms (n={})",
            s.p50, s.p95, s.max, s.n
        ),
        None => "-".into(),
    }
}

impl fmt::Display for Review {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file      {}", self.file.display())?;
        match &self.cut {
            None => writeln!(f, "state     complete")?,
            Some(c) => writeln!(f, "state     CUT {c} (run `operator-console repair`)")?,
        }
        writeln!(
            f,
            "duration  {:.1} s, {} messages",
            self.duration_s, self.messages
        )?;
        for (name, m) in &self.metadata {
            if name == metadata_names::INSTRUCTIONS {
                continue;
            }
            let fields: Vec<String> = m.iter().map(|(k, v)| format!("{k}={v}")).collect();
            writeln!(f, "meta      {name}: {}", fields.join(" "))?;
        }
        writeln!(f)?;
        writeln!(
            f,
            "{:<34} {:<26} {:>8} {:>9} {:>10} {:>6}",
            "topic", "type", "count", "rate Hz", "MB", "gaps"
        )?;
        for t in &self.topics {
            writeln!(
                f,
                "{:<34} {:<26} {:>8} {:>9.2} {:>10.2} {:>6}{}",
                t.topic,
                t.type_name,
                t.count,
                t.rate_hz,
                t.bytes as f64 / 1e6,
                t.sequence_gaps,
                if t.decode_errors > 0 {
                    format!("  {} undecodable", t.decode_errors)
                } else {
                    String::new()
                }
            )?;
        }
        writeln!(f)?;
        writeln!(f, "instructions sent ({})", self.instructions.len())?;
        for i in &self.instructions {
            writeln!(f, "  {:>8.2} s  {} {:?}", i.t_s, i.what, i.detail)?;
        }
        if !self.agent_instructions.is_empty() {
            writeln!(
                f,
                "instructions taken by the agent ({})",
                self.agent_instructions.len()
            )?;
            for i in &self.agent_instructions {
                writeln!(f, "  {:>8.2} s  {} {:?}", i.t_s, i.what, i.detail)?;
            }
        }
        if !self.controls.is_empty() {
            writeln!(f, "controls ({})", self.controls.len())?;
            for c in &self.controls {
                writeln!(f, "  {:>8.2} s  {}", c.t_s, c.what)?;
            }
        }
        writeln!(f)?;
        let c = &self.chunks;
        writeln!(
            f,
            "chunks    {} recorded ({} accepted, {} rejected by the agent)",
            c.count, c.agent_chunks_accepted, c.agent_chunks_rejected
        )?;
        writeln!(
            f,
            "  round trip  {}{}",
            spread(&c.round_trip_ms),
            if c.round_trip_source.is_empty() {
                String::new()
            } else {
                format!(" [{}]", c.round_trip_source.join(", "))
            }
        )?;
        writeln!(f, "  service     {}", spread(&c.service_ms))?;
        writeln!(f, "  transport   {}", spread(&c.transport_ms))?;
        if c.without_round_trip > 0 {
            writeln!(
                f,
                "  {} chunks without a usable round trip",
                c.without_round_trip
            )?;
        }
        if let (Some(p50), Some(p95)) = (c.agent_rtt_p50_ms, c.agent_rtt_p95_ms) {
            writeln!(
                f,
                "  agent's last status: rtt p50 {p50:.1} ms, p95 {p95:.1} ms"
            )?;
        }
        writeln!(
            f,
            "ticks     {} ({} starved)",
            self.ticks, self.starved_ticks
        )?;
        let s = &self.safety;
        writeln!(
            f,
            "safety    {} interventions, {} clamped commands, {} safety events",
            s.interventions,
            s.clamped_commands,
            s.safety_events.len()
        )?;
        for e in s.safety_events.iter().take(20) {
            writeln!(f, "  {:>8.2} s  {} {}", e.t_s, e.what, e.detail)?;
        }
        if s.safety_events.len() > 20 {
            writeln!(f, "  ... {} more (see --json)", s.safety_events.len() - 20)?;
        }
        if !s.events_by_kind.is_empty() {
            let kinds: Vec<String> = s
                .events_by_kind
                .iter()
                .map(|(k, n)| format!("{k}={n}"))
                .collect();
            writeln!(f, "events    {}", kinds.join(" "))?;
        }
        let d = &self.dropped;
        writeln!(
            f,
            "dropped   recorder {}, sequence gaps {}{}",
            d.recorder_dropped
                .map(|n| n.to_string())
                .unwrap_or_else(|| "unknown (file not closed)".into()),
            d.sequence_gaps,
            if d.recorder_rejected.is_empty() {
                String::new()
            } else {
                format!(", rejected {:?}", d.recorder_rejected)
            }
        )?;
        for p in &self.plots {
            writeln!(f, "plot      {}", p.display())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = Spread::of(&v).unwrap();
        assert_eq!((s.n, s.p50, s.p95, s.max), (100, 50.0, 95.0, 100.0));
        assert_eq!(Spread::of(&[]), None);
        assert_eq!(Spread::of(&[3.0]).unwrap().p95, 3.0);
    }

    #[test]
    fn restarting_counters_sum_increases() {
        let mut c = Counter::default();
        for v in [10, 15, 20, 3, 5] {
            c.observe(v);
        }
        assert_eq!(c.total, 15);
    }
}
