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
//!
//! One pass folds the file into an accumulator (`accumulate.rs`); the [`Review`] (`report.rs`)
//! is built from it, printed as text (`text.rs`) or as JSON, and drawn as PNGs (`plots.rs`).

mod accumulate;
mod plots;
mod report;
pub mod seams;
mod text;

use std::path::{Path, PathBuf};

use crate::plot::PlotError;
use crate::record::metadata_names;
use crate::record::reader::{End, FileRecord, ReadError, SessionReader};

use accumulate::{seconds_since, Accumulator, RoundTrips};
pub use plots::{JOINTS_PNG, QUEUE_DEPTH_PNG, ROUND_TRIP_PNG, SEAMS_PNG};
pub use report::{ChunkReview, DropReview, Review, SafetyReview, Spread, Timed, TopicStats};
use schemas::embodiment::{Embodiment, JointKind};
use seams::SeamReport;

/// A review that could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum ReviewError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("creating plot folder {path}: {source}")]
    PlotDir {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Reads `path` and summarises it; with `plot_dir`, writes the PNG plots there too.
pub fn review(path: &Path, plot_dir: Option<&Path>) -> Result<Review, ReviewError> {
    let mut reader = SessionReader::open(path)?;
    let mut acc = Accumulator::new(plot_dir.is_some());
    for record in reader.by_ref() {
        match record {
            FileRecord::Message(m) => acc.message(&m),
            FileRecord::Metadata(md) => {
                acc.metadata.insert(md.name, md.metadata);
            }
        }
    }
    let trips = acc.chunks.round_trips();
    let mut out = report(path, reader.end(), &acc, &trips);
    let (commands, period_s) = seam_commands(&acc);
    out.seams = SeamReport::of(&commands, period_s);
    if let Some(dir) = plot_dir {
        out.plots = plots::write(
            &acc.joints.series,
            &acc.agent.queue_depth,
            &trips.rtt_ms,
            (&commands, &out.seams),
            out.start_ns,
            dir,
        )?;
    }
    Ok(out)
}

/// The commands of the revolute joints (all joints when the embodiment is not a built-in one)
/// and the control period, for the seam metrics.
fn seam_commands(acc: &Accumulator) -> (Vec<seams::Command>, f64) {
    let status = acc.agent.last_status.as_ref();
    let embodiment = status.and_then(|s| Embodiment::builtin(&s.embodiment).ok());
    let keep: Vec<usize> = acc
        .command_names
        .iter()
        .enumerate()
        .filter(|(_, name)| {
            embodiment.as_ref().is_none_or(|e| {
                e.joints
                    .iter()
                    .any(|j| &j.name == *name && j.kind == JointKind::Revolute)
            })
        })
        .map(|(i, _)| i)
        .collect();
    let commands: Vec<seams::Command> = acc
        .commands
        .iter()
        .filter(|c| c.positions.len() == acc.command_names.len())
        .map(|c| seams::Command {
            positions: keep.iter().map(|&i| c.positions[i]).collect(),
            ..c.clone()
        })
        .collect();
    let rate = status.map_or(0.0, |s| f64::from(s.rate_hz));
    let period_s = if rate > 0.0 {
        1.0 / rate
    } else {
        let gaps: Vec<u64> = commands
            .windows(2)
            .map(|w| w[1].t_ns.saturating_sub(w[0].t_ns))
            .collect();
        schemas::stats::quantiles(&gaps, &[0.5]).map_or(0.0, |q| q[0] as f64 * 1e-9)
    };
    (commands, period_s)
}

/// The review of what `acc` gathered from `file`, which ended as `end`.
fn report(file: &Path, end: &End, acc: &Accumulator, trips: &RoundTrips) -> Review {
    let (complete, cut) = match end {
        End::Complete => (true, None),
        End::Cut {
            after_bytes,
            reason,
        } => (false, Some(format!("after {after_bytes} bytes: {reason}"))),
        End::Open => (false, Some("not read to the end".into())),
    };
    let start = acc.start_ns.unwrap_or(0);
    let topics: Vec<TopicStats> = acc
        .topics
        .iter()
        .map(|(topic, a)| {
            let span = (a.last_ns - a.first_ns) as f64 * 1e-9;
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
    let timed =
        |v: &[accumulate::Stamped]| -> Vec<Timed> { v.iter().map(|s| s.timed(start)).collect() };
    let agent = &acc.agent;
    let last = agent.last_status.as_ref();
    Review {
        file: file.to_path_buf(),
        complete,
        cut,
        start_ns: start,
        end_ns: acc.end_ns,
        duration_s: seconds_since(start, acc.end_ns),
        messages: acc.messages,
        topics,
        metadata: acc.metadata.clone(),
        instructions: timed(&acc.instructions),
        agent_instructions: timed(&acc.agent_instructions),
        controls: timed(&acc.controls),
        chunks: ChunkReview {
            count: acc.chunks.count,
            round_trip_ms: Spread::of(&trips.rtt_ms),
            service_ms: Spread::of(&trips.service_ms),
            transport_ms: Spread::of(&trips.transport_ms),
            without_round_trip: trips.missing,
            round_trip_source: trips.sources.iter().map(|s| s.to_string()).collect(),
            agent_rtt_p50_ms: last.map(|s| s.rtt_p50_ms),
            agent_rtt_p95_ms: last.map(|s| s.rtt_p95_ms),
            agent_chunks_accepted: agent.accepted.total,
            agent_chunks_rejected: agent.rejected.total,
        },
        ticks: agent.ticks.total,
        starved_ticks: agent.starved.total,
        safety: SafetyReview {
            events_by_kind: acc.safety.events_by_kind.clone(),
            safety_events: timed(&acc.safety.safety_events),
            clamped_commands: acc.safety.clamped,
            interventions: agent.interventions.total,
        },
        dropped,
        seams: SeamReport::default(),
        plots: Vec::new(),
    }
}
