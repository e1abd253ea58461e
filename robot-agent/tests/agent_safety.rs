//! The agent's safety paths with the real agent, a real Zenoh session on loopback and a second
//! session as the console: stale, future and replayed controls are refused; an e-stop gets
//! through a flood of instructions; bad joint readings hold without a jump; replies that do not
//! echo their request are refused; a dead control thread takes the agent off the network.
//! Limits are read from the embodiment file, never from the filter under test.

mod common;

use common::aloha;
use robot_agent::robot::{CameraFrame, JointReading, Robot, RobotError};
use robot_agent::{Agent, AgentConfig, AgentHandle};
use schemas::codec;
use schemas::embodiment::Embodiment;
use schemas::keys;
use schemas::messages::{
    ActionChunk, CommandSource, Control, ControlCommand, ErrorReply, Event, EventKind, Header,
    HeaderSource, InferenceRequest, Instruction, JointCommand, Mode,
};
use schemas::transport::{free_local_port, ZenohSettings};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// `extra` is top-level TOML (before any table).
fn config(robot_id: &str, port: u16, extra: &str) -> AgentConfig {
    let text = format!(
        "robot_id = \"{robot_id}\"\n{extra}[backend]\nkind = \"sim\"\nwidth = 64\nheight = 48\n\
         [cameras]\nrate_hz = 5.0\n[requester]\nservice = \"test\"\n"
    );
    let mut config = AgentConfig::from_toml(&text, Path::new("test.toml")).unwrap();
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);
    config
}

fn start_agent(robot_id: &str, port: u16, extra: &str) -> AgentHandle {
    Agent::start(config(robot_id, port, extra)).unwrap()
}

fn peer(port: u16) -> zenoh::Session {
    zenoh::open(ZenohSettings::loopback(None, &[port]).to_config().unwrap())
        .wait()
        .unwrap()
}

fn put<M: schemas::WireMessage>(session: &zenoh::Session, key: String, msg: &M) {
    session
        .put(key, codec::encode(msg))
        .encoding(codec::encoding::<M>())
        .congestion_control(CongestionControl::Block)
        .wait()
        .unwrap();
}

fn control_with(session: &zenoh::Session, robot: &str, header: Header, command: ControlCommand) {
    let msg = Control {
        header: Some(header),
        command: command as i32,
    };
    put(session, keys::control(robot).unwrap(), &msg);
}

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn alive(session: &zenoh::Session, robot: &str) -> bool {
    let replies = session
        .liveliness()
        .get(keys::robot_alive(robot).unwrap())
        .timeout(Duration::from_millis(500))
        .wait()
        .unwrap();
    let mut n = 0;
    while let Ok(r) = replies.recv() {
        n += usize::from(r.result().is_ok());
    }
    n > 0
}

/// Everything the agent publishes on `commands` and `events`.
#[derive(Default)]
struct Watched {
    commands: Vec<JointCommand>,
    events: Vec<Event>,
}

fn watch(
    session: &zenoh::Session,
    robot: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Watched>>) {
    let w = Arc::new(Mutex::new(Watched::default()));
    let ww = w.clone();
    let sub = session
        .declare_subscriber(keys::robot_all(robot).unwrap())
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let mut w = ww.lock().unwrap();
            match keys::Key::parse(sample.key_expr().as_str()).unwrap() {
                keys::Key::Command { .. } => w
                    .commands
                    .push(codec::decode(&bytes, sample.encoding()).unwrap()),
                keys::Key::Events { .. } => w
                    .events
                    .push(codec::decode(&bytes, sample.encoding()).unwrap()),
                _ => {}
            }
        })
        .wait()
        .unwrap();
    (sub, w)
}

fn mode(agent: &AgentHandle) -> i32 {
    agent.status().mode
}

/// The largest change per tick the embodiment file allows each joint, command units.
fn max_steps(e: &Embodiment, rate_hz: f64) -> Vec<f32> {
    e.joints
        .iter()
        .map(|j| j.command_velocity_max() / rate_hz as f32)
        .collect()
}

fn assert_no_jump(commands: &[Vec<f32>], steps: &[f32]) {
    for (n, w) in commands.windows(2).enumerate() {
        for (j, ((a, b), s)) in w[0].iter().zip(&w[1]).zip(steps).enumerate() {
            assert!(
                a.is_finite() && b.is_finite() && (b - a).abs() <= s * 1.0001 + 1e-6,
                "command {n} -> {}: joint {j} moved {a} -> {b}, limit {s} per tick",
                n + 1
            );
        }
    }
}

/// Item 1 of issue 12: a replayed (old) reset, one from the future and one whose sequence
/// number went backwards never un-latch an e-stop; instructions are held to the same rules.
#[test]
fn stale_future_and_reordered_controls_are_refused_and_an_estop_stays_latched() {
    let robot = "zs_admit";
    let port = free_local_port().unwrap();
    let agent = start_agent(robot, port, "");
    let console = peer(port);
    let (_sub, watched) = watch(&console, robot);
    wait_for("the agent's first status", Duration::from_secs(10), || {
        agent.status().header.is_some()
    });
    let live = HeaderSource::new(robot);
    control_with(&console, robot, live.next(), ControlCommand::Estop);
    wait_for("estop", Duration::from_secs(5), || {
        mode(&agent) == Mode::Estop as i32
    });

    // A recording's reset and start: stamps 87 s old, sequence numbers 3 and 4 of another
    // sender, exactly what `replay` used to publish.
    let recorded = HeaderSource::new(robot);
    let now = schemas::time::now_ns();
    for (seq, cmd) in [(3, ControlCommand::Reset), (4, ControlCommand::Start)] {
        let h = Header {
            sender_id: recorded.sender_id().into(),
            ..Header::new(robot, seq, now - 87_000_000_000)
        };
        control_with(&console, robot, h, cmd);
    }
    let ahead = Header {
        sender_id: recorded.sender_id().into(),
        ..Header::new(robot, 5, now + 3_600_000_000_000)
    };
    control_with(&console, robot, ahead, ControlCommand::Reset);
    wait_for("refusals", Duration::from_secs(5), || {
        agent.counter("command_refused.control.stale") == 2
            && agent.counter("command_refused.control.future") == 1
    });
    std::thread::sleep(Duration::from_millis(200));
    let s = agent.status();
    assert_eq!(s.mode, Mode::Estop as i32);
    assert!(s.estop_latched);

    // The live console resets; a copy of an older message of its own (seq 1 again) is refused.
    let reset = live.next();
    let mut replayed_start = reset.clone();
    control_with(&console, robot, reset, ControlCommand::Reset);
    wait_for("idle after reset", Duration::from_secs(5), || {
        mode(&agent) == Mode::Idle as i32
    });
    replayed_start.seq = 1;
    control_with(&console, robot, replayed_start, ControlCommand::Start);
    wait_for("sequence refusal", Duration::from_secs(5), || {
        agent.counter("command_refused.control.sequence") == 1
    });
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(mode(&agent), Mode::Idle as i32);

    // Instructions: a stale one is refused, a fresh one taken.
    let texts = HeaderSource::new(robot);
    let mut old = texts.next();
    old.stamp_ns -= 60_000_000_000;
    let instruction = |header, id| Instruction {
        header: Some(header),
        instruction_id: id,
        text: format!("task {id}"),
    };
    put(
        &console,
        keys::instruction(robot).unwrap(),
        &instruction(old, 41),
    );
    put(
        &console,
        keys::instruction(robot).unwrap(),
        &instruction(texts.next(), 42),
    );
    wait_for("instruction 42", Duration::from_secs(5), || {
        agent.status().instruction_id == 42
    });
    assert_eq!(agent.counter("command_refused.instruction.stale"), 1);
    assert_eq!(agent.counter("instructions"), 1);

    wait_for("refusal events", Duration::from_secs(5), || {
        let w = watched.lock().unwrap();
        ["stale", "future", "sequence"].iter().all(|r| {
            w.events
                .iter()
                .any(|e| e.kind == EventKind::CommandRefused as i32 && e.reason == *r)
        })
    });
    agent.stop();
}

/// Item 2: instructions and controls used to share one queue, so a burst of valid instructions
/// dropped the e-stop. Now the e-stop latches from the callback, and every command after it is
/// an e-stop hold within the velocity limits of the embodiment file.
#[test]
fn an_estop_is_taken_under_a_flood_of_valid_instructions() {
    let robot = "zs_flood";
    let port = free_local_port().unwrap();
    let agent = start_agent(robot, port, "autostart = true\n");
    let console = peer(port);
    let (_sub, watched) = watch(&console, robot);
    wait_for("running", Duration::from_secs(10), || {
        mode(&agent) == Mode::Running as i32
    });
    let texts = HeaderSource::new(robot);
    let send_flood = |from: u64, n: u64| {
        for id in from..from + n {
            let msg = Instruction {
                header: Some(texts.next()),
                instruction_id: id,
                text: format!("instruction {id}"),
            };
            put(&console, keys::instruction(robot).unwrap(), &msg);
        }
    };
    send_flood(1, 2000);
    let controls = HeaderSource::new(robot);
    control_with(&console, robot, controls.next(), ControlCommand::Estop);
    let sent_estop = Instant::now();
    send_flood(2001, 2000);
    wait_for("estop under the flood", Duration::from_secs(2), || {
        mode(&agent) == Mode::Estop as i32
    });
    let took = sent_estop.elapsed();
    assert!(
        agent.counter("inbound_dropped.instruction") > 0,
        "the flood filled the instruction queue: {:?}",
        agent.counters()
    );
    assert_eq!(agent.counter("inbound_dropped.control"), 0);
    assert_eq!(agent.counter("estop"), 1);
    println!(
        "estop latched {took:?} after it was sent, {} instructions dropped",
        agent.counter("inbound_dropped.instruction")
    );
    // Every command from the first e-stop one on is an e-stop hold, none jumps.
    let n = watched.lock().unwrap().commands.len();
    wait_for("commands after the estop", Duration::from_secs(5), || {
        watched.lock().unwrap().commands.len() > n + 10
    });
    let w = watched.lock().unwrap();
    let first = w
        .commands
        .iter()
        .position(|c| c.source == CommandSource::Estop as i32)
        .expect("an e-stop command");
    assert!(w.commands[first..]
        .iter()
        .all(|c| c.source == CommandSource::Estop as i32));
    let positions: Vec<Vec<f32>> = w.commands.iter().map(|c| c.position.clone()).collect();
    assert_no_jump(&positions, &max_steps(&aloha(), 25.0));
    drop(w);
    agent.stop();
}

/// A robot whose readings the test scripts: a fixed pose away from home, optionally with one
/// bad joint, or a panic in the driver.
struct ScriptedRobot {
    embodiment: Embodiment,
    pose: Mutex<Vec<f32>>,
    /// (joint, value) to report instead of the pose's.
    fault: Mutex<Option<(usize, f32)>>,
    panic_on_read: AtomicBool,
    commands: Mutex<Vec<Vec<f32>>>,
}

impl ScriptedRobot {
    fn new(pose: Vec<f32>) -> Self {
        ScriptedRobot {
            embodiment: aloha(),
            pose: Mutex::new(pose),
            fault: Mutex::new(None),
            panic_on_read: AtomicBool::new(false),
            commands: Mutex::new(Vec::new()),
        }
    }

    fn commands(&self) -> Vec<Vec<f32>> {
        self.commands.lock().unwrap().clone()
    }

    /// Waits for `n` more commands and returns all of them.
    fn wait_commands(&self, n: usize) -> Vec<Vec<f32>> {
        let have = self.commands.lock().unwrap().len();
        wait_for("commands", Duration::from_secs(10), || {
            self.commands.lock().unwrap().len() >= have + n
        });
        self.commands()
    }
}

impl Robot for ScriptedRobot {
    fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }
    fn read_state(&self) -> Result<JointReading, RobotError> {
        if self.panic_on_read.load(Ordering::SeqCst) {
            panic!("encoder driver bug");
        }
        let mut positions = self.pose.lock().unwrap().clone();
        if let Some((j, v)) = *self.fault.lock().unwrap() {
            positions[j] = v;
        }
        Ok(JointReading {
            positions,
            velocities: vec![0.0; 14],
            stamp_ns: robot_agent::clock::now_ns(),
        })
    }
    fn command(&self, targets: &[f32]) -> Result<(), RobotError> {
        self.commands.lock().unwrap().push(targets.to_vec());
        Ok(())
    }
    fn capture(&self, camera: &str) -> Result<CameraFrame, RobotError> {
        let raster = robot_agent::sim::render::Raster::new(32, 24);
        let mut jpeg = Vec::new();
        robot_agent::sim::render::encode_jpeg(&raster, 80, &mut jpeg).unwrap();
        Ok(CameraFrame {
            camera: camera.to_string(),
            jpeg,
            width: 32,
            height: 24,
            stamp_ns: robot_agent::clock::now_ns(),
        })
    }
}

fn away_from_home() -> Vec<f32> {
    let mut pose = aloha().home_state();
    pose[0] = 0.4;
    pose[8] = 1.0;
    pose
}

fn in_command_units(e: &Embodiment, state: &[f32]) -> Vec<f32> {
    e.joints
        .iter()
        .zip(state)
        .map(|(j, &p)| j.state_to_command(p))
        .collect()
}

/// Item 3: NaN or an impossible value in one joint used to make the e-stop, start and reset
/// paths command home for that joint in one tick. Now the reading is a fault: the agent holds
/// the last valid command through e-stop, reset and start, raises an event, and never jumps.
#[test]
fn bad_joint_readings_hold_the_last_command_through_estop_reset_and_start() {
    let port = free_local_port().unwrap();
    let robot = Arc::new(ScriptedRobot::new(away_from_home()));
    let agent = Agent::start_with_robot(config("zs_fault", port, ""), robot.clone()).unwrap();
    let console = peer(port);
    let (_sub, watched) = watch(&console, "zs_fault");
    let e = aloha();
    let held = in_command_units(&e, &away_from_home());
    robot.wait_commands(5);

    for (joint, value, counter) in [
        (0, f32::NAN, "joint_fault.non_finite"),
        (8, 50.0, "joint_fault.out_of_range"),
        (3, f32::NEG_INFINITY, "joint_fault.non_finite"),
    ] {
        *robot.fault.lock().unwrap() = Some((joint, value));
        let before = agent.counter(counter);
        wait_for(counter, Duration::from_secs(5), || {
            agent.counter(counter) > before
        });
        for cmd in [
            ControlCommand::Estop,
            ControlCommand::Reset,
            ControlCommand::Start,
            ControlCommand::Stop,
        ] {
            assert!(agent.control(cmd));
            robot.wait_commands(3);
        }
        *robot.fault.lock().unwrap() = None;
        robot.wait_commands(3);
    }
    let commands = robot.commands();
    for (n, c) in commands.iter().enumerate() {
        assert_eq!(
            c, &held,
            "command {n}: the arm never moved, so neither may the command"
        );
    }
    assert!(agent.counter("estop") == 3 && agent.counter("mode.running") == 3);
    wait_for("joint fault events", Duration::from_secs(5), || {
        let w = watched.lock().unwrap();
        ["left_joint1", "right_joint2", "left_joint4"]
            .iter()
            .all(|joint| {
                w.events
                    .iter()
                    .any(|ev| ev.kind == EventKind::JointFault as i32 && ev.joint == *joint)
            })
    });
    agent.stop();
}

/// Item 3 (e-stop half): an e-stop holds where the arm is, but gets there no faster than the
/// embodiment file's velocity limits, even when the arm was pushed far from the last command.
#[test]
fn an_estop_follows_the_measured_pose_within_the_velocity_limits() {
    let port = free_local_port().unwrap();
    let robot = Arc::new(ScriptedRobot::new(away_from_home()));
    let agent = Agent::start_with_robot(config("zs_push", port, ""), robot.clone()).unwrap();
    robot.wait_commands(3);
    assert!(agent.control(ControlCommand::Estop));
    wait_for("estop", Duration::from_secs(5), || {
        mode(&agent) == Mode::Estop as i32
    });
    // Someone pushes the arm: joint 0 from 0.4 to -0.6 rad, the left gripper fully open.
    let e = aloha();
    let mut pushed = away_from_home();
    pushed[0] = -0.6;
    pushed[6] = e.joints[6].position_max;
    *robot.pose.lock().unwrap() = pushed.clone();
    let target = in_command_units(&e, &pushed);
    wait_for(
        "the e-stop hold reaches the pushed pose",
        Duration::from_secs(10),
        || {
            robot
                .commands()
                .last()
                .is_some_and(|c| c.iter().zip(&target).all(|(a, b)| (a - b).abs() < 1e-5))
        },
    );
    let commands = robot.commands();
    let steps = max_steps(&e, 25.0);
    assert_no_jump(&commands, &steps);
    // 1.0 rad at 1.5 rad/s and 25 Hz is at least 17 ticks.
    let moving = commands
        .windows(2)
        .filter(|w| (w[1][0] - w[0][0]).abs() > 1e-6)
        .count();
    assert!(moving >= 16, "joint 0 moved in only {moving} ticks");
    agent.stop();
}

/// Item 4: a panic on the control thread used to leave cameras, requester and liveliness
/// running. Now the token goes, the other threads stop, and the handle says why (the binary
/// exits non-zero on it).
#[test]
fn a_dead_control_thread_takes_the_agent_off_the_network() {
    let port = free_local_port().unwrap();
    let robot = Arc::new(ScriptedRobot::new(away_from_home()));
    let agent = Agent::start_with_robot(config("zs_dead", port, ""), robot.clone()).unwrap();
    let console = peer(port);
    robot.wait_commands(3);
    assert!(alive(&console, "zs_dead"));
    assert_eq!(agent.failure(), None);
    robot.panic_on_read.store(true, Ordering::SeqCst);
    wait_for("the failure", Duration::from_secs(5), || {
        agent.failure().is_some()
    });
    let failure = agent.failure().unwrap();
    assert!(failure.contains("encoder driver bug"), "{failure}");
    // The agent withdraws its token before it records the failure; the console's session
    // learns of it over the network, so it may still answer from what it knew a moment ago.
    wait_for(
        "the token to go with the control thread",
        Duration::from_secs(5),
        || !alive(&console, "zs_dead"),
    );
    let n = robot.commands().len();
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(
        robot.commands().len(),
        n,
        "nothing commands the arm any more"
    );
    agent.stop();
}

/// Item 5: a reply was matched on request_id alone. One whose observation stamp is an hour
/// ahead (age 0), one at another rate or for another episode, one with a forged service id and
/// one far longer than a chunk are refused, counted, and never executed. Item 10: error replies
/// with unknown kinds are counted under one fixed name.
#[test]
fn replies_that_do_not_echo_their_request_are_refused() {
    let robot = "zs_echo";
    let port = free_local_port().unwrap();
    let agent = start_agent(robot, port, "autostart = true\n");
    let service = peer(port);
    let headers = Arc::new(HeaderSource::new(""));
    let q = service
        .declare_queryable(keys::policy_infer("test").unwrap())
        .callback(move |query| {
            let bytes = query.payload().unwrap().to_bytes();
            let req: InferenceRequest = codec::decode(&bytes, query.encoding().unwrap()).unwrap();
            let mut chunk = ActionChunk {
                header: Some(headers.next()),
                request_id: req.request_id,
                service_id: "test".into(),
                steps: 64,
                dims: 14,
                values: std::iter::repeat_n(req.state.clone(), 64)
                    .flatten()
                    .collect(),
                state_stamp_ns: req.state_stamp_ns,
                control_hz: req.control_hz,
                instruction_id: req.instruction_id,
                episode_id: req.episode_id,
                ..Default::default()
            };
            match req.request_id % 6 {
                0 => chunk.state_stamp_ns += 3_600_000_000_000,
                1 => chunk.control_hz = 50.0,
                2 => chunk.episode_id += 1,
                3 => chunk.service_id = format!("{}/x", "s".repeat(5000)),
                4 => {
                    // An error kind no build knows, from a peer minting counter names.
                    let err = ErrorReply {
                        header: Some(headers.next()),
                        request_id: req.request_id,
                        service_id: "m".repeat(10_000),
                        kind: 1_000_000 + req.request_id as i32,
                        message: "n".repeat(10_000),
                    };
                    query
                        .reply_err(codec::encode(&err))
                        .encoding(codec::encoding::<ErrorReply>())
                        .wait()
                        .unwrap();
                    return;
                }
                _ => {
                    chunk.steps = 4096;
                    chunk.values = std::iter::repeat_n(req.state.clone(), 4096)
                        .flatten()
                        .collect();
                }
            }
            query
                .reply(query.key_expr().clone(), codec::encode(&chunk))
                .encoding(codec::encoding::<ActionChunk>())
                .wait()
                .unwrap();
        })
        .wait()
        .unwrap();
    wait_for("every kind of mismatch", Duration::from_secs(30), || {
        [
            "state_stamp",
            "control_hz",
            "context",
            "service_id",
            "too_long",
        ]
        .iter()
        .all(|w| agent.counter(&format!("reply_mismatch.{w}")) > 0)
            && agent.counter("policy_error.unknown") >= 2
    });
    assert_eq!(agent.counter("chunk_accepted"), 0, "{:?}", agent.counters());
    assert!(agent.counter("request_failed.bad_reply") >= 5);
    // Item 10: remote strings and integers never become counter names.
    for c in agent.counters() {
        let name = &c.name;
        assert!(
            name.len() < 64 && !name.contains("sss") && !name.contains("100000"),
            "{name}"
        );
    }
    drop(q);
    agent.stop();
}
