//! What `review` reports: the types behind both the text and the `--json` output.

use std::collections::BTreeMap;
use std::path::PathBuf;

use schemas::stats::nearest_rank;
use serde::Serialize;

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
    /// The spread of the finite values; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Spread> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        Some(Spread {
            n: v.len(),
            p50: nearest_rank(&v, 0.50)?,
            p95: nearest_rank(&v, 0.95)?,
            max: *v.last()?,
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
    /// Chunk switches against inside-chunk motion (`seams.rs`).
    pub seams: super::seams::SeamReport,
    pub plots: Vec<PathBuf>,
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
}
