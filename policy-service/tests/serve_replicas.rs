//! Two replicas (the real binary, two processes) serve the same key space: each query to
//! `rdt/policy/*/infer` is computed and answered by exactly one of them, and when the one that
//! answers is killed (SIGKILL, no goodbye), the next queries are answered by the other.

mod serve_common;

use policy_service::serve::bench_serve::SimulatedRobot;
use policy_service::serve::client::{self, ClientError};
use schemas::codec;
use schemas::messages::{ActionChunk, InferenceRequest, PolicyStatus};
use serve_common::*;
use std::collections::BTreeMap;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

const PORT_A: u16 = 27441;
const PORT_B: u16 = 27442;
const PORT_C: u16 = 27443;
const PORT_D: u16 = 27444;

/// A replica process, killed when dropped.
struct Replica {
    id: String,
    child: Child,
}

impl Replica {
    fn spawn(id: &str, port: u16) -> Replica {
        let child = Command::new(env!("CARGO_BIN_EXE_policy-service"))
            .args([
                "serve",
                "--random-weights",
                "small",
                "--service-id",
                id,
                "--listen",
                &format!("tcp/127.0.0.1:{port}"),
            ])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("the policy-service binary starts");
        Replica {
            id: id.to_string(),
            child,
        }
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Every reply a query gets (the channel ends when all targeted queryables are done).
fn all_replies(session: &zenoh::Session, request: &InferenceRequest) -> Vec<ActionChunk> {
    let replies = session
        .get(schemas::keys::ANY_POLICY_INFER)
        .payload(codec::encode(request))
        .encoding(codec::encoding::<InferenceRequest>())
        .consolidation(ConsolidationMode::None)
        .timeout(TIMEOUT)
        .wait()
        .unwrap();
    let mut chunks = Vec::new();
    while let Ok(r) = replies.recv() {
        let s = r.into_result().expect("a chunk, not an error");
        chunks.push(codec::decode(&s.payload().to_bytes(), s.encoding()).unwrap());
    }
    chunks
}

/// The latest `requests_served` of each service, once they add up to `total`.
fn served_by_status(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    total: u64,
) -> BTreeMap<String, u64> {
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut latest = BTreeMap::new();
    while Instant::now() < deadline {
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(500)) {
            let st: PolicyStatus = codec::decode(&s.payload().to_bytes(), s.encoding()).unwrap();
            latest.insert(st.service_id, st.requests_served);
            if latest.len() == 2 && latest.values().sum::<u64>() == total {
                break;
            }
        }
    }
    latest
}

#[test]
fn one_replica_answers_each_query_and_the_other_takes_over_when_it_dies() {
    let mut replicas = [
        Replica::spawn("replica-a", PORT_A),
        Replica::spawn("replica-b", PORT_B),
    ];
    let session = client(&[PORT_A, PORT_B]);
    assert_eq!(
        wait_for_services(&session, 2),
        ["rdt/policy/replica-a/alive", "rdt/policy/replica-b/alive"]
    );
    let status = session
        .declare_subscriber("rdt/policy/*/status")
        .wait()
        .unwrap();
    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 128, 96).unwrap();

    let mut answered_by = Vec::new();
    for _ in 0..6 {
        let chunks = all_replies(&session, &robot.next_request("stack the cups", 0).unwrap());
        assert_eq!(chunks.len(), 1, "exactly one replica answers each query");
        answered_by.push(chunks[0].service_id.clone());
    }
    // Exactly one replica computed each request: the services' own counters add up to 6.
    let served = served_by_status(&status, 6);
    assert_eq!(
        served.values().sum::<u64>(),
        6,
        "served per replica {served:?}, answers from {answered_by:?}"
    );
    for (id, n) in &served {
        assert_eq!(
            *n as usize,
            answered_by.iter().filter(|a| *a == id).count(),
            "{id}"
        );
    }

    // A query addressed to one service's own key: exactly one reply, and say who answered.
    let mut direct = BTreeMap::new();
    for target in ["replica-a", "replica-b"] {
        let key = schemas::keys::policy_infer(target).unwrap();
        for _ in 0..3 {
            let req = robot.next_request("stack the cups", 0).unwrap();
            let replies = session
                .get(&key)
                .payload(codec::encode(&req))
                .encoding(codec::encoding::<InferenceRequest>())
                .consolidation(ConsolidationMode::None)
                .timeout(TIMEOUT)
                .wait()
                .unwrap();
            let mut got = Vec::new();
            while let Ok(r) = replies.recv() {
                let s = r.into_result().expect("a chunk");
                let c: ActionChunk = codec::decode(&s.payload().to_bytes(), s.encoding()).unwrap();
                got.push((s.key_expr().to_string(), c.service_id));
            }
            assert_eq!(got.len(), 1, "one reply to a query on {key}: {got:?}");
            assert_eq!(got[0].0, key, "the reply comes on the key asked for");
            direct
                .entry(target)
                .or_insert_with(Vec::new)
                .push(got[0].1.clone());
        }
    }
    println!("direct queries answered by: {direct:?}");
    let served = served_by_status(&status, 12);
    assert_eq!(
        served.values().sum::<u64>(),
        12,
        "each direct query computed once: {served:?}"
    );

    // Kill the replica that answered last; the other one takes the next queries.
    let victim = answered_by.last().unwrap().clone();
    let survivor = if victim == "replica-a" {
        "replica-b"
    } else {
        "replica-a"
    };
    replicas.iter_mut().find(|r| r.id == victim).unwrap().kill();
    let killed = Instant::now();
    let mut failed_attempts = 0;
    let answer = loop {
        let req = robot.next_request("stack the cups", 0).unwrap();
        match client::infer(
            &session,
            schemas::keys::ANY_POLICY_INFER,
            &req,
            Duration::from_secs(2),
        ) {
            Ok(a) => break a,
            Err(e @ (ClientError::NoReply { .. } | ClientError::Transport { .. })) => {
                failed_attempts += 1;
                println!(
                    "attempt {failed_attempts} failed at {:?}: {e}",
                    killed.elapsed()
                );
            }
            Err(e) => panic!("{e}"),
        }
        assert!(
            killed.elapsed() < Duration::from_secs(10),
            "no failover after {failed_attempts} attempts"
        );
    };
    assert_eq!(answer.chunk.service_id, survivor);
    assert!(
        failed_attempts <= 2 && killed.elapsed() < Duration::from_secs(5),
        "{failed_attempts} queries went unanswered after the kill, {:?}",
        killed.elapsed()
    );
    for _ in 0..3 {
        let chunks = all_replies(&session, &robot.next_request("stack the cups", 0).unwrap());
        assert_eq!(chunks.len(), 1);
        assert_eq!(chunks[0].service_id, survivor);
    }
    println!("answers before the kill: {answered_by:?}; failover in {:?} with {failed_attempts} lost queries", killed.elapsed());
}

/// With `anycast = false` each service answers only its own key: a query naming a service
/// reaches exactly that one, and a query on the wildcard reaches every service (each computes).
#[test]
fn without_anycast_names_are_exact_and_the_wildcard_reaches_all() {
    let services: Vec<_> = [("named-c", PORT_C), ("named-d", PORT_D)]
        .into_iter()
        .map(|(id, port)| {
            let mut cfg = small_config(id, port);
            cfg.anycast = false;
            start(cfg)
        })
        .collect();
    let session = client(&[PORT_C, PORT_D]);
    wait_for_services(&session, 2);
    let mut robot = SimulatedRobot::new("r1", "agilex_aloha", 128, 96).unwrap();
    for target in ["named-c", "named-d", "named-c"] {
        let req = robot.next_request("stack the cups", 0).unwrap();
        let key = schemas::keys::policy_infer(target).unwrap();
        let a = client::infer(&session, &key, &req, TIMEOUT).unwrap();
        assert_eq!(a.chunk.service_id, target);
    }
    let chunks = all_replies(&session, &robot.next_request("stack the cups", 0).unwrap());
    let mut ids: Vec<&str> = chunks.iter().map(|c| c.service_id.as_str()).collect();
    ids.sort();
    assert_eq!(
        ids,
        ["named-c", "named-d"],
        "the wildcard query is computed by both"
    );
    let served: Vec<u64> = services.iter().map(|s| s.stats().served).collect();
    assert_eq!(served, [3, 2]);
    for s in services {
        s.stop();
    }
}
