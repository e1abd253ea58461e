//! A control tick that runs late plays its own slot's chunk step, so the punctual tick after it
//! still has its step and nothing starves. (Before, a tick 30 ms late at 25 Hz took the next
//! step as "due within half a period", and the next tick held as if the queue were empty: one
//! starved tick per hiccup, which is how a loaded machine showed starvation at 50 ms round
//! trips.) Real agent, real Zenoh, a robot whose reading stalls 70 ms every 20th tick.

mod common;

use robot_agent::fleet::{render_frames, FleetRobot};
use robot_agent::robot::{CameraFrame, JointReading, Robot, RobotError};
use robot_agent::{Agent, AgentConfig};
use schemas::embodiment::Embodiment;
use schemas::transport::{free_local_port, ZenohSettings};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::Wait;

/// A robot whose joint reading takes 70 ms every 20th call (a bus hiccup).
struct HiccupRobot {
    inner: FleetRobot,
    reads: AtomicU64,
}

impl Robot for HiccupRobot {
    fn embodiment(&self) -> &Embodiment {
        self.inner.embodiment()
    }
    fn read_state(&self) -> Result<JointReading, RobotError> {
        if self.reads.fetch_add(1, Ordering::Relaxed) % 20 == 19 {
            std::thread::sleep(Duration::from_millis(70));
        }
        self.inner.read_state()
    }
    fn command(&self, targets: &[f32]) -> Result<(), RobotError> {
        self.inner.command(targets)
    }
    fn capture(&self, camera: &str) -> Result<CameraFrame, RobotError> {
        self.inner.capture(camera)
    }
    fn advance(&self, dt: Duration) {
        self.inner.advance(dt)
    }
}

#[test]
fn late_ticks_play_their_own_step_and_never_starve() {
    let port = free_local_port().unwrap();
    let text = "robot_id = \"late_bot\"\nautostart = true\ninstruction = \"hold\"\n[backend]\n\
                kind = \"sim\"\n[cameras]\nrate_hz = 5.0\n[control]\nrealtime_priority = 0\n\
                [requester]\nservice = \"late\"\nmargin_ms = 1500\n";
    let mut config = AgentConfig::from_toml(text, Path::new("test.toml")).unwrap();
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);
    let far = zenoh::open(ZenohSettings::loopback(None, &[port]).to_config().unwrap())
        .wait()
        .unwrap();
    let e = common::aloha();
    let _policy = common::hold_policy(&far, "late", &e);
    let robot = Arc::new(HiccupRobot {
        inner: FleetRobot::new(e.clone(), render_frames(&e, 64, 48).unwrap(), 1),
        reads: AtomicU64::new(0),
    });
    let agent = Agent::start_with_robot(config, robot).unwrap();
    common::wait_for_chunks(&agent, 2);
    let before = agent.status();
    std::thread::sleep(Duration::from_secs(6));
    let after = agent.status();
    agent.stop();
    let ticks = after.ticks - before.ticks;
    let hiccups = ticks / 20;
    let starved = after.starved_ticks - before.starved_ticks;
    eprintln!(
        "late_ticks: {ticks} ticks with about {hiccups} 70 ms hiccups: {starved} starved, {} chunks accepted",
        after.chunks_accepted - before.chunks_accepted
    );
    assert!(hiccups >= 5, "only {ticks} ticks");
    assert!(after.chunks_accepted > before.chunks_accepted);
    assert_eq!(starved, 0, "late ticks made the queue look empty");
}
