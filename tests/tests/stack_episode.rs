//! The whole stack as three separate processes over loopback Zenoh (issue 7, item 2).
//!
//! `policy-service serve` (the shipped small random model), `robot-agent` (the shipped
//! `sim_aloha.toml`: 640x480 cameras at 25 Hz, 25 Hz control, autostart) and
//! `operator-console record`, all from `target/release`, run a 60-second simulated episode.
//!
//! Warm-up is defined as the first accepted chunk plus 5 s (cold caches and the first round
//! trips, which the agent excludes from its RTT statistics). Checked:
//!
//! - after warm-up the agent never starves: its `starved_ticks` does not move, and the
//!   recording holds no HOLD command while running;
//! - every chunk is accepted or rejected with a counted reason: `chunks_rejected` equals the
//!   sum of the `chunk_rejected.<reason>` counters, and every request sent is accounted for
//!   (accepted + rejected + failed + timed out + dropped, with at most `max_in_flight` = 1
//!   outstanding); the chunks republished on `rdt/<robot>/chunk` in the file match the
//!   agent's accepted count between its first and last recorded status;
//! - the recording (read back by `operator-console review --json` and by the `mcap` crate)
//!   holds every topic at its rate: joint_state and command at 25 Hz +/- 10%, status at
//!   2-5 Hz, the policy status at ~1 Hz (0.8-1.2), and chunks;
//! - the recording holds every camera frame the agent published between its first and last
//!   recorded status (its `frames_published.<camera>` counters). The cameras' own rate is a
//!   property of rendering on a CPU shared with the policy (benchmarked by `robot-agent
//!   bench`), so it is only held to a floor of 15 Hz here;
//! - every recorded command is within the embodiment's position and velocity limits.

use integration_tests::stack::*;
use schemas::messages::{ActionChunk, AgentStatus, JointCommand};
use std::time::{Duration, Instant};

const ROBOT: &str = "ep_bot";
const SERVICE: &str = "ep-policy";
const EPISODE: Duration = Duration::from_secs(60);
const WARM_UP: Duration = Duration::from_secs(5);

fn within(x: f64, lo: f64, hi: f64) -> bool {
    (lo..=hi).contains(&x)
}

#[test]
fn sixty_second_episode_three_processes() -> TestResult {
    let mut stack = Stack::new("stack_episode", "sixty_second_episode", ROBOT)?;
    let out = stack.dir.join("episode.mcap");
    stack.start_recorder(&out, None)?;
    stack.start_policy(SERVICE)?;
    let eps = stack.policy_endpoints();
    stack.start_agent(&AgentSpec::shipped(ROBOT), &eps)?;
    let t0 = stack.agent_started.expect("agent started");

    let first = stack.wait_first_chunk(Duration::from_secs(30))?;
    let warm = first.at + WARM_UP;
    let first_chunk_s = (first.at - t0).as_secs_f64();
    let end = t0 + EPISODE;
    assert!(
        warm < end,
        "the first chunk came too late: {first_chunk_s:.1} s"
    );
    while Instant::now() < end {
        std::thread::sleep(Duration::from_millis(200));
        stack.agent_alive()?;
    }
    let at_warm = stack
        .observer
        .status_after(warm)
        .ok_or("no status after the warm-up")?;
    let last = stack.observer.last_status().ok_or("no status")?;
    // Stop the recorder first (SIGTERM: it closes the file properly), then the rest.
    let mut recorder = stack.recorder.take().expect("recorder");
    recorder.stop(Duration::from_secs(10));
    let rec_status = recorder.try_exit();
    drop(stack.agent.take());
    for p in &mut stack.policies {
        drop(p.proc.take());
    }
    assert!(
        rec_status.is_some_and(|s| s.success()),
        "the recorder did not exit cleanly: {rec_status:?}\n{}",
        recorder.log_tail(20)
    );

    // --- The agent's own accounting ---------------------------------------------------
    assert!(running(&last), "agent mode {} at the end", last.mode);
    let starved_after_warm = last.starved_ticks - at_warm.msg.starved_ticks;
    let by_reason = counter_sum(&last, "chunk_rejected.");
    assert_eq!(
        last.chunks_rejected,
        by_reason,
        "rejected chunks without a counted reason: {}",
        counters_text(&last, "chunk_rejected.")
    );
    let dropped = counter(&last, "inbound_dropped.chunk");
    let accounted = last.chunks_accepted
        + last.chunks_rejected
        + last.requests_failed
        + last.requests_timed_out
        + dropped;
    assert!(
        accounted <= last.requests_sent && last.requests_sent - accounted <= 1,
        "requests unaccounted for: sent {} vs accepted {} + rejected {} + failed {} + timed out {} + dropped {}",
        last.requests_sent,
        last.chunks_accepted,
        last.chunks_rejected,
        last.requests_failed,
        last.requests_timed_out,
        dropped
    );
    assert!(
        last.chunks_accepted >= 15,
        "only {} chunks in 60 s",
        last.chunks_accepted
    );
    assert_eq!(
        starved_after_warm, 0,
        "the agent starved {starved_after_warm} ticks after the warm-up"
    );

    // --- The recording, as the console reviews it ----------------------------------------
    let path = out.to_str().ok_or("non-UTF-8 path")?;
    let review = console_json(&stack.bins, &["review", path, "--json"])?;
    assert_eq!(review["complete"], true, "the recording is not complete");
    let cam_topics: Vec<String> = ["exterior", "left_wrist", "right_wrist"]
        .iter()
        .map(|c| format!("rdt/{ROBOT}/cam/{c}"))
        .collect();
    let mut rates = Vec::new();
    let mut check_rate = |topic: &str, lo: f64, hi: f64| -> TestResult {
        let (count, rate) =
            review_topic(&review, topic).ok_or_else(|| format!("no topic {topic} in the file"))?;
        // "rdt/<robot>/cam/exterior" -> "cam/exterior", "rdt/policy/<id>/status" -> "<id>/status".
        let parts: Vec<&str> = topic.rsplit('/').take(2).collect();
        rates.push(format!("{}/{}={rate:.2}", parts[1], parts[0]));
        assert!(
            within(rate, lo, hi),
            "{topic}: {rate:.2} Hz ({count} messages), expected {lo}-{hi} Hz"
        );
        Ok(())
    };
    for t in &cam_topics {
        check_rate(t, 15.0, 27.5)?;
    }
    check_rate(&format!("rdt/{ROBOT}/joint_state"), 22.5, 27.5)?;
    check_rate(&format!("rdt/{ROBOT}/command"), 22.5, 27.5)?;
    check_rate(&format!("rdt/{ROBOT}/status"), 2.0, 5.0)?;
    check_rate(&format!("rdt/policy/{SERVICE}/status"), 0.8, 1.2)?;
    let (chunk_count, _) =
        review_topic(&review, &format!("rdt/{ROBOT}/chunk")).ok_or("no chunk topic in the file")?;
    assert!(chunk_count > 0, "no chunks recorded");
    let recorder_dropped = review["dropped"]["recorder_dropped"].as_u64().unwrap_or(0);
    assert_eq!(recorder_dropped, 0, "the recorder dropped messages");

    // --- The recording, message by message ------------------------------------------------
    let msgs = read_recording(&out)?;
    let commands: Vec<(u64, JointCommand)> = decode_topic(&msgs, &format!("rdt/{ROBOT}/command"));
    let statuses: Vec<(u64, AgentStatus)> = decode_topic(&msgs, &format!("rdt/{ROBOT}/status"));
    let chunks: Vec<(u64, ActionChunk)> = decode_topic(&msgs, &format!("rdt/{ROBOT}/chunk"));
    let limits = check_limits(&commands.iter().map(|(_, c)| c.clone()).collect::<Vec<_>>());
    assert_eq!(
        limits.violations(),
        0,
        "commands outside the embodiment's limits: {:?}",
        limits.examples
    );
    // Steady-state rates over the window after warm-up, from the file's log times.
    let warm_ns = now_ns() - warm.elapsed().as_nanos() as u64;
    let last_ns = msgs.iter().map(|m| m.log_time).max().unwrap_or(0);
    let window_s = (last_ns.saturating_sub(warm_ns)) as f64 / 1e9;
    assert!(window_s > 40.0, "steady window only {window_s:.1} s");
    let window_rate = |topic: &str| {
        msgs.iter()
            .filter(|m| m.topic == topic && m.log_time >= warm_ns)
            .count() as f64
            / window_s
    };
    let mut steady = Vec::new();
    for t in &cam_topics {
        steady.push(format!("{:.2}", window_rate(t)));
    }
    for t in [
        format!("rdt/{ROBOT}/joint_state"),
        format!("rdt/{ROBOT}/command"),
    ] {
        let r = window_rate(&t);
        steady.push(format!("{:.2}", r));
        assert!(
            within(r, 22.5, 27.5),
            "{t}: {r:.2} Hz after the warm-up, expected 25 +/- 10%"
        );
    }
    let hold_after_warm = commands
        .iter()
        .filter(|(t, c)| *t >= warm_ns && is_hold(c))
        .count();
    assert_eq!(
        hold_after_warm, 0,
        "{hold_after_warm} HOLD commands recorded after the warm-up"
    );
    // Chunks republished between the first and last recorded status match the agent's count.
    let (first_t, first_s) = statuses.first().ok_or("no status recorded")?;
    let (last_t, last_s) = statuses.last().ok_or("no status recorded")?;
    let chunks_between = chunks
        .iter()
        .filter(|(t, _)| t > first_t && t <= last_t)
        .count() as i64;
    let agent_between = (last_s.chunks_accepted - first_s.chunks_accepted) as i64;
    assert!(
        (chunks_between - agent_between).abs() <= 1,
        "{chunks_between} chunks recorded between statuses, the agent accepted {agent_between}"
    );
    // So do the camera frames: the agent counts each frame it published. A frame published
    // just before a status may be logged just after it, so one per edge is allowed.
    for (topic, camera) in cam_topics
        .iter()
        .zip(["exterior", "left_wrist", "right_wrist"])
    {
        let name = format!("frames_published.{camera}");
        let published = (counter(last_s, &name) - counter(first_s, &name)) as i64;
        let recorded = msgs
            .iter()
            .filter(|m| &m.topic == topic && m.log_time > *first_t && m.log_time <= *last_t)
            .count() as i64;
        assert!(
            published > 0 && (recorded - published).abs() <= 2,
            "{topic}: {recorded} frames recorded between statuses, the agent published {published}"
        );
    }

    report(&format!(
        "stack_episode: 60 s episode: first chunk after {first_chunk_s:.1} s, warm-up = first chunk + 5 s; \
         chunks accepted {} rejected {} (by reason: {}), requests sent {} failed {} timed out {}; \
         starved ticks {} in all, {starved_after_warm} after warm-up, HOLD commands after warm-up {hold_after_warm}; \
         rtt p50/p95 {:.0}/{:.0} ms; jitter p99 {:.0} us; review rates Hz: {}; steady (after warm-up) cam/js/cmd Hz: {}; \
         chunks recorded {chunk_count}; {} commands within limits ({} steps checked); {} messages, recorder dropped {recorder_dropped}",
        last.chunks_accepted,
        last.chunks_rejected,
        counters_text(&last, "chunk_rejected."),
        last.requests_sent,
        last.requests_failed,
        last.requests_timed_out,
        last.starved_ticks,
        last.rtt_p50_ms,
        last.rtt_p95_ms,
        last.jitter_p99_us,
        rates.join(" "),
        steady.join("/"),
        limits.commands,
        limits.steps_checked,
        msgs.len(),
    ));
    Ok(())
}
