//! `operator-console replay FILE`: republishes a recorded session on its keys, with the
//! recorded spacing scaled by `rate`, so a console, a policy or Foxglove can consume it as if
//! live.
//!
//! Messages go out in file order (the order the recorder received them) and keep their bytes;
//! each topic gets a publisher with the Zenoh encoding that names its schema, and camera
//! frames get back their protocol header as the attachment (rebuilt from the MCAP sequence,
//! publish time and the robot in the key). The schedule follows log times: message `i` is due
//! at `start + (log_time_i - log_time_0) / rate`.

use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use schemas::keys::Key;
use schemas::messages::Header;
use schemas::transport::ZenohError;
use serde::Serialize;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::record::ingest::expected_encoding;
use crate::record::reader::{End, FileRecord, ReadError, SessionReader};

/// A replay that could not run.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("replay rate must be a positive number, got {0}")]
    BadRate(f64),
    #[error("--topics {0:?} is not a valid key expression: {1}")]
    BadFilter(String, String),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
}

/// What to replay and how fast.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub file: PathBuf,
    /// 1.0 = recorded speed, 2.0 = twice as fast.
    pub rate: f64,
    /// Key expressions (wildcards allowed) of the topics to replay; empty = all.
    pub topics: Vec<String>,
}

/// What a replay did.
#[derive(Debug, Clone, Serialize, Default)]
pub struct ReplayReport {
    pub published: u64,
    /// Messages of topics outside `--topics`.
    pub skipped: u64,
    /// Channels that are not keys of the system (not republished).
    pub foreign: u64,
    /// Largest lateness of a publish behind its schedule.
    pub max_late_ms: f64,
    pub duration_s: f64,
    /// Where the file stopped, if it was cut.
    pub cut: Option<String>,
}

/// Replays a file on `session`; returns when the last message is out.
pub fn replay(
    session: &zenoh::Session,
    options: &ReplayOptions,
) -> Result<ReplayReport, ReplayError> {
    if !(options.rate.is_finite() && options.rate > 0.0) {
        return Err(ReplayError::BadRate(options.rate));
    }
    let filters = options
        .topics
        .iter()
        .map(|t| {
            KeyExpr::try_from(t.clone())
                .map_err(|e| ReplayError::BadFilter(t.clone(), e.to_string()))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut reader = SessionReader::open(&options.file)?;
    let mut publishers: HashMap<u16, Option<zenoh::pubsub::Publisher<'static>>> = HashMap::new();
    let mut report = ReplayReport::default();
    let mut origin: Option<(Instant, u64)> = None;
    let started = Instant::now();
    for record in reader.by_ref() {
        let FileRecord::Message(m) = record else {
            continue;
        };
        let publisher = match publishers.entry(m.channel.id) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(e) => e.insert(declare(session, &m.channel, &filters)?),
        };
        let Some(publisher) = publisher else {
            // Filtered out by --topics, or a channel that is not one of our keys.
            if Key::parse(&m.channel.topic).is_ok() {
                report.skipped += 1;
            } else {
                report.foreign += 1;
            }
            continue;
        };
        let (t0, log0) = *origin.get_or_insert((Instant::now(), m.log_time));
        let offset = m.log_time.saturating_sub(log0) as f64 / options.rate;
        let due = t0 + Duration::from_nanos(offset as u64);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        } else {
            report.max_late_ms = report.max_late_ms.max((now - due).as_secs_f64() * 1e3);
        }
        let mut put = publisher.put(m.data.into_owned());
        if let Ok(Key::Camera { robot, .. }) = Key::parse(&m.channel.topic) {
            let header = Header::new(robot, u64::from(m.sequence), m.publish_time);
            put = put.attachment(schemas::codec::frame_attachment(&header));
        }
        put.wait().map_err(|source| ZenohError {
            what: format!("publishing on {}", m.channel.topic),
            source,
        })?;
        report.published += 1;
    }
    report.duration_s = started.elapsed().as_secs_f64();
    if let End::Cut {
        after_bytes,
        reason,
    } = reader.end()
    {
        report.cut = Some(format!("after {after_bytes} bytes: {reason}"));
    }
    Ok(report)
}

/// The publisher for a channel, or `None` when the channel is filtered out or foreign.
fn declare(
    session: &zenoh::Session,
    channel: &mcap::Channel<'_>,
    filters: &[KeyExpr<'static>],
) -> Result<Option<zenoh::pubsub::Publisher<'static>>, ReplayError> {
    let (Ok(key), Some(schema)) = (Key::parse(&channel.topic), channel.schema.as_ref()) else {
        return Ok(None);
    };
    if key.message_type().is_none() {
        return Ok(None);
    }
    if !filters.is_empty() {
        let Ok(ke) = KeyExpr::try_from(channel.topic.clone()) else {
            return Ok(None);
        };
        if !filters.iter().any(|f| f.intersects(&ke)) {
            return Ok(None);
        }
    }
    session
        .declare_publisher(channel.topic.clone())
        .encoding(expected_encoding(&schema.name))
        // Replay is for consumers that want every message, so wait rather than drop.
        .congestion_control(CongestionControl::Block)
        .wait()
        .map(Some)
        .map_err(|source| {
            ReplayError::from(ZenohError {
                what: format!("declaring a publisher on {}", channel.topic),
                source,
            })
        })
}

impl std::fmt::Display for ReplayReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "replayed {} messages in {:.2} s ({} filtered out, {} foreign); latest publish {:.1} ms behind schedule",
            self.published, self.duration_s, self.skipped, self.foreign, self.max_late_ms
        )?;
        if let Some(cut) = &self.cut {
            write!(f, "; file cut {cut}")?;
        }
        Ok(())
    }
}
