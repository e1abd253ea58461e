//! `operator-console bench-record`: recorder throughput under a bimanual robot's load (three
//! 640x480 JPEG cameras at 30 Hz and joint state at 50 Hz) and multiples of it.
//!
//! Two paths per load: `disk` feeds the recorder directly (classification, queue, zstd, file),
//! `zenoh` publishes from a second session over loopback TCP into a subscribed recorder, which
//! is what a live session costs. Publishers block rather than drop, so every message lost is
//! the recorder's (`dropped`) or the transport's (`lost`). CPU is the disk thread's own time
//! and the whole process's (publisher included), as a share of one core.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use schemas::codec;
use schemas::keys;
use schemas::messages::{HeaderSource, JointState};
use schemas::transport::{free_local_port, ZenohError, ZenohSettings};
use serde::Serialize;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::record::{RecordError, RecordOptions, Recorder, RecorderHandle};
use crate::zenoh_config::{self, ZenohConfigError};

/// A benchmark that could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error(transparent)]
    Session(#[from] ZenohConfigError),
    #[error(transparent)]
    Zenoh(#[from] ZenohError),
    #[error("finding a free loopback port: {0}")]
    Port(std::io::Error),
    #[error("bench folder {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("encoding the synthetic camera frame: {0}")]
    Jpeg(String),
}

/// What to measure.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Seconds per row.
    pub seconds: f64,
    /// Load multipliers of the base load.
    pub loads: Vec<u32>,
    /// Folder for the recordings (deleted after each row unless `keep`).
    pub dir: PathBuf,
    pub keep: bool,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            seconds: 5.0,
            loads: vec![1, 10],
            dir: std::env::temp_dir(),
            keep: false,
        }
    }
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub path: &'static str,
    pub load: u32,
    pub seconds: f64,
    pub offered: u64,
    pub recorded: u64,
    pub dropped: u64,
    /// Offered but never handed to the recorder (transport).
    pub lost: u64,
    pub msgs_per_s: f64,
    pub mb_per_s: f64,
    /// Disk thread CPU as a percentage of one core.
    pub writer_cpu_pct: f64,
    /// Whole process CPU (publisher, zenoh, recorder) as a percentage of one core.
    pub process_cpu_pct: f64,
    pub file_mb: f64,
    pub chunks: u64,
}

/// The cameras of an ALOHA-style robot.
pub const CAMERAS: [&str; 3] = ["exterior", "left_wrist", "right_wrist"];
/// Base rates: cameras and joint state.
pub const CAMERA_HZ: f64 = 30.0;
pub const STATE_HZ: f64 = 50.0;
const ROBOT: &str = "bench";
const VARIANTS: usize = 6;

/// A camera-like 640x480 JPEG (gradients, shapes, sensor noise) of roughly 60-150 KB.
/// `seed` varies the scene so no two frames are byte-identical.
pub fn synthetic_jpeg(width: u16, height: u16, seed: u64) -> Result<Vec<u8>, BenchError> {
    let (w, h) = (width as usize, height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut noise = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) % 33) as i32 - 16
    };
    let cx = (seed as usize * 97) % w;
    let cy = (seed as usize * 61) % h;
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as i32 - cx as i32, y as i32 - cy as i32);
            let disc = dx * dx + dy * dy < 90 * 90;
            let stripe = ((x / 24 + y / 40) % 2) as i32 * 30;
            let base = [
                (x * 255 / w) as i32 + stripe,
                (y * 255 / h) as i32,
                if disc { 220 } else { 90 + stripe },
            ];
            let i = (y * w + x) * 3;
            for c in 0..3 {
                rgb[i + c] = (base[c] + noise()).clamp(0, 255) as u8;
            }
        }
    }
    let mut out = Vec::new();
    let mut enc = jpeg_encoder::Encoder::new(&mut out, 85);
    enc.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
    enc.encode(&rgb, width, height, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| BenchError::Jpeg(e.to_string()))?;
    Ok(out)
}

/// A camera frame message as an agent publishes it.
pub fn camera_frame(
    jpeg: Vec<u8>,
    camera: &str,
    stamp_ns: u64,
) -> foxglove::messages::CompressedImage {
    foxglove::messages::CompressedImage {
        timestamp: Some(foxglove::messages::Timestamp::new(
            (stamp_ns / 1_000_000_000) as u32,
            (stamp_ns % 1_000_000_000) as u32,
        )),
        frame_id: camera.to_string(),
        data: jpeg.into(),
        format: "jpeg".into(),
    }
}

/// Everything the generator sends, built once.
struct Load {
    frames: Vec<Vec<Vec<u8>>>,
    camera_keys: Vec<String>,
    state_key: String,
}

/// One message due at a time.
struct Due {
    at: Instant,
    period: Duration,
    stream: usize,
    n: u64,
}

/// Sends the load at `multiplier` for `seconds`, calling `send(key, payload, attachment)`.
fn generate(
    load: &Load,
    multiplier: u32,
    seconds: f64,
    mut send: impl FnMut(&str, &[u8], Option<&[u8]>) -> Result<(), BenchError>,
) -> Result<u64, BenchError> {
    let start = Instant::now();
    let end = start + Duration::from_secs_f64(seconds);
    let m = f64::from(multiplier.max(1));
    let mut streams: Vec<Due> = (0..=CAMERAS.len())
        .map(|stream| {
            let hz = if stream < CAMERAS.len() {
                CAMERA_HZ
            } else {
                STATE_HZ
            } * m;
            Due {
                at: start,
                period: Duration::from_secs_f64(1.0 / hz),
                stream,
                n: 0,
            }
        })
        .collect();
    let headers: Vec<HeaderSource> = (0..=CAMERAS.len())
        .map(|_| HeaderSource::new(ROBOT))
        .collect();
    let names: Vec<String> = (0..14).map(|j| format!("joint_{j}")).collect();
    let mut sent = 0u64;
    loop {
        let next = streams
            .iter_mut()
            .min_by_key(|d| d.at)
            .expect("there is always a stream");
        if next.at >= end {
            break;
        }
        let now = Instant::now();
        if next.at > now {
            std::thread::sleep(next.at - now);
        }
        let header = headers[next.stream].next();
        if next.stream < CAMERAS.len() {
            let variants = &load.frames[next.stream];
            let jpeg = variants[next.n as usize % variants.len()].clone();
            let frame = camera_frame(jpeg, CAMERAS[next.stream], header.stamp_ns);
            let bytes = prost::Message::encode_to_vec(&frame);
            let attachment = codec::frame_attachment(&header);
            send(&load.camera_keys[next.stream], &bytes, Some(&attachment))?;
        } else {
            let t = header.stamp_ns as f64 * 1e-9;
            let state = JointState {
                header: Some(header),
                names: names.clone(),
                position: (0..14).map(|j| (t + j as f64).sin() as f32).collect(),
                velocity: (0..14).map(|j| (t + j as f64).cos() as f32).collect(),
            };
            send(&load.state_key, &codec::encode(&state), None)?;
        }
        sent += 1;
        next.n += 1;
        next.at += next.period;
    }
    Ok(sent)
}

fn process_cpu_time() -> Duration {
    // SAFETY: getrusage fills the struct it is given.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
        return Duration::ZERO;
    }
    let tv = |t: libc::timeval| Duration::new(t.tv_sec as u64, t.tv_usec as u32 * 1000);
    tv(usage.ru_utime) + tv(usage.ru_stime)
}

/// One row being measured: wall time and process CPU from its start.
struct Measurement {
    path: &'static str,
    load: u32,
    started: Instant,
    cpu0: Duration,
}

impl Measurement {
    fn start(path: &'static str, load: u32) -> Self {
        Measurement {
            path,
            load,
            started: Instant::now(),
            cpu0: process_cpu_time(),
        }
    }

    /// Stops the recorder (its queue drained, the file closed) and takes the numbers.
    fn finish(self, offered: u64, recorder: RecorderHandle) -> Result<BenchRow, BenchError> {
        let summary = recorder.stop()?;
        let seconds = self.started.elapsed().as_secs_f64();
        let cpu = (process_cpu_time() - self.cpu0).as_secs_f64();
        let s = summary.stats;
        Ok(BenchRow {
            path: self.path,
            load: self.load,
            seconds,
            offered,
            recorded: s.messages,
            dropped: s.dropped,
            lost: offered.saturating_sub(s.received),
            msgs_per_s: s.messages as f64 / seconds,
            mb_per_s: s.bytes as f64 / 1e6 / seconds,
            writer_cpu_pct: s.writer_cpu_s / seconds * 100.0,
            process_cpu_pct: cpu / seconds * 100.0,
            file_mb: s.bytes as f64 / 1e6,
            chunks: summary.written.chunks,
        })
    }
}

/// Runs every row and returns the table.
pub fn run(
    options: &BenchOptions,
    mut on_row: impl FnMut(&BenchRow),
) -> Result<Vec<BenchRow>, BenchError> {
    let mut frames = Vec::new();
    for (c, _) in CAMERAS.iter().enumerate() {
        let mut v = Vec::new();
        for k in 0..VARIANTS {
            v.push(synthetic_jpeg(640, 480, (c * VARIANTS + k) as u64 + 1)?);
        }
        frames.push(v);
    }
    let load = Load {
        frames,
        camera_keys: CAMERAS
            .iter()
            .map(|c| keys::camera(ROBOT, c).expect("valid constant ids"))
            .collect(),
        state_key: keys::joint_state(ROBOT).expect("valid constant id"),
    };
    std::fs::create_dir_all(&options.dir).map_err(|source| BenchError::Io {
        path: options.dir.clone(),
        source,
    })?;
    let mut rows = Vec::new();
    for &multiplier in &options.loads {
        // Disk path: the recorder fed directly.
        let file = options.dir.join(format!(
            "bench-record-{}-disk-{multiplier}x.mcap",
            std::process::id()
        ));
        let _ = std::fs::remove_file(&file);
        let recorder = Recorder::start_detached(RecordOptions::new(ROBOT, &file))?;
        let measurement = Measurement::start("disk", multiplier);
        let offered = generate(&load, multiplier, options.seconds, |key, payload, att| {
            // A full queue is counted by the recorder; the generator goes on.
            let _ = recorder.record_sent(key, payload, att);
            Ok(())
        })?;
        let row = measurement.finish(offered, recorder)?;
        if !options.keep {
            let _ = std::fs::remove_file(&file);
        }
        on_row(&row);
        rows.push(row);

        // Zenoh path: a publisher session and a recording session on loopback.
        let file = options.dir.join(format!(
            "bench-record-{}-zenoh-{multiplier}x.mcap",
            std::process::id()
        ));
        let _ = std::fs::remove_file(&file);
        let port = free_local_port().map_err(BenchError::Port)?;
        let publisher_session = zenoh_config::open(&ZenohSettings::loopback(Some(port), &[]))?;
        let recorder_session = zenoh_config::open(&ZenohSettings::loopback(None, &[port]))?;
        let recorder = Recorder::start(&recorder_session, RecordOptions::new(ROBOT, &file))?;
        let mut publishers = std::collections::HashMap::new();
        for key in load.camera_keys.iter().chain([&load.state_key]) {
            let encoding = crate::record::ingest::expected_encoding(
                keys::Key::parse(key)
                    .ok()
                    .and_then(|k| k.message_type())
                    .unwrap_or_default(),
            );
            let p = publisher_session
                .declare_publisher(key.clone())
                .encoding(encoding)
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(ZenohError::doing(format!("declaring a publisher on {key}")))?;
            publishers.insert(key.clone(), p);
        }
        // Wait until the recorder's subscription reaches the publisher.
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            let matched = publishers.values().all(|p| {
                p.matching_status()
                    .wait()
                    .map(|s| s.matching())
                    .unwrap_or(false)
            });
            if matched {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let measurement = Measurement::start("zenoh", multiplier);
        let offered = generate(&load, multiplier, options.seconds, |key, payload, att| {
            let p = &publishers[key];
            let mut put = p.put(payload.to_vec());
            if let Some(a) = att {
                put = put.attachment(a.to_vec());
            }
            put.wait().map_err(|source| {
                BenchError::from(ZenohError {
                    what: format!("publishing on {key}"),
                    source,
                })
            })
        })?;
        // Let the last samples cross the loopback before stopping (the transport does not
        // drop: the publishers block), giving up after a second.
        let deadline = Instant::now() + Duration::from_secs(1);
        while recorder.stats().received < offered && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        let row = measurement.finish(offered, recorder)?;
        if !options.keep {
            let _ = std::fs::remove_file(&file);
        }
        drop(publishers);
        let _ = publisher_session.close().wait();
        let _ = recorder_session.close().wait();
        on_row(&row);
        rows.push(row);
    }
    Ok(rows)
}

/// The table's header line.
pub fn table_header() -> String {
    format!(
        "{:<6} {:>5} {:>6} {:>8} {:>8} {:>8} {:>7} {:>6} {:>8} {:>9} {:>8} {:>7}",
        "path",
        "load",
        "secs",
        "offered",
        "msgs/s",
        "MB/s",
        "dropped",
        "lost",
        "writer%",
        "process%",
        "file MB",
        "chunks"
    )
}

impl std::fmt::Display for BenchRow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<6} {:>4}x {:>6.1} {:>8} {:>8.0} {:>8.1} {:>7} {:>6} {:>8.1} {:>9.1} {:>8.1} {:>7}",
            self.path,
            self.load,
            self.seconds,
            self.offered,
            self.msgs_per_s,
            self.mb_per_s,
            self.dropped,
            self.lost,
            self.writer_cpu_pct,
            self.process_cpu_pct,
            self.file_mb,
            self.chunks
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_frames_are_camera_sized_jpegs() {
        let a = synthetic_jpeg(640, 480, 1).unwrap();
        let b = synthetic_jpeg(640, 480, 2).unwrap();
        assert_eq!(&a[..2], &[0xFF, 0xD8], "JPEG SOI marker");
        assert!((60_000..=150_000).contains(&a.len()), "{} bytes", a.len());
        assert_ne!(a, b);
    }
}
