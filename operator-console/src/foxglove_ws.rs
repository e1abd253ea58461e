//! A live view for the Foxglove app: Zenoh samples re-served over the Foxglove WebSocket protocol.
//!
//! One Foxglove channel per key expression, created when the key's first sample arrives, with the
//! key as its topic. Camera keys are typed `foxglove.CompressedImage` channels (Foxglove's Image
//! panel shows them as they are); the `rdt.*` messages are raw protobuf channels whose schema is
//! the descriptor set from [`schemas::schema_for`], so Foxglove decodes every field. Payloads are
//! forwarded byte for byte; a sample whose Zenoh encoding does not name its key's type is
//! counted and dropped. The TUI, `record` and `replay` all use [`FoxgloveLive`].

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use foxglove::messages::CompressedImage;
use foxglove::{Context, RawChannel, WebSocketServerHandle};
use schemas::keys::{self, Key, KeyError};
use schemas::transport::ZenohError;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

/// The address `--foxglove-ws` serves on when given without one.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// Why the live view could not start.
#[derive(Debug, thiserror::Error)]
pub enum FoxgloveWsError {
    #[error("foxglove websocket server on {addr}: {message}")]
    Server { addr: SocketAddr, message: String },
    #[error(transparent)]
    Key(#[from] KeyError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
}

/// Why one sample was not forwarded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ForwardError {
    #[error("{key}: not a data key of the system")]
    UnknownKey { key: String },
    #[error("{key}: encoding {got:?}, expected {expected:?}")]
    WrongEncoding {
        key: String,
        expected: String,
        got: String,
    },
    #[error("{key}: no schema for {type_name}")]
    NoSchema { key: String, type_name: String },
    #[error("{key}: creating the channel: {message}")]
    Channel { key: String, message: String },
}

/// A snapshot of the live view's counters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveViewStats {
    /// `ws://host:port`, what to paste into Foxglove's "Open connection".
    pub url: String,
    pub clients: usize,
    pub channels: usize,
    pub forwarded: u64,
    pub rejected: u64,
}

/// Turns samples into messages on per-key Foxglove channels; usable without Zenoh (replay).
struct Forwarder {
    ctx: Arc<Context>,
    channels: Mutex<HashMap<String, Arc<RawChannel>>>,
    forwarded: AtomicU64,
    rejected: AtomicU64,
}

impl Forwarder {
    fn forward(&self, key: &str, encoding: &Encoding, payload: &[u8]) -> Result<(), ForwardError> {
        let result = self.channel(key, encoding).map(|ch| ch.log(payload));
        let counter = if result.is_ok() {
            &self.forwarded
        } else {
            &self.rejected
        };
        counter.fetch_add(1, Ordering::Relaxed);
        result
    }

    fn channel(&self, key: &str, encoding: &Encoding) -> Result<Arc<RawChannel>, ForwardError> {
        let mut channels = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(channel) = channels.get(key) {
            check_encoding(key, channel.schema().map(|s| s.name.as_str()), encoding)?;
            return Ok(channel.clone());
        }
        let unknown = || ForwardError::UnknownKey {
            key: key.to_string(),
        };
        let parsed = Key::parse(key).map_err(|_| unknown())?;
        let type_name = parsed.message_type().ok_or_else(unknown)?;
        check_encoding(key, Some(type_name), encoding)?;
        let builder = self.ctx.channel_builder(key);
        let channel = if let Key::Camera { .. } = parsed {
            builder.build::<CompressedImage>().into_inner()
        } else {
            let schema = schemas::schema_for(type_name).ok_or_else(|| ForwardError::NoSchema {
                key: key.to_string(),
                type_name: type_name.to_string(),
            })?;
            builder
                .message_encoding("protobuf")
                .schema(foxglove::Schema::new(
                    schema.name,
                    schema.encoding,
                    schema.data,
                ))
                .build_raw()
                .map_err(|e| ForwardError::Channel {
                    key: key.to_string(),
                    message: e.to_string(),
                })?
        };
        channels.insert(key.to_string(), channel.clone());
        Ok(channel)
    }
}

/// Checks the sample against the wire convention the recorder checks too.
fn check_encoding(key: &str, type_name: Option<&str>, got: &Encoding) -> Result<(), ForwardError> {
    let expected = crate::record::ingest::expected_encoding(type_name.unwrap_or_default());
    if *got == expected {
        Ok(())
    } else {
        Err(ForwardError::WrongEncoding {
            key: key.to_string(),
            expected: expected.to_string(),
            got: got.to_string(),
        })
    }
}

/// A running Foxglove WebSocket server fed from Zenoh (and/or [`FoxgloveLive::forward`]).
pub struct FoxgloveLive {
    forwarder: Arc<Forwarder>,
    server: Option<WebSocketServerHandle>,
    subscribers: Vec<Subscriber<()>>,
    url: String,
}

impl FoxgloveLive {
    /// Starts the server on `addr` (port 0 picks a free one). Blocking: call it from a plain
    /// thread, not from inside an async task (the SDK runs its own tokio runtime).
    pub fn serve(addr: SocketAddr) -> Result<Self, FoxgloveWsError> {
        let ctx = Context::new();
        let server = foxglove::WebSocketServer::new()
            .name("rdt operator-console")
            .bind(addr.ip().to_string(), addr.port())
            .context(&ctx)
            .start_blocking()
            .map_err(|e| FoxgloveWsError::Server {
                addr,
                message: e.to_string(),
            })?;
        let url = format!("ws://{}:{}", addr.ip(), server.port());
        Ok(FoxgloveLive {
            forwarder: Arc::new(Forwarder {
                ctx,
                channels: Mutex::new(HashMap::new()),
                forwarded: AtomicU64::new(0),
                rejected: AtomicU64::new(0),
            }),
            server: Some(server),
            subscribers: Vec::new(),
            url,
        })
    }

    /// Starts the server and forwards `rdt/<robot>/**` (every robot when `None`) and
    /// `rdt/policy/**` from `session`.
    pub fn start(
        session: &Session,
        robot: Option<&str>,
        addr: SocketAddr,
    ) -> Result<Self, FoxgloveWsError> {
        let mut live = Self::serve(addr)?;
        match robot {
            Some(robot) => {
                live.subscribe(session, keys::robot_all(robot)?)?;
                live.subscribe(session, keys::ALL_POLICY.to_string())?;
            }
            None => live.subscribe(session, format!("{}/**", keys::ROOT))?,
        }
        Ok(live)
    }

    fn subscribe(&mut self, session: &Session, key: String) -> Result<(), FoxgloveWsError> {
        let forwarder = self.forwarder.clone();
        let subscriber = session
            .declare_subscriber(key.clone())
            .callback(move |sample: Sample| {
                let payload = sample.payload().to_bytes();
                // Rejections are counted in the forwarder; there is nobody to return them to.
                let _ = forwarder.forward(sample.key_expr().as_str(), sample.encoding(), &payload);
            })
            .wait()
            .map_err(ZenohError::doing(format!("subscribing {key}")))?;
        self.subscribers.push(subscriber);
        Ok(())
    }

    /// Forwards one message that did not come from this view's own subscriptions (replay).
    pub fn forward(
        &self,
        key: &str,
        encoding: &Encoding,
        payload: &[u8],
    ) -> Result<(), ForwardError> {
        self.forwarder.forward(key, encoding, payload)
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.server.as_ref().map_or(0, |s| s.port())
    }

    pub fn stats(&self) -> LiveViewStats {
        LiveViewStats {
            url: self.url.clone(),
            clients: self.server.as_ref().map_or(0, |s| s.client_count()),
            channels: self
                .forwarder
                .channels
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .len(),
            forwarded: self.forwarder.forwarded.load(Ordering::Relaxed),
            rejected: self.forwarder.rejected.load(Ordering::Relaxed),
        }
    }
}

impl Drop for FoxgloveLive {
    fn drop(&mut self) {
        self.subscribers.clear();
        if let Some(server) = self.server.take() {
            // Dropping the shutdown handle aborts the client tasks at once; that is the intent.
            drop(server.stop());
        }
    }
}

/// Parses `--foxglove-ws`'s value (`host:port`).
pub fn parse_addr(text: &str) -> Result<SocketAddr, String> {
    text.parse()
        .map_err(|e| format!("{text:?} is not host:port ({e})"))
}
