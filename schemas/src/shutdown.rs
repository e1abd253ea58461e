//! SIGINT (Ctrl-C) and SIGTERM, handled one way by every program: the signal sets a flag that
//! the program polls or waits on, so shutdown runs on the program's own thread, not in a handler.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

static REQUESTED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    REQUESTED.store(true, Ordering::SeqCst);
}

/// The process's shutdown request (SIGINT or SIGTERM received).
#[derive(Debug, Clone, Copy)]
pub struct Shutdown(());

impl Shutdown {
    /// Installs the SIGINT and SIGTERM handlers (idempotent).
    pub fn install() -> std::io::Result<Shutdown> {
        #[cfg(unix)]
        for sig in [libc::SIGINT, libc::SIGTERM] {
            // SAFETY: the handler is async-signal-safe: it only stores to an atomic.
            let previous =
                unsafe { libc::signal(sig, on_signal as *const () as libc::sighandler_t) };
            if previous == libc::SIG_ERR {
                return Err(std::io::Error::last_os_error());
            }
        }
        Ok(Shutdown(()))
    }

    /// Whether a signal has arrived.
    pub fn requested(&self) -> bool {
        REQUESTED.load(Ordering::SeqCst)
    }

    /// Blocks until a signal arrives.
    pub fn wait(&self) {
        while !self.requested() {
            std::thread::sleep(POLL);
        }
    }

    /// Blocks until a signal arrives (true) or `timeout` passes (false).
    pub fn wait_timeout(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while !self.requested() {
            let now = Instant::now();
            if now >= until {
                return false;
            }
            std::thread::sleep(POLL.min(until - now));
        }
        true
    }
}

/// How often a waiting thread looks at the flag: short next to any human or supervisor.
const POLL: Duration = Duration::from_millis(50);

#[cfg(all(test, unix))]
mod tests {
    use super::*;

    #[test]
    fn sigterm_sets_the_flag() {
        let s = Shutdown::install().unwrap();
        assert!(!s.wait_timeout(Duration::from_millis(10)));
        // SAFETY: raising a signal whose handler was installed above.
        unsafe { libc::raise(libc::SIGTERM) };
        assert!(s.wait_timeout(Duration::from_secs(5)));
        assert!(s.requested());
    }
}
