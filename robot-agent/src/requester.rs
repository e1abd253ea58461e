//! The requester thread: decides when to ask a policy for the next chunk, sends the request as a
//! Zenoh query, and hands valid replies to the control loop.
//!
//! A request goes out when the control loop is running and the queue's remaining time falls
//! below the measured round trip (p95 of warm replies; the first replies of each service are
//! cold starts and excluded) plus a margin, or at once when the instruction or episode changed.
//! At most `max_in_flight` requests are outstanding. A request that times out, fails, or finds
//! no service is counted and retried after a backoff. Requests that time out or are superseded
//! (instruction or episode changed) are *abandoned*: a reply that still arrives for one is
//! counted and dropped here, so it can never reach the executor.

use crate::camera::FrameStore;
use crate::publish::{EventSink, Outbox, Outgoing};
use crate::stats::{Counters, Window};
use schemas::codec;
use schemas::embodiment::Embodiment;
use schemas::messages::{
    ActionChunk, CameraImage, ErrorKind, ErrorReply, EventKind, HeaderSource, InferenceRequest,
    Severity,
};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::bytes::Encoding;
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

/// What the control loop tells the requester after every tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RequestContext {
    /// Only a running robot requests chunks.
    pub running: bool,
    /// Time until the last queued action is due.
    pub queue_remaining: Duration,
    /// Measured joint positions, state units, and when they were read.
    pub state: Vec<f32>,
    pub state_stamp_ns: u64,
    pub instruction_id: u64,
    pub instruction: Option<String>,
    pub episode_id: u64,
    /// Replies the control loop has taken off its inbound queue (accepted or rejected).
    pub chunks_handled: u64,
    /// `rtc` only: the queue sampled on the observation's tick grid (step `j` due at
    /// `state_stamp_ns + j / control_hz`), `prefix_steps x dims` command units.
    pub prefix: Vec<f32>,
    pub prefix_steps: usize,
}

/// Request statistics, read by the control loop for AgentStatus.
#[derive(Debug, Clone)]
pub struct RequestStats {
    pub sent: u64,
    pub failed: u64,
    pub timed_out: u64,
    /// Warm round trips, milliseconds.
    pub rtt_ms: Window,
    pub last_service: String,
}

impl Default for RequestStats {
    fn default() -> Self {
        RequestStats {
            sent: 0,
            failed: 0,
            timed_out: 0,
            rtt_ms: Window::new(64),
            last_service: String::new(),
        }
    }
}

impl RequestStats {
    /// (p50, p95) of warm round trips in ms, or `None` before the first warm reply.
    pub fn rtt_p50_p95(&self) -> Option<(f64, f64)> {
        self.rtt_ms.quantiles([0.5, 0.95]).map(|[a, b]| (a, b))
    }
}

/// A valid reply for a live request, on its way to the executor.
#[derive(Debug, Clone)]
pub struct Delivered {
    pub chunk: ActionChunk,
    pub rtt: Duration,
}

/// Requester settings (from the config's `[requester]` section).
#[derive(Debug, Clone)]
pub struct RequesterSettings {
    pub robot_id: String,
    pub embodiment: String,
    pub control_hz: f32,
    /// `rdt/policy/<service>/infer` or `rdt/policy/*/infer`.
    pub selector: String,
    pub timeout: Duration,
    /// How old an observation may be when its chunk arrives (the executor's
    /// `max_chunk_age`): a later reply is rejected, so the service is told to give up then.
    pub max_chunk_age: Duration,
    pub margin: Duration,
    pub initial_rtt: Duration,
    pub cold_start_replies: u32,
    pub max_in_flight: usize,
    pub retry_backoff: Duration,
    pub noise_seed: u64,
    /// Longest chunk accepted, in steps: a reply longer than this is refused before it is
    /// handed to the control loop.
    pub max_chunk_steps: u32,
    /// Real-time chunking (`blend = "rtc"`): requests carry the queue as a committed prefix,
    /// mapped to the unified space with this embodiment.
    pub prefix: Option<Arc<Embodiment>>,
}

/// Shared handles the requester thread works with.
pub struct RequesterLinks {
    pub context: Arc<Mutex<RequestContext>>,
    pub stats: Arc<Mutex<RequestStats>>,
    pub frames: Arc<FrameStore>,
    pub deliver: SyncSender<Delivered>,
    pub counters: Arc<Counters>,
    pub events: Arc<EventSink>,
    /// Each request goes here too, for recorders (`rdt/<robot>/request`).
    pub outbox: Outbox,
    pub stop: Arc<AtomicBool>,
}

enum ReplyEvent {
    Ok {
        id: u64,
        payload: Vec<u8>,
        encoding: Encoding,
        at: Instant,
    },
    Err {
        id: u64,
        payload: Vec<u8>,
        encoding: Encoding,
    },
    /// Zenoh finished the query (all replies in, or timed out) and dropped its callback.
    Done { id: u64 },
}

/// Sends `Done` when the query's callback is dropped.
struct DoneGuard {
    tx: Sender<ReplyEvent>,
    id: u64,
}

impl Drop for DoneGuard {
    fn drop(&mut self) {
        let _ = self.tx.send(ReplyEvent::Done { id: self.id });
    }
}

struct InFlight {
    sent: Instant,
    deadline: Instant,
    instruction_id: u64,
    episode_id: u64,
    /// The request's observation stamp, which the reply must echo exactly.
    state_stamp_ns: u64,
    /// The prefix steps the request committed: the reply's first tick.
    committed_steps: u32,
}

/// How many abandoned request ids are remembered to recognise late replies.
const ABANDONED_MEMORY: usize = 256;
/// How often the thread wakes to look at the queue when nothing else happens.
const POLL: Duration = Duration::from_millis(4);

struct Requester {
    settings: RequesterSettings,
    links: RequesterLinks,
    session: zenoh::Session,
    headers: HeaderSource,
    reply_tx: Sender<ReplyEvent>,
    in_flight: HashMap<u64, InFlight>,
    abandoned: VecDeque<u64>,
    replies_per_service: HashMap<String, u32>,
    next_id: u64,
    not_before: Instant,
    last_sent: Option<Instant>,
    last_context: Option<(u64, u64)>,
    delivered: u64,
}

/// Starts the requester thread.
pub fn spawn(
    session: zenoh::Session,
    settings: RequesterSettings,
    links: RequesterLinks,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name("requester".into())
        .spawn(move || {
            let (reply_tx, reply_rx) = mpsc::channel();
            let mut r = Requester {
                headers: HeaderSource::new(settings.robot_id.clone()),
                settings,
                links,
                session,
                reply_tx,
                in_flight: HashMap::new(),
                abandoned: VecDeque::new(),
                replies_per_service: HashMap::new(),
                next_id: 1,
                not_before: Instant::now(),
                last_sent: None,
                last_context: None,
                delivered: 0,
            };
            r.run(reply_rx);
        })
}

/// A remote string cut to a length an event message can carry.
fn truncated(s: &str) -> &str {
    let mut end = s.len().min(200);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    &s[..end]
}

fn error_kind_name(kind: i32) -> String {
    match ErrorKind::try_from(kind) {
        Ok(k) => k
            .as_str_name()
            .trim_start_matches("ERROR_KIND_")
            .to_ascii_lowercase(),
        // A fixed name: a peer must not mint a counter per integer it sends.
        Err(_) => "unknown".into(),
    }
}

impl Requester {
    fn run(&mut self, reply_rx: Receiver<ReplyEvent>) {
        while !self.links.stop.load(Ordering::Relaxed) {
            match reply_rx.recv_timeout(POLL) {
                Ok(ev) => self.on_event(ev),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            while let Ok(ev) = reply_rx.try_recv() {
                self.on_event(ev);
            }
            self.expire();
            self.maybe_send();
        }
    }

    fn stats(&self) -> std::sync::MutexGuard<'_, RequestStats> {
        self.links.stats.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn backoff(&mut self) {
        self.not_before = Instant::now() + self.settings.retry_backoff;
    }

    fn abandon(&mut self, id: u64) {
        self.in_flight.remove(&id);
        if self.abandoned.len() == ABANDONED_MEMORY {
            self.abandoned.pop_front();
        }
        self.abandoned.push_back(id);
    }

    fn fail(&mut self, id: u64, reason: &str, message: String) {
        self.in_flight.remove(&id);
        self.stats().failed += 1;
        self.links
            .counters
            .incr(&format!("request_failed.{reason}"));
        self.links.events.emit(
            EventKind::RequestFailed,
            Severity::Warning,
            reason,
            "",
            message,
        );
        self.backoff();
    }

    fn time_out(&mut self, id: u64) {
        if self.in_flight.contains_key(&id) {
            self.abandon(id);
            self.stats().timed_out += 1;
            self.links.counters.incr("request_timed_out");
            self.links.events.emit(
                EventKind::RequestFailed,
                Severity::Warning,
                "timeout",
                "",
                format!(
                    "request {id} got no reply within {} ms; retrying",
                    self.settings.timeout.as_millis()
                ),
            );
            self.backoff();
        }
    }

    fn expire(&mut self) {
        let now = Instant::now();
        let expired: Vec<u64> = self
            .in_flight
            .iter()
            .filter(|(_, f)| now >= f.deadline)
            .map(|(&id, _)| id)
            .collect();
        for id in expired {
            self.time_out(id);
        }
    }

    fn on_event(&mut self, ev: ReplyEvent) {
        match ev {
            ReplyEvent::Ok {
                id,
                payload,
                encoding,
                at,
            } => self.on_reply(id, &payload, &encoding, at),
            ReplyEvent::Err {
                id,
                payload,
                encoding,
            } => {
                if !self.in_flight.contains_key(&id) {
                    return;
                }
                // Zenoh's own query timeout (same limit as ours): raised locally with a string
                // encoding, or by the routing layer of a peer with the default encoding.
                if encoding != codec::encoding::<ErrorReply>() && payload == b"Timeout" {
                    self.time_out(id);
                    return;
                }
                match codec::decode::<ErrorReply>(&payload, &encoding) {
                    Ok(err) => {
                        let kind = error_kind_name(err.kind);
                        self.links.counters.incr(&format!("policy_error.{kind}"));
                        let message = format!(
                            "service {:?} refused request {id}: {kind}: {}",
                            truncated(&err.service_id),
                            truncated(&err.message)
                        );
                        self.fail(id, "policy_error", message);
                    }
                    Err(e) => {
                        self.links
                            .counters
                            .incr(&format!("policy_error.undecodable.{}", e.reason()));
                        self.fail(
                            id,
                            "policy_error",
                            format!(
                                "request {id}: undecodable error reply ({encoding}, {:?}): {e}",
                                String::from_utf8_lossy(&payload[..payload.len().min(80)])
                            ),
                        );
                    }
                }
            }
            ReplyEvent::Done { id } => {
                if self.in_flight.contains_key(&id) {
                    self.fail(
                        id,
                        "no_reply",
                        format!(
                            "request {id}: no policy service answered on {}",
                            self.settings.selector
                        ),
                    );
                }
            }
        }
    }

    fn on_reply(&mut self, id: u64, payload: &[u8], encoding: &Encoding, at: Instant) {
        let Some(flight) = self.in_flight.get(&id) else {
            let reason = if self.abandoned.contains(&id) {
                "reply_late"
            } else {
                "reply_unexpected"
            };
            self.links.counters.incr(reason);
            self.links.events.emit(
                EventKind::ChunkRejected,
                Severity::Info,
                reason,
                "",
                format!("dropped a reply to request {id}, which is no longer awaited"),
            );
            return;
        };
        let rtt = at.saturating_duration_since(flight.sent);
        let chunk = match codec::decode::<ActionChunk>(payload, encoding) {
            Ok(c) => c,
            Err(e) => {
                self.links
                    .counters
                    .incr(&format!("reply_decode.{}", e.reason()));
                return self.fail(
                    id,
                    "bad_reply",
                    format!("request {id}: bad ActionChunk: {e}"),
                );
            }
        };
        if chunk.request_id != id {
            return self.fail(
                id,
                "bad_reply",
                format!(
                    "reply to request {id} carries request_id {}",
                    chunk.request_id
                ),
            );
        }
        if let Some(why) = self.mismatch(&chunk, id) {
            self.links
                .counters
                .incr(&format!("reply_mismatch.{}", why.0));
            return self.fail(id, "bad_reply", format!("reply to request {id}: {}", why.1));
        }
        self.in_flight.remove(&id);
        let seen = self
            .replies_per_service
            .entry(chunk.service_id.clone())
            .or_insert(0);
        *seen += 1;
        let cold = *seen <= self.settings.cold_start_replies;
        {
            let mut stats = self.stats();
            if cold {
                self.links.counters.incr("rtt_cold_excluded");
            } else {
                stats.rtt_ms.push(rtt.as_secs_f64() * 1e3);
            }
            stats.last_service = chunk.service_id.clone();
        }
        match self.links.deliver.try_send(Delivered { chunk, rtt }) {
            Ok(()) => self.delivered += 1,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.links.counters.incr("inbound_dropped.chunk")
            }
        }
    }

    /// Whether `chunk` answers request `id` as it was asked: the same observation stamp,
    /// control rate, episode and instruction, and no longer than `max_chunk_steps`. A reply
    /// that differs (a stamp an hour ahead would age 0 and replace a good queue) is refused.
    fn mismatch(&self, chunk: &ActionChunk, id: u64) -> Option<(&'static str, String)> {
        let f = self.in_flight.get(&id)?;
        if chunk.state_stamp_ns != f.state_stamp_ns {
            return Some((
                "state_stamp",
                format!(
                    "state_stamp_ns {} but the request's was {}",
                    chunk.state_stamp_ns, f.state_stamp_ns
                ),
            ));
        }
        if chunk.control_hz.to_bits() != self.settings.control_hz.to_bits() {
            return Some((
                "control_hz",
                format!(
                    "control_hz {} but the request's was {}",
                    chunk.control_hz, self.settings.control_hz
                ),
            ));
        }
        if (chunk.episode_id, chunk.instruction_id) != (f.episode_id, f.instruction_id) {
            return Some((
                "context",
                format!(
                    "episode {} / instruction {} but the request's were {} / {}",
                    chunk.episode_id, chunk.instruction_id, f.episode_id, f.instruction_id
                ),
            ));
        }
        if schemas::keys::policy_infer(&chunk.service_id).is_err() {
            // The id keys per-service statistics and is shown in status: only a real id may.
            return Some((
                "service_id",
                format!(
                    "service_id {:?} is not a valid service id",
                    truncated(&chunk.service_id)
                ),
            ));
        }
        // A service that ignores prefixes answers from tick 0 (the executor then takes it as
        // `replace` would); any other tick than the committed one is misaligned.
        if chunk.first_tick != 0 && chunk.first_tick != f.committed_steps {
            return Some((
                "first_tick",
                format!(
                    "first_tick {} but the request committed {} steps",
                    chunk.first_tick, f.committed_steps
                ),
            ));
        }
        if chunk.steps > self.settings.max_chunk_steps {
            return Some((
                "too_long",
                format!(
                    "{} steps, more than max_chunk_steps = {}",
                    chunk.steps, self.settings.max_chunk_steps
                ),
            ));
        }
        None
    }

    /// The round trip the trigger plans for: warm p95, or the configured guess before any.
    fn planned_rtt(&self) -> Duration {
        match self.stats().rtt_p50_p95() {
            Some((_, p95)) => Duration::from_secs_f64(p95 / 1e3),
            None => self.settings.initial_rtt,
        }
    }

    fn maybe_send(&mut self) {
        let ctx = self
            .links
            .context
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        if !ctx.running {
            return;
        }
        let Some(instruction) = ctx.instruction.clone() else {
            return;
        };
        let context = (ctx.instruction_id, ctx.episode_id);
        // Requests for an earlier instruction or episode would only produce stale chunks.
        let superseded: Vec<u64> = self
            .in_flight
            .iter()
            .filter(|(_, f)| (f.instruction_id, f.episode_id) != context)
            .map(|(&id, _)| id)
            .collect();
        for id in superseded {
            self.links.counters.incr("request_superseded");
            self.abandon(id);
        }
        let now = Instant::now();
        if now < self.not_before || self.in_flight.len() >= self.settings.max_in_flight {
            return;
        }
        // A delivered chunk the control loop has not taken yet will refill the queue.
        if self.delivered > ctx.chunks_handled {
            return;
        }
        let threshold = self.planned_rtt() + self.settings.margin;
        let changed = self.last_context != Some(context);
        let low = ctx.queue_remaining < threshold;
        let staggered = match (self.in_flight.is_empty(), self.last_sent) {
            (true, _) | (_, None) => true,
            (false, Some(t)) => {
                now.duration_since(t) >= threshold / self.settings.max_in_flight as u32
            }
        };
        if !(changed || low) || !staggered || ctx.state.is_empty() {
            return;
        }
        self.send(&ctx, instruction, now);
    }

    fn images(&self) -> Vec<CameraImage> {
        let mut images = Vec::with_capacity(self.links.frames.cameras().len() * 2);
        for (i, camera) in self.links.frames.cameras().iter().enumerate() {
            for (history_index, frame) in self.links.frames.latest_two(i).into_iter().enumerate() {
                images.push(match frame {
                    Some(f) => CameraImage {
                        camera: camera.clone(),
                        history_index: history_index as u32,
                        missing: false,
                        stamp_ns: f.stamp_ns,
                        format: "jpeg".into(),
                        data: f.jpeg.to_vec(),
                    },
                    None => CameraImage {
                        camera: camera.clone(),
                        history_index: history_index as u32,
                        missing: true,
                        ..Default::default()
                    },
                });
            }
        }
        images
    }

    /// The committed prefix of an `rtc` request: the queue in the unified space, and how many of
    /// its steps run before the reply can arrive (the planned round trip plus the tick the
    /// observation may be old, in ticks). Empty without `rtc` or with an empty queue.
    fn prefix(&self, ctx: &RequestContext) -> (Vec<f32>, u32, u32) {
        let Some(embodiment) = &self.settings.prefix else {
            return (Vec::new(), 0, 0);
        };
        let steps = ctx.prefix_steps;
        let dims = embodiment.dims();
        if steps == 0 || ctx.prefix.len() != steps * dims {
            return (Vec::new(), 0, 0);
        }
        let Ok(unified) = embodiment.native_to_unified_chunk(&ctx.prefix) else {
            self.links.counters.incr("prefix_unmappable");
            return (Vec::new(), 0, 0);
        };
        let ticks = self.planned_rtt().as_secs_f64() * f64::from(self.settings.control_hz);
        let committed = (ticks.ceil() as usize + 1).min(steps);
        (unified, steps as u32, committed as u32)
    }

    fn send(&mut self, ctx: &RequestContext, instruction: String, now: Instant) {
        let id = self.next_id;
        self.next_id += 1;
        let (prefix, prefix_steps, committed_steps) = self.prefix(ctx);
        let mut request = InferenceRequest {
            header: Some(self.headers.next()),
            request_id: id,
            embodiment: self.settings.embodiment.clone(),
            state: ctx.state.clone(),
            state_stamp_ns: ctx.state_stamp_ns,
            control_hz: self.settings.control_hz,
            instruction,
            instruction_id: ctx.instruction_id,
            episode_id: ctx.episode_id,
            images: self.images(),
            noise_seed: self.settings.noise_seed,
            // The queue was measured when the state was read; it has run on since.
            queue_dry_in_ns: Some(
                (ctx.queue_remaining.as_nanos() as u64)
                    .saturating_sub(crate::clock::now_ns().saturating_sub(ctx.state_stamp_ns)),
            ),
            // The reply is useless once the request times out or its observation is too old
            // for the executor, whichever comes first (at least 1 ns: 0 means no limit).
            give_up_in_ns: (self.settings.timeout.as_nanos() as u64)
                .min(
                    (self.settings.max_chunk_age.as_nanos() as u64)
                        .saturating_sub(crate::clock::now_ns().saturating_sub(ctx.state_stamp_ns)),
                )
                .max(1),
            prefix,
            prefix_steps,
            committed_steps,
        };
        let payload = codec::encode(&request);
        // The recorded copy: what the chunk was asked for, so a session can be replayed against
        // its own policy. The frames are on the camera keys already, found by capture stamp.
        for image in &mut request.images {
            image.data = Vec::new();
        }
        self.links.outbox.send(Outgoing::Request(request));
        let tx = self.reply_tx.clone();
        let guard = DoneGuard {
            tx: self.reply_tx.clone(),
            id,
        };
        let result = self
            .session
            .get(&self.settings.selector)
            .payload(payload)
            .encoding(codec::encoding::<InferenceRequest>())
            .consolidation(ConsolidationMode::None)
            .timeout(self.settings.timeout)
            .callback(move |reply| {
                let _ = &guard;
                let ev = match reply.result() {
                    Ok(sample) => ReplyEvent::Ok {
                        id,
                        payload: sample.payload().to_bytes().into_owned(),
                        encoding: sample.encoding().clone(),
                        at: Instant::now(),
                    },
                    Err(err) => ReplyEvent::Err {
                        id,
                        payload: err.payload().to_bytes().into_owned(),
                        encoding: err.encoding().clone(),
                    },
                };
                let _ = tx.send(ev);
            })
            .wait();
        self.last_sent = Some(now);
        self.last_context = Some((ctx.instruction_id, ctx.episode_id));
        self.stats().sent += 1;
        self.links.counters.incr("requests_sent");
        match result {
            Ok(()) => {
                // A little grace over Zenoh's own timeout so its Timeout reply normally wins.
                let deadline = now + self.settings.timeout + Duration::from_millis(50);
                self.in_flight.insert(
                    id,
                    InFlight {
                        sent: now,
                        deadline,
                        instruction_id: ctx.instruction_id,
                        episode_id: ctx.episode_id,
                        state_stamp_ns: ctx.state_stamp_ns,
                        committed_steps,
                    },
                );
            }
            Err(e) => {
                self.stats().failed += 1;
                self.links.counters.incr("request_failed.send");
                self.links.events.emit(
                    EventKind::RequestFailed,
                    Severity::Error,
                    "send",
                    "",
                    format!("request {id}: {e}"),
                );
                self.backoff();
            }
        }
    }
}
