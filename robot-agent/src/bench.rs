//! `robot-agent bench`: how long the simulator takes to render and encode three cameras, and how
//! steady the control loop's ticks are while the whole agent runs (three 640x480 JPEG cameras
//! published over a real Zenoh session to a second session, chunks requested from and answered
//! by a responder in that second session), quiet and under a flood of malformed controls and
//! instructions and valid instructions from the second session (the rows to compare: the
//! flood must not move the tick jitter).

use crate::agent::{Agent, AgentError};
use crate::config::AgentConfig;
use crate::sim::bench::{render_three, BenchError, Stats};
use crate::sim::{tasks::Task, SimConfig};
use schemas::codec;
use schemas::embodiment::Embodiment;
use schemas::keys;
use schemas::messages::{
    ActionChunk, Control, HeaderSource, InferenceRequest, Instruction, StageTimings,
};
use schemas::transport::{free_local_port, TransportError, ZenohError, ZenohSettings};
use serde_json::json;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

/// Benchmark options.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Frames rendered per camera in the render benchmark.
    pub frames: usize,
    /// Seconds the agent runs at each loop rate.
    pub seconds: f64,
    /// Loop rates to measure.
    pub rates: Vec<f64>,
    pub width: u32,
    pub height: u32,
    pub camera_hz: f64,
    /// The control thread's SCHED_FIFO priority (0 = normal scheduling).
    pub realtime_priority: i32,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            realtime_priority: 10,
            frames: 100,
            seconds: 10.0,
            rates: vec![25.0, 50.0],
            width: 640,
            height: 480,
            camera_hz: 25.0,
        }
    }
}

/// A benchmark that could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchRunError {
    #[error("render benchmark: {0}")]
    Render(#[from] BenchError),
    #[error("agent: {0}")]
    Agent(#[from] AgentError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Key(#[from] keys::KeyError),
    #[error("embodiment: {0}")]
    Embodiment(String),
    #[error("no free loopback port: {0}")]
    Port(std::io::Error),
}

/// One printed row: a label and named values.
#[derive(Debug, Clone)]
pub struct Row {
    pub bench: &'static str,
    pub label: String,
    pub values: Vec<(&'static str, f64)>,
}

impl Row {
    /// The value named `name`, if the row has one.
    pub fn value(&self, name: &str) -> Option<f64> {
        self.values
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, v)| v)
    }

    pub fn to_json(&self) -> serde_json::Value {
        let mut map = serde_json::Map::new();
        map.insert("bench".into(), json!(self.bench));
        map.insert("label".into(), json!(self.label));
        for (k, v) in &self.values {
            map.insert((*k).into(), json!(v));
        }
        serde_json::Value::Object(map)
    }
}

/// Runs every benchmark, calling `emit` with each row as soon as it is measured.
pub fn run(opts: &BenchOptions, mut emit: impl FnMut(&Row)) -> Result<(), BenchRunError> {
    let embodiment = Embodiment::builtin("agilex_aloha")
        .map_err(|e| BenchRunError::Embodiment(e.to_string()))?;
    let sim = SimConfig {
        task: Task::LiftRedLeft,
        seed: 1,
        width: opts.width,
        height: opts.height,
        ..SimConfig::default()
    };
    let r = render_three(&embodiment, sim, opts.frames)?;
    let ms = |s: &Stats| {
        [
            ("p50_ms", s.p50_ms),
            ("p99_ms", s.p99_ms),
            ("max_ms", s.max_ms),
        ]
    };
    for c in &r.cameras {
        for (stage, stats) in [("render", &c.render), ("encode", &c.encode)] {
            let mut values = vec![("frames", r.frames as f64)];
            values.extend(ms(stats));
            values.push(("jpeg_kib", c.mean_jpeg_bytes as f64 / 1024.0));
            emit(&Row {
                bench: "sim_camera",
                label: format!("{} {stage} {}x{}", c.camera, r.width, r.height),
                values,
            });
        }
    }
    let mut values = vec![("frames", r.frames as f64)];
    values.extend(ms(&r.all_cameras));
    values.push(("budget_ms", 1e3 / embodiment.control_hz));
    emit(&Row {
        bench: "sim_camera",
        label: format!("all 3 render+encode {}x{}", r.width, r.height),
        values,
    });
    for &rate in &opts.rates {
        let mut quiet = loop_jitter(opts, rate, false)?;
        let mut flood = loop_jitter(opts, rate, true)?;
        // Each row against the quiet row of the same run (the table's columns are the first
        // row's, so the quiet row carries its own 1.0).
        let p99 = |r: &Row| r.value("jitter_p99_us").unwrap_or(f64::NAN);
        let ratio = p99(&flood) / p99(&quiet);
        quiet.values.push(("p99_vs_quiet", 1.0));
        flood.values.push(("p99_vs_quiet", ratio));
        emit(&quiet);
        emit(&flood);
    }
    Ok(())
}

/// Runs the agent at `rate` Hz for `opts.seconds` and reports its tick lateness; with `flood`,
/// while the far session floods the agent's control and instruction keys.
fn loop_jitter(opts: &BenchOptions, rate: f64, flood: bool) -> Result<Row, BenchRunError> {
    let port = free_local_port().map_err(BenchRunError::Port)?;
    let robot_id = format!("bench_{}", rate as u32);
    let toml = format!(
        r#"robot_id = "{robot_id}"
autostart = true
[backend]
kind = "sim"
task = "lift_red_left"
seed = 1
width = {w}
height = {h}
[control]
rate_hz = {rate}
realtime_priority = {rt}
[cameras]
rate_hz = {cam}
[requester]
service = "bench"
"#,
        w = opts.width,
        h = opts.height,
        cam = opts.camera_hz,
        rt = opts.realtime_priority,
    );
    let mut config = AgentConfig::from_toml(&toml, Path::new("<bench>"))
        .map_err(|e| BenchRunError::Agent(AgentError::Config(e)))?;
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);

    // The far side: a second session that receives everything and answers inference requests.
    let far = zenoh::open(ZenohSettings::loopback(None, &[port]).to_config()?)
        .wait()
        .map_err(ZenohError::doing("opening the far session"))?;
    let embodiment = Embodiment::builtin("agilex_aloha")
        .map_err(|e| BenchRunError::Embodiment(e.to_string()))?;
    let frames = Arc::new(AtomicU64::new(0));
    // Held until the run ends: one subscriber per camera key, counting frames.
    let mut camera_subscribers = Vec::new();
    for camera in &embodiment.cameras {
        let f = frames.clone();
        camera_subscribers.push(
            far.declare_subscriber(keys::camera(&robot_id, camera)?)
                .callback(move |_| {
                    f.fetch_add(1, Ordering::Relaxed);
                })
                .wait()
                .map_err(ZenohError::doing(format!("subscribing to camera {camera}")))?,
        );
    }
    let _responder = declare_hold_responder(&far, "bench", embodiment)
        .map_err(ZenohError::doing("declaring the hold responder"))?;

    let agent = Agent::start(config)?;
    let stop_flood = Arc::new(AtomicBool::new(false));
    let flooded = Arc::new(AtomicU64::new(0));
    let flooder = if flood {
        let (session, stop, sent) = (far.clone(), stop_flood.clone(), flooded.clone());
        let (control, instruction) = (keys::control(&robot_id)?, keys::instruction(&robot_id)?);
        Some(std::thread::spawn(move || {
            flood_agent(&session, &control, &instruction, &stop, &sent)
        }))
    } else {
        None
    };
    std::thread::sleep(Duration::from_secs_f64(opts.seconds));
    stop_flood.store(true, Ordering::Relaxed);
    if let Some(f) = flooder {
        let _ = f.join();
    }
    let report = agent.loop_report();
    // The priority the control thread actually got (0 when it was refused).
    let realtime = if agent.counter("control_realtime_failed") == 0 {
        opts.realtime_priority
    } else {
        0
    };
    let status = agent.status();
    let dropped: u64 = agent
        .counters()
        .iter()
        .filter(|c| c.name.starts_with("publish_dropped."))
        .map(|c| c.value)
        .sum();
    agent.stop();
    let _ = far.close().wait();
    let l = &report.lateness;
    Ok(Row {
        bench: "control_loop",
        label: format!(
            "{rate} Hz, 3 cams {}x{} @ {} Hz, {}, {}",
            opts.width,
            opts.height,
            opts.camera_hz,
            if realtime > 0 {
                format!("SCHED_FIFO {realtime}")
            } else {
                "normal sched".into()
            },
            if flood { "flood" } else { "quiet" }
        ),
        values: vec![
            ("ticks", report.ticks as f64),
            ("jitter_p50_us", l.quantile_us(0.5)),
            ("jitter_p99_us", l.quantile_us(0.99)),
            ("jitter_max_us", l.max_us()),
            ("work_p99_us", report.work_us.quantile_us(0.99)),
            ("overruns", report.overruns as f64),
            ("frames_received", frames.load(Ordering::Relaxed) as f64),
            ("chunks_accepted", status.chunks_accepted as f64),
            ("starved_ticks", status.starved_ticks as f64),
            ("publish_dropped", dropped as f64),
            ("flood_msgs", flooded.load(Ordering::Relaxed) as f64),
        ],
    })
}

/// Every millisecond until `stop`: garbage on the control key, a Control under the wrong
/// encoding, and a valid, fresh Instruction with a new id (the agent takes or drops each, and
/// counts it); `sent` counts the messages.
fn flood_agent(
    session: &zenoh::Session,
    control: &str,
    instruction: &str,
    stop: &AtomicBool,
    sent: &AtomicU64,
) {
    let headers = HeaderSource::new("");
    let wrong_encoding = codec::encode(&Control {
        header: Some(headers.next()),
        command: 1,
    });
    let mut id = 1_000_000u64;
    while !stop.load(Ordering::Relaxed) {
        id += 1;
        let valid = Instruction {
            header: Some(headers.next()),
            instruction_id: id,
            text: format!("flood instruction {id}"),
        };
        let puts = [
            (control, vec![0xffu8; 48], codec::encoding::<Control>()),
            (
                control,
                wrong_encoding.clone(),
                codec::encoding::<Instruction>(),
            ),
            (
                instruction,
                codec::encode(&valid),
                codec::encoding::<Instruction>(),
            ),
        ];
        for (key, bytes, encoding) in puts {
            if session.put(key, bytes).encoding(encoding).wait().is_ok() {
                sent.fetch_add(1, Ordering::Relaxed);
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A policy stand-in for benchmarks and demos without a model: answers every request on
/// `rdt/policy/<service>/infer` with a 64-step chunk that holds the requested state.
pub fn declare_hold_responder(
    session: &zenoh::Session,
    service: &str,
    embodiment: Embodiment,
) -> Result<zenoh::query::Queryable<()>, zenoh::Error> {
    let key = keys::policy_infer(service)?;
    let service = service.to_string();
    let headers = HeaderSource::new("");
    session
        .declare_queryable(key)
        .callback(move |query| {
            let Some(payload) = query.payload() else {
                return;
            };
            let Some(encoding) = query.encoding() else {
                return;
            };
            let Ok(req) = codec::decode::<InferenceRequest>(&payload.to_bytes(), encoding) else {
                return;
            };
            const STEPS: usize = 64;
            let row: Vec<f32> = embodiment
                .joints
                .iter()
                .zip(&req.state)
                .map(|(j, &s)| j.state_to_command(s))
                .collect();
            let chunk = ActionChunk {
                header: Some(headers.next()),
                request_id: req.request_id,
                model_id: "hold".into(),
                service_id: service.clone(),
                trained: false,
                steps: STEPS as u32,
                dims: row.len() as u32,
                values: row
                    .iter()
                    .copied()
                    .cycle()
                    .take(STEPS * row.len())
                    .collect(),
                state_stamp_ns: req.state_stamp_ns,
                control_hz: req.control_hz,
                instruction_id: req.instruction_id,
                episode_id: req.episode_id,
                timings: Some(StageTimings::default()),
                batch_size: 1,
                ..Default::default()
            };
            let _ = query
                .reply(query.key_expr().clone(), codec::encode(&chunk))
                .encoding(codec::encoding::<ActionChunk>())
                .wait();
        })
        .wait()
}

/// Prints rows as an aligned table, one block per benchmark.
pub fn print_table(rows: &[Row]) {
    let mut i = 0;
    while i < rows.len() {
        let bench = rows[i].bench;
        let block: Vec<&Row> = rows[i..].iter().take_while(|r| r.bench == bench).collect();
        i += block.len();
        let label_w = block
            .iter()
            .map(|r| r.label.len())
            .max()
            .unwrap_or(0)
            .max(bench.len())
            + 2;
        let widths: Vec<usize> = block[0]
            .values
            .iter()
            .map(|(k, _)| k.len().max(8) + 2)
            .collect();
        println!();
        let mut line = format!("{bench:<label_w$}");
        for ((k, _), w) in block[0].values.iter().zip(&widths) {
            line.push_str(&format!("{k:>w$}"));
        }
        println!("{line}");
        for row in block {
            let mut line = format!("{:<label_w$}", row.label);
            for ((_, v), w) in row.values.iter().zip(&widths) {
                let cell = if v.fract() == 0.0 {
                    format!("{v}")
                } else {
                    format!("{v:.3}")
                };
                line.push_str(&format!("{cell:>w$}"));
            }
            println!("{line}");
        }
    }
}
