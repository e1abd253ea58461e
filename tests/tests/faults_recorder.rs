//! SIGKILL the recorder (issue 7, item 4 g): `operator-console record` records a running
//! stack (real binaries over loopback Zenoh) and is killed with SIGKILL mid-session. The file
//! it leaves must be readable up to its last chunk:
//!
//! - `operator-console review FILE --json` (the console's tolerant reader) reads it and says
//!   it was cut;
//! - `operator-console repair FILE --out REPAIRED --json` rewrites it with a summary and index,
//!   keeping every message the reader found;
//! - the repaired file opens with the `mcap` crate's strict reader, holds every topic, and
//!   holds every command the test's own subscriber received up to 1.5 s before the kill (the
//!   recorder closes a chunk at least once a second); the gap between the kill and the last
//!   recorded message is printed.

use integration_tests::stack::*;
use schemas::messages::JointCommand;
use std::collections::HashSet;
use std::time::{Duration, Instant};

const ROBOT: &str = "fg_bot";
const SERVICE: &str = "fg-policy";
/// What a kill may lose: the open chunk (closed at least every 1 s) plus the writer's lag.
const MAX_LOSS: Duration = Duration::from_millis(1500);

#[test]
fn killed_recorder_leaves_a_readable_file() -> TestResult {
    let mut stack = Stack::new("faults_recorder", "killed_recorder", ROBOT)?;
    let cut = stack.dir.join("killed.mcap");
    let repaired = stack.dir.join("repaired.mcap");
    let t_rec = Instant::now();
    stack.start_recorder(&cut, None)?;
    stack.start_policy(SERVICE)?;
    let eps = stack.policy_endpoints();
    stack.start_agent(&AgentSpec::small(ROBOT), &eps)?;
    let first = stack.wait_first_chunk(Duration::from_secs(30))?;
    std::thread::sleep(
        (first.at + Duration::from_secs(8)).saturating_duration_since(Instant::now()),
    );

    let mut recorder = stack.recorder.take().expect("recorder");
    let kill_ns = now_ns();
    let recorded_s = t_rec.elapsed().as_secs_f64();
    sigkill(&mut recorder)?;
    let seen_before_kill: Vec<JointCommand> = stack.observer.with(|s| {
        s.commands
            .iter()
            .filter(|c| c.ns + (MAX_LOSS.as_nanos() as u64) <= kill_ns)
            .map(|c| c.msg.clone())
            .collect()
    });
    let cut_bytes = std::fs::metadata(&cut)?.len();

    let cut_s = cut.to_str().ok_or("path")?;
    let rep_s = repaired.to_str().ok_or("path")?;
    let review_cut = console_json(&stack.bins, &["review", cut_s, "--json"])?;
    assert_eq!(
        review_cut["complete"], false,
        "a killed recorder's file claims to be complete"
    );
    let cut_reason = review_cut["cut"].as_str().unwrap_or("").to_string();
    assert!(
        !cut_reason.is_empty(),
        "the review does not say where the file is cut"
    );
    let read_messages = review_cut["messages"].as_u64().ok_or("no message count")?;

    let rep = console_json(&stack.bins, &["repair", cut_s, "--out", rep_s, "--json"])?;
    assert_eq!(rep["was_complete"], false);
    assert_eq!(
        rep["messages"].as_u64(),
        Some(read_messages),
        "repair lost messages: {rep}"
    );
    let review_rep = console_json(&stack.bins, &["review", rep_s, "--json"])?;
    assert_eq!(
        review_rep["complete"], true,
        "the repaired file is not complete"
    );
    assert_eq!(review_rep["messages"].as_u64(), Some(read_messages));

    let msgs = read_recording(&repaired)?;
    assert_eq!(msgs.len() as u64, read_messages);
    let last_ns = msgs.iter().map(|m| m.log_time).max().ok_or("empty file")?;
    let loss_s = kill_ns.saturating_sub(last_ns) as f64 / 1e9;
    assert!(
        loss_s <= MAX_LOSS.as_secs_f64(),
        "the last recorded message is {loss_s:.2} s before the kill"
    );
    let mut topics: Vec<String> = msgs.iter().map(|m| m.topic.clone()).collect();
    topics.sort();
    topics.dedup();
    for t in [
        "cam/exterior",
        "cam/left_wrist",
        "cam/right_wrist",
        "joint_state",
        "command",
        "status",
        "chunk",
    ] {
        let topic = format!("rdt/{ROBOT}/{t}");
        assert!(
            topics.contains(&topic),
            "no {topic} in the repaired file: {topics:?}"
        );
    }
    let policy_topic = format!("rdt/policy/{SERVICE}/status");
    assert!(topics.contains(&policy_topic), "no {policy_topic}");

    let recorded: HashSet<u64> =
        decode_topic::<JointCommand>(&msgs, &format!("rdt/{ROBOT}/command"))
            .iter()
            .filter_map(|(_, c)| c.header.as_ref().map(|h| h.seq))
            .collect();
    let first_recorded = recorded
        .iter()
        .min()
        .copied()
        .ok_or("no commands recorded")?;
    // Commands from after the recorder had joined, up to MAX_LOSS before the kill.
    let expected: Vec<u64> = seen_before_kill
        .iter()
        .filter_map(|c| c.header.as_ref().map(|h| h.seq))
        .filter(|&s| s >= first_recorded)
        .collect();
    let missing = expected.iter().filter(|s| !recorded.contains(s)).count();
    assert!(
        expected.len() > 100,
        "only {} commands to compare",
        expected.len()
    );
    assert_eq!(
        missing,
        0,
        "{missing} of {} commands received before the kill are not in the file",
        expected.len()
    );
    let recorded_total: u64 = review_rep["topics"]
        .as_array()
        .map(|a| a.len() as u64)
        .unwrap_or(0);
    report(&format!(
        "faults_recorder::killed_recorder: SIGKILL after {:.1} s of recording; cut file {:.1} MB, tolerant reader: {read_messages} \
         messages, cut: {cut_reason:?}; repair kept {} messages in {} channels ({} topics), strict reader agrees; last message \
         {:.2} s before the kill (bound {:.1} s); all {} commands received up to {:.1} s before the kill are in the file",
        recorded_s,
        cut_bytes as f64 / 1e6,
        rep["messages"],
        rep["channels"],
        recorded_total,
        loss_s,
        MAX_LOSS.as_secs_f64(),
        expected.len(),
        MAX_LOSS.as_secs_f64(),
    ));
    Ok(())
}
