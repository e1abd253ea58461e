//! A fleet against two replicas (issue 16, items 2 and 3): `robot-agent fleet` runs six real
//! agents in one process against two `policy-service serve` replicas (the shipped small random
//! model, anycast), all from `target/release`, over loopback Zenoh. Checked:
//!
//! - every robot is served after the warm-up (at least two chunks each) and no reply is ever
//!   rejected by an executor (a stale or misaligned chunk would be);
//! - the replicas' PolicyStatus accounts for every robot by id: what they answered (on time
//!   or late) covers at least what each robot accepted after the warm-up;
//! - the fleet's JSON report has one row per robot with distinct ids.
//!
//! Round trips and starved ticks are printed, not asserted: they measure this machine's load.

use integration_tests::stack::*;
use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

const ROBOTS: usize = 6;

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

#[test]
fn six_robots_two_replicas() -> TestResult {
    let mut stack = Stack::new("fleet", "six_robots_two_replicas", "unused")?;
    stack.start_policy("fleet-a")?;
    stack.start_policy("fleet-b")?;
    let started = Instant::now();
    let out = Command::new(&stack.bins.agent)
        .args(["fleet", "--robots", &ROBOTS.to_string(), "--connect"])
        .arg(stack.policy_endpoints().join(","))
        .args([
            "--seconds",
            "18",
            "--warmup",
            "6",
            "--width",
            "96",
            "--height",
            "72",
            "--camera-hz",
            "10",
            "--json",
        ])
        .output()?;
    assert!(
        out.status.success(),
        "robot-agent fleet failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let fleet: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let rows = fleet["rows"].as_array().ok_or("no rows in the report")?;
    assert_eq!(rows.len(), ROBOTS, "one row per robot");
    let window_s = fleet["window_s"].as_f64().ok_or("no window_s")?;
    let mut accepted: BTreeMap<String, f64> = BTreeMap::new();
    for r in rows {
        let id = r["robot_id"].as_str().ok_or("no robot_id")?.to_string();
        let chunks = r["chunk_rate"].as_f64().ok_or("no chunk_rate")? * window_s;
        assert!(chunks >= 2.0, "{id} got {chunks:.0} chunks after warm-up");
        assert_eq!(r["chunks_rejected"], 0, "{id} rejected replies: {r}");
        accepted.insert(id, chunks);
    }
    assert_eq!(accepted.len(), ROBOTS, "robot ids are distinct");

    // The replicas' own accounting, per robot, from their last PolicyStatus after the run.
    let since = Instant::now();
    for p in ["fleet-a", "fleet-b"] {
        stack
            .observer
            .wait_policy(p, since, Duration::from_secs(5))?;
    }
    let mut served: BTreeMap<String, (u64, u64, u64)> = BTreeMap::new();
    let mut by_replica = Vec::new();
    stack.observer.with(|s| {
        for p in ["fleet-a", "fleet-b"] {
            let last = s
                .policy
                .iter()
                .rev()
                .find(|x| x.msg.service_id == p)
                .map(|x| x.msg.clone());
            let Some(status) = last else { continue };
            by_replica.push(format!("{p}: {}", status.requests_served));
            for r in &status.robots {
                let e = served.entry(r.robot_id.clone()).or_default();
                e.0 += r.on_time;
                e.1 += r.late;
                e.2 += r.refused;
            }
        }
    });
    for (id, chunks) in &accepted {
        let (on_time, late, _) = served.get(id).copied().unwrap_or_default();
        assert!(
            (on_time + late) as f64 >= *chunks,
            "{id}: the replicas answered {on_time} on time + {late} late, the robot accepted {chunks:.0} after warm-up alone"
        );
    }
    let lines: Vec<String> = rows
        .iter()
        .map(|r| {
            let id = r["robot_id"].as_str().unwrap_or("?");
            let (on_time, late, refused) = served.get(id).copied().unwrap_or_default();
            format!(
                "{id}: rtt p50/p95 {:.0}/{:.0} ms, {:.2} chunks/s, starved {}, longest hold {:.0} ms, service on-time/late/refused {on_time}/{late}/{refused}",
                num(&r["rtt_p50_ms"]), num(&r["rtt_p95_ms"]), num(&r["chunk_rate"]), r["starved_ticks"], num(&r["longest_hold_ms"])
            )
        })
        .collect();
    report(&format!(
        "fleet: {ROBOTS} robots, 2 replicas (served {}), {:.0} s: {}",
        by_replica.join(", "),
        started.elapsed().as_secs_f64(),
        lines.join("; ")
    ));
    Ok(())
}
