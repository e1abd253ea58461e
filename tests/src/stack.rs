//! Shared by the `stack_*` and `faults_*` tests: the three release binaries as separate
//! processes over loopback Zenoh, an observer session inside the test, recordings read back.
//!
//! Wiring (every link is dialled by the process started later, so nothing waits on a retry):
//!
//! ```text
//!   observer (this test, listens O) <── policy-service (listens P) <──┐
//!   recorder (operator-console record, listens R) <── policy, agent   │ agent dials P
//!   robot-agent (listens nowhere) ── dials O, R, and P (or a link in front of P) ──┘
//! ```
//!
//! All Zenoh sessions use one peer config ([`zenoh_file`]) with multicast off and gossip
//! autoconnect empty (as `deploy/zenoh/peer/` does), so the links are exactly the ones named:
//! cutting the agent's link to the policy really cuts it (no gossip-learned bypass).
//!
//! Logs and configs of the last run stay in `target/test-logs/<group>/<test>/`.

use crate::{release_bin, wait_until, HarnessError, Proc};
use schemas::codec::{self, WireMessage};
use schemas::embodiment::Embodiment;
use schemas::messages::{
    ActionChunk, AgentStatus, CommandSource, Event, JointCommand, Mode, PolicyStatus,
};
use schemas::transport::ZenohSettings;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};
use zenoh::Wait;

pub type TestResult = Result<(), Box<dyn std::error::Error>>;
pub type BoxError = Box<dyn std::error::Error>;

/// The embodiment the simulated agent drives.
pub const EMBODIMENT: &str = "agilex_aloha";

/// The three programs, from `target/release`.
#[derive(Debug, Clone)]
pub struct Bins {
    pub agent: PathBuf,
    pub policy: PathBuf,
    pub console: PathBuf,
}

impl Bins {
    pub fn get() -> Result<Bins, HarnessError> {
        Ok(Bins {
            agent: release_bin("robot-agent", "robot-agent")?,
            policy: release_bin("policy-service", "policy-service")?,
            console: release_bin("operator-console", "operator-console")?,
        })
    }
}

/// `target/test-logs/<group>/<test>/`, emptied.
pub fn work_dir(group: &str, test: &str) -> PathBuf {
    let dir = crate::workspace_root()
        .join("target/test-logs")
        .join(group)
        .join(test);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("creating the test's work dir");
    dir
}

/// A loopback port nothing listens on now, never handed out twice in this process.
pub fn free_port() -> u16 {
    schemas::transport::free_local_port().expect("binding a loopback port")
}

pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

pub fn addr(port: u16) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], port))
}

/// Prints a summary line that shows in CI logs even for passing tests (the test harness
/// captures `print!`/`eprint!`, not writes to the stderr handle itself).
pub fn report(line: &str) {
    let _ = writeln!(io::stderr(), "{line}");
}

/// The variable that allows a skip under `CI=true`; its value says why, and is reported.
pub const ALLOW_SKIP: &str = "RDT_ALLOW_SKIP";

/// The variable that allows only skips for a missing CPU feature: machines of one kind differ
/// (AVX-512 on one, AVX2 only on the next), so `.ci/run` sets it, with the reason, exactly when
/// the runner's CPU lacks what a kernel test needs. It allows no other skip.
pub const ALLOW_CPU_SKIP: &str = "RDT_ALLOW_SKIP_CPU";

/// A test that could not run on CI, where nothing allowed it to skip.
#[derive(Debug, thiserror::Error)]
#[error(
    "{test}: SKIPPED under CI=true ({why}); set {allow}=\"<reason>\" if this machine may skip it"
)]
pub struct SkipRefused {
    pub test: String,
    pub why: String,
    pub allow: &'static str,
}

/// Reports that `test` did not run, and why. A green CI run must mean the test ran, so under
/// `CI=true` this is an error unless `RDT_ALLOW_SKIP` holds a reason (a runner that lost root
/// then fails instead of passing with nothing tested). Callers return right after.
pub fn skip(test: &str, why: &str) -> Result<(), SkipRefused> {
    skip_allowed_by(test, why, ALLOW_SKIP)
}

/// [`skip`] for a test whose CPU lacks `feature`; allowed on CI by `RDT_ALLOW_SKIP_CPU` (or
/// `RDT_ALLOW_SKIP`).
pub fn skip_cpu(test: &str, feature: &str) -> Result<(), SkipRefused> {
    let why = format!("this CPU lacks {feature}");
    if std::env::var(ALLOW_SKIP).is_ok_and(|r| !r.trim().is_empty()) {
        return skip_allowed_by(test, &why, ALLOW_SKIP);
    }
    skip_allowed_by(test, &why, ALLOW_CPU_SKIP)
}

fn skip_allowed_by(test: &str, why: &str, allow: &'static str) -> Result<(), SkipRefused> {
    let var = |name| std::env::var(name).ok();
    match skip_verdict(var("CI").as_deref(), var(allow).as_deref()) {
        Verdict::NotCi => report(&format!("{test}: SKIPPED: {why}")),
        Verdict::Allowed(reason) => report(&format!(
            "{test}: SKIPPED: {why} (allowed on CI by {allow}: {reason})"
        )),
        Verdict::Refused => {
            report(&format!(
                "{test}: SKIPPED: {why}: a failure under CI=true (set {allow}=\"<reason>\" to allow it)"
            ));
            return Err(SkipRefused {
                test: test.to_string(),
                why: why.to_string(),
                allow,
            });
        }
    }
    Ok(())
}

#[derive(Debug, PartialEq)]
enum Verdict<'a> {
    NotCi,
    Allowed(&'a str),
    Refused,
}

/// What a skip means, from `$CI` and `$RDT_ALLOW_SKIP` (a blank reason allows nothing).
fn skip_verdict<'a>(ci: Option<&str>, allow: Option<&'a str>) -> Verdict<'a> {
    if ci != Some("true") {
        return Verdict::NotCi;
    }
    match allow.map(str::trim) {
        Some(reason) if !reason.is_empty() => Verdict::Allowed(reason),
        _ => Verdict::Refused,
    }
}

/// Nanoseconds since the UNIX epoch (the clock every header and MCAP log time uses).
pub fn now_ns() -> u64 {
    schemas::time::now_ns()
}

/// Writes the peer config every session of a test uses: peer mode, no multicast, gossip on
/// with an empty autoconnect list (links are exactly the endpoints given on top of it).
pub fn zenoh_file(dir: &Path) -> PathBuf {
    let path = dir.join("peer.json5");
    std::fs::write(
        &path,
        r#"{
  mode: "peer",
  scouting: {
    multicast: { enabled: false },
    gossip: { enabled: true, autoconnect: { peer: [] } },
  },
}
"#,
    )
    .expect("writing peer.json5");
    path
}

/// Sets `key = value` (value already TOML) in `[section]` of a TOML text ("" = the top-level
/// table), replacing the key's line if present, else adding it after the section header (or
/// a new section at the end).
pub fn set_toml(text: &str, section: &str, key: &str, value: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let header = format!("[{section}]");
    let (start, found_section) = if section.is_empty() {
        (0, true)
    } else {
        match lines.iter().position(|l| l.trim() == header) {
            Some(i) => (i + 1, true),
            None => (lines.len(), false),
        }
    };
    if !found_section {
        lines.push(String::new());
        lines.push(header);
        lines.push(format!("{key} = {value}"));
        return lines.join("\n") + "\n";
    }
    let end = lines[start..]
        .iter()
        .position(|l| l.trim_start().starts_with('['))
        .map_or(lines.len(), |i| start + i);
    let is_key = |l: &str| {
        let t = l.trim_start();
        t.strip_prefix(key)
            .is_some_and(|rest| rest.trim_start().starts_with('='))
    };
    match (start..end).find(|&i| is_key(&lines[i])) {
        Some(i) => lines[i] = format!("{key} = {value}"),
        None => lines.insert(start, format!("{key} = {value}")),
    }
    lines.join("\n") + "\n"
}

fn toml_str(s: &str) -> String {
    format!("{s:?}")
}

/// A TOML array of strings.
pub fn toml_list(items: &[String]) -> String {
    let q: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", q.join(", "))
}

/// What differs between the tests' agents; everything else is the shipped
/// `robot-agent/configs/sim_aloha.toml`.
#[derive(Debug, Clone)]
pub struct AgentSpec {
    pub robot: String,
    pub width: u32,
    pub height: u32,
    /// Extra settings on top of the shipped file: (section, key, TOML value).
    pub set: Vec<(&'static str, &'static str, String)>,
}

impl AgentSpec {
    /// The shipped camera resolution (640x480).
    pub fn shipped(robot: &str) -> AgentSpec {
        AgentSpec {
            robot: robot.into(),
            width: 640,
            height: 480,
            set: Vec::new(),
        }
    }

    /// 320x240 cameras: a third of the JPEG work, for the fault tests on two shared cores.
    pub fn small(robot: &str) -> AgentSpec {
        AgentSpec {
            width: 320,
            height: 240,
            ..AgentSpec::shipped(robot)
        }
    }

    pub fn with(mut self, section: &'static str, key: &'static str, value: impl ToString) -> Self {
        self.set.push((section, key, value.to_string()));
        self
    }
}

/// The shipped sim config with the test's robot id, autostart, cameras and endpoints.
pub fn agent_config(dir: &Path, spec: &AgentSpec, zenoh: &Path, connect: &[String]) -> PathBuf {
    let shipped = crate::workspace_root().join("robot-agent/configs/sim_aloha.toml");
    let mut text = std::fs::read_to_string(&shipped).expect("reading sim_aloha.toml");
    text = set_toml(&text, "", "robot_id", &toml_str(&spec.robot));
    text = set_toml(&text, "", "autostart", "true");
    text = set_toml(&text, "backend", "width", &spec.width.to_string());
    text = set_toml(&text, "backend", "height", &spec.height.to_string());
    text = set_toml(
        &text,
        "zenoh",
        "config_file",
        &toml_str(&zenoh.display().to_string()),
    );
    text = set_toml(&text, "zenoh", "listen", "[]");
    text = set_toml(&text, "zenoh", "connect", &toml_list(connect));
    for (section, key, value) in &spec.set {
        text = set_toml(&text, section, key, value);
    }
    let path = dir.join(format!("agent-{}.toml", spec.robot));
    std::fs::write(&path, text).expect("writing the agent config");
    path
}

/// The shipped `policy-service/configs/small.toml` (small model, random weights) with the
/// test's service id and endpoints.
pub fn policy_config(
    dir: &Path,
    service: &str,
    zenoh: &Path,
    listen: &[String],
    connect: &[String],
) -> PathBuf {
    let shipped = crate::workspace_root().join("policy-service/configs/small.toml");
    let mut text = std::fs::read_to_string(&shipped).expect("reading small.toml");
    text = set_toml(&text, "", "service_id", &toml_str(service));
    text = set_toml(
        &text,
        "zenoh",
        "config_file",
        &toml_str(&zenoh.display().to_string()),
    );
    text = set_toml(&text, "zenoh", "listen", &toml_list(listen));
    text = set_toml(&text, "zenoh", "connect", &toml_list(connect));
    let path = dir.join(format!("policy-{service}.toml"));
    std::fs::write(&path, text).expect("writing the policy config");
    path
}

/// SIGKILL, then reap. Returns when the process is gone.
pub fn sigkill(p: &mut Proc) -> Result<(), HarnessError> {
    // SAFETY: kill(2) on our own child, not reaped yet (wait_exit below reaps it).
    unsafe {
        libc::kill(p.pid() as libc::pid_t, libc::SIGKILL);
    }
    p.wait_exit(Duration::from_secs(5)).map(|_| ())
}

/// A message as the observer received it.
#[derive(Debug, Clone)]
pub struct Stamped<T> {
    pub at: Instant,
    /// Receive time, ns since the epoch.
    pub ns: u64,
    pub msg: T,
}

/// Everything the observer has seen so far.
#[derive(Debug, Default)]
pub struct Seen {
    pub status: Vec<Stamped<AgentStatus>>,
    pub commands: Vec<Stamped<JointCommand>>,
    pub chunks: Vec<Stamped<ActionChunk>>,
    pub events: Vec<Stamped<Event>>,
    pub policy: Vec<Stamped<PolicyStatus>>,
    /// Messages the observer could not decode (should stay 0: only the agent and services
    /// publish on what it watches).
    pub undecodable: u64,
}

/// A Zenoh session inside the test, listening for the agent and services to dial it; it
/// decodes the robot's status, commands, chunks and events and every policy status.
pub struct Observer {
    pub session: zenoh::Session,
    pub port: u16,
    seen: Arc<Mutex<Seen>>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

fn subscribe<M: WireMessage + Send + 'static>(
    session: &zenoh::Session,
    key: String,
    seen: &Arc<Mutex<Seen>>,
    slot: fn(&mut Seen) -> &mut Vec<Stamped<M>>,
) -> Result<zenoh::pubsub::Subscriber<()>, BoxError> {
    let seen = seen.clone();
    Ok(session
        .declare_subscriber(key)
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let decoded = codec::decode::<M>(&bytes, sample.encoding());
            let mut s = seen.lock().unwrap_or_else(|p| p.into_inner());
            match decoded {
                Ok(msg) => slot(&mut s).push(Stamped {
                    at: Instant::now(),
                    ns: now_ns(),
                    msg,
                }),
                Err(_) => s.undecodable += 1,
            }
        })
        .wait()
        .map_err(|e| format!("subscribing: {e}"))?)
}

impl Observer {
    pub fn open(zenoh: &Path, robot: &str) -> Result<Observer, BoxError> {
        let port = free_port();
        let settings = ZenohSettings {
            config_file: Some(zenoh.to_path_buf()),
            listen: vec![endpoint(port)],
            connect: vec![],
            multicast_scouting: false,
        };
        let session = zenoh::open(settings.to_config()?)
            .wait()
            .map_err(|e| format!("opening the observer session: {e}"))?;
        let seen = Arc::new(Mutex::new(Seen::default()));
        let subs = vec![
            subscribe::<AgentStatus>(&session, schemas::keys::status(robot)?, &seen, |s| {
                &mut s.status
            })?,
            subscribe::<JointCommand>(&session, schemas::keys::command(robot)?, &seen, |s| {
                &mut s.commands
            })?,
            subscribe::<ActionChunk>(&session, schemas::keys::chunk(robot)?, &seen, |s| {
                &mut s.chunks
            })?,
            subscribe::<Event>(&session, schemas::keys::events(robot)?, &seen, |s| {
                &mut s.events
            })?,
            subscribe::<PolicyStatus>(&session, "rdt/policy/*/status".into(), &seen, |s| {
                &mut s.policy
            })?,
        ];
        Ok(Observer {
            session,
            port,
            seen,
            _subs: subs,
        })
    }

    pub fn endpoint(&self) -> String {
        endpoint(self.port)
    }

    /// Runs `f` on what was seen so far.
    pub fn with<T>(&self, f: impl FnOnce(&Seen) -> T) -> T {
        f(&self.seen.lock().unwrap_or_else(|p| p.into_inner()))
    }

    pub fn last_status(&self) -> Option<AgentStatus> {
        self.with(|s| s.status.last().map(|x| x.msg.clone()))
    }

    /// The first status received at or after `t`.
    pub fn status_after(&self, t: Instant) -> Option<Stamped<AgentStatus>> {
        self.with(|s| s.status.iter().find(|x| x.at >= t).cloned())
    }

    /// Waits for a status satisfying `pred`, received at or after `since`.
    pub fn wait_status(
        &self,
        what: &str,
        since: Instant,
        timeout: Duration,
        pred: impl Fn(&AgentStatus) -> bool,
    ) -> Result<Stamped<AgentStatus>, HarnessError> {
        wait_until(what, timeout, Duration::from_millis(20), || {
            self.with(|s| {
                s.status
                    .iter()
                    .rev()
                    .take_while(|x| x.at >= since)
                    .find(|x| pred(&x.msg))
                    .cloned()
            })
        })
    }

    /// Waits for a PolicyStatus from `service`.
    pub fn wait_policy(
        &self,
        service: &str,
        since: Instant,
        timeout: Duration,
    ) -> Result<(), HarnessError> {
        wait_until(
            &format!("a PolicyStatus from {service}"),
            timeout,
            Duration::from_millis(20),
            || {
                self.with(|s| {
                    s.policy
                        .iter()
                        .any(|p| p.at >= since && p.msg.service_id == service)
                        .then_some(())
                })
            },
        )
    }

    /// Commands received in `[from, to)`.
    pub fn commands_between(&self, from: Instant, to: Instant) -> Vec<Stamped<JointCommand>> {
        self.with(|s| {
            s.commands
                .iter()
                .filter(|c| c.at >= from && c.at < to)
                .cloned()
                .collect()
        })
    }

    pub fn all_commands(&self) -> Vec<JointCommand> {
        self.with(|s| s.commands.iter().map(|c| c.msg.clone()).collect())
    }

    /// Chunks the agent republished (accepted) at or after `t`, with their service ids.
    pub fn chunks_after(&self, t: Instant) -> Vec<Stamped<ActionChunk>> {
        self.with(|s| s.chunks.iter().filter(|c| c.at >= t).cloned().collect())
    }

    /// Chunks accepted in `[from, to)`, split into those planned from observations older than
    /// `fault_ns` and those planned from later ones. A reply already on its way when a fault
    /// began is accepted at the executor's next tick, up to a control period after it, so only
    /// the second list can have come through the fault.
    pub fn chunks_split_at_fault(
        &self,
        from: Instant,
        to: Instant,
        fault_ns: u64,
    ) -> (Vec<Stamped<ActionChunk>>, Vec<Stamped<ActionChunk>>) {
        self.chunks_after(from)
            .into_iter()
            .filter(|c| c.at < to)
            .partition(|c| c.msg.state_stamp_ns < fault_ns)
    }
}

/// One of the status's counters (0 when absent).
pub fn counter(s: &AgentStatus, name: &str) -> u64 {
    s.counters
        .iter()
        .find(|c| c.name == name)
        .map_or(0, |c| c.value)
}

/// The sum of the status's counters whose names start with `prefix`.
pub fn counter_sum(s: &AgentStatus, prefix: &str) -> u64 {
    s.counters
        .iter()
        .filter(|c| c.name.starts_with(prefix))
        .map(|c| c.value)
        .sum()
}

/// `name=value` of every counter starting with `prefix`, for summaries.
pub fn counters_text(s: &AgentStatus, prefix: &str) -> String {
    let v: Vec<String> = s
        .counters
        .iter()
        .filter(|c| c.name.starts_with(prefix))
        .map(|c| format!("{}={}", c.name, c.value))
        .collect();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(",")
    }
}

/// The sum of a PolicyStatus's error counters.
pub fn policy_errors(p: &PolicyStatus) -> u64 {
    p.errors.iter().map(|c| c.value).sum()
}

/// Whether the agent is running.
pub fn running(s: &AgentStatus) -> bool {
    s.mode == Mode::Running as i32
}

pub fn is_hold(c: &JointCommand) -> bool {
    c.source == CommandSource::Hold as i32
}

pub fn is_chunk(c: &JointCommand) -> bool {
    c.source == CommandSource::Chunk as i32
}

/// Every command checked against the embodiment's limits, in command units: positions
/// within each joint's limits, and between consecutive ticks (header seq n, n+1) no change
/// larger than the joint's velocity limit over one control period.
#[derive(Debug, Default, Clone)]
pub struct LimitCheck {
    pub commands: usize,
    pub steps_checked: usize,
    pub position_violations: usize,
    pub step_violations: usize,
    pub non_finite: usize,
    pub wrong_joints: usize,
    /// The first few violations, for the failure message.
    pub examples: Vec<String>,
}

impl LimitCheck {
    pub fn violations(&self) -> usize {
        self.position_violations + self.step_violations + self.non_finite + self.wrong_joints
    }
}

pub fn check_limits(commands: &[JointCommand]) -> LimitCheck {
    let emb = Embodiment::builtin(EMBODIMENT).expect("the built-in embodiment");
    let names = emb.joint_names();
    let limits: Vec<(f32, f32)> = emb.joints.iter().map(|j| j.command_limits()).collect();
    let max_step: Vec<f32> = emb
        .joints
        .iter()
        .map(|j| j.command_velocity_max() / emb.control_hz as f32)
        .collect();
    let mut sorted: Vec<&JointCommand> = commands.iter().collect();
    sorted.sort_by_key(|c| c.header.as_ref().map_or(0, |h| h.seq));
    let mut out = LimitCheck {
        commands: sorted.len(),
        ..Default::default()
    };
    let note = |out: &mut LimitCheck, s: String| {
        if out.examples.len() < 5 {
            out.examples.push(s);
        }
    };
    let mut prev: Option<&JointCommand> = None;
    for c in sorted {
        let seq = c.header.as_ref().map_or(0, |h| h.seq);
        if c.names != names || c.position.len() != names.len() {
            out.wrong_joints += 1;
            note(&mut out, format!("seq {seq}: joints {:?}", c.names));
            prev = None;
            continue;
        }
        for (i, &p) in c.position.iter().enumerate() {
            let (lo, hi) = limits[i];
            let tol = 1e-5 * (hi - lo).abs().max(1.0);
            if !p.is_finite() {
                out.non_finite += 1;
                note(&mut out, format!("seq {seq}: {} = {p}", names[i]));
            } else if p < lo - tol || p > hi + tol {
                out.position_violations += 1;
                note(
                    &mut out,
                    format!("seq {seq}: {} = {p} outside [{lo}, {hi}]", names[i]),
                );
            }
        }
        if let Some(q) = prev {
            let qseq = q.header.as_ref().map_or(0, |h| h.seq);
            if qseq + 1 == seq {
                out.steps_checked += 1;
                for i in 0..names.len() {
                    let d = (c.position[i] - q.position[i]).abs();
                    let lim = max_step[i];
                    if d > lim * 1.001 + 1e-6 {
                        out.step_violations += 1;
                        note(
                            &mut out,
                            format!("seq {qseq}->{seq}: {} moved {d} > {lim} per tick", names[i]),
                        );
                    }
                }
            }
        }
        prev = Some(c);
    }
    out
}

/// Largest absolute difference between two commands' positions.
pub fn max_diff(a: &JointCommand, b: &JointCommand) -> f32 {
    a.position
        .iter()
        .zip(&b.position)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// One message of a recording (camera payloads are not kept, only counted).
#[derive(Debug, Clone)]
pub struct RecMsg {
    pub topic: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// Reads a complete recording with the `mcap` crate's strict reader (fails on a damaged file).
pub fn read_recording(path: &Path) -> Result<Vec<RecMsg>, BoxError> {
    let bytes = std::fs::read(path)?;
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        let keep = !m.channel.topic.contains("/cam/");
        out.push(RecMsg {
            topic: m.channel.topic.clone(),
            log_time: m.log_time,
            data: if keep {
                m.data.into_owned()
            } else {
                Vec::new()
            },
        });
    }
    Ok(out)
}

/// Decodes the recorded messages of one topic.
pub fn decode_topic<M: WireMessage>(msgs: &[RecMsg], topic: &str) -> Vec<(u64, M)> {
    msgs.iter()
        .filter(|m| m.topic == topic)
        .map(|m| {
            let msg = codec::decode_bytes::<M>(&m.data)
                .unwrap_or_else(|e| panic!("recorded {topic} message does not decode: {e}"));
            (m.log_time, msg)
        })
        .collect()
}

/// Runs `operator-console <args>` with `--json` output and parses it.
pub fn console_json(bins: &Bins, args: &[&str]) -> Result<serde_json::Value, BoxError> {
    let out = Command::new(&bins.console).args(args).output()?;
    if !out.status.success() {
        return Err(format!(
            "operator-console {args:?} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        )
        .into());
    }
    Ok(serde_json::from_slice(&out.stdout).map_err(|e| {
        format!(
            "operator-console {args:?}: output is not JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })?)
}

/// `(count, rate_hz)` of a topic in a review's JSON.
pub fn review_topic(review: &serde_json::Value, topic: &str) -> Option<(u64, f64)> {
    review["topics"]
        .as_array()?
        .iter()
        .find(|t| t["topic"] == topic)
        .map(|t| {
            (
                t["count"].as_u64().unwrap_or(0),
                t["rate_hz"].as_f64().unwrap_or(0.0),
            )
        })
}

/// One policy service process and how to restart it.
pub struct PolicyProc {
    pub service: String,
    pub port: u16,
    pub config: PathBuf,
    pub proc: Option<Proc>,
    pub starts: u32,
}

/// The processes of one test. Dropping it kills everything (each [`Proc`] on drop).
pub struct Stack {
    pub dir: PathBuf,
    pub bins: Bins,
    pub zenoh: PathBuf,
    pub robot: String,
    pub observer: Observer,
    pub recorder: Option<Proc>,
    pub recorder_port: Option<u16>,
    pub policies: Vec<PolicyProc>,
    pub agent: Option<Proc>,
    pub agent_started: Option<Instant>,
}

impl Stack {
    pub fn new(group: &str, test: &str, robot: &str) -> Result<Stack, BoxError> {
        let bins = Bins::get()?;
        let dir = work_dir(group, test);
        let zenoh = zenoh_file(&dir);
        let observer = Observer::open(&zenoh, robot)?;
        Ok(Stack {
            dir,
            bins,
            zenoh,
            robot: robot.into(),
            observer,
            recorder: None,
            recorder_port: None,
            policies: Vec::new(),
            agent: None,
            agent_started: None,
        })
    }

    /// Starts `operator-console record` (listening; the agent and services dial it) and waits
    /// until it has created its file.
    pub fn start_recorder(&mut self, out: &Path, duration_s: Option<f64>) -> Result<(), BoxError> {
        let port = free_port();
        let mut cmd = Command::new(&self.bins.console);
        cmd.args(["record", "--robot", &self.robot, "--out"])
            .arg(out)
            .arg("--zenoh-config")
            .arg(&self.zenoh)
            .args(["--listen", &endpoint(port)]);
        if let Some(d) = duration_s {
            cmd.args(["--duration", &d.to_string()]);
        }
        let p = Proc::spawn("recorder", cmd, &self.dir)?;
        wait_until(
            "the recorder's file",
            Duration::from_secs(15),
            Duration::from_millis(20),
            || out.exists().then_some(()),
        )
        .map_err(|e| p.with_log(e))?;
        crate::wait_for_tcp(addr(port), Duration::from_secs(10)).map_err(|e| p.with_log(e))?;
        self.recorder = Some(p);
        self.recorder_port = Some(port);
        Ok(())
    }

    /// Endpoints a newly started service or agent dials besides its peers: the observer and
    /// (if running) the recorder.
    fn listeners(&self) -> Vec<String> {
        let mut v = vec![self.observer.endpoint()];
        if let Some(p) = self.recorder_port {
            v.push(endpoint(p));
        }
        v
    }

    /// Starts a policy service (the shipped small random model) and waits for its first
    /// PolicyStatus at the observer. Returns its index in `policies`.
    pub fn start_policy(&mut self, service: &str) -> Result<usize, BoxError> {
        let port = free_port();
        let config = policy_config(
            &self.dir,
            service,
            &self.zenoh,
            &[endpoint(port)],
            &self.listeners(),
        );
        self.policies.push(PolicyProc {
            service: service.into(),
            port,
            config,
            proc: None,
            starts: 0,
        });
        let i = self.policies.len() - 1;
        self.restart_policy(i)?;
        Ok(i)
    }

    /// (Re)starts policy `i` with the same id, port and config.
    pub fn restart_policy(&mut self, i: usize) -> Result<(), BoxError> {
        let since = Instant::now();
        let p = &mut self.policies[i];
        let mut cmd = Command::new(&self.bins.policy);
        cmd.arg("serve").arg("--config").arg(&p.config);
        let proc = Proc::spawn(&format!("policy-{}", p.service), cmd, &self.dir)?;
        p.starts += 1;
        let service = p.service.clone();
        p.proc = Some(proc);
        self.observer
            .wait_policy(&service, since, Duration::from_secs(30))
            .map_err(|e| {
                self.policies[i]
                    .proc
                    .as_ref()
                    .expect("just started")
                    .with_log(e)
            })?;
        Ok(())
    }

    /// SIGKILLs policy `i`.
    pub fn kill_policy(&mut self, i: usize) -> Result<(), BoxError> {
        if let Some(mut p) = self.policies[i].proc.take() {
            sigkill(&mut p)?;
        }
        Ok(())
    }

    pub fn policy_endpoints(&self) -> Vec<String> {
        self.policies.iter().map(|p| endpoint(p.port)).collect()
    }

    /// Starts the agent dialling `policy_endpoints` (plus the observer and recorder) and waits
    /// for its first status at the observer.
    pub fn start_agent(
        &mut self,
        spec: &AgentSpec,
        policy_endpoints: &[String],
    ) -> Result<(), BoxError> {
        let mut connect = policy_endpoints.to_vec();
        connect.extend(self.listeners());
        let cfg = agent_config(&self.dir, spec, &self.zenoh, &connect);
        let mut cmd = Command::new(&self.bins.agent);
        cmd.arg("--config").arg(&cfg);
        let since = Instant::now();
        let p = Proc::spawn("robot-agent", cmd, &self.dir)?;
        self.observer
            .wait_status(
                "the agent's first status",
                since,
                Duration::from_secs(30),
                |_| true,
            )
            .map_err(|e| p.with_log(e))?;
        self.agent = Some(p);
        self.agent_started = Some(since);
        Ok(())
    }

    /// Waits until the agent has accepted a chunk; returns when (the warm-up starts there).
    pub fn wait_first_chunk(&self, timeout: Duration) -> Result<Stamped<AgentStatus>, BoxError> {
        let since = self.agent_started.unwrap_or_else(Instant::now);
        self.observer
            .wait_status("the first accepted chunk", since, timeout, |s| {
                s.chunks_accepted > 0
            })
            .map_err(|e| self.agent_err(e).into())
    }

    /// Adds the agent's log tail to an error.
    pub fn agent_err(&self, e: HarnessError) -> HarnessError {
        match &self.agent {
            Some(a) => a.with_log(e),
            None => e,
        }
    }

    /// Fails if the agent process has exited.
    pub fn agent_alive(&mut self) -> Result<(), BoxError> {
        if let Some(a) = self.agent.as_mut() {
            if let Some(status) = a.try_exit() {
                return Err(format!("the agent exited ({status}):\n{}", a.log_tail(30)).into());
            }
        }
        Ok(())
    }
}

/// A TCP forwarder in front of one address that the test can sever (close every connection
/// and refuse new ones) or stall (keep connections open but forward nothing, as a dead link
/// with TCP retransmitting would), then restore. The delaying relay in
/// [`crate::relay`] delays but cannot do either.
pub struct CutLink {
    local: SocketAddr,
    severed: Arc<AtomicBool>,
    stalled: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    conns: Arc<Mutex<Vec<TcpStream>>>,
    pub accepted: Arc<AtomicU64>,
    pub refused: Arc<AtomicU64>,
    acceptor: Option<thread::JoinHandle<()>>,
}

impl CutLink {
    pub fn start(target: SocketAddr) -> io::Result<CutLink> {
        let listener = TcpListener::bind("127.0.0.1:0")?;
        let local = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let severed = Arc::new(AtomicBool::new(false));
        let stalled = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let conns: Arc<Mutex<Vec<TcpStream>>> = Arc::default();
        let accepted = Arc::new(AtomicU64::new(0));
        let refused = Arc::new(AtomicU64::new(0));
        let (sv, st, sp, cs, ac, rf) = (
            severed.clone(),
            stalled.clone(),
            stop.clone(),
            conns.clone(),
            accepted.clone(),
            refused.clone(),
        );
        let acceptor = thread::spawn(move || {
            while !sp.load(Ordering::Relaxed) {
                let client = match listener.accept() {
                    Ok((c, _)) => c,
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                        thread::sleep(Duration::from_millis(5));
                        continue;
                    }
                    Err(_) => {
                        thread::sleep(Duration::from_millis(20));
                        continue;
                    }
                };
                if sv.load(Ordering::Relaxed) {
                    rf.fetch_add(1, Ordering::Relaxed);
                    let _ = client.shutdown(Shutdown::Both);
                    continue;
                }
                let Ok(server) = TcpStream::connect_timeout(&target, Duration::from_secs(2)) else {
                    rf.fetch_add(1, Ordering::Relaxed);
                    continue;
                };
                ac.fetch_add(1, Ordering::Relaxed);
                let _ = client.set_nonblocking(false);
                let _ = client.set_nodelay(true);
                let _ = server.set_nodelay(true);
                {
                    let mut c = cs.lock().unwrap_or_else(|p| p.into_inner());
                    c.retain(|s: &TcpStream| s.peer_addr().is_ok());
                    for s in [&client, &server] {
                        if let Ok(s) = s.try_clone() {
                            c.push(s);
                        }
                    }
                }
                for (from, to) in [(&client, &server), (&server, &client)] {
                    let (Ok(from), Ok(to)) = (from.try_clone(), to.try_clone()) else {
                        continue;
                    };
                    let st = st.clone();
                    thread::spawn(move || pump(from, to, st));
                }
            }
        });
        Ok(CutLink {
            local,
            severed,
            stalled,
            stop,
            conns,
            accepted,
            refused,
            acceptor: Some(acceptor),
        })
    }

    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.local)
    }

    /// Closes every connection through the link and refuses new ones until [`CutLink::restore`].
    pub fn sever(&self) {
        self.severed.store(true, Ordering::SeqCst);
        let mut c = self.conns.lock().unwrap_or_else(|p| p.into_inner());
        for s in c.drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }

    /// Stops forwarding in both directions, connections left open.
    pub fn stall(&self) {
        self.stalled.store(true, Ordering::SeqCst);
    }

    pub fn restore(&self) {
        self.severed.store(false, Ordering::SeqCst);
        self.stalled.store(false, Ordering::SeqCst);
    }
}

fn pump(mut from: TcpStream, mut to: TcpStream, stalled: Arc<AtomicBool>) {
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        while stalled.load(Ordering::Relaxed) {
            thread::sleep(Duration::from_millis(5));
        }
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        // Bytes read just as the stall began wait here, like packets queued behind a dead link.
        while stalled.load(Ordering::Relaxed) {
            thread::sleep(Duration::from_millis(5));
        }
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
    }
    let _ = to.shutdown(Shutdown::Both);
    let _ = from.shutdown(Shutdown::Both);
}

impl Drop for CutLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        self.sever();
        if let Some(a) = self.acceptor.take() {
            let _ = a.join();
        }
    }
}

/// Staleness of what the agent accepted and executed, on the robot's clock.
#[derive(Debug, Default, Clone)]
pub struct StaleCheck {
    pub chunks: usize,
    /// Oldest observation among accepted chunks when accepted (the agent stamps the chunk it
    /// republishes at acceptance): header stamp minus the chunk's state stamp, ms.
    pub max_accept_age_ms: f64,
    pub chunk_commands: usize,
    /// Commands naming a request the observer never saw accepted.
    pub unknown_request: usize,
    /// Largest command time minus its chunk's observation time, ms (at most one horizon, a
    /// chunk's steps are due at observation + k / rate).
    pub max_exec_lag_ms: f64,
}

pub fn stale_check(chunks: &[ActionChunk], commands: &[JointCommand]) -> StaleCheck {
    let mut out = StaleCheck {
        chunks: chunks.len(),
        ..Default::default()
    };
    let mut by_request = std::collections::HashMap::new();
    for c in chunks {
        let accepted = c.header.as_ref().map_or(0, |h| h.stamp_ns);
        let age = accepted.saturating_sub(c.state_stamp_ns) as f64 / 1e6;
        out.max_accept_age_ms = out.max_accept_age_ms.max(age);
        by_request.insert(c.request_id, c.state_stamp_ns);
    }
    for cmd in commands.iter().filter(|c| is_chunk(c)) {
        out.chunk_commands += 1;
        let t = cmd.header.as_ref().map_or(0, |h| h.stamp_ns);
        match by_request.get(&cmd.request_id) {
            Some(&obs) => {
                let lag = t.saturating_sub(obs) as f64 / 1e6;
                out.max_exec_lag_ms = out.max_exec_lag_ms.max(lag);
            }
            None => out.unknown_request += 1,
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::{skip_verdict, Verdict};

    #[test]
    fn a_skip_fails_on_ci_unless_a_reason_allows_it() {
        assert_eq!(skip_verdict(None, None), Verdict::NotCi);
        assert_eq!(skip_verdict(Some("false"), Some("x")), Verdict::NotCi);
        assert_eq!(skip_verdict(Some("true"), None), Verdict::Refused);
        assert_eq!(skip_verdict(Some("true"), Some("  ")), Verdict::Refused);
        assert_eq!(
            skip_verdict(Some("true"), Some(" runner has no AVX-512 ")),
            Verdict::Allowed("runner has no AVX-512")
        );
    }
}
