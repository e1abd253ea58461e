//! A small bounded cache with least-recently-used eviction and hit/miss counters, shared by the
//! instruction-embedding cache (keyed by text) and the image-feature cache (keyed by frame).
//!
//! Capacities are tens to a few thousand entries and values are reference-counted tensors, so
//! eviction scans for the oldest entry instead of keeping a linked list. A cache whose values a
//! client sizes (instruction embeddings: one row per token) is bounded in bytes as well.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Counters of a cache, for the service's status reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Lookups that found their entry.
    pub hits: u64,
    /// Lookups that did not.
    pub misses: u64,
    /// Entries dropped to make room.
    pub evictions: u64,
    /// Entries held now.
    pub len: usize,
    /// Most entries held at once.
    pub capacity: usize,
    /// Bytes held now, as the cache's weigher counts them (0 for a cache bounded by count only).
    pub bytes: usize,
}

struct Inner<K, V> {
    /// Value, last use, weight in bytes.
    map: HashMap<K, (V, u64, usize)>,
    clock: u64,
    bytes: usize,
}

/// A thread-safe LRU cache bounded by entry count and, with [`LruCache::with_max_bytes`], by
/// bytes; `capacity == 0` disables storing (every lookup is a miss).
pub struct LruCache<K, V> {
    inner: Mutex<Inner<K, V>>,
    capacity: usize,
    max_bytes: usize,
    weigh: fn(&K, &V) -> usize,
    hits: AtomicU64,
    misses: AtomicU64,
    evictions: AtomicU64,
}

impl<K: Hash + Eq + Clone, V: Clone> LruCache<K, V> {
    /// An empty cache holding at most `capacity` entries (for values of one size, where the
    /// count bounds the bytes).
    pub fn new(capacity: usize) -> Self {
        Self::with_max_bytes(capacity, usize::MAX, |_, _| 0)
    }

    /// An empty cache holding at most `capacity` entries weighing at most `max_bytes` together,
    /// `weigh` giving each entry's bytes: for values whose size a client chooses (an instruction's
    /// embedding grows with its length), where a count alone bounds nothing.
    pub fn with_max_bytes(capacity: usize, max_bytes: usize, weigh: fn(&K, &V) -> usize) -> Self {
        Self {
            inner: Mutex::new(Inner {
                map: HashMap::new(),
                clock: 0,
                bytes: 0,
            }),
            capacity,
            max_bytes,
            weigh,
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
            evictions: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner<K, V>> {
        // A panic while holding the lock cannot leave the map inconsistent (each operation is a
        // single insert/remove), so a poisoned lock is still usable.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Looks `key` up, counting a hit or a miss and refreshing the entry's age on a hit.
    pub fn get(&self, key: &K) -> Option<V> {
        let mut inner = self.lock();
        inner.clock += 1;
        let now = inner.clock;
        match inner.map.get_mut(key) {
            Some((v, used, _)) => {
                *used = now;
                self.hits.fetch_add(1, Ordering::Relaxed);
                Some(v.clone())
            }
            None => {
                self.misses.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    /// Whether `key` is held, without counting or refreshing it.
    pub fn contains(&self, key: &K) -> bool {
        self.lock().map.contains_key(key)
    }

    /// Stores `value`, evicting least recently used entries until both bounds hold. A value
    /// heavier than `max_bytes` on its own is not stored.
    pub fn insert(&self, key: K, value: V) {
        let weight = (self.weigh)(&key, &value);
        if self.capacity == 0 || weight > self.max_bytes {
            return;
        }
        let mut inner = self.lock();
        inner.clock += 1;
        let now = inner.clock;
        if let Some((_, _, old)) = inner.map.remove(&key) {
            inner.bytes -= old;
        }
        while !inner.map.is_empty()
            && (inner.map.len() >= self.capacity || inner.bytes + weight > self.max_bytes)
        {
            let oldest = inner
                .map
                .iter()
                .min_by_key(|(_, (_, used, _))| *used)
                .map(|(k, _)| k.clone());
            let Some((_, _, w)) = oldest.and_then(|k| inner.map.remove(&k)) else {
                break;
            };
            inner.bytes -= w;
            self.evictions.fetch_add(1, Ordering::Relaxed);
        }
        inner.bytes += weight;
        inner.map.insert(key, (value, now, weight));
    }

    /// Drops every entry (counters are kept).
    pub fn clear(&self) {
        let mut inner = self.lock();
        inner.map.clear();
        inner.bytes = 0;
    }

    /// The counters and fill level.
    pub fn stats(&self) -> CacheStats {
        let inner = self.lock();
        CacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
            evictions: self.evictions.load(Ordering::Relaxed),
            len: inner.map.len(),
            capacity: self.capacity,
            bytes: inner.bytes,
        }
    }
}
