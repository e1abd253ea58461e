//! How often the control thread allocates while the whole agent runs a policy's chunks (issue
//! 12 item 7): a counting global allocator attributes each allocation to the thread that made
//! it, and the control thread is found by its name in `/proc/self/task`. The bound is a
//! regression guard on what is left (see `MAX_ALLOCATIONS_PER_CHUNK`); the count is printed.

mod common;

use robot_agent::robot::{CameraFrame, JointReading, Robot, RobotError};
use robot_agent::{Agent, AgentConfig};
use schemas::embodiment::Embodiment;
use schemas::transport::{free_local_port, ZenohSettings};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::Wait;

/// Counts allocations made by the thread whose tid is in `WATCHED`.
struct Counting;

static WATCHED: AtomicI64 = AtomicI64::new(0);
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Const-initialised and without a destructor: reading it never allocates.
    static TID: Cell<i64> = const { Cell::new(0) };
}

fn this_tid() -> i64 {
    TID.with(|t| {
        if t.get() == 0 {
            // SAFETY: gettid takes no arguments and touches no memory of ours.
            t.set(unsafe { libc::syscall(libc::SYS_gettid) });
        }
        t.get()
    })
}

// SAFETY: defers every call to the system allocator; counting touches only atomics.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if WATCHED.load(Ordering::Relaxed) == this_tid() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if WATCHED.load(Ordering::Relaxed) == this_tid() {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// What an accepted chunk may still allocate on the control thread: the agent's header on the
/// republished chunk, where the service's strings are shorter. Everything else (an ordinary
/// tick, a status tick) allocates nothing once its buffers are sized; before this round a
/// tick made 11 allocations. This fails if any of that comes back.
const MAX_ALLOCATIONS_PER_CHUNK: u64 = 4;

/// A robot that holds still and answers without allocating (what a good driver does), so that
/// what is counted is the agent's own work, not a simulator's physics.
struct StillRobot {
    embodiment: Embodiment,
    pose: Vec<f32>,
    commanded: Mutex<Vec<f32>>,
    jpeg: Vec<u8>,
}

impl Robot for StillRobot {
    fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }
    fn read_state(&self) -> Result<JointReading, RobotError> {
        let mut r = JointReading::default();
        self.read_state_into(&mut r)?;
        Ok(r)
    }
    fn read_state_into(&self, out: &mut JointReading) -> Result<(), RobotError> {
        out.positions.clear();
        out.positions.extend_from_slice(&self.pose);
        out.velocities.clear();
        out.velocities.resize(self.pose.len(), 0.0);
        out.stamp_ns = robot_agent::clock::now_ns();
        Ok(())
    }
    fn command(&self, targets: &[f32]) -> Result<(), RobotError> {
        let mut c = self.commanded.lock().unwrap();
        c.clear();
        c.extend_from_slice(targets);
        Ok(())
    }
    fn capture(&self, camera: &str) -> Result<CameraFrame, RobotError> {
        Ok(CameraFrame {
            camera: camera.to_string(),
            jpeg: self.jpeg.clone(),
            width: 64,
            height: 48,
            stamp_ns: robot_agent::clock::now_ns(),
        })
    }
}

fn control_thread_tid() -> Option<i64> {
    for entry in std::fs::read_dir("/proc/self/task").ok()? {
        let entry = entry.ok()?;
        let comm = std::fs::read_to_string(entry.path().join("comm")).ok()?;
        if comm.trim() == "control" {
            return entry.file_name().to_str()?.parse().ok();
        }
    }
    None
}

/// Both the default merge mode and `rtc` (the sim config's default, whose requests carry the
/// queued trajectory as a prefix), one after the other: the count is per control thread.
#[test]
fn the_control_thread_allocates_only_when_a_chunk_arrives() {
    for blend in ["crossfade", "rtc"] {
        allocations_with(blend);
    }
}

fn allocations_with(blend: &str) {
    let robot = "alloc_bot";
    let port = free_local_port().unwrap();
    let text = format!(
        "robot_id = \"{robot}\"\nautostart = true\ninstruction = \"hold still\"\n[backend]\nkind = \"sim\"\nwidth = 64\n\
         height = 48\n[cameras]\nrate_hz = 5.0\n[executor]\nblend = \"{blend}\"\n[requester]\nservice = \"alloc\"\n"
    );
    let mut config = AgentConfig::from_toml(&text, Path::new("test.toml")).unwrap();
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);
    let far = zenoh::open(ZenohSettings::loopback(None, &[port]).to_config().unwrap())
        .wait()
        .unwrap();
    // A policy that answers every request with 64 steps of the robot's own state.
    let e = Embodiment::builtin("agilex_aloha").unwrap();
    let _q = common::hold_policy(&far, "alloc", &e);
    let raster = robot_agent::sim::render::Raster::new(64, 48);
    let mut jpeg = Vec::new();
    robot_agent::sim::render::encode_jpeg(&raster, 80, &mut jpeg).unwrap();
    let pose: Vec<f32> = e.joints.iter().map(|j| j.home).collect();
    let robot = Arc::new(StillRobot {
        embodiment: e.clone(),
        pose,
        commanded: Mutex::new(Vec::new()),
        jpeg,
    });
    let agent = Agent::start_with_robot(config, robot).unwrap();
    common::wait_for_chunks(&agent, 2);
    let tid = control_thread_tid().expect("a thread named `control`");
    WATCHED.store(tid, Ordering::SeqCst);
    let (ticks0, accepted0) = (agent.status().ticks, agent.status().chunks_accepted);
    ALLOCATIONS.store(0, Ordering::SeqCst);
    std::thread::sleep(Duration::from_secs(4));
    let allocations = ALLOCATIONS.load(Ordering::SeqCst);
    WATCHED.store(0, Ordering::SeqCst);
    let status = agent.status();
    let ticks = status.ticks - ticks0;
    let per_tick = allocations as f64 / ticks as f64;
    eprintln!(
        "rt_alloc ({blend}): {allocations} allocations on the control thread in {ticks} ticks \
         ({per_tick:.2} per tick; {} chunks accepted meanwhile)",
        status.chunks_accepted - accepted0
    );
    assert!(ticks >= 50, "only {ticks} ticks in 4 s");
    assert!(
        status.chunks_accepted > accepted0,
        "chunks stopped arriving"
    );
    let chunks = status.chunks_accepted - accepted0;
    assert!(
        allocations <= MAX_ALLOCATIONS_PER_CHUNK * (chunks + 1),
        "{blend}: {allocations} allocations on the control thread in {ticks} ticks with {chunks} chunks"
    );
    agent.stop();
}
