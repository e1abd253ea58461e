//! Timing of the simulator's cameras: render and JPEG-encode all three, frame after frame, while
//! the scripted expert moves the arms. `robot-agent bench` prints what this returns.

use super::{Expert, SimConfig, SimError, SimRobot};
use crate::robot::{Robot, RobotError};
use schemas::embodiment::Embodiment;
use schemas::stats::nearest_rank;
use std::time::Duration;

/// Summary of a set of durations, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Stats {
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl Stats {
    /// Nearest-rank percentiles; zeros for an empty set.
    pub fn of(samples: &[Duration]) -> Self {
        let mut ms: Vec<f64> = samples.iter().map(|d| d.as_secs_f64() * 1e3).collect();
        ms.sort_by(f64::total_cmp);
        let (Some(p50_ms), Some(p99_ms), Some(&max_ms)) =
            (nearest_rank(&ms, 0.50), nearest_rank(&ms, 0.99), ms.last())
        else {
            return Self::default();
        };
        Self {
            mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
            p50_ms,
            p99_ms,
            max_ms,
        }
    }
}

/// One camera's timings.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraBench {
    pub camera: String,
    pub render: Stats,
    pub encode: Stats,
    pub mean_jpeg_bytes: usize,
}

/// What [`render_three`] measured.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderBench {
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    pub cameras: Vec<CameraBench>,
    /// Rendering and encoding all cameras of one tick, one after another on one thread.
    pub all_cameras: Stats,
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Robot(#[from] RobotError),
}

/// Renders and encodes every camera `frames` times on the calling thread, stepping the sim one
/// control tick between frames with the task's expert driving.
pub fn render_three(
    embodiment: &Embodiment,
    config: SimConfig,
    frames: usize,
) -> Result<RenderBench, BenchError> {
    let sim = SimRobot::new(embodiment.clone(), config)?;
    let mut expert = Expert::new(config.task, embodiment);
    let dt = Duration::from_secs_f64(1.0 / embodiment.control_hz);
    let names = embodiment.cameras.clone();
    let mut render = vec![Vec::with_capacity(frames); names.len()];
    let mut encode = vec![Vec::with_capacity(frames); names.len()];
    let mut bytes = vec![0usize; names.len()];
    let mut all = Vec::with_capacity(frames);
    for _ in 0..frames {
        let command = sim.with_world(|w| expert.next_command(w));
        sim.command(&command)?;
        sim.advance(dt);
        let mut tick = Duration::ZERO;
        for (i, name) in names.iter().enumerate() {
            let (frame, t) = sim.capture_timed(name)?;
            render[i].push(t.snapshot + t.render);
            encode[i].push(t.encode);
            bytes[i] += frame.jpeg.len();
            tick += t.snapshot + t.render + t.encode;
        }
        all.push(tick);
    }
    let cameras = names
        .into_iter()
        .enumerate()
        .map(|(i, camera)| CameraBench {
            camera,
            render: Stats::of(&render[i]),
            encode: Stats::of(&encode[i]),
            mean_jpeg_bytes: bytes[i] / frames.max(1),
        })
        .collect();
    Ok(RenderBench {
        width: config.width,
        height: config.height,
        frames,
        cameras,
        all_cameras: Stats::of(&all),
    })
}
