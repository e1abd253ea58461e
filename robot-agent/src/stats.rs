//! Counters, rolling percentiles and the run-long lateness histogram: what the agent's threads
//! measure and AgentStatus and `robot-agent bench` report.

use schemas::messages::Counter;
use std::collections::BTreeMap;
use std::sync::Mutex;

/// Named monotonically increasing counters (`chunk_rejected.too_old`, `decode_error.control.malformed`...).
///
/// One short mutex-protected map: uncontended locking costs tens of nanoseconds, far below a
/// control period, and keeps every counter reportable by name without a registry.
#[derive(Debug, Default)]
pub struct Counters {
    map: Mutex<BTreeMap<String, u64>>,
}

impl Counters {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `n` to `name`.
    pub fn add(&self, name: &str, n: u64) {
        if n == 0 {
            return;
        }
        let mut map = self.map.lock().unwrap_or_else(|p| p.into_inner());
        match map.get_mut(name) {
            Some(v) => *v += n,
            None => {
                map.insert(name.to_string(), n);
            }
        }
    }

    /// Adds one to `name`.
    pub fn incr(&self, name: &str) {
        self.add(name, 1);
    }

    /// Current value of `name` (0 if never counted).
    pub fn get(&self, name: &str) -> u64 {
        self.map
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(name)
            .copied()
            .unwrap_or(0)
    }

    /// Sum of every counter whose name starts with `prefix`.
    pub fn sum_prefix(&self, prefix: &str) -> u64 {
        let map = self.map.lock().unwrap_or_else(|p| p.into_inner());
        map.range(prefix.to_string()..)
            .take_while(|(k, _)| k.starts_with(prefix))
            .map(|(_, v)| v)
            .sum()
    }

    /// All counters, sorted by name, as AgentStatus carries them.
    pub fn snapshot(&self) -> Vec<Counter> {
        let map = self.map.lock().unwrap_or_else(|p| p.into_inner());
        map.iter()
            .map(|(name, &value)| Counter {
                name: name.clone(),
                value,
            })
            .collect()
    }
}

/// The last `capacity` samples of a quantity, with percentiles over them.
#[derive(Debug, Clone)]
pub struct Window {
    samples: Vec<f64>,
    next: usize,
    capacity: usize,
}

impl Window {
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Window {
            samples: Vec::with_capacity(capacity),
            next: 0,
            capacity,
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
        let values = schemas::stats::quantiles(&self.samples, &qs)?;
        Some(std::array::from_fn(|i| values[i]))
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
}
