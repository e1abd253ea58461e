//! Policy-service faults with the real binaries over loopback Zenoh (issue 7, item 4 a-c).
//!
//! - `killed_policy_robot_holds_within_limits`: SIGKILL the only service mid-episode; the
//!   agent plays out what it has queued, then holds: every command from then on is HOLD and
//!   equal to the first one; no command ever leaves the embodiment's limits.
//! - `restarted_policy_agent_resumes`: kill it, let the robot hold, start the service again
//!   (same id and port): the same agent process accepts new chunks.
//! - `two_replicas_one_killed_other_serves`: two services; SIGKILL the one serving; the other
//!   serves the next request, with at most one request lost (failed + timed out). The kill
//!   lands while a request is on its way to the victim (seen on a zero-delay relay in front of
//!   each replica), so the loss bound is tested at its worst moment.
//!
//! Each test prints one summary line. The tests share two cores: they run one at a time.

use integration_tests::relay::{DelayModel, Relay, Route};
use integration_tests::stack::*;
use integration_tests::wait_until;
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

/// Steps per chunk of the small model over the 25 Hz loop: the longest the queue can last.
const HORIZON: Duration = Duration::from_millis(64 * 40);

/// A running stack that has been accepting chunks for a few seconds.
fn warmed_stack(test: &str, robot: &str, services: &[&str]) -> Result<Stack, BoxError> {
    let mut stack = Stack::new("faults_policy", test, robot)?;
    for s in services {
        stack.start_policy(s)?;
    }
    let eps = stack.policy_endpoints();
    stack.start_agent(&AgentSpec::small(robot), &eps)?;
    let first = stack.wait_first_chunk(Duration::from_secs(30))?;
    // Warm-up: the first chunk plus 5 s.
    let warm = first.at + Duration::from_secs(5);
    std::thread::sleep(warm.saturating_duration_since(Instant::now()));
    Ok(stack)
}

/// After `from`: when commands turned to HOLD, and whether they then stayed HOLD and equal.
struct HoldCheck {
    /// Seconds from `from` to the first HOLD command.
    hold_after_s: f64,
    chunk_commands_before: usize,
    hold_commands: usize,
    /// Commands after the first HOLD that are not HOLD.
    not_hold_after: usize,
    /// Largest change of any joint across the HOLD commands.
    drift: f32,
}

fn hold_check(stack: &Stack, from: Instant, to: Instant) -> Result<HoldCheck, BoxError> {
    let cmds = stack.observer.commands_between(from, to);
    let first = cmds
        .iter()
        .position(|c| is_hold(&c.msg))
        .ok_or("the robot never held after the fault")?;
    let reference = &cmds[first].msg;
    let after = &cmds[first..];
    Ok(HoldCheck {
        hold_after_s: (cmds[first].at - from).as_secs_f64(),
        chunk_commands_before: cmds[..first].iter().filter(|c| is_chunk(&c.msg)).count(),
        hold_commands: after.iter().filter(|c| is_hold(&c.msg)).count(),
        not_hold_after: after.iter().filter(|c| !is_hold(&c.msg)).count(),
        drift: after
            .iter()
            .map(|c| max_diff(&c.msg, reference))
            .fold(0.0, f32::max),
    })
}

#[test]
fn killed_policy_robot_holds_within_limits() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut stack = warmed_stack("killed_policy", "fa_bot", &["fa-policy"])?;
    let before = stack.observer.last_status().ok_or("no status")?;
    let t_kill = Instant::now();
    let kill_ns = now_ns();
    stack.kill_policy(0)?;
    // Long enough for the queue to drain (<= one horizon) and the watchdog (4 s) to fire.
    std::thread::sleep(Duration::from_secs(7));
    stack.agent_alive()?;
    let end = Instant::now();
    let after = stack.observer.last_status().ok_or("no status")?;
    let h = hold_check(&stack, t_kill, end)?;
    let limits = check_limits(&stack.observer.all_commands());
    // Only chunks for observations made after the kill can claim to come from a dead service.
    let (in_flight, after_kill) = stack.observer.chunks_split_at_fault(t_kill, end, kill_ns);
    let (in_flight, accepted_after) = (in_flight.len(), after_kill.len());

    assert!(running(&after), "mode {} after the kill", after.mode);
    assert_eq!(accepted_after, 0, "chunks accepted with no service");
    assert!(
        h.hold_after_s <= HORIZON.as_secs_f64() + 0.5,
        "held only {:.2} s after the kill (queue lasts at most {:?})",
        h.hold_after_s,
        HORIZON
    );
    assert_eq!(
        h.not_hold_after, 0,
        "commands other than HOLD after the hold began"
    );
    assert!(h.drift <= 1e-6, "held position drifted by {}", h.drift);
    assert!(
        h.hold_commands as f64 >= 0.8 * 25.0 * (7.0 - h.hold_after_s),
        "only {} HOLD commands",
        h.hold_commands
    );
    assert_eq!(
        limits.violations(),
        0,
        "commands outside limits: {:?}",
        limits.examples
    );
    let failed = after.requests_failed - before.requests_failed;
    let timed_out = after.requests_timed_out - before.requests_timed_out;
    assert!(
        failed + timed_out >= 1,
        "no failed request while the service was dead"
    );
    report(&format!(
        "faults_policy::killed_policy: SIGKILL with {:.2} s queued ({in_flight} reply in flight, accepted after it) -> {} chunk commands played out, HOLD after {:.2} s, \
         then {} HOLD commands, 0 others, drift {:.1e}; starved ticks +{}, watchdog {}, requests failed +{failed} timed out +{timed_out} \
         ({}); {} commands checked against limits ({} steps), 0 violations",
        before.queue_seconds,
        h.chunk_commands_before,
        h.hold_after_s,
        h.hold_commands,
        h.drift,
        after.starved_ticks - before.starved_ticks,
        counter(&after, "watchdog"),
        counters_text(&after, "request_failed."),
        limits.commands,
        limits.steps_checked,
    ));
    Ok(())
}

#[test]
fn restarted_policy_agent_resumes() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let mut stack = warmed_stack("restarted_policy", "fb_bot", &["fb-policy"])?;
    let agent_pid = stack.agent.as_ref().expect("agent").pid();
    let t_kill = Instant::now();
    stack.kill_policy(0)?;
    // Wait until the robot holds, then 2 s more with no service at all.
    let held = stack.observer.wait_status(
        "the agent to starve after the kill",
        t_kill,
        HORIZON + Duration::from_secs(3),
        |s| s.queue_depth == 0,
    )?;
    std::thread::sleep(Duration::from_secs(2));
    let before = stack.observer.last_status().ok_or("no status")?;
    let t_restart = Instant::now();
    stack.restart_policy(0)?;
    let t_up = Instant::now();
    let resumed = stack
        .observer
        .wait_status(
            "a chunk accepted from the restarted service",
            t_restart,
            Duration::from_secs(20),
            |s| s.chunks_accepted > before.chunks_accepted,
        )
        .map_err(|e| stack.agent_err(e))?;
    // A few more chunks, then check the agent is the same process, never restarted.
    let more = stack.observer.wait_status(
        "3 more chunks after the restart",
        t_restart,
        Duration::from_secs(20),
        |s| s.chunks_accepted >= before.chunks_accepted + 3,
    )?;
    stack.agent_alive()?;
    let pid_now = stack.agent.as_ref().expect("agent").pid();
    let h = hold_check(&stack, t_kill, t_restart)?;
    let ticks_monotonic = stack.observer.with(|s| {
        s.status
            .windows(2)
            .all(|w| w[1].msg.ticks >= w[0].msg.ticks)
    });
    let chunk_cmds_after = stack
        .observer
        .commands_between(resumed.at, Instant::now())
        .iter()
        .filter(|c| is_chunk(&c.msg))
        .count();
    let limits = check_limits(&stack.observer.all_commands());

    assert_eq!(pid_now, agent_pid);
    assert!(
        ticks_monotonic,
        "the agent's tick counter went back (a restart?)"
    );
    assert!(
        running(&more.msg),
        "mode {} after the restart",
        more.msg.mode
    );
    assert_eq!(
        more.msg.episode_id, before.episode_id,
        "the agent started a new episode"
    );
    assert_eq!(more.msg.last_service_id, "fb-policy");
    assert!(chunk_cmds_after > 0, "no chunk executed after the restart");
    assert_eq!(
        h.not_hold_after, 0,
        "not holding while the service was dead"
    );
    assert_eq!(
        limits.violations(),
        0,
        "commands outside limits: {:?}",
        limits.examples
    );
    report(&format!(
        "faults_policy::restarted_policy: killed; HOLD after {:.2} s (queue empty {:.2} s after the kill); down {:.1} s; \
         service up {:.2} s after restart; first new chunk accepted {:.2} s after restart ({:.2} s after it was up), \
         3 more by {:.2} s; same agent pid {agent_pid}, episode {}, ticks monotonic; requests failed {} timed out {} over the outage; \
         {} commands within limits",
        h.hold_after_s,
        (held.at - t_kill).as_secs_f64(),
        (t_restart - t_kill).as_secs_f64(),
        (t_up - t_restart).as_secs_f64(),
        (resumed.at - t_restart).as_secs_f64(),
        (resumed.at - t_up).as_secs_f64(),
        (more.at - t_restart).as_secs_f64(),
        more.msg.episode_id,
        before.requests_failed,
        before.requests_timed_out,
        limits.commands,
    ));
    Ok(())
}

#[test]
fn two_replicas_one_killed_other_serves() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let robot = "fc_bot";
    let mut stack = Stack::new("faults_policy", "two_replicas", robot)?;
    stack.start_policy("fc-a")?;
    stack.start_policy("fc-b")?;
    // The agent reaches each replica through a zero-delay relay, whose byte counter shows when
    // a request (six camera frames inline, tens of KB) is on its way to that replica.
    let relays: Vec<Relay> = stack
        .policies
        .iter()
        .map(|p| {
            Relay::start(
                &[Route {
                    listen: "127.0.0.1:0".parse().expect("addr"),
                    target: addr(p.port),
                }],
                DelayModel {
                    delay: Duration::ZERO,
                    jitter: Duration::ZERO,
                    max_queued_segments: 4096,
                },
                7,
            )
        })
        .collect::<Result<_, _>>()?;
    let eps: Vec<String> = relays
        .iter()
        .map(|r| format!("tcp/{}", r.local_addrs()[0]))
        .collect();
    stack.start_agent(&AgentSpec::small(robot), &eps)?;
    let first = stack.wait_first_chunk(Duration::from_secs(30))?;
    std::thread::sleep(
        (first.at + Duration::from_secs(5)).saturating_duration_since(Instant::now()),
    );

    let serving = stack
        .observer
        .last_status()
        .ok_or("no status")?
        .last_service_id;
    let victim = stack
        .policies
        .iter()
        .position(|p| p.service == serving)
        .ok_or_else(|| format!("the agent names an unknown service {serving:?}"))?;
    let survivor = stack.policies[1 - victim].service.clone();
    let served_before: Vec<String> = stack
        .observer
        .with(|s| s.chunks.iter().map(|c| c.msg.service_id.clone()).collect());
    // Kill the serving replica just after a request has gone to it (mid-inference), the
    // worst moment: that request is the one that may be lost.
    let bytes = &relays[victim].stats.bytes;
    let mut last = bytes.load(Ordering::Relaxed);
    let request_seen = wait_until(
        "a request on its way to the serving replica",
        Duration::from_secs(10),
        Duration::from_millis(1),
        || {
            let now = bytes.load(Ordering::Relaxed);
            let jump = now - last;
            last = now;
            (jump >= 20_000).then_some(jump)
        },
    )?;
    let before = stack.observer.last_status().ok_or("no status")?;
    let t_kill = Instant::now();
    stack.kill_policy(victim)?;
    let window = Duration::from_secs(10);
    std::thread::sleep(window);
    stack.agent_alive()?;
    let after = stack.observer.last_status().ok_or("no status")?;
    let chunks_after = stack.observer.chunks_after(t_kill);
    let from_survivor: Vec<_> = chunks_after
        .iter()
        .filter(|c| c.msg.service_id == survivor)
        .collect();
    let from_victim = chunks_after.len() - from_survivor.len();
    let failed = after.requests_failed - before.requests_failed;
    let timed_out = after.requests_timed_out - before.requests_timed_out;
    let lost = failed + timed_out;
    let first_s = from_survivor.first().map(|c| (c.at - t_kill).as_secs_f64());
    let starved = after.starved_ticks - before.starved_ticks;
    let limits = check_limits(&stack.observer.all_commands());

    assert!(
        from_survivor.len() >= 3,
        "the survivor {survivor} served {} chunks in {window:?}",
        from_survivor.len()
    );
    assert!(
        from_victim <= 1,
        "{from_victim} chunks from the killed replica after the kill"
    );
    assert!(
        lost <= 1,
        "{lost} requests lost (failed {failed}, timed out {timed_out}: {})",
        counters_text(&after, "request_failed.")
    );
    assert_eq!(after.last_service_id, survivor);
    assert_eq!(
        limits.violations(),
        0,
        "commands outside limits: {:?}",
        limits.examples
    );
    let n_a = served_before.iter().filter(|s| *s == "fc-a").count();
    report(&format!(
        "faults_policy::two_replicas: before the kill fc-a served {n_a}, fc-b {}; SIGKILL {serving} with a request in flight \
         ({request_seen} bytes forwarded to it just before) -> {survivor} served {} chunks in the next {}s (first after {:.2} s), \
         {from_victim} from the killed one; requests lost {lost} (failed {failed}: {}, timed out {timed_out}), starved ticks +{starved}",
        served_before.len() - n_a,
        from_survivor.len(),
        window.as_secs(),
        first_s.unwrap_or(f64::NAN),
        counters_text(&after, "request_failed."),
    ));
    Ok(())
}
