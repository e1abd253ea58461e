//! Publishing off the control thread: the control loop hands messages to a bounded queue
//! ([`Outbox::send`] never blocks; a full queue drops and counts), and one publisher thread
//! encodes and puts them on Zenoh. Events go through [`EventSink`], which rate-limits what is
//! published per (kind, reason, joint) while the callers count every occurrence.

use crate::stats::Counters;
use schemas::codec;
use schemas::keys;
use schemas::messages::{
    ActionChunk, AgentStatus, CommandSource, Event, EventKind, HeaderSource, InferenceRequest,
    JointCommand, JointState, Severity,
};
use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

/// Joints a [`TickRecord`] carries at most: an embodiment maps each joint to its own slot of
/// the 128-wide unified action space, so none has more.
pub const MAX_JOINTS: usize = 128;

/// One tick's joint state and command as plain numbers. The control thread copies them in;
/// the publisher thread builds the JointState and JointCommand messages (names, vectors,
/// headers), so a tick allocates nothing for publishing.
#[derive(Debug, Clone, Copy)]
pub struct TickRecord {
    /// Wall-clock stamp of the tick, for both messages' headers.
    pub stamp_ns: u64,
    /// How many of each array's values are joints.
    pub joints: usize,
    /// Whether the tick had a joint reading (`position`, and `velocity` if `has_velocity`).
    pub has_state: bool,
    pub has_velocity: bool,
    pub position: [f32; MAX_JOINTS],
    pub velocity: [f32; MAX_JOINTS],
    pub command: [f32; MAX_JOINTS],
    pub source: CommandSource,
    pub request_id: u64,
    pub clamped: bool,
}

impl TickRecord {
    /// An empty record for `joints` joints (at most [`MAX_JOINTS`]).
    pub fn new(joints: usize) -> Self {
        TickRecord {
            stamp_ns: 0,
            joints: joints.min(MAX_JOINTS),
            has_state: false,
            has_velocity: false,
            position: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            command: [0.0; MAX_JOINTS],
            source: CommandSource::Unspecified,
            request_id: 0,
            clamped: false,
        }
    }
}

/// A message for one of the agent's own keys.
#[derive(Debug, Clone)]
// Inline on purpose: boxing the tick record would allocate on every tick. The queue's slots
// are allocated once, when it is made.
#[allow(clippy::large_enum_variant)]
pub enum Outgoing {
    /// Becomes a JointState (if the tick had a reading) and a JointCommand.
    Tick(TickRecord),
    Status(AgentStatus),
    Event(Event),
    Chunk(ActionChunk),
    /// A request as sent, its image bytes left out (they are on the camera keys).
    Request(InferenceRequest),
}

impl Outgoing {
    fn topic(&self) -> Topic {
        match self {
            Outgoing::Tick(_) => Topic::Command,
            Outgoing::Status(_) => Topic::Status,
            Outgoing::Event(_) => Topic::Events,
            Outgoing::Chunk(_) => Topic::Chunk,
            Outgoing::Request(_) => Topic::Request,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Topic {
    JointState,
    Command,
    Status,
    Events,
    Chunk,
    Request,
}

impl Topic {
    const ALL: [Topic; 6] = [
        Topic::JointState,
        Topic::Command,
        Topic::Status,
        Topic::Events,
        Topic::Chunk,
        Topic::Request,
    ];

    fn name(self) -> &'static str {
        match self {
            Topic::JointState => "joint_state",
            Topic::Command => "command",
            Topic::Status => "status",
            Topic::Events => "events",
            Topic::Chunk => "chunk",
            Topic::Request => "request",
        }
    }

    fn dropped_counter(self) -> &'static str {
        match self {
            Topic::JointState => "publish_dropped.joint_state",
            Topic::Command => "publish_dropped.command",
            Topic::Status => "publish_dropped.status",
            Topic::Events => "publish_dropped.events",
            Topic::Chunk => "publish_dropped.chunk",
            Topic::Request => "publish_dropped.request",
        }
    }

    fn key(self, robot: &str) -> Result<String, keys::KeyError> {
        match self {
            Topic::JointState => keys::joint_state(robot),
            Topic::Command => keys::command(robot),
            Topic::Status => keys::status(robot),
            Topic::Events => keys::events(robot),
            Topic::Chunk => keys::chunk(robot),
            Topic::Request => keys::request(robot),
        }
    }

    fn encoding(self) -> zenoh::bytes::Encoding {
        match self {
            Topic::JointState => codec::encoding::<JointState>(),
            Topic::Command => codec::encoding::<JointCommand>(),
            Topic::Status => codec::encoding::<AgentStatus>(),
            Topic::Events => codec::encoding::<Event>(),
            Topic::Chunk => codec::encoding::<ActionChunk>(),
            Topic::Request => codec::encoding::<InferenceRequest>(),
        }
    }
}

/// The sending side of the publish queue; cheap to clone.
#[derive(Debug, Clone)]
pub struct Outbox {
    tx: SyncSender<Outgoing>,
    counters: Arc<Counters>,
}

impl Outbox {
    /// A queue of `capacity` messages and its receiving end (for [`Publisher::spawn`]).
    pub fn new(capacity: usize, counters: Arc<Counters>) -> (Outbox, Receiver<Outgoing>) {
        let (tx, rx) = mpsc::sync_channel(capacity);
        (Outbox { tx, counters }, rx)
    }

    /// Queues `msg` without blocking; a full or closed queue drops it and counts
    /// `publish_dropped.<topic>`. Returns whether it was queued.
    pub fn send(&self, msg: Outgoing) -> bool {
        let topic = msg.topic();
        match self.tx.try_send(msg) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.counters.incr(topic.dropped_counter());
                false
            }
        }
    }
}

/// Where the publisher leaves each AgentStatus it sent: the latest for
/// `AgentHandle::status`, and the message itself back to the control loop to be rebuilt.
pub struct StatusShare {
    pub latest: Arc<Mutex<AgentStatus>>,
    pub returns: SyncSender<AgentStatus>,
}

/// The publisher thread.
pub struct Publisher;

impl Publisher {
    /// Declares the agent's publishers and starts the thread that drains `rx` into them until
    /// `stop` is set (it then publishes what is still queued, so final events go out).
    pub fn spawn(
        session: &zenoh::Session,
        robot: &str,
        names: Vec<String>,
        rx: Receiver<Outgoing>,
        counters: Arc<Counters>,
        status: StatusShare,
        stop: Arc<AtomicBool>,
    ) -> Result<JoinHandle<()>, zenoh::Error> {
        let mut publishers = Vec::new();
        for topic in Topic::ALL {
            let key = topic.key(robot)?;
            // Events, chunks, requests and status are rare and matter to recorders: block
            // rather than drop. Per-tick state and commands favour freshness. This thread absorbs either.
            let congestion = match topic {
                Topic::JointState | Topic::Command => CongestionControl::Drop,
                _ => CongestionControl::Block,
            };
            let priority = match topic {
                Topic::Events => Priority::InteractiveHigh,
                _ => Priority::Data,
            };
            let p = session
                .declare_publisher(key)
                .encoding(topic.encoding())
                .congestion_control(congestion)
                .priority(priority)
                .wait()?;
            publishers.push((topic, p));
        }
        let state_headers = HeaderSource::new(robot);
        let command_headers = HeaderSource::new(robot);
        let thread = std::thread::Builder::new()
            .name("publisher".into())
            .spawn(move || {
                let send = |topic: Topic, bytes: Vec<u8>| {
                    if let Some((_, p)) = publishers.iter().find(|(t, _)| *t == topic) {
                        if p.put(bytes).wait().is_err() {
                            counters.incr(&format!("publish_error.{}", topic.name()));
                        }
                    }
                };
                let put = |msg: Outgoing| match msg {
                    Outgoing::Tick(t) => {
                        let n = t.joints;
                        if t.has_state {
                            let state = JointState {
                                header: Some(state_headers.next_at(t.stamp_ns)),
                                names: names.clone(),
                                position: t.position[..n].to_vec(),
                                velocity: if t.has_velocity {
                                    t.velocity[..n].to_vec()
                                } else {
                                    Vec::new()
                                },
                            };
                            send(Topic::JointState, codec::encode(&state));
                        }
                        let command = JointCommand {
                            header: Some(command_headers.next_at(t.stamp_ns)),
                            names: names.clone(),
                            position: t.command[..n].to_vec(),
                            source: t.source as i32,
                            request_id: t.request_id,
                            clamped: t.clamped,
                        };
                        send(Topic::Command, codec::encode(&command));
                    }
                    Outgoing::Status(mut m) => {
                        m.counters = counters.snapshot();
                        send(Topic::Status, codec::encode(&m));
                        status
                            .latest
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .clone_from(&m);
                        // Full (the loop has one to reuse already) or closed: drop it.
                        let _ = status.returns.try_send(m);
                    }
                    Outgoing::Event(m) => send(Topic::Events, codec::encode(&m)),
                    Outgoing::Chunk(m) => send(Topic::Chunk, codec::encode(&m)),
                    Outgoing::Request(m) => send(Topic::Request, codec::encode(&m)),
                };
                loop {
                    match rx.recv_timeout(Duration::from_millis(50)) {
                        Ok(msg) => put(msg),
                        Err(RecvTimeoutError::Timeout) if !stop.load(Ordering::Relaxed) => {}
                        Err(_) => break,
                    }
                }
                while let Ok(msg) = rx.try_recv() {
                    put(msg);
                }
            });
        thread.map_err(|e| e.to_string().into())
    }
}

/// Minimum time between two published events with the same (kind, reason, joint).
pub const EVENT_INTERVAL: Duration = Duration::from_secs(1);

#[derive(Debug)]
struct Limit {
    last: Instant,
    suppressed: u64,
}

/// The rate limit of [`LoopEvents`]: at most one event per (kind, reason, joint) per
/// interval, keyed by a hash so that checking allocates nothing.
#[derive(Debug)]
struct EventLimiter {
    limits: HashMap<u64, Limit>,
    interval: Duration,
}

impl EventLimiter {
    fn new(interval: Duration) -> Self {
        EventLimiter {
            limits: HashMap::new(),
            interval,
        }
    }

    /// `Some(suppressed since the last one)` if an event of this key may go out now.
    fn admit(&mut self, kind: EventKind, reason: &str, joint: &str, now: Instant) -> Option<u64> {
        let mut h = std::hash::DefaultHasher::new();
        (kind as i32, reason, joint).hash(&mut h);
        match self.limits.entry(h.finish()) {
            Entry::Occupied(mut e) => {
                let l = e.get_mut();
                if now.duration_since(l.last) < self.interval {
                    l.suppressed += 1;
                    return None;
                }
                l.last = now;
                Some(std::mem::take(&mut l.suppressed))
            }
            Entry::Vacant(e) => {
                e.insert(Limit {
                    last: now,
                    suppressed: 0,
                });
                Some(0)
            }
        }
    }
}

/// Publishes Events for the camera, requester and Zenoh callback threads: a [`LoopEvents`]
/// behind a lock. The control loop owns its own [`LoopEvents`], so it never waits on this
/// lock.
#[derive(Debug)]
pub struct EventSink {
    inner: Mutex<LoopEvents>,
}

impl EventSink {
    pub fn new(outbox: Outbox, robot: &str) -> Self {
        Self::with_interval(outbox, robot, EVENT_INTERVAL)
    }

    /// A sink with another rate limit (tests).
    pub fn with_interval(outbox: Outbox, robot: &str, interval: Duration) -> Self {
        EventSink {
            inner: Mutex::new(LoopEvents::with_interval(outbox, robot, interval)),
        }
    }

    /// Publishes an event unless one like it went out less than the interval ago.
    /// Returns whether it was published.
    pub fn emit(
        &self,
        kind: EventKind,
        severity: Severity,
        reason: &str,
        joint: &str,
        message: impl Into<String>,
    ) -> bool {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).emit(
            kind,
            severity,
            reason,
            joint,
            || message.into(),
        )
    }
}

/// Publishes one thread's Events, at most one per (kind, reason, joint) per
/// [`EVENT_INTERVAL`]; the next one published says how many were suppressed. Counting is the
/// caller's job (every occurrence). The message is built only for an event that goes out, so
/// a clamp repeated every tick formats nothing.
#[derive(Debug)]
pub struct LoopEvents {
    outbox: Outbox,
    headers: HeaderSource,
    limiter: EventLimiter,
}

impl LoopEvents {
    pub fn new(outbox: Outbox, robot: &str) -> Self {
        Self::with_interval(outbox, robot, EVENT_INTERVAL)
    }

    fn with_interval(outbox: Outbox, robot: &str, interval: Duration) -> Self {
        LoopEvents {
            outbox,
            headers: HeaderSource::new(robot),
            limiter: EventLimiter::new(interval),
        }
    }

    /// Publishes an event unless one like it went out less than the interval ago, with the
    /// message made by `message`. Returns whether it was published.
    pub fn emit(
        &mut self,
        kind: EventKind,
        severity: Severity,
        reason: &str,
        joint: &str,
        message: impl FnOnce() -> String,
    ) -> bool {
        let Some(suppressed) = self.limiter.admit(kind, reason, joint, Instant::now()) else {
            return false;
        };
        let mut message = message();
        if suppressed > 0 {
            message.push_str(&format!(" (+{suppressed} similar suppressed)"));
        }
        self.outbox.send(Outgoing::Event(Event {
            header: Some(self.headers.next()),
            kind: kind as i32,
            severity: severity as i32,
            message,
            joint: joint.to_string(),
            reason: reason.to_string(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_are_rate_limited_but_report_suppressed_counts() {
        let counters = Arc::new(Counters::new());
        let (outbox, rx) = Outbox::new(16, counters.clone());
        let sink = EventSink::with_interval(outbox, "r1", Duration::from_millis(30));
        assert!(sink.emit(
            EventKind::SafetyClamp,
            Severity::Warning,
            "velocity_limit",
            "j1",
            "a"
        ));
        assert!(!sink.emit(
            EventKind::SafetyClamp,
            Severity::Warning,
            "velocity_limit",
            "j1",
            "b"
        ));
        assert!(!sink.emit(
            EventKind::SafetyClamp,
            Severity::Warning,
            "velocity_limit",
            "j1",
            "c"
        ));
        assert!(sink.emit(
            EventKind::SafetyClamp,
            Severity::Warning,
            "velocity_limit",
            "j2",
            "other joint"
        ));
        std::thread::sleep(Duration::from_millis(40));
        assert!(sink.emit(
            EventKind::SafetyClamp,
            Severity::Warning,
            "velocity_limit",
            "j1",
            "d"
        ));
        let msgs: Vec<String> = rx
            .try_iter()
            .map(|m| match m {
                Outgoing::Event(e) => e.message,
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(msgs, ["a", "other joint", "d (+2 similar suppressed)"]);
    }

    #[test]
    fn a_full_outbox_drops_and_counts() {
        let counters = Arc::new(Counters::new());
        let (outbox, _rx) = Outbox::new(1, counters.clone());
        assert!(outbox.send(Outgoing::Status(AgentStatus::default())));
        assert!(!outbox.send(Outgoing::Status(AgentStatus::default())));
        assert_eq!(counters.get("publish_dropped.status"), 1);
    }
}
