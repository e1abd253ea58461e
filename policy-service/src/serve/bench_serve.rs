//! `policy-service bench-serve`: the service measured end to end over Zenoh on loopback.
//!
//! Rows: 1, 2, 4 and 8 concurrent simulated robots against the `small` model; one robot against
//! RDT-170M (random weights, stand-in encoders); and a bare Zenoh query/reply carrying the same
//! request and reply sizes through the same two sessions, so the service's transport overhead
//! (round trip minus the service's own `total_ns`) can be read beside Zenoh's floor.
//!
//! Each robot is a thread that sends a request, waits for the chunk and sends the next (closed
//! loop), with new camera frames every request (its previous frames as t-1), as an agent does.
//! The first requests of each service are warm-up and not counted (cold start excluded).
//!
//! Then a batch table: the model stack driven directly (no Zenoh, no batcher) with full batches
//! of 1, 2, 4 and 8 robots' requests, so what batching buys is read against batch 1 in the same
//! run, apart from the batcher's wait and the robots' timing.

use super::client::{self, ClientError};
use super::config::ServeConfig;
use super::model::{ModelError, ModelStack};
use super::request::{EmbodimentFileError, Embodiments, Prefix, PreparedRequest, Preparer};
use super::service::{ServeError, Service};
use schemas::codec;
use schemas::embodiment::{Embodiment, EmbodimentError};
use schemas::messages::HeaderSource;
use schemas::messages::{CameraImage, InferenceRequest};
use schemas::stats::nearest_rank;
use schemas::transport::{TransportError, ZenohError, ZenohSettings};
use std::io::Write;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchServeError {
    #[error("starting the service: {0}")]
    Serve(#[from] ServeError),
    #[error("embodiment: {0}")]
    Embodiment(#[from] EmbodimentError),
    #[error("request failed: {0}")]
    Client(#[from] ClientError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error("zenoh config: {0}")]
    ZenohConfig(#[from] TransportError),
    #[error("a simulated robot's thread panicked")]
    RobotPanicked,
    #[error("writing the table: {0}")]
    Io(#[from] std::io::Error),
    #[error("encoding a test image: {0}")]
    Jpeg(String),
    #[error("loading the model: {0}")]
    Model(#[from] ModelError),
    #[error(transparent)]
    EmbodimentFile(#[from] EmbodimentFileError),
    #[error("preparing a request: {0}")]
    Request(String),
}

/// A robot that only exists to send realistic requests: real JPEG frames (new ones every
/// request, the previous ones as t-1), a state near home, a fixed instruction.
pub struct SimulatedRobot {
    pub robot_id: String,
    pub embodiment: Embodiment,
    headers: HeaderSource,
    width: usize,
    height: usize,
    step: u64,
    previous: Option<Vec<Vec<u8>>>,
    /// Distinguishes this robot's frames from other robots'.
    salt: u64,
}

impl SimulatedRobot {
    /// A robot of a built-in embodiment with `width x height` cameras.
    pub fn new(
        robot_id: &str,
        embodiment: &str,
        width: usize,
        height: usize,
    ) -> Result<Self, BenchServeError> {
        let salt = robot_id
            .bytes()
            .fold(17u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b)));
        Ok(SimulatedRobot {
            robot_id: robot_id.to_string(),
            embodiment: Embodiment::resolve(embodiment)?,
            headers: HeaderSource::new(robot_id),
            width,
            height,
            step: 0,
            previous: None,
            salt,
        })
    }

    /// The next request. The first one marks its t-1 frames missing (as an agent's first
    /// request does); later ones repeat the previous t frames as t-1.
    pub fn next_request(
        &mut self,
        instruction: &str,
        noise_seed: u64,
    ) -> Result<InferenceRequest, BenchServeError> {
        self.step += 1;
        let cams = self.embodiment.cameras.clone();
        let now: Vec<Vec<u8>> = cams
            .iter()
            .enumerate()
            .map(|(c, _)| {
                synthetic_jpeg(
                    self.width,
                    self.height,
                    self.salt ^ (self.step * 8 + c as u64),
                )
            })
            .collect::<Result<_, _>>()?;
        let mut images = Vec::with_capacity(2 * cams.len());
        for (c, cam) in cams.iter().enumerate() {
            let prev = self.previous.as_ref().map(|p| p[c].clone());
            images.push(CameraImage {
                camera: cam.clone(),
                history_index: 0,
                missing: prev.is_none(),
                stamp_ns: 0,
                format: "jpeg".into(),
                data: prev.unwrap_or_default(),
            });
        }
        for (c, cam) in cams.iter().enumerate() {
            images.push(CameraImage {
                camera: cam.clone(),
                history_index: 1,
                missing: false,
                stamp_ns: schemas::time::now_ns(),
                format: "jpeg".into(),
                data: now[c].clone(),
            });
        }
        self.previous = Some(now);
        let phase = self.step as f32 * 0.05;
        let state = self
            .embodiment
            .joints
            .iter()
            .map(|j| {
                let span = j.position_max - j.position_min;
                (j.home + 0.05 * span * phase.sin()).clamp(j.position_min, j.position_max)
            })
            .collect();
        Ok(InferenceRequest {
            header: Some(self.headers.next()),
            request_id: self.step,
            embodiment: self.embodiment.name.clone(),
            state,
            state_stamp_ns: schemas::time::now_ns(),
            control_hz: self.embodiment.control_hz as f32,
            instruction: instruction.to_string(),
            instruction_id: 1,
            episode_id: 1,
            images,
            noise_seed,
            ..Default::default()
        })
    }
}

/// A camera-like test frame (smooth gradients plus a moving pattern), JPEG quality 90.
pub fn synthetic_jpeg(width: usize, height: usize, seed: u64) -> Result<Vec<u8>, BenchServeError> {
    let s = seed as usize;
    let mut rgb = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            let blob = ((x + s * 5) / 24 + (y + s * 3) / 24 + s) % 2;
            rgb.push((x * 255 / width.max(1)) as u8 ^ (blob as u8 * 90));
            rgb.push((y * 255 / height.max(1)) as u8);
            rgb.push(((x + y + s * 11) % 256) as u8);
        }
    }
    let mut out = Vec::new();
    let (w, h) = (u16::try_from(width), u16::try_from(height));
    let (Ok(w), Ok(h)) = (w, h) else {
        return Err(BenchServeError::Jpeg(format!(
            "{width}x{height} is too large for JPEG"
        )));
    };
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(&rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| BenchServeError::Jpeg(e.to_string()))?;
    Ok(out)
}

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchServeOptions {
    /// Concurrent robots per row against the small model.
    pub robots: Vec<usize>,
    /// Counted requests per robot (after warm-up).
    pub requests: usize,
    /// Counted requests for the RDT-170M row (0 skips it).
    pub rdt170m_requests: usize,
    /// Camera size of the simulated robots.
    pub width: usize,
    pub height: usize,
    /// The service's batching wait.
    pub max_wait_ms: f64,
    /// Loopback port the service listens on.
    pub port: u16,
    /// Batch sizes of the batch table (empty skips it).
    pub batch_sizes: Vec<usize>,
    /// Timed batches per size for the small model.
    pub batch_rounds: usize,
    /// Timed batches per size for RDT-170M (0 skips its batch rows).
    pub rdt170m_batch_rounds: usize,
    /// Timed rounds of the prefix table (0 skips it).
    pub prefix_rounds: usize,
    /// The model of the prefix table (default: the small one with random weights).
    pub prefix_policy: Option<ServeConfig>,
}

impl Default for BenchServeOptions {
    fn default() -> Self {
        BenchServeOptions {
            robots: vec![1, 2, 4, 8],
            requests: 20,
            rdt170m_requests: 3,
            width: 640,
            height: 480,
            max_wait_ms: 2.0,
            port: 17990,
            batch_sizes: vec![1, 2, 4, 8],
            batch_rounds: 5,
            rdt170m_batch_rounds: 0,
            prefix_rounds: 10,
            prefix_policy: None,
        }
    }
}

/// One row of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub scenario: String,
    pub model: String,
    pub robots: usize,
    pub requests: usize,
    pub errors: usize,
    pub requests_per_s: f64,
    pub rtt_p50_ms: f64,
    pub rtt_p99_ms: f64,
    /// The service's own time (query arrival to reply), p50.
    pub service_p50_ms: f64,
    /// Round trip minus service time: what Zenoh and the codec add, p50 and p99.
    pub transport_p50_ms: f64,
    pub transport_p99_ms: f64,
    /// Stage p50s inside the service.
    pub queue_p50_ms: f64,
    pub preprocess_p50_ms: f64,
    pub image_p50_ms: f64,
    pub sample_p50_ms: f64,
    pub mean_batch: f64,
    pub request_bytes: usize,
    pub reply_bytes: usize,
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// The `q` quantile of ascending `sorted` nanoseconds, in ms (0 for no values).
fn ms_at(sorted: &[u64], q: f64) -> f64 {
    ms(nearest_rank(sorted, q).unwrap_or(0))
}

/// Per-request measurements of one row.
#[derive(Default)]
struct Samples {
    rtt: Vec<u64>,
    service: Vec<u64>,
    transport: Vec<u64>,
    queue: Vec<u64>,
    preprocess: Vec<u64>,
    image: Vec<u64>,
    sample: Vec<u64>,
    batch: Vec<u32>,
    errors: usize,
    request_bytes: usize,
    reply_bytes: usize,
}

impl Samples {
    fn add(&mut self, answer: &client::Answer, request_bytes: usize) {
        let t = answer.chunk.timings.unwrap_or_default();
        let rtt = answer.rtt.as_nanos() as u64;
        self.rtt.push(rtt);
        self.service.push(t.total_ns);
        self.transport.push(rtt.saturating_sub(t.total_ns));
        self.queue.push(t.queue_ns);
        self.preprocess.push(t.decode_ns + t.preprocess_ns);
        self.image.push(t.image_encode_ns);
        self.sample.push(t.sample_ns);
        self.batch.push(answer.chunk.batch_size);
        self.request_bytes = self.request_bytes.max(request_bytes);
        self.reply_bytes = self.reply_bytes.max(codec::encode(&answer.chunk).len());
    }

    fn merge(&mut self, other: Samples) {
        self.rtt.extend(other.rtt);
        self.service.extend(other.service);
        self.transport.extend(other.transport);
        self.queue.extend(other.queue);
        self.preprocess.extend(other.preprocess);
        self.image.extend(other.image);
        self.sample.extend(other.sample);
        self.batch.extend(other.batch);
        self.errors += other.errors;
        self.request_bytes = self.request_bytes.max(other.request_bytes);
        self.reply_bytes = self.reply_bytes.max(other.reply_bytes);
    }

    fn row(mut self, scenario: &str, model: &str, robots: usize, wall: Duration) -> Row {
        let p = |v: &mut Vec<u64>, q: f64| {
            v.sort_unstable();
            ms_at(v, q)
        };
        let n = self.rtt.len();
        Row {
            scenario: scenario.to_string(),
            model: model.to_string(),
            robots,
            requests: n,
            errors: self.errors,
            requests_per_s: n as f64 / wall.as_secs_f64().max(1e-9),
            rtt_p50_ms: p(&mut self.rtt, 0.5),
            rtt_p99_ms: p(&mut self.rtt, 0.99),
            service_p50_ms: p(&mut self.service, 0.5),
            transport_p50_ms: p(&mut self.transport, 0.5),
            transport_p99_ms: p(&mut self.transport, 0.99),
            queue_p50_ms: p(&mut self.queue, 0.5),
            preprocess_p50_ms: p(&mut self.preprocess, 0.5),
            image_p50_ms: p(&mut self.image, 0.5),
            sample_p50_ms: p(&mut self.sample, 0.5),
            mean_batch: self.batch.iter().map(|&b| f64::from(b)).sum::<f64>()
                / self.batch.len().max(1) as f64,
            request_bytes: self.request_bytes,
            reply_bytes: self.reply_bytes,
        }
    }
}

const TIMEOUT: Duration = Duration::from_secs(60);
const INSTRUCTION: &str = "pick up the red cube with the right hand";

/// Runs every row and prints the table (or one JSON object per row) as rows finish.
pub fn run(
    opts: &BenchServeOptions,
    json: bool,
    out: &mut dyn Write,
) -> Result<Vec<Row>, BenchServeError> {
    let mut rows = Vec::new();
    if !json {
        writeln!(out, "{}", header())?;
    }
    let mut emit = |row: Row, out: &mut dyn Write| -> Result<(), BenchServeError> {
        if json {
            writeln!(out, "{}", serde_json::to_string(&row).unwrap_or_default())?;
        } else {
            writeln!(out, "{}", format_row(&row))?;
        }
        out.flush()?;
        rows.push(row);
        Ok(())
    };
    let mut cfg = ServeConfig::random("bench-small", super::small::NAME);
    cfg.batching.max_wait_ms = opts.max_wait_ms;
    cfg.batching.preprocess_workers = 1;
    cfg.zenoh = ZenohSettings::loopback(Some(opts.port), &[]);
    let (small_rows, bare) = run_service(cfg, opts, &opts.robots, opts.requests, true)?;
    for r in small_rows {
        emit(r, out)?;
    }
    if let Some(bare) = bare {
        emit(bare, out)?;
    }
    if opts.rdt170m_requests > 0 {
        let mut cfg = ServeConfig::random("bench-170m", "rdt-170m");
        cfg.zenoh = ZenohSettings::loopback(Some(opts.port + 1), &[]);
        let mut o = opts.clone();
        o.port += 1;
        let (r, _) = run_service(cfg, &o, &[1], opts.rdt170m_requests, false)?;
        for row in r {
            emit(row, out)?;
        }
    }
    if !opts.batch_sizes.is_empty() {
        let mut models = vec![(
            ServeConfig::random("bench-small", super::small::NAME),
            opts.batch_rounds,
        )];
        if opts.rdt170m_batch_rounds > 0 {
            models.push((
                ServeConfig::random("bench-170m", "rdt-170m"),
                opts.rdt170m_batch_rounds,
            ));
        }
        if !json {
            writeln!(out, "\n{}", batch_header())?;
        }
        for (cfg, rounds) in models {
            for row in batch_rows(&cfg, opts, rounds)? {
                if json {
                    writeln!(out, "{}", serde_json::to_string(&row).unwrap_or_default())?;
                } else {
                    writeln!(out, "{}", format_batch_row(&row))?;
                }
                out.flush()?;
            }
        }
    }
    if opts.prefix_rounds > 0 {
        let cfg = opts
            .prefix_policy
            .clone()
            .unwrap_or_else(|| ServeConfig::random("bench-small", super::small::NAME));
        let row = prefix_row(&cfg, opts)?;
        if json {
            writeln!(out, "{}", serde_json::to_string(&row).unwrap_or_default())?;
        } else {
            writeln!(out, "\n{}\n{}", prefix_header(), format_prefix_row(&row))?;
        }
        out.flush()?;
    }
    Ok(rows)
}

/// The prefix table's row: one request at a time through [`ModelStack::run_batch`], the same
/// request without a prefix and with a real-time-chunking prefix (40 steps of the previous
/// chunk, 5 committed: guided sampling), in alternating order, frames already cached (the
/// guidance changes only the sampling loop; fresh frames would add the same image time to both).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PrefixRow {
    pub model: String,
    pub rounds: usize,
    pub plain_p50_ms: f64,
    pub guided_p50_ms: f64,
    pub plain_sample_p50_ms: f64,
    pub guided_sample_p50_ms: f64,
    /// `guided_p50_ms / plain_p50_ms`.
    pub ratio: f64,
}

fn prefix_row(cfg: &ServeConfig, opts: &BenchServeOptions) -> Result<PrefixRow, BenchServeError> {
    let model = ModelStack::load(cfg)?;
    let preparer = Preparer::new(
        Embodiments::load(&cfg.embodiments)?,
        cfg.limits.clone(),
        model.image_preprocessor().clone(),
        cfg.caches.frames,
    );
    let mut robot = SimulatedRobot::new("prefix", "agilex_aloha", opts.width, opts.height)?;
    let horizon = model.runner_config().model.horizon;
    let steps = 40.min(horizon - 1);
    let mut previous: Option<Vec<f32>> = None;
    let (mut plain, mut guided, mut plain_s, mut guided_s) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for round in 0..=opts.prefix_rounds {
        let req = robot.next_request(INSTRUCTION, 1 + round as u64)?;
        let p = preparer
            .prepare(req, 1, 0)
            .map_err(|e| BenchServeError::Request(e.message))?;
        let mut g = p.clone();
        g.prefix = previous.take().map(|chunk| Prefix {
            unified: chunk[..steps * schemas::action_space::UNIFIED_DIM].to_vec(),
            steps,
            committed: 5,
        });
        // Untimed: fills the frame caches, and gives the next round its prefix.
        let warm = model.run_batch(&[&p])?;
        let chunk = warm.actions.into_iter().next().and_then(|a| a.ok());
        let time = |r: &PreparedRequest| -> Result<(u64, u64), BenchServeError> {
            let t = Instant::now();
            let out = model.run_batch(&[r])?;
            Ok((t.elapsed().as_nanos() as u64, out.sample_ns))
        };
        if round > 0 && g.prefix.is_some() {
            let mut order = [(&p, false), (&g, true)];
            if round % 2 == 1 {
                order.reverse();
            }
            for (r, is_guided) in order {
                let (wall, sample) = time(r)?;
                if is_guided {
                    guided.push(wall);
                    guided_s.push(sample);
                } else {
                    plain.push(wall);
                    plain_s.push(sample);
                }
            }
        }
        previous = chunk;
    }
    let p50 = |v: &mut Vec<u64>| {
        v.sort_unstable();
        ms_at(v, 0.5)
    };
    let (plain_p50_ms, guided_p50_ms) = (p50(&mut plain), p50(&mut guided));
    Ok(PrefixRow {
        model: cfg.model_id(),
        rounds: plain.len(),
        plain_p50_ms,
        guided_p50_ms,
        plain_sample_p50_ms: p50(&mut plain_s),
        guided_sample_p50_ms: p50(&mut guided_s),
        ratio: guided_p50_ms / plain_p50_ms.max(1e-9),
    })
}

fn prefix_header() -> String {
    format!(
        "{:<16} {:>6} {:>12} {:>12} {:>13} {:>13} {:>8}",
        "model", "rounds", "plain p50", "guided p50", "plain sample", "guided sample", "ratio"
    )
}

fn format_prefix_row(r: &PrefixRow) -> String {
    format!(
        "{:<16} {:>6} {:>12.2} {:>12.2} {:>13.2} {:>13.2} {:>7.3}x",
        r.model,
        r.rounds,
        r.plain_p50_ms,
        r.guided_p50_ms,
        r.plain_sample_p50_ms,
        r.guided_sample_p50_ms,
        r.ratio
    )
}

/// One row of the batch table: [`ModelStack::run_batch`] on full batches of one size.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BatchRow {
    pub model: String,
    pub batch: usize,
    /// Timed batches.
    pub batches: usize,
    /// Wall time of one `run_batch`, p50, and its stages.
    pub batch_p50_ms: f64,
    pub image_p50_ms: f64,
    pub sample_p50_ms: f64,
    /// Requests through the model per second (sum of batch times).
    pub requests_per_s: f64,
    /// `requests_per_s` over the first size's row (batch 1 unless `batch_sizes` starts elsewhere).
    pub vs_batch1: f64,
    /// Per request: validation, JPEG decode and resize (the preprocess workers' share), p50.
    pub preprocess_p50_ms: f64,
}

/// Batch rows for one model: for each size B, B robots (ids of their own, so no size finds
/// another's frames cached) each send one request per batch, as B robots in step would; one
/// untimed batch warms the caches (its t-1 frames are missing), then `rounds` are timed.
fn batch_rows(
    cfg: &ServeConfig,
    opts: &BenchServeOptions,
    rounds: usize,
) -> Result<Vec<BatchRow>, BenchServeError> {
    let model = ModelStack::load(cfg)?;
    let preparer = Preparer::new(
        Embodiments::load(&cfg.embodiments)?,
        cfg.limits.clone(),
        model.image_preprocessor().clone(),
        cfg.caches.frames,
    );
    let mut rows: Vec<BatchRow> = Vec::new();
    for &b in &opts.batch_sizes {
        let mut robots = (0..b)
            .map(|i| {
                SimulatedRobot::new(
                    &format!("batch{b}-{i}"),
                    "agilex_aloha",
                    opts.width,
                    opts.height,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let (mut wall, mut image, mut sample, mut prep) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for round in 0..=rounds {
            let mut batch: Vec<PreparedRequest> = Vec::with_capacity(b);
            for r in &mut robots {
                let req = r.next_request(INSTRUCTION, 1 + round as u64)?;
                let t = Instant::now();
                let p = preparer
                    .prepare(req, 1, 0)
                    .map_err(|e| BenchServeError::Request(e.message))?;
                prep.push(t.elapsed().as_nanos() as u64);
                batch.push(p);
            }
            let refs: Vec<&PreparedRequest> = batch.iter().collect();
            let t = Instant::now();
            let out = model.run_batch(&refs)?;
            let took = t.elapsed().as_nanos() as u64;
            if let Some(Err(e)) = out.actions.iter().find(|a| a.is_err()) {
                return Err(BenchServeError::Request(e.to_string()));
            }
            if round > 0 {
                wall.push(took);
                image.push(out.image_encode_ns);
                sample.push(out.sample_ns);
            }
        }
        let total_s = wall.iter().sum::<u64>() as f64 / 1e9;
        let requests_per_s = (b * rounds) as f64 / total_s.max(1e-9);
        let p50 = |v: &mut Vec<u64>| {
            v.sort_unstable();
            ms_at(v, 0.5)
        };
        let base = rows.first().map_or(requests_per_s, |r| r.requests_per_s);
        rows.push(BatchRow {
            model: cfg.model_id(),
            batch: b,
            batches: rounds,
            batch_p50_ms: p50(&mut wall),
            image_p50_ms: p50(&mut image),
            sample_p50_ms: p50(&mut sample),
            requests_per_s,
            vs_batch1: requests_per_s / base.max(1e-9),
            preprocess_p50_ms: p50(&mut prep),
        });
    }
    Ok(rows)
}

fn batch_header() -> String {
    format!(
        "{:<16} {:>5} {:>7} {:>10} {:>8} {:>8} {:>8} {:>8} {:>9}",
        "model", "batch", "batches", "batch p50", "image", "sample", "req/s", "vs b1", "preproc"
    )
}

fn format_batch_row(r: &BatchRow) -> String {
    format!(
        "{:<16} {:>5} {:>7} {:>10.2} {:>8.2} {:>8.2} {:>8.2} {:>7.2}x {:>9.2}",
        r.model,
        r.batch,
        r.batches,
        r.batch_p50_ms,
        r.image_p50_ms,
        r.sample_p50_ms,
        r.requests_per_s,
        r.vs_batch1,
        r.preprocess_p50_ms
    )
}

/// Starts a service, runs the given robot counts against it, and optionally the bare Zenoh row.
fn run_service(
    cfg: ServeConfig,
    opts: &BenchServeOptions,
    robot_counts: &[usize],
    requests: usize,
    bare: bool,
) -> Result<(Vec<Row>, Option<Row>), BenchServeError> {
    let model = cfg.model_id();
    let service = Service::start(cfg)?;
    let client_cfg = ZenohSettings::loopback(None, &[opts.port]).to_config()?;
    let session = zenoh::open(client_cfg)
        .wait()
        .map_err(ZenohError::doing("opening the client session"))?;
    let key = schemas::keys::ANY_POLICY_INFER;
    wait_for_service(&session, key)?;
    let mut rows = Vec::new();
    let mut largest = (0, 0);
    for &robots in robot_counts {
        let (samples, wall) = run_robots(&session, key, robots, requests, opts)?;
        largest = (
            largest.0.max(samples.request_bytes),
            largest.1.max(samples.reply_bytes),
        );
        rows.push(samples.row(&format!("{robots} robot(s)"), &model, robots, wall));
    }
    let bare_row = if bare {
        Some(bare_zenoh(
            service.session(),
            &session,
            largest,
            requests.max(50),
        )?)
    } else {
        None
    };
    drop(session);
    service.stop();
    Ok((rows, bare_row))
}

/// Waits until a query reaches the service (the session's routes take a moment to settle).
fn wait_for_service(session: &zenoh::Session, key: &str) -> Result<(), BenchServeError> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let replies = session
            .liveliness()
            .get(schemas::keys::ANY_POLICY_ALIVE)
            .timeout(Duration::from_secs(1))
            .wait();
        let replies = replies.map_err(ZenohError::doing("querying the services' liveliness"))?;
        if replies.recv().is_ok() {
            return Ok(());
        }
        if Instant::now() > deadline {
            return Err(BenchServeError::Client(ClientError::NoReply {
                key: key.into(),
                timeout: Duration::from_secs(10),
            }));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// `robots` closed-loop robots, 2 warm-up + `requests` counted requests each.
fn run_robots(
    session: &zenoh::Session,
    key: &str,
    robots: usize,
    requests: usize,
    opts: &BenchServeOptions,
) -> Result<(Samples, Duration), BenchServeError> {
    const WARMUP: usize = 2;
    // Build every request before timing, so JPEG encoding on this side is not measured. Robot
    // ids (and so frames) differ between rows: no row finds another row's frames in the caches.
    let mut payloads = Vec::with_capacity(robots);
    for i in 0..robots {
        let mut robot = SimulatedRobot::new(
            &format!("bench{robots}-{i}"),
            "agilex_aloha",
            opts.width,
            opts.height,
        )?;
        let reqs = (0..WARMUP + requests)
            .map(|k| {
                robot
                    .next_request(INSTRUCTION, 1 + k as u64)
                    .map(|r| codec::encode(&r))
            })
            .collect::<Result<Vec<_>, _>>()?;
        payloads.push(reqs);
    }
    let results: Vec<Result<(Samples, Instant), BenchServeError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = payloads
            .into_iter()
            .map(|reqs| {
                scope.spawn(move || {
                    let mut s = Samples::default();
                    let mut counted_from = Instant::now();
                    for (k, payload) in reqs.into_iter().enumerate() {
                        if k == WARMUP {
                            counted_from = Instant::now();
                        }
                        let len = payload.len();
                        match client::infer_bytes(session, key, payload, TIMEOUT) {
                            Ok(a) if k >= WARMUP => s.add(&a, len),
                            Ok(_) => {}
                            Err(ClientError::Refused { .. }) => s.errors += 1,
                            Err(e) => return Err(BenchServeError::Client(e)),
                        }
                    }
                    Ok((s, counted_from))
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(Err(BenchServeError::RobotPanicked)))
            .collect()
    });
    let wall_end = Instant::now();
    let mut all = Samples::default();
    let mut first_counted = wall_end;
    for r in results {
        let (s, from) = r?;
        first_counted = first_counted.min(from);
        all.merge(s);
    }
    Ok((all, wall_end - first_counted))
}

/// A bare queryable on the service's session answering `reply_bytes` to `request_bytes`
/// queries from the client session: the transport floor for those sizes.
fn bare_zenoh(
    service_session: &zenoh::Session,
    client: &zenoh::Session,
    (request_bytes, reply_bytes): (usize, usize),
    n: usize,
) -> Result<Row, BenchServeError> {
    let key = "rdt/bench/bare";
    let reply = vec![0x5au8; reply_bytes];
    let q = service_session
        .declare_queryable(key)
        .complete(true)
        .callback(move |query| {
            if let Err(e) = query.reply(key, reply.clone()).wait() {
                tracing::warn!("bare reply: {e}");
            }
        })
        .wait()
        .map_err(ZenohError::doing("declaring the bare queryable"))?;
    std::thread::sleep(Duration::from_millis(200));
    let payload = vec![0xa5u8; request_bytes];
    let mut rtt = Vec::with_capacity(n);
    for k in 0..n + 5 {
        let t = Instant::now();
        let replies = client
            .get(key)
            .payload(payload.clone())
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(TIMEOUT)
            .wait()
            .map_err(ZenohError::doing("sending the bare query"))?;
        let r = replies
            .recv()
            .map_err(ZenohError::doing("receiving the bare reply"))?;
        let elapsed = t.elapsed().as_nanos() as u64;
        if r.result().is_ok() && k >= 5 {
            rtt.push(elapsed);
        }
    }
    q.undeclare()
        .wait()
        .map_err(ZenohError::doing("undeclaring the bare queryable"))?;
    rtt.sort_unstable();
    Ok(Row {
        scenario: "bare zenoh query/reply".into(),
        model: "-".into(),
        robots: 1,
        requests: rtt.len(),
        errors: n - rtt.len(),
        requests_per_s: rtt.len() as f64 / (rtt.iter().sum::<u64>() as f64 / 1e9).max(1e-9),
        rtt_p50_ms: ms_at(&rtt, 0.5),
        rtt_p99_ms: ms_at(&rtt, 0.99),
        service_p50_ms: 0.0,
        transport_p50_ms: ms_at(&rtt, 0.5),
        transport_p99_ms: ms_at(&rtt, 0.99),
        queue_p50_ms: 0.0,
        preprocess_p50_ms: 0.0,
        image_p50_ms: 0.0,
        sample_p50_ms: 0.0,
        mean_batch: 1.0,
        request_bytes,
        reply_bytes,
    })
}

fn header() -> String {
    format!(
        "{:<24} {:<16} {:>6} {:>5} {:>4} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8} {:>6} {:>8} {:>7}",
        "scenario", "model", "robots", "reqs", "err", "req/s", "rtt p50", "rtt p99", "svc p50", "xport p50", "xport p99",
        "queue", "preproc", "image", "sample", "batch", "req B", "reply B"
    )
}

fn format_row(r: &Row) -> String {
    format!(
        "{:<24} {:<16} {:>6} {:>5} {:>4} {:>8.2} {:>9.2} {:>9.2} {:>9.2} {:>9.3} {:>9.3} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>6.2} {:>8} {:>7}",
        r.scenario,
        r.model,
        r.robots,
        r.requests,
        r.errors,
        r.requests_per_s,
        r.rtt_p50_ms,
        r.rtt_p99_ms,
        r.service_p50_ms,
        r.transport_p50_ms,
        r.transport_p99_ms,
        r.queue_p50_ms,
        r.preprocess_p50_ms,
        r.image_p50_ms,
        r.sample_p50_ms,
        r.mean_batch,
        r.request_bytes,
        r.reply_bytes
    )
}
