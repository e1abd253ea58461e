//! A fleet through a two-router Zenoh mesh, losing a router and a replica (issue 16, item 4).
//!
//! Three hosts, each a network namespace (tests/src/netns.rs), 20 ms +/- 5 ms one way on every
//! path between them (netem, or the delay relay where the kernel has no netem):
//!
//! ```text
//!   site: robot-agent fleet (6 robots, clients)      gpu1: zenoh-router 1 + replica mesh-a
//!         robots 0,2,4 -> router 1, 1,3,5 -> router 2   gpu2: zenoh-router 2 + replica mesh-b
//! ```
//!
//! The routers, replicas and robots run the shipped `deploy/zenoh/mesh/` configs (only the
//! endpoints are the test's): the routers dial each other, each replica is a client of the
//! router beside it and lists the other, each robot lists both routers starting with its own.
//! The robots ask often (`margin_ms = 1500`: about two requests a second each, one in flight
//! about half the time, still below this machine's capacity), so a kill likely meets requests
//! in flight. After the warm-up the test SIGKILLs router 1, then later replica mesh-b, and
//! checks:
//!
//! - before the kill, half the robots hold a session with each router; after it, every robot
//!   and replica mesh-a have moved to router 2 (established TCP connections in the
//!   namespaces), without anyone restarting them;
//! - a client started while router 1 (its first endpoint) is down opens on router 2 and sees
//!   the fleet's status; the control, the same file with `connect.timeout_ms: -1`, never opens
//!   (Zenoh retries the first endpoint forever), which is why the mesh files say 0;
//! - every robot accepts chunks again after each kill and in the last seconds of the run;
//! - every robot's holds stay bounded.
//!
//! Replies the executors reject are printed, not asserted: on a loaded machine a reply held up
//! by a kill can arrive too old, and the executor refusing it (never running it) is the
//! guarantee at work, tested for itself in faults_network (`slow_policy_no_stale_action`).
//!
//! Printed, not asserted tightly (a shared 2-core machine): per-robot round trips, chunk rates,
//! starved ticks, and each robot's longest hold after each kill against the issue's target
//! (affected robots served again within 3 s). Holds come from the fleet's JSON: the agents'
//! control loops measure each run of held ticks, and the fleet samples them once a second on
//! a timeline placed in wall-clock time, which the kill times here are matched against.
//!
//! Namespaces are `rdtnet-<pid>-*` (per process), so this cannot collide with netns_deploy.
//! Without root or `ip netns` the test reports `SKIPPED` with the reason (see `stack::skip`).
//! Logs of the last run: `target/test-logs/fleet_mesh/two_routers_two_replicas/`.

use integration_tests::netns::{DelayMethod, NetnsError, Topology, TopologySpec};
use integration_tests::stack::{self, policy_config, report, sigkill, skip, Bins, TestResult};
use integration_tests::{wait_until, Proc};
use std::net::Ipv4Addr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant, SystemTime};

const TEST: &str = "fleet_mesh::two_routers_two_replicas";
const ROBOTS: usize = 6;
const PORT: u16 = 7447;
/// The fleet's run, warm-up included, and when (seconds into the measured window) the test
/// kills router 1 and then replica mesh-b.
const SECONDS: f64 = 40.0;
const WARMUP_S: f64 = 8.0;
const ROUTER_KILL_S: f64 = 8.0;
const REPLICA_KILL_S: f64 = 20.0;
/// Every robot must have accepted a chunk within this long of the run's end.
const LAST_S: f64 = 5.0;
/// A robot that lost a request within this long of a kill, or held longer than
/// [`AFFECTED_MS`] after it, was affected by it.
const LOST_S: f64 = 3.0;
const AFFECTED_MS: f64 = 500.0;
/// The issue's target for robots affected by a router's loss.
const TARGET_MS: f64 = 3000.0;

fn mesh_config(name: &str) -> PathBuf {
    integration_tests::workspace_root()
        .join("deploy/zenoh/mesh")
        .join(name)
}

fn unix_ms() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64() * 1e3)
}

/// The topology, or `None` (reported as a skip) where namespaces cannot be made here.
fn topology(relay: &Path, dir: &Path) -> Result<Option<Topology>, Box<dyn std::error::Error>> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        skip(
            TEST,
            "not root, so no network namespaces (run as root to include this test)",
        )?;
        return Ok(None);
    }
    if Command::new("ip").arg("-V").output().is_err() {
        skip(TEST, "the `ip` command (iproute2) is missing")?;
        return Ok(None);
    }
    let spec = TopologySpec {
        hosts: &["site", "gpu1", "gpu2"],
        exposed: &[("gpu1", PORT), ("gpu2", PORT)],
        delay_ms: 20.0,
        jitter_ms: 5.0,
        relay_program: relay,
        log_dir: dir,
    };
    match Topology::create(&spec) {
        Ok(t) => Ok(Some(t)),
        Err(NetnsError::Unavailable(why)) => {
            skip(TEST, &why)?;
            Ok(None)
        }
        Err(e) => Err(e.into()),
    }
}

/// Established connections from `host` to port 7447 of each of `routers`' public addresses.
fn sessions_to(
    topo: &Topology,
    host: &str,
    routers: &[Ipv4Addr],
) -> Result<Vec<usize>, NetnsError> {
    let conns = topo.established_tcp(host)?;
    Ok(routers
        .iter()
        .map(|r| {
            conns
                .iter()
                .filter(|(_, remote)| remote.ip() == r && remote.port() == PORT)
                .count()
        })
        .collect())
}

/// One robot's row of the fleet's JSON, with its timeline.
struct Row {
    id: String,
    rtt_p50_ms: f64,
    rtt_p95_ms: f64,
    chunk_rate: f64,
    starved: u64,
    rejected: u64,
    longest_hold_ms: f64,
    /// (t_s, chunks and failed requests since the window opened, hold ms).
    timeline: Vec<(f64, f64, f64, f64)>,
}

impl Row {
    fn parse(v: &serde_json::Value) -> Option<Row> {
        Some(Row {
            id: v["robot_id"].as_str()?.to_string(),
            rtt_p50_ms: v["rtt_p50_ms"].as_f64()?,
            rtt_p95_ms: v["rtt_p95_ms"].as_f64()?,
            chunk_rate: v["chunk_rate"].as_f64()?,
            starved: v["starved_ticks"].as_u64()?,
            rejected: v["chunks_rejected"].as_u64()?,
            longest_hold_ms: v["longest_hold_ms"].as_f64()?,
            timeline: v["timeline"]
                .as_array()?
                .iter()
                .map(|s| {
                    Some((
                        s["t_s"].as_f64()?,
                        s["chunks"].as_f64()?,
                        s["failed"].as_f64()?,
                        s["hold_ms"].as_f64()?,
                    ))
                })
                .collect::<Option<_>>()?,
        })
    }

    /// The longest hold seen by the samples in (from, to] (window seconds): holds that
    /// ended in that span or were going on at one of its samples.
    fn hold_ms(&self, from: f64, to: f64) -> f64 {
        self.timeline
            .iter()
            .filter(|s| s.0 > from && s.0 <= to)
            .map(|s| s.3)
            .fold(0.0, f64::max)
    }

    /// (chunks accepted, requests failed) between the last sample at or before `from` and
    /// the last at or before `to`.
    fn between(&self, from: f64, to: f64) -> (f64, f64) {
        let at = |x: f64| {
            self.timeline
                .iter()
                .rfind(|s| s.0 <= x)
                .map_or((0.0, 0.0), |s| (s.1, s.2))
        };
        let (a, b) = (at(from), at(to));
        (b.0 - a.0, b.1 - a.1)
    }
}

#[test]
fn two_routers_two_replicas() -> TestResult {
    let bins = Bins::get()?;
    let relay = PathBuf::from(env!("CARGO_BIN_EXE_delay-relay"));
    let router_bin = PathBuf::from(env!("CARGO_BIN_EXE_zenoh-router"));
    let probe = PathBuf::from(env!("CARGO_BIN_EXE_netprobe"));
    let dir = stack::work_dir("fleet_mesh", "two_routers_two_replicas");
    let Some(topo) = topology(&relay, &dir)? else {
        return Ok(());
    };
    let started = Instant::now();
    let method = match topo.method {
        DelayMethod::Netem => "tc netem (20ms 5ms) on each host's veth",
        DelayMethod::Relay => "delay-relay in the wan namespace (this kernel has no netem)",
    };
    let r1 = topo.endpoint("tcp", "gpu1", PORT);
    let r2 = topo.endpoint("tcp", "gpu2", PORT);
    let routers = [topo.host("gpu1").public, topo.host("gpu2").public];

    // The routers dial each other; each listens as its config says (tcp/0.0.0.0:7447).
    let start_router = |host: &str, file: &str, other: &str| {
        let mut cmd = topo.command(host, &router_bin);
        cmd.arg("--config")
            .arg(mesh_config(file))
            .args(["--connect", other]);
        let p = Proc::spawn(&format!("zenoh-router-{host}"), cmd, &dir)?;
        p.wait_for_lines(|l| l.starts_with("router zid="), 1, Duration::from_secs(10))?;
        Ok::<Proc, Box<dyn std::error::Error>>(p)
    };
    let mut router1 = start_router("gpu1", "router-1.json5", &r2)?;
    let _router2 = start_router("gpu2", "router-2.json5", &r1)?;

    // Each replica: a client of the router beside it, failing over to the other.
    let start_replica = |host: &str, service: &str, other: &str| {
        let connect = ["tcp/127.0.0.1:7447".to_string(), other.to_string()];
        let toml = policy_config(&dir, service, &mesh_config("gpu.json5"), &[], &connect);
        let mut cmd = topo.command(host, &bins.policy);
        cmd.arg("serve").arg("--config").arg(toml);
        let p = Proc::spawn(&format!("policy-{service}"), cmd, &dir)?;
        let key = format!("rdt/policy/{service}/infer");
        wait_until(
            &format!("{service} serving"),
            Duration::from_secs(30),
            Duration::from_millis(100),
            || p.log_tail(40).contains(&key).then_some(()),
        )
        .map_err(|e| p.with_log(e))?;
        Ok::<Proc, Box<dyn std::error::Error>>(p)
    };
    let _replica_a = start_replica("gpu1", "mesh-a", &r2)?;
    let mut replica_b = start_replica("gpu2", "mesh-b", &r1)?;

    let mut cmd = topo.command("site", &bins.agent);
    cmd.args(["fleet", "--robots", &ROBOTS.to_string(), "--spread"])
        .arg(format!("{r1},{r2}"))
        .arg("--zenoh-config")
        .arg(mesh_config("robot.json5"))
        .args([
            "--seconds",
            &SECONDS.to_string(),
            "--warmup",
            &WARMUP_S.to_string(),
            "--width",
            "96",
            "--height",
            "72",
            "--camera-hz",
            "10",
            // About two requests a second per robot (the default: one per ~1.5 s), so kills
            // meet requests in flight; asking continuously (2500) overloads two cores.
            "--requester",
            "margin_ms=1500",
            "--json",
        ]);
    let mut fleet = Proc::spawn("fleet", cmd, &dir)?;
    wait_until(
        "the fleet's measured window",
        Duration::from_secs(60),
        Duration::from_millis(50),
        || fleet.log_tail(20).contains("measuring").then(Instant::now),
    )
    .map_err(|e| fleet.with_log(e))?;
    let window = Instant::now();
    let at = |s: f64| window + Duration::from_secs_f64(s);

    // Half the robots on each router, as spread.
    let before = sessions_to(&topo, "site", &routers)?;
    assert_eq!(
        before,
        [ROBOTS / 2, ROBOTS / 2],
        "robot sessions with routers 1 and 2 before the kill"
    );

    std::thread::sleep(at(ROUTER_KILL_S).saturating_duration_since(Instant::now()));
    sigkill(&mut router1)?;
    let router_killed_ms = unix_ms();
    let killed = Instant::now();
    let moved = wait_until(
        "every robot and replica mesh-a to move to router 2",
        Duration::from_secs(15),
        Duration::from_millis(50),
        || {
            let site = sessions_to(&topo, "site", &routers).ok()?;
            let gpu1 = sessions_to(&topo, "gpu1", &routers).ok()?;
            (site == [0, ROBOTS] && gpu1 == [0, 1]).then(|| killed.elapsed())
        },
    )
    .map_err(|e| fleet.with_log(e))?;

    // A client starting now, with router 1 (listed first) down: the mesh file (connect
    // timeout 0) tries router 2 next and sees the fleet there; with timeout -1 (as in
    // router-tls/) Zenoh retries the first endpoint forever and the session never opens.
    let join = |label: &str, file: &Path| {
        let mut cmd = topo.command("site", &probe);
        cmd.arg("--zenoh-config")
            .arg(file)
            .args(["--connect", &r1, "--connect", &r2, "watch", "--robot"])
            .arg("fleet-0");
        Proc::spawn(label, cmd, &dir)
    };
    let joined = join("join-mesh", &mesh_config("robot.json5"))?;
    let forever = dir.join("robot-timeout-forever.json5");
    std::fs::write(
        &forever,
        std::fs::read_to_string(mesh_config("robot.json5"))?
            .replace("timeout_ms: 0,", "timeout_ms: -1,"),
    )?;
    let stuck = join("join-timeout-forever", &forever)?;
    joined.wait_for_lines(|l| l.starts_with("status "), 1, Duration::from_secs(10))?;
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        !stuck.lines().iter().any(|l| l.starts_with("open ")),
        "a client with connect timeout -1 opened a session although its first router is down \
         (then deploy/README.md is wrong about it)"
    );
    drop((joined, stuck));

    std::thread::sleep(at(REPLICA_KILL_S).saturating_duration_since(Instant::now()));
    sigkill(&mut replica_b)?;
    let replica_killed_ms = unix_ms();

    let status = fleet.wait_exit(Duration::from_secs_f64(SECONDS + 30.0))?;
    assert!(
        status.success(),
        "robot-agent fleet failed ({status}):\n{}",
        fleet.log_tail(30)
    );
    let lines = fleet.lines();
    let json = lines.last().ok_or("the fleet printed no report")?;
    let v: serde_json::Value = serde_json::from_str(json)?;
    let rows: Vec<Row> = v["rows"]
        .as_array()
        .ok_or("no rows")?
        .iter()
        .map(Row::parse)
        .collect::<Option<_>>()
        .ok_or("a row lacks a field")?;
    assert_eq!(rows.len(), ROBOTS, "one row per robot");
    let window_s = v["window_s"].as_f64().ok_or("no window_s")?;
    let start_ms = v["window_start_unix_ms"]
        .as_f64()
        .ok_or("no window_start_unix_ms")?;
    let k1 = (router_killed_ms - start_ms) / 1e3;
    let k2 = (replica_killed_ms - start_ms) / 1e3;

    let mut lines = Vec::new();
    let (mut worst_router, mut worst_replica) = (0.0f64, 0.0f64);
    let (mut hit_router, mut hit_replica) = (0, 0);
    for (i, r) in rows.iter().enumerate() {
        let home = if i % 2 == 0 { 1 } else { 2 };
        let after_router = r.hold_ms(k1, k2);
        let after_replica = r.hold_ms(k2, window_s);
        for (what, from, to) in [("router 1's loss", k1, k2), ("mesh-b's loss", k2, window_s)] {
            let (n, _) = r.between(from, to);
            assert!(
                n >= 2.0,
                "{} (home router {home}) accepted {n} chunks after {what} (t {from:.1}..{to:.1} s)",
                r.id
            );
        }
        let (n, _) = r.between(window_s - LAST_S, window_s);
        assert!(
            n >= 1.0,
            "{}: no chunk in the last {LAST_S} s of the run",
            r.id
        );
        // Finite and bounded: every robot was served again well within each phase.
        for (what, hold, phase) in [
            ("router 1's loss", after_router, k2 - k1),
            ("mesh-b's loss", after_replica, window_s - k2),
        ] {
            assert!(
                hold < phase * 1e3 / 2.0,
                "{}: held {hold:.0} ms after {what}, in a {phase:.0} s phase",
                r.id
            );
        }
        // Requests the kill cost the robot: failed in the few seconds after it.
        let (_, lost_router) = r.between(k1, k1 + LOST_S);
        let (_, lost_replica) = r.between(k2, k2 + LOST_S);
        worst_router = worst_router.max(after_router);
        worst_replica = worst_replica.max(after_replica);
        hit_router += usize::from(lost_router > 0.0 || after_router > AFFECTED_MS);
        hit_replica += usize::from(lost_replica > 0.0 || after_replica > AFFECTED_MS);
        lines.push(format!(
            "{} (router {home}): rtt p50/p95 {:.0}/{:.0} ms, {:.2} chunks/s, starved {}, rejected {}, longest hold {:.0} ms; \
             router kill: {lost_router} requests lost, hold {after_router:.0} ms; replica kill: {lost_replica} lost, hold {after_replica:.0} ms",
            r.id, r.rtt_p50_ms, r.rtt_p95_ms, r.chunk_rate, r.starved, r.rejected, r.longest_hold_ms
        ));
    }
    let rates: Vec<f64> = rows.iter().map(|r| r.chunk_rate).collect();
    let (max, min) = (
        rates.iter().copied().fold(0.0, f64::max),
        rates.iter().copied().fold(f64::INFINITY, f64::min),
    );
    let verdict = |ms: f64| if ms <= TARGET_MS { "met" } else { "missed" };
    report(&format!(
        "{TEST}: delay by {method}; {ROBOTS} robots, {:.0} s window; router 1 SIGKILLed at t={k1:.1} s: \
         all robot sessions and replica mesh-a on router 2 after {:.2} s, {hit_router} robots affected (lost a request or held), \
         worst hold {worst_router:.0} ms (target: served again within {TARGET_MS:.0} ms, {}); replica mesh-b SIGKILLed at t={k2:.1} s: \
         {hit_replica} robots affected, worst hold {worst_replica:.0} ms; chunk rate max/min \
         {max:.2}/{min:.2} chunks/s",
        window_s,
        moved.as_secs_f64(),
        verdict(worst_router),
    ));
    for l in &lines {
        report(&format!("{TEST}: {l}"));
    }
    report(&format!(
        "{TEST}: RAN ({:.0} s)",
        started.elapsed().as_secs_f64()
    ));
    Ok(())
}
