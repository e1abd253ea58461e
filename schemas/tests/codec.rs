//! Round trips of every wire message and rejection of malformed payloads.

use foxglove::messages::{CompressedImage, Timestamp};
use proptest::prelude::*;
use schemas::codec::{self, decode, decode_bytes, encode, encoding, DecodeError, WireMessage};
use schemas::messages::*;
use zenoh::bytes::Encoding;

fn header() -> Header {
    HeaderSource::new("r1").next()
}

fn chunk() -> ActionChunk {
    ActionChunk {
        header: Some(header()),
        request_id: 7,
        model_id: "rdt-tiny".into(),
        service_id: "s0".into(),
        trained: false,
        steps: 2,
        dims: 3,
        values: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
        state_stamp_ns: 123,
        control_hz: 25.0,
        instruction_id: 1,
        episode_id: 2,
        timings: Some(StageTimings {
            total_ns: 10,
            sample_ns: 5,
            ..Default::default()
        }),
        batch_size: 1,
        ..Default::default()
    }
}

fn request() -> InferenceRequest {
    InferenceRequest {
        header: Some(header()),
        request_id: 3,
        embodiment: "agilex_aloha".into(),
        state: vec![0.1; 14],
        state_stamp_ns: 99,
        control_hz: 25.0,
        instruction: "lift the red cube".into(),
        instruction_id: 1,
        episode_id: 1,
        images: vec![CameraImage {
            camera: "exterior".into(),
            history_index: 1,
            missing: false,
            stamp_ns: 98,
            format: "jpeg".into(),
            data: vec![0xff, 0xd8, 0xff, 0xd9],
        }],
        noise_seed: 0,
        queue_dry_in_ns: Some(0),
        give_up_in_ns: 2_000_000_000,
        ..Default::default()
    }
}

fn round_trip<M: WireMessage + PartialEq + std::fmt::Debug>(msg: M) {
    let bytes = encode(&msg);
    let back: M =
        decode(&bytes, &encoding::<M>()).unwrap_or_else(|e| panic!("{}: {e}", M::TYPE_NAME));
    assert_eq!(back, msg, "{}", M::TYPE_NAME);
}

#[test]
fn every_message_round_trips() {
    round_trip(request());
    round_trip(chunk());
    round_trip(ErrorReply {
        header: Some(header()),
        request_id: 3,
        service_id: "s0".into(),
        kind: ErrorKind::BadImage as i32,
        message: "camera exterior: not a JPEG".into(),
    });
    round_trip(JointState {
        header: Some(header()),
        names: vec!["a".into(), "b".into()],
        position: vec![0.5, -0.5],
        velocity: vec![0.0, 0.1],
    });
    round_trip(JointCommand {
        header: Some(header()),
        names: vec!["a".into()],
        position: vec![0.5],
        source: CommandSource::Chunk as i32,
        request_id: 3,
        clamped: true,
    });
    round_trip(JointCommand {
        header: Some(header()),
        names: vec!["a".into()],
        position: vec![0.25],
        source: CommandSource::Expert as i32,
        ..Default::default()
    });
    round_trip(AgentStatus {
        header: Some(header()),
        mode: Mode::Running as i32,
        queue_depth: 12,
        counters: vec![Counter {
            name: "rejected_stale".into(),
            value: 2,
        }],
        task_success: false,
        outcome: "wrong_arm".into(),
        ..Default::default()
    });
    round_trip(PolicyStatus {
        header: Some(header()),
        service_id: "s0".into(),
        model_id: "rdt-170m".into(),
        trained: true,
        ..Default::default()
    });
    round_trip(Instruction {
        header: Some(header()),
        instruction_id: 4,
        text: "hand over the cube".into(),
    });
    round_trip(Control {
        header: Some(header()),
        command: ControlCommand::Estop as i32,
    });
    round_trip(Event {
        header: Some(header()),
        kind: EventKind::SafetyClamp as i32,
        severity: Severity::Warning as i32,
        message: "clamped".into(),
        joint: "left_joint1".into(),
        reason: "velocity".into(),
    });
    round_trip(Event {
        header: Some(header()),
        kind: EventKind::TaskFailure as i32,
        severity: Severity::Warning as i32,
        message: "episode 1: task failed (wrong_cube)".into(),
        joint: String::new(),
        reason: "wrong_cube".into(),
    });
    round_trip(CompressedImage {
        timestamp: Some(Timestamp::new(1, 2)),
        frame_id: "exterior".into(),
        data: vec![1u8, 2, 3].into(),
        format: "jpeg".into(),
    });
}

/// A request carrying a real-time-chunking prefix: 3 steps, 1 committed.
fn request_with_prefix() -> InferenceRequest {
    InferenceRequest {
        prefix: (0..3 * 128).map(|i| i as f32 * 1e-3).collect(),
        prefix_steps: 3,
        committed_steps: 1,
        ..request()
    }
}

#[test]
fn a_prefix_round_trips_and_a_request_without_one_decodes_as_before() {
    round_trip(request_with_prefix());
    round_trip(ActionChunk {
        first_tick: 3,
        guided_steps: 40,
        ..chunk()
    });
    // A request as encoded before the prefix fields existed has none.
    let plain = decode_bytes::<InferenceRequest>(&encode(&request())).unwrap();
    assert_eq!((plain.prefix_steps, plain.committed_steps), (0, 0));
    assert!(plain.prefix.is_empty());
    // A chunk without the new fields starts at tick 0, unguided.
    let back = decode_bytes::<ActionChunk>(&encode(&chunk())).unwrap();
    assert_eq!((back.first_tick, back.guided_steps), (0, 0));
}

#[test]
fn mis_sized_prefixes_are_typed_errors() {
    let mut r = request_with_prefix();
    r.prefix.pop();
    assert!(matches!(
        decode_bytes::<InferenceRequest>(&encode(&r)),
        Err(DecodeError::WrongDims {
            field: "prefix",
            expected: 384,
            got: 383,
            ..
        })
    ));
    let mut r = request_with_prefix();
    r.committed_steps = 4;
    assert!(matches!(
        decode_bytes::<InferenceRequest>(&encode(&r)),
        Err(DecodeError::Invalid {
            field: "prefix.committed_steps",
            ..
        })
    ));
    let mut r = request_with_prefix();
    r.prefix[5] = f32::NAN;
    assert!(matches!(
        decode_bytes::<InferenceRequest>(&encode(&r)),
        Err(DecodeError::NonFinite {
            field: "prefix",
            index: 5,
            ..
        })
    ));
}

#[test]
fn encoding_names_the_type() {
    assert_eq!(
        encoding::<ActionChunk>().to_string(),
        "application/protobuf;rdt.ActionChunk"
    );
    let bytes = encode(&chunk());
    let err = decode::<ActionChunk>(&bytes, &encoding::<JointState>()).unwrap_err();
    assert!(
        matches!(
            err,
            DecodeError::WrongType {
                expected: "rdt.ActionChunk",
                ..
            }
        ),
        "{err}"
    );
    assert!(matches!(
        decode::<ActionChunk>(&bytes, &Encoding::ZENOH_BYTES),
        Err(DecodeError::WrongType { .. })
    ));
}

#[test]
fn malformed_payloads_are_typed_errors() {
    let bytes = encode(&chunk());
    for cut in [1, bytes.len() / 2, bytes.len() - 1] {
        let err = decode_bytes::<ActionChunk>(&bytes[..cut]).unwrap_err();
        assert!(
            matches!(
                err,
                DecodeError::Malformed { .. }
                    | DecodeError::MissingHeader { .. }
                    | DecodeError::WrongDims { .. }
            ),
            "cut {cut}: {err}"
        );
    }

    let mut c = chunk();
    c.values.pop();
    assert!(matches!(
        decode_bytes::<ActionChunk>(&encode(&c)),
        Err(DecodeError::WrongDims {
            field: "values",
            expected: 6,
            got: 5,
            ..
        })
    ));

    let mut c = chunk();
    c.values[4] = f32::NAN;
    assert!(matches!(
        decode_bytes::<ActionChunk>(&encode(&c)),
        Err(DecodeError::NonFinite { index: 4, .. })
    ));

    let mut c = chunk();
    c.header.as_mut().unwrap().protocol_version = 99;
    assert!(matches!(
        decode_bytes::<ActionChunk>(&encode(&c)),
        Err(DecodeError::ProtocolVersion { got: 99, .. })
    ));

    let mut c = chunk();
    c.header = None;
    assert!(matches!(
        decode_bytes::<ActionChunk>(&encode(&c)),
        Err(DecodeError::MissingHeader { .. })
    ));

    let mut r = request();
    r.state[2] = f32::INFINITY;
    let err = decode_bytes::<InferenceRequest>(&encode(&r)).unwrap_err();
    assert_eq!(err.reason(), "non_finite");

    let mut r = request();
    r.images[0].data = vec![0; codec::MAX_REQUEST_BYTES];
    let err = decode_bytes::<InferenceRequest>(&encode(&r)).unwrap_err();
    assert!(matches!(err, DecodeError::Oversize { .. }), "{err}");

    let js = JointState {
        header: Some(header()),
        names: vec!["a".into()],
        position: vec![1.0, 2.0],
        velocity: vec![],
    };
    assert!(matches!(
        decode_bytes::<JointState>(&encode(&js)),
        Err(DecodeError::WrongDims { .. })
    ));

    let ctl = Control {
        header: Some(header()),
        command: 42,
    };
    assert!(matches!(
        decode_bytes::<Control>(&encode(&ctl)),
        Err(DecodeError::Invalid {
            field: "command",
            ..
        })
    ));

    let ins = Instruction {
        header: Some(header()),
        instruction_id: 1,
        text: "  ".into(),
    };
    assert!(decode_bytes::<Instruction>(&encode(&ins)).is_err());
}

#[test]
fn frame_attachments_carry_the_header() {
    let h = header();
    assert_eq!(
        codec::decode_frame_attachment(&codec::frame_attachment(&h)).unwrap(),
        h
    );
    assert!(codec::decode_frame_attachment(&[0xff, 0xff]).is_err());
}

#[test]
fn descriptor_set_holds_every_message() {
    use prost::Message;
    let fds = prost_types::FileDescriptorSet::decode(FILE_DESCRIPTOR_SET).unwrap();
    let names: Vec<String> = fds
        .file
        .iter()
        .flat_map(|f| f.message_type.iter().map(|m| format!("rdt.{}", m.name())))
        .collect();
    for ty in RDT_MESSAGE_TYPES {
        assert!(
            names.iter().any(|n| n == ty),
            "{ty} missing from descriptor set"
        );
        assert_eq!(schema_for(ty).unwrap().encoding, "protobuf");
    }
    assert_eq!(
        schema_for("foxglove.CompressedImage").unwrap().name,
        "foxglove.CompressedImage"
    );
    assert!(schema_for("rdt.Nope").is_none());
}

proptest! {
    #[test]
    fn decoding_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = decode_bytes::<InferenceRequest>(&bytes);
        let _ = decode_bytes::<ActionChunk>(&bytes);
        let _ = decode_bytes::<JointState>(&bytes);
        let _ = decode_bytes::<Control>(&bytes);
        let _ = decode_bytes::<CompressedImage>(&bytes);
        let _ = codec::decode_frame_attachment(&bytes);
    }
}
