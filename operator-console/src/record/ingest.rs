//! Turning a Zenoh sample into a recordable entry: which channel and schema it belongs to, its
//! receive time (log time) and its sender's stamp (publish time).
//!
//! Only structure is checked here (key, encoding, the header field), not the message's full
//! invariants: the recorder keeps what was on the wire, but never writes bytes that a reader of
//! the channel's schema could not decode.

use std::borrow::Cow;

use schemas::keys::Key;
use schemas::messages::Header;
use zenoh::bytes::Encoding;

/// Why a sample was not recorded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    #[error("not a key of the system: {0}")]
    UnknownKey(String),
    #[error("no message type travels on this key")]
    NoType,
    #[error("encoding {got:?}, expected {expected:?}")]
    WrongEncoding { expected: String, got: String },
    #[error("malformed {type_name}: {message}")]
    Malformed {
        type_name: &'static str,
        message: String,
    },
    #[error("the recorder's queue is full (disk too slow)")]
    QueueFull,
}

impl Rejection {
    /// A short stable code for counters.
    pub fn code(&self) -> &'static str {
        match self {
            Rejection::UnknownKey(_) => "unknown_key",
            Rejection::NoType => "no_type",
            Rejection::WrongEncoding { .. } => "wrong_encoding",
            Rejection::Malformed { .. } => "malformed",
            Rejection::QueueFull => "queue_full",
        }
    }
}

/// The schema of camera frames, the bulk of a session.
pub const CAMERA_TYPE: &str = "foxglove.CompressedImage";

/// A sample ready for the disk thread.
#[derive(Debug, Clone)]
pub struct Entry {
    /// The key it arrived on (the MCAP topic).
    pub topic: String,
    /// Fully qualified protobuf type (the MCAP schema name).
    pub type_name: &'static str,
    /// The sender's sequence number (truncated to MCAP's 32 bits), 0 when unknown.
    pub sequence: u32,
    /// Receive time, ns since the UNIX epoch (this host's clock).
    pub log_time: u64,
    /// The sender's stamp where the message carries one, else the receive time.
    pub publish_time: u64,
    pub data: Vec<u8>,
}

/// What the recorder needs from a sample, wherever it came from.
pub struct RawSample<'a> {
    key: Cow<'a, str>,
    /// `None`: trusted to be the key's type (messages the console built itself).
    encoding: Option<&'a Encoding>,
    payload: Cow<'a, [u8]>,
    attachment: Option<Cow<'a, [u8]>>,
    log_time: u64,
}

impl<'a> RawSample<'a> {
    /// A sample received from Zenoh, stamped now.
    pub fn from_zenoh(sample: &'a zenoh::sample::Sample) -> Self {
        RawSample {
            key: Cow::Borrowed(sample.key_expr().as_str()),
            encoding: Some(sample.encoding()),
            payload: sample.payload().to_bytes(),
            attachment: sample.attachment().map(|a| a.to_bytes()),
            log_time: schemas::time::now_ns(),
        }
    }

    /// A message the caller encoded for `key` itself, stamped now.
    pub fn trusted(key: &'a str, payload: &'a [u8], attachment: Option<&'a [u8]>) -> Self {
        RawSample {
            key: Cow::Borrowed(key),
            encoding: None,
            payload: Cow::Borrowed(payload),
            attachment: attachment.map(Cow::Borrowed),
            log_time: schemas::time::now_ns(),
        }
    }
}

/// The first field of every `rdt.*` message; prost skips the rest without copying it.
#[derive(Clone, PartialEq, prost::Message)]
struct HeaderOnly {
    #[prost(message, optional, tag = "1")]
    header: Option<Header>,
}

/// `foxglove.CompressedImage`'s timestamp (field 1, a google.protobuf.Timestamp).
#[derive(Clone, PartialEq, prost::Message)]
struct ImageStampOnly {
    #[prost(message, optional, tag = "1")]
    timestamp: Option<Stamp>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct Stamp {
    #[prost(int64, tag = "1")]
    seconds: i64,
    #[prost(int32, tag = "2")]
    nanos: i32,
}

/// The Zenoh encoding a message of `type_name` must arrive with (as `schemas::codec` sets it).
pub fn expected_encoding(type_name: &str) -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema(type_name.to_string())
}

/// Checks a sample's key, encoding and header and builds its entry.
pub fn classify(sample: RawSample<'_>) -> Result<Entry, Rejection> {
    let key = Key::parse(&sample.key).map_err(|e| Rejection::UnknownKey(e.to_string()))?;
    let type_name = key.message_type().ok_or(Rejection::NoType)?;
    if let Some(got) = sample.encoding {
        let expected = expected_encoding(type_name);
        if *got != expected {
            return Err(Rejection::WrongEncoding {
                expected: expected.to_string(),
                got: got.to_string(),
            });
        }
    }
    let malformed = |e: prost::DecodeError| Rejection::Malformed {
        type_name,
        message: e.to_string(),
    };
    let header = if type_name == CAMERA_TYPE {
        let image =
            <ImageStampOnly as prost::Message>::decode(&sample.payload[..]).map_err(malformed)?;
        // Agents attach the protocol header to frames (Foxglove's schema has no room for it).
        let attached = sample
            .attachment
            .as_deref()
            .and_then(|a| schemas::codec::decode_frame_attachment(a).ok());
        attached.or_else(|| {
            image.timestamp.map(|t| Header {
                stamp_ns: (t.seconds.max(0) as u64) * 1_000_000_000 + t.nanos.max(0) as u64,
                ..Default::default()
            })
        })
    } else {
        <HeaderOnly as prost::Message>::decode(&sample.payload[..])
            .map_err(malformed)?
            .header
    };
    let (sequence, stamp) = header.map(|h| (h.seq as u32, h.stamp_ns)).unwrap_or((0, 0));
    Ok(Entry {
        topic: sample.key.into_owned(),
        type_name,
        sequence,
        log_time: sample.log_time,
        publish_time: if stamp > 0 { stamp } else { sample.log_time },
        data: sample.payload.into_owned(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use schemas::codec;
    use schemas::messages::{Instruction, JointState};

    #[test]
    fn header_stamp_becomes_publish_time() {
        let msg = JointState {
            header: Some(Header::new("r1", 7, 1_234)),
            names: vec!["j".into()],
            position: vec![0.5],
            velocity: vec![],
        };
        let bytes = codec::encode(&msg);
        let enc = codec::encoding::<JointState>();
        let mut raw = RawSample::trusted("rdt/r1/joint_state", &bytes, None);
        raw.encoding = Some(&enc);
        let e = classify(raw).unwrap();
        assert_eq!((e.sequence, e.publish_time), (7, 1_234));
        assert_eq!(e.type_name, "rdt.JointState");
        assert_eq!(e.data, bytes);
    }

    #[test]
    fn bad_samples_are_typed_rejections() {
        let bytes = codec::encode(&Instruction {
            header: Some(Header::new("r1", 1, 5)),
            instruction_id: 1,
            text: "pick".into(),
        });
        let wrong = codec::encoding::<JointState>();
        let mut raw = RawSample::trusted("rdt/r1/instruction", &bytes, None);
        raw.encoding = Some(&wrong);
        assert_eq!(classify(raw).unwrap_err().code(), "wrong_encoding");
        let raw = RawSample::trusted("rdt/r1/nonsense", &bytes, None);
        assert_eq!(classify(raw).unwrap_err().code(), "unknown_key");
        let raw = RawSample::trusted("rdt/r1/instruction", &[0x0a, 0xff, 0x01], None);
        assert_eq!(classify(raw).unwrap_err().code(), "malformed");
        let raw = RawSample::trusted("rdt/r1/alive", &bytes, None);
        assert_eq!(classify(raw).unwrap_err().code(), "no_type");
    }
}
