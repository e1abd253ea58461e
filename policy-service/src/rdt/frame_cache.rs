//! Per-frame cache of image-side cross-attention projections, for steady-state serving.
//!
//! The image K/V of block j is `W_j (adaptor(frame) + pos_slot) + b_j`, linear in the adapted
//! frame. So `W_j adaptor(frame)` can be kept per frame (keyed by the caller's [`FrameId`]), and
//! `W_j pos + b_j` once per slot. A request's `t` frame is the next request's `t-1` frame: with
//! this cache only the newest frames of each request are projected.

use std::collections::HashMap;

use candle_core::Tensor;

/// Caller-chosen identity of one camera frame's image tokens. It must change whenever the tokens
/// change (e.g. derived from the encoders' `FrameKey` content hash).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FrameId(pub u64);

/// Hit and miss counters of the cache.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameCacheStats {
    pub hits: u64,
    pub misses: u64,
    pub entries: usize,
}

/// Bounded least-recently-used map `FrameId -> [W_j adaptor(frame)]` over the image blocks j.
#[derive(Debug)]
pub struct FrameKvCache {
    capacity: usize,
    clock: u64,
    entries: HashMap<FrameId, (u64, Vec<Tensor>)>,
    hits: u64,
    misses: u64,
}

impl FrameKvCache {
    /// A cache holding at most `capacity` frames (0 disables caching).
    pub fn new(capacity: usize) -> FrameKvCache {
        FrameKvCache {
            capacity,
            clock: 0,
            entries: HashMap::new(),
            hits: 0,
            misses: 0,
        }
    }

    /// The projections of `id`, marking it recently used.
    pub fn get(&mut self, id: FrameId) -> Option<Vec<Tensor>> {
        self.clock += 1;
        match self.entries.get_mut(&id) {
            Some((used, v)) => {
                *used = self.clock;
                self.hits += 1;
                Some(v.clone())
            }
            None => {
                self.misses += 1;
                None
            }
        }
    }

    /// Stores the projections of `id`, evicting the least recently used frames beyond capacity.
    pub fn insert(&mut self, id: FrameId, per_block: Vec<Tensor>) {
        if self.capacity == 0 {
            return;
        }
        self.clock += 1;
        self.entries.insert(id, (self.clock, per_block));
        while self.entries.len() > self.capacity {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, (used, _))| *used)
                .map(|(k, _)| *k);
            match oldest {
                Some(k) => {
                    self.entries.remove(&k);
                }
                None => break,
            }
        }
    }

    /// Drops every entry.
    pub fn clear(&mut self) {
        self.entries.clear();
    }

    /// Counters since creation.
    pub fn stats(&self) -> FrameCacheStats {
        FrameCacheStats {
            hits: self.hits,
            misses: self.misses,
            entries: self.entries.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn evicts_least_recently_used() {
        let t = || vec![Tensor::zeros(1, candle_core::DType::F32, &Device::Cpu).unwrap()];
        let mut c = FrameKvCache::new(2);
        c.insert(FrameId(1), t());
        c.insert(FrameId(2), t());
        assert!(c.get(FrameId(1)).is_some());
        c.insert(FrameId(3), t());
        assert!(c.get(FrameId(2)).is_none());
        assert!(c.get(FrameId(1)).is_some() && c.get(FrameId(3)).is_some());
        assert_eq!(
            c.stats(),
            FrameCacheStats {
                hits: 3,
                misses: 1,
                entries: 2
            }
        );
        let mut off = FrameKvCache::new(0);
        off.insert(FrameId(1), t());
        assert!(off.get(FrameId(1)).is_none());
    }
}
