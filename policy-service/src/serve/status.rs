//! The service's counters and the PolicyStatus message built from them.
//!
//! Workers record into [`ServiceStats`] (a few atomics and one short critical section per
//! request); the status thread turns a snapshot into a PolicyStatus once per period.
//!
//! Counter names come from a fixed set (the service's own error kinds, `worker_restarts`, the
//! cache names), never from a request, so no peer can grow PolicyStatus.

use super::request::kind_name;
use schemas::messages::{Counter, ErrorKind, Header, PolicyStatus};
use schemas::stats::nearest_rank;
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// Requests whose latency the percentiles are taken over (the most recent ones).
const LATENCY_WINDOW: usize = 1024;

/// What the service has done since it started.
#[derive(Debug)]
pub struct ServiceStats {
    started: Instant,
    served: AtomicU64,
    batches: AtomicU64,
    batched_requests: AtomicU64,
    /// Error replies, indexed by the wire value of their kind (every kind has a slot).
    errors: Vec<AtomicU64>,
    worker_restarts: AtomicU64,
    latencies_ns: Mutex<VecDeque<u64>>,
}

/// Every error kind of the wire contract, in wire order (the values are 0, 1, 2, ...).
fn error_kinds() -> impl Iterator<Item = ErrorKind> {
    (0..).map_while(|i| ErrorKind::try_from(i).ok())
}

/// A consistent copy of the counters.
#[derive(Debug, Clone, PartialEq)]
pub struct StatsSnapshot {
    pub uptime_ns: u64,
    pub served: u64,
    /// Forward passes run, and the requests they carried (their ratio is the mean batch size).
    pub batches: u64,
    pub batched_requests: u64,
    /// Requests waiting for a worker or a batch right now.
    pub queue_depth: usize,
    /// Error replies sent, by kind (kinds never sent are absent).
    pub errors: BTreeMap<ErrorKind, u64>,
    /// Worker loops started again after a panic escaped them.
    pub worker_restarts: u64,
    /// Service-side latency (query arrival to reply) over the recent window, in ms.
    pub latency_p50_ms: f32,
    pub latency_p95_ms: f32,
}

impl StatsSnapshot {
    /// Error replies of one kind.
    pub fn errors_of(&self, kind: ErrorKind) -> u64 {
        self.errors.get(&kind).copied().unwrap_or(0)
    }

    /// Error replies of every kind.
    pub fn total_errors(&self) -> u64 {
        self.errors.values().sum()
    }
}

impl Default for ServiceStats {
    fn default() -> Self {
        Self::new()
    }
}

impl ServiceStats {
    pub fn new() -> Self {
        ServiceStats {
            started: Instant::now(),
            served: AtomicU64::new(0),
            batches: AtomicU64::new(0),
            batched_requests: AtomicU64::new(0),
            errors: error_kinds().map(|_| AtomicU64::new(0)).collect(),
            worker_restarts: AtomicU64::new(0),
            latencies_ns: Mutex::new(VecDeque::with_capacity(LATENCY_WINDOW)),
        }
    }

    /// A chunk is sent, `total_ns` after its query arrived.
    pub fn record_served(&self, total_ns: u64) {
        self.served.fetch_add(1, Ordering::Relaxed);
        let mut lat = self.latencies_ns.lock().unwrap_or_else(|e| e.into_inner());
        if lat.len() == LATENCY_WINDOW {
            lat.pop_front();
        }
        lat.push_back(total_ns);
    }

    /// A forward pass over `size` requests ran.
    pub fn record_batch(&self, size: usize) {
        self.batches.fetch_add(1, Ordering::Relaxed);
        self.batched_requests
            .fetch_add(size as u64, Ordering::Relaxed);
    }

    /// An error reply of this kind was sent.
    pub fn record_error(&self, kind: ErrorKind) {
        if let Some(c) = self.errors.get(kind as usize) {
            c.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A worker loop panicked and was started again.
    pub fn record_worker_restart(&self) {
        self.worker_restarts.fetch_add(1, Ordering::Relaxed);
    }

    /// The counters now; `queue_depth` is what the service's queues hold.
    pub fn snapshot(&self, queue_depth: usize) -> StatsSnapshot {
        let mut lat: Vec<u64> = self
            .latencies_ns
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .copied()
            .collect();
        lat.sort_unstable();
        let errors = error_kinds()
            .zip(&self.errors)
            .map(|(k, c)| (k, c.load(Ordering::Relaxed)))
            .filter(|&(_, n)| n > 0)
            .collect();
        StatsSnapshot {
            uptime_ns: self.started.elapsed().as_nanos() as u64,
            served: self.served.load(Ordering::Relaxed),
            batches: self.batches.load(Ordering::Relaxed),
            batched_requests: self.batched_requests.load(Ordering::Relaxed),
            queue_depth,
            errors,
            worker_restarts: self.worker_restarts.load(Ordering::Relaxed),
            latency_p50_ms: nearest_rank(&lat, 0.50).unwrap_or(0) as f32 / 1e6,
            latency_p95_ms: nearest_rank(&lat, 0.95).unwrap_or(0) as f32 / 1e6,
        }
    }
}

/// The fixed facts a PolicyStatus reports beside the counters.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceInfo {
    pub service_id: String,
    pub model_id: String,
    pub device: String,
    pub dtype: String,
    pub trained: bool,
    pub max_batch: u32,
}

/// Hit and miss counts of one cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CacheCounts {
    pub hits: u64,
    pub misses: u64,
}

/// The PolicyStatus message for this snapshot; `caches` are named counters such as
/// (`instructions`, counts) and (`frames`, counts).
pub fn policy_status(
    header: Header,
    info: &ServiceInfo,
    snap: &StatsSnapshot,
    caches: &[(&str, CacheCounts)],
) -> PolicyStatus {
    PolicyStatus {
        header: Some(header),
        service_id: info.service_id.clone(),
        model_id: info.model_id.clone(),
        device: info.device.clone(),
        dtype: info.dtype.clone(),
        trained: info.trained,
        queue_depth: snap.queue_depth as u32,
        max_batch: info.max_batch,
        latency_p50_ms: snap.latency_p50_ms,
        latency_p95_ms: snap.latency_p95_ms,
        requests_served: snap.served,
        errors: snap
            .errors
            .iter()
            .map(|(&k, &v)| Counter {
                name: kind_name(k),
                value: v,
            })
            .chain((snap.worker_restarts > 0).then(|| Counter {
                name: "worker_restarts".into(),
                value: snap.worker_restarts,
            }))
            .collect(),
        caches: caches
            .iter()
            .flat_map(|(name, c)| {
                [
                    Counter {
                        name: format!("{name}_hits"),
                        value: c.hits,
                    },
                    Counter {
                        name: format!("{name}_misses"),
                        value: c.misses,
                    },
                ]
            })
            .collect(),
        uptime_ns: snap.uptime_ns,
        // The service adds its per-robot ledger (`deadline::RobotLedger`).
        robots: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_reach_the_status_message() {
        let s = ServiceStats::new();
        for ms in 1..=20u64 {
            s.record_served(ms * 1_000_000);
        }
        s.record_error(ErrorKind::BadImage);
        s.record_error(ErrorKind::BadImage);
        s.record_error(ErrorKind::Overloaded);
        let snap = s.snapshot(2);
        assert_eq!(snap.served, 20);
        assert_eq!(snap.queue_depth, 2);
        assert_eq!(snap.errors_of(ErrorKind::BadImage), 2);
        assert_eq!(snap.total_errors(), 3);
        assert_eq!(snap.latency_p50_ms, 10.0);
        assert_eq!(snap.latency_p95_ms, 19.0);
        let info = ServiceInfo {
            service_id: "s".into(),
            model_id: "m".into(),
            device: "cpu".into(),
            dtype: "f32".into(),
            trained: false,
            max_batch: 4,
        };
        let msg = policy_status(
            Header::default(),
            &info,
            &snap,
            &[("frames", CacheCounts { hits: 5, misses: 1 })],
        );
        assert!(!msg.trained);
        assert_eq!(msg.requests_served, 20);
        let names: Vec<(&str, u64)> = msg
            .errors
            .iter()
            .map(|c| (c.name.as_str(), c.value))
            .collect();
        assert_eq!(names, [("bad_image", 2), ("overloaded", 1)]);
        assert!(msg.errors.iter().all(|c| c.name != "worker_restarts"));
        assert_eq!(msg.caches[0].name, "frames_hits");
        assert_eq!(msg.caches[0].value, 5);
    }

    #[test]
    fn every_counter_name_comes_from_the_fixed_set() {
        let s = ServiceStats::new();
        for kind in error_kinds() {
            for _ in 0..3 {
                s.record_error(kind);
            }
        }
        s.record_worker_restart();
        let info = ServiceInfo {
            service_id: "s".into(),
            model_id: "m".into(),
            device: "cpu".into(),
            dtype: "f32".into(),
            trained: false,
            max_batch: 1,
        };
        let msg = policy_status(Header::default(), &info, &s.snapshot(0), &[]);
        let mut allowed: Vec<String> = error_kinds().map(kind_name).collect();
        allowed.push("worker_restarts".into());
        let names: Vec<String> = msg.errors.iter().map(|c| c.name.clone()).collect();
        assert_eq!(names, allowed, "one counter per kind, in wire order");
        assert!(msg
            .errors
            .iter()
            .all(|c| c.value == 3 || c.name == "worker_restarts"));
    }
}
