//! Encoding and decoding of wire messages, with the Zenoh `Encoding` naming the type.
//!
//! A payload is `application/protobuf` with the fully qualified message type as the encoding
//! schema (`application/protobuf;rdt.ActionChunk`). [`decode`] checks, in order: size, type,
//! protobuf bytes, protocol version, and the message's own invariants (dims, finite values).
//! It never panics; every failure is a [`DecodeError`] whose [`DecodeError::reason`] is a short
//! stable code for counters.

use crate::messages::{
    ActionChunk, AgentStatus, Control, ErrorReply, Event, Header, InferenceRequest, Instruction,
    JointCommand, JointState, PolicyStatus,
};
use foxglove::messages::CompressedImage;
use zenoh::bytes::Encoding;

/// Version of the wire protocol; bumped on incompatible changes to `rdt.proto`.
pub const PROTOCOL_VERSION: u32 = 1;

/// Why bytes could not become a valid message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("{type_name}: payload of {len} bytes exceeds the {max}-byte limit")]
    Oversize {
        type_name: &'static str,
        len: usize,
        max: usize,
    },
    #[error("expected a {expected} payload, got encoding {got:?}")]
    WrongType { expected: &'static str, got: String },
    #[error("{type_name}: malformed protobuf: {message}")]
    Malformed {
        type_name: &'static str,
        message: String,
    },
    #[error("{type_name}: no header")]
    MissingHeader { type_name: &'static str },
    #[error("{type_name}: protocol version {got}, this build speaks {expected}")]
    ProtocolVersion {
        type_name: &'static str,
        got: u32,
        expected: u32,
    },
    #[error("{type_name}: {field} has {got} values, expected {expected}")]
    WrongDims {
        type_name: &'static str,
        field: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{type_name}: {field}[{index}] is not finite")]
    NonFinite {
        type_name: &'static str,
        field: &'static str,
        index: usize,
    },
    #[error("{type_name}: {field}: {message}")]
    Invalid {
        type_name: &'static str,
        field: &'static str,
        message: String,
    },
}

impl DecodeError {
    /// A short stable code for counters and error replies (`oversize`, `wrong_type`, ...).
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::Oversize { .. } => "oversize",
            DecodeError::WrongType { .. } => "wrong_type",
            DecodeError::Malformed { .. } => "malformed",
            DecodeError::MissingHeader { .. } => "missing_header",
            DecodeError::ProtocolVersion { .. } => "protocol_version",
            DecodeError::WrongDims { .. } => "wrong_dims",
            DecodeError::NonFinite { .. } => "non_finite",
            DecodeError::Invalid { .. } => "invalid",
        }
    }
}

/// A message that travels on its own key.
pub trait WireMessage: prost::Message + Default + Sized {
    /// Fully qualified protobuf type name.
    const TYPE_NAME: &'static str;
    /// Largest payload accepted on decode.
    const MAX_BYTES: usize;
    /// The message's header; `None` for foreign types that have none.
    fn header(&self) -> Option<&Header>;
    /// Whether the type must carry a header.
    const HAS_HEADER: bool = true;
    /// Type-specific invariants checked after decoding (dims, finite values).
    fn validate(&self) -> Result<(), DecodeError> {
        Ok(())
    }
}

/// The Zenoh encoding that names `M` on the wire.
pub fn encoding<M: WireMessage>() -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema(M::TYPE_NAME)
}

/// Serializes a message (infallible for prost messages).
pub fn encode<M: WireMessage>(msg: &M) -> Vec<u8> {
    msg.encode_to_vec()
}

/// Decodes and validates `M` from a payload received with `received` encoding.
pub fn decode<M: WireMessage>(bytes: &[u8], received: &Encoding) -> Result<M, DecodeError> {
    let expected = encoding::<M>();
    if *received != expected {
        return Err(DecodeError::WrongType {
            expected: M::TYPE_NAME,
            got: received.to_string(),
        });
    }
    decode_bytes(bytes)
}

/// Decodes and validates `M` from bare bytes (files, where the type is known from the schema).
pub fn decode_bytes<M: WireMessage>(bytes: &[u8]) -> Result<M, DecodeError> {
    if bytes.len() > M::MAX_BYTES {
        return Err(DecodeError::Oversize {
            type_name: M::TYPE_NAME,
            len: bytes.len(),
            max: M::MAX_BYTES,
        });
    }
    let msg = M::decode(bytes).map_err(|e| DecodeError::Malformed {
        type_name: M::TYPE_NAME,
        message: e.to_string(),
    })?;
    if M::HAS_HEADER {
        let header = msg.header().ok_or(DecodeError::MissingHeader {
            type_name: M::TYPE_NAME,
        })?;
        if header.protocol_version != PROTOCOL_VERSION {
            return Err(DecodeError::ProtocolVersion {
                type_name: M::TYPE_NAME,
                got: header.protocol_version,
                expected: PROTOCOL_VERSION,
            });
        }
    }
    msg.validate()?;
    Ok(msg)
}

fn check_finite(
    type_name: &'static str,
    field: &'static str,
    values: &[f32],
) -> Result<(), DecodeError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(DecodeError::NonFinite {
            type_name,
            field,
            index,
        }),
        None => Ok(()),
    }
}

fn check_len(
    type_name: &'static str,
    field: &'static str,
    expected: usize,
    got: usize,
) -> Result<(), DecodeError> {
    if expected == got {
        Ok(())
    } else {
        Err(DecodeError::WrongDims {
            type_name,
            field,
            expected,
            got,
        })
    }
}

const KIB: usize = 1024;
const MIB: usize = 1024 * KIB;

macro_rules! wire_message {
    ($ty:ty, $name:literal, $max:expr) => {
        impl WireMessage for $ty {
            const TYPE_NAME: &'static str = $name;
            const MAX_BYTES: usize = $max;
            fn header(&self) -> Option<&Header> {
                self.header.as_ref()
            }
        }
    };
    ($ty:ty, $name:literal, $max:expr, |$m:ident| $validate:block) => {
        impl WireMessage for $ty {
            const TYPE_NAME: &'static str = $name;
            const MAX_BYTES: usize = $max;
            fn header(&self) -> Option<&Header> {
                self.header.as_ref()
            }
            fn validate(&self) -> Result<(), DecodeError> {
                let $m = self;
                $validate
            }
        }
    };
}

/// Six camera images (3 cameras x 2 frames) of a few hundred KiB each, with headroom.
pub const MAX_REQUEST_BYTES: usize = 16 * MIB;
/// Largest unified state or native joint vector accepted anywhere.
pub const MAX_JOINTS: usize = 128;

wire_message!(
    InferenceRequest,
    "rdt.InferenceRequest",
    MAX_REQUEST_BYTES,
    |m| {
        const T: &str = "rdt.InferenceRequest";
        if m.state.is_empty() || m.state.len() > MAX_JOINTS {
            return Err(DecodeError::Invalid {
                type_name: T,
                field: "state",
                message: format!("{} values; expected 1..={MAX_JOINTS}", m.state.len()),
            });
        }
        check_finite(T, "state", &m.state)?;
        if !(m.control_hz.is_finite() && m.control_hz > 0.0) {
            return Err(DecodeError::Invalid {
                type_name: T,
                field: "control_hz",
                message: format!("{} is not a positive rate", m.control_hz),
            });
        }
        check_len(
            T,
            "prefix",
            m.prefix_steps as usize * crate::action_space::UNIFIED_DIM,
            m.prefix.len(),
        )?;
        check_finite(T, "prefix", &m.prefix)?;
        if m.committed_steps > m.prefix_steps {
            return Err(DecodeError::Invalid {
                type_name: T,
                field: "prefix.committed_steps",
                message: format!(
                    "{} committed steps of a {}-step prefix",
                    m.committed_steps, m.prefix_steps
                ),
            });
        }
        if let Some(img) = m.images.iter().find(|i| i.history_index > 1) {
            return Err(DecodeError::Invalid {
                type_name: T,
                field: "images.history_index",
                message: format!(
                    "{} for camera {:?}; expected 0 (t-1) or 1 (t)",
                    img.history_index, img.camera
                ),
            });
        }
        Ok(())
    }
);
wire_message!(ActionChunk, "rdt.ActionChunk", 4 * MIB, |m| {
    const T: &str = "rdt.ActionChunk";
    if m.steps == 0 || m.dims == 0 || m.dims as usize > MAX_JOINTS {
        return Err(DecodeError::Invalid {
            type_name: T,
            field: "steps/dims",
            message: format!("shape {}x{}", m.steps, m.dims),
        });
    }
    check_len(
        T,
        "values",
        m.steps as usize * m.dims as usize,
        m.values.len(),
    )?;
    check_finite(T, "values", &m.values)?;
    if !(m.control_hz.is_finite() && m.control_hz > 0.0) {
        return Err(DecodeError::Invalid {
            type_name: T,
            field: "control_hz",
            message: format!("{} is not a positive rate", m.control_hz),
        });
    }
    Ok(())
});
wire_message!(ErrorReply, "rdt.ErrorReply", 64 * KIB);
wire_message!(JointState, "rdt.JointState", 64 * KIB, |m| {
    const T: &str = "rdt.JointState";
    check_len(T, "position", m.names.len(), m.position.len())?;
    if !m.velocity.is_empty() {
        check_len(T, "velocity", m.names.len(), m.velocity.len())?;
    }
    check_finite(T, "position", &m.position)?;
    check_finite(T, "velocity", &m.velocity)
});
wire_message!(JointCommand, "rdt.JointCommand", 64 * KIB, |m| {
    const T: &str = "rdt.JointCommand";
    check_len(T, "position", m.names.len(), m.position.len())?;
    check_finite(T, "position", &m.position)
});
wire_message!(AgentStatus, "rdt.AgentStatus", 256 * KIB);
wire_message!(PolicyStatus, "rdt.PolicyStatus", 256 * KIB);
wire_message!(Instruction, "rdt.Instruction", 64 * KIB, |m| {
    if m.text.trim().is_empty() {
        return Err(DecodeError::Invalid {
            type_name: "rdt.Instruction",
            field: "text",
            message: "empty instruction".into(),
        });
    }
    Ok(())
});
wire_message!(Control, "rdt.Control", 4 * KIB, |m| {
    if crate::messages::ControlCommand::try_from(m.command).is_err() || m.command == 0 {
        return Err(DecodeError::Invalid {
            type_name: "rdt.Control",
            field: "command",
            message: format!("unknown command {}", m.command),
        });
    }
    Ok(())
});
wire_message!(Event, "rdt.Event", 64 * KIB);

impl WireMessage for CompressedImage {
    const TYPE_NAME: &'static str = "foxglove.CompressedImage";
    const MAX_BYTES: usize = 8 * MIB;
    const HAS_HEADER: bool = false;
    fn header(&self) -> Option<&Header> {
        None
    }
    fn validate(&self) -> Result<(), DecodeError> {
        if self.data.is_empty() {
            return Err(DecodeError::Invalid {
                type_name: Self::TYPE_NAME,
                field: "data",
                message: "empty image".into(),
            });
        }
        Ok(())
    }
}

/// Protocol metadata of a camera frame, carried as the Zenoh attachment of a
/// `foxglove.CompressedImage` sample (Foxglove's schema has no room for it).
pub fn frame_attachment(header: &Header) -> Vec<u8> {
    prost::Message::encode_to_vec(header)
}

/// Reads the header attached to a camera frame.
pub fn decode_frame_attachment(bytes: &[u8]) -> Result<Header, DecodeError> {
    let header: Header = prost::Message::decode(bytes).map_err(|e| DecodeError::Malformed {
        type_name: "rdt.Header",
        message: e.to_string(),
    })?;
    if header.protocol_version != PROTOCOL_VERSION {
        return Err(DecodeError::ProtocolVersion {
            type_name: "rdt.Header",
            got: header.protocol_version,
            expected: PROTOCOL_VERSION,
        });
    }
    Ok(header)
}
