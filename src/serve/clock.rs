//! The system-wide monotonic clock (`CLOCK_MONOTONIC`), shared by every process on the
//! machine: the robot stamps an observation with it (Python: `time.monotonic_ns()`) and
//! the daemon measures its age with it. `std::time::Instant` reads the same clock but
//! does not expose its value, hence the one libc call.

use robot_io::clock::Clock;

/// `CLOCK_MONOTONIC` in ns.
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
    fn advances_like_instant() {
        let c = SystemMonotonic;
        let t0 = c.now_ns();
        let i0 = std::time::Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let dt = c.now_ns() - t0;
        let di = i0.elapsed().as_nanos() as u64;
        assert!(dt >= 20_000_000, "{dt}");
        assert!(dt.abs_diff(di) < 5_000_000, "{dt} vs {di}");
    }
}
