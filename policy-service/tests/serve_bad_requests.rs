//! Every kind of bad request gets an ErrorReply naming what was wrong, is counted by kind, and
//! the service goes on serving good requests in between; a full queue answers "overloaded".

mod serve_common;

use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client::{self, ClientError};
use schemas::codec;
use schemas::messages::{ErrorKind, ErrorReply, InferenceRequest};
use serve_common::*;
use std::collections::BTreeMap;
use std::time::Duration;
use zenoh::bytes::Encoding;
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

const PORT: u16 = 27421;
const OVERLOAD_PORT: u16 = 27422;
const BYTES_PORT: u16 = 27423;
const PER_ROBOT_PORT: u16 = 27424;

/// A query with any payload and encoding; returns the ErrorReply it must get.
fn refused_raw(
    session: &zenoh::Session,
    payload: Option<Vec<u8>>,
    encoding: Encoding,
) -> ErrorReply {
    let mut get = session
        .get(schemas::keys::ANY_POLICY_INFER)
        .encoding(encoding)
        .consolidation(ConsolidationMode::None)
        .timeout(TIMEOUT);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let reply = get.wait().unwrap().recv().expect("a reply");
    let err = reply.into_result().expect_err("an error reply");
    codec::decode::<ErrorReply>(&err.payload().to_bytes(), err.encoding())
        .expect("the error payload is an ErrorReply")
}

/// A mid-grey JPEG of any size: a few KiB even when large.
fn flat_jpeg(w: u16, h: u16) -> Vec<u8> {
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 50)
        .encode(
            &vec![128u8; w as usize * h as usize * 3],
            w,
            h,
            jpeg_encoder::ColorType::Rgb,
        )
        .unwrap();
    out
}

#[test]
fn each_bad_input_gets_its_error_reply_and_the_service_keeps_serving() {
    let mut cfg = small_config("bad-0", PORT);
    cfg.limits.max_image_bytes = 64 * 1024;
    cfg.limits.max_request_bytes = 1 << 20;
    let (service, session) = start_with_client(cfg, PORT);
    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 160, 120).unwrap();
    let mut good = robot.next_request("wave", 0).unwrap();
    let mut expected: BTreeMap<ErrorKind, u64> = BTreeMap::new();
    let mut served = 0;

    let check_good = |robot: &mut SimulatedRobot, served: &mut u64| {
        let req = robot.next_request("wave", 0).unwrap();
        let a = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT)
            .expect("good request served");
        assert_eq!(a.chunk.values.len(), 64 * 14);
        *served += 1;
    };

    // Bytes that are not an InferenceRequest.
    let enc = codec::encoding::<InferenceRequest>();
    for (payload, encoding, what) in [
        (None, enc.clone(), "no payload"),
        (Some(b"\xff\xfe garbage".to_vec()), enc.clone(), "garbage"),
        (
            Some(codec::encode(&good)),
            Encoding::TEXT_PLAIN,
            "wrong encoding",
        ),
    ] {
        let e = refused_raw(&session, payload, encoding);
        assert_eq!(e.kind(), ErrorKind::Decode, "{what}: {}", e.message);
        assert_eq!(e.service_id, "bad-0");
        *expected.entry(ErrorKind::Decode).or_default() += 1;
        check_good(&mut robot, &mut served);
    }
    let oversize = vec![0u8; (1 << 20) + 1];
    let e = refused_raw(&session, Some(oversize), enc.clone());
    assert_eq!(e.kind(), ErrorKind::TooLarge, "{}", e.message);
    *expected.entry(ErrorKind::TooLarge).or_default() += 1;

    // Well-formed requests with one thing wrong each.
    good.request_id = 4242;
    type Edit = Box<dyn Fn(&mut InferenceRequest)>;
    let cases: Vec<(&str, Edit, ErrorKind, &str)> = vec![
        (
            "protocol",
            Box::new(|r| r.header.as_mut().unwrap().protocol_version = 99),
            ErrorKind::ProtocolVersion,
            "protocol version 99",
        ),
        (
            "embodiment",
            Box::new(|r| r.embodiment = "hexapod".into()),
            ErrorKind::UnknownEmbodiment,
            "hexapod",
        ),
        (
            "state dims",
            Box::new(|r| r.state.truncate(7)),
            ErrorKind::BadState,
            "state",
        ),
        (
            "state nan",
            Box::new(|r| r.state[3] = f32::NAN),
            ErrorKind::BadState,
            "state",
        ),
        (
            "state units",
            Box::new(|r| r.state[1] = 90.0),
            ErrorKind::BadState,
            "left_joint2",
        ),
        (
            "missing camera",
            Box::new(|r| {
                r.images
                    .retain(|i| !(i.camera == "right_wrist" && i.history_index == 1))
            }),
            ErrorKind::MissingCamera,
            "right_wrist",
        ),
        (
            "bad jpeg",
            Box::new(|r| r.images[4].data = b"\xff\xd8 not really a jpeg".to_vec()),
            ErrorKind::BadImage,
            "images[4]",
        ),
        (
            "truncated jpeg",
            Box::new(|r| {
                let d = &mut r.images[3].data;
                d.truncate(d.len() / 3)
            }),
            ErrorKind::BadImage,
            "images[3]",
        ),
        (
            "unknown camera",
            Box::new(|r| r.images[5].camera = "cam_top".into()),
            ErrorKind::BadImage,
            "cam_top",
        ),
        (
            "png",
            Box::new(|r| r.images[5].format = "png".into()),
            ErrorKind::BadImage,
            "png",
        ),
        (
            "image too large",
            Box::new(|r| r.images[3].data = vec![0xff; 65 * 1024]),
            ErrorKind::TooLarge,
            "image limit",
        ),
        (
            // A real JPEG of a few KiB whose padding to a square would be 2048x2048.
            "image too wide",
            Box::new(|r| r.images[3].data = flat_jpeg(2048, 256)),
            ErrorKind::TooLarge,
            "aspect ratio",
        ),
        (
            "instruction too large",
            Box::new(|r| r.instruction = "a".repeat(5000)),
            ErrorKind::TooLarge,
            "instruction",
        ),
        (
            "rate",
            Box::new(|r| r.control_hz = f32::NAN),
            ErrorKind::Decode,
            "control_hz",
        ),
        (
            "prefix values",
            Box::new(|r| {
                r.prefix = vec![0.0; 3 * 128 - 1];
                r.prefix_steps = 3;
            }),
            ErrorKind::BadPrefix,
            "prefix",
        ),
        (
            "prefix committed",
            Box::new(|r| {
                r.prefix = vec![0.0; 3 * 128];
                r.prefix_steps = 3;
                r.committed_steps = 4;
            }),
            ErrorKind::BadPrefix,
            "committed",
        ),
        (
            // The small model's horizon is 64 steps.
            "prefix past the horizon",
            Box::new(|r| {
                r.prefix = vec![0.0; 65 * 128];
                r.prefix_steps = 65;
                r.committed_steps = 2;
            }),
            ErrorKind::BadPrefix,
            "64-step horizon",
        ),
    ];
    for (what, edit, kind, mention) in cases {
        let mut r = good.clone();
        edit(&mut r);
        let err =
            client::infer(&session, schemas::keys::ANY_POLICY_INFER, &r, TIMEOUT).unwrap_err();
        let ClientError::Refused { reply } = err else {
            panic!("{what}: {err}")
        };
        assert_eq!(reply.kind(), kind, "{what}: {}", reply.message);
        assert!(
            reply.message.contains(mention),
            "{what}: {:?} should mention {mention:?}",
            reply.message
        );
        assert_eq!(reply.request_id, 4242, "{what}: the request id comes back");
        *expected.entry(kind).or_default() += 1;
        check_good(&mut robot, &mut served);
    }

    // The service counts a chunk as served after its reply is sent, so the last reply can
    // reach us a moment before its count: let the counters settle before comparing.
    let settle = std::time::Instant::now();
    while service.stats().served < served && settle.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let stats = service.stats();
    assert_eq!(stats.served, served);
    assert_eq!(stats.errors, expected, "errors are counted by kind");
    let status = service.status();
    let by_name: BTreeMap<String, u64> = status
        .errors
        .iter()
        .map(|c| (c.name.clone(), c.value))
        .collect();
    assert_eq!(by_name.get("bad_image"), Some(&4));
    assert_eq!(by_name.get("too_large"), Some(&4));
    assert_eq!(by_name.get("bad_state"), Some(&3));
    assert_eq!(by_name.get("bad_prefix"), Some(&3));
    service.stop();
}

#[test]
fn a_full_queue_answers_overloaded_and_recovers() {
    let mut cfg = small_config("busy-0", OVERLOAD_PORT);
    cfg.batching.max_batch = 1;
    cfg.batching.queue_capacity = 1;
    cfg.batching.max_wait_ms = 0.0;
    let (service, session) = start_with_client(cfg, OVERLOAD_PORT);
    let payloads: Vec<Vec<u8>> = (0..16)
        .map(|i| {
            let mut robot =
                SimulatedRobot::new(&format!("r{i}"), "agilex_aloha", 160, 120).unwrap();
            codec::encode(&robot.next_request("wave", 0).unwrap())
        })
        .collect();
    let results = burst(&session, payloads);
    let ok = results.iter().filter(|r| r.is_ok()).count();
    let overloaded = results
        .iter()
        .filter(|r| matches!(r, Err(e) if e.kind() == Some(ErrorKind::Overloaded)))
        .count();
    assert_eq!(
        ok + overloaded,
        16,
        "every request is answered: {:?}",
        results
            .iter()
            .filter_map(|r| r.as_ref().err())
            .collect::<Vec<_>>()
    );
    assert!(
        ok >= 1 && overloaded >= 1,
        "ok {ok}, overloaded {overloaded}"
    );
    assert_eq!(
        service.stats().errors_of(ErrorKind::Overloaded),
        overloaded as u64
    );
    // The burst is over: the next request is served.
    let mut robot = SimulatedRobot::new("late", "agilex_aloha", 160, 120).unwrap();
    let req = robot.next_request("wave", 0).unwrap();
    client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT)
        .expect("served after the burst");
    std::thread::sleep(Duration::from_millis(10));
    service.stop();
}

/// Sends every payload at once from its own thread; the answers in order.
fn burst(
    session: &zenoh::Session,
    payloads: Vec<Vec<u8>>,
) -> Vec<Result<client::Answer, ClientError>> {
    std::thread::scope(|s| {
        let hs: Vec<_> = payloads
            .into_iter()
            .map(|p| {
                s.spawn(move || {
                    client::infer_bytes(session, schemas::keys::ANY_POLICY_INFER, p, TIMEOUT)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

#[test]
fn one_robot_cannot_take_the_shared_queue() {
    let mut cfg = small_config("per-robot-0", PER_ROBOT_PORT);
    cfg.batching.max_batch = 1;
    cfg.batching.max_wait_ms = 0.0;
    cfg.batching.max_in_flight_per_robot = 1;
    let (service, session) = start_with_client(cfg, PER_ROBOT_PORT);
    let mut greedy = SimulatedRobot::new("greedy", "agilex_aloha", 160, 120).unwrap();
    let same: Vec<Vec<u8>> = (0..8)
        .map(|_| codec::encode(&greedy.next_request("wave", 0).unwrap()))
        .collect();
    let results = burst(&session, same);
    let refused: Vec<&ClientError> = results.iter().filter_map(|r| r.as_ref().err()).collect();
    assert!(results.iter().any(|r| r.is_ok()), "the robot is served");
    assert!(
        !refused.is_empty(),
        "8 at once from one robot pass its share of 1"
    );
    for e in &refused {
        assert_eq!(e.kind(), Some(ErrorKind::Overloaded), "{e}");
        assert!(
            e.to_string().contains("robot \"greedy\" already has"),
            "{e}"
        );
    }
    // The same burst from eight robots is served whole: the bound is per robot.
    let distinct: Vec<Vec<u8>> = (0..8)
        .map(|i| {
            let mut robot =
                SimulatedRobot::new(&format!("d{i}"), "agilex_aloha", 160, 120).unwrap();
            codec::encode(&robot.next_request("wave", 0).unwrap())
        })
        .collect();
    let results = burst(&session, distinct);
    assert!(
        results.iter().all(|r| r.is_ok()),
        "{:?}",
        results
            .iter()
            .filter_map(|r| r.as_ref().err())
            .collect::<Vec<_>>()
    );
    service.stop();
}

#[test]
fn request_bytes_in_flight_are_bounded() {
    let mut robot = SimulatedRobot::new("r0", "agilex_aloha", 160, 120).unwrap();
    let one = codec::encode(&robot.next_request("wave", 0).unwrap()).len();
    let mut cfg = small_config("bytes-0", BYTES_PORT);
    cfg.batching.max_batch = 1;
    cfg.batching.max_wait_ms = 0.0;
    // The count bound (64) would hold the whole burst; the byte bound holds two requests.
    cfg.limits.max_request_bytes = 2 * one;
    cfg.limits.max_in_flight_bytes = 2 * one;
    let (service, session) = start_with_client(cfg, BYTES_PORT);
    let payloads: Vec<Vec<u8>> = (0..12)
        .map(|i| {
            let mut robot =
                SimulatedRobot::new(&format!("r{i}"), "agilex_aloha", 160, 120).unwrap();
            codec::encode(&robot.next_request("wave", 0).unwrap())
        })
        .collect();
    let results = burst(&session, payloads);
    let ok = results.iter().filter(|r| r.is_ok()).count();
    let refused: Vec<&ClientError> = results.iter().filter_map(|r| r.as_ref().err()).collect();
    assert!(ok >= 1, "some requests are served");
    assert!(
        !refused.is_empty(),
        "a burst of 12 passes a 2-request byte budget"
    );
    for e in &refused {
        assert_eq!(e.kind(), Some(ErrorKind::Overloaded), "{e}");
        assert!(e.to_string().contains("bytes are in flight"), "{e}");
    }
    assert_eq!(
        service.stats().errors_of(ErrorKind::Overloaded),
        refused.len() as u64
    );
    // Every reservation was given back: two requests fit again, one after the other.
    for _ in 0..2 {
        let req = robot.next_request("wave", 0).unwrap();
        client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT)
            .expect("served after the burst");
    }
    // One request larger than the whole budget is refused at arrival as too large.
    let e = refused_raw(
        &session,
        Some(vec![0u8; 2 * one + 1]),
        codec::encoding::<InferenceRequest>(),
    );
    assert_eq!(e.kind(), ErrorKind::TooLarge, "{}", e.message);
    service.stop();
}
