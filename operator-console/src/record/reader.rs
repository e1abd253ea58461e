//! A tolerant streaming reader of session files: it yields messages and metadata in file order
//! and, on a file cut by a crash, stops at the cut and says where and why instead of failing.
//!
//! Review, replay, repair and the tests all read through here, so a truncated recording is
//! handled the same way everywhere.

use std::borrow::Cow;
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::read::ChannelAccumulator;
use mcap::records::{op, Metadata, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::Message;

/// A session file that could not be opened at all.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("opening {path}: {source}")]
    Open { path: PathBuf, source: io::Error },
}

/// One record of interest, in file order.
#[derive(Debug)]
pub enum FileRecord {
    Message(Message<'static>),
    Metadata(Metadata),
}

/// How reading ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum End {
    /// Not read to the end yet.
    Open,
    /// The data section ended with its data end record: the file was closed properly.
    Complete,
    /// The file stops early (a killed recorder) or is damaged; everything before was read.
    Cut { after_bytes: u64, reason: String },
}

/// Streams a session file; see the module docs.
pub struct SessionReader<R = BufReader<File>> {
    source: R,
    reader: LinearReader,
    channels: ChannelAccumulator<'static>,
    bytes_read: u64,
    end: End,
}

impl SessionReader<BufReader<File>> {
    /// Opens a file for streaming.
    pub fn open(path: &Path) -> Result<Self, ReadError> {
        let file = File::open(path).map_err(|source| ReadError::Open {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(Self::new(BufReader::with_capacity(1 << 20, file)))
    }
}

impl<R: Read> SessionReader<R> {
    /// Reads from any byte source.
    pub fn new(source: R) -> Self {
        SessionReader {
            source,
            reader: LinearReader::new_with_options(
                LinearReaderOptions::default()
                    .with_skip_end_magic(true)
                    .with_validate_chunk_crcs(true),
            ),
            channels: ChannelAccumulator::default(),
            bytes_read: 0,
            end: End::Open,
        }
    }

    /// How reading ended (meaningful once the iterator returned `None`).
    pub fn end(&self) -> &End {
        &self.end
    }

    fn cut(&mut self, reason: String) {
        self.end = End::Cut {
            after_bytes: self.bytes_read,
            reason,
        };
    }

    fn next_record(&mut self) -> Option<FileRecord> {
        if self.end != End::Open {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.cut("no data end record: the recorder did not close the file".into());
                    return None;
                }
                Some(Err(e)) => {
                    self.cut(e.to_string());
                    return None;
                }
                Some(Ok(event)) => event,
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need);
                    let read = loop {
                        match self.source.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                            Err(e) => {
                                self.cut(format!("read error: {e}"));
                                return None;
                            }
                        }
                    };
                    self.bytes_read += read as u64;
                    self.reader.notify_read(read);
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            if opcode == op::DATA_END {
                self.end = End::Complete;
                return None;
            }
            let record = match mcap::parse_record(opcode, data) {
                Ok(r) => r,
                Err(e) => {
                    self.cut(format!("bad record (opcode {opcode:#x}): {e}"));
                    return None;
                }
            };
            let linked = match record {
                Record::Schema { header, data } => self
                    .channels
                    .add_schema(header, Cow::Owned(data.into_owned()))
                    .map(|()| None),
                Record::Channel(channel) => self.channels.add_channel(channel).map(|()| None),
                Record::Message { header, data } => match self.channels.get(header.channel_id) {
                    Some(channel) => Ok(Some(FileRecord::Message(Message {
                        channel,
                        sequence: header.sequence,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        data: Cow::Owned(data.into_owned()),
                    }))),
                    None => Err(mcap::McapError::UnknownChannel(
                        header.sequence,
                        header.channel_id,
                    )),
                },
                Record::Metadata(m) => Ok(Some(FileRecord::Metadata(m))),
                _ => Ok(None),
            };
            match linked {
                Ok(Some(r)) => return Some(r),
                Ok(None) => continue,
                Err(e) => {
                    self.cut(e.to_string());
                    return None;
                }
            }
        }
    }
}

impl<R: Read> Iterator for SessionReader<R> {
    type Item = FileRecord;
    fn next(&mut self) -> Option<FileRecord> {
        self.next_record()
    }
}

/// Reads a whole file into memory (tests and small files): its records and how it ended.
pub fn read_all(path: &Path) -> Result<(Vec<FileRecord>, End), ReadError> {
    let mut reader = SessionReader::open(path)?;
    let records: Vec<FileRecord> = reader.by_ref().collect();
    Ok((records, reader.end().clone()))
}
