//! The real binary in a pseudo-terminal: raw mode and the alternate screen are entered and
//! then restored on quit and on panic; live data reaches the screen; Esc e-stops and Enter sends
//! an instruction over Zenoh; a resize redraws.

use std::fs::File;
use std::io::Read;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use operator_console::zenoh_config;
use schemas::codec;
use schemas::keys;
use schemas::messages::{AgentStatus, Control, ControlCommand, HeaderSource, Instruction, Mode};
use schemas::transport::ZenohSettings;
use zenoh::Wait;

const ENTER_ALT: &str = "\x1b[?1049h";
const LEAVE_ALT: &str = "\x1b[?1049l";

struct Pty {
    master: OwnedFd,
    slave: OwnedFd,
    output: Arc<Mutex<Vec<u8>>>,
}

impl Pty {
    fn open(cols: u16, rows: u16) -> Pty {
        let (mut master, mut slave) = (0, 0);
        let size = libc::winsize {
            ws_row: rows,
            ws_col: cols,
            ws_xpixel: 0,
            ws_ypixel: 0,
        };
        // SAFETY: openpty writes two descriptors into the out-pointers; no name, default termios.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                &size,
            )
        };
        assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
        // SAFETY: both descriptors were just created and are owned here alone.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        let output = Arc::new(Mutex::new(Vec::new()));
        let mut reader = File::from(master.try_clone().unwrap());
        let sink = output.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 8192];
            // Ends with EIO once the child has exited and closed the slave side.
            while let Ok(n @ 1..) = reader.read(&mut buf) {
                sink.lock().unwrap().extend_from_slice(&buf[..n]);
            }
        });
        Pty {
            master,
            slave,
            output,
        }
    }

    fn termios(&self) -> libc::termios {
        // SAFETY: tcgetattr fills the struct for a valid terminal descriptor.
        unsafe {
            let mut t = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(self.slave.as_raw_fd(), &mut t), 0);
            t
        }
    }

    fn raw(&self) -> bool {
        self.termios().c_lflag & (libc::ICANON | libc::ECHO) == 0
    }

    fn spawn(&self, args: &[&str]) -> Child {
        let stdio = || Stdio::from(self.slave.try_clone().unwrap());
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_operator-console"));
        cmd.args(args)
            .env("TERM", "xterm-256color")
            .env_remove("RUST_LOG")
            .env("RUST_BACKTRACE", "0")
            .stdin(stdio())
            .stdout(stdio())
            .stderr(stdio());
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                // A session of its own with the pty as controlling terminal, as in a shell.
                if libc::setsid() < 0 || libc::ioctl(0, libc::TIOCSCTTY, 0) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        cmd.spawn().unwrap()
    }

    fn write(&self, bytes: &[u8]) {
        // SAFETY: writes from a valid buffer to the master descriptor.
        let n = unsafe { libc::write(self.master.as_raw_fd(), bytes.as_ptr().cast(), bytes.len()) };
        assert_eq!(n, bytes.len() as isize);
    }

    fn resize(&self, cols: u16, rows: u16) {
        let size = libc::winsize {
            ws_row: rows,
            ws_col: cols,
            ws_xpixel: 0,
            ws_ypixel: 0,
        };
        // SAFETY: TIOCSWINSZ reads a winsize; the kernel sends SIGWINCH to the foreground group.
        assert_eq!(
            unsafe { libc::ioctl(self.master.as_raw_fd(), libc::TIOCSWINSZ, &size) },
            0
        );
    }

    fn text(&self) -> String {
        String::from_utf8_lossy(&self.output.lock().unwrap()).into_owned()
    }

    /// Waits until `needle` appears at or after byte `from`; returns where.
    fn wait_for(&self, needle: &str, from: usize, timeout: Duration) -> usize {
        let deadline = Instant::now() + timeout;
        loop {
            let text = self.text();
            if let Some(at) = text.get(from..).and_then(|t| t.find(needle)) {
                return from + at;
            }
            assert!(
                Instant::now() < deadline,
                "{needle:?} did not appear; output so far:\n{}",
                text.escape_debug()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn len(&self) -> usize {
        self.output.lock().unwrap().len()
    }
}

fn wait_exit(child: &mut Child, timeout: Duration) -> ExitStatus {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the TUI did not exit");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn quit_restores_the_terminal() {
    let pty = Pty::open(120, 32);
    assert!(!pty.raw());
    let before = pty.termios();
    let mut child = pty.spawn(&[
        "--no-record",
        "--listen",
        "tcp/127.0.0.1:27631",
        "--foxglove-ws",
        "127.0.0.1:27634",
    ]);
    let entered = pty.wait_for(ENTER_ALT, 0, Duration::from_secs(20));
    pty.wait_for("E-STOP", entered, Duration::from_secs(10));
    pty.wait_for("ws://127.0.0.1:27634", entered, Duration::from_secs(10));
    assert!(pty.raw(), "the TUI runs in raw mode");
    pty.write(b"\x1b[21~"); // F10
    let status = wait_exit(&mut child, Duration::from_secs(10));
    assert!(
        status.success(),
        "{status:?}\n{}",
        pty.text().escape_debug()
    );
    pty.wait_for(LEAVE_ALT, entered, Duration::from_secs(2));
    assert!(!pty.raw(), "raw mode left on quit");
    let after = pty.termios();
    assert_eq!(after.c_lflag, before.c_lflag);
    assert_eq!(after.c_iflag, before.c_iflag);
    assert_eq!(after.c_oflag, before.c_oflag);
}

#[test]
fn a_panic_restores_the_terminal_before_the_message() {
    let pty = Pty::open(100, 30);
    let before = pty.termios();
    let mut child = pty.spawn(&[
        "--no-record",
        "--listen",
        "tcp/127.0.0.1:27632",
        "--debug-panic",
    ]);
    let status = wait_exit(&mut child, Duration::from_secs(20));
    assert_eq!(status.code(), Some(101), "a panic exits with 101");
    let entered = pty.wait_for(ENTER_ALT, 0, Duration::from_secs(2));
    let left = pty.wait_for(LEAVE_ALT, entered, Duration::from_secs(2));
    let message = pty.wait_for("panic requested", 0, Duration::from_secs(2));
    assert!(
        message > left,
        "the panic message is printed on the restored screen"
    );
    assert!(!pty.raw());
    assert_eq!(pty.termios().c_lflag, before.c_lflag);
}

#[test]
fn live_status_estop_instruction_and_resize_end_to_end() {
    // The fake agent: liveliness token, a status, and subscriptions to what the console sends.
    let agent = zenoh_config::open(&ZenohSettings::loopback(Some(27633), &[])).unwrap();
    let _alive = agent
        .liveliness()
        .declare_token(keys::robot_alive("r1").unwrap())
        .wait()
        .unwrap();
    let controls = agent
        .declare_subscriber(keys::control("r1").unwrap())
        .wait()
        .unwrap();
    let instructions = agent
        .declare_subscriber(keys::instruction("r1").unwrap())
        .wait()
        .unwrap();
    let headers = HeaderSource::new("r1");
    let stop_status = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let publisher = {
        let agent = agent.clone();
        let stop = stop_status.clone();
        std::thread::spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let status = AgentStatus {
                    header: Some(headers.next()),
                    mode: Mode::Paused as i32,
                    loop_hz: 49.5,
                    rate_hz: 50.0,
                    ..Default::default()
                };
                agent
                    .put(keys::status("r1").unwrap(), codec::encode(&status))
                    .encoding(codec::encoding::<AgentStatus>())
                    .wait()
                    .unwrap();
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };

    let pty = Pty::open(120, 32);
    let mut child = pty.spawn(&["--no-record", "--connect", "tcp/127.0.0.1:27633"]);
    // Discovered by liveliness, selected as the only robot, its status drawn.
    pty.wait_for("PAUSED", 0, Duration::from_secs(20));
    pty.wait_for("49.5", 0, Duration::from_secs(5));

    // Esc: e-stop, timed from the key press to the agent's subscriber (one clock).
    let mut latencies = Vec::new();
    for _ in 0..10 {
        let pressed = Instant::now();
        pty.write(b"\x1b");
        let sample = controls
            .recv_timeout(Duration::from_secs(5))
            .unwrap()
            .expect("e-stop delivered");
        latencies.push(pressed.elapsed());
        let control: Control =
            codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
        assert_eq!(control.command(), ControlCommand::Estop);
        std::thread::sleep(Duration::from_millis(100));
    }
    latencies.sort();
    eprintln!(
        "e-stop key -> agent: p50 {:?}, max {:?} (n=10)",
        latencies[5], latencies[9]
    );
    assert!(latencies[9] < Duration::from_secs(1), "{latencies:?}");
    std::thread::sleep(Duration::from_millis(100));

    pty.write(b"hello robot");
    std::thread::sleep(Duration::from_millis(100));
    pty.write(b"\r");
    let sample = instructions
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .expect("instruction delivered");
    let instruction: Instruction =
        codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
    assert_eq!(instruction.text, "hello robot");

    pty.write(b"\x1b[15~"); // F5: stop
    let sample = controls
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap();
    let control: Control = codec::decode(&sample.payload().to_bytes(), sample.encoding()).unwrap();
    assert_eq!(control.command(), ControlCommand::Stop);

    // A resize redraws the whole screen for the new size.
    let mark = pty.len();
    pty.resize(90, 26);
    pty.wait_for("E-STOP", mark, Duration::from_secs(5));

    pty.write(b"\x1b[21~"); // F10
    assert!(wait_exit(&mut child, Duration::from_secs(10)).success());
    assert!(!pty.raw());
    stop_status.store(true, std::sync::atomic::Ordering::Relaxed);
    publisher.join().unwrap();
}
