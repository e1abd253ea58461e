//! Camera threads: one per camera, capturing (render/expose + JPEG encode) from the robot at the
//! camera rate, publishing each frame as `foxglove.CompressedImage` with the protocol header as
//! the Zenoh attachment, and keeping the last two frames for inference requests.
//!
//! Capture and encoding happen here, never on the control thread. The threads lower their own
//! scheduling priority (`nice`) so that on a small machine the control thread wins the CPU.

use crate::priority::lower_thread_priority;
use crate::publish::EventSink;
use crate::robot::{CameraFrame, Robot};
use crate::stats::Counters;
use foxglove::messages::{CompressedImage, Timestamp};
use prost::bytes::Bytes;
use schemas::codec;
use schemas::messages::{EventKind, HeaderSource, Severity};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// A captured frame as kept for requests; the JPEG bytes are shared, not copied.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredFrame {
    pub stamp_ns: u64,
    pub width: u32,
    pub height: u32,
    pub jpeg: Bytes,
}

/// The newest two frames of every camera (RDT conditions on t-1 and t).
#[derive(Debug)]
pub struct FrameStore {
    cameras: Vec<String>,
    /// Per camera: `[older, newer]`.
    frames: Vec<Mutex<[Option<StoredFrame>; 2]>>,
}

impl FrameStore {
    pub fn new(cameras: &[String]) -> Self {
        FrameStore {
            cameras: cameras.to_vec(),
            frames: cameras.iter().map(|_| Mutex::new([None, None])).collect(),
        }
    }

    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// Records the newest frame of camera `index`.
    pub fn push(&self, index: usize, frame: StoredFrame) {
        if let Some(slot) = self.frames.get(index) {
            let mut pair = slot.lock().unwrap_or_else(|p| p.into_inner());
            pair[0] = pair[1].take();
            pair[1] = Some(frame);
        }
    }

    /// `[t-1, t]` of camera `index` (either may be missing).
    pub fn latest_two(&self, index: usize) -> [Option<StoredFrame>; 2] {
        self.frames.get(index).map_or([None, None], |slot| {
            slot.lock().unwrap_or_else(|p| p.into_inner()).clone()
        })
    }
}

/// Everything a camera thread needs.
pub struct CameraThread {
    pub index: usize,
    pub name: String,
    pub period: Duration,
    pub nice: i32,
    pub robot: Arc<dyn Robot>,
    pub frames: Arc<FrameStore>,
    pub counters: Arc<Counters>,
    pub events: Arc<EventSink>,
    pub stop: Arc<AtomicBool>,
    pub robot_id: String,
}

impl CameraThread {
    /// Declares the camera's publisher and starts capturing.
    pub fn spawn(self, session: &zenoh::Session) -> Result<JoinHandle<()>, zenoh::Error> {
        let key = schemas::keys::camera(&self.robot_id, &self.name)?;
        // Frames are the bulk of the traffic and only the newest matters: drop under congestion
        // rather than stall capture.
        let publisher = session
            .declare_publisher(key)
            .encoding(codec::encoding::<CompressedImage>())
            .congestion_control(CongestionControl::Drop)
            .wait()?;
        let thread = std::thread::Builder::new()
            .name(format!("camera-{}", self.name))
            .spawn(move || self.run(publisher));
        thread.map_err(|e| e.to_string().into())
    }

    fn run(self, publisher: zenoh::pubsub::Publisher<'static>) {
        if let Err(e) = lower_thread_priority(self.nice) {
            self.counters.incr("camera_nice_failed");
            tracing::warn!(camera = %self.name, "cannot lower camera thread priority: {e}");
        }
        let headers = HeaderSource::new(&self.robot_id);
        let start = Instant::now();
        let mut k: u32 = 0;
        while !self.stop.load(Ordering::Relaxed) {
            let due = start + self.period * k;
            let now = Instant::now();
            if due > now {
                // Sleep in short slices so stop is noticed quickly even at low camera rates.
                std::thread::sleep((due - now).min(Duration::from_millis(50)));
                continue;
            }
            match self.robot.capture(&self.name) {
                Ok(frame) => self.publish(&publisher, &headers, frame),
                Err(e) => {
                    self.counters.incr(&format!("camera_error.{}", self.name));
                    self.events.emit(
                        EventKind::BadMessage,
                        Severity::Error,
                        "camera_error",
                        "",
                        format!("camera {}: {e}", self.name),
                    );
                }
            }
            // Skip the slots a slow capture overran instead of bursting to catch up.
            let next = ((start.elapsed().as_secs_f64() / self.period.as_secs_f64()).floor() as u32
                + 1)
            .max(k + 1);
            if next > k + 1 {
                self.counters.add(
                    &format!("camera_overrun.{}", self.name),
                    u64::from(next - k - 1),
                );
            }
            k = next;
        }
    }

    fn publish(
        &self,
        publisher: &zenoh::pubsub::Publisher<'static>,
        headers: &HeaderSource,
        frame: CameraFrame,
    ) {
        let CameraFrame {
            jpeg,
            width,
            height,
            stamp_ns,
            ..
        } = frame;
        let jpeg = Bytes::from(jpeg);
        let stored = StoredFrame {
            stamp_ns,
            width,
            height,
            jpeg: jpeg.clone(),
        };
        self.frames.push(self.index, stored);
        let msg = CompressedImage {
            timestamp: Timestamp::new_checked(
                (stamp_ns / 1_000_000_000) as u32,
                (stamp_ns % 1_000_000_000) as u32,
            ),
            frame_id: self.name.clone(),
            data: jpeg,
            format: "jpeg".into(),
        };
        let header = headers.next();
        let put = publisher
            .put(codec::encode(&msg))
            .attachment(codec::frame_attachment(&header))
            .wait();
        match put {
            Ok(()) => self
                .counters
                .incr(&format!("frames_published.{}", self.name)),
            Err(_) => self
                .counters
                .incr(&format!("publish_error.cam.{}", self.name)),
        }
    }
}
