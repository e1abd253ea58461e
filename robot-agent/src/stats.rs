//! Counters, rolling percentiles and the run-long lateness histogram: what the agent's threads
//! measure and AgentStatus and `robot-agent bench` report.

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

#[cfg(test)]
mod tests {
    use super::*;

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
