//! The asking side of `rdt/policy/*/infer`, with the query settings the service is built for.
//!
//! - Key: `rdt/policy/*/infer` (any replica) or one service's key. Services declare a complete
//!   queryable on the whole key space, so with Zenoh's default `QueryTarget::BestMatching`
//!   exactly one replica receives each query.
//! - Consolidation: `None`. Zenoh's default (`Auto`, which is `Latest` for a plain get) holds
//!   every reply back until all targeted queryables have finished, so "take the first reply"
//!   would wait for the slowest; `None` hands each reply over as it arrives.
//!
//! The benchmark and the tests use this; an agent can too.

use schemas::codec::{self, DecodeError};
use schemas::messages::{ActionChunk, ErrorKind, ErrorReply, InferenceRequest};
use schemas::transport::ZenohError;
use std::time::{Duration, Instant};
use zenoh::query::ConsolidationMode;
use zenoh::{Session, Wait};

/// Why no chunk came back.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No service answered (none is live, or it died before replying).
    #[error("no reply on {key} within {timeout:?}")]
    NoReply { key: String, timeout: Duration },
    /// The service refused the request.
    #[error("{}", refusal(.reply))]
    Refused { reply: Box<ErrorReply> },
    /// Zenoh timed out or the replier's error was not an ErrorReply.
    #[error("error reply on {key}: {message}")]
    Transport { key: String, message: String },
    /// The reply was not a valid ActionChunk.
    #[error("bad reply: {0}")]
    Decode(#[from] DecodeError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
}

fn refusal(r: &ErrorReply) -> String {
    format!(
        "{} refused request {}: {:?}: {}",
        r.service_id,
        r.request_id,
        r.kind(),
        r.message
    )
}

impl ClientError {
    /// The service's error kind, for refusals.
    pub fn kind(&self) -> Option<ErrorKind> {
        match self {
            ClientError::Refused { reply } => Some(reply.kind()),
            _ => None,
        }
    }
}

/// A chunk and the round trip it took on this host's clock.
#[derive(Debug, Clone)]
pub struct Answer {
    pub chunk: ActionChunk,
    pub rtt: Duration,
    /// The key the reply came on (`rdt/policy/<service>/infer`).
    pub reply_key: String,
}

/// Sends one request and waits for the first reply.
pub fn infer(
    session: &Session,
    key: &str,
    request: &InferenceRequest,
    timeout: Duration,
) -> Result<Answer, ClientError> {
    infer_bytes(session, key, codec::encode(request), timeout)
}

/// [`infer`] with an already encoded payload (benchmarks encode once).
pub fn infer_bytes(
    session: &Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<Answer, ClientError> {
    let sent = Instant::now();
    let replies = session
        .get(key)
        .payload(payload)
        .encoding(codec::encoding::<InferenceRequest>())
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .wait()
        .map_err(ZenohError::doing(format!("querying {key}")))?;
    let reply = replies.recv().map_err(|_| ClientError::NoReply {
        key: key.to_string(),
        timeout,
    })?;
    let rtt = sent.elapsed();
    match reply.into_result() {
        Ok(sample) => {
            let chunk: ActionChunk =
                codec::decode(&sample.payload().to_bytes(), sample.encoding())?;
            Ok(Answer {
                chunk,
                rtt,
                reply_key: sample.key_expr().to_string(),
            })
        }
        Err(err) => {
            let bytes = err.payload().to_bytes();
            match codec::decode::<ErrorReply>(&bytes, err.encoding()) {
                Ok(reply) => Err(ClientError::Refused {
                    reply: Box::new(reply),
                }),
                Err(_) => Err(ClientError::Transport {
                    key: key.to_string(),
                    message: String::from_utf8_lossy(&bytes).into_owned(),
                }),
            }
        }
    }
}
