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

/// The OS monotonic clock (`std::time::Instant`), ns since the clock was made: for
/// durations inside one process. Binaries construct it and pass it in.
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

/// The system-wide `CLOCK_MONOTONIC`, in ns since boot: the one clock that every process
/// on the machine shares. The robot stamps an observation with it (Python:
/// `time.monotonic_ns()`) and the daemon measures the observation's age with it.
/// `std::time::Instant` reads the same clock but does not expose its value, hence the one
/// libc call. Used by robottt-serve, its tests and benches, and the Rust client.
#[derive(Debug, Clone, Copy, Default)]
pub struct SystemMonotonic;

impl Clock for SystemMonotonic {
    fn now_ns(&self) -> u64 {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on
        // Linux, so the call cannot fail (a failure would leave ts at 0).
        let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
        if rc != 0 {
            return 0;
        }
        let secs = u64::try_from(ts.tv_sec).unwrap_or(0);
        let nanos = u64::try_from(ts.tv_nsec).unwrap_or(0);
        secs.saturating_mul(1_000_000_000).saturating_add(nanos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn system_monotonic_advances_like_instant() {
        let c = SystemMonotonic;
        let t0 = c.now_ns();
        let i0 = std::time::Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let dt = c.now_ns() - t0;
        let di = u64::try_from(i0.elapsed().as_nanos()).unwrap_or(u64::MAX);
        assert!(dt >= 20_000_000, "{dt}");
        assert!(dt.abs_diff(di) < 5_000_000, "{dt} vs {di}");
    }

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(5);
        assert_eq!(c.now_ns(), 5);
        c.advance(10);
        assert_eq!(c.now_ns(), 15);
        c.set(3);
        assert_eq!(c.now_ns(), 3);
    }
}
