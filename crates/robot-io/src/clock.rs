//! The clock is passed in: library code asks a [`Clock`] for the time and never reads
//! the OS clock itself, so logs and replays are deterministic under a [`ManualClock`].

use std::sync::atomic::{AtomicU64, Ordering};

/// A monotonic time source in ns.
pub trait Clock: Send + Sync {
    /// Now, ns since an arbitrary origin; never decreases.
    fn now_ns(&self) -> u64;
}

/// A clock that moves only when told to (tests, replays).
#[derive(Debug, Default)]
pub struct ManualClock {
    now: AtomicU64,
}

impl ManualClock {
    /// A clock at `start_ns`.
    pub fn new(start_ns: u64) -> Self {
        Self {
            now: AtomicU64::new(start_ns),
        }
    }

    /// Moves the clock forward by `dt_ns`.
    pub fn advance(&self, dt_ns: u64) {
        self.now.fetch_add(dt_ns, Ordering::SeqCst);
    }

    /// Sets the time (tests may move it back on purpose).
    pub fn set(&self, now_ns: u64) {
        self.now.store(now_ns, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.now.load(Ordering::SeqCst)
    }
}

/// The OS monotonic clock (`std::time::Instant`), ns since the clock was made. The one
/// place that reads the OS clock: binaries construct it and pass it in.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: std::time::Instant,
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        Self {
            origin: std::time::Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        u64::try_from(self.origin.elapsed().as_nanos()).unwrap_or(u64::MAX)
    }
}
