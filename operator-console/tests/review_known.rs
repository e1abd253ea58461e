//! `review` on a file whose contents are known exactly: counts, rates, round trips, starved
//! ticks, safety events, drops, instructions, and the PNG plots (decoded back to pixels).

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use operator_console::plot;
use operator_console::record::{metadata_names, ChunkPolicy, SessionWriter};
use operator_console::review::{review, JOINTS_PNG, QUEUE_DEPTH_PNG, ROUND_TRIP_PNG, SEAMS_PNG};
use schemas::codec::{self, WireMessage};
use schemas::keys;
use schemas::messages::*;

const T0: u64 = 1_700_000_000_000_000_000;
const MS: u64 = 1_000_000;
const R: &str = "r1";

struct Known {
    w: SessionWriter,
}

impl Known {
    fn put<M: WireMessage>(&mut self, key: &str, seq: u64, t: u64, msg: &M) {
        let ch = self.w.channel(key, M::TYPE_NAME).unwrap();
        self.w
            .write(ch, seq as u32, t, t, &codec::encode(msg))
            .unwrap();
    }
}

/// 10 s of a session: joint state and commands at 10 Hz (one state lost: seq 50), 5 chunks
/// with round trips 100..500 ms and 50 ms of service time, status at 1 Hz with 1 starved
/// tick per second, 2 clamps + 1 e-stop + 1 mode change, 2 instructions, 1 control.
fn write_known(path: &Path) {
    let mut k = Known {
        w: SessionWriter::create(path, ChunkPolicy::default()).unwrap(),
    };
    let names = vec!["left_waist".to_string(), "right_waist".to_string()];
    for i in 0..100u64 {
        let t = T0 + i * 100 * MS;
        if i != 49 {
            k.put(
                &keys::joint_state(R).unwrap(),
                i + 1,
                t,
                &JointState {
                    header: Some(Header::new(R, i + 1, t)),
                    names: names.clone(),
                    position: vec![i as f32 * 0.01, -(i as f32) * 0.01],
                    velocity: vec![],
                },
            );
        }
        k.put(
            &keys::command(R).unwrap(),
            i + 1,
            t + MS,
            &JointCommand {
                header: Some(Header::new(R, i + 1, t + MS)),
                names: names.clone(),
                position: vec![i as f32 * 0.01 + 0.05, -(i as f32) * 0.01],
                source: CommandSource::Chunk as i32,
                request_id: 1,
                clamped: i < 3,
            },
        );
        if i % 10 == 0 {
            let s = i / 10;
            k.put(
                &keys::status(R).unwrap(),
                s + 1,
                t + 2 * MS,
                &AgentStatus {
                    header: Some(Header::new(R, s + 1, t + 2 * MS)),
                    mode: Mode::Running as i32,
                    embodiment: "agilex_aloha".into(),
                    queue_depth: (s % 4) as u32 * 8,
                    ticks: 1000 + 250 * s,
                    starved_ticks: 7 + s,
                    safety_interventions: 2 * s,
                    chunks_accepted: s / 2,
                    rtt_p50_ms: 300.0,
                    rtt_p95_ms: 480.0,
                    instruction: if s < 5 {
                        "pick up the cup"
                    } else {
                        "pour water"
                    }
                    .into(),
                    instruction_id: if s < 5 { 1 } else { 2 },
                    ..Default::default()
                },
            );
        }
        if i % 20 == 10 {
            let c = i / 20 + 1; // 1..=5
            let accepted = t + 3 * MS;
            k.put(
                &keys::chunk(R).unwrap(),
                c,
                accepted,
                &ActionChunk {
                    header: Some(Header::new(R, c, accepted)),
                    request_id: c,
                    model_id: "rdt-1b".into(),
                    service_id: "gpu-0".into(),
                    trained: true,
                    steps: 1,
                    dims: 2,
                    values: vec![0.0, 0.0],
                    state_stamp_ns: accepted - c * 100 * MS,
                    control_hz: 10.0,
                    timings: Some(StageTimings {
                        total_ns: 50 * MS,
                        ..Default::default()
                    }),
                    ..Default::default()
                },
            );
        }
    }
    let events = [
        (1, 2_000, EventKind::SafetyClamp, "velocity clamp"),
        (2, 2_100, EventKind::SafetyClamp, "position clamp"),
        (3, 4_000, EventKind::ModeChange, "running"),
        (4, 6_000, EventKind::Estop, "operator e-stop"),
    ];
    for (seq, at, kind, text) in events {
        let t = T0 + at * MS + 5 * MS;
        k.put(
            &keys::events(R).unwrap(),
            seq,
            t,
            &Event {
                header: Some(Header::new(R, seq, t)),
                kind: kind as i32,
                severity: Severity::Warning as i32,
                message: text.into(),
                joint: String::new(),
                reason: String::new(),
            },
        );
    }
    for (seq, at, text) in [(1, 0, "pick up the cup"), (2, 5_000, "pour water")] {
        let t = T0 + at * MS + 4 * MS;
        k.put(
            &keys::instruction(R).unwrap(),
            seq,
            t,
            &Instruction {
                header: Some(Header::new(R, seq, t)),
                instruction_id: seq,
                text: text.into(),
            },
        );
    }
    let t = T0 + 500 * MS;
    k.put(
        &keys::control(R).unwrap(),
        1,
        t,
        &Control {
            header: Some(Header::new(R, 1, t)),
            command: ControlCommand::Start as i32,
        },
    );
    let mut rec = BTreeMap::new();
    rec.insert("dropped".to_string(), "3".to_string());
    rec.insert("rejected.malformed".to_string(), "2".to_string());
    k.w.metadata(metadata_names::RECORDING, rec).unwrap();
    k.w.finish().unwrap();
}

#[test]
fn review_of_a_known_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("known.mcap");
    write_known(&file);
    let plots = dir.path().join("plots");
    let r = review(&file, Some(&plots)).unwrap();

    assert!(r.complete);
    assert_eq!(r.start_ns, T0);
    // Last message: command at 9.9 s + 1 ms.
    assert!((r.duration_s - 9.901).abs() < 1e-6, "{}", r.duration_s);
    assert_eq!(r.messages, 99 + 100 + 10 + 5 + 4 + 2 + 1);
    let topic = |name: &str| r.topics.iter().find(|t| t.topic == name).unwrap();
    let js = topic("rdt/r1/joint_state");
    assert_eq!((js.count, js.sequence_gaps, js.decode_errors), (99, 1, 0));
    assert_eq!(js.type_name, "rdt.JointState");
    assert!((js.rate_hz - 98.0 / 9.9).abs() < 1e-6, "{}", js.rate_hz);
    let cmd = topic("rdt/r1/command");
    assert!((cmd.rate_hz - 10.0).abs() < 1e-9);
    assert_eq!(topic("rdt/r1/chunk").count, 5);

    let c = &r.chunks;
    assert_eq!(c.count, 5);
    let rtt = c.round_trip_ms.unwrap();
    assert_eq!((rtt.n, rtt.p50, rtt.p95, rtt.max), (5, 300.0, 500.0, 500.0));
    let service = c.service_ms.unwrap();
    assert_eq!((service.p50, service.max), (50.0, 50.0));
    let transport = c.transport_ms.unwrap();
    assert_eq!((transport.p50, transport.max), (250.0, 450.0));
    assert_eq!(c.without_round_trip, 0);
    assert_eq!(c.round_trip_source, ["agent_header"]);
    assert_eq!(c.agent_rtt_p95_ms, Some(480.0));
    assert_eq!(c.agent_chunks_accepted, 4);

    // Statuses at 0..9 s: ticks 1000 -> 3250, starved 7 -> 16, interventions 0 -> 18.
    assert_eq!(r.ticks, 2250);
    assert_eq!(r.starved_ticks, 9);
    assert_eq!(r.safety.interventions, 18);
    assert_eq!(r.safety.clamped_commands, 3);
    assert_eq!(r.safety.events_by_kind["safety_clamp"], 2);
    assert_eq!(r.safety.events_by_kind["mode_change"], 1);
    let safety: Vec<(&str, f64)> = r
        .safety
        .safety_events
        .iter()
        .map(|e| (e.what.as_str(), e.t_s))
        .collect();
    assert_eq!(safety.len(), 3, "{safety:?}");
    assert_eq!(safety[2].0, "estop");
    assert!((safety[2].1 - 6.005).abs() < 1e-9);

    assert_eq!(r.dropped.recorder_dropped, Some(3));
    assert_eq!(r.dropped.recorder_rejected["malformed"], 2);
    assert_eq!(r.dropped.sequence_gaps, 1);

    let instr: Vec<(&str, &str)> = r
        .instructions
        .iter()
        .map(|i| (i.what.as_str(), i.detail.as_str()))
        .collect();
    assert_eq!(instr, [("#1", "pick up the cup"), ("#2", "pour water")]);
    assert!((r.instructions[1].t_s - 5.004).abs() < 1e-9);
    let taken: Vec<(&str, &str)> = r
        .agent_instructions
        .iter()
        .map(|i| (i.what.as_str(), i.detail.as_str()))
        .collect();
    assert_eq!(taken, [("#1", "pick up the cup"), ("#2", "pour water")]);
    assert!((r.agent_instructions[1].t_s - 5.002).abs() < 1e-9);
    assert_eq!(r.controls[0].what, "start");

    let text = r.to_string();
    for needle in [
        "round trip  p50 300.0  p95 500.0  max 500.0 ms (n=5)",
        "ticks     2250 (9 starved)",
        "dropped   recorder 3, sequence gaps 1",
        "\"pour water\"",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in:\n{text}");
    }
    let json: serde_json::Value = serde_json::to_value(&r).unwrap();
    assert_eq!(json["chunks"]["round_trip_ms"]["p95"], 500.0);

    // Plots: valid PNGs whose pixels hold the series.
    assert_eq!(r.plots.len(), 4);
    let joints = decode_png(&plots.join(JOINTS_PNG));
    assert!(
        joints.has(plot::BLUE) && joints.has(plot::ORANGE),
        "measured and commanded lines"
    );
    assert_eq!(joints.width, 1120, "two joints side by side");
    assert!(decode_png(&plots.join(ROUND_TRIP_PNG)).has(plot::BLUE));
    assert!(decode_png(&plots.join(QUEUE_DEPTH_PNG)).has(plot::GREEN));
}

/// 4 s of 25 Hz commands on the AgileX arms from chunks that switch every 25 ticks; at the
/// second switch `left_joint1` jumps 0.05 rad (and a gripper 0.5, which is not a revolute joint
/// and must not count).
#[test]
fn seams_of_a_known_jump_are_measured_against_inside_chunks_and_plotted() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("seams.mcap");
    let mut k = Known {
        w: SessionWriter::create(&file, ChunkPolicy::default()).unwrap(),
    };
    let e = schemas::embodiment::Embodiment::builtin("agilex_aloha").unwrap();
    let names = e.joint_names();
    let joint1 = names.iter().position(|n| n == "left_joint1").unwrap();
    let gripper = names.iter().position(|n| n.contains("gripper")).unwrap();
    let period = 40 * MS;
    for i in 0..100u64 {
        let t = T0 + i * period;
        let mut position: Vec<f32> = (0..names.len())
            .map(|j| 0.2 * ((i as f32) * 0.04 + j as f32).sin())
            .collect();
        if i >= 50 {
            position[joint1] += 0.05;
            position[gripper] += 0.5;
        }
        k.put(
            &keys::command(R).unwrap(),
            i + 1,
            t,
            &JointCommand {
                header: Some(Header::new(R, i + 1, t)),
                names: names.clone(),
                position,
                source: CommandSource::Chunk as i32,
                request_id: 1 + i / 25,
                clamped: false,
            },
        );
        if i % 25 == 0 {
            k.put(
                &keys::status(R).unwrap(),
                i + 1,
                t,
                &AgentStatus {
                    header: Some(Header::new(R, i + 1, t)),
                    mode: Mode::Running as i32,
                    embodiment: "agilex_aloha".into(),
                    rate_hz: 25.0,
                    ..Default::default()
                },
            );
        }
    }
    k.w.finish().unwrap();
    let plots = dir.path().join("plots");
    let r = review(&file, Some(&plots)).unwrap();
    let seams = &r.seams.seams;
    assert_eq!(seams.len(), 3, "switches at ticks 25, 50, 75");
    let dt = 0.04f64;
    let expected = 2.0 * 0.05 / dt.powi(3);
    let jump = seams[1].motion;
    assert!(
        (jump.jerk_rad_s3 - expected).abs() < 0.05 * expected,
        "{jump:?} vs {expected} rad/s^3"
    );
    assert!(
        (jump.step_rad - 0.05).abs() < 0.01,
        "{jump:?}: the gripper does not count"
    );
    for smooth in [seams[0].motion, seams[2].motion] {
        assert!(smooth.jerk_rad_s3 < 0.05 * expected, "{smooth:?}");
    }
    let summary = r.seams.summary();
    assert!(summary.within_jerk_rad_s3.unwrap().max < 0.05 * expected);
    assert!(summary.jerk_p99_ratio.unwrap() > 20.0, "{summary:?}");
    let text = r.to_string();
    assert!(text.contains("seams     3 chunk switches"), "{text}");
    assert_eq!(r.plots.len(), 4);
    let png = decode_png(&plots.join(SEAMS_PNG));
    assert!(png.has(plot::RED) && png.has(plot::BLUE) && png.has(plot::ORANGE));
}

/// Chunks republished with the policy service's header (robot id empty, the service's clock):
/// the round trip ends at the first command that executes each chunk, on the robot's clock.
#[test]
fn round_trip_from_first_command_when_the_chunk_has_the_services_header() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("service-headers.mcap");
    let mut k = Known {
        w: SessionWriter::create(&file, ChunkPolicy::default()).unwrap(),
    };
    let service_clock = T0 - 3_600_000 * MS;
    let mut cmd_seq = 0;
    for r in 1..=4u64 {
        let state = T0 + r * 1_000 * MS;
        let t = state + 100 * MS;
        k.put(
            &keys::chunk(R).unwrap(),
            r,
            t,
            &ActionChunk {
                header: Some(Header::new("", r, service_clock + r * MS)),
                request_id: r,
                service_id: "gpu-0".into(),
                steps: 1,
                dims: 1,
                values: vec![0.0],
                state_stamp_ns: state,
                control_hz: 25.0,
                timings: Some(StageTimings {
                    total_ns: 100 * MS,
                    ..Default::default()
                }),
                ..Default::default()
            },
        );
        // Chunk 4 is never executed; a hold command in between carries no request.
        let commands: &[(u64, CommandSource, u64)] = if r < 4 {
            &[
                (0, CommandSource::Hold, 120),
                (r, CommandSource::Chunk, 150 + 50 * r),
                (r, CommandSource::Chunk, 190 + 50 * r),
            ]
        } else {
            &[(0, CommandSource::Hold, 120)]
        };
        for &(request_id, source, after_ms) in commands {
            cmd_seq += 1;
            let at = state + after_ms * MS;
            k.put(
                &keys::command(R).unwrap(),
                cmd_seq,
                at,
                &JointCommand {
                    header: Some(Header::new(R, cmd_seq, at)),
                    names: vec!["j".into()],
                    position: vec![0.0],
                    source: source as i32,
                    request_id,
                    clamped: false,
                },
            );
        }
    }
    k.w.finish().unwrap();
    let c = review(&file, None).unwrap().chunks;
    assert_eq!(c.count, 4);
    assert_eq!(c.round_trip_source, ["first_command"]);
    assert_eq!(c.without_round_trip, 1, "chunk 4 was never executed");
    let rtt = c.round_trip_ms.unwrap();
    assert_eq!((rtt.n, rtt.p50, rtt.max), (3, 250.0, 300.0));
    let transport = c.transport_ms.unwrap();
    assert_eq!((transport.p50, transport.max), (150.0, 200.0));
}

#[test]
fn review_cli_prints_json() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("known.mcap");
    write_known(&file);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_operator-console"))
        .arg("review")
        .arg(&file)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["starved_ticks"], 9);
    assert_eq!(v["chunks"]["count"], 5);
}

struct Png {
    width: u32,
    rgb: Vec<u8>,
}

impl Png {
    fn has(&self, c: plot::Rgb) -> bool {
        self.rgb.chunks(3).any(|p| p == [c.0, c.1, c.2])
    }
}

/// A strict reader of the PNGs the plotter writes: signature, chunk CRCs, IHDR, zlib IDAT.
fn decode_png(path: &Path) -> Png {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let (mut pos, mut idat, mut dims) = (8, Vec::new(), None);
    while pos < bytes.len() {
        let len = u32::from_be_bytes(bytes[pos..pos + 4].try_into().unwrap()) as usize;
        let kind = &bytes[pos + 4..pos + 8];
        let data = &bytes[pos + 8..pos + 8 + len];
        let crc = u32::from_be_bytes(bytes[pos + 8 + len..pos + 12 + len].try_into().unwrap());
        let mut h = crc32fast::Hasher::new();
        h.update(kind);
        h.update(data);
        assert_eq!(h.finalize(), crc, "CRC of {:?}", std::str::from_utf8(kind));
        match kind {
            b"IHDR" => {
                let w = u32::from_be_bytes(data[0..4].try_into().unwrap());
                let hgt = u32::from_be_bytes(data[4..8].try_into().unwrap());
                assert_eq!(&data[8..], &[8, 2, 0, 0, 0], "8-bit RGB");
                dims = Some((w, hgt));
            }
            b"IDAT" => idat.extend_from_slice(data),
            b"IEND" => break,
            _ => {}
        }
        pos += 12 + len;
    }
    let (w, h) = dims.expect("IHDR");
    let mut raw = Vec::new();
    flate2::read::ZlibDecoder::new(&idat[..])
        .read_to_end(&mut raw)
        .unwrap();
    assert_eq!(raw.len(), (h * (1 + 3 * w)) as usize);
    let mut rgb = Vec::new();
    for row in raw.chunks((1 + 3 * w) as usize) {
        assert_eq!(row[0], 0, "filter type none");
        rgb.extend_from_slice(&row[1..]);
    }
    Png { width: w, rgb }
}
