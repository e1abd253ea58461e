//! Time as the executor and control loop see it, injectable so tests can run on a fake clock.
//!
//! The agent keeps one timeline: nanoseconds since the UNIX epoch as read once from the wall
//! clock when the process first asks, then advanced by the monotonic clock ([`now_ns`]). Robots
//! stamp their joint readings and frames on it (`JointReading::stamp_ns`), so a chunk's due times
//! (`state_stamp_ns + k / control_hz`) compare directly with "now", and an NTP step of the wall
//! clock can neither stall the robot (a step back: every action looks not yet due) nor skip a
//! chunk (a step forward: every action looks overdue). Wire stamps stay UNIX ns; stamps made by
//! other machines (controls, instructions) are still judged against the wall clock. The control
//! loop compares the two clocks ([`WallJumps`]) and reports a step.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

/// A source of "now", in nanoseconds since the UNIX epoch.
pub trait Clock: Send + Sync {
    fn now_ns(&self) -> u64;
}

/// Now on the agent's monotonic timeline: UNIX ns at the first call plus monotonic time since.
pub fn now_ns() -> u64 {
    static ANCHOR: OnceLock<(u64, Instant)> = OnceLock::new();
    let (unix_ns, at) = ANCHOR.get_or_init(|| (schemas::time::now_ns(), Instant::now()));
    unix_ns.saturating_add(u64::try_from(at.elapsed().as_nanos()).unwrap_or(u64::MAX))
}

/// The agent's timeline ([`now_ns`]): what the loop, the executor and the watchdog run on.
#[derive(Debug, Default, Clone, Copy)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        now_ns()
    }
}

/// The host's wall clock (`schemas::time::now_ns`), which NTP may step.
#[derive(Debug, Default, Clone, Copy)]
pub struct WallClock;

impl Clock for WallClock {
    fn now_ns(&self) -> u64 {
        schemas::time::now_ns()
    }
}

/// The two clocks an agent runs on.
#[derive(Clone)]
pub struct AgentClocks {
    /// Due times, the watchdog and the robot's stamps (monotonic in production).
    pub timeline: Arc<dyn Clock>,
    /// Judging remote stamps and detecting steps (the wall clock in production).
    pub wall: Arc<dyn Clock>,
}

impl Default for AgentClocks {
    fn default() -> Self {
        AgentClocks {
            timeline: Arc::new(MonotonicClock),
            wall: Arc::new(WallClock),
        }
    }
}

/// Detects steps of the wall clock against the timeline: the offset between them drifts by at
/// most NTP's slew rate (0.5 ms/s), so a change beyond `threshold` between two checks is a step.
#[derive(Debug, Clone)]
pub struct WallJumps {
    threshold_ns: i128,
    offset_ns: Option<i128>,
}

impl WallJumps {
    pub fn new(threshold: Duration) -> Self {
        WallJumps {
            threshold_ns: threshold.as_nanos() as i128,
            offset_ns: None,
        }
    }

    /// Compares the clocks now; returns the step (wall minus timeline, signed ns) if the wall
    /// clock jumped since the last check. A step is reported once: the new offset becomes the
    /// reference.
    pub fn check(&mut self, timeline_ns: u64, wall_ns: u64) -> Option<i64> {
        let offset = wall_ns as i128 - timeline_ns as i128;
        let previous = self.offset_ns.replace(offset)?;
        let step = offset - previous;
        (step.abs() > self.threshold_ns)
            .then(|| step.clamp(i64::MIN as i128, i64::MAX as i128) as i64)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_timeline_never_goes_back_and_starts_at_the_wall_clock() {
        let wall = schemas::time::now_ns();
        let a = now_ns();
        let b = now_ns();
        assert!(b >= a);
        // Anchored to the wall clock: within a second of it on first use in this process.
        assert!(a.abs_diff(wall) < 1_000_000_000, "{a} vs wall {wall}");
    }

    #[test]
    fn a_wall_step_is_reported_once_and_slew_is_not() {
        let mut jumps = WallJumps::new(Duration::from_millis(50));
        let s = 1_000_000_000u64;
        assert_eq!(
            jumps.check(100 * s, 100 * s),
            None,
            "first check sets the reference"
        );
        // One second later, 0.5 ms of slew: not a step.
        assert_eq!(jumps.check(101 * s, 101 * s + 500_000), None);
        // The wall clock stepped back 10 s.
        assert_eq!(
            jumps.check(102 * s, 92 * s + 500_000),
            Some(-10_000_000_000)
        );
        assert_eq!(
            jumps.check(103 * s, 93 * s + 500_000),
            None,
            "reported once"
        );
        // And forward an hour.
        assert_eq!(
            jumps.check(104 * s, 3694 * s + 500_000),
            Some(3_600_000_000_000)
        );
    }
}
