//! A flood of malformed messages on every key the agent and the policy service listen on
//! (issue 7, item 4 f), with the real binaries over loopback Zenoh.
//!
//! For 10 s, every 10 ms the test sends, reliably (congestion control Block, so every message
//! is delivered and the counts must match exactly):
//!
//! - on `rdt/<robot>/control`: garbage bytes, a valid Control under the wrong encoding, an
//!   E-STOP with protocol version 99, a Control with no header, an unknown command, a 5 KiB
//!   payload (limit 4 KiB);
//! - on `rdt/<robot>/instruction`: garbage, the wrong encoding, an empty text, protocol
//!   version 0, and every 10th round a 70 KiB payload (limit 64 KiB);
//! - as queries on `rdt/policy/<service>/infer`: garbage, the wrong encoding, a state full of
//!   NaN, a NaN control rate, and once a second a 17 MiB request (limit 16 MiB).
//!
//! Checked: the agent's `decode_error.<topic>.<reason>` counters rise by exactly what was sent
//! to it, the service answers every query with an error reply and counts it, neither process
//! crashes, the agent's mode, episode and instruction do not change (the E-STOP with a bad
//! version did nothing), it keeps accepting chunks, and its control-loop jitter p99 (the
//! agent's own 10 s window of tick lateness) during the flood stays within tolerance of the
//! p99 of the quiet 10 s windows before and after it (the larger of the two, so that load from
//! outside the test, which hits its neighbours too, is not blamed on the flood; tolerance: see
//! `JITTER_TOLERANCE_US`).

use integration_tests::stack::*;
use schemas::codec;
use schemas::messages::{Control, ControlCommand, Header, InferenceRequest, Instruction};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

const ROBOT: &str = "ff_bot";
const SERVICE: &str = "ff-policy";
const WINDOW: Duration = Duration::from_millis(10_500);

/// Allowed rise of the control loop's p99 tick lateness under the flood: twice the quiet
/// reference (the larger p99 of the windows before and after) or the reference plus 1 ms,
/// whichever is larger. 1 ms is 2.5% of the 40 ms period and well
/// under the one-tick (40 ms) slack the executor's due times have; p99 over one 10 s window
/// is the 3rd-worst of 250 ticks, so on two cores shared with three busy processes it moves
/// by a few hundred microseconds between quiet windows already.
const JITTER_TOLERANCE_US: f64 = 1000.0;

#[derive(Default)]
struct Sent {
    agent: AtomicU64,
    queries: AtomicU64,
    bytes: AtomicU64,
    error_replies: AtomicU64,
    ok_replies: AtomicU64,
    put_failures: AtomicU64,
}

/// A header of protocol `version` (the current one, or a wrong one the agent must reject).
fn header(version: u32) -> Header {
    Header {
        protocol_version: version,
        ..Header::new("flood", 1, now_ns())
    }
}

fn flood(session: zenoh::Session, stop: Arc<AtomicBool>, sent: Arc<Sent>) -> Result<u64, String> {
    let control = schemas::keys::control(ROBOT).map_err(|e| e.to_string())?;
    let instruction = schemas::keys::instruction(ROBOT).map_err(|e| e.to_string())?;
    let infer = schemas::keys::policy_infer(SERVICE).map_err(|e| e.to_string())?;
    let enc_control = codec::encoding::<Control>();
    let enc_instr = codec::encoding::<Instruction>();
    let enc_req = codec::encoding::<InferenceRequest>();
    let garbage = vec![0xffu8; 48];
    let valid_control = codec::encode(&Control {
        header: Some(header(schemas::PROTOCOL_VERSION)),
        command: ControlCommand::Estop as i32,
    });
    let bad_version_estop = codec::encode(&Control {
        header: Some(header(99)),
        command: ControlCommand::Estop as i32,
    });
    let no_header = codec::encode(&Control {
        header: None,
        command: ControlCommand::Start as i32,
    });
    let unknown_command = codec::encode(&Control {
        header: Some(header(schemas::PROTOCOL_VERSION)),
        command: 999,
    });
    let big_control = vec![0u8; 5 * 1024];
    let valid_instr = codec::encode(&Instruction {
        header: Some(header(schemas::PROTOCOL_VERSION)),
        instruction_id: 77,
        text: "wave both arms".into(),
    });
    let empty_instr = codec::encode(&Instruction {
        header: Some(header(schemas::PROTOCOL_VERSION)),
        instruction_id: 78,
        text: "  ".into(),
    });
    let v0_instr = codec::encode(&Instruction {
        header: Some(header(0)),
        instruction_id: 79,
        text: "wave".into(),
    });
    let big_instr = codec::encode(&Instruction {
        header: Some(header(schemas::PROTOCOL_VERSION)),
        instruction_id: 80,
        text: "x".repeat(70 * 1024),
    });
    let request = |state: Vec<f32>, hz: f32| {
        codec::encode(&InferenceRequest {
            header: Some(header(schemas::PROTOCOL_VERSION)),
            request_id: 4242,
            embodiment: EMBODIMENT.into(),
            state,
            state_stamp_ns: now_ns(),
            control_hz: hz,
            instruction: "lift".into(),
            instruction_id: 1,
            episode_id: 1,
            images: vec![],
            noise_seed: 0,
            ..Default::default()
        })
    };
    let nan_state = request(vec![f32::NAN; 14], 25.0);
    let nan_rate = request(vec![0.0; 14], f32::NAN);
    let wrong_enc_req = request(vec![0.0; 14], 25.0);
    let huge = vec![7u8; 17 * 1024 * 1024];

    let put = |key: &str, bytes: &[u8], enc: &Encoding| {
        let r = session
            .put(key, bytes.to_vec())
            .encoding(enc.clone())
            .congestion_control(CongestionControl::Block)
            .wait();
        match r {
            Ok(()) => {
                sent.agent.fetch_add(1, Ordering::Relaxed);
                sent.bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
            }
            Err(_) => {
                sent.put_failures.fetch_add(1, Ordering::Relaxed);
            }
        }
    };
    let query = |bytes: &[u8], enc: &Encoding| {
        let s = sent.clone();
        let r = session
            .get(&infer)
            .payload(bytes.to_vec())
            .encoding(enc.clone())
            .congestion_control(CongestionControl::Block)
            .timeout(Duration::from_secs(10))
            .callback(move |reply| match reply.result() {
                Ok(_) => {
                    s.ok_replies.fetch_add(1, Ordering::Relaxed);
                }
                Err(_) => {
                    s.error_replies.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait();
        match r {
            Ok(()) => {
                sent.queries.fetch_add(1, Ordering::Relaxed);
                sent.bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
            }
            Err(_) => {
                sent.put_failures.fetch_add(1, Ordering::Relaxed);
            }
        }
    };
    let text = Encoding::TEXT_PLAIN;
    let mut round = 0u64;
    let start = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        put(&control, &garbage, &enc_control);
        put(&control, &valid_control, &text);
        put(&control, &bad_version_estop, &enc_control);
        put(&control, &no_header, &enc_control);
        put(&control, &unknown_command, &enc_control);
        put(&control, &big_control, &enc_control);
        put(&instruction, &garbage, &enc_instr);
        put(&instruction, &valid_instr, &Encoding::APPLICATION_JSON);
        put(&instruction, &empty_instr, &enc_instr);
        put(&instruction, &v0_instr, &enc_instr);
        if round.is_multiple_of(10) {
            put(&instruction, &big_instr, &enc_instr);
        }
        query(&garbage, &enc_req);
        query(&wrong_enc_req, &text);
        query(&nan_state, &enc_req);
        query(&nan_rate, &enc_req);
        if round.is_multiple_of(100) {
            query(&huge, &enc_req);
        }
        round += 1;
        let next = start + Duration::from_millis(10 * round);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    Ok(round)
}

fn decode_errors(s: &schemas::messages::AgentStatus) -> u64 {
    counter_sum(s, "decode_error.control.") + counter_sum(s, "decode_error.instruction.")
}

#[test]
fn malformed_flood_counted_no_crash_jitter_unchanged() -> TestResult {
    let mut stack = Stack::new("faults_flood", "malformed_flood", ROBOT)?;
    stack.start_policy(SERVICE)?;
    let eps = stack.policy_endpoints();
    stack.start_agent(&AgentSpec::small(ROBOT), &eps)?;
    let first = stack.wait_first_chunk(Duration::from_secs(30))?;
    std::thread::sleep(
        (first.at + Duration::from_secs(3)).saturating_duration_since(Instant::now()),
    );

    // Baseline: a full jitter window (10 s of ticks) with no flood.
    std::thread::sleep(WINDOW);
    let before = stack.observer.last_status().ok_or("no status")?;
    let policy_before = stack
        .observer
        .with(|s| s.policy.last().map(|p| p.msg.clone()))
        .ok_or("no policy status")?;

    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(Sent::default());
    let t_flood = Instant::now();
    let flooder = {
        let (session, stop, sent) = (stack.observer.session.clone(), stop.clone(), sent.clone());
        std::thread::spawn(move || flood(session, stop, sent))
    };
    std::thread::sleep(WINDOW);
    let during = stack.observer.last_status().ok_or("no status")?;
    stop.store(true, Ordering::Relaxed);
    let rounds = flooder.join().map_err(|_| "the flood thread panicked")??;
    let t_flood_end = Instant::now();
    let flood_s = (t_flood_end - t_flood).as_secs_f64();
    let to_agent = sent.agent.load(Ordering::Relaxed);
    let queries = sent.queries.load(Ordering::Relaxed);

    // Counters settle: every message counted, every query answered (policy status is 1 Hz).
    let settled = stack.observer.wait_status(
        "the agent to count every malformed message",
        t_flood,
        Duration::from_secs(10),
        |s| decode_errors(s) - decode_errors(&before) >= to_agent,
    );
    let answered = integration_tests::wait_until(
        "an error reply to every query",
        Duration::from_secs(15),
        Duration::from_millis(50),
        || {
            (sent.error_replies.load(Ordering::Relaxed) + sent.ok_replies.load(Ordering::Relaxed)
                >= queries)
                .then_some(())
        },
    );
    // A quiet window after the flood: jitter with the same machine load and no flood, so that
    // load from outside this test (other builds on the two cores) shows in both neighbours.
    let t_quiet = Instant::now();
    std::thread::sleep(WINDOW);
    stack.agent_alive()?;
    let policy_exit = stack.policies[0].proc.as_mut().and_then(|p| p.try_exit());
    assert!(
        policy_exit.is_none(),
        "the policy service exited: {policy_exit:?}"
    );
    let after = stack.observer.last_status().ok_or("no status")?;
    let policy_after = stack
        .observer
        .with(|s| s.policy.last().map(|p| p.msg.clone()))
        .ok_or("no policy status")?;
    let agent_counted = decode_errors(&after) - decode_errors(&before);
    let service_counted = policy_errors(&policy_after) - policy_errors(&policy_before);
    let errors = sent.error_replies.load(Ordering::Relaxed);
    let oks = sent.ok_replies.load(Ordering::Relaxed);
    let accepted_during = stack
        .observer
        .chunks_after(t_flood)
        .iter()
        .filter(|c| c.at < t_flood_end)
        .count();
    let quiet_s = t_quiet.elapsed().as_secs_f64();
    let limits = check_limits(&stack.observer.all_commands());
    let reference = (before.jitter_p99_us as f64).max(after.jitter_p99_us as f64);
    let tolerance = reference.max(JITTER_TOLERANCE_US);

    settled.map_err(|e| {
        format!(
            "{e}: the agent counted {agent_counted} of {to_agent} ({})",
            counters_text(&after, "decode_error.")
        )
    })?;
    answered.map_err(|e| format!("{e}: {errors} error + {oks} ok replies to {queries} queries"))?;
    assert_eq!(sent.put_failures.load(Ordering::Relaxed), 0, "sends failed");
    assert_eq!(
        agent_counted,
        to_agent,
        "{}",
        counters_text(&after, "decode_error.")
    );
    assert_eq!(
        oks, 0,
        "the service answered a malformed query with a chunk"
    );
    assert_eq!(errors, queries);
    assert!(
        service_counted >= queries,
        "the service counted {service_counted} errors for {queries} malformed queries"
    );
    assert_eq!(
        after.mode, before.mode,
        "the flood changed the agent's mode"
    );
    assert!(!after.estop_latched, "the flood latched the e-stop");
    assert_eq!(after.episode_id, before.episode_id);
    assert_eq!(after.instruction_id, before.instruction_id);
    assert_eq!(after.instruction, before.instruction);
    assert_eq!(
        counter_sum(&after, "inbound_dropped."),
        counter_sum(&before, "inbound_dropped.")
    );
    assert!(
        accepted_during >= 2,
        "only {accepted_during} chunks accepted during the flood"
    );
    // Enforced always: the control thread takes no lock it shares with the callbacks the flood
    // keeps busy (counters are atomic, its events have their own limiter, hand-offs use
    // try_lock), so the flood may cost it CPU time but never a wait.
    assert!(
        (during.jitter_p99_us as f64) <= reference + tolerance,
        "control-loop jitter p99 {:.0} us during the flood vs {:.0} us before and {:.0} us after (tolerance +{tolerance:.0} us)",
        during.jitter_p99_us,
        before.jitter_p99_us,
        after.jitter_p99_us
    );
    assert_eq!(
        limits.violations(),
        0,
        "commands outside limits: {:?}",
        limits.examples
    );
    let service_new: Vec<String> = policy_after
        .errors
        .iter()
        .map(|c| {
            let old = policy_before
                .errors
                .iter()
                .find(|o| o.name == c.name)
                .map_or(0, |o| o.value);
            format!("{}=+{}", c.name, c.value - old)
        })
        .collect();
    report(&format!(
        "faults_flood::malformed_flood: {rounds} rounds in {flood_s:.1} s: {to_agent} bad messages to the agent, {queries} bad queries to \
         the service ({:.1} MB); agent counted {agent_counted} ({}), service answered {errors} with errors and counted {service_counted} ({}); \
         no crash, mode/episode/instruction unchanged, no e-stop; chunks accepted during the flood {accepted_during}, starved ticks +{}; \
         jitter p99 {:.0} us before, {:.0} us during, {:.0} us after ({quiet_s:.1} s quiet; tolerance +{tolerance:.0} us), \
         max {:.0}/{:.0}/{:.0} us; realtime_failed={}",
        sent.bytes.load(Ordering::Relaxed) as f64 / 1e6,
        counters_text(&after, "decode_error."),
        service_new.join(","),
        after.starved_ticks - before.starved_ticks,
        before.jitter_p99_us,
        during.jitter_p99_us,
        after.jitter_p99_us,
        before.jitter_max_us,
        during.jitter_max_us,
        after.jitter_max_us,
        counter(&after, "control_realtime_failed"),
    ));
    Ok(())
}
