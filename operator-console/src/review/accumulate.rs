//! One pass over a recording: each message folded into counters and series, from which
//! [`super::review`] builds the report and the plots.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use schemas::codec::decode_bytes;
use schemas::messages::{
    ActionChunk, AgentStatus, CommandSource, Control, ControlCommand, Event, EventKind,
    Instruction, JointCommand, JointState, PolicyStatus, Severity,
};

use super::report::Timed;
use super::seams::Command;

/// Something seen at a log time, before it is placed relative to the session's start.
pub struct Stamped {
    pub t_ns: u64,
    pub what: String,
    pub detail: String,
}

impl Stamped {
    fn new(t_ns: u64, what: String, detail: String) -> Self {
        Stamped { t_ns, what, detail }
    }

    /// At its time in seconds since `start_ns`.
    pub fn timed(&self, start_ns: u64) -> Timed {
        Timed {
            t_s: seconds_since(start_ns, self.t_ns),
            what: self.what.clone(),
            detail: self.detail.clone(),
        }
    }
}

/// Seconds from `start_ns` to `t_ns` (0 before the start).
pub fn seconds_since(start_ns: u64, t_ns: u64) -> f64 {
    t_ns.saturating_sub(start_ns) as f64 * 1e-9
}

/// A value at a log time, for the plots.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub t_ns: u64,
    pub value: f64,
}

/// A counter that may restart (agent restart): sums the increases.
#[derive(Default)]
pub struct Counter {
    last: Option<u64>,
    pub total: u64,
}

impl Counter {
    fn observe(&mut self, v: u64) {
        if let Some(last) = self.last {
            self.total += if v >= last { v - last } else { v };
        }
        self.last = Some(v);
    }
}

/// Messages on one topic so far.
#[derive(Default)]
pub struct TopicAcc {
    pub type_name: String,
    pub count: u64,
    pub bytes: u64,
    pub first_ns: u64,
    pub last_ns: u64,
    last_seq: Option<u32>,
    pub gaps: u64,
    pub decode_errors: u64,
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
pub struct RoundTrips {
    pub rtt_ms: Vec<f64>,
    pub service_ms: Vec<f64>,
    pub transport_ms: Vec<f64>,
    /// Chunks without a usable round trip.
    pub missing: u64,
    /// How the round trips were measured (`agent_header`, `first_command`).
    pub sources: BTreeSet<&'static str>,
}

/// The recorded chunks and the commands that executed them.
#[derive(Default)]
pub struct Chunks {
    pub count: u64,
    seen: Vec<ChunkSeen>,
    /// First CHUNK-sourced command stamp per request id (robot clock).
    first_command: HashMap<u64, u64>,
}

/// The agent's own counters, from its status messages.
#[derive(Default)]
pub struct AgentCounters {
    pub last_status: Option<AgentStatus>,
    pub ticks: Counter,
    pub starved: Counter,
    pub interventions: Counter,
    pub accepted: Counter,
    pub rejected: Counter,
    pub queue_depth: Vec<Sample>,
}

/// Events and clamped commands.
#[derive(Default)]
pub struct Safety {
    pub events_by_kind: BTreeMap<String, u64>,
    /// Events of the safety kinds, in time order.
    pub safety_events: Vec<Stamped>,
    pub clamped: u64,
}

/// One joint's measured and commanded positions over time.
pub struct JointSeries {
    pub name: String,
    pub measured: Vec<Sample>,
    pub commanded: Vec<Sample>,
}

/// Per-joint series in first-seen order; only kept when plotting.
#[derive(Default)]
pub struct Joints {
    keep: bool,
    pub series: Vec<JointSeries>,
    index: HashMap<String, usize>,
}

impl Joints {
    fn joint(&mut self, name: &str) -> &mut JointSeries {
        let i = *self.index.entry(name.to_string()).or_insert_with(|| {
            self.series.push(JointSeries {
                name: name.to_string(),
                measured: Vec::new(),
                commanded: Vec::new(),
            });
            self.series.len() - 1
        });
        &mut self.series[i]
    }
}

/// Everything gathered from one recording.
#[derive(Default)]
pub struct Accumulator {
    /// Log time of the first and the last message.
    pub start_ns: Option<u64>,
    pub end_ns: u64,
    pub messages: u64,
    pub topics: BTreeMap<String, TopicAcc>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub instructions: Vec<Stamped>,
    /// Instruction changes in the agent's status.
    pub agent_instructions: Vec<Stamped>,
    pub controls: Vec<Stamped>,
    pub chunks: Chunks,
    pub agent: AgentCounters,
    pub safety: Safety,
    pub joints: Joints,
    /// Every command that reached the joints, in arrival order, for the seam metrics.
    pub commands: Vec<Command>,
    /// The joint names of the first command (their order in `commands`).
    pub command_names: Vec<String>,
}

fn short_name(full: &str, prefix: &str) -> String {
    full.strip_prefix(prefix)
        .unwrap_or(full)
        .to_ascii_lowercase()
}

impl Accumulator {
    /// An empty accumulator; `keep_series` keeps the per-joint series the plots need.
    pub fn new(keep_series: bool) -> Self {
        Accumulator {
            joints: Joints {
                keep: keep_series,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    pub fn message(&mut self, m: &mcap::Message<'_>) {
        let t = m.log_time;
        self.start_ns = Some(self.start_ns.map_or(t, |s| s.min(t)));
        self.end_ns = self.end_ns.max(t);
        self.messages += 1;
        let type_name = m
            .channel
            .schema
            .as_ref()
            .map(|s| s.name.clone())
            .unwrap_or_default();
        let topic = self.topics.entry(m.channel.topic.clone()).or_default();
        if topic.count == 0 {
            topic.first_ns = t;
            topic.type_name = type_name.clone();
        }
        topic.count += 1;
        topic.bytes += m.data.len() as u64;
        topic.first_ns = topic.first_ns.min(t);
        topic.last_ns = topic.last_ns.max(t);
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
                    self.instructions.push(Stamped::new(
                        t,
                        format!("#{}", i.instruction_id),
                        i.text,
                    ))
                })
                .is_ok(),
            "rdt.Control" => decode_bytes::<Control>(data)
                .map(|c| {
                    let name = ControlCommand::try_from(c.command)
                        .map(|k| short_name(k.as_str_name(), "CONTROL_COMMAND_"))
                        .unwrap_or_else(|_| format!("command {}", c.command));
                    self.controls.push(Stamped::new(t, name, String::new()));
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
                    if self.joints.keep {
                        for (name, &p) in js.names.iter().zip(&js.position) {
                            self.joints.joint(name).measured.push(Sample {
                                t_ns: t,
                                value: p as f64,
                            });
                        }
                    }
                })
                .is_ok(),
            "rdt.JointCommand" => decode_bytes::<JointCommand>(data)
                .map(|jc| {
                    self.safety.clamped += u64::from(jc.clamped);
                    let stamp = jc.header.as_ref().map(|h| h.stamp_ns).unwrap_or(0);
                    if self.command_names.is_empty() {
                        self.command_names.clone_from(&jc.names);
                    }
                    let from_chunk = jc.source == CommandSource::Chunk as i32;
                    self.commands.push(Command {
                        t_ns: if stamp > 0 { stamp } else { t },
                        chunk: if from_chunk { jc.request_id } else { 0 },
                        positions: jc.position.iter().map(|&p| f64::from(p)).collect(),
                    });
                    if jc.source == CommandSource::Chunk as i32 && jc.request_id != 0 && stamp > 0 {
                        let first = self
                            .chunks
                            .first_command
                            .entry(jc.request_id)
                            .or_insert(stamp);
                        *first = (*first).min(stamp);
                    }
                    if self.joints.keep {
                        for (name, &p) in jc.names.iter().zip(&jc.position) {
                            self.joints.joint(name).commanded.push(Sample {
                                t_ns: t,
                                value: p as f64,
                            });
                        }
                    }
                })
                .is_ok(),
            "rdt.PolicyStatus" => decode_bytes::<PolicyStatus>(data).is_ok(),
            "foxglove.CompressedImage" => {
                decode_bytes::<foxglove::messages::CompressedImage>(data).is_ok()
            }
            _ => true,
        }
    }

    fn chunk(&mut self, c: &ActionChunk) {
        self.chunks.count += 1;
        let agent_stamp_ns = c
            .header
            .as_ref()
            .filter(|h| !h.robot_id.is_empty())
            .map(|h| h.stamp_ns);
        self.chunks.seen.push(ChunkSeen {
            request_id: c.request_id,
            state_stamp_ns: c.state_stamp_ns,
            agent_stamp_ns,
            service_ns: c.timings.as_ref().map(|t| t.total_ns).filter(|&n| n > 0),
        });
    }

    fn status(&mut self, t: u64, s: AgentStatus) {
        let agent = &mut self.agent;
        let changed = agent
            .last_status
            .as_ref()
            .is_none_or(|l| l.instruction_id != s.instruction_id || l.instruction != s.instruction);
        if changed && !s.instruction.is_empty() {
            self.agent_instructions.push(Stamped::new(
                t,
                format!("#{}", s.instruction_id),
                s.instruction.clone(),
            ));
        }
        agent.ticks.observe(s.ticks);
        agent.starved.observe(s.starved_ticks);
        agent.interventions.observe(s.safety_interventions);
        agent.accepted.observe(s.chunks_accepted);
        agent.rejected.observe(s.chunks_rejected);
        agent.queue_depth.push(Sample {
            t_ns: t,
            value: s.queue_depth as f64,
        });
        agent.last_status = Some(s);
    }

    fn event(&mut self, t: u64, e: &Event) {
        let kind = EventKind::try_from(e.kind).unwrap_or(EventKind::Unspecified);
        let name = short_name(kind.as_str_name(), "EVENT_KIND_");
        *self.safety.events_by_kind.entry(name.clone()).or_default() += 1;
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
            self.safety
                .safety_events
                .push(Stamped::new(t, name, detail));
        }
    }
}

impl Chunks {
    /// The round trip of every chunk whose stamps allow one (see the module docs).
    pub fn round_trips(&self) -> RoundTrips {
        let mut out = RoundTrips::default();
        for c in &self.seen {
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
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn restarting_counters_sum_increases() {
        let mut c = Counter::default();
        for v in [10, 15, 20, 3, 5] {
            c.observe(v);
        }
        assert_eq!(c.total, 15);
    }
}
