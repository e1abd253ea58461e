//! A fleet of robots in one process, for loading policy services as a lab's robots would
//! (`robot-agent fleet`, issue 16).
//!
//! Each robot is a real [`Agent`]: its own Zenoh session, control loop, executor, requester,
//! safety filter and camera threads, so request timing is exactly an agent's. Only the robot
//! under it is cheap: a [`FleetRobot`] whose joints follow their commands under the velocity
//! limits, and whose camera frames are simulator frames rendered once at start. Each capture
//! is made distinct (per robot and per capture) by a JPEG comment segment, so the service
//! decodes every frame as it would a live one and no robot profits from another's cache.

use crate::agent::{Agent, AgentError, AgentHandle};
use crate::config::{AgentConfig, ConfigError};
use crate::robot::{CameraFrame, JointReading, Robot, RobotError};
use crate::sim::{SimConfig, SimError, SimRobot};
use crate::stats::HoldRun;
use schemas::embodiment::Embodiment;
use schemas::messages::AgentStatus;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

/// Why a fleet could not run.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    #[error("fleet agent config: {0}")]
    Config(#[from] ConfigError),
    #[error("rendering the fleet's camera frames: {0}")]
    Sim(#[from] SimError),
    #[error("rendering the fleet's camera frames: {0}")]
    Capture(#[from] RobotError),
    #[error("starting robot {robot}: {source}")]
    Agent { robot: String, source: AgentError },
    #[error("{0}")]
    Options(String),
}

/// A robot for load tests: joints that move toward their targets at the velocity limits, and
/// pre-encoded frames.
pub struct FleetRobot {
    embodiment: Embodiment,
    /// (positions in state units, targets in command units), native order.
    joints: Mutex<(Vec<f32>, Vec<f32>)>,
    /// One encoded frame per camera (embodiment order) with its size.
    frames: Vec<(Vec<u8>, u32, u32)>,
    /// Makes this robot's frames differ from every other robot's.
    salt: u64,
    captures: AtomicU64,
}

impl FleetRobot {
    /// A robot at the home pose showing `frames` (one per camera, from [`render_frames`]).
    pub fn new(embodiment: Embodiment, frames: Vec<(Vec<u8>, u32, u32)>, salt: u64) -> Self {
        let home: Vec<f32> = embodiment.joints.iter().map(|j| j.home).collect();
        let home_command: Vec<f32> = embodiment
            .joints
            .iter()
            .map(|j| j.state_to_command(j.home))
            .collect();
        FleetRobot {
            joints: Mutex::new((home, home_command)),
            embodiment,
            frames,
            salt,
            captures: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, (Vec<f32>, Vec<f32>)> {
        self.joints.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// `jpeg` with a comment segment (COM, 0xFFFE) holding `tag` right after the start-of-image
/// marker: the same picture, different bytes.
pub fn tagged_jpeg(jpeg: &[u8], tag: u64) -> Vec<u8> {
    let body = jpeg.get(2..).unwrap_or_default();
    let mut out = Vec::with_capacity(jpeg.len() + 12);
    out.extend_from_slice(&[0xFF, 0xD8, 0xFF, 0xFE, 0x00, 0x0A]);
    out.extend_from_slice(&tag.to_be_bytes());
    out.extend_from_slice(body);
    out
}

impl Robot for FleetRobot {
    fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }

    fn read_state(&self) -> Result<JointReading, RobotError> {
        let positions = self.lock().0.clone();
        Ok(JointReading {
            velocities: vec![0.0; positions.len()],
            positions,
            stamp_ns: crate::clock::now_ns(),
        })
    }

    fn command(&self, targets: &[f32]) -> Result<(), RobotError> {
        let n = self.embodiment.joints.len();
        if targets.len() != n {
            return Err(RobotError::CommandLength {
                expected: n,
                got: targets.len(),
            });
        }
        self.lock().1.copy_from_slice(targets);
        Ok(())
    }

    fn capture(&self, camera: &str) -> Result<CameraFrame, RobotError> {
        let i = self
            .embodiment
            .cameras
            .iter()
            .position(|c| c == camera)
            .ok_or_else(|| RobotError::UnknownCamera {
                camera: camera.to_string(),
                known: self.embodiment.cameras.join(", "),
            })?;
        let (jpeg, width, height) = &self.frames[i];
        let n = self.captures.fetch_add(1, Ordering::Relaxed);
        Ok(CameraFrame {
            camera: camera.to_string(),
            jpeg: tagged_jpeg(jpeg, self.salt.rotate_left(32) ^ n),
            width: *width,
            height: *height,
            stamp_ns: crate::clock::now_ns(),
        })
    }

    fn advance(&self, dt: Duration) {
        let mut g = self.lock();
        let (positions, targets) = &mut *g;
        for ((p, t), j) in positions
            .iter_mut()
            .zip(targets.iter())
            .zip(&self.embodiment.joints)
        {
            let step = j.velocity_max * dt.as_secs_f32();
            *p += (j.command_to_state(*t) - *p).clamp(-step, step);
        }
    }
}

/// One frame per camera of the simulator's first scene, `width x height`.
pub fn render_frames(
    embodiment: &Embodiment,
    width: u32,
    height: u32,
) -> Result<Vec<(Vec<u8>, u32, u32)>, FleetError> {
    let sim = SimRobot::new(
        embodiment.clone(),
        SimConfig {
            width,
            height,
            ..SimConfig::default()
        },
    )?;
    embodiment
        .cameras
        .iter()
        .map(|c| {
            let f = sim.capture(c)?;
            Ok((f.jpeg, f.width, f.height))
        })
        .collect()
}

/// How a fleet run is set up.
#[derive(Debug, Clone)]
pub struct FleetOptions {
    pub robots: usize,
    /// Zenoh endpoints of the services (or routers) every robot connects to.
    pub connect: Vec<String>,
    /// Endpoints spread over the robots instead: robot i lists all of them, starting at
    /// `spread[i % len]`. A client (see `zenoh_config`) attaches to the first it reaches and
    /// fails over to the next when its router dies: robots attached to different routers of
    /// a mesh, each able to move to the others.
    pub spread: Vec<String>,
    /// A Zenoh JSON5 config for every robot (e.g. deploy/zenoh/mesh/robot.json5 for clients
    /// of a router mesh); the endpoints above replace its own. Default: peers.
    pub zenoh_config: Option<PathBuf>,
    pub seconds: f64,
    /// Excluded from the rates and the starved count: cold caches and first round trips.
    pub warmup_s: f64,
    pub width: u32,
    pub height: u32,
    pub camera_hz: f64,
    /// Ids are `<prefix>-<i>`.
    pub prefix: String,
    pub instruction: String,
    /// `[requester]` section lines added to each agent's config (e.g. `margin_ms = 400`).
    pub requester: Vec<String>,
}

/// A robot asks again once its queue is down to the round trip's p95 plus half a second:
/// with 64-step chunks at 25 Hz, one request about every two seconds per robot.
pub const DEFAULT_REQUESTER: &str = "margin_ms = 500";

impl Default for FleetOptions {
    fn default() -> Self {
        FleetOptions {
            robots: 8,
            connect: Vec::new(),
            spread: Vec::new(),
            zenoh_config: None,
            seconds: 30.0,
            warmup_s: 8.0,
            width: 320,
            height: 240,
            camera_hz: 25.0,
            prefix: "fleet".into(),
            instruction: "lift the red cube with the left arm".into(),
            requester: vec![DEFAULT_REQUESTER.into()],
        }
    }
}

/// One robot's numbers over the measured window (after warm-up).
#[derive(Debug, Clone, Serialize)]
pub struct RobotRow {
    pub robot_id: String,
    pub rtt_p50_ms: f32,
    pub rtt_p95_ms: f32,
    /// Chunks accepted per second.
    pub chunk_rate: f64,
    pub starved_ticks: u64,
    pub requests: u64,
    /// Requests refused by a service (any error reply) or failed to send; timeouts are `timed_out`.
    pub refused: u64,
    pub timed_out: u64,
    /// Replies the executor rejected (stale, misaligned): never executed.
    pub chunks_rejected: u64,
    /// The longest run of held ticks (running, but no action due: starved or the watchdog)
    /// in the window, ms, measured by the agent's control loop on its own tick slots. A hold
    /// already going when the window opens counts with its full length.
    pub longest_hold_ms: f64,
    /// One point per [`SAMPLE`] of the window, to place holds in time (after a fault).
    pub timeline: Vec<Sample>,
}

/// How often the fleet samples each robot for its timeline.
pub const SAMPLE: Duration = Duration::from_secs(1);

/// A robot at one sample of the window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Sample {
    /// Seconds since the window opened.
    pub t_s: f64,
    /// Chunks accepted since the window opened (as of the robot's last AgentStatus).
    pub chunks: u64,
    /// Requests refused, failed or timed out since the window opened (same source).
    pub failed: u64,
    /// The longest hold that ended since the previous sample, or the one going on now if
    /// longer (its length so far), ms; 0 when the robot did not hold.
    pub hold_ms: f64,
}

/// A whole run.
#[derive(Debug, Clone, Serialize)]
pub struct FleetReport {
    pub robots: usize,
    pub window_s: f64,
    /// Wall-clock time the window opened, ms since the Unix epoch: where the timelines'
    /// `t_s = 0` is, for matching them with faults made by another process.
    pub window_start_unix_ms: u64,
    pub rows: Vec<RobotRow>,
}

/// A robot's longest hold and timeline, built sample by sample.
#[derive(Debug, Clone, Default)]
struct Track {
    longest_hold_ms: f64,
    timeline: Vec<Sample>,
}

impl Track {
    fn sample(&mut self, t_s: f64, since_warm: (u64, u64), hold: Option<HoldRun>) {
        let hold_ms = hold.map_or(0.0, |h| h.duration_ms());
        self.longest_hold_ms = self.longest_hold_ms.max(hold_ms);
        self.timeline.push(Sample {
            t_s,
            chunks: since_warm.0,
            failed: since_warm.1,
            hold_ms,
        });
    }
}

impl FleetReport {
    fn values(&self, f: impl Fn(&RobotRow) -> f64) -> Vec<f64> {
        self.rows.iter().map(f).collect()
    }

    /// The median over robots of their p50 round trip.
    pub fn rtt_p50_ms(&self) -> f64 {
        median(self.values(|r| f64::from(r.rtt_p50_ms)))
    }

    /// The worst robot's p95 round trip.
    pub fn rtt_p95_max_ms(&self) -> f64 {
        self.values(|r| f64::from(r.rtt_p95_ms))
            .into_iter()
            .fold(0.0, f64::max)
    }

    /// Fastest robot's chunk rate over the slowest's (infinite when one got none).
    pub fn chunk_rate_spread(&self) -> f64 {
        let rates = self.values(|r| r.chunk_rate);
        let max = rates.iter().copied().fold(0.0, f64::max);
        let min = rates.iter().copied().fold(f64::INFINITY, f64::min);
        if min > 0.0 {
            max / min
        } else {
            f64::INFINITY
        }
    }

    /// Chunks accepted per second by all robots together.
    pub fn chunks_per_s(&self) -> f64 {
        self.values(|r| r.chunk_rate).iter().sum()
    }

    pub fn starved_ticks(&self) -> u64 {
        self.rows.iter().map(|r| r.starved_ticks).sum()
    }

    /// Robots that starved at least once after the warm-up.
    pub fn robots_starved(&self) -> usize {
        self.rows.iter().filter(|r| r.starved_ticks > 0).count()
    }

    /// The worst robot's longest hold, ms.
    pub fn longest_hold_ms(&self) -> f64 {
        self.values(|r| r.longest_hold_ms)
            .into_iter()
            .fold(0.0, f64::max)
    }
}

/// The table `robot-agent fleet` prints: one row per fleet size, the p95 ratio against the
/// first size of the same run; with `per_robot`, every robot's row under its size.
pub fn print_table(reports: &[FleetReport], per_robot: bool) {
    println!(
        "| robots | rtt p50 ms (median) | rtt p95 ms (worst) | p95 / first | chunks/s (all) | chunk rate max/min | starved ticks (robots) | longest hold ms (worst) | refused | timed out | rejected |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let base = reports.first().map(FleetReport::rtt_p95_max_ms);
    for r in reports {
        let ratio = base
            .filter(|b| *b > 0.0)
            .map_or("-".into(), |b| format!("{:.2}x", r.rtt_p95_max_ms() / b));
        let sum = |f: fn(&RobotRow) -> u64| r.rows.iter().map(f).sum::<u64>();
        println!(
            "| {} | {:.0} | {:.0} | {ratio} | {:.2} | {:.2} | {} ({}) | {:.0} | {} | {} | {} |",
            r.robots,
            r.rtt_p50_ms(),
            r.rtt_p95_max_ms(),
            r.chunks_per_s(),
            r.chunk_rate_spread(),
            r.starved_ticks(),
            r.robots_starved(),
            r.longest_hold_ms(),
            sum(|x| x.refused),
            sum(|x| x.timed_out),
            sum(|x| x.chunks_rejected),
        );
        if per_robot {
            for x in &r.rows {
                println!(
                    "|   {} | {:.0} | {:.0} | | {:.2} | | {} | {:.0} | {} | {} | {} |",
                    x.robot_id,
                    x.rtt_p50_ms,
                    x.rtt_p95_ms,
                    x.chunk_rate,
                    x.starved_ticks,
                    x.longest_hold_ms,
                    x.refused,
                    x.timed_out,
                    x.chunks_rejected
                );
            }
        }
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    schemas::stats::nearest_rank(&v, 0.5).unwrap_or(0.0)
}

/// The agent config of fleet robot `i`.
fn agent_config(opts: &FleetOptions, i: usize) -> Result<AgentConfig, FleetError> {
    let n = opts.spread.len();
    let endpoints: Vec<&String> = if n == 0 {
        opts.connect.iter().collect()
    } else {
        (0..n).map(|k| &opts.spread[(i + k) % n]).collect()
    };
    let config_file = opts.zenoh_config.as_ref().map_or(String::new(), |p| {
        format!("config_file = {:?}\n", p.display().to_string())
    });
    let connect = endpoints
        .iter()
        .map(|e| format!("{e:?}"))
        .collect::<Vec<_>>()
        .join(", ");
    let text = format!(
        r#"robot_id = "{prefix}-{i}"
instruction = {instruction:?}
autostart = true
[backend]
kind = "sim"
width = {w}
height = {h}
[control]
status_hz = 4.0
realtime_priority = 0
[cameras]
rate_hz = {hz}
nice = 0
[requester]
{requester}
[zenoh]
{config_file}connect = [{connect}]
"#,
        prefix = opts.prefix,
        instruction = opts.instruction,
        w = opts.width,
        h = opts.height,
        hz = opts.camera_hz,
        requester = opts.requester.join("\n"),
    );
    Ok(AgentConfig::from_toml(&text, Path::new("fleet.toml"))?)
}

fn counter(s: &AgentStatus, prefix: &str) -> u64 {
    s.counters
        .iter()
        .filter(|c| c.name.starts_with(prefix))
        .map(|c| c.value)
        .sum()
}

/// Runs `opts.robots` agents for `opts.seconds` against the services at `opts.connect`, and
/// reports each robot over the window after the warm-up. `progress` hears what is happening.
pub fn run(opts: &FleetOptions, progress: impl Fn(&str)) -> Result<FleetReport, FleetError> {
    if opts.robots == 0 || opts.connect.is_empty() && opts.spread.is_empty() {
        return Err(FleetError::Options(
            "a fleet needs at least one robot and one endpoint to connect to".into(),
        ));
    }
    if opts.seconds <= opts.warmup_s {
        return Err(FleetError::Options(format!(
            "the run ({} s) must be longer than its warm-up ({} s)",
            opts.seconds, opts.warmup_s
        )));
    }
    let first = agent_config(opts, 0)?;
    let embodiment = first.load_embodiment()?;
    let frames = render_frames(&embodiment, opts.width, opts.height)?;
    let mut agents: Vec<AgentHandle> = Vec::with_capacity(opts.robots);
    let stop_all = |agents: Vec<AgentHandle>| agents.into_iter().for_each(AgentHandle::stop);
    for i in 0..opts.robots {
        let config = match agent_config(opts, i) {
            Ok(c) => c,
            Err(e) => {
                stop_all(agents);
                return Err(e);
            }
        };
        let robot = Arc::new(FleetRobot::new(
            embodiment.clone(),
            frames.clone(),
            i as u64 + 1,
        ));
        match Agent::start_with_robot(config, robot) {
            Ok(a) => agents.push(a),
            Err(source) => {
                stop_all(agents);
                return Err(FleetError::Agent {
                    robot: format!("{}-{i}", opts.prefix),
                    source,
                });
            }
        }
    }
    progress(&format!(
        "{} robots started; warming up {} s",
        opts.robots, opts.warmup_s
    ));
    let started = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(opts.warmup_s));
    let at_warm: Vec<AgentStatus> = agents.iter().map(AgentHandle::status).collect();
    // Holds during the warm-up are not the window's (one still going is).
    for a in &agents {
        a.take_longest_hold();
    }
    let warm = Instant::now();
    let window_start_unix_ms = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    progress(&format!(
        "measuring {} s from unix ms {window_start_unix_ms}",
        (opts.seconds - opts.warmup_s).round()
    ));
    let end = started + Duration::from_secs_f64(opts.seconds);
    let mut tracks = vec![Track::default(); agents.len()];
    for k in 1.. {
        let due = (warm + SAMPLE * k).min(end);
        std::thread::sleep(due.saturating_duration_since(Instant::now()));
        let t_s = warm.elapsed().as_secs_f64();
        for ((agent, track), a) in agents.iter().zip(&mut tracks).zip(&at_warm) {
            let s = agent.status();
            let since_warm = (
                s.chunks_accepted - a.chunks_accepted,
                s.requests_failed + s.requests_timed_out - a.requests_failed - a.requests_timed_out,
            );
            track.sample(t_s, since_warm, agent.take_longest_hold());
        }
        if due >= end {
            break;
        }
    }
    let at_end: Vec<AgentStatus> = agents.iter().map(AgentHandle::status).collect();
    let window_s = warm.elapsed().as_secs_f64();
    stop_all(agents);
    let rows = at_warm
        .iter()
        .zip(&at_end)
        .zip(tracks)
        .map(|((a, b), track)| RobotRow {
            robot_id: b
                .header
                .as_ref()
                .map(|h| h.robot_id.clone())
                .unwrap_or_default(),
            rtt_p50_ms: b.rtt_p50_ms,
            rtt_p95_ms: b.rtt_p95_ms,
            chunk_rate: (b.chunks_accepted - a.chunks_accepted) as f64 / window_s,
            starved_ticks: b.starved_ticks - a.starved_ticks,
            requests: b.requests_sent - a.requests_sent,
            refused: b.requests_failed - a.requests_failed,
            timed_out: b.requests_timed_out - a.requests_timed_out,
            chunks_rejected: counter(b, "chunk_rejected.") - counter(a, "chunk_rejected."),
            longest_hold_ms: track.longest_hold_ms,
            timeline: track.timeline,
        })
        .collect();
    Ok(FleetReport {
        robots: opts.robots,
        window_s,
        window_start_unix_ms,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tagged_jpeg_is_the_same_picture_in_different_bytes() {
        let e = Embodiment::builtin("agilex_aloha").unwrap();
        let frames = render_frames(&e, 64, 48).unwrap();
        let (jpeg, w, h) = &frames[0];
        let a = tagged_jpeg(jpeg, 1);
        let b = tagged_jpeg(jpeg, 2);
        assert_ne!(a, b);
        let decode = |bytes: &[u8]| {
            let mut d = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(bytes.to_vec()));
            let px = d.decode().unwrap();
            let info = d.info().unwrap();
            (px, info.width as u32, info.height as u32)
        };
        let (pa, wa, ha) = decode(&a);
        assert_eq!((wa, ha), (*w, *h));
        assert_eq!(pa, decode(&b).0);
        assert_eq!(pa, decode(jpeg).0);
    }

    /// A real agent with no service to ask holds from its start: its longest hold covers the
    /// whole window (it began before), and every sample sees the hold grow.
    #[test]
    fn a_robot_without_a_service_holds_through_the_window() {
        let opts = FleetOptions {
            robots: 1,
            // Nothing listens on the discard port: requests find no service.
            connect: vec!["tcp/127.0.0.1:9".into()],
            seconds: 3.5,
            warmup_s: 1.0,
            width: 64,
            height: 48,
            camera_hz: 5.0,
            ..FleetOptions::default()
        };
        let began = Instant::now();
        let report = run(&opts, |_| {}).unwrap();
        // The hold began after the agent started, inside `run`.
        let run_ms = began.elapsed().as_secs_f64() * 1e3;
        let row = &report.rows[0];
        let window_ms = report.window_s * 1e3;
        assert_eq!(row.chunk_rate, 0.0);
        assert!(row.starved_ticks > 0);
        assert!(
            row.longest_hold_ms >= window_ms && row.longest_hold_ms <= run_ms,
            "longest hold {} ms in a {window_ms:.0} ms window of a {run_ms:.0} ms run",
            row.longest_hold_ms,
        );
        let holds: Vec<f64> = row.timeline.iter().map(|s| s.hold_ms).collect();
        assert!(holds.len() >= 2, "{holds:?}");
        assert!(holds.windows(2).all(|w| w[1] > w[0]), "{holds:?}");
        assert_eq!(holds.last().copied(), Some(row.longest_hold_ms));
    }

    #[test]
    fn spread_endpoints_start_at_each_robots_own() {
        let opts = FleetOptions {
            spread: vec!["tcp/a:1".into(), "tcp/b:1".into()],
            zenoh_config: Some("mesh/robot.json5".into()),
            ..FleetOptions::default()
        };
        let endpoints = |i| agent_config(&opts, i).unwrap().zenoh.connect;
        assert_eq!(endpoints(0), ["tcp/a:1", "tcp/b:1"]);
        assert_eq!(endpoints(1), ["tcp/b:1", "tcp/a:1"]);
        assert_eq!(endpoints(2), ["tcp/a:1", "tcp/b:1"]);
        let config = agent_config(&opts, 0).unwrap();
        assert_eq!(
            config.zenoh.config_file.as_deref(),
            Some(Path::new("mesh/robot.json5"))
        );
    }

    #[test]
    fn joints_follow_commands_at_the_velocity_limit() {
        let e = Embodiment::builtin("agilex_aloha").unwrap();
        let robot = FleetRobot::new(e.clone(), Vec::new(), 1);
        let home = robot.read_state().unwrap().positions;
        let mut target = home.clone();
        target[0] += 10.0;
        robot.command(&target).unwrap();
        robot.advance(Duration::from_millis(100));
        let moved = robot.read_state().unwrap().positions[0] - home[0];
        assert!(
            (moved - 0.1 * e.joints[0].velocity_max).abs() < 1e-5,
            "{moved}"
        );
        assert!(robot.command(&target[..3]).is_err());
    }
}
