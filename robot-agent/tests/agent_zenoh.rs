//! The whole agent in-process with a real Zenoh session on loopback: a test-side policy
//! queryable answers with chunks computed from each request (a slow sine around home), and a
//! second session watches every key the agent publishes.

mod common;

use common::aloha;
use robot_agent::clock::{AgentClocks, Clock, MonotonicClock};
use robot_agent::{Agent, AgentConfig, AgentHandle};
use schemas::codec;
use schemas::embodiment::Embodiment;
use schemas::keys;
use schemas::messages::{
    ActionChunk, AgentStatus, CommandSource, Control, ControlCommand, ErrorKind, ErrorReply, Event,
    EventKind, HeaderSource, InferenceRequest, Instruction, JointCommand, JointState, Mode,
};
use schemas::transport::{free_local_port, ZenohSettings};
use std::collections::BTreeSet;
use std::path::Path;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

const AMPLITUDE: f32 = 0.1;
const FREQ_HZ: f32 = 0.25;

fn agent_config(robot_id: &str, port: u16, extra: &str) -> AgentConfig {
    let text = format!(
        r#"robot_id = "{robot_id}"
[backend]
kind = "sim"
task = "lift_red_left"
seed = 3
width = 160
height = 120
[cameras]
rate_hz = 10.0
[requester]
service = "test"
{extra}"#
    );
    let mut config = AgentConfig::from_toml(&text, Path::new("test.toml")).unwrap();
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);
    config
}

fn start_agent(robot_id: &str, port: u16, extra: &str) -> AgentHandle {
    Agent::start(agent_config(robot_id, port, extra)).unwrap()
}

fn peer(port: u16) -> zenoh::Session {
    zenoh::open(ZenohSettings::loopback(None, &[port]).to_config().unwrap())
        .wait()
        .unwrap()
}

/// The sine every chunk samples: joint j's command at wall time `t_ns`.
fn sine(home: &[f32], t0_ns: u64, t_ns: u64, j: usize) -> f32 {
    if j == 6 || j == 13 {
        return home[j];
    }
    let t = (t_ns as f64 - t0_ns as f64) / 1e9;
    home[j] + AMPLITUDE * (2.0 * std::f64::consts::PI * FREQ_HZ as f64 * t).sin() as f32
}

#[derive(Clone, Copy)]
enum Behaviour {
    Answer,
    Refuse,
    AnswerLate(Duration),
}

#[derive(Default)]
struct Seen {
    requests: Vec<InferenceRequest>,
    answered: BTreeSet<u64>,
}

/// A policy queryable on `rdt/policy/test/infer`; `behaviour(request_id)` picks what it does.
fn responder(
    session: &zenoh::Session,
    t0_ns: u64,
    behaviour: impl Fn(u64) -> Behaviour + Send + Sync + 'static,
) -> (zenoh::query::Queryable<()>, Arc<Mutex<Seen>>) {
    let e = aloha();
    let home: Vec<f32> = e
        .joints
        .iter()
        .map(|j| j.state_to_command(j.home))
        .collect();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let s = seen.clone();
    let headers = Arc::new(HeaderSource::new(""));
    let q = session
        .declare_queryable(keys::policy_infer("test").unwrap())
        .callback(move |query| {
            let bytes = query.payload().unwrap().to_bytes().into_owned();
            let req: InferenceRequest = codec::decode(&bytes, query.encoding().unwrap()).unwrap();
            let id = req.request_id;
            let steps = 64usize;
            let values: Vec<f32> = (0..steps)
                .flat_map(|k| {
                    let t = req.state_stamp_ns + (k as f64 * 1e9 / req.control_hz as f64) as u64;
                    let home = home.clone();
                    (0..14).map(move |j| sine(&home, t0_ns, t, j))
                })
                .collect();
            let chunk = ActionChunk {
                header: Some(headers.next()),
                request_id: id,
                model_id: "sine".into(),
                service_id: "test".into(),
                steps: steps as u32,
                dims: 14,
                values,
                state_stamp_ns: req.state_stamp_ns,
                control_hz: req.control_hz,
                instruction_id: req.instruction_id,
                episode_id: req.episode_id,
                ..Default::default()
            };
            s.lock().unwrap().requests.push(req);
            match behaviour(id) {
                Behaviour::Answer => {
                    s.lock().unwrap().answered.insert(id);
                    query
                        .reply(query.key_expr().clone(), codec::encode(&chunk))
                        .encoding(codec::encoding::<ActionChunk>())
                        .wait()
                        .unwrap();
                }
                Behaviour::Refuse => {
                    let err = ErrorReply {
                        header: Some(headers.next()),
                        request_id: id,
                        service_id: "test".into(),
                        kind: ErrorKind::Overloaded as i32,
                        message: "busy".into(),
                    };
                    query
                        .reply_err(codec::encode(&err))
                        .encoding(codec::encoding::<ErrorReply>())
                        .wait()
                        .unwrap();
                }
                Behaviour::AnswerLate(delay) => {
                    std::thread::spawn(move || {
                        std::thread::sleep(delay);
                        let _ = query
                            .reply(query.key_expr().clone(), codec::encode(&chunk))
                            .encoding(codec::encoding::<ActionChunk>())
                            .wait();
                    });
                }
            }
        })
        .wait()
        .unwrap();
    (q, seen)
}

#[derive(Default)]
struct Watched {
    keys: BTreeSet<String>,
    commands: Vec<JointCommand>,
    states: usize,
    statuses: Vec<AgentStatus>,
    events: Vec<Event>,
    frames: Vec<(String, Vec<u8>, u64)>,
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
            let key = sample.key_expr().as_str().to_string();
            let bytes = sample.payload().to_bytes().into_owned();
            let enc = sample.encoding();
            let mut w = ww.lock().unwrap();
            match keys::Key::parse(&key).unwrap() {
                keys::Key::Command { .. } => w.commands.push(codec::decode(&bytes, enc).unwrap()),
                keys::Key::JointState { .. } => {
                    let s: JointState = codec::decode(&bytes, enc).unwrap();
                    assert_eq!(s.position.len(), 14);
                    w.states += 1;
                }
                keys::Key::Status { .. } => w.statuses.push(codec::decode(&bytes, enc).unwrap()),
                keys::Key::Events { .. } => w.events.push(codec::decode(&bytes, enc).unwrap()),
                keys::Key::Chunk { .. } => {
                    let _: ActionChunk = codec::decode(&bytes, enc).unwrap();
                }
                keys::Key::Camera { camera, .. } => {
                    let img: foxglove::messages::CompressedImage =
                        codec::decode(&bytes, enc).unwrap();
                    let header =
                        codec::decode_frame_attachment(&sample.attachment().unwrap().to_bytes())
                            .unwrap();
                    assert_eq!(img.frame_id, camera);
                    assert_eq!(img.format, "jpeg");
                    w.frames.push((camera, img.data.to_vec(), header.seq));
                }
                _ => {}
            }
            w.keys.insert(key);
        })
        .wait()
        .unwrap();
    (sub, w)
}

fn publish<M: schemas::WireMessage>(session: &zenoh::Session, key: String, msg: &M) {
    session
        .put(key, codec::encode(msg))
        .encoding(codec::encoding::<M>())
        .wait()
        .unwrap();
}

fn control(session: &zenoh::Session, robot: &str, command: ControlCommand) {
    let msg = Control {
        header: Some(HeaderSource::new("console").next()),
        command: command as i32,
    };
    publish(session, keys::control(robot).unwrap(), &msg);
}

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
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
        if r.result().is_ok() {
            n += 1;
        }
    }
    n > 0
}

/// The far side of a test: a session that watches every key of the agent and answers its
/// requests as the test policy.
struct Far {
    session: zenoh::Session,
    watched: Arc<Mutex<Watched>>,
    seen: Arc<Mutex<Seen>>,
    _sub: zenoh::pubsub::Subscriber<()>,
    _q: zenoh::query::Queryable<()>,
}

impl std::ops::Deref for Far {
    type Target = zenoh::Session;
    fn deref(&self) -> &zenoh::Session {
        &self.session
    }
}

/// Connects to the agent listening on `port`, watches `robot`, answers as `behaviour` says and
/// waits for the agent's first status.
fn far_side(
    robot: &str,
    port: u16,
    t0_ns: u64,
    behaviour: impl Fn(u64) -> Behaviour + Send + Sync + 'static,
) -> Far {
    let session = peer(port);
    let (_sub, watched) = watch(&session, robot);
    let (_q, seen) = responder(&session, t0_ns, behaviour);
    wait_for("the agent's status", Duration::from_secs(10), || {
        !watched.lock().unwrap().statuses.is_empty()
    });
    Far {
        session,
        watched,
        seen,
        _sub,
        _q,
    }
}

#[test]
fn the_agent_executes_policy_chunks_and_publishes_every_key() {
    let robot = "zt_main";
    let port = free_local_port().unwrap();
    let t0 = schemas::time::now_ns();
    let agent = start_agent(robot, port, "");
    let far = far_side(robot, port, t0, |_| Behaviour::Answer);
    let (watched, seen) = (&far.watched, &far.seen);
    assert!(alive(&far, robot), "liveliness token");

    let instruction = Instruction {
        header: Some(HeaderSource::new("console").next()),
        instruction_id: 7,
        text: "lift the red cube with the left arm".into(),
    };
    publish(&far, keys::instruction(robot).unwrap(), &instruction);
    std::thread::sleep(Duration::from_millis(100));
    control(&far, robot, ControlCommand::Start);
    let start = Instant::now();
    wait_for("chunk-driven commands", Duration::from_secs(10), || {
        watched
            .lock()
            .unwrap()
            .commands
            .iter()
            .filter(|c| c.source == CommandSource::Chunk as i32)
            .count()
            > 60
    });
    let run_time = start.elapsed();

    // Undecodable control bytes are counted and reported, and the agent carries on.
    far.put(keys::control(robot).unwrap(), vec![0xff, 0x01, 0x02])
        .encoding(codec::encoding::<Control>())
        .wait()
        .unwrap();
    far.put(keys::instruction(robot).unwrap(), b"text".to_vec())
        .wait()
        .unwrap();
    wait_for("decode error counters", Duration::from_secs(5), || {
        agent.counter("decode_error.control.malformed") == 1
            && agent.counter("decode_error.instruction.wrong_type") == 1
    });

    let e = aloha();
    let home: Vec<f32> = e
        .joints
        .iter()
        .map(|j| j.state_to_command(j.home))
        .collect();
    {
        let w = watched.lock().unwrap();
        let s = seen.lock().unwrap();
        // Requests are self-contained: state, instruction, two frames of every camera.
        let req = s.requests.last().unwrap();
        assert_eq!(req.embodiment, "agilex_aloha");
        assert_eq!(req.state.len(), 14);
        assert_eq!(req.control_hz, 25.0);
        assert_eq!(req.instruction_id, 7);
        assert_eq!(req.instruction, instruction.text);
        assert_eq!(req.episode_id, 1);
        assert_eq!(req.images.len(), 6);
        for cam in ["exterior", "right_wrist", "left_wrist"] {
            let mut idx: Vec<u32> = req
                .images
                .iter()
                .filter(|i| i.camera == cam)
                .map(|i| i.history_index)
                .collect();
            idx.sort();
            assert_eq!(idx, [0, 1], "{cam}");
        }
        let newest = req
            .images
            .iter()
            .find(|i| i.history_index == 1 && !i.missing)
            .unwrap();
        let mut dec = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(&newest.data));
        dec.decode().unwrap();
        assert_eq!(dec.dimensions(), Some((160, 120)));

        // Every key the agent owns was published.
        for suffix in [
            "cam/exterior",
            "cam/right_wrist",
            "cam/left_wrist",
            "joint_state",
            "command",
            "chunk",
            "status",
            "events",
        ] {
            assert!(
                w.keys.contains(&format!("rdt/{robot}/{suffix}")),
                "missing {suffix}; saw {:?}",
                w.keys
            );
        }
        assert!(w.states > 50);
        // Frames are real JPEGs with increasing sequence numbers per camera.
        let ext: Vec<&(String, Vec<u8>, u64)> =
            w.frames.iter().filter(|f| f.0 == "exterior").collect();
        assert!(ext.len() >= 5, "{} frames", ext.len());
        assert!(ext.windows(2).all(|p| p[1].2 > p[0].2));
        let mut dec = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(&ext.last().unwrap().1));
        dec.decode().unwrap();

        // Executed commands come from answered requests and follow the policy's sine.
        let chunk_cmds: Vec<&JointCommand> = w
            .commands
            .iter()
            .filter(|c| c.source == CommandSource::Chunk as i32)
            .collect();
        for c in &chunk_cmds {
            assert!(
                s.answered.contains(&c.request_id),
                "command from unanswered request {}",
                c.request_id
            );
        }
        // Skip the first second: the crossfade from the held pose onto the sine.
        let first_stamp = chunk_cmds[0].header.as_ref().unwrap().stamp_ns;
        let mut checked = 0;
        for c in chunk_cmds
            .iter()
            .filter(|c| c.header.as_ref().unwrap().stamp_ns > first_stamp + 1_000_000_000)
        {
            let t = c.header.as_ref().unwrap().stamp_ns;
            for j in [0usize, 1, 7, 9] {
                let expected = sine(&home, t0, t, j);
                assert!(
                    (c.position[j] - expected).abs() < 0.02,
                    "joint {j}: {} vs {expected}",
                    c.position[j]
                );
            }
            checked += 1;
        }
        assert!(
            checked > 20,
            "only {checked} commands checked after {run_time:?}"
        );
        assert!(w
            .events
            .iter()
            .any(|e| e.kind == EventKind::ModeChange as i32 && e.reason == "running"));
        assert!(w
            .events
            .iter()
            .any(|e| e.kind == EventKind::BadMessage as i32 && e.reason == "malformed"));
    }
    let status = agent.status();
    assert_eq!(status.mode, Mode::Running as i32);
    assert_eq!(status.instruction_id, 7);
    assert!(status.chunks_accepted >= 1);
    assert_eq!(status.requests_failed, 0);
    assert!(
        status.loop_hz > 20.0 && status.loop_hz < 30.0,
        "{}",
        status.loop_hz
    );

    // E-stop: latched, holding the measured pose; start is refused until reset.
    control(&far, robot, ControlCommand::Estop);
    wait_for("estop", Duration::from_secs(5), || {
        agent.status().mode == Mode::Estop as i32
    });
    let n = watched.lock().unwrap().commands.len();
    wait_for("estop commands", Duration::from_secs(5), || {
        watched.lock().unwrap().commands.len() > n + 5
    });
    {
        // Every command from the first e-stop one on holds for the e-stop, and none moves a
        // joint faster than the embodiment file allows (the hold is velocity-clamped too).
        let w = watched.lock().unwrap();
        let first = w
            .commands
            .iter()
            .position(|c| c.source == CommandSource::Estop as i32)
            .unwrap();
        assert!(w.commands.len() > first + 5);
        let steps: Vec<f32> = e
            .joints
            .iter()
            .map(|j| j.command_velocity_max() / 25.0)
            .collect();
        for pair in w.commands[first.saturating_sub(1)..].windows(2) {
            assert_eq!(
                pair[1].source,
                CommandSource::Estop as i32,
                "after the e-stop"
            );
            for (j, ((a, b), s)) in pair[0]
                .position
                .iter()
                .zip(&pair[1].position)
                .zip(&steps)
                .enumerate()
            {
                assert!(
                    (b - a).abs() <= s * 1.0001,
                    "joint {j}: {a} -> {b} in one tick"
                );
            }
        }
    }
    control(&far, robot, ControlCommand::Start);
    wait_for("refused start", Duration::from_secs(5), || {
        agent.counter("control_refused.start") == 1
    });
    assert!(agent.status().estop_latched);
    control(&far, robot, ControlCommand::Reset);
    wait_for("idle after reset", Duration::from_secs(5), || {
        let s = agent.status();
        s.mode == Mode::Idle as i32 && !s.estop_latched
    });

    agent.stop();
    assert!(
        !alive(&far, robot),
        "the liveliness token goes with the agent"
    );
}

#[test]
fn failed_and_timed_out_requests_are_retried_and_late_replies_never_run() {
    let robot = "zt_fail";
    let port = free_local_port().unwrap();
    let t0 = schemas::time::now_ns();
    let agent = start_agent(
        robot,
        port,
        "timeout_ms = 300\nretry_backoff_ms = 100\ninitial_rtt_ms = 200\n",
    );
    let far = far_side(robot, port, t0, |id| match id {
        1 => Behaviour::Refuse,
        2 => Behaviour::AnswerLate(Duration::from_millis(700)),
        _ => Behaviour::Answer,
    });
    let (watched, seen) = (&far.watched, &far.seen);
    control(&far, robot, ControlCommand::Start);
    wait_for("a chunk from a retry", Duration::from_secs(10), || {
        agent.status().chunks_accepted >= 2
    });
    // Let the late reply to request 2 arrive (700 ms after it was asked).
    std::thread::sleep(Duration::from_millis(800));

    assert_eq!(agent.counter("policy_error.overloaded"), 1);
    assert!(
        agent.counter("request_timed_out") >= 1,
        "{:?} {:?}",
        agent.counters(),
        watched
            .lock()
            .unwrap()
            .events
            .iter()
            .map(|e| &e.message)
            .collect::<Vec<_>>()
    );
    let status = agent.status();
    assert!(
        status.requests_failed >= 1 && status.requests_timed_out >= 1,
        "{status:?}"
    );
    assert!(
        status.starved_ticks > 0,
        "the queue ran empty while the first requests failed"
    );
    let w = watched.lock().unwrap();
    assert!(
        w.commands.iter().all(|c| c.request_id != 2),
        "a reply to an abandoned request was executed"
    );
    assert!(w
        .commands
        .iter()
        .any(|c| c.request_id >= 3 && c.source == CommandSource::Chunk as i32));
    assert!(w
        .events
        .iter()
        .any(|e| e.kind == EventKind::RequestFailed as i32 && e.reason == "policy_error"));
    assert!(w
        .events
        .iter()
        .any(|e| e.kind == EventKind::RequestFailed as i32 && e.reason == "timeout"));
    assert!(w
        .events
        .iter()
        .any(|e| e.kind == EventKind::Starvation as i32));
    assert!(seen.lock().unwrap().requests.len() >= 3);
    drop(w);
    agent.stop();
}

/// A robot whose joints cannot be read at first (a driver still connecting).
struct SlowStartRobot {
    embodiment: Embodiment,
    failures_left: Mutex<u32>,
    pose: Vec<f32>,
    commands: Mutex<Vec<(u32, Vec<f32>)>>,
    reads: Mutex<u32>,
}

impl robot_agent::robot::Robot for SlowStartRobot {
    fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }
    fn read_state(
        &self,
    ) -> Result<robot_agent::robot::JointReading, robot_agent::robot::RobotError> {
        *self.reads.lock().unwrap() += 1;
        let mut left = self.failures_left.lock().unwrap();
        if *left > 0 {
            *left -= 1;
            return Err(robot_agent::robot::RobotError::Hardware(
                "CAN bus not up yet".into(),
            ));
        }
        Ok(robot_agent::robot::JointReading {
            positions: self.pose.clone(),
            velocities: vec![0.0; 14],
            stamp_ns: robot_agent::clock::now_ns(),
        })
    }
    fn command(&self, targets: &[f32]) -> Result<(), robot_agent::robot::RobotError> {
        let reads = *self.reads.lock().unwrap();
        self.commands
            .lock()
            .unwrap()
            .push((reads, targets.to_vec()));
        Ok(())
    }
    fn capture(
        &self,
        camera: &str,
    ) -> Result<robot_agent::robot::CameraFrame, robot_agent::robot::RobotError> {
        let raster = robot_agent::sim::render::Raster::new(32, 24);
        let mut jpeg = Vec::new();
        robot_agent::sim::render::encode_jpeg(&raster, 80, &mut jpeg).unwrap();
        Ok(robot_agent::robot::CameraFrame {
            camera: camera.to_string(),
            jpeg,
            width: 32,
            height: 24,
            stamp_ns: robot_agent::clock::now_ns(),
        })
    }
}

#[test]
fn a_robot_is_never_commanded_before_its_joints_are_read() {
    let port = free_local_port().unwrap();
    let embodiment = aloha();
    // Away from home, so a command toward home would show.
    let mut pose = embodiment.home_state();
    pose[0] = 0.4;
    pose[8] = 1.0;
    let robot = Arc::new(SlowStartRobot {
        embodiment,
        failures_left: Mutex::new(10),
        pose: pose.clone(),
        commands: Mutex::new(Vec::new()),
        reads: Mutex::new(0),
    });
    let text = "robot_id = \"zt_slow\"\nautostart = true\n[backend]\nkind = \"sim\"\n";
    let mut config = AgentConfig::from_toml(text, Path::new("test.toml")).unwrap();
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);
    let agent = Agent::start_with_robot(config, robot.clone()).unwrap();
    wait_for("commands", Duration::from_secs(10), || {
        robot.commands.lock().unwrap().len() >= 10
    });
    assert_eq!(agent.counter("robot_error.read_state"), 10);
    // Two of the failed reads happen before the first tick (start-up and autostart).
    assert!(
        agent.counter("tick_without_state") >= 7,
        "{:?}",
        agent.counters()
    );
    let commands = robot.commands.lock().unwrap().clone();
    let e = aloha();
    let held: Vec<f32> = e
        .joints
        .iter()
        .zip(&pose)
        .map(|(j, &p)| j.state_to_command(p))
        .collect();
    for (reads, c) in &commands {
        assert!(
            *reads > 10,
            "commanded after only {reads} reads (10 failed)"
        );
        assert_eq!(c, &held, "the first commands hold the measured pose");
    }
    agent.stop();
}

/// Expert mode through the real loop: the instruction typed on the console's key picks the
/// goal (unknown text keeps it, with a warning), the sim's expert drives the joints through the
/// safety filter, no policy is asked, and the outcome reaches status and events.
#[test]
fn expert_mode_follows_the_typed_instruction_to_a_reported_success() {
    use robot_agent::sim::scene::{CubeColor, Side};
    use robot_agent::sim::{tasks::Task, SimConfig, SimRobot};

    let port = free_local_port().unwrap();
    let text = r#"robot_id = "expert1"
[backend]
kind = "sim"
task = "lift_red_left"
seed = 6
width = 160
height = 120
expert = true
[cameras]
rate_hz = 10.0
"#;
    let mut config = AgentConfig::from_toml(text, Path::new("test.toml")).unwrap();
    config.zenoh = ZenohSettings::loopback(Some(port), &[]);
    let sim = Arc::new(
        SimRobot::new(
            aloha(),
            SimConfig {
                task: Task::LiftRedLeft,
                seed: 6,
                width: 160,
                height: 120,
                ..SimConfig::default()
            },
        )
        .unwrap(),
    );
    let agent = Agent::start_with_robot(config, sim.clone()).unwrap();
    let session = peer(port);
    let (_sub, watched) = watch(&session, "expert1");
    wait_for("the agent", Duration::from_secs(10), || {
        alive(&session, "expert1")
    });
    let instruct = |id: u64, text: &str| {
        let msg = Instruction {
            header: Some(HeaderSource::new("console").next()),
            instruction_id: id,
            text: text.into(),
        };
        publish(&session, keys::instruction("expert1").unwrap(), &msg);
    };
    instruct(1, "dance");
    wait_for(
        "the unscored-instruction warning",
        Duration::from_secs(5),
        || {
            watched
                .lock()
                .unwrap()
                .events
                .iter()
                .any(|e| e.reason == "instruction_unscored")
        },
    );
    assert_eq!(sim.task(), Task::LiftRedLeft, "unknown text keeps the goal");
    instruct(2, "Lift the blue cube with the right arm");
    wait_for("the task switch", Duration::from_secs(5), || {
        sim.task() == Task::LiftBlueRight
    });
    control(&session, "expert1", ControlCommand::Start);
    wait_for("success in status", Duration::from_secs(20), || {
        agent.status().outcome == "success"
    });
    sim.with_world(|w| {
        let blue = w.cube(CubeColor::Blue).unwrap();
        assert!(blue.held_by(Side::Right) && !blue.held_by(Side::Left));
    });
    wait_for("the success event", Duration::from_secs(5), || {
        watched
            .lock()
            .unwrap()
            .events
            .iter()
            .any(|e| e.kind == EventKind::TaskSuccess as i32)
    });
    let status = agent.status();
    assert_eq!(status.requests_sent, 0, "expert mode asks no policy");
    assert!(status.task_success);
    let w = watched.lock().unwrap();
    let expert = w
        .commands
        .iter()
        .filter(|c| c.source == CommandSource::Expert as i32)
        .count();
    assert!(expert > 25, "{expert} expert commands");
    assert!(!w.keys.iter().any(|k| k.ends_with("/chunk")));
    assert!(!w
        .events
        .iter()
        .any(|e| e.kind == EventKind::TaskFailure as i32));
    drop(w);
    agent.stop();
}

/// The host's wall clock plus an offset the test steps, as NTP or `date -s` would.
#[derive(Default)]
struct SteppedWall {
    offset_ns: AtomicI64,
}

impl Clock for SteppedWall {
    fn now_ns(&self) -> u64 {
        let offset = self.offset_ns.load(Ordering::SeqCst);
        schemas::time::now_ns().saturating_add_signed(offset)
    }
}

#[test]
fn a_wall_clock_step_neither_stalls_nor_skips_the_chunk_schedule() {
    let robot = "zt_clock";
    let port = free_local_port().unwrap();
    let t0 = schemas::time::now_ns();
    let config = agent_config(robot, port, "");
    let sim = robot_agent::backend::robot_from_config(&config, &aloha()).unwrap();
    let wall = Arc::new(SteppedWall::default());
    let clocks = AgentClocks {
        timeline: Arc::new(MonotonicClock),
        wall: wall.clone(),
    };
    let agent = Agent::start_with_clocks(config, sim, clocks).unwrap();
    let far = far_side(robot, port, t0, |_| Behaviour::Answer);
    let (watched, _seen) = (&far.watched, &far.seen);
    control(&far, robot, ControlCommand::Start);
    wait_for("chunks executing", Duration::from_secs(10), || {
        agent.status().chunks_accepted >= 2
    });
    // Each step: the next two seconds must run chunk actions tick after tick as before. With
    // the loop on the wall clock, a step back made every due time look 30 s away (the robot
    // held and asked for nothing) and a step forward made every queued action overdue.
    for (i, step_s) in [-30.0f64, 3601.3].into_iter().enumerate() {
        let mark = watched.lock().unwrap().commands.len();
        let starved_before = agent.status().starved_ticks;
        wall.offset_ns
            .fetch_add((step_s * 1e9) as i64, Ordering::SeqCst);
        std::thread::sleep(Duration::from_secs(2));
        let w = watched.lock().unwrap();
        let after = &w.commands[mark..];
        let from_chunks = after
            .iter()
            .filter(|c| c.source == CommandSource::Chunk as i32)
            .count();
        // 25 Hz for 2 s is 50 ticks; allow for a slow machine, not for a stall.
        assert!(
            after.len() >= 35 && from_chunks * 10 >= after.len() * 9,
            "step {step_s} s: {from_chunks} of {} commands after it came from chunks",
            after.len()
        );
        // No skip: consecutive chunk commands stay on the sine (its steepest slope is
        // 2 pi f A = 0.157 rad/s, 6.3 mrad per 40 ms tick).
        let joint0: Vec<f32> = after
            .iter()
            .filter(|c| c.source == CommandSource::Chunk as i32)
            .map(|c| c.position[0])
            .collect();
        let worst = joint0
            .windows(2)
            .map(|p| (p[1] - p[0]).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 0.02,
            "step {step_s} s: joint 0 moved {worst} rad in one tick"
        );
        let steps_seen = w
            .events
            .iter()
            .filter(|e| e.kind == EventKind::ClockStep as i32)
            .count();
        assert_eq!(steps_seen, i + 1, "one ClockStep event per step");
        drop(w);
        assert_eq!(agent.counter("clock.wall_step"), i as u64 + 1);
        assert!(
            agent.status().starved_ticks <= starved_before + 2,
            "step {step_s} s starved the robot"
        );
    }
    agent.stop();
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// Issue 12 item 18: pause, resume, stop and home through the real loop, not only the mode
/// table. The responder's sine keeps the arm moving, so a hold that drifts, a chunk action
/// after a stop, or a homing step beyond the embodiment's velocity limit shows.
#[test]
fn pause_resume_stop_and_home_run_through_the_control_loop() {
    let robot = "zt_modes";
    let port = free_local_port().unwrap();
    let t0 = schemas::time::now_ns();
    let agent = start_agent(robot, port, "");
    let far = far_side(robot, port, t0, |_| Behaviour::Answer);
    let (watched, _seen) = (&far.watched, &far.seen);
    let e = aloha();
    let home: Vec<f32> = e
        .joints
        .iter()
        .map(|j| j.state_to_command(j.home))
        .collect();
    // The shipped homing speed (half of each joint's velocity limit), per tick.
    let homing_steps: Vec<f32> = e
        .joints
        .iter()
        .map(|j| 0.5 * j.command_velocity_max() / e.control_hz as f32)
        .collect();
    let in_mode = |m: Mode| agent.status().mode == m as i32;
    let mark = || watched.lock().unwrap().commands.len();
    let since = |m: usize| watched.lock().unwrap().commands[m..].to_vec();
    let from_chunks_since = |m: usize| {
        since(m)
            .iter()
            .filter(|c| c.source == CommandSource::Chunk as i32)
            .count()
    };

    control(&far, robot, ControlCommand::Start);
    wait_for("chunk actions", Duration::from_secs(10), || {
        from_chunks_since(0) >= 10
    });
    // Paused and stopped, the arm holds exactly where it was.
    for (command, mode) in [
        (ControlCommand::Pause, Mode::Paused),
        (ControlCommand::Resume, Mode::Running),
        (ControlCommand::Stop, Mode::Stopped),
    ] {
        if command == ControlCommand::Stop {
            // Stop where the sine has taken the arm well off home, so that homing has a way
            // to go.
            wait_for("the arm off home", Duration::from_secs(10), || {
                let last = since(mark() - 1)[0].position.clone();
                max_diff(&last, &home) > 0.05
            });
        }
        control(&far, robot, command);
        wait_for(&format!("{mode:?}"), Duration::from_secs(5), || {
            in_mode(mode)
        });
        let m = mark();
        if mode == Mode::Running {
            wait_for("chunk actions after resume", Duration::from_secs(5), || {
                from_chunks_since(m) >= 5
            });
            continue;
        }
        std::thread::sleep(Duration::from_millis(600));
        let held = since(m);
        assert!(held.len() >= 10, "{mode:?}: only {} commands", held.len());
        for c in &held {
            assert_eq!(c.source, CommandSource::Hold as i32, "{mode:?}: {c:?}");
            assert_eq!(c.position, held[0].position, "{mode:?}: the hold moved");
        }
    }
    // Home: from where the sine left the arm, velocity-limited steps to the home pose, then idle.
    let stopped_at = since(mark() - 1)[0].position.clone();
    let off = max_diff(&stopped_at, &home);
    assert!(
        off > 0.04,
        "the arm stopped near home ({off}); nothing to test"
    );
    let m = mark();
    control(&far, robot, ControlCommand::Home);
    wait_for("home reached (idle)", Duration::from_secs(15), || {
        in_mode(Mode::Idle)
    });
    let homing: Vec<Vec<f32>> = std::iter::once(stopped_at)
        .chain(
            since(m)
                .into_iter()
                .filter(|c| c.source == CommandSource::Home as i32)
                .map(|c| c.position),
        )
        .collect();
    assert!(homing.len() > 2, "no homing commands");
    for (n, w) in homing.windows(2).enumerate() {
        for (j, ((a, b), s)) in w[0].iter().zip(&w[1]).zip(&homing_steps).enumerate() {
            assert!(
                (b - a).abs() <= s * 1.0001 + 1e-6,
                "homing step {n}: joint {j} moved {a} -> {b}, limit {s} per tick"
            );
        }
    }
    let last = homing.last().unwrap();
    for (j, (a, h)) in last.iter().zip(&home).enumerate() {
        assert!((a - h).abs() <= 1e-4, "joint {j} ended at {a}, home {h}");
    }
    agent.stop();
}

/// `blend = "rtc"`: requests carry the queue as a committed prefix (the queued sine, resampled
/// on the request's own tick grid, in the unified space); a service that ignores prefixes
/// answers from tick 0 and is still executed.
#[test]
fn rtc_requests_carry_the_queue_as_a_committed_prefix() {
    let robot = "zt_rtc";
    let port = free_local_port().unwrap();
    let t0 = schemas::time::now_ns();
    let agent = start_agent(robot, port, "[executor]\nblend = \"rtc\"");
    let far = far_side(robot, port, t0, |_| Behaviour::Answer);
    let instruction = Instruction {
        header: Some(HeaderSource::new("console").next()),
        instruction_id: 1,
        text: "lift the red cube with the left arm".into(),
    };
    publish(&far, keys::instruction(robot).unwrap(), &instruction);
    std::thread::sleep(Duration::from_millis(100));
    control(&far, robot, ControlCommand::Start);
    wait_for("three requests", Duration::from_secs(15), || {
        far.seen.lock().unwrap().requests.len() >= 3
    });
    let requests = far.seen.lock().unwrap().requests.clone();
    assert_eq!(
        requests[0].prefix_steps, 0,
        "the first request finds the queue empty"
    );
    let e = aloha();
    let home: Vec<f32> = e
        .joints
        .iter()
        .map(|j| j.state_to_command(j.home))
        .collect();
    let r = &requests[2];
    let steps = r.prefix_steps as usize;
    assert!(
        steps >= 4,
        "the queue left when the request went out: {steps}"
    );
    assert_eq!(r.prefix.len(), steps * 128);
    // The planned round trip (plus a tick) is committed, at most the whole prefix.
    assert!(
        (1..=steps as u32).contains(&r.committed_steps),
        "{}",
        r.committed_steps
    );
    // Step 0 may precede the queue (the tick just took that action) and the last step may be
    // past its end: the steps between are the queue itself.
    for j in [0usize, 3, 8] {
        let slot = e.joints[j].slot;
        for k in [1, steps / 2, steps - 2] {
            let due = r.state_stamp_ns + (k as f64 * 1e9 / 25.0) as u64;
            let want = sine(&home, t0, due, j) / e.joints[j].action_scale;
            let got = r.prefix[k * 128 + slot];
            assert!(
                (got - want).abs() < 2e-3,
                "joint {j} step {k}: {got} vs {want}"
            );
        }
    }
    wait_for(
        "replies from tick 0 accepted",
        Duration::from_secs(5),
        || agent.counter("chunk_accepted") >= 3,
    );
    assert_eq!(agent.counter("reply_mismatch.first_tick"), 0);
}
