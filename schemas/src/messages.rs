//! Protobuf messages generated from `proto/rdt.proto`, and their schemas for recorders.

use std::sync::atomic::{AtomicU64, Ordering};

include!(concat!(env!("OUT_DIR"), "/rdt.rs"));

/// The compiled FileDescriptorSet of `proto/rdt.proto`.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/rdt_descriptor.bin"));

/// A message type's schema as an MCAP writer or Foxglove wants it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MessageSchema {
    /// Fully qualified protobuf name, e.g. `rdt.ActionChunk` or `foxglove.CompressedImage`.
    pub name: String,
    /// Schema encoding (`protobuf`).
    pub encoding: &'static str,
    /// A serialized FileDescriptorSet that contains the message type.
    pub data: Vec<u8>,
}

/// Every message type defined in `rdt.proto` that travels on its own key.
pub const RDT_MESSAGE_TYPES: &[&str] = &[
    "rdt.InferenceRequest",
    "rdt.ActionChunk",
    "rdt.ErrorReply",
    "rdt.JointState",
    "rdt.JointCommand",
    "rdt.AgentStatus",
    "rdt.PolicyStatus",
    "rdt.Instruction",
    "rdt.Control",
    "rdt.Event",
];

/// The schema for a fully qualified message type name, or `None` if the type is unknown.
///
/// Covers the `rdt.*` messages and the Foxglove types the system publishes
/// (`foxglove.CompressedImage`, `foxglove.JointStates`).
pub fn schema_for(type_name: &str) -> Option<MessageSchema> {
    use foxglove::Encode;
    let foxglove_schema = match type_name {
        "foxglove.CompressedImage" => foxglove::messages::CompressedImage::get_schema(),
        "foxglove.JointStates" => foxglove::messages::JointStates::get_schema(),
        name if RDT_MESSAGE_TYPES.contains(&name) => {
            return Some(MessageSchema {
                name: name.to_string(),
                encoding: "protobuf",
                data: FILE_DESCRIPTOR_SET.to_vec(),
            })
        }
        _ => return None,
    }?;
    Some(MessageSchema {
        name: foxglove_schema.name,
        encoding: "protobuf",
        data: foxglove_schema.data.into_owned(),
    })
}

impl Header {
    /// A header of the current protocol version.
    pub fn new(robot_id: impl Into<String>, seq: u64, stamp_ns: u64) -> Self {
        Header {
            protocol_version: crate::PROTOCOL_VERSION,
            robot_id: robot_id.into(),
            seq,
            stamp_ns,
            sender_id: String::new(),
        }
    }
}

/// 16 hex digits from the process's random hasher keys, the pid and the time: unique enough
/// that two senders never share an id, with no dependency on a random number crate.
fn random_sender_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.write_u64(crate::time::now_ns());
    format!("{:016x}", h.finish())
}

/// Hands out headers with increasing sequence numbers for one sender and topic.
#[derive(Debug)]
pub struct HeaderSource {
    robot_id: String,
    sender_id: String,
    seq: AtomicU64,
}

impl HeaderSource {
    /// A source whose first header has sequence number 1.
    pub fn new(robot_id: impl Into<String>) -> Self {
        HeaderSource {
            robot_id: robot_id.into(),
            sender_id: random_sender_id(),
            seq: AtomicU64::new(0),
        }
    }

    /// The random id this source puts in every header's `sender_id`.
    pub fn sender_id(&self) -> &str {
        &self.sender_id
    }

    /// The next header, stamped now.
    pub fn next(&self) -> Header {
        self.next_at(crate::time::now_ns())
    }

    /// Makes `header` the next header, stamped now, reusing its strings' buffers (for a
    /// message rebuilt in place on a real-time thread).
    pub fn fill(&self, header: &mut Header) {
        header.protocol_version = crate::PROTOCOL_VERSION;
        header.robot_id.clone_from(&self.robot_id);
        header.sender_id.clone_from(&self.sender_id);
        header.seq = self.seq.fetch_add(1, Ordering::Relaxed) + 1;
        header.stamp_ns = crate::time::now_ns();
    }

    /// The next header, stamped `stamp_ns` (when the thing it heads happened, for a message
    /// built later on another thread).
    pub fn next_at(&self, stamp_ns: u64) -> Header {
        Header {
            sender_id: self.sender_id.clone(),
            ..Header::new(
                self.robot_id.clone(),
                self.seq.fetch_add(1, Ordering::Relaxed) + 1,
                stamp_ns,
            )
        }
    }
}
