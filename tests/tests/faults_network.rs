//! Network faults between the robot agent and the policy service (issue 7, item 4 d-e), with
//! the real binaries; the agent reaches the service only through a link the test controls.
//!
//! - `network_cut_5s_holds_then_resumes`: the agent<->policy link is cut for 5 s twice:
//!   first severed (every connection closed, new ones refused: a crashed switch or an
//!   interface down long enough for the peers to notice), then stalled (connections stay open
//!   but nothing is forwarded: a cable pulled for less than Zenoh's 10 s lease, TCP
//!   retransmitting). Each time the robot holds once its queue drains, still, and resumes
//!   after the link is back. Requests time out during the cut; their replies (the stall's
//!   backlog) never reach the executor: the agent's Zenoh query shares the requester's
//!   timeout, so Zenoh drops a reply after it (`reply_late`, the agent's count of replies to
//!   requests it gave up on, stays 0), and no command comes from a chunk the agent did not
//!   accept within its age limit.
//! - `slow_policy_no_stale_action`: a relay adds 1.4 s +/- 0.1 s each way, so a chunk arrives
//!   ~3 s after its observation, longer than the chunk horizon (64 steps at 25 Hz = 2.56 s)
//!   and the agent's age limit (1.5 s). Every reply is rejected as too old and counted; no
//!   chunk is accepted and no chunk action is ever executed; the robot holds still.
//!
//! Both check every command against the embodiment's limits. The tests run one at a time.

use integration_tests::relay::{DelayModel, Relay, Route};
use integration_tests::stack::*;
use schemas::messages::{ActionChunk, JointCommand};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

/// The longest a chunk's actions can run: 64 steps at 25 Hz.
const HORIZON: Duration = Duration::from_millis(64 * 40);
/// The shipped `executor.max_chunk_age_ms`.
const MAX_AGE_MS: f64 = 1500.0;
const CUT: Duration = Duration::from_secs(5);

struct Phase {
    name: &'static str,
    hold_after_s: f64,
    hold_commands: usize,
    not_hold: usize,
    drift: f32,
    accepted_during: usize,
    /// Accepted during the cut, but for observations from before it: replies that crossed the
    /// link before the cut and reached the executor at its next tick.
    crossed_before: usize,
    resume_after_s: f64,
    failed: u64,
    timed_out: u64,
    late: u64,
    rejected: u64,
}

#[test]
fn network_cut_5s_holds_then_resumes() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let robot = "fd_bot";
    let mut stack = Stack::new("faults_network", "network_cut", robot)?;
    stack.start_policy("fd-policy")?;
    let link = CutLink::start(addr(stack.policies[0].port))?;
    stack.start_agent(&AgentSpec::small(robot), &[link.endpoint()])?;
    let first = stack.wait_first_chunk(Duration::from_secs(30))?;
    std::thread::sleep(
        (first.at + Duration::from_secs(5)).saturating_duration_since(Instant::now()),
    );

    let mut phases = Vec::new();
    for name in ["sever", "stall"] {
        let before = stack.observer.last_status().ok_or("no status")?;
        let t_cut = Instant::now();
        let cut_ns = now_ns();
        match name {
            "sever" => link.sever(),
            _ => link.stall(),
        }
        std::thread::sleep(CUT);
        let at_restore = stack.observer.last_status().ok_or("no status")?;
        let t_restore = Instant::now();
        link.restore();
        let resumed = stack
            .observer
            .wait_status(
                &format!("a chunk accepted after the {name} ended"),
                t_restore,
                Duration::from_secs(20),
                |s| s.chunks_accepted > at_restore.chunks_accepted,
            )
            .map_err(|e| stack.agent_err(e))?;
        stack.agent_alive()?;
        let cmds = stack.observer.commands_between(t_cut, t_restore);
        let first_hold = cmds
            .iter()
            .position(|c| is_hold(&c.msg))
            .ok_or_else(|| format!("{name}: the robot never held during the cut"))?;
        let held = &cmds[first_hold..];
        // Only chunks for observations made during the cut crossed a cut link.
        let (earlier, during) = stack
            .observer
            .chunks_split_at_fault(t_cut, t_restore, cut_ns);
        let (crossed_before, accepted_during) = (earlier.len(), during.len());
        // Let the backlog (late replies) arrive and the queue refill before the next phase.
        std::thread::sleep(Duration::from_secs(3));
        let after = stack.observer.last_status().ok_or("no status")?;
        phases.push(Phase {
            name,
            hold_after_s: (cmds[first_hold].at - t_cut).as_secs_f64(),
            hold_commands: held.len(),
            not_hold: held.iter().filter(|c| !is_hold(&c.msg)).count(),
            drift: held
                .iter()
                .map(|c| max_diff(&c.msg, &held[0].msg))
                .fold(0.0, f32::max),
            accepted_during,
            crossed_before,
            resume_after_s: (resumed.at - t_restore).as_secs_f64(),
            failed: after.requests_failed - before.requests_failed,
            timed_out: after.requests_timed_out - before.requests_timed_out,
            late: counter(&after, "reply_late") - counter(&before, "reply_late"),
            rejected: after.chunks_rejected - before.chunks_rejected,
        });
    }
    let last = stack.observer.last_status().ok_or("no status")?;
    let commands = stack.observer.all_commands();
    let chunks: Vec<ActionChunk> = stack
        .observer
        .with(|s| s.chunks.iter().map(|c| c.msg.clone()).collect());
    let limits = check_limits(&commands);
    let stale = stale_check(&chunks, &commands);

    for p in &phases {
        assert!(
            p.hold_after_s <= HORIZON.as_secs_f64() + 0.5,
            "{}: held only after {:.2} s",
            p.name,
            p.hold_after_s
        );
        assert_eq!(
            p.not_hold, 0,
            "{}: non-HOLD commands after the hold began",
            p.name
        );
        assert!(
            p.drift <= 1e-6,
            "{}: held position drifted {}",
            p.name,
            p.drift
        );
        assert_eq!(
            p.accepted_during, 0,
            "{}: chunks accepted through a cut link",
            p.name
        );
        assert!(
            p.failed + p.timed_out >= 1,
            "{}: no request failed while the link was cut (was it really cut?)",
            p.name
        );
        // The backlog's replies came after their requests were given up: Zenoh must have
        // dropped them (a reply reaching the agent after its timeout is a reply it could
        // mistake for a live one if the id check ever slipped).
        assert_eq!(
            p.late, 0,
            "{}: replies to abandoned requests reached the agent",
            p.name
        );
        assert!(
            p.resume_after_s <= 12.0,
            "{}: resumed only {:.1} s after the link came back",
            p.name,
            p.resume_after_s
        );
    }
    assert!(running(&last), "mode {} at the end", last.mode);
    assert_eq!(last.chunks_rejected, counter_sum(&last, "chunk_rejected."));
    assert_eq!(
        stale.unknown_request, 0,
        "commands from chunks never accepted"
    );
    assert!(
        stale.max_accept_age_ms <= MAX_AGE_MS,
        "a chunk was accepted {:.0} ms after its observation (limit {MAX_AGE_MS})",
        stale.max_accept_age_ms
    );
    assert!(
        stale.max_exec_lag_ms <= HORIZON.as_secs_f64() * 1e3 + 100.0,
        "an action ran {:.0} ms after its observation",
        stale.max_exec_lag_ms
    );
    assert_eq!(
        limits.violations(),
        0,
        "commands outside limits: {:?}",
        limits.examples
    );
    let text: Vec<String> = phases
        .iter()
        .map(|p| {
            format!(
                "{} 5 s: HOLD after {:.2} s, {} HOLD commands, drift {:.1e}, 0 accepted ({} from before the cut); resumed {:.2} s after restore; \
                 requests failed +{} timed out +{}, late replies dropped +{}, chunks rejected +{}",
                p.name,
                p.hold_after_s,
                p.hold_commands,
                p.drift,
                p.crossed_before,
                p.resume_after_s,
                p.failed,
                p.timed_out,
                p.late,
                p.rejected
            )
        })
        .collect();
    report(&format!(
        "faults_network::network_cut: {}; link connections accepted {} refused {}; accepted chunks' age at acceptance max {:.0} ms \
         (limit {MAX_AGE_MS}), action lag max {:.0} ms (horizon {} ms); rejected by reason: {}; {} commands within limits",
        text.join("; "),
        link.accepted.load(std::sync::atomic::Ordering::Relaxed),
        link.refused.load(std::sync::atomic::Ordering::Relaxed),
        stale.max_accept_age_ms,
        stale.max_exec_lag_ms,
        HORIZON.as_millis(),
        counters_text(&last, "chunk_rejected."),
        limits.commands,
    ));
    Ok(())
}

#[test]
fn slow_policy_no_stale_action() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let robot = "fe_bot";
    let mut stack = Stack::new("faults_network", "slow_policy", robot)?;
    stack.start_policy("fe-policy")?;
    let relay = Relay::start(
        &[Route {
            listen: "127.0.0.1:0".parse()?,
            target: addr(stack.policies[0].port),
        }],
        DelayModel {
            delay: Duration::from_millis(1400),
            jitter: Duration::from_millis(100),
            max_queued_segments: 4096,
        },
        11,
    )?;
    // A request timeout above the round trip, so the replies reach the executor's age check
    // (with the shipped 2 s they would be dropped earlier, as late replies).
    let spec = AgentSpec::small(robot).with("requester", "timeout_ms", 6000);
    stack.start_agent(&spec, &[format!("tcp/{}", relay.local_addrs()[0])])?;
    let t0 = stack.agent_started.expect("agent started");
    let enough = stack
        .observer
        .wait_status(
            "4 replies rejected as too old",
            t0,
            Duration::from_secs(60),
            |s| counter(s, "chunk_rejected.too_old") >= 4,
        )
        .map_err(|e| stack.agent_err(e))?;
    stack.agent_alive()?;
    let s = enough.msg;
    let commands: Vec<JointCommand> = stack.observer.all_commands();
    let chunk_commands = commands.iter().filter(|c| is_chunk(c)).count();
    let hold_commands = commands.iter().filter(|c| is_hold(c)).count();
    let first_cmd = commands.first().ok_or("no commands")?.clone();
    let drift = commands
        .iter()
        .map(|c| max_diff(c, &first_cmd))
        .fold(0.0, f32::max);
    let republished = stack.observer.with(|s| s.chunks.len());
    let limits = check_limits(&commands);
    let ages: Vec<f64> = stack.observer.with(|seen| {
        seen.events
            .iter()
            .filter(|e| e.msg.reason == "too_old")
            .filter_map(|e| {
                let rest = e.msg.message.split("observation is ").nth(1)?;
                rest.split(" ms").next()?.trim().parse().ok()
            })
            .collect()
    });

    assert_eq!(
        s.chunks_accepted, 0,
        "a chunk older than the horizon was accepted"
    );
    assert_eq!(republished, 0, "the agent republished (executed) a chunk");
    assert_eq!(chunk_commands, 0, "{chunk_commands} chunk actions executed");
    assert!(drift <= 1e-6, "the robot moved by {drift} without a chunk");
    assert_eq!(s.chunks_rejected, counter_sum(&s, "chunk_rejected."));
    assert!(!ages.is_empty(), "no too_old rejection events");
    let min_age = ages.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(
        min_age > HORIZON.as_secs_f64() * 1e3,
        "a rejected reply was only {min_age:.0} ms old: the test's policy is not slower than the horizon"
    );
    assert_eq!(
        limits.violations(),
        0,
        "commands outside limits: {:?}",
        limits.examples
    );
    report(&format!(
        "faults_network::slow_policy: relay 1.4 s +/- 0.1 s each way (mean applied {:.0} ms); replies {:.0}-{:.0} ms after their \
         observation (horizon {} ms, limit {MAX_AGE_MS} ms): rejected {} ({}), accepted 0, late {} , requests sent {} failed {} \
         timed out {}; {} commands ({hold_commands} HOLD, {} chunk actions), drift {:.1e}, within limits; agent rtt p50 {:.0} ms",
        relay.stats.mean_delay().unwrap_or_default().as_secs_f64() * 1e3,
        min_age,
        ages.iter().cloned().fold(0.0, f64::max),
        HORIZON.as_millis(),
        s.chunks_rejected,
        counters_text(&s, "chunk_rejected."),
        counter(&s, "reply_late"),
        s.requests_sent,
        s.requests_failed,
        s.requests_timed_out,
        commands.len(),
        chunk_commands,
        drift,
        s.rtt_p50_ms,
    ));
    Ok(())
}
