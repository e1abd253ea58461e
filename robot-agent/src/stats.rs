//! Counters, rolling percentiles, the run-long lateness histogram and hold runs: what the
//! agent's threads measure and AgentStatus, `robot-agent bench` and `robot-agent fleet` report.

use schemas::messages::Counter;
use std::cell::RefCell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// Named monotonically increasing counters (`chunk_rejected.too_old`, `decode_error.control.malformed`...).
///
/// Shared by the control thread and every Zenoh callback, so it takes no lock: a fixed table of
/// [`COUNTER_SLOTS`] names, each claimed once (the only allocation, on a name's first use) and
/// then counted with one atomic add. A full table counts into `counters_overflow` instead, so a
/// peer that makes the agent count new names cannot grow its status without bound.
#[derive(Debug)]
pub struct Counters {
    slots: Box<[Slot]>,
    overflow: AtomicU64,
}

#[derive(Debug, Default)]
struct Slot {
    name: OnceLock<Box<str>>,
    value: AtomicU64,
}

/// How many distinct counter names an agent keeps.
pub const COUNTER_SLOTS: usize = 1024;

/// The counter a full table counts into.
pub const OVERFLOW_COUNTER: &str = "counters_overflow";

impl Default for Counters {
    fn default() -> Self {
        Counters {
            slots: (0..COUNTER_SLOTS).map(|_| Slot::default()).collect(),
            overflow: AtomicU64::new(0),
        }
    }
}

/// FNV-1a: short names, no allocation, good enough spread for linear probing.
fn slot_hash(name: &str) -> usize {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h as usize
}

impl Counters {
    pub fn new() -> Self {
        Self::default()
    }

    /// The slot of `name`, claiming a free one if `claim`. Slots are never freed, so a probe
    /// that reaches a free slot knows the name is absent.
    fn slot(&self, name: &str, claim: bool) -> Option<&Slot> {
        let start = slot_hash(name) % COUNTER_SLOTS;
        for i in 0..COUNTER_SLOTS {
            let slot = &self.slots[(start + i) % COUNTER_SLOTS];
            let taken = match slot.name.get() {
                Some(taken) => taken,
                None if !claim => return None,
                // A racing thread may claim it first, for this name or another.
                None => slot.name.get_or_init(|| name.into()),
            };
            if **taken == *name {
                return Some(slot);
            }
        }
        None
    }

    /// Adds `n` to `name`.
    pub fn add(&self, name: &str, n: u64) {
        if n == 0 {
            return;
        }
        match self.slot(name, true) {
            Some(slot) => slot.value.fetch_add(n, Ordering::Relaxed),
            None => self.overflow.fetch_add(n, Ordering::Relaxed),
        };
    }

    /// Adds one to `name`.
    pub fn incr(&self, name: &str) {
        self.add(name, 1);
    }

    /// Current value of `name` (0 if never counted).
    pub fn get(&self, name: &str) -> u64 {
        if name == OVERFLOW_COUNTER {
            return self.overflow.load(Ordering::Relaxed);
        }
        self.slot(name, false)
            .map_or(0, |s| s.value.load(Ordering::Relaxed))
    }

    /// Sum of every counter whose name starts with `prefix` (allocates nothing).
    pub fn sum_prefix(&self, prefix: &str) -> u64 {
        self.slots
            .iter()
            .filter(|s| s.name.get().is_some_and(|n| n.starts_with(prefix)))
            .map(|s| s.value.load(Ordering::Relaxed))
            .sum()
    }

    /// All counters, sorted by name, as AgentStatus carries them.
    pub fn snapshot(&self) -> Vec<Counter> {
        let mut all: Vec<Counter> = self
            .slots
            .iter()
            .filter_map(|s| {
                let name = s.name.get()?;
                let value = s.value.load(Ordering::Relaxed);
                // A name claimed by a racing `add` whose increment has not landed yet.
                (value > 0).then(|| Counter {
                    name: name.to_string(),
                    value,
                })
            })
            .collect();
        let overflow = self.overflow.load(Ordering::Relaxed);
        if overflow > 0 {
            all.push(Counter {
                name: OVERFLOW_COUNTER.into(),
                value: overflow,
            });
        }
        all.sort_by(|a, b| a.name.cmp(&b.name));
        all
    }
}

/// The last `capacity` samples of a quantity, with percentiles over them.
#[derive(Debug, Clone)]
pub struct Window {
    samples: Vec<f64>,
    next: usize,
    capacity: usize,
    /// Where percentiles sort a copy of the samples, kept so that computing them (on the
    /// control thread, for status) allocates nothing after the first time.
    sorted: RefCell<Vec<f64>>,
}

impl Window {
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Window {
            samples: Vec::with_capacity(capacity),
            next: 0,
            capacity,
            sorted: RefCell::new(Vec::with_capacity(capacity)),
        }
    }

    /// Records a sample, replacing the oldest once full. Non-finite samples are ignored.
    pub fn push(&mut self, v: f64) {
        if !v.is_finite() {
            return;
        }
        if self.samples.len() < self.capacity {
            self.samples.push(v);
        } else {
            self.samples[self.next] = v;
        }
        self.next = (self.next + 1) % self.capacity;
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Percentiles `qs` (each in [0, 1], nearest-rank) in one sort; `None` when empty.
    pub fn quantiles<const N: usize>(&self, qs: [f64; N]) -> Option<[f64; N]> {
        if self.samples.is_empty() {
            return None;
        }
        let mut sorted = self.sorted.borrow_mut();
        sorted.clear();
        sorted.extend_from_slice(&self.samples);
        sorted.sort_by(f64::total_cmp);
        Some(qs.map(|q| schemas::stats::nearest_rank(&sorted, q).unwrap_or(0.0)))
    }

    /// Smallest sample.
    pub fn min(&self) -> Option<f64> {
        self.samples.iter().copied().reduce(f64::min)
    }

    /// Largest sample.
    pub fn max(&self) -> Option<f64> {
        self.samples.iter().copied().reduce(f64::max)
    }

    /// Mean of the samples.
    pub fn mean(&self) -> Option<f64> {
        (!self.samples.is_empty())
            .then(|| self.samples.iter().sum::<f64>() / self.samples.len() as f64)
    }
}

/// Tick-start lateness histogram over a whole run: 10 µs buckets up to 1 s.
#[derive(Debug, Clone)]
pub struct LatenessHistogram {
    buckets: Vec<u64>,
    max_us: f64,
    count: u64,
}

const BUCKET_US: f64 = 10.0;

impl Default for LatenessHistogram {
    fn default() -> Self {
        LatenessHistogram {
            buckets: vec![0; 100_000],
            max_us: 0.0,
            count: 0,
        }
    }
}

impl LatenessHistogram {
    pub fn record(&mut self, us: f64) {
        let i = ((us.max(0.0) / BUCKET_US) as usize).min(self.buckets.len() - 1);
        self.buckets[i] += 1;
        self.max_us = self.max_us.max(us);
        self.count += 1;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    pub fn max_us(&self) -> f64 {
        self.max_us
    }

    /// Upper edge of the bucket holding quantile `q` (resolution 10 µs).
    pub fn quantile_us(&self, q: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        let target = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= target {
                return ((i + 1) as f64 * BUCKET_US).min(self.max_us.max(BUCKET_US));
            }
        }
        self.max_us
    }
}

/// One run of consecutive held ticks: from the first held tick's slot to the end of the last
/// one's (its slot plus a period), on the agent's timeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HoldRun {
    pub start_ns: u64,
    pub end_ns: u64,
}

impl HoldRun {
    pub fn duration_ms(&self) -> f64 {
        self.end_ns.saturating_sub(self.start_ns) as f64 / 1e6
    }

    /// The longer of two runs (the earlier one on a tie).
    fn longest(a: Option<HoldRun>, b: Option<HoldRun>) -> Option<HoldRun> {
        match (a, b) {
            (Some(a), Some(b)) => Some(if b.duration_ms() > a.duration_ms() {
                b
            } else {
                a
            }),
            (a, b) => a.or(b),
        }
    }
}

/// Runs of held ticks while the robot runs a policy: how long it stood still for want of a
/// due action (a starved queue or the watchdog), the cost a robot pays when its service or
/// router goes away. The control loop keeps one and merges it into the shared [`LoopReport`]
/// copy each tick; a reader takes the longest run per window from that copy. Fixed size, so
/// the loop never allocates for it.
///
/// [`LoopReport`]: crate::control::LoopReport
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct HoldRuns {
    /// The run going on now; `None` while the loop acts.
    pub current: Option<HoldRun>,
    /// The longest run that ended since the last merge (loop side) or take (shared side).
    pub longest_ended: Option<HoldRun>,
}

impl HoldRuns {
    /// One tick at `slot_ns`, `held` or not; `period_ns` is the loop's period.
    pub fn record(&mut self, held: bool, slot_ns: u64, period_ns: u64) {
        let end_ns = slot_ns.saturating_add(period_ns);
        if held {
            match &mut self.current {
                Some(run) => run.end_ns = end_ns,
                None => {
                    self.current = Some(HoldRun {
                        start_ns: slot_ns,
                        end_ns,
                    })
                }
            }
        } else if let Some(run) = self.current.take() {
            self.longest_ended = HoldRun::longest(self.longest_ended, Some(run));
        }
    }

    /// Moves what the loop saw since the last merge into the shared copy.
    pub fn merge_into(&mut self, shared: &mut HoldRuns) {
        shared.current = self.current;
        shared.longest_ended = HoldRun::longest(shared.longest_ended, self.longest_ended.take());
    }

    /// The longest run that ended since the last take, or the one still going if longer
    /// (with its length so far), and starts the next window. A run that spans windows counts
    /// in each, up to each window's end.
    pub fn take_longest(&mut self) -> Option<HoldRun> {
        HoldRun::longest(self.longest_ended.take(), self.current)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hold_runs_measure_the_longest_run_per_window() {
        const P: u64 = 40_000_000; // 25 Hz
        let mut lp = HoldRuns::default();
        let mut shared = HoldRuns::default();
        // act, hold x3, act, hold x10 (the reader merges every tick), act
        let ticks = [false, true, true, true, false]
            .into_iter()
            .chain(std::iter::repeat_n(true, 10))
            .chain([false]);
        for (k, held) in ticks.enumerate() {
            lp.record(held, k as u64 * P, P);
            lp.merge_into(&mut shared);
        }
        let run = shared.take_longest().unwrap();
        assert_eq!((run.start_ns, run.end_ns), (5 * P, 15 * P));
        assert_eq!(run.duration_ms(), 400.0);
        // A new window: nothing held since the take.
        assert_eq!(shared.take_longest(), None);

        // A run still going counts with its length so far, in every window it spans.
        for k in 16..21 {
            lp.record(true, k * P, P);
        }
        // Unmerged ticks are not seen yet; merged, the going run is.
        assert_eq!(shared.take_longest(), None);
        lp.merge_into(&mut shared);
        assert_eq!(shared.take_longest().unwrap().duration_ms(), 200.0);
        lp.record(true, 21 * P, P);
        lp.record(false, 22 * P, P);
        lp.merge_into(&mut shared);
        assert_eq!(shared.current, None);
        assert_eq!(shared.take_longest().unwrap().duration_ms(), 240.0);
        // Ticks the reader did not merge in between still count once merged.
        lp.record(true, 23 * P, P);
        lp.record(false, 24 * P, P);
        lp.record(true, 25 * P, P);
        lp.record(true, 26 * P, P);
        lp.record(false, 27 * P, P);
        lp.merge_into(&mut shared);
        assert_eq!(shared.take_longest().unwrap().duration_ms(), 80.0);
    }

    #[test]
    fn window_percentiles_use_the_last_samples() {
        let mut w = Window::new(100);
        for i in 1..=300 {
            w.push(i as f64);
        }
        w.push(f64::NAN);
        assert_eq!(w.len(), 100);
        assert_eq!(w.quantiles([0.5, 0.95, 1.0]), Some([250.0, 295.0, 300.0]));
        assert_eq!(w.max(), Some(300.0));
        assert_eq!(Window::new(4).quantiles([0.5]), None);
    }

    #[test]
    fn counters_sum_by_prefix() {
        let c = Counters::new();
        c.incr("chunk_rejected.too_old");
        c.add("chunk_rejected.stale_episode", 2);
        c.incr("chunk_accepted");
        assert_eq!(c.sum_prefix("chunk_rejected."), 3);
        assert_eq!(c.get("chunk_accepted"), 1);
        assert_eq!(c.snapshot().len(), 3);
    }

    #[test]
    fn a_full_table_counts_into_overflow_and_stays_bounded() {
        let c = Counters::new();
        for i in 0..COUNTER_SLOTS + 10 {
            c.incr(&format!("decode_error.control.r{i}"));
        }
        c.incr("decode_error.control.r0");
        assert_eq!(c.get("decode_error.control.r0"), 2);
        assert_eq!(c.get(OVERFLOW_COUNTER), 10);
        let snap = c.snapshot();
        assert_eq!(snap.len(), COUNTER_SLOTS + 1);
        assert_eq!(
            snap.iter().map(|c| c.value).sum::<u64>(),
            COUNTER_SLOTS as u64 + 11
        );
    }

    #[test]
    fn counting_from_many_threads_loses_nothing() {
        let c = std::sync::Arc::new(Counters::new());
        let threads: Vec<_> = (0..4)
            .map(|t| {
                let c = c.clone();
                std::thread::spawn(move || {
                    for i in 0..10_000 {
                        c.incr("shared");
                        c.incr(&format!("own.{t}.{}", i % 7));
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert_eq!(c.get("shared"), 40_000);
        assert_eq!(c.sum_prefix("own."), 40_000);
        assert_eq!(c.snapshot().len(), 1 + 4 * 7);
    }
}
