//! The MCAP layout of a session file: one channel per key, protobuf schemas, zstd chunks that
//! are closed by size and by age and reach the OS as soon as they are closed.
//!
//! Chunks are built in memory (`disable_seeking`) and written in one piece, then the file is
//! flushed (and synced to disk on a thread of its own), so a process killed at any moment
//! leaves every closed chunk intact on disk and at most one partial record at the end. The recorder and `repair` both write through here, so a
//! repaired file has the same layout as a recorded one.

use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};
use mcap::write::NoSeek;
use mcap::{Compression, WriteOptions};

/// MCAP profile name written in the header (no ROS conventions apply).
pub const PROFILE: &str = "";
/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "protobuf";

/// A session file that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("creating {path}: {source}")]
    Create { path: PathBuf, source: io::Error },
    #[error("writing {path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("topic {topic:?}: no schema for message type {type_name:?}")]
    UnknownType { topic: String, type_name: String },
    #[error("writing {path}: channel {channel} was never added")]
    UnknownChannel { path: PathBuf, channel: u16 },
}

/// When chunks are closed and how hard they are compressed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkPolicy {
    /// Close a chunk once its uncompressed messages reach this many bytes.
    pub max_bytes: u64,
    /// Close a chunk once it has been open this long (bounds what a crash can lose).
    pub max_age: Duration,
    /// zstd level; 1 is fast and camera JPEGs barely compress anyway.
    pub zstd_level: u32,
}

impl Default for ChunkPolicy {
    fn default() -> Self {
        ChunkPolicy {
            max_bytes: 4 << 20,
            max_age: Duration::from_secs(1),
            zstd_level: 1,
        }
    }
}

/// What a finished file holds.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct WrittenSummary {
    pub messages: u64,
    pub chunks: u64,
    pub channels: usize,
    pub bytes: u64,
}

/// Counts the bytes that reach the file, so live stats show the size on disk.
struct CountingFile {
    file: BufWriter<File>,
    bytes: Arc<AtomicU64>,
    syncer: Syncer,
}

/// Puts what was flushed onto the disk (`fdatasync`) on its own thread: a sync can take long
/// on a busy disk, and the recorder must keep draining its queue meanwhile. Requests made
/// while a sync runs are served by the next one; a failed sync is reported by the next request.
struct Syncer {
    shared: Arc<(Mutex<SyncState>, Condvar)>,
    thread: Option<std::thread::JoinHandle<()>>,
}

#[derive(Default)]
struct SyncState {
    pending: bool,
    stop: bool,
    error: Option<io::Error>,
}

impl Syncer {
    fn start(file: File) -> io::Result<Syncer> {
        let shared = Arc::new((Mutex::new(SyncState::default()), Condvar::new()));
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("recorder-sync".into())
            .spawn(move || {
                let (lock, wake) = &*s;
                let mut state = lock.lock().unwrap_or_else(|p| p.into_inner());
                loop {
                    if state.pending {
                        state.pending = false;
                        drop(state);
                        let result = file.sync_data();
                        state = lock.lock().unwrap_or_else(|p| p.into_inner());
                        if let Err(e) = result {
                            state.error.get_or_insert(e);
                        }
                    } else if state.stop {
                        return;
                    } else {
                        state = wake.wait(state).unwrap_or_else(|p| p.into_inner());
                    }
                }
            })?;
        Ok(Syncer {
            shared,
            thread: Some(thread),
        })
    }

    /// Asks for a sync of everything flushed so far; returns the error of an earlier one.
    fn request(&self) -> io::Result<()> {
        let (lock, wake) = &*self.shared;
        let mut state = lock.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(e) = state.error.take() {
            return Err(e);
        }
        state.pending = true;
        wake.notify_one();
        Ok(())
    }
}

impl Drop for Syncer {
    fn drop(&mut self) {
        let (lock, wake) = &*self.shared;
        lock.lock().unwrap_or_else(|p| p.into_inner()).stop = true;
        wake.notify_one();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Write for CountingFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.file.write(buf)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    /// Called when a chunk or metadata record closes: out of the buffer, and soon onto the disk
    /// ([`Syncer`]), so a power cut, not only a crash, loses little more than the open chunk.
    /// With the default policy that is one sync a second.
    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()?;
        self.syncer.request()
    }
}

/// Writes one session file.
pub struct SessionWriter {
    path: PathBuf,
    mcap: Option<mcap::Writer<NoSeek<CountingFile>>>,
    policy: ChunkPolicy,
    channels: HashMap<String, u16>,
    chunk_opened: Option<Instant>,
    chunk_bytes: u64,
    chunks: u64,
    messages: u64,
    bytes: Arc<AtomicU64>,
}

impl SessionWriter {
    /// Creates `path` (failing if it exists, so a session is never overwritten by accident).
    pub fn create(path: &Path, policy: ChunkPolicy) -> Result<SessionWriter, WriteError> {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|source| WriteError::Create {
                path: path.to_path_buf(),
                source,
            })?;
        let created = |source| WriteError::Create {
            path: path.to_path_buf(),
            source,
        };
        let syncer = Syncer::start(file.try_clone().map_err(created)?).map_err(created)?;
        let bytes = Arc::new(AtomicU64::new(0));
        let sink = CountingFile {
            file: BufWriter::with_capacity(256 << 10, file),
            bytes: bytes.clone(),
            syncer,
        };
        let mcap = WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("operator-console ", env!("CARGO_PKG_VERSION")))
            .compression(Some(Compression::Zstd))
            .compression_level(policy.zstd_level)
            .compression_threads(0)
            // We close chunks ourselves (size and age), see `write`.
            .chunk_size(None)
            .disable_seeking(true)
            .create(NoSeek::new(sink))
            .map_err(|source| WriteError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(SessionWriter {
            path: path.to_path_buf(),
            mcap: Some(mcap),
            policy,
            channels: HashMap::new(),
            chunk_opened: None,
            chunk_bytes: 0,
            chunks: 0,
            messages: 0,
            bytes,
        })
    }

    /// A counter of the bytes written to the file so far, shared with live stats.
    pub fn bytes_counter(&self) -> Arc<AtomicU64> {
        self.bytes.clone()
    }

    /// Chunks closed so far.
    pub fn chunks(&self) -> u64 {
        self.chunks
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn mcap_err(&self, source: mcap::McapError) -> WriteError {
        WriteError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn writer(&mut self) -> &mut mcap::Writer<NoSeek<CountingFile>> {
        self.mcap
            .as_mut()
            .expect("the mcap writer lives until finish() consumes self")
    }

    /// The channel for `topic`, created on first use with the schema of `type_name` from the
    /// contract (`schemas::schema_for`).
    pub fn channel(&mut self, topic: &str, type_name: &str) -> Result<u16, WriteError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let schema = schemas::schema_for(type_name).ok_or_else(|| WriteError::UnknownType {
            topic: topic.to_string(),
            type_name: type_name.to_string(),
        })?;
        self.channel_with_schema(topic, &schema.name, schema.encoding, &schema.data)
    }

    /// The channel for `topic` with an explicit schema (repair keeps the file's own schemas).
    pub fn channel_with_schema(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
    ) -> Result<u16, WriteError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let w = self.writer();
        let result = w
            .add_schema(schema_name, schema_encoding, schema_data)
            .and_then(|schema_id| {
                w.add_channel(schema_id, topic, MESSAGE_ENCODING, &BTreeMap::new())
            });
        let id = result.map_err(|e| self.mcap_err(e))?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Appends a message; closes the chunk when it reaches the size bound.
    pub fn write(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        if !self.channels.values().any(|&c| c == channel) {
            return Err(WriteError::UnknownChannel {
                path: self.path.clone(),
                channel,
            });
        }
        let header = MessageHeader {
            channel_id: channel,
            sequence,
            log_time,
            publish_time,
        };
        let result = self.writer().write_to_known_channel(&header, data);
        result.map_err(|e| self.mcap_err(e))?;
        self.messages += 1;
        self.chunk_opened.get_or_insert_with(Instant::now);
        // Record overhead: opcode, length, header fields.
        self.chunk_bytes += data.len() as u64 + 31;
        if self.chunk_bytes >= self.policy.max_bytes {
            self.close_chunk()?;
        }
        Ok(())
    }

    /// When the open chunk must be closed by age, if one is open.
    pub fn chunk_deadline(&self) -> Option<Instant> {
        self.chunk_opened.map(|t| t + self.policy.max_age)
    }

    /// Closes the open chunk if it is older than the policy allows.
    pub fn tick(&mut self, now: Instant) -> Result<(), WriteError> {
        match self.chunk_deadline() {
            Some(deadline) if now >= deadline => self.close_chunk(),
            _ => Ok(()),
        }
    }

    /// Closes the open chunk (if any) and flushes the file, so everything written so far
    /// survives a crash.
    pub fn close_chunk(&mut self) -> Result<(), WriteError> {
        if self.chunk_opened.is_none() {
            return Ok(());
        }
        let result = self.writer().flush();
        result.map_err(|e| self.mcap_err(e))?;
        self.chunks += 1;
        self.chunk_opened = None;
        self.chunk_bytes = 0;
        Ok(())
    }

    /// Writes a metadata record (this closes the open chunk first, as MCAP requires).
    pub fn metadata(
        &mut self,
        name: &str,
        entries: BTreeMap<String, String>,
    ) -> Result<(), WriteError> {
        self.close_chunk()?;
        let record = Metadata {
            name: name.to_string(),
            metadata: entries,
        };
        let w = self.writer();
        let result = w.write_metadata(&record).and_then(|()| w.flush());
        result.map_err(|e| self.mcap_err(e))
    }

    /// Writes the summary section (channels, statistics, chunk and metadata indexes) and
    /// closes the file.
    pub fn finish(mut self) -> Result<WrittenSummary, WriteError> {
        self.close_chunk()?;
        let mut mcap = self
            .mcap
            .take()
            .expect("the mcap writer lives until finish() consumes self");
        let summary = mcap.finish().map_err(|e| self.mcap_err(e))?;
        let mut sink = mcap.into_inner().into_inner();
        sink.flush().map_err(|source| WriteError::Create {
            path: self.path.clone(),
            source,
        })?;
        let file = sink.file.into_inner().map_err(|e| WriteError::Create {
            path: self.path.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(|source| WriteError::Create {
            path: self.path.clone(),
            source,
        })?;
        let stats = summary.stats.unwrap_or_default();
        Ok(WrittenSummary {
            messages: stats.message_count,
            chunks: stats.chunk_count as u64,
            channels: summary.channels.len(),
            bytes: self.bytes.load(Ordering::Relaxed),
        })
    }
}

impl Drop for SessionWriter {
    /// A writer dropped without `finish` (an error path) still closes its file properly.
    fn drop(&mut self) {
        if let Some(mut mcap) = self.mcap.take() {
            let _ = mcap.finish();
            let _ = mcap.into_inner().into_inner().flush();
        }
    }
}
