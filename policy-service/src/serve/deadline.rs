//! Deadline-aware serving: when each request is needed, how long the model will take, and how
//! each robot has been served.
//!
//! A request says, relative to when it was sent, when its robot's queue runs dry and when the
//! robot gives up waiting (`queue_dry_in_ns`, `give_up_in_ns`). The batch queue hands out the
//! request whose robot runs dry first (earliest deadline first; the per-robot share in the
//! service keeps one robot from crowding out the others), and a request that cannot be answered
//! before its robot gives up is refused at once with `ERROR_KIND_DEADLINE`: a late chunk is one
//! the robot discards anyway, and a quick refusal lets it ask again with a fresh state.

use schemas::messages::{InferenceRequest, RobotServing};
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A request's deadlines on the service's clock, counted from its arrival. The one-way transit
/// is not known here, so both are a transit later than the robot's own; replies travel back in
/// about the same time, which keeps the refusal rule honest to within one transit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Deadlines {
    /// When the robot's queue runs dry; `None` when the request did not say (older agents).
    pub dry_at: Option<Instant>,
    /// When the robot stops waiting for the reply; `None` = never.
    pub give_up_at: Option<Instant>,
}

impl Deadlines {
    /// Reads the request's deadline fields. Durations beyond a day are treated as absent
    /// rather than overflowing the clock.
    pub fn of(req: &InferenceRequest, arrived: Instant) -> Self {
        let at = |ns: u64| arrived.checked_add(Duration::from_nanos(ns.min(DAY_NS)));
        Deadlines {
            dry_at: req.queue_dry_in_ns.and_then(at),
            give_up_at: (req.give_up_in_ns > 0)
                .then_some(req.give_up_in_ns)
                .and_then(at),
        }
    }

    /// The batch queue's ordering key: the dry time, or the arrival when unknown (so requests
    /// without deadlines keep their arrival order among the others).
    pub fn urgency(&self, arrived: Instant) -> Instant {
        self.dry_at.unwrap_or(arrived)
    }

    /// Whether a reply expected at `finish` would come after the robot gave up.
    pub fn misses(&self, finish: Instant) -> bool {
        self.give_up_at.is_some_and(|g| finish > g)
    }

    /// Whether a reply sent at `sent` reached a robot that was still executing its queue.
    pub fn on_time(&self, sent: Instant) -> bool {
        self.dry_at.is_none_or(|d| sent <= d)
    }
}

const DAY_NS: u64 = 86_400 * 1_000_000_000;

/// How long a forward pass of `n` requests takes, learned from the passes run so far: an
/// exponential average per batch size, so a service predicts from its own hardware and model.
pub struct ServiceTime {
    /// Average seconds per batch size (index = size - 1).
    by_size: Mutex<Vec<Option<f64>>>,
}

/// Weight of the newest pass in the average.
const NEWEST_WEIGHT: f64 = 0.2;

impl ServiceTime {
    pub fn new(max_batch: usize) -> Self {
        ServiceTime {
            by_size: Mutex::new(vec![None; max_batch.max(1)]),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Option<f64>>> {
        self.by_size.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Records one pass of `n` requests.
    pub fn record(&self, n: usize, took: Duration) {
        let mut v = self.lock();
        let i = n.clamp(1, v.len()) - 1;
        let s = took.as_secs_f64();
        v[i] = Some(match v[i] {
            Some(avg) => avg + NEWEST_WEIGHT * (s - avg),
            None => s,
        });
    }

    /// The expected time of a pass of `n`: its own average, else the nearest measured size
    /// scaled linearly (an upper bound: batching never costs more than running one by one);
    /// `None` before the first pass, when nothing is refused.
    pub fn predict(&self, n: usize) -> Option<Duration> {
        let v = self.lock();
        let want = n.clamp(1, v.len());
        let (size, secs) = (1..=v.len())
            .filter_map(|s| v[s - 1].map(|t| (s, t)))
            .min_by_key(|(s, _)| s.abs_diff(want))?;
        let scaled = if size == want {
            secs
        } else {
            secs * want as f64 / size as f64
        };
        Some(Duration::from_secs_f64(scaled))
    }

    /// When a request would be answered if `ahead` requests are served before it, in passes of
    /// up to `max_batch`, after the pass now running (expected to end at `busy_until`).
    pub fn finish(
        &self,
        now: Instant,
        busy_until: Option<Instant>,
        ahead: usize,
        max_batch: usize,
    ) -> Option<Instant> {
        let max_batch = max_batch.max(1);
        let passes = ahead / max_batch + 1;
        let per_pass = self.predict((ahead + 1).min(max_batch))?;
        let start = busy_until.map_or(now, |b| b.max(now));
        Some(start + per_pass * passes as u32)
    }
}

/// Counts of one robot.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Served {
    pub on_time: u64,
    pub late: u64,
    pub refused: u64,
}

/// Per-robot on-time / late / refused counts for PolicyStatus. Bounded: past `capacity`
/// robots the one heard from longest ago is forgotten, so peers cannot grow it.
pub struct RobotLedger {
    table: Mutex<LedgerTable>,
    capacity: usize,
}

#[derive(Default)]
struct LedgerTable {
    /// Counts and when each robot was last heard from (a record number).
    robots: HashMap<String, (Served, u64)>,
    /// The number of the next record.
    next: u64,
}

/// What happened to one request of a robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    OnTime,
    Late,
    Refused,
}

impl RobotLedger {
    pub fn new(capacity: usize) -> Self {
        RobotLedger {
            table: Mutex::default(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, LedgerTable> {
        self.table.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn record(&self, robot: &str, outcome: Outcome) {
        let mut guard = self.lock();
        let LedgerTable { robots, next } = &mut *guard;
        *next += 1;
        let tick = *next;
        if !robots.contains_key(robot) && robots.len() >= self.capacity {
            if let Some(oldest) = robots
                .iter()
                .min_by_key(|(_, (_, t))| *t)
                .map(|(k, _)| k.clone())
            {
                robots.remove(&oldest);
            }
        }
        let (served, seen) = robots.entry(robot.to_string()).or_default();
        *seen = tick;
        match outcome {
            Outcome::OnTime => served.on_time += 1,
            Outcome::Late => served.late += 1,
            Outcome::Refused => served.refused += 1,
        }
    }

    /// One robot's counts (zero when unknown).
    pub fn of(&self, robot: &str) -> Served {
        self.lock()
            .robots
            .get(robot)
            .map(|(s, _)| *s)
            .unwrap_or_default()
    }

    /// Every robot's counts, sorted by id, as PolicyStatus carries them.
    pub fn entries(&self) -> Vec<RobotServing> {
        let mut v: Vec<RobotServing> = self
            .lock()
            .robots
            .iter()
            .map(|(id, (s, _))| RobotServing {
                robot_id: id.clone(),
                on_time: s.on_time,
                late: s.late,
                refused: s.refused,
            })
            .collect();
        v.sort_by(|a, b| a.robot_id.cmp(&b.robot_id));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_are_read_relative_to_arrival() {
        let t = Instant::now();
        let req = InferenceRequest {
            queue_dry_in_ns: Some(300_000_000),
            give_up_in_ns: 2_000_000_000,
            ..Default::default()
        };
        let d = Deadlines::of(&req, t);
        assert_eq!(d.dry_at, Some(t + Duration::from_millis(300)));
        assert_eq!(d.give_up_at, Some(t + Duration::from_secs(2)));
        assert!(d.on_time(t + Duration::from_millis(300)));
        assert!(!d.on_time(t + Duration::from_millis(301)));
        assert!(d.misses(t + Duration::from_millis(2001)));
        assert!(!d.misses(t + Duration::from_millis(1999)));
        // An older agent's request: no deadlines, ordered by arrival, never refused.
        let old = Deadlines::of(&InferenceRequest::default(), t);
        assert_eq!(old.urgency(t), t);
        assert!(old.on_time(t + Duration::from_secs(3600)));
        assert!(!old.misses(t + Duration::from_secs(3600)));
        // Extreme values do not overflow.
        let huge = InferenceRequest {
            queue_dry_in_ns: Some(u64::MAX),
            give_up_in_ns: u64::MAX,
            ..Default::default()
        };
        assert!(Deadlines::of(&huge, t).give_up_at.is_some());
    }

    #[test]
    fn service_time_predicts_from_the_nearest_measured_size() {
        let st = ServiceTime::new(8);
        assert_eq!(st.predict(1), None, "nothing measured: no prediction");
        st.record(1, Duration::from_millis(100));
        assert_eq!(st.predict(1), Some(Duration::from_millis(100)));
        // Batch 4 unmeasured: scaled from batch 1 (an upper bound).
        assert_eq!(st.predict(4), Some(Duration::from_millis(400)));
        st.record(4, Duration::from_millis(200));
        assert_eq!(st.predict(4), Some(Duration::from_millis(200)));
        st.record(4, Duration::from_millis(300));
        let p = st.predict(4).unwrap().as_secs_f64();
        assert!((p - 0.22).abs() < 1e-9, "{p}");
        // Nine requests ahead in passes of 4: this one rides in the third pass.
        let now = Instant::now();
        let f = st.finish(now, None, 9, 4).unwrap();
        assert_eq!(f, now + st.predict(4).unwrap() * 3);
        let busy = now + Duration::from_millis(50);
        assert_eq!(
            st.finish(now, Some(busy), 0, 4).unwrap(),
            busy + Duration::from_millis(100)
        );
    }

    #[test]
    fn the_ledger_is_bounded_and_forgets_the_oldest() {
        let l = RobotLedger::new(2);
        l.record("a", Outcome::OnTime);
        l.record("b", Outcome::Late);
        l.record("a", Outcome::Refused);
        l.record("c", Outcome::OnTime);
        let ids: Vec<String> = l.entries().into_iter().map(|e| e.robot_id).collect();
        assert_eq!(ids, ["a", "c"], "b was heard from longest ago");
        assert_eq!(
            l.of("a"),
            Served {
                on_time: 1,
                late: 0,
                refused: 1
            }
        );
    }
}
