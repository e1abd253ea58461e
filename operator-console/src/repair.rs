//! `operator-console repair`: a recording cut short (killed recorder, full disk, power loss)
//! has its chunks but no summary; this reads everything up to the cut and writes a complete
//! file with the same channels, schemas and metadata, plus a summary section and indexes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::record::reader::{End, FileRecord, ReadError, SessionReader};
use crate::record::writer::{ChunkPolicy, SessionWriter, WriteError};

/// A repair that could not be done.
#[derive(Debug, thiserror::Error)]
pub enum RepairError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("{path}: channel {topic:?} has no schema, so its messages cannot be kept decodable")]
    NoSchema { path: PathBuf, topic: String },
    #[error("replacing {path} with the repaired file: {source}")]
    Replace {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// What a repair found and kept.
#[derive(Debug, Clone, Serialize)]
pub struct RepairReport {
    pub input: PathBuf,
    pub output: PathBuf,
    pub messages: u64,
    pub metadata: u64,
    pub channels: usize,
    /// Whether the input was already a complete file.
    pub was_complete: bool,
    /// Where and why the input stopped, when it was cut.
    pub cut_after_bytes: Option<u64>,
    pub cut_reason: Option<String>,
}

/// Repairs `input` into `output`; with `output` `None` the input is replaced in place
/// (through a temporary file and a rename, so a failure never leaves less than before).
pub fn repair(input: &Path, output: Option<&Path>) -> Result<RepairReport, RepairError> {
    let target = output.map(Path::to_path_buf).unwrap_or_else(|| {
        let mut p = input.as_os_str().to_owned();
        p.push(".repair-tmp");
        PathBuf::from(p)
    });
    // A stale temporary file from an earlier failed attempt is ours to replace.
    if output.is_none() {
        let _ = std::fs::remove_file(&target);
    }
    let mut reader = SessionReader::open(input)?;
    let mut writer = SessionWriter::create(&target, ChunkPolicy::default())?;
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let (mut messages, mut metadata) = (0u64, 0u64);
    for record in reader.by_ref() {
        match record {
            FileRecord::Message(m) => {
                let id = match channels.get(&m.channel.id) {
                    Some(&id) => id,
                    None => {
                        let schema =
                            m.channel
                                .schema
                                .as_ref()
                                .ok_or_else(|| RepairError::NoSchema {
                                    path: input.to_path_buf(),
                                    topic: m.channel.topic.clone(),
                                })?;
                        let id = writer.channel_with_schema(
                            &m.channel.topic,
                            &schema.name,
                            &schema.encoding,
                            &schema.data,
                        )?;
                        channels.insert(m.channel.id, id);
                        id
                    }
                };
                writer.write(id, m.sequence, m.log_time, m.publish_time, &m.data)?;
                messages += 1;
            }
            FileRecord::Metadata(md) => {
                writer.metadata(&md.name, md.metadata)?;
                metadata += 1;
            }
        }
    }
    let end = reader.end().clone();
    writer.finish()?;
    if output.is_none() {
        std::fs::rename(&target, input).map_err(|source| RepairError::Replace {
            path: input.to_path_buf(),
            source,
        })?;
    }
    let (cut_after_bytes, cut_reason) = match end {
        End::Cut {
            after_bytes,
            reason,
        } => (Some(after_bytes), Some(reason)),
        _ => (None, None),
    };
    Ok(RepairReport {
        input: input.to_path_buf(),
        output: output
            .map(Path::to_path_buf)
            .unwrap_or_else(|| input.to_path_buf()),
        messages,
        metadata,
        channels: channels.len(),
        was_complete: cut_reason.is_none(),
        cut_after_bytes,
        cut_reason,
    })
}

impl std::fmt::Display for RepairReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (&self.cut_after_bytes, &self.cut_reason) {
            (Some(at), Some(reason)) => writeln!(
                f,
                "{}: cut after {at} bytes ({reason})",
                self.input.display()
            )?,
            _ => writeln!(f, "{}: complete file", self.input.display())?,
        }
        write!(
            f,
            "wrote {}: {} messages on {} channels, {} metadata records, with summary and indexes",
            self.output.display(),
            self.messages,
            self.channels,
            self.metadata
        )
    }
}
