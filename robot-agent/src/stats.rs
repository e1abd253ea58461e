//! Counters and rolling percentiles shared by the agent's threads and reported in AgentStatus.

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
        quantiles(&self.samples, qs)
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

/// Nearest-rank percentiles of `samples` (unsorted); `None` when empty.
pub fn quantiles<const N: usize>(samples: &[f64], qs: [f64; N]) -> Option<[f64; N]> {
    if samples.is_empty() {
        return None;
    }
    let mut sorted = samples.to_vec();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len();
    Some(qs.map(|q| {
        let rank = (q.clamp(0.0, 1.0) * n as f64).ceil() as usize;
        sorted[rank.clamp(1, n) - 1]
    }))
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
