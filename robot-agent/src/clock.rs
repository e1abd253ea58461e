//! Time as the executor and control loop see it, injectable so tests can run on a fake clock.
//!
//! Times are nanoseconds since the UNIX epoch, the clock robots stamp their joint readings with
//! (`JointReading::stamp_ns`), so a chunk's due times (`state_stamp_ns + k / control_hz`) compare
//! directly with "now".

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// A source of "now", in nanoseconds since the UNIX epoch.
pub trait Clock: Send + Sync {
    fn now_ns(&self) -> u64;
}

/// The host's wall clock (`schemas::time::now_ns`).
#[derive(Debug, Default, Clone, Copy)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now_ns(&self) -> u64 {
        schemas::time::now_ns()
    }
}

/// A clock that only moves when told to; clones share the same time.
#[derive(Debug, Default, Clone)]
pub struct FakeClock {
    now: Arc<AtomicU64>,
}

impl FakeClock {
    /// A fake clock reading `start_ns`.
    pub fn new(start_ns: u64) -> Self {
        FakeClock {
            now: Arc::new(AtomicU64::new(start_ns)),
        }
    }

    /// Moves time forward by `d`.
    pub fn advance(&self, d: Duration) {
        self.now.fetch_add(d.as_nanos() as u64, Ordering::SeqCst);
    }

    /// Sets the time.
    pub fn set(&self, now_ns: u64) {
        self.now.store(now_ns, Ordering::SeqCst);
    }
}

impl Clock for FakeClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }
}
