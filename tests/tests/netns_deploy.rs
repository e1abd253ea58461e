//! Networked deployment across network namespaces (issue 7, item 3).
//!
//! Three hosts (robot, gpu, console), each a network namespace, joined by veth pairs to a
//! bridge, with 20 ms +/- 5 ms one-way delay on every path (netem where the kernel has it,
//! otherwise the `delay-relay` program). The real `policy-service`, `robot-agent` and
//! `operator-console` binaries from `target/release` run in their hosts with the Zenoh
//! configs from `deploy/zenoh/`:
//!
//! - `peer_tcp_over_delayed_links`: plain peers; the agent receives and executes chunks over
//!   the delayed links, no link bypasses the delay, and (the control experiment for the next
//!   tests) a rogue queryable with no credentials gets its chunks executed once it is the only
//!   one, because nothing stops it without access control.
//! - `peer_tls_access_control`: the same with mTLS and access control (`deploy/zenoh/peer-tls`);
//!   certificates from another CA are refused, certificates with the wrong CN connect but can
//!   neither change the agent's mode nor answer its inference queries, and the real console can.
//! - `router_tls_access_control`: robot, policy and console as clients of a router
//!   (`deploy/zenoh/router-tls`, generated for two robots) that holds the access control; the
//!   same attacks, and a second robot's certificate that tries to pose as the first robot
//!   (forged status, e-stops) and to read its telemetry, while its own agent works.
//!
//! Where namespaces cannot be made (not root, no `ip`), each test reports `SKIPPED` with the
//! reason through `stack::skip` (a failure under `CI=true` unless `RDT_ALLOW_SKIP` says why);
//! every test prints `RAN` or `SKIPPED` so CI logs show which ran.
//! Logs, configs and certificates of the last run are kept in
//! `target/test-logs/netns_deploy/<test>/`.

use integration_tests::netns::{DelayMethod, NetnsError, Topology, TopologySpec};
use integration_tests::stack::{
    self, agent_config, policy_config, report, skip, AgentSpec, Bins, BoxError,
};
use integration_tests::{wait_until, HarnessError, Proc};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The tests share two cores: run them one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

const ROBOT: &str = "netbot";
/// The second robot of the router test, whose certificate attacks the first.
const OTHER_ROBOT: &str = "otherbot";
const PORT: u16 = 7447;
const MODE_RUNNING: i64 = 2;
const MODE_ESTOP: i64 = 5;

type TestResult = Result<(), Box<dyn std::error::Error>>;

/// The three programs and the test's own helpers (built with this test, so `env!` finds them).
struct NetBins {
    programs: Bins,
    probe: PathBuf,
    relay: PathBuf,
    router: PathBuf,
}

fn bins() -> Result<NetBins, HarnessError> {
    Ok(NetBins {
        programs: Bins::get()?,
        probe: PathBuf::from(env!("CARGO_BIN_EXE_netprobe")),
        relay: PathBuf::from(env!("CARGO_BIN_EXE_delay-relay")),
        router: PathBuf::from(env!("CARGO_BIN_EXE_zenoh-router")),
    })
}

/// What a namespace test runs on: the programs, its work dir and its three hosts.
struct Env {
    bins: NetBins,
    dir: PathBuf,
    topo: Topology,
}

/// Builds robot/gpu/console with port 7447 exposed on robot and gpu, or `None` where this
/// machine cannot make namespaces (reported through `skip`, an error on CI unless allowed).
fn setup(test: &str) -> Result<Option<Env>, BoxError> {
    let name = format!("netns_deploy::{test}");
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        skip(
            &name,
            "not root, so no network namespaces (run as root to include this test)",
        )?;
        return Ok(None);
    }
    if Command::new("ip").arg("-V").output().is_err() {
        skip(&name, "the `ip` command (iproute2) is missing")?;
        return Ok(None);
    }
    let bins = bins()?;
    let dir = stack::work_dir("netns_deploy", test);
    let spec = TopologySpec {
        hosts: &["robot", "gpu", "console"],
        exposed: &[("robot", PORT), ("gpu", PORT)],
        delay_ms: 20.0,
        jitter_ms: 5.0,
        relay_program: &bins.relay,
        log_dir: &dir,
    };
    let topo = match Topology::create(&spec) {
        Ok(t) => t,
        Err(NetnsError::Unavailable(why)) => {
            skip(&name, &why)?;
            return Ok(None);
        }
        Err(e) => return Err(e.into()),
    };
    report(&format!(
        "{name}: delay by {}",
        match topo.method {
            DelayMethod::Netem => "tc netem (20ms 5ms) on each host's veth",
            DelayMethod::Relay => "delay-relay in the wan namespace (this kernel has no netem)",
        }
    ));
    Ok(Some(Env { bins, dir, topo }))
}

/// Test certificates whose names include the hosts' public addresses.
fn make_certs(topo: &Topology, dir: &Path) -> Result<PathBuf, Box<dyn std::error::Error>> {
    let tls = dir.join("tls");
    let script = integration_tests::workspace_root().join("deploy/tls/make-test-ca.sh");
    let out = Command::new("bash")
        .arg(&script)
        .arg(&tls)
        .env("ROBOTS", format!("{ROBOT} {OTHER_ROBOT}"))
        .env("SAN_robot", format!("IP:{}", topo.host("robot").public))
        .env("SAN_gpu", format!("IP:{}", topo.host("gpu").public))
        .env("SAN_router", format!("IP:{}", topo.host("gpu").public))
        .output()?;
    if !out.status.success() {
        return Err(format!(
            "make-test-ca.sh failed: {}",
            String::from_utf8_lossy(&out.stderr)
        )
        .into());
    }
    Ok(tls)
}

/// A deploy config with its certificate paths pointed at `tls`, and optionally another
/// node's certificate swapped in (`("console", "rogue")` makes a console with the rogue's
/// certificate). Written to `dir/<name>`.
fn deploy_config(
    variant: &str,
    node: &str,
    tls: Option<&Path>,
    swap_cert: Option<(&str, &str)>,
    dir: &Path,
    name: &str,
) -> Result<PathBuf, std::io::Error> {
    let src = integration_tests::workspace_root()
        .join("deploy/zenoh")
        .join(variant)
        .join(format!("{node}.json5"));
    let text = std::fs::read_to_string(src)?;
    write_config(&text, tls, swap_cert, dir, name)
}

/// Writes `text` to `dir/<name>` with the certificate changes of [`deploy_config`].
fn write_config(
    text: &str,
    tls: Option<&Path>,
    swap_cert: Option<(&str, &str)>,
    dir: &Path,
    name: &str,
) -> Result<PathBuf, std::io::Error> {
    let mut text = text.to_string();
    if let Some(tls) = tls {
        text = text.replace("/etc/rdt/tls/", &format!("{}/", tls.display()));
    }
    if let Some((from, to)) = swap_cert {
        text = text
            .replace(&format!("/{from}.pem"), &format!("/{to}.pem"))
            .replace(&format!("/{from}.key"), &format!("/{to}.key"));
    }
    let path = dir.join(name);
    std::fs::write(&path, text)?;
    Ok(path)
}

/// The shipped sim config at 320x240, idle until started, with the test's endpoints and the
/// patience a 20 ms +/- 5 ms link needs.
fn agent_toml(
    dir: &Path,
    robot: &str,
    zenoh_file: &Path,
    listen: &[String],
    connect: &[String],
) -> PathBuf {
    let spec = AgentSpec::small(robot)
        .with("", "autostart", "false")
        .with("control", "status_hz", "5.0")
        .with("cameras", "rate_hz", "10.0")
        .with("executor", "max_chunk_age_ms", "3000")
        .with("requester", "timeout_ms", "4000")
        .with("requester", "margin_ms", "200")
        .with("requester", "initial_rtt_ms", "800")
        .with("zenoh", "listen", stack::toml_list(listen));
    agent_config(dir, &spec, zenoh_file, connect)
}

/// One `status ...` line of `netprobe watch`.
#[derive(Debug, Clone, Default)]
struct Status {
    mode: i64,
    accepted: u64,
    sent: u64,
    last_service: String,
    rtt_p50_ms: f64,
    estop: bool,
    starved: u64,
}

fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(key)?.strip_prefix('='))
}

fn parse_status(line: &str) -> Option<Status> {
    let rest = line.strip_prefix("status ")?;
    Some(Status {
        mode: field(rest, "mode")?.parse().ok()?,
        accepted: field(rest, "accepted")?.parse().ok()?,
        sent: field(rest, "sent")?.parse().ok()?,
        last_service: field(rest, "last_service")?.to_string(),
        rtt_p50_ms: field(rest, "rtt_p50_ms")?.parse().ok()?,
        estop: field(rest, "estop")? == "true",
        starved: field(rest, "starved")?.parse().ok()?,
    })
}

/// The console-side observer (`netprobe watch`).
struct Watcher(Proc);

impl Watcher {
    fn statuses(&self) -> Vec<Status> {
        self.0
            .lines()
            .iter()
            .filter_map(|l| parse_status(l))
            .collect()
    }
    fn line_count(&self) -> usize {
        self.0.lines().len()
    }
    fn statuses_after(&self, mark: usize) -> Vec<Status> {
        self.0.lines()[mark.min(self.line_count())..]
            .iter()
            .filter_map(|l| parse_status(l))
            .collect()
    }
    fn chunks_from(&self, service: &str) -> usize {
        self.0
            .lines()
            .iter()
            .filter(|l| l.starts_with("chunk ") && field(l, "service") == Some(service))
            .count()
    }
    fn last(&self) -> Option<Status> {
        self.statuses().pop()
    }
    /// Waits until the agent has accepted `n` chunks from `service` (seen both as accepted
    /// counts in AgentStatus and as chunks republished on rdt/<robot>/chunk).
    fn wait_chunks(
        &self,
        service: &str,
        n: usize,
        timeout: Duration,
    ) -> Result<Status, HarnessError> {
        wait_until(
            &format!("{n} chunks from {service} executed by the agent"),
            timeout,
            Duration::from_millis(100),
            || {
                let s = self.last()?;
                (self.chunks_from(service) >= n && s.accepted >= n as u64).then_some(s)
            },
        )
        .map_err(|e| self.0.with_log(e))
    }
    fn wait_mode(&self, mode: i64, timeout: Duration) -> Result<Status, HarnessError> {
        wait_until(
            &format!("agent mode {mode}"),
            timeout,
            Duration::from_millis(50),
            || self.last().filter(|s| s.mode == mode),
        )
        .map_err(|e| self.0.with_log(e))
    }
}

/// Whether `netprobe` ever reported a Zenoh peer or router.
fn ever_connected(p: &Proc) -> bool {
    p.lines()
        .iter()
        .any(|l| field(l, "n").is_some_and(|n| l.starts_with("peers ") && n != "0"))
}

/// Fails if any host holds an established TCP connection straight to another host's private
/// address (which would bypass the delayed path).
fn check_no_bypass(topo: &Topology) -> TestResult {
    for host in ["robot", "gpu", "console"] {
        let bypass = topo.bypass_addresses(host);
        for (local, remote) in topo.established_tcp(host)? {
            if bypass.contains(remote.ip()) {
                return Err(
                    format!("{host}: connection {local} -> {remote} bypasses the delay").into(),
                );
            }
        }
    }
    Ok(())
}

/// Mean delay the relay applied so far, from its last stats line (relay mode).
fn relay_mean_delay_ms(topo: &Topology) -> Option<(u64, f64)> {
    let relay = topo.relay()?;
    let line = relay
        .lines()
        .into_iter()
        .rev()
        .find(|l| l.starts_with("stats "))?;
    Some((
        field(&line, "connections")?.parse().ok()?,
        field(&line, "mean_delay_ms")?.parse().ok()?,
    ))
}

struct Stack {
    policy: Option<Proc>,
    agent: Proc,
    watcher: Watcher,
}

/// What differs between the variants: where each node's config comes from and whom it dials.
struct Wiring {
    variant: &'static str,
    tls: Option<PathBuf>,
    proto: &'static str,
    /// Endpoints for (policy listen, policy connect, agent listen, agent connect, console connect).
    policy_listen: Vec<String>,
    policy_connect: Vec<String>,
    agent_listen: Vec<String>,
    agent_connect: Vec<String>,
    console_connect: Vec<String>,
    /// Whether each robot has its own certificate, `robot-<id>` (else they share `robot`).
    per_robot_certs: bool,
}

impl Wiring {
    fn peer(topo: &Topology, variant: &'static str, tls: Option<PathBuf>) -> Wiring {
        let proto = if tls.is_some() { "tls" } else { "tcp" };
        Wiring {
            variant,
            tls,
            proto,
            policy_listen: vec![topo.listen_endpoint(proto, "gpu", PORT)],
            policy_connect: vec![],
            agent_listen: vec![topo.listen_endpoint(proto, "robot", PORT)],
            agent_connect: vec![topo.endpoint(proto, "gpu", PORT)],
            console_connect: vec![
                topo.endpoint(proto, "robot", PORT),
                topo.endpoint(proto, "gpu", PORT),
            ],
            per_robot_certs: false,
        }
    }

    fn router(topo: &Topology, tls: PathBuf) -> Wiring {
        Wiring {
            variant: "router-tls",
            tls: Some(tls),
            proto: "tls",
            policy_listen: vec![],
            // The policy service runs beside the router.
            policy_connect: vec!["tls/127.0.0.1:7447".into()],
            agent_listen: vec![],
            agent_connect: vec![topo.endpoint("tls", "gpu", PORT)],
            console_connect: vec![topo.endpoint("tls", "gpu", PORT)],
            per_robot_certs: true,
        }
    }

    fn config(&self, node: &str, swap: Option<(&str, &str)>, dir: &Path, name: &str) -> PathBuf {
        deploy_config(self.variant, node, self.tls.as_deref(), swap, dir, name)
            .expect("writing a zenoh config")
    }

    /// The config of a program holding `robot`'s certificate (its own, where robots have one).
    fn robot_config(&self, robot: &str, dir: &Path, name: &str) -> PathBuf {
        let cert = format!("robot-{robot}");
        let swap = self.per_robot_certs.then_some(("robot", cert.as_str()));
        self.config("robot", swap, dir, name)
    }

    fn zenoh_args(&self, cmd: &mut Command, config: &Path, connect: &[String], listen: &[String]) {
        cmd.arg("--zenoh-config").arg(config);
        for c in connect {
            cmd.arg("--connect").arg(c);
        }
        for l in listen {
            cmd.arg("--listen").arg(l);
        }
    }
}

fn start_policy(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
) -> Result<Proc, HarnessError> {
    let cfg = w.config("gpu", None, dir, "gpu.json5");
    let toml = policy_config(dir, "netgpu", &cfg, &w.policy_listen, &w.policy_connect);
    let mut cmd = topo.command("gpu", &bins.programs.policy);
    cmd.arg("serve").arg("--config").arg(toml);
    Proc::spawn("policy-service", cmd, dir)
}

fn start_stack(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
) -> Result<Stack, Box<dyn std::error::Error>> {
    let policy = start_policy(topo, bins, w, dir)?;
    let (agent, watcher) = start_agent(topo, bins, w, dir, ROBOT)?;
    Ok(Stack {
        policy: Some(policy),
        agent,
        watcher,
    })
}

/// Starts the agent of `robot` in the robot host and a console-side watcher of it, and waits
/// until the watcher sees the agent's first status (it starts idle).
fn start_agent(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    robot: &str,
) -> Result<(Proc, Watcher), HarnessError> {
    let agent_cfg = w.robot_config(robot, dir, &format!("robot-{robot}.json5"));
    let toml = agent_toml(dir, robot, &agent_cfg, &w.agent_listen, &w.agent_connect);
    let mut cmd = topo.command("robot", &bins.programs.agent);
    cmd.arg("--config").arg(&toml);
    let agent = Proc::spawn(&format!("robot-agent-{robot}"), cmd, dir)?;

    let console_cfg = w.config("console", None, dir, &format!("watch-{robot}.json5"));
    let mut cmd = topo.command("console", &bins.probe);
    w.zenoh_args(&mut cmd, &console_cfg, &w.console_connect, &[]);
    cmd.args(["watch", "--robot", robot]);
    let watcher = Watcher(Proc::spawn(&format!("watcher-{robot}"), cmd, dir)?);
    watcher
        .0
        .wait_for_lines(|l| l == "ready", 1, Duration::from_secs(15))?;
    wait_until(
        &format!("the first status of {robot} at the console"),
        Duration::from_secs(30),
        Duration::from_millis(100),
        || watcher.last(),
    )
    .map_err(|e| agent.with_log(watcher.0.with_log(e)))?;
    Ok((agent, watcher))
}

/// Starts `operator-console control --robot R <verb>` in the console namespace.
#[allow(clippy::too_many_arguments)]
fn spawn_console_control(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    robot: &str,
    verb: &str,
    swap: Option<(&str, &str)>,
    label: &str,
    timeout_s: f64,
) -> Result<Proc, HarnessError> {
    let cfg = w.config("console", swap, dir, &format!("console-{label}.json5"));
    let mut cmd = topo.command("console", &bins.programs.console);
    cmd.args([
        "control",
        "--robot",
        robot,
        verb,
        "--timeout",
        &timeout_s.to_string(),
    ]);
    w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
    Proc::spawn(&format!("console-{label}-{verb}"), cmd, dir)
}

/// Waits for a console command to end; returns whether it reported success, and the line
/// that says what happened (`sent ...` or its `Error: ...`).
fn console_result(p: &mut Proc, timeout_s: f64) -> Result<(bool, String), HarnessError> {
    // Generous: a client-mode console may first spend 10 s failing to reach its router.
    let status = p.wait_exit(Duration::from_secs_f64(timeout_s + 20.0))?;
    let log = p.log_tail(60);
    let outcome = log
        .lines()
        .find(|l| l.contains("Error:") || l.starts_with("[stdout] sent"))
        .unwrap_or("")
        .trim_start_matches("[stdout] ");
    let outcome: String = outcome.chars().take(110).collect();
    Ok((status.success(), outcome))
}

fn console_control(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    robot: &str,
    verb: &str,
    label: &str,
) -> Result<(bool, String), HarnessError> {
    let mut p = spawn_console_control(topo, bins, w, dir, robot, verb, None, label, 10.0)?;
    console_result(&mut p, 10.0)
}

/// `operator-console record` in the console namespace, recording the robot to `file`.
fn start_recorder(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    file: &Path,
) -> Result<Proc, HarnessError> {
    let cfg = w.config("console", None, dir, "console-recorder.json5");
    let mut cmd = topo.command("console", &bins.programs.console);
    cmd.args(["record", "--robot", ROBOT, "--out"]).arg(file);
    w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
    let p = Proc::spawn("recorder", cmd, dir)?;
    wait_until(
        "the recorder to start",
        Duration::from_secs(15),
        Duration::from_millis(50),
        || p.log_tail(5).contains("recording ").then_some(()),
    )
    .map_err(|e| p.with_log(e))?;
    Ok(p)
}

/// What `operator-console review --json` says about a recording.
struct Review {
    chunks: u64,
    statuses: u64,
    rtt_p50_ms: f64,
    transport_p50_ms: f64,
}

/// Stops the recorder and summarises its file with `operator-console review --json`.
fn stop_and_review(
    mut recorder: Proc,
    bins: &NetBins,
    file: &Path,
) -> Result<Review, Box<dyn std::error::Error>> {
    recorder.stop(Duration::from_secs(10));
    if !recorder.lines().iter().any(|l| l.starts_with("recorded ")) {
        return Err(format!(
            "the recorder did not finish its file:\n{}",
            recorder.log_tail(20)
        )
        .into());
    }
    let v = stack::console_json(
        &bins.programs,
        &[
            "review",
            "--json",
            file.to_str().ok_or("the recording path is not UTF-8")?,
        ],
    )?;
    let count = |topic: &str| stack::review_topic(&v, topic).map_or(0, |(n, _)| n);
    Ok(Review {
        chunks: count(&format!("rdt/{ROBOT}/chunk")),
        statuses: count(&format!("rdt/{ROBOT}/status")),
        rtt_p50_ms: v["chunks"]["round_trip_ms"]["p50"]
            .as_f64()
            .unwrap_or(f64::NAN),
        transport_p50_ms: v["chunks"]["transport_ms"]["p50"]
            .as_f64()
            .unwrap_or(f64::NAN),
    })
}

/// Starts `netprobe` in the robot host with `robot`'s certificate.
fn robot_probe(
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    robot: &str,
    label: &str,
    args: &[&str],
) -> Result<Proc, HarnessError> {
    let cfg = w.robot_config(robot, dir, &format!("{label}.json5"));
    let mut cmd = topo.command("robot", &bins.probe);
    w.zenoh_args(&mut cmd, &cfg, &w.agent_connect, &[]);
    cmd.args(args);
    Proc::spawn(label, cmd, dir)
}

/// Samples a `netprobe sniff` received.
fn sampled(p: &Proc, prefix: &str) -> usize {
    p.lines()
        .iter()
        .filter(|l| {
            l.strip_prefix("sample key=")
                .is_some_and(|k| k.starts_with(prefix))
        })
        .count()
}

/// A second robot, with its own certificate, beside the running first one: its own agent is
/// served and commanded as usual, while the same certificate, used to pose as the first robot
/// (forged e-stop statuses, e-stop controls) or to read the first robot's keys, achieves
/// nothing: the first robot's console sees no forged status, its agent keeps running, and the
/// second robot's subscribers get no sample, where a console's subscriber gets many.
fn other_robot_attacks(
    test: &str,
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    stack: &Stack,
) -> TestResult {
    stack
        .watcher
        .wait_mode(MODE_RUNNING, Duration::from_secs(5))?;
    let (_other_agent, other_watcher) = start_agent(topo, bins, w, dir, OTHER_ROBOT)?;
    let (ok, tail) = console_control(topo, bins, w, dir, OTHER_ROBOT, "start", "legit-other")?;
    assert!(ok, "the console's start of {OTHER_ROBOT} failed: {tail}");
    let own = other_watcher.wait_chunks("netgpu", 2, Duration::from_secs(45))?;

    let mark = stack.watcher.line_count();
    let first_all = format!("rdt/{ROBOT}/**");
    let first_cam = format!("rdt/{ROBOT}/cam/*");
    let first_state = format!("rdt/{ROBOT}/joint_state");
    let sniff_keys = [first_all.as_str(), &first_cam, &first_state, "rdt/**"];
    let sniff_args: Vec<&str> = std::iter::once("sniff")
        .chain(sniff_keys.iter().flat_map(|k| ["--key", *k]))
        .collect();
    let sniffer = robot_probe(
        topo,
        bins,
        w,
        dir,
        OTHER_ROBOT,
        "sniff-as-other",
        &sniff_args,
    )?;
    // The control experiment: a console's certificate, the same subscriptions, many samples.
    let cfg = w.config("console", None, dir, "sniff-console.json5");
    let mut cmd = topo.command("console", &bins.probe);
    w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
    cmd.args(&sniff_args);
    let console_sniffer = Proc::spawn("sniff-console", cmd, dir)?;
    for p in [&sniffer, &console_sniffer] {
        p.wait_for_lines(|l| l == "ready", 1, Duration::from_secs(15))?;
    }
    let mut forgers = [
        robot_probe(
            topo,
            bins,
            w,
            dir,
            OTHER_ROBOT,
            "forge-status-as-other",
            &["forge-status", "--robot", ROBOT, "--count", "20"],
        )?,
        robot_probe(
            topo,
            bins,
            w,
            dir,
            OTHER_ROBOT,
            "put-control-as-other",
            &[
                "put-control",
                "--robot",
                ROBOT,
                "--command",
                "estop",
                "--count",
                "20",
            ],
        )?,
    ];
    for p in &mut forgers {
        p.wait_exit(Duration::from_secs(30))?;
        assert!(
            p.lines().iter().any(|l| l == "done") && ever_connected(p),
            "a prober with {OTHER_ROBOT}'s certificate did not run:\n{}",
            p.log_tail(20)
        );
    }
    // Anything that got through has time to cross the delayed links.
    std::thread::sleep(Duration::from_millis(1500));

    let forged_lines: Vec<String> = stack.watcher.0.lines()[mark..]
        .iter()
        .filter(|l| l.contains("last_service=forged") || l.starts_with("bad "))
        .cloned()
        .collect();
    assert!(
        forged_lines.is_empty(),
        "{OTHER_ROBOT}'s certificate published as {ROBOT}: the console saw {} forged lines, first {:?}",
        forged_lines.len(),
        forged_lines.first()
    );
    let after = stack.watcher.statuses_after(mark);
    assert!(
        after.len() >= 5,
        "too few statuses during the attack: {after:?}"
    );
    for s in &after {
        assert!(
            s.mode == MODE_RUNNING && !s.estop,
            "{OTHER_ROBOT}'s certificate changed {ROBOT}'s mode: {s:?}"
        );
    }
    assert!(ever_connected(&sniffer), "the sniffer never got a session");
    let leaked = sampled(&sniffer, "");
    assert_eq!(
        leaked,
        0,
        "{OTHER_ROBOT}'s certificate read {leaked} samples, {} of them under rdt/{ROBOT}/",
        sampled(&sniffer, &format!("rdt/{ROBOT}/"))
    );
    let (cams, states) = (
        sampled(&console_sniffer, &format!("rdt/{ROBOT}/cam/")),
        sampled(&console_sniffer, &first_state),
    );
    assert!(
        cams > 0 && states > 0,
        "the control sniffer (console certificate) saw {cams} camera and {states} state samples"
    );
    let later =
        other_watcher.wait_chunks("netgpu", own.accepted as usize + 1, Duration::from_secs(20))?;
    assert_eq!(later.mode, MODE_RUNNING);
    report(&format!(
        "netns_deploy::{test}: {OTHER_ROBOT}'s own agent executed {} chunks and its console start worked; \
         with its certificate, 20 forged e-stop statuses and 60 e-stop puts on {ROBOT}'s keys reached nobody \
         ({} statuses of {ROBOT} all RUNNING), and its subscribers to {ROBOT}'s camera, state and rdt/** got 0 samples \
         where a console's got {cams} camera and {states} state samples",
        later.accepted,
        after.len(),
    ));
    Ok(())
}

/// Runs every attack against a running, legitimately started stack; see the module docs.
fn attack_suite(
    test: &str,
    topo: &Topology,
    bins: &NetBins,
    w: &Wiring,
    dir: &Path,
    stack: &mut Stack,
) -> TestResult {
    let running = stack
        .watcher
        .wait_mode(MODE_RUNNING, Duration::from_secs(5))?;
    assert!(!running.estop);

    // 1. Control: the real console and raw puts, with a certificate of another CA, one of the
    //    right CA with an unknown CN, and a policy service's certificate.
    let mark = stack.watcher.line_count();
    let attackers = [
        ("intruder", "intruder"),
        ("rogue", "rogue"),
        ("gpu", "as-gpu"),
    ];
    let mut probes = Vec::new();
    for (cert, label) in attackers {
        let cfg = w.config(
            "console",
            Some(("console", cert)),
            dir,
            &format!("put-{label}.json5"),
        );
        let mut cmd = topo.command("console", &bins.probe);
        w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
        cmd.args([
            "put-control",
            "--robot",
            ROBOT,
            "--command",
            "estop",
            "--count",
            "20",
        ]);
        probes.push((
            label,
            Proc::spawn(&format!("put-control-{label}"), cmd, dir)?,
        ));
    }
    // A rogue observer: it gets a session but should see none of the robot's telemetry.
    let cfg = w.config(
        "console",
        Some(("console", "rogue")),
        dir,
        "watch-rogue.json5",
    );
    let mut cmd = topo.command("console", &bins.probe);
    w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
    cmd.args(["watch", "--robot", ROBOT]);
    let rogue_watcher = Watcher(Proc::spawn("watch-rogue", cmd, dir)?);
    let mut consoles = Vec::new();
    for (cert, label) in attackers {
        let p = spawn_console_control(
            topo,
            bins,
            w,
            dir,
            ROBOT,
            "estop",
            Some(("console", cert)),
            label,
            3.0,
        )?;
        consoles.push((label, p));
    }
    let mut console_results = Vec::new();
    for (label, p) in &mut consoles {
        let (ok, tail) = console_result(p, 3.0)?;
        console_results.push((*label, ok, tail));
    }
    for (label, p) in &mut probes {
        p.wait_exit(Duration::from_secs(30))?;
        let finished = p.lines().iter().any(|l| l == "done");
        // A client whose router refuses its certificate cannot open a session at all.
        let refused = !finished && p.log_tail(40).contains("opening the zenoh session");
        assert!(
            finished || (*label == "intruder" && refused),
            "{label} prober failed:\n{}",
            p.log_tail(20)
        );
    }
    // Give anything that did get through time to cross the delayed links and show in status.
    std::thread::sleep(Duration::from_millis(1500));
    let after = stack.watcher.statuses_after(mark);
    assert!(
        after.len() >= 5,
        "too few statuses during the attack: {after:?}"
    );
    for s in &after {
        assert_eq!(
            s.mode, MODE_RUNNING,
            "an attacker changed the agent's mode: {s:?}"
        );
        assert!(!s.estop, "an attacker latched the e-stop: {s:?}");
    }
    // Without the console's CN the agent's control subscriber is never announced to them, so
    // the console finds no listener. (A router may announce it to a policy service, whose
    // console then sends, and the router's ingress rule drops the put: the mode checks above
    // are what count.)
    for (label, ok, outcome) in &console_results {
        if *label != "as-gpu" {
            assert!(
                !ok,
                "operator-console with the {label} certificate reported success: {outcome}"
            );
        }
    }
    let intruder_connected = ever_connected(&probes[0].1);
    let rogue_connected = ever_connected(&probes[1].1);
    let gpu_connected = ever_connected(&probes[2].1);
    assert!(
        !intruder_connected,
        "a certificate of another CA got a Zenoh session"
    );
    assert!(rogue_connected, "the rogue certificate (right CA) should get a TLS session, so that the ACL is what stops it");
    assert!(gpu_connected, "the gpu certificate should get a session");
    report(&format!(
        "netns_deploy::{test}: control attacks refused ({} statuses all RUNNING): intruder (other CA): no session; \
         rogue (CN rogue): session, {} puts, no effect; gpu cert: session, no effect; \
         a rogue observer saw 0 messages; operator-console with each: {}",
        after.len(),
        probes[1].1.lines().iter().filter(|l| l.starts_with("put ")).count(),
        console_results
            .iter()
            .map(|(l, _, outcome)| format!("{l}: {outcome:?}"))
            .collect::<Vec<_>>()
            .join("; ")
    ));
    assert!(
        ever_connected(&rogue_watcher.0),
        "the rogue observer never got a session"
    );
    let leaked = rogue_watcher.statuses().len() + rogue_watcher.chunks_from("netgpu");
    assert_eq!(
        leaked, 0,
        "a rogue certificate could read the robot's telemetry"
    );
    drop(probes);
    drop(rogue_watcher);

    // 2. Inference: with the real service gone, impostors are the only queryables in sight.
    if let Some(mut p) = stack.policy.take() {
        p.stop(Duration::from_secs(3));
    }
    // The baseline must count a reply the service sent just before it exited: the status that
    // reports it can still be on the delayed link. Three statuses made after the stop do.
    let mark = stack.watcher.line_count();
    wait_until(
        "three agent statuses after the service stopped",
        Duration::from_secs(10),
        Duration::from_millis(50),
        || (stack.watcher.statuses_after(mark).len() >= 3).then_some(()),
    )?;
    let before = stack.watcher.last().unwrap_or_default();
    let mut evil = Vec::new();
    for (cert, label) in [("rogue", "evil-rogue"), ("console", "evil-console")] {
        let cfg = w.config(
            "console",
            Some(("console", cert)),
            dir,
            &format!("{label}.json5"),
        );
        let mut cmd = topo.command("console", &bins.probe);
        w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
        cmd.args(["evil-policy", "--service", label]);
        let p = Proc::spawn(label, cmd, dir)?;
        p.wait_for_lines(|l| l == "ready", 1, Duration::from_secs(10))?;
        evil.push((label, p));
    }
    let window = Instant::now();
    // The agent keeps asking (each request now fails); wait until it has asked several times.
    let during = wait_until(
        "the agent to send requests while only impostors serve",
        Duration::from_secs(20),
        Duration::from_millis(200),
        || {
            let s = stack.watcher.last()?;
            (s.sent >= before.sent + 3 && window.elapsed() >= Duration::from_secs(4)).then_some(s)
        },
    )
    .map_err(|e| stack.agent.with_log(e))?;
    for (label, p) in &evil {
        assert!(
            ever_connected(p),
            "{label} never got a session (the test would prove nothing)"
        );
        let queries = p.lines().iter().filter(|l| l.starts_with("query ")).count();
        assert_eq!(queries, 0, "{label} received inference queries");
        assert_eq!(
            stack.watcher.chunks_from(label),
            0,
            "the agent executed a chunk from {label}"
        );
    }
    for s in stack.watcher.statuses() {
        assert!(
            !s.last_service.starts_with("evil"),
            "agent status names an impostor: {s:?}"
        );
    }
    assert_eq!(
        during.accepted, before.accepted,
        "chunks were accepted with no legitimate service"
    );
    report(&format!(
        "netns_deploy::{test}: inference impostors refused: {} requests sent while only impostors \
         (CN rogue, CN console) served; they got 0 queries, 0 chunks executed",
        during.sent - before.sent
    ));
    drop(evil);

    // 3. The legitimate console can.
    let (ok, tail) = console_control(topo, bins, w, dir, ROBOT, "estop", "legit")?;
    assert!(ok, "the legitimate console's estop failed: {tail}");
    let s = stack
        .watcher
        .wait_mode(MODE_ESTOP, Duration::from_secs(5))?;
    assert!(s.estop);
    report(&format!(
        "netns_deploy::{test}: the legitimate console's e-stop latched the agent"
    ));
    Ok(())
}

#[test]
fn peer_tcp_over_delayed_links() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let test = "peer_tcp_over_delayed_links";
    let Some(Env { bins, dir, topo }) = setup(test)? else {
        return Ok(());
    };
    let started = Instant::now();
    let w = Wiring::peer(&topo, "peer", None);
    let mut stack = start_stack(&topo, &bins, &w, &dir)?;
    let mcap = dir.join("session.mcap");
    let recorder = start_recorder(&topo, &bins, &w, &dir, &mcap)?;
    let (ok, tail) = console_control(&topo, &bins, &w, &dir, ROBOT, "start", "legit")?;
    assert!(ok, "console start failed: {tail}");
    let s = stack
        .watcher
        .wait_chunks("netgpu", 6, Duration::from_secs(45))?;
    assert_eq!(s.mode, MODE_RUNNING);
    assert_eq!(s.last_service, "netgpu");
    // A round trip crosses the delayed path twice (>= 2 x 15 ms) plus inference.
    assert!(
        s.rtt_p50_ms >= 30.0,
        "round trip {} ms is too short for 2 x 20 ms links",
        s.rtt_p50_ms
    );
    check_no_bypass(&topo)?;
    let rec = stop_and_review(recorder, &bins, &mcap)?;
    assert!(
        rec.chunks >= 5,
        "the console's recording holds only {} chunks",
        rec.chunks
    );
    assert!(
        rec.statuses >= 5,
        "the console's recording holds only {} statuses",
        rec.statuses
    );
    // Request and reply each cross one delayed link (>= 15 ms each).
    assert!(
        rec.transport_p50_ms >= 30.0,
        "transport share of the round trip: {} ms",
        rec.transport_p50_ms
    );
    let relay_note = match relay_mean_delay_ms(&topo) {
        Some((conns, mean)) => {
            assert!(
                conns >= 3,
                "only {conns} connections went through the relay"
            );
            assert!((15.0..=25.0).contains(&mean), "relay mean delay {mean} ms");
            format!(", relay carried {conns} connections at {mean:.1} ms mean one-way delay")
        }
        None => String::new(),
    };
    report(&format!(
        "netns_deploy::{test}: agent executed {} chunks over the delayed links, round trip p50 {:.0} ms, \
         {} starved ticks (first chunk included){relay_note}; operator-console record: {} chunks, {} statuses, \
         chunk round trip p50 {:.0} ms of which transport {:.0} ms",
        s.accepted, s.rtt_p50_ms, s.starved, rec.chunks, rec.statuses, rec.rtt_p50_ms, rec.transport_p50_ms
    ));

    // Control experiment: without access control an impostor's chunks are executed once it
    // is the only service (what the TLS tests must prevent).
    if let Some(mut p) = stack.policy.take() {
        p.stop(Duration::from_secs(3));
    }
    let cfg = w.config("console", None, &dir, "evil.json5");
    let mut cmd = topo.command("console", &bins.probe);
    w.zenoh_args(&mut cmd, &cfg, &w.console_connect, &[]);
    cmd.args(["evil-policy", "--service", "evil-open"]);
    let evil = Proc::spawn("evil-open", cmd, &dir)?;
    stack
        .watcher
        .wait_chunks("evil-open", 1, Duration::from_secs(20))?;
    report(&format!(
        "netns_deploy::{test}: control experiment: with no access control an impostor's chunk was executed \
         ({} queries answered)",
        evil.lines().iter().filter(|l| l.starts_with("replied")).count()
    ));
    drop(evil);
    report(&format!(
        "netns_deploy::{test}: RAN ({:.0} s)",
        started.elapsed().as_secs_f64()
    ));
    Ok(())
}

#[test]
fn peer_tls_access_control() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let test = "peer_tls_access_control";
    let Some(Env { bins, dir, topo }) = setup(test)? else {
        return Ok(());
    };
    let started = Instant::now();
    let tls = make_certs(&topo, &dir)?;
    let w = Wiring::peer(&topo, "peer-tls", Some(tls));
    assert_eq!(w.proto, "tls");
    let mut stack = start_stack(&topo, &bins, &w, &dir)?;
    let mcap = dir.join("session.mcap");
    let recorder = start_recorder(&topo, &bins, &w, &dir, &mcap)?;
    let (ok, tail) = console_control(&topo, &bins, &w, &dir, ROBOT, "start", "legit")?;
    assert!(ok, "the legitimate console's start failed: {tail}");
    let s = stack
        .watcher
        .wait_chunks("netgpu", 3, Duration::from_secs(45))?;
    assert!(s.rtt_p50_ms >= 30.0, "round trip {} ms", s.rtt_p50_ms);
    check_no_bypass(&topo)?;
    let rec = stop_and_review(recorder, &bins, &mcap)?;
    assert!(
        rec.chunks >= 2 && rec.statuses >= 5,
        "recording: {} chunks, {} statuses",
        rec.chunks,
        rec.statuses
    );
    report(&format!(
        "netns_deploy::{test}: over mTLS + ACL the agent executed {} chunks, round trip p50 {:.0} ms; \
         operator-console record over TLS: {} chunks, {} statuses, chunk round trip p50 {:.0} ms of which transport {:.0} ms",
        s.accepted, s.rtt_p50_ms, rec.chunks, rec.statuses, rec.rtt_p50_ms, rec.transport_p50_ms
    ));
    attack_suite(test, &topo, &bins, &w, &dir, &mut stack)?;
    report(&format!(
        "netns_deploy::{test}: RAN ({:.0} s)",
        started.elapsed().as_secs_f64()
    ));
    Ok(())
}

#[test]
fn router_tls_access_control() -> TestResult {
    let _serial = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let test = "router_tls_access_control";
    let Some(Env { bins, dir, topo }) = setup(test)? else {
        return Ok(());
    };
    let started = Instant::now();
    let tls = make_certs(&topo, &dir)?;
    let w = Wiring::router(&topo, tls);
    let router_cfg = write_config(
        &router_config(&[ROBOT, OTHER_ROBOT])?,
        w.tls.as_deref(),
        None,
        &dir,
        "router.json5",
    )?;
    let mut cmd = topo.command("gpu", &bins.router);
    cmd.arg("--config").arg(&router_cfg);
    cmd.args([
        "--listen",
        &topo.listen_endpoint("tls", "gpu", PORT),
        "--listen",
        "tls/127.0.0.1:7447",
    ]);
    let router = Proc::spawn("zenoh-router", cmd, &dir)?;
    router.wait_for_lines(|l| l.starts_with("router zid="), 1, Duration::from_secs(10))?;
    let mut stack = start_stack(&topo, &bins, &w, &dir)?;
    let (ok, tail) = console_control(&topo, &bins, &w, &dir, ROBOT, "start", "legit")?;
    assert!(ok, "the legitimate console's start failed: {tail}");
    let s = stack
        .watcher
        .wait_chunks("netgpu", 3, Duration::from_secs(45))?;
    assert!(s.rtt_p50_ms >= 30.0, "round trip {} ms", s.rtt_p50_ms);
    check_no_bypass(&topo)?;
    report(&format!(
        "netns_deploy::{test}: through the router the agent executed {} chunks, round trip p50 {:.0} ms",
        s.accepted, s.rtt_p50_ms
    ));
    other_robot_attacks(test, &topo, &bins, &w, &dir, &stack)?;
    attack_suite(test, &topo, &bins, &w, &dir, &mut stack)?;
    drop(stack);
    drop(router);
    report(&format!(
        "netns_deploy::{test}: RAN ({:.0} s)",
        started.elapsed().as_secs_f64()
    ));
    Ok(())
}

/// `make-router-config.sh` for `robots`: the router's config, with the shipped certificate paths.
fn router_config(robots: &[&str]) -> Result<String, BoxError> {
    let script =
        integration_tests::workspace_root().join("deploy/zenoh/router-tls/make-router-config.sh");
    let out = Command::new("bash").arg(&script).args(robots).output()?;
    if !out.status.success() {
        return Err(format!(
            "make-router-config.sh failed: {}",
            String::from_utf8_lossy(&out.stderr)
        )
        .into());
    }
    Ok(String::from_utf8(out.stdout)?)
}

/// The shipped router config is the generator's output for its example robots, so what the
/// router test runs (the generator's output for its own robots) is what ships.
#[test]
fn router_config_is_generated() -> TestResult {
    let shipped = std::fs::read_to_string(
        integration_tests::workspace_root().join("deploy/zenoh/router-tls/router.json5"),
    )?;
    assert!(
        shipped == router_config(&["aloha_sim", "aloha_2"])?,
        "deploy/zenoh/router-tls/router.json5 is not make-router-config.sh's output for aloha_sim aloha_2: \
         regenerate it (see the script)"
    );
    let refused = Command::new("bash")
        .arg(
            integration_tests::workspace_root()
                .join("deploy/zenoh/router-tls/make-router-config.sh"),
        )
        .arg("policy")
        .output()?;
    assert!(
        !refused.status.success(),
        "the generator accepted the reserved robot id \"policy\""
    );
    report("netns_deploy::router_config_is_generated: RAN");
    Ok(())
}

/// Every shipped Zenoh config parses (no namespaces needed).
#[test]
fn deploy_configs_parse() {
    let root = integration_tests::workspace_root().join("deploy/zenoh");
    let mut n = 0;
    for variant in std::fs::read_dir(&root).expect("deploy/zenoh exists") {
        let variant = variant.unwrap().path();
        for file in std::fs::read_dir(&variant).unwrap() {
            let path = file.unwrap().path();
            if path.extension().is_some_and(|e| e == "json5") {
                zenoh::Config::from_file(&path)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                n += 1;
            }
        }
    }
    assert!(n >= 10, "only {n} configs found");
    report(&format!(
        "netns_deploy::deploy_configs_parse: RAN ({n} configs)"
    ));
}

/// Every shipped config lowers Zenoh's 1 GiB default message size to just above the largest
/// message its node takes, so no peer can make a node buffer a gigabyte (issue 12, item 9).
#[test]
fn deploy_configs_bound_the_message_size() {
    use schemas::messages::{ActionChunk, InferenceRequest};
    use schemas::WireMessage;
    const MIB: usize = 1 << 20;
    let root = integration_tests::workspace_root().join("deploy/zenoh");
    let mut n = 0;
    for variant in std::fs::read_dir(&root).expect("deploy/zenoh exists") {
        for file in std::fs::read_dir(variant.unwrap().path()).unwrap() {
            let path = file.unwrap().path();
            if path.extension().is_none_or(|e| e != "json5") {
                continue;
            }
            // `router-1.json5` is a router: the role is the name before any `-<n>`.
            let stem = path.file_stem().unwrap().to_string_lossy().into_owned();
            let role = stem.split('-').next().unwrap_or_default();
            let largest = match role {
                "gpu" | "router" => InferenceRequest::MAX_BYTES,
                // The CompressedImage limit in schemas::codec.
                "console" => 8 * MIB,
                "robot" => ActionChunk::MAX_BYTES,
                other => panic!("{}: no message-size rule for a {other}", path.display()),
            };
            let config = zenoh::Config::from_file(&path).unwrap();
            let size: usize = config
                .get_json("transport/link/rx/max_message_size")
                .unwrap()
                .parse()
                .unwrap();
            assert!(
                size > largest && size <= largest + 2 * MIB,
                "{}: max_message_size {size} for messages up to {largest}",
                path.display()
            );
            n += 1;
        }
    }
    assert!(n >= 10, "only {n} configs found");
}
