//! Shared helpers for the cross-process integration tests.
//!
//! - [`release_bin`]: the path of a workspace binary in `target/release`, or an error that
//!   says how to build it.
//! - [`Proc`]: a child process that is killed when dropped (SIGTERM, then SIGKILL), whose
//!   stdout lines are kept for the test to wait on and whose stderr goes to a log file.
//! - [`wait_until`]: polls a condition with a deadline; every wait in a test should have one.
//! - [`wait_for_tcp`]: waits until something accepts connections on an address.
//! - [`netns`]: network namespaces with delayed links; [`relay`]: the delaying TCP relay.
//! - [`stack`]: the three programs wired together over loopback or namespaces, an observer
//!   session, configs from the shipped files, recordings and reviews read back; and
//!   [`stack::report`] and [`stack::skip`], the lines CI logs show (a skip fails under `CI=true`
//!   unless `RDT_ALLOW_SKIP` says why).

pub mod netns;
pub mod relay;
pub mod stack;

use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

/// A wait that ran out of time, or a process that could not be run.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error("timed out after {waited:?} waiting for {what}")]
    Timeout { what: String, waited: Duration },
    #[error("{name}: {message}")]
    Process { name: String, message: String },
    #[error("binary {path} is missing; build it first: cargo build --release -p {package}")]
    MissingBinary { path: PathBuf, package: String },
}

/// The workspace root (the parent of this crate).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// `target/release/<name>` (or `$CARGO_TARGET_DIR/release/<name>`), which must exist.
/// `package` is named in the error so the message says what to build.
pub fn release_bin(name: &str, package: &str) -> Result<PathBuf, HarnessError> {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("target"));
    let path = target.join("release").join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(HarnessError::MissingBinary {
            path,
            package: package.to_string(),
        })
    }
}

/// Polls `f` every `poll` until it returns `Some`, or fails after `timeout`.
pub fn wait_until<T>(
    what: &str,
    timeout: Duration,
    poll: Duration,
    mut f: impl FnMut() -> Option<T>,
) -> Result<T, HarnessError> {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return Ok(v);
        }
        if start.elapsed() >= timeout {
            return Err(HarnessError::Timeout {
                what: what.to_string(),
                waited: start.elapsed(),
            });
        }
        thread::sleep(poll);
    }
}

/// Waits until a TCP connect to `addr` succeeds.
pub fn wait_for_tcp(addr: SocketAddr, timeout: Duration) -> Result<(), HarnessError> {
    wait_until(
        &format!("a listener on {addr}"),
        timeout,
        Duration::from_millis(50),
        || {
            TcpStream::connect_timeout(&addr, Duration::from_millis(200))
                .ok()
                .map(|_| ())
        },
    )
}

/// A running child process, killed on drop.
pub struct Proc {
    name: String,
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    log_path: PathBuf,
    status: Option<ExitStatus>,
}

impl Proc {
    /// Spawns `cmd` with stdin closed, stdout captured line by line (see [`Proc::lines`]) and
    /// copied, with stderr, to `log_dir/<name>.log`.
    pub fn spawn(name: &str, mut cmd: Command, log_dir: &Path) -> Result<Proc, HarnessError> {
        let err = |message: String| HarnessError::Process {
            name: name.to_string(),
            message,
        };
        std::fs::create_dir_all(log_dir).map_err(|e| err(format!("log dir: {e}")))?;
        let mut log_path = log_dir.join(format!("{name}.log"));
        let mut k = 1;
        while log_path.exists() {
            k += 1;
            log_path = log_dir.join(format!("{name}.{k}.log"));
        }
        let log = File::create(&log_path).map_err(|e| err(format!("log file: {e}")))?;
        let stderr = log.try_clone().map_err(|e| err(e.to_string()))?;
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(stderr))
            .spawn()
            .map_err(|e| err(format!("spawn {cmd:?}: {e}")))?;
        let stdout = child.stdout.take().expect("stdout is piped");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let sink = lines.clone();
        let mut log = log;
        thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                let _ = writeln!(log, "[stdout] {line}");
                sink.lock().unwrap_or_else(|p| p.into_inner()).push(line);
            }
        });
        Ok(Proc {
            name: name.to_string(),
            child,
            lines,
            log_path,
            status: None,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The stdout lines so far.
    pub fn lines(&self) -> Vec<String> {
        self.lines.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Waits until `count` stdout lines satisfy `pred`; returns them.
    pub fn wait_for_lines(
        &self,
        pred: impl Fn(&str) -> bool,
        count: usize,
        timeout: Duration,
    ) -> Result<Vec<String>, HarnessError> {
        wait_until(
            &format!("{count} matching line(s) from {}", self.name),
            timeout,
            Duration::from_millis(20),
            || {
                let got: Vec<String> = self.lines().into_iter().filter(|l| pred(l)).collect();
                (got.len() >= count).then_some(got)
            },
        )
        .map_err(|e| self.with_log(e))
    }

    /// The exit status if the process has ended.
    pub fn try_exit(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().ok().flatten();
        }
        self.status
    }

    /// Waits for the process to end by itself.
    pub fn wait_exit(&mut self, timeout: Duration) -> Result<ExitStatus, HarnessError> {
        let start = Instant::now();
        loop {
            if let Some(s) = self.try_exit() {
                return Ok(s);
            }
            if start.elapsed() >= timeout {
                let e = HarnessError::Timeout {
                    what: format!("{} to exit", self.name),
                    waited: start.elapsed(),
                };
                return Err(self.with_log(e));
            }
            thread::sleep(Duration::from_millis(20));
        }
    }

    /// The last `n` lines of the process's log (stderr and stdout).
    pub fn log_tail(&self, n: usize) -> String {
        let text = std::fs::read_to_string(&self.log_path).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(n)..].join("\n")
    }

    pub fn log_path(&self) -> &Path {
        &self.log_path
    }

    /// Adds the log's tail to an error about this process.
    pub fn with_log(&self, e: HarnessError) -> HarnessError {
        HarnessError::Process {
            name: self.name.clone(),
            message: format!(
                "{e}\n--- last lines of {} ---\n{}",
                self.log_path.display(),
                self.log_tail(30)
            ),
        }
    }

    /// SIGTERM, up to `grace` to exit, then SIGKILL. Idempotent.
    pub fn stop(&mut self, grace: Duration) {
        if self.try_exit().is_some() {
            return;
        }
        // SAFETY: kill(2) on our own child's pid, which has not been reaped yet.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        if self.wait_exit(grace).is_err() {
            let _ = self.child.kill();
            self.status = self.child.wait().ok();
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(2));
    }
}
