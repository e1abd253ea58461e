//! A request over real Zenoh gets a chunk of the right shape with its timings; the service
//! announces itself (liveliness) and publishes PolicyStatus.

mod serve_common;

use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client;
use schemas::codec;
use schemas::messages::PolicyStatus;
use serve_common::*;
use std::time::{Duration, Instant};
use zenoh::Wait;

const PORT: u16 = 27411;

#[test]
fn request_gets_a_chunk_with_timings_and_status_is_published() {
    let service = start(small_config("rt-0", PORT));
    let session = client(&[PORT]);
    assert_eq!(wait_for_services(&session, 1), ["rdt/policy/rt-0/alive"]);
    let status_sub = session
        .declare_subscriber("rdt/policy/rt-0/status")
        .wait()
        .unwrap();

    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 160, 120).unwrap();
    let mut last_hits = 0;
    for k in 0..3u64 {
        let req = robot
            .next_request("pour water with the left hand", 0)
            .unwrap();
        let a = client::infer(&session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT).unwrap();
        let c = &a.chunk;
        assert_eq!(a.reply_key, "rdt/policy/rt-0/infer");
        assert_eq!((c.steps, c.dims), (64, 14));
        assert_eq!(c.values.len(), 64 * 14);
        assert!(c.values.iter().all(|v| v.is_finite()));
        assert_eq!(c.request_id, req.request_id);
        assert_eq!(c.state_stamp_ns, req.state_stamp_ns);
        assert_eq!(
            (c.instruction_id, c.episode_id),
            (req.instruction_id, req.episode_id)
        );
        assert_eq!(c.control_hz, 25.0);
        assert_eq!(
            (c.service_id.as_str(), c.model_id.as_str(), c.trained),
            ("rt-0", "small-random", false)
        );
        assert_eq!(c.batch_size, 1);
        let t = c.timings.unwrap();
        assert!(
            t.decode_ns > 0 && t.preprocess_ns > 0 && t.sample_ns > 0 && t.language_encode_ns > 0,
            "{t:?}"
        );
        assert!(t.total_ns >= t.sample_ns + t.preprocess_ns, "{t:?}");
        assert!(
            a.rtt.as_nanos() as u64 >= t.total_ns,
            "rtt {:?} < service time {t:?}",
            a.rtt
        );
        // From the second request on, the t-1 frames are the previous t frames: cache hits.
        let status = service.status();
        let hits = status
            .caches
            .iter()
            .find(|c| c.name == "frame_features_hits")
            .unwrap()
            .value;
        if k > 0 {
            assert!(
                hits >= last_hits + 3,
                "request {k}: frame hits {last_hits} -> {hits}"
            );
        }
        last_hits = hits;
    }
    let instr_hits = service
        .status()
        .caches
        .iter()
        .find(|c| c.name == "instructions_hits")
        .unwrap()
        .value;
    assert_eq!(
        instr_hits, 2,
        "the instruction is encoded once and then cached"
    );

    // A PolicyStatus arrives on the status key, saying what serves and that it is untrained.
    let deadline = Instant::now() + Duration::from_secs(5);
    let status = loop {
        let s = status_sub
            .recv_timeout(Duration::from_secs(5))
            .unwrap()
            .expect("a status sample");
        let st: PolicyStatus = codec::decode(&s.payload().to_bytes(), s.encoding()).unwrap();
        if st.requests_served >= 3 || Instant::now() > deadline {
            break st;
        }
    };
    assert_eq!(status.service_id, "rt-0");
    assert_eq!(status.model_id, "small-random");
    assert_eq!(
        (status.device.as_str(), status.dtype.as_str()),
        ("cpu", "f32")
    );
    assert!(!status.trained);
    assert_eq!(status.requests_served, 3);
    assert_eq!(status.max_batch, 8);
    assert!(status.latency_p50_ms > 0.0 && status.latency_p95_ms >= status.latency_p50_ms);
    assert!(status.errors.is_empty(), "{:?}", status.errors);
    assert!(status.uptime_ns > 0);

    service.stop();
    // Once stopped, the key space is empty again: a query finds nobody.
    let req = robot
        .next_request("pour water with the left hand", 0)
        .unwrap();
    let err = client::infer(
        &session,
        schemas::keys::ANY_POLICY_INFER,
        &req,
        Duration::from_secs(2),
    )
    .unwrap_err();
    assert!(matches!(err, client::ClientError::NoReply { .. }), "{err}");
}
