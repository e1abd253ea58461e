//! Shared parts of the recorder tests: loopback Zenoh peers, one message of every type on its
//! key, and a descriptor-based decoder that uses nothing but a file's schema.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use foxglove::messages::CompressedImage;
use operator_console::bench_record::{camera_frame, synthetic_jpeg};
use prost_reflect::{DescriptorPool, DynamicMessage};
use schemas::codec::{self, WireMessage};
use schemas::keys;
use schemas::messages::*;
use zenoh::Wait;

pub const ROBOT: &str = "r1";
pub const SERVICE: &str = "gpu-0";

/// A peer on loopback with scouting off.
pub fn peer(listen: Option<u16>, connect: &[u16]) -> zenoh::Session {
    let listen: Vec<String> = listen
        .map(|p| format!("\"tcp/127.0.0.1:{p}\""))
        .into_iter()
        .collect();
    let connect: Vec<String> = connect
        .iter()
        .map(|p| format!("\"tcp/127.0.0.1:{p}\""))
        .collect();
    let json = format!(
        r#"{{mode: "peer", listen: {{endpoints: [{}]}}, connect: {{endpoints: [{}]}},
            scouting: {{multicast: {{enabled: false}}, gossip: {{enabled: false}}}}}}"#,
        listen.join(","),
        connect.join(",")
    );
    zenoh::open(zenoh::Config::from_json5(&json).unwrap())
        .wait()
        .unwrap()
}

/// One message as it goes on the wire.
#[derive(Debug, Clone)]
pub struct WireSample {
    pub key: String,
    pub type_name: &'static str,
    pub payload: Vec<u8>,
    pub attachment: Option<Vec<u8>>,
    pub seq: u64,
    pub stamp_ns: u64,
}

fn sample<M: WireMessage>(key: String, msg: &M, header: &Header) -> WireSample {
    WireSample {
        key,
        type_name: M::TYPE_NAME,
        payload: codec::encode(msg),
        attachment: None,
        seq: header.seq,
        stamp_ns: header.stamp_ns,
    }
}

/// `rounds` messages of every type the system publishes, on their keys, in a plausible order.
pub fn session_messages(rounds: u64) -> Vec<WireSample> {
    let h = |seq: u64| Header::new(ROBOT, seq, schemas::time::now_ns());
    let names: Vec<String> = ["left_waist", "left_gripper", "right_waist", "right_gripper"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let jpeg = synthetic_jpeg(640, 480, 7).unwrap();
    let mut out = Vec::new();
    for r in 1..=rounds {
        for camera in ["exterior", "left_wrist", "right_wrist"] {
            let header = h(r);
            let frame = camera_frame(jpeg.clone(), camera, header.stamp_ns);
            let mut s =
                sample::<CompressedImage>(keys::camera(ROBOT, camera).unwrap(), &frame, &header);
            s.attachment = Some(codec::frame_attachment(&header));
            out.push(s);
        }
        let header = h(r);
        out.push(sample(
            keys::joint_state(ROBOT).unwrap(),
            &JointState {
                header: Some(header.clone()),
                names: names.clone(),
                position: vec![0.1 * r as f32, 0.5, -0.2, 0.9],
                velocity: vec![0.0; 4],
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::command(ROBOT).unwrap(),
            &JointCommand {
                header: Some(header.clone()),
                names: names.clone(),
                position: vec![0.1 * r as f32 + 0.01, 0.5, -0.2, 0.9],
                source: CommandSource::Chunk as i32,
                request_id: r,
                clamped: r == 2,
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::chunk(ROBOT).unwrap(),
            &ActionChunk {
                header: Some(header.clone()),
                request_id: r,
                model_id: "rdt-170m".into(),
                service_id: SERVICE.into(),
                trained: false,
                steps: 2,
                dims: 4,
                values: vec![0.25; 8],
                state_stamp_ns: header.stamp_ns - 120_000_000,
                control_hz: 25.0,
                instruction_id: 1,
                episode_id: 1,
                timings: Some(StageTimings {
                    total_ns: 80_000_000,
                    ..Default::default()
                }),
                batch_size: 1,
                ..Default::default()
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::status(ROBOT).unwrap(),
            &AgentStatus {
                header: Some(header.clone()),
                mode: Mode::Running as i32,
                embodiment: "agilex_aloha".into(),
                rate_hz: 25.0,
                queue_depth: 10 + r as u32,
                ticks: 100 * r,
                starved_ticks: r,
                ..Default::default()
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::events(ROBOT).unwrap(),
            &Event {
                header: Some(header.clone()),
                kind: EventKind::SafetyClamp as i32,
                severity: Severity::Warning as i32,
                message: format!("clamp {r}"),
                joint: "left_waist".into(),
                reason: "velocity".into(),
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::policy_status(SERVICE).unwrap(),
            &PolicyStatus {
                header: Some(Header {
                    robot_id: String::new(),
                    ..header.clone()
                }),
                service_id: SERVICE.into(),
                model_id: "rdt-170m".into(),
                device: "cpu".into(),
                dtype: "f32".into(),
                trained: false,
                max_batch: 4,
                ..Default::default()
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::instruction(ROBOT).unwrap(),
            &Instruction {
                header: Some(header.clone()),
                instruction_id: r,
                text: format!("pour water, take {r}"),
            },
            &header,
        ));
        let header = h(r);
        out.push(sample(
            keys::control(ROBOT).unwrap(),
            &Control {
                header: Some(header.clone()),
                command: ControlCommand::Start as i32,
            },
            &header,
        ));
    }
    out
}

/// Publishers for every key of `samples`, each with its type's encoding, once the other side
/// has subscribed (so nothing is published into the void).
pub fn publishers(
    session: &zenoh::Session,
    samples: &[WireSample],
) -> BTreeMap<String, zenoh::pubsub::Publisher<'static>> {
    let mut out = BTreeMap::new();
    for s in samples {
        if out.contains_key(&s.key) {
            continue;
        }
        let p = session
            .declare_publisher(s.key.clone())
            .encoding(operator_console::record::ingest::expected_encoding(
                s.type_name,
            ))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        out.insert(s.key.clone(), p);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while !out
        .values()
        .all(|p| p.matching_status().wait().unwrap().matching())
    {
        assert!(Instant::now() < deadline, "no subscriber matched in 10 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    out
}

pub fn publish(publishers: &BTreeMap<String, zenoh::pubsub::Publisher<'static>>, s: &WireSample) {
    let mut put = publishers[&s.key].put(s.payload.clone());
    if let Some(a) = &s.attachment {
        put = put.attachment(a.clone());
    }
    put.wait().unwrap();
}

/// Polls `cond` for up to `secs` seconds.
pub fn wait_until(secs: u64, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while Instant::now() < deadline {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    cond()
}

/// Decodes `data` with nothing but the schema stored in the file; fails if the schema does not
/// describe every byte (unknown fields) or names a message the descriptor set lacks.
pub fn decode_with_file_schema(schema: &mcap::Schema<'_>, data: &[u8]) -> DynamicMessage {
    assert_eq!(
        schema.encoding, "protobuf",
        "schema encoding of {}",
        schema.name
    );
    let pool = DescriptorPool::decode(schema.data.as_ref())
        .unwrap_or_else(|e| panic!("schema {} is not a FileDescriptorSet: {e}", schema.name));
    let desc = pool
        .get_message_by_name(&schema.name)
        .unwrap_or_else(|| panic!("descriptor set lacks {}", schema.name));
    let msg = DynamicMessage::decode(desc, data)
        .unwrap_or_else(|e| panic!("{} does not decode: {e}", schema.name));
    assert_eq!(
        msg.unknown_fields().count(),
        0,
        "{}: bytes outside the schema",
        schema.name
    );
    msg
}

/// Runs the independent Python reader on `file`; `None` when Python or its `mcap` packages are
/// missing (reported through the harness's skip, which fails on CI unless allowed).
pub fn python_read(file: &std::path::Path) -> Option<serde_json::Value> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/read_mcap.py");
    let probe = std::process::Command::new("python3")
        .args(["-c", "import mcap, mcap_protobuf"])
        .output();
    let available = matches!(&probe, Ok(o) if o.status.success());
    if !available {
        let why = match probe {
            Ok(o) => String::from_utf8_lossy(&o.stderr).into_owned(),
            Err(e) => format!("python3: {e}"),
        };
        let why = format!(
            "the independent Python reader needs `pip install mcap mcap-protobuf-support` ({})",
            why.trim()
        );
        if let Err(refused) = integration_tests::stack::skip(&file.display().to_string(), &why) {
            panic!("{refused}");
        }
        return None;
    }
    let out = std::process::Command::new("python3")
        .arg(script)
        .arg(file)
        .output()
        .expect("running python3");
    assert!(
        out.status.success(),
        "python reader failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).expect("python reader prints one JSON object"))
}
