//! The session recorder: everything seen on `rdt/<robot>/**` and `rdt/policy/**`, written to
//! one MCAP file that any MCAP reader decodes from the file alone.
//!
//! Zenoh callbacks only classify a sample and hand it to a bounded queue; one disk thread
//! writes ([`writer`]). When the queue is full the sample is counted as dropped, so a slow disk
//! never stalls the live view or the network. Read files back with [`reader`].
//!
//! ```no_run
//! # fn demo(session: &zenoh::Session) -> Result<(), operator_console::record::RecordError> {
//! use operator_console::record::{RecordOptions, Recorder};
//! let rec = Recorder::start(session, RecordOptions::new("aloha_1", "session.mcap"))?;
//! println!("{:?}", rec.stats());
//! let summary = rec.stop()?;
//! # Ok(()) }
//! ```

pub mod ingest;
pub mod naming;
pub mod reader;
pub mod writer;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use schemas::keys::{self, KeyError};
use schemas::messages::{ActionChunk, AgentStatus, Instruction, PolicyStatus};
use schemas::transport::ZenohError;
use serde::Serialize;
use zenoh::Wait;

pub use ingest::{Entry, Rejection};
pub use naming::{record_path, RecordTarget};
pub use writer::{ChunkPolicy, SessionWriter, WriteError, WrittenSummary};

/// Metadata record names written by the recorder (read back by `review`).
pub mod metadata_names {
    /// Written at start: robot, start time, recorder version, options' metadata.
    pub const SESSION: &str = "rdt.session";
    /// Written when the robot's first AgentStatus arrives: embodiment, rate.
    pub const ROBOT: &str = "rdt.robot";
    /// Prefix of one record per policy service seen: model, trained, device.
    pub const POLICY_PREFIX: &str = "rdt.policy.";
    /// Written at stop: instruction id -> text.
    pub const INSTRUCTIONS: &str = "rdt.instructions";
    /// Written at stop: message, drop and rejection counts.
    pub const RECORDING: &str = "rdt.recording";
}

/// A recording that could not be started, fed or finished.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("robot id for recording: {0}")]
    Key(#[from] KeyError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error("cannot record a message on {key:?}: {reason}")]
    Rejected { key: String, reason: Rejection },
    #[error("starting the recorder's disk thread: {0}")]
    Spawn(std::io::Error),
    #[error("the recorder's disk thread panicked")]
    WriterPanicked,
}

/// What and how to record.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub robot: String,
    pub out: PathBuf,
    /// Extra entries for the `rdt.session` metadata record (config, embodiment or model when
    /// known up front).
    pub metadata: BTreeMap<String, String>,
    pub chunks: ChunkPolicy,
    /// Bounds of the queue between Zenoh callbacks and the disk thread.
    pub queue_messages: usize,
    pub queue_bytes: usize,
}

impl RecordOptions {
    /// Defaults: 1 s / 4 MiB chunks, a queue of 4096 messages or 256 MiB.
    pub fn new(robot: impl Into<String>, out: impl Into<PathBuf>) -> Self {
        RecordOptions {
            robot: robot.into(),
            out: out.into(),
            metadata: BTreeMap::new(),
            chunks: ChunkPolicy::default(),
            queue_messages: 4096,
            queue_bytes: 256 << 20,
        }
    }
}

/// A snapshot of a running (or finished) recording.
#[derive(Debug, Clone, Serialize)]
pub struct RecordStats {
    pub file: PathBuf,
    /// Bytes on disk so far.
    pub bytes: u64,
    /// Messages written to the file.
    pub messages: u64,
    /// Samples handed to the recorder (written + queued + dropped + rejected).
    pub received: u64,
    /// Samples lost because the disk thread could not keep up (or had stopped).
    pub dropped: u64,
    /// Samples not recorded because they were malformed or on unknown keys, by reason.
    pub rejected: BTreeMap<String, u64>,
    pub chunks: u64,
    pub duration_s: f64,
    /// CPU time of the disk thread.
    pub writer_cpu_s: f64,
    pub queued: usize,
    /// The disk thread's error, if it stopped on one.
    pub error: Option<String>,
}

impl RecordStats {
    /// Rejected samples over all reasons.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }
}

/// A finished recording.
#[derive(Debug, Clone)]
pub struct RecordSummary {
    pub stats: RecordStats,
    pub written: WrittenSummary,
}

pub(crate) enum Item {
    Message(Entry),
    /// Close the file, first writing these metadata records (name, entries).
    Stop(Vec<(String, BTreeMap<String, String>)>),
}

/// State shared by the callbacks, the disk thread and the handle.
pub(crate) struct Shared {
    file: PathBuf,
    started: Instant,
    received: AtomicU64,
    dropped: AtomicU64,
    written: AtomicU64,
    chunks: AtomicU64,
    bytes: Arc<AtomicU64>,
    queued: AtomicUsize,
    queued_bytes: AtomicUsize,
    queue_bytes_cap: usize,
    queue_messages_cap: usize,
    writer_cpu_ns: AtomicU64,
    rejected: Mutex<BTreeMap<String, u64>>,
    error: Mutex<Option<String>>,
}

impl Shared {
    fn reject(&self, reason: &Rejection) {
        let mut map = self.rejected.lock().unwrap_or_else(|p| p.into_inner());
        *map.entry(reason.code().to_string()).or_default() += 1;
    }

    fn stats(&self) -> RecordStats {
        RecordStats {
            file: self.file.clone(),
            bytes: self.bytes.load(Ordering::Relaxed),
            messages: self.written.load(Ordering::Relaxed),
            received: self.received.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            rejected: self
                .rejected
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
            chunks: self.chunks.load(Ordering::Relaxed),
            duration_s: self.started.elapsed().as_secs_f64(),
            writer_cpu_s: self.writer_cpu_ns.load(Ordering::Relaxed) as f64 * 1e-9,
            queued: self.queued.load(Ordering::Relaxed),
            error: self.error.lock().unwrap_or_else(|p| p.into_inner()).clone(),
        }
    }
}

/// The queue's sending side, shared by every callback.
#[derive(Clone)]
pub(crate) struct Feed {
    shared: Arc<Shared>,
    tx: SyncSender<Item>,
}

impl Feed {
    /// Classifies one sample and queues it; rejections and drops are counted here.
    fn offer(&self, sample: ingest::RawSample<'_>) -> Result<(), Rejection> {
        self.shared.received.fetch_add(1, Ordering::Relaxed);
        let entry = match ingest::classify(sample) {
            Ok(e) => e,
            Err(r) => {
                self.shared.reject(&r);
                return Err(r);
            }
        };
        let len = entry.data.len();
        // Camera frames may fill the configured queue; commands, controls, events and chunks
        // have a quarter more on top, so a burst of frames never costs an e-stop its record.
        let (bytes, messages) = (self.shared.queue_bytes_cap, self.shared.queue_messages_cap);
        let (byte_cap, message_cap) = if entry.type_name == ingest::CAMERA_TYPE {
            (bytes, messages)
        } else {
            (bytes + bytes / 4, messages + messages / 4)
        };
        // Both counts are reserved before the send: the disk thread may take the message and
        // subtract it before this thread returns, and a count incremented only after the send
        // would briefly wrap below zero and make a concurrent callback drop its sample.
        let queued_before = self.shared.queued.fetch_add(1, Ordering::Relaxed);
        let bytes_before = self.shared.queued_bytes.fetch_add(len, Ordering::Relaxed);
        let fits = queued_before < message_cap && bytes_before + len <= byte_cap;
        if fits && self.tx.try_send(Item::Message(entry)).is_ok() {
            return Ok(());
        }
        self.shared.queued.fetch_sub(1, Ordering::Relaxed);
        self.shared.queued_bytes.fetch_sub(len, Ordering::Relaxed);
        self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        Err(Rejection::QueueFull)
    }
}

/// Starts recordings.
pub struct Recorder;

impl Recorder {
    /// Creates the file, starts the disk thread and subscribes to the robot's and the policy
    /// services' keys on `session`. Messages the console publishes on this same session reach
    /// the subscription too and are recorded like any other.
    pub fn start(
        session: &zenoh::Session,
        options: RecordOptions,
    ) -> Result<RecorderHandle, RecordError> {
        let robot_keys = keys::robot_all(&options.robot)?;
        let (feed, thread) = Self::start_writer(options)?;
        let mut subscribers = Vec::new();
        for key in [robot_keys, keys::ALL_POLICY.to_string()] {
            let f = feed.clone();
            let sub = session
                .declare_subscriber(&key)
                .callback(move |sample| {
                    let _ = f.offer(ingest::RawSample::from_zenoh(&sample));
                })
                .wait()
                .map_err(ZenohError::doing(format!("subscribing to {key}")))?;
            subscribers.push(sub);
        }
        Ok(RecorderHandle {
            subscribers,
            feed,
            thread: Some(thread),
        })
    }

    /// A recorder with no subscription: the caller feeds it with
    /// [`RecorderHandle::record_sent`] (benchmarks of the disk path, tools that own the input).
    pub fn start_detached(options: RecordOptions) -> Result<RecorderHandle, RecordError> {
        keys::robot_all(&options.robot)?;
        let (feed, thread) = Self::start_writer(options)?;
        Ok(RecorderHandle {
            subscribers: Vec::new(),
            feed,
            thread: Some(thread),
        })
    }

    #[allow(clippy::type_complexity)]
    fn start_writer(
        options: RecordOptions,
    ) -> Result<(Feed, JoinHandle<Result<WrittenSummary, WriteError>>), RecordError> {
        let writer = SessionWriter::create(&options.out, options.chunks)?;
        let shared = Arc::new(Shared {
            file: options.out.clone(),
            started: Instant::now(),
            received: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            written: AtomicU64::new(0),
            chunks: AtomicU64::new(0),
            bytes: writer.bytes_counter(),
            queued: AtomicUsize::new(0),
            queued_bytes: AtomicUsize::new(0),
            queue_bytes_cap: options.queue_bytes,
            queue_messages_cap: options.queue_messages.max(1),
            writer_cpu_ns: AtomicU64::new(0),
            rejected: Mutex::new(BTreeMap::new()),
            error: Mutex::new(None),
        });
        let messages = options.queue_messages.max(1);
        // Room for the reserve on top of the frames' share (see `Feed::offer`).
        let (tx, rx) = mpsc::sync_channel(messages + messages / 4);
        let thread_shared = shared.clone();
        let thread = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || {
                let result = DiskThread::new(writer, rx, thread_shared.clone(), &options).run();
                if let Err(e) = &result {
                    *thread_shared
                        .error
                        .lock()
                        .unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
                }
                result
            })
            .map_err(RecordError::Spawn)?;
        Ok((Feed { shared, tx }, thread))
    }
}

/// A running recording; dropping it stops the recording and closes the file.
pub struct RecorderHandle {
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    feed: Feed,
    thread: Option<JoinHandle<Result<WrittenSummary, WriteError>>>,
}

impl RecorderHandle {
    /// Live numbers for a status line.
    pub fn stats(&self) -> RecordStats {
        self.feed.shared.stats()
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.feed.shared.file
    }

    /// Records a message that did not pass through this recorder's session (e.g. sent on
    /// another session). `key` must be a key of the system; the payload is the encoded message
    /// of the key's type. Camera frames take their protocol header as `attachment`.
    pub fn record_sent(
        &self,
        key: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<(), RecordError> {
        self.feed
            .offer(ingest::RawSample::trusted(key, payload, attachment))
            .map_err(|reason| RecordError::Rejected {
                key: key.to_string(),
                reason,
            })
    }

    /// Unsubscribes, writes what is queued, the closing metadata and the summary section.
    pub fn stop(mut self) -> Result<RecordSummary, RecordError> {
        self.stop_inner(Vec::new())
    }

    /// As [`RecorderHandle::stop`], also writing metadata records known only at the end (an
    /// episode's outcome), each as (name, entries).
    pub fn stop_with_metadata(
        mut self,
        records: Vec<(String, BTreeMap<String, String>)>,
    ) -> Result<RecordSummary, RecordError> {
        self.stop_inner(records)
    }

    fn stop_inner(
        &mut self,
        records: Vec<(String, BTreeMap<String, String>)>,
    ) -> Result<RecordSummary, RecordError> {
        for sub in self.subscribers.drain(..) {
            let _ = sub.undeclare().wait();
        }
        let Some(thread) = self.thread.take() else {
            return Err(RecordError::WriterPanicked);
        };
        // Blocking send: the queue drains while we wait, and a finished thread makes it fail.
        let _ = self.feed.tx.send(Item::Stop(records));
        let written = thread.join().map_err(|_| RecordError::WriterPanicked)??;
        Ok(RecordSummary {
            stats: self.stats(),
            written,
        })
    }
}

impl Drop for RecorderHandle {
    fn drop(&mut self) {
        if self.thread.is_some() {
            if let Err(e) = self.stop_inner(Vec::new()) {
                tracing::error!("closing recording {}: {e}", self.path().display());
            }
        }
    }
}

/// CPU time consumed by the calling thread.
pub fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return Duration::ZERO;
    }
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// The disk thread: drains the queue into the writer, closes chunks by age, and keeps the
/// session metadata.
struct DiskThread {
    writer: SessionWriter,
    rx: Receiver<Item>,
    shared: Arc<Shared>,
    robot: String,
    session_meta: BTreeMap<String, String>,
    robot_seen: bool,
    policies_seen: HashSet<String>,
    instructions: BTreeMap<u64, String>,
}

impl DiskThread {
    fn new(
        writer: SessionWriter,
        rx: Receiver<Item>,
        shared: Arc<Shared>,
        options: &RecordOptions,
    ) -> Self {
        let start_ns = schemas::time::now_ns();
        let mut session_meta = options.metadata.clone();
        session_meta.insert("robot".into(), options.robot.clone());
        session_meta.insert("start_time_ns".into(), start_ns.to_string());
        session_meta.insert(
            "recorder".into(),
            concat!("operator-console ", env!("CARGO_PKG_VERSION")).into(),
        );
        session_meta.insert(
            "protocol_version".into(),
            schemas::PROTOCOL_VERSION.to_string(),
        );
        DiskThread {
            writer,
            rx,
            shared,
            robot: options.robot.clone(),
            session_meta,
            robot_seen: false,
            policies_seen: HashSet::new(),
            instructions: BTreeMap::new(),
        }
    }

    fn run(mut self) -> Result<WrittenSummary, WriteError> {
        self.writer.metadata(
            metadata_names::SESSION,
            std::mem::take(&mut self.session_meta),
        )?;
        let mut extra = Vec::new();
        loop {
            let item = match self.writer.chunk_deadline() {
                Some(deadline) => self
                    .rx
                    .recv_timeout(deadline.saturating_duration_since(Instant::now())),
                None => self.rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
            };
            match item {
                Ok(Item::Message(entry)) => {
                    self.shared.queued.fetch_sub(1, Ordering::Relaxed);
                    self.shared
                        .queued_bytes
                        .fetch_sub(entry.data.len(), Ordering::Relaxed);
                    self.write(entry)?;
                }
                Ok(Item::Stop(records)) => {
                    extra = records;
                    break;
                }
                Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {}
            }
            self.writer.tick(Instant::now())?;
            self.publish_progress();
        }
        // Samples that were queued before the stop request are written too.
        while let Ok(Item::Message(entry)) = self.rx.try_recv() {
            self.shared.queued.fetch_sub(1, Ordering::Relaxed);
            self.shared
                .queued_bytes
                .fetch_sub(entry.data.len(), Ordering::Relaxed);
            self.write(entry)?;
        }
        self.writer.close_chunk()?;
        self.publish_progress();
        let instructions = std::mem::take(&mut self.instructions)
            .into_iter()
            .map(|(id, text)| (id.to_string(), text))
            .collect();
        self.writer
            .metadata(metadata_names::INSTRUCTIONS, instructions)?;
        for (name, entries) in extra {
            self.writer.metadata(&name, entries)?;
        }
        let stats = self.shared.stats();
        let mut closing = BTreeMap::new();
        closing.insert("end_time_ns".into(), schemas::time::now_ns().to_string());
        closing.insert("messages".into(), stats.messages.to_string());
        closing.insert("received".into(), stats.received.to_string());
        closing.insert("dropped".into(), stats.dropped.to_string());
        for (reason, n) in &stats.rejected {
            closing.insert(format!("rejected.{reason}"), n.to_string());
        }
        self.writer.metadata(metadata_names::RECORDING, closing)?;
        let summary = self.writer.finish()?;
        Ok(summary)
    }

    fn publish_progress(&self) {
        self.shared
            .writer_cpu_ns
            .store(thread_cpu_time().as_nanos() as u64, Ordering::Relaxed);
    }

    fn write(&mut self, entry: Entry) -> Result<(), WriteError> {
        let channel = self.writer.channel(&entry.topic, entry.type_name)?;
        self.writer.write(
            channel,
            entry.sequence,
            entry.log_time,
            entry.publish_time,
            &entry.data,
        )?;
        self.shared.written.fetch_add(1, Ordering::Relaxed);
        self.shared
            .chunks
            .store(self.writer.chunks(), Ordering::Relaxed);
        self.observe(&entry)
    }

    /// Session facts that live in messages: robot embodiment, policy models, instructions.
    fn observe(&mut self, entry: &Entry) -> Result<(), WriteError> {
        use schemas::codec::decode_bytes;
        match entry.type_name {
            "rdt.AgentStatus" if !self.robot_seen => {
                if let Ok(s) = decode_bytes::<AgentStatus>(&entry.data) {
                    self.robot_seen = true;
                    let mut m = BTreeMap::new();
                    m.insert("robot".into(), self.robot.clone());
                    m.insert("embodiment".into(), s.embodiment);
                    m.insert("rate_hz".into(), s.rate_hz.to_string());
                    m.insert("first_seen_ns".into(), entry.log_time.to_string());
                    self.writer.metadata(metadata_names::ROBOT, m)?;
                }
            }
            "rdt.PolicyStatus" => {
                if let Ok(s) = decode_bytes::<PolicyStatus>(&entry.data) {
                    if self.policies_seen.insert(s.service_id.clone()) {
                        let mut m = BTreeMap::new();
                        m.insert("service_id".into(), s.service_id.clone());
                        m.insert("model_id".into(), s.model_id);
                        m.insert("trained".into(), s.trained.to_string());
                        m.insert("device".into(), s.device);
                        m.insert("dtype".into(), s.dtype);
                        m.insert("max_batch".into(), s.max_batch.to_string());
                        m.insert("source".into(), "rdt.PolicyStatus".into());
                        let name = format!("{}{}", metadata_names::POLICY_PREFIX, s.service_id);
                        self.writer.metadata(&name, m)?;
                    }
                }
            }
            "rdt.ActionChunk" => {
                if let Ok(c) = decode_bytes::<ActionChunk>(&entry.data) {
                    if self.policies_seen.insert(c.service_id.clone()) {
                        let mut m = BTreeMap::new();
                        m.insert("service_id".into(), c.service_id.clone());
                        m.insert("model_id".into(), c.model_id);
                        m.insert("trained".into(), c.trained.to_string());
                        m.insert("source".into(), "rdt.ActionChunk".into());
                        let name = format!("{}{}", metadata_names::POLICY_PREFIX, c.service_id);
                        self.writer.metadata(&name, m)?;
                    }
                }
            }
            "rdt.Instruction" => {
                if let Ok(i) = decode_bytes::<Instruction>(&entry.data) {
                    self.instructions.insert(i.instruction_id, i.text);
                }
            }
            _ => {}
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use schemas::codec;
    use schemas::messages::{Control, ControlCommand, Header};

    /// Issue 12 item 11: with the disk thread stalled, camera frames fill the configured queue
    /// and are dropped after it; an e-stop still gets in, into the reserve on top.
    /// A feed whose queue holds `messages` frames (plus the reserve) and 1 MiB.
    fn feed(messages: usize, tx: SyncSender<Item>) -> Feed {
        Feed {
            shared: Arc::new(Shared {
                file: PathBuf::from("unused.mcap"),
                started: Instant::now(),
                received: AtomicU64::new(0),
                dropped: AtomicU64::new(0),
                written: AtomicU64::new(0),
                chunks: AtomicU64::new(0),
                bytes: Arc::new(AtomicU64::new(0)),
                queued: AtomicUsize::new(0),
                queued_bytes: AtomicUsize::new(0),
                queue_bytes_cap: 1 << 20,
                queue_messages_cap: messages,
                writer_cpu_ns: AtomicU64::new(0),
                rejected: Mutex::new(BTreeMap::new()),
                error: Mutex::new(None),
            }),
            tx,
        }
    }

    fn frame() -> Vec<u8> {
        codec::encode(&foxglove::messages::CompressedImage {
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff, 0xd9].into(),
            ..Default::default()
        })
    }

    #[test]
    fn camera_frames_leave_room_for_an_estop() {
        let (tx, _rx) = mpsc::sync_channel(10);
        let feed = feed(8, tx);
        let frame = frame();
        let accepted = (0..20)
            .filter(|_| {
                feed.offer(ingest::RawSample::trusted(
                    "rdt/r1/cam/exterior",
                    &frame,
                    None,
                ))
                .is_ok()
            })
            .count();
        assert_eq!(accepted, 8, "frames may take the 8 configured slots");
        assert_eq!(feed.shared.dropped.load(Ordering::Relaxed), 12);
        let estop = codec::encode(&Control {
            header: Some(Header::new("console", 1, 5)),
            command: ControlCommand::Estop as i32,
        });
        for _ in 0..2 {
            feed.offer(ingest::RawSample::trusted("rdt/r1/control", &estop, None))
                .unwrap();
        }
    }

    /// Two callbacks offering while the disk thread drains at once: nothing may be dropped
    /// while the queue has room. (Counting a message only after its send let the disk thread's
    /// decrement wrap the count below zero, and a concurrent callback then saw a full queue:
    /// the CI flake "the recorder dropped messages: 1".)
    #[test]
    fn concurrent_callbacks_with_room_never_drop() {
        const PER_THREAD: usize = 20_000;
        let (tx, rx) = mpsc::sync_channel(4 * PER_THREAD);
        let feed = feed(2 * PER_THREAD, tx);
        let shared = feed.shared.clone();
        let drain = std::thread::spawn(move || {
            let mut n = 0;
            while let Ok(Item::Message(entry)) = rx.recv() {
                shared.queued.fetch_sub(1, Ordering::Relaxed);
                shared
                    .queued_bytes
                    .fetch_sub(entry.data.len(), Ordering::Relaxed);
                n += 1;
            }
            n
        });
        let frame = frame();
        std::thread::scope(|s| {
            for _ in 0..2 {
                s.spawn(|| {
                    for _ in 0..PER_THREAD {
                        let _ = feed.offer(ingest::RawSample::trusted(
                            "rdt/r1/cam/exterior",
                            &frame,
                            None,
                        ));
                    }
                });
            }
        });
        let dropped = feed.shared.dropped.load(Ordering::Relaxed);
        drop(feed);
        let drained = drain.join().unwrap();
        assert_eq!(dropped, 0, "dropped with room in the queue");
        assert_eq!(drained, 2 * PER_THREAD);
    }
}
