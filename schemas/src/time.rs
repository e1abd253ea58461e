//! Wall-clock timestamps as carried on the wire.

use std::time::{SystemTime, UNIX_EPOCH};

/// Nanoseconds since the UNIX epoch on this host's clock.
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
