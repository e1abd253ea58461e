//! Deadline-aware serving through the real service over real Zenoh (issue 16, item 2): the
//! request whose robot runs dry first is served first, a request that cannot be answered before
//! its robot gives up is refused with `ERROR_KIND_DEADLINE` instead of answered late, and
//! PolicyStatus reports per robot what was on time, late and refused.

mod serve_common;

use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client;
use schemas::messages::{ErrorKind, InferenceRequest};
use serve_common::*;
use std::sync::mpsc;
use std::time::Duration;

const PORT: u16 = 27451;

fn request(robot: &str, dry_in: Option<Duration>, give_up_in: Duration) -> InferenceRequest {
    let mut r = SimulatedRobot::new(robot, "agilex_aloha", 64, 48).unwrap();
    let mut req = r.next_request("lift the cube", 7).unwrap();
    req.queue_dry_in_ns = dry_in.map(|d| d.as_nanos() as u64);
    req.give_up_in_ns = give_up_in.as_nanos() as u64;
    req
}

#[test]
fn earliest_deadline_first_refusal_and_per_robot_counts() {
    let mut cfg = small_config("deadline-0", PORT);
    // One request per pass, so the order in which they leave the queue is the reply order.
    cfg.batching.max_batch = 1;
    cfg.batching.max_wait_ms = 0.0;
    let (service, session) = start_with_client(cfg, PORT);

    // Warm-up: the service learns how long a pass takes here (nothing is refused before).
    client::infer(
        &session,
        schemas::keys::ANY_POLICY_INFER,
        &request("warm", None, Duration::ZERO),
        TIMEOUT,
    )
    .unwrap();

    // A robot that gives up after 1 ms cannot be served in time: refused, at once.
    let hopeless = request("impatient", Some(Duration::ZERO), Duration::from_millis(1));
    let err = client::infer(
        &session,
        schemas::keys::ANY_POLICY_INFER,
        &hopeless,
        TIMEOUT,
    )
    .expect_err("a request the service cannot finish in time is refused");
    assert_eq!(err.kind(), Some(ErrorKind::Deadline), "{err}");

    // Three requests without deadlines keep the model busy; behind them, a robot with 3 s of
    // queue left asks before one that is dry already. The dry one must be served first.
    let (tx, rx) = mpsc::channel();
    std::thread::scope(|s| {
        let send = |robot: &'static str, req: InferenceRequest| {
            let tx = tx.clone();
            let session = &session;
            s.spawn(move || {
                let answer = client::infer(session, schemas::keys::ANY_POLICY_INFER, &req, TIMEOUT);
                tx.send((robot, answer.is_ok())).unwrap();
            });
            // Queued in this order (preprocessing is far quicker than a pass).
            std::thread::sleep(Duration::from_millis(15));
        };
        for b in ["busy-a", "busy-b", "busy-c"] {
            send(b, request(b, None, Duration::ZERO));
        }
        send(
            "patient",
            request("patient", Some(Duration::from_secs(3)), TIMEOUT),
        );
        send("dry", request("dry", Some(Duration::ZERO), TIMEOUT));
    });
    drop(tx);
    let order: Vec<(&str, bool)> = rx.iter().collect();
    assert!(order.iter().all(|(_, ok)| *ok), "all served: {order:?}");
    let pos = |robot: &str| order.iter().position(|(r, _)| *r == robot).unwrap();
    assert!(
        pos("dry") < pos("patient"),
        "the robot that ran dry first is served first: {order:?}"
    );

    // Per-robot accounting in the service's PolicyStatus.
    let status = service.status();
    let of = |robot: &str| {
        status
            .robots
            .iter()
            .find(|r| r.robot_id == robot)
            .unwrap_or_else(|| panic!("no entry for {robot} in {:?}", status.robots))
            .clone()
    };
    let impatient = of("impatient");
    assert_eq!(
        (impatient.on_time, impatient.late, impatient.refused),
        (0, 0, 1)
    );
    let dry = of("dry");
    assert_eq!(
        (dry.on_time, dry.late, dry.refused),
        (0, 1, 0),
        "dry = late"
    );
    let patient = of("patient");
    assert_eq!((patient.on_time, patient.late, patient.refused), (1, 0, 0));
    // Requests without a queue deadline count as on time.
    assert_eq!(of("busy-a").on_time, 1);
    let deadline_errors = status
        .errors
        .iter()
        .find(|c| c.name == "deadline")
        .map_or(0, |c| c.value);
    assert_eq!(deadline_errors, 1, "errors: {:?}", status.errors);
    service.stop();
}
