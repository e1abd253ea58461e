//! The running service: a Zenoh queryable in front of two worker stages and the model.
//!
//! ```text
//! zenoh callback ──> intake queue ──> preprocess workers ──> batch queue ──> inference worker
//!  (enqueue only)  (count + bytes)     decode, validate,      (bounded)       one forward per batch,
//!                                      map, JPEG decode                       reply per request
//! ```
//!
//! Zenoh's callback threads only enqueue (or answer "too large" or "overloaded"); everything heavy
//! runs on the service's own threads, each stage of a request guarded against panics and each
//! worker loop restarted if a panic escapes anyway. The liveliness token and the queryables are
//! undeclared before the workers stop, so a replica takes over the key space while in-flight
//! requests still finish.

use super::batcher::{BatchQueue, PushError, Queued};
use super::config::{ConfigError, ServeConfig};
use super::deadline::{Deadlines, Outcome, RobotLedger, ServiceTime};
use super::model::{ModelError, ModelStack};
use super::request::{
    self, EmbodimentFileError, Embodiments, PreparedRequest, Preparer, RequestError,
};
use super::status::{policy_status, CacheCounts, ServiceInfo, ServiceStats, StatsSnapshot};
use schemas::action_space::UNIFIED_DIM;
use schemas::codec;
use schemas::config_file::ConfigFileError;
use schemas::messages::HeaderSource;
use schemas::messages::{ActionChunk, ErrorKind, ErrorReply, PolicyStatus, StageTimings};
use schemas::transport::ZenohError;
use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::key_expr::KeyExpr;
use zenoh::liveliness::LivelinessToken;
use zenoh::query::{Query, Queryable};
use zenoh::{Session, Wait};

/// Why a service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Embodiment(#[from] EmbodimentFileError),
    #[error("loading the model: {0}")]
    Model(#[from] ModelError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error("cannot start the {what} thread: {source}")]
    Thread {
        what: &'static str,
        source: std::io::Error,
    },
}

/// A service id that makes no valid key.
fn service_id_error(e: schemas::keys::KeyError) -> ServeError {
    ConfigError::from(ConfigFileError::field(
        "config",
        "service_id",
        e.to_string(),
    ))
    .into()
}

/// Robots whose on-time / late / refused counts PolicyStatus carries (the most recent ones).
const ROBOTS_IN_STATUS: usize = 1024;

/// A query waiting for a preprocess worker.
struct Incoming {
    query: Query,
    arrived: Instant,
    held: Reservation,
}

/// A validated request waiting for a batch.
struct Job {
    query: Query,
    arrived: Instant,
    /// Time from arrival until a preprocess worker took it.
    intake_wait: Duration,
    request: PreparedRequest,
    deadlines: Deadlines,
    /// Given back when the job is dropped, after its reply.
    _held: Reservation,
    _slot: RobotSlot,
}

/// Requests each robot has past preprocessing (waiting for or in a forward pass). Only robots
/// with a request in flight have an entry, so the table holds at most as many ids as there are
/// requests in flight, whatever ids peers send.
struct PerRobot {
    counts: Arc<Mutex<HashMap<String, usize>>>,
    max: usize,
}

/// One request's place in its robot's share, given back when the job is dropped.
struct RobotSlot {
    counts: Arc<Mutex<HashMap<String, usize>>>,
    robot: String,
}

impl PerRobot {
    fn new(max: usize) -> Self {
        PerRobot {
            counts: Arc::default(),
            max,
        }
    }

    /// A place for one more request of `robot`, or the number it already has.
    fn admit(&self, robot: &str) -> Result<RobotSlot, usize> {
        let mut counts = self.counts.lock().unwrap_or_else(|e| e.into_inner());
        let n = counts.entry(robot.to_string()).or_insert(0);
        if *n >= self.max {
            return Err(*n);
        }
        *n += 1;
        Ok(RobotSlot {
            counts: self.counts.clone(),
            robot: robot.to_string(),
        })
    }
}

impl Drop for RobotSlot {
    fn drop(&mut self) {
        let mut counts = self.counts.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = counts.get_mut(&self.robot) {
            *n -= 1;
            if *n == 0 {
                counts.remove(&self.robot);
            }
        }
    }
}

/// The request bytes the service holds, from arrival until the reply: the queues are bounded by
/// count, and 64 requests of 16 MiB would be a gigabyte.
struct ByteBudget {
    held: Arc<AtomicUsize>,
    max: usize,
}

/// One request's share of the [`ByteBudget`], given back when it is dropped (replied, refused,
/// or lost to a panic alike).
struct Reservation {
    held: Arc<AtomicUsize>,
    bytes: usize,
}

impl ByteBudget {
    fn new(max: usize) -> Self {
        ByteBudget {
            held: Arc::new(AtomicUsize::new(0)),
            max,
        }
    }

    /// Reserves `bytes`, or `None` when that would pass the budget.
    fn reserve(&self, bytes: usize) -> Option<Reservation> {
        self.held
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |held| {
                held.checked_add(bytes).filter(|&total| total <= self.max)
            })
            .ok()?;
        Some(Reservation {
            held: self.held.clone(),
            bytes,
        })
    }

    fn held(&self) -> usize {
        self.held.load(Ordering::Acquire)
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.held.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

/// State shared by the callback, the workers, the status thread and the handle.
struct Shared {
    config: ServeConfig,
    info: ServiceInfo,
    stats: ServiceStats,
    preparer: Preparer,
    model: ModelStack,
    intake: BatchQueue<Incoming>,
    batches: BatchQueue<Job>,
    in_flight: ByteBudget,
    per_robot: PerRobot,
    infer_key: KeyExpr<'static>,
    /// Headers of chunks and error replies (robot id empty: service-wide sequence).
    reply_headers: HeaderSource,
    status_headers: HeaderSource,
    /// Feeds noise seeds for requests that leave the choice to the service.
    seeds: AtomicU64,
    /// How long forward passes take here, for refusing requests that would be answered late.
    service_time: ServiceTime,
    /// When the forward pass now running is expected to end.
    busy_until: Mutex<Option<Instant>>,
    /// Per-robot on-time / late / refused, for PolicyStatus.
    ledger: RobotLedger,
}

impl Shared {
    fn queue_depth(&self) -> usize {
        self.intake.len() + self.batches.len()
    }

    fn status(&self) -> PolicyStatus {
        let snap = self.stats.snapshot(self.queue_depth());
        let mut caches = self.model.cache_counts();
        let v = self.preparer.validated_stats();
        caches.push((
            "frames_validated",
            CacheCounts {
                hits: v.hits,
                misses: v.misses,
            },
        ));
        let mut status = policy_status(self.status_headers.next(), &self.info, &snap, &caches);
        status.robots = self.ledger.entries();
        status
    }

    fn busy_until(&self) -> Option<Instant> {
        *self.busy_until.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Refuses a request that could not be answered before its robot gives up.
    fn refuse_late(&self, query: &Query, request: &PreparedRequest, finish: Instant) {
        let err = RequestError::new(
            ErrorKind::Deadline,
            format!(
                "request {} of robot {} would be answered in {} ms, after the robot gives up; retry with a fresh state or add a replica",
                request.request_id,
                request::echo(&request.robot_id),
                finish.saturating_duration_since(Instant::now()).as_millis()
            ),
        );
        self.ledger.record(&request.robot_id, Outcome::Refused);
        self.reply_error(query, request.request_id, &err);
    }

    /// Answers a query with an ErrorReply and counts it.
    fn reply_error(&self, query: &Query, request_id: u64, err: &RequestError) {
        self.stats.record_error(err.kind);
        tracing::debug!(request_id, kind = ?err.kind, "{}", err.message);
        let reply = ErrorReply {
            header: Some(self.reply_headers.next()),
            request_id,
            service_id: self.info.service_id.clone(),
            kind: err.kind as i32,
            message: err.message.clone(),
        };
        if let Err(e) = query
            .reply_err(codec::encode(&reply))
            .encoding(codec::encoding::<ErrorReply>())
            .wait()
        {
            tracing::warn!(request_id, "cannot send the error reply: {e}");
        }
    }

    /// The zenoh callback: enqueue, or refuse at once when the request is too large or the
    /// queues or the byte budget are full.
    fn accept(&self, query: Query) {
        let arrived = Instant::now();
        let bytes = query.payload().map_or(0, |p| p.len());
        let limits = &self.config.limits;
        if bytes > limits.max_request_bytes {
            let err = RequestError::new(
                ErrorKind::TooLarge,
                format!(
                    "request of {bytes} bytes exceeds the {}-byte limit",
                    limits.max_request_bytes
                ),
            );
            return self.reply_error(&query, 0, &err);
        }
        if self.queue_depth() >= self.config.batching.queue_capacity {
            let err = overloaded(self.queue_depth());
            self.reply_error(&query, 0, &err);
            return;
        }
        let Some(held) = self.in_flight.reserve(bytes) else {
            let err = RequestError::new(
                ErrorKind::Overloaded,
                format!(
                    "{} request bytes are in flight; {bytes} more would pass the {}-byte limit; retry later or add a replica",
                    self.in_flight.held(),
                    limits.max_in_flight_bytes
                ),
            );
            return self.reply_error(&query, 0, &err);
        };
        match self.intake.push(Incoming {
            query,
            arrived,
            held,
        }) {
            Ok(()) => {}
            Err(PushError::Full(inc)) => {
                self.reply_error(&inc.query, 0, &overloaded(self.queue_depth()))
            }
            Err(PushError::Closed(inc)) => self.reply_error(
                &inc.query,
                0,
                &RequestError::new(ErrorKind::Overloaded, "the service is stopping"),
            ),
        }
    }

    /// Preprocess worker: decode, validate and map each query, then queue it for a batch.
    fn preprocess_loop(&self) {
        while let Some(items) = self.intake.pop_batch(1, Duration::ZERO) {
            for Queued { item, .. } in items {
                self.preprocess(item);
            }
        }
    }

    fn preprocess(
        &self,
        Incoming {
            query,
            arrived,
            held,
        }: Incoming,
    ) {
        let started = Instant::now();
        let limits = &self.config.limits;
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let mut request_id = 0;
        let mut deadlines = Deadlines {
            dry_at: None,
            give_up_at: None,
        };
        let prepared = caught("preprocessing", || {
            let decoded = request::decode(&payload, query.encoding(), limits);
            let decode_ns = started.elapsed().as_nanos() as u64;
            if let Err(e) = &decoded {
                if e.kind != ErrorKind::TooLarge {
                    request_id = request::request_id_of(&payload);
                }
            }
            decoded.and_then(|req| {
                request_id = req.request_id;
                deadlines = Deadlines::of(&req, arrived);
                let seed = splitmix(self.seeds.fetch_add(1, Ordering::Relaxed));
                let prepared = self.preparer.prepare(req, seed, decode_ns)?;
                if let Some(p) = &prepared.prefix {
                    p.check(self.model.runner_config().model.horizon)?;
                }
                Ok(prepared)
            })
        });
        let admitted = prepared.and_then(|request| {
            match self.per_robot.admit(&request.robot_id) {
                Ok(slot) => Ok((request, slot)),
                Err(n) => {
                    self.ledger.record(&request.robot_id, Outcome::Refused);
                    Err(RequestError::new(
                        ErrorKind::Overloaded,
                        format!(
                            "robot {} already has {n} requests waiting for the model (batching.max_in_flight_per_robot)",
                            request::echo(&request.robot_id)
                        ),
                    ))
                }
            }
        });
        match admitted {
            Ok((request, slot)) => {
                let urgency = deadlines.urgency(arrived);
                let now = Instant::now();
                let finish = self.service_time.finish(
                    now,
                    self.busy_until(),
                    self.batches.ahead_of(urgency),
                    self.config.batching.max_batch,
                );
                if let Some(finish) = finish.filter(|&f| deadlines.misses(f)) {
                    return self.refuse_late(&query, &request, finish);
                }
                let job = Job {
                    query,
                    arrived,
                    intake_wait: started - arrived,
                    request,
                    deadlines,
                    _held: held,
                    _slot: slot,
                };
                match self.batches.push_by(job, urgency) {
                    Ok(()) => {}
                    Err(PushError::Full(job) | PushError::Closed(job)) => {
                        self.reply_error(&job.query, request_id, &overloaded(self.queue_depth()))
                    }
                }
            }
            Err(err) => self.reply_error(&query, request_id, &err),
        }
    }

    /// Inference worker: one forward pass per batch, one reply per request.
    fn inference_loop(&self) {
        let b = &self.config.batching;
        while let Some(batch) = self.batches.pop_batch(b.max_batch, b.max_wait()) {
            // Requests that waited past hope are answered now rather than computed in vain.
            let taken = Instant::now();
            let alone = self.service_time.predict(1).map(|p| taken + p);
            let (doomed, batch): (Vec<_>, Vec<_>) = batch
                .into_iter()
                .partition(|q| alone.is_some_and(|f| q.item.deadlines.misses(f)));
            for q in doomed {
                self.refuse_late(&q.item.query, &q.item.request, alone.unwrap_or(taken));
            }
            if !batch.is_empty() {
                self.run_batch(batch);
            }
        }
    }

    fn run_batch(&self, batch: Vec<Queued<Job>>) {
        let taken = Instant::now();
        *self.busy_until.lock().unwrap_or_else(|e| e.into_inner()) =
            self.service_time.predict(batch.len()).map(|p| taken + p);
        let requests: Vec<&PreparedRequest> = batch.iter().map(|q| &q.item.request).collect();
        let result = caught("the forward pass", || {
            self.model.run_batch(&requests).map_err(|e| {
                tracing::error!(batch = requests.len(), "forward pass failed: {e}");
                RequestError::new(ErrorKind::Internal, format!("forward pass failed: {e}"))
            })
        });
        self.stats.record_batch(batch.len());
        if result.is_ok() {
            self.service_time.record(batch.len(), taken.elapsed());
        }
        let output = match result {
            Ok(out) => out,
            Err(err) => {
                for q in &batch {
                    self.reply_error(&q.item.query, q.item.request.request_id, &err);
                }
                return;
            }
        };
        let batch_size = batch.len() as u32;
        let added = self.config.batching.added_latency_ms;
        if added > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(added / 1e3));
        }
        for (
            Queued {
                item: job,
                enqueued,
                ..
            },
            unified,
        ) in batch.into_iter().zip(output.actions)
        {
            let r = &job.request;
            // A chunk continuing a prefix starts after its committed steps, which the robot
            // executes from its queue meanwhile.
            let first = r.prefix.as_ref().map_or(0, |p| p.committed);
            let steps = output.horizon - first;
            let native = unified.map_err(|e| model_error(&e)).and_then(|u| {
                r.embodiment
                    .unified_to_native_chunk(&u[first * UNIFIED_DIM..], steps)
                    .map_err(|e| {
                        RequestError::new(
                            ErrorKind::Internal,
                            format!("model output for {}: {e}", r.embodiment.name),
                        )
                    })
            });
            let native = match native {
                Ok(n) => n,
                Err(err) => {
                    self.reply_error(&job.query, r.request_id, &err);
                    continue;
                }
            };
            let queue = job.intake_wait + taken.saturating_duration_since(enqueued);
            let mut chunk = ActionChunk {
                header: Some(self.reply_headers.next()),
                request_id: r.request_id,
                model_id: self.info.model_id.clone(),
                service_id: self.info.service_id.clone(),
                trained: self.info.trained,
                steps: steps as u32,
                dims: r.embodiment.dims() as u32,
                values: native,
                state_stamp_ns: r.state_stamp_ns,
                control_hz: r.control_hz,
                instruction_id: r.instruction_id,
                episode_id: r.episode_id,
                timings: Some(StageTimings {
                    decode_ns: r.decode_ns,
                    preprocess_ns: r.preprocess_ns,
                    image_encode_ns: output.image_encode_ns,
                    language_encode_ns: output.language_encode_ns,
                    sample_ns: output.sample_ns,
                    total_ns: 0,
                    queue_ns: queue.as_nanos() as u64,
                }),
                batch_size,
                first_tick: first as u32,
                guided_steps: r.prefix.as_ref().map_or(0, |p| p.steps as u32),
                noise_seed: r.noise_seed,
            };
            let total_ns = job.arrived.elapsed().as_nanos() as u64;
            if let Some(t) = chunk.timings.as_mut() {
                t.total_ns = total_ns;
            }
            // Counted before the reply leaves (as error replies are), so a status read by a
            // client that already holds its chunk includes it.
            self.stats.record_served(total_ns);
            let outcome = if job.deadlines.on_time(Instant::now()) {
                Outcome::OnTime
            } else {
                Outcome::Late
            };
            self.ledger.record(&r.robot_id, outcome);
            if let Err(e) = job
                .query
                .reply(self.reply_key(&job.query), codec::encode(&chunk))
                .encoding(codec::encoding::<ActionChunk>())
                .wait()
            {
                tracing::warn!(request_id = r.request_id, "cannot send the chunk: {e}");
            }
        }
    }

    /// Replies go out on this service's own key when the query's key covers it (the anycast
    /// `rdt/policy/*/infer`), so the replier is visible in the key; a query addressed to another
    /// replica's key that Zenoh routed here is answered on the key it asked for.
    fn reply_key<'a>(&'a self, query: &'a Query) -> &'a KeyExpr<'static> {
        if query.key_expr().intersects(&self.infer_key) {
            &self.infer_key
        } else {
            query.key_expr()
        }
    }

    /// Status thread: one PolicyStatus per period until `stop` is dropped.
    fn status_loop(&self, session: &Session, stop: mpsc::Receiver<()>) {
        let key = match schemas::keys::policy_status(&self.info.service_id) {
            Ok(k) => k,
            Err(e) => return tracing::error!("status key: {e}"),
        };
        let publisher = match session
            .declare_publisher(key)
            .encoding(codec::encoding::<PolicyStatus>())
            .wait()
        {
            Ok(p) => p,
            Err(e) => return tracing::error!("cannot declare the status publisher: {e}"),
        };
        let period = Duration::from_millis(self.config.status_period_ms);
        loop {
            if let Err(e) = publisher.put(codec::encode(&self.status())).wait() {
                tracing::warn!("cannot publish the status: {e}");
            }
            match stop.recv_timeout(period) {
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                _ => break,
            }
        }
    }
}

/// Runs one stage of a request, turning a panic into an `Internal` error reply, so that an input
/// that trips a bug costs its own request and not the worker that took it.
fn caught<T>(stage: &str, f: impl FnOnce() -> Result<T, RequestError>) -> Result<T, RequestError> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|_| {
        tracing::error!("{stage} panicked");
        Err(RequestError::new(
            ErrorKind::Internal,
            format!("{stage} panicked; see the service log"),
        ))
    })
}

/// Runs a worker loop, starting it again when a panic escapes the per-request guards (in a reply
/// or a queue), so the service never silently runs with fewer workers; each restart is counted
/// (`worker_restarts` in PolicyStatus) and logged.
fn supervise(stats: &ServiceStats, worker: &str, work: impl Fn()) {
    while catch_unwind(AssertUnwindSafe(&work)).is_err() {
        stats.record_worker_restart();
        tracing::error!(worker, "worker panicked; replaced by a fresh loop");
    }
}

/// The wire kind of a per-request model failure: an instruction the precomputed table does not
/// hold is the client's to fix; anything else is the service's.
fn model_error(e: &ModelError) -> RequestError {
    match e.encoder_error() {
        Some(crate::encoders::EncoderError::UnknownInstruction { .. }) => RequestError::new(
            ErrorKind::BadInstruction,
            format!("unknown instruction: {e}"),
        ),
        _ => RequestError::new(ErrorKind::Internal, e.to_string()),
    }
}

fn overloaded(depth: usize) -> RequestError {
    RequestError::new(
        ErrorKind::Overloaded,
        format!("{depth} requests are already waiting; retry later or add a replica"),
    )
}

/// SplitMix64: turns a counter into well-spread seeds.
fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Starts services.
pub struct Service;

impl Service {
    /// Loads the model, opens a Zenoh session from the config and starts serving. Blocks while
    /// the model loads (seconds for RDT-1B); call it from a plain thread, not an async task.
    pub fn start(config: ServeConfig) -> Result<ServiceHandle, ServeError> {
        let zconfig = config.zenoh_config()?;
        let session = zenoh::open(zconfig)
            .wait()
            .map_err(ZenohError::doing("opening the session"))?;
        Self::start_on(config, session, true)
    }

    /// Serves on an existing session (a one-process demo shares one session between parts).
    /// `owns_session`: close the session when the service stops.
    pub fn start_on(
        config: ServeConfig,
        session: Session,
        owns_session: bool,
    ) -> Result<ServiceHandle, ServeError> {
        config.validate("config")?;
        let embodiments = Embodiments::load(&config.embodiments)?;
        let model = ModelStack::load(&config)?;
        let preparer = Preparer::new(
            embodiments,
            config.limits.clone(),
            model.image_preprocessor().clone(),
            config.caches.frames,
        );
        let info = ServiceInfo {
            service_id: config.service_id.clone(),
            model_id: config.model_id(),
            device: model.device_name(),
            dtype: config.model.dtype.name().to_string(),
            trained: model.trained(),
            max_batch: config.batching.max_batch as u32,
        };
        if info.trained {
            tracing::info!(service = %info.service_id, model = %info.model_id, device = %info.device, "serving trained weights");
        } else {
            tracing::warn!(
                service = %info.service_id, model = %info.model_id, device = %info.device,
                "serving RANDOM weights: chunks are untrained noise (PolicyStatus.trained = false)"
            );
        }
        let infer_key = KeyExpr::try_from(
            schemas::keys::policy_infer(&config.service_id).map_err(service_id_error)?,
        )
        .map_err(ZenohError::doing("infer key"))?;
        let capacity = config.batching.queue_capacity;
        let shared = Arc::new(Shared {
            info,
            stats: ServiceStats::new(),
            preparer,
            model,
            intake: BatchQueue::new(capacity),
            batches: BatchQueue::new(capacity),
            in_flight: ByteBudget::new(config.limits.max_in_flight_bytes),
            per_robot: PerRobot::new(config.batching.max_in_flight_per_robot),
            infer_key,
            reply_headers: HeaderSource::new(""),
            status_headers: HeaderSource::new(""),
            seeds: AtomicU64::new(schemas::time::now_ns()),
            service_time: ServiceTime::new(config.batching.max_batch),
            busy_until: Mutex::new(None),
            ledger: RobotLedger::new(ROBOTS_IN_STATUS),
            config,
        });

        let mut threads = Vec::new();
        let spawn = |name: String, what: &'static str, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(name)
                .spawn(f)
                .map_err(|source| ServeError::Thread { what, source })
        };
        for i in 0..shared.config.batching.preprocess_workers {
            let s = shared.clone();
            let name = format!("preprocess-{i}");
            threads.push(spawn(
                name.clone(),
                "preprocess",
                Box::new(move || supervise(&s.stats, &name, || s.preprocess_loop())),
            )?);
        }
        let s = shared.clone();
        threads.push(spawn(
            "inference".into(),
            "inference",
            Box::new(move || supervise(&s.stats, "inference", || s.inference_loop())),
        )?);
        let (stop_tx, stop_rx) = mpsc::channel();
        let (s, sess) = (shared.clone(), session.clone());
        threads.push(spawn(
            "status".into(),
            "status",
            Box::new(move || s.status_loop(&sess, stop_rx)),
        )?);

        let mut handle = ServiceHandle {
            shared: shared.clone(),
            session: session.clone(),
            owns_session,
            queryables: Vec::new(),
            token: None,
            threads,
            stop: Some(stop_tx),
        };
        // With `anycast`, the queryable covers the whole inference key space, complete: Zenoh's
        // default QueryTarget::BestMatching then sends a query on `rdt/policy/*/infer` (or on any
        // service's key) to exactly one such replica. Without it, the queryable covers only this
        // service's key: queries addressed to it reach it alone, while a query on the wildcard
        // is covered by no queryable, so BestMatching delivers it to every service.
        let key = if shared.config.anycast {
            schemas::keys::ANY_POLICY_INFER
        } else {
            shared.infer_key.as_str()
        };
        let s = shared.clone();
        let queryable = session
            .declare_queryable(key)
            .complete(true)
            .callback(move |query| s.accept(query))
            .wait()
            .map_err(ZenohError::doing("declaring the infer queryable"))?;
        handle.queryables.push(queryable);
        let alive =
            schemas::keys::policy_alive(&shared.info.service_id).map_err(service_id_error)?;
        let token = session
            .liveliness()
            .declare_token(alive)
            .wait()
            .map_err(ZenohError::doing("declaring the liveliness token"))?;
        handle.token = Some(token);
        tracing::info!(key = %shared.infer_key, "serving");
        Ok(handle)
    }
}

/// A running service; dropping it stops it.
pub struct ServiceHandle {
    shared: Arc<Shared>,
    session: Session,
    owns_session: bool,
    queryables: Vec<Queryable<()>>,
    token: Option<LivelinessToken>,
    threads: Vec<JoinHandle<()>>,
    stop: Option<mpsc::Sender<()>>,
}

impl ServiceHandle {
    pub fn service_id(&self) -> &str {
        &self.shared.info.service_id
    }

    /// `rdt/policy/<service>/infer`.
    pub fn infer_key(&self) -> &str {
        self.shared.infer_key.as_str()
    }

    /// Model, device, dtype, trained.
    pub fn info(&self) -> &ServiceInfo {
        &self.shared.info
    }

    /// The counters now.
    pub fn stats(&self) -> StatsSnapshot {
        self.shared.stats.snapshot(self.shared.queue_depth())
    }

    /// The PolicyStatus the service would publish now.
    pub fn status(&self) -> PolicyStatus {
        self.shared.status()
    }

    /// The session the service answers on.
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Stops serving: leaves the key space first (so a replica takes the next query), finishes
    /// the requests already accepted, then stops the threads.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        for q in self.queryables.drain(..) {
            if let Err(e) = q.undeclare().wait() {
                tracing::warn!("undeclaring the queryable: {e}");
            }
        }
        if let Some(t) = self.token.take() {
            if let Err(e) = t.undeclare().wait() {
                tracing::warn!("undeclaring the liveliness token: {e}");
            }
        }
        // Stage by stage, so every accepted request is answered: the preprocess workers drain the
        // intake into the batch queue, then the inference worker drains that.
        let mut threads = std::mem::take(&mut self.threads).into_iter();
        let join = |t: JoinHandle<()>| {
            if t.join().is_err() {
                tracing::error!("a service thread panicked");
            }
        };
        self.shared.intake.close();
        threads
            .by_ref()
            .take(self.shared.config.batching.preprocess_workers)
            .for_each(join);
        self.shared.batches.close();
        threads.by_ref().take(1).for_each(join);
        drop(self.stop.take());
        threads.for_each(join);
        if self.owns_session {
            if let Err(e) = self.session.close().wait() {
                tracing::warn!("closing the session: {e}");
            }
        }
    }
}

impl Drop for ServiceHandle {
    fn drop(&mut self) {
        if !self.threads.is_empty() || !self.queryables.is_empty() {
            self.shutdown();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    fn a_panic_in_a_request_stage_is_an_internal_error() {
        let err = caught::<()>("preprocessing", || panic!("a bug")).unwrap_err();
        assert_eq!(err.kind, ErrorKind::Internal);
        assert!(err.message.contains("preprocessing panicked"), "{err}");
        let passed = caught("preprocessing", || {
            Err::<(), _>(RequestError::new(ErrorKind::BadImage, "x"))
        });
        assert_eq!(passed.unwrap_err().kind, ErrorKind::BadImage);
    }

    #[test]
    fn a_worker_that_panics_is_replaced_and_counted() {
        let stats = ServiceStats::new();
        let runs = AtomicU32::new(0);
        supervise(&stats, "test", || {
            if runs.fetch_add(1, Ordering::Relaxed) < 2 {
                panic!("escaped the per-request guard");
            }
        });
        assert_eq!(
            runs.load(Ordering::Relaxed),
            3,
            "ran again until it returned"
        );
        assert_eq!(stats.snapshot(0).worker_restarts, 2);
    }

    #[test]
    fn the_byte_budget_refuses_past_its_bound_and_frees_on_drop() {
        let budget = ByteBudget::new(100);
        let a = budget.reserve(60).expect("fits");
        assert!(budget.reserve(41).is_none(), "60 + 41 > 100");
        let b = budget.reserve(40).expect("60 + 40 fits");
        assert_eq!(budget.held(), 100);
        drop(a);
        assert_eq!(budget.held(), 40);
        assert!(budget.reserve(usize::MAX).is_none(), "no overflow");
        drop(b);
        assert_eq!(budget.held(), 0);
    }
}
