//! Shared set-up for the agent's tests: the embodiment, message fixtures and the simulator.
//! Each test file uses part of it.

#![allow(dead_code)]

use robot_agent::robot::{CameraFrame, Robot};
use robot_agent::sim::{tasks::Task, Expert, SimClock, SimConfig, SimRobot};
use schemas::codec;
use schemas::embodiment::Embodiment;
use schemas::keys;
use schemas::messages::{ActionChunk, HeaderSource, InferenceRequest};
use std::time::Duration;
use zenoh::Wait;

/// The AgileX embodiment's control rate.
pub const HZ: f64 = 25.0;
/// One control period of the AgileX embodiment (25 Hz).
pub const TICK: Duration = Duration::from_millis(40);
/// Where reproducible clocks start (Nov 2023, nanoseconds since the UNIX epoch).
pub const T0: u64 = 1_700_000_000_000_000_000;

pub fn aloha() -> Embodiment {
    Embodiment::builtin("agilex_aloha").expect("built-in embodiment")
}

/// A 25 Hz chunk for the AgileX arms (14 joints), observed at `stamp`, whose step k is `f(k)`
/// on every joint.
pub fn chunk(request_id: u64, stamp: u64, steps: usize, f: impl Fn(usize) -> f32) -> ActionChunk {
    ActionChunk {
        request_id,
        steps: steps as u32,
        dims: 14,
        values: (0..steps)
            .flat_map(|k| std::iter::repeat_n(f(k), 14))
            .collect(),
        state_stamp_ns: stamp,
        control_hz: HZ as f32,
        ..Default::default()
    }
}

/// A simulator with reproducible stamps at the given resolution.
pub fn sim_sized(task: Task, seed: u64, width: u32, height: u32) -> SimRobot {
    let config = SimConfig {
        task,
        seed,
        width,
        height,
        clock: SimClock::Simulated { start_ns: T0 },
        ..SimConfig::default()
    };
    SimRobot::new(aloha(), config).expect("sim config is valid")
}

pub fn sim(task: Task, seed: u64) -> SimRobot {
    sim_sized(task, seed, 640, 480)
}

/// Runs the task's expert for `ticks` control ticks (or until success when `stop_on_success`),
/// returning the tick at which the task first succeeded.
pub fn run_expert(sim: &SimRobot, ticks: usize, stop_on_success: bool) -> (Option<usize>, Expert) {
    let mut expert = Expert::new(sim.task(), sim.embodiment());
    let mut first_success = None;
    for t in 0..ticks {
        let command = sim.with_world(|w| expert.next_command(w));
        sim.command(&command)
            .expect("expert commands are well formed");
        sim.advance(TICK);
        if first_success.is_none() && sim.success() {
            first_success = Some(t + 1);
            if stop_on_success {
                break;
            }
        }
    }
    (first_success, expert)
}

/// Decodes a frame with a real JPEG decoder: (RGB8 pixels, width, height).
pub fn decode(frame: &CameraFrame) -> (Vec<u8>, usize, usize) {
    let mut decoder = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(&frame.jpeg));
    let pixels = decoder.decode().expect("frame is a valid JPEG");
    let info = decoder.info().expect("decoded JPEG has headers");
    (pixels, info.width as usize, info.height as usize)
}

/// Mean colour of the (2r+1)^2 pixels around (x, y).
pub fn mean_rgb(pixels: &[u8], width: usize, x: usize, y: usize, r: usize) -> [f32; 3] {
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for yy in y.saturating_sub(r)..=y + r {
        for xx in x.saturating_sub(r)..=x + r {
            let i = (yy * width + xx) * 3;
            if i + 2 < pixels.len() {
                for c in 0..3 {
                    sum[c] += pixels[i + c] as f32;
                }
                n += 1.0;
            }
        }
    }
    sum.map(|s| s / n)
}

/// A policy on `session` as service `service` that answers every request with 64 steps of the
/// embodiment's home pose (command units), for the observation the request carried, starting
/// after the request's committed prefix (real-time chunking).
pub fn hold_policy(
    session: &zenoh::Session,
    service: &str,
    embodiment: &Embodiment,
) -> zenoh::query::Queryable<()> {
    let home: Vec<f32> = embodiment
        .joints
        .iter()
        .map(|j| j.state_to_command(j.home))
        .collect();
    let dims = home.len() as u32;
    let headers = HeaderSource::new("");
    let service_id = service.to_string();
    session
        .declare_queryable(keys::policy_infer(service).unwrap())
        .callback(move |query| {
            let bytes = query.payload().unwrap().to_bytes().into_owned();
            let req: InferenceRequest = codec::decode(&bytes, query.encoding().unwrap()).unwrap();
            let chunk = ActionChunk {
                header: Some(headers.next()),
                request_id: req.request_id,
                model_id: "hold".into(),
                service_id: service_id.clone(),
                steps: 64,
                dims,
                values: (0..64).flat_map(|_| home.iter().copied()).collect(),
                state_stamp_ns: req.state_stamp_ns,
                control_hz: req.control_hz,
                instruction_id: req.instruction_id,
                episode_id: req.episode_id,
                // An rtc request's reply starts after the committed prefix, as the service's.
                first_tick: req.committed_steps,
                ..Default::default()
            };
            let _ = query
                .reply(query.key_expr().clone(), codec::encode(&chunk))
                .encoding(codec::encoding::<ActionChunk>())
                .wait();
        })
        .wait()
        .unwrap()
}

/// Waits (at most 10 s) until `agent` has accepted `n` chunks.
pub fn wait_for_chunks(agent: &robot_agent::AgentHandle, n: u64) {
    let started = std::time::Instant::now();
    while agent.status().chunks_accepted < n {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "no chunks accepted: {:?}",
            agent.counters()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}
