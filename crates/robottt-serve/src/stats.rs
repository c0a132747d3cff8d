//! Counters of the daemon and the latency window behind the stats line and the `stats`
//! control command.

use robot_io::payload::Reason;

/// Latencies kept for the percentiles (the most recent ones).
pub const LATENCY_WINDOW: usize = 4096;

/// Number of reason codes (`Reason::from_code` knows 0..REASONS).
pub const REASONS: usize = Reason::ALL.len();

/// A ring of the last [`LATENCY_WINDOW`] latencies, ns.
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    values: Vec<u64>,
    next: usize,
    scratch: Vec<u64>,
}

impl Default for LatencyWindow {
    fn default() -> Self {
        Self {
            values: Vec::with_capacity(LATENCY_WINDOW),
            next: 0,
            scratch: Vec::with_capacity(LATENCY_WINDOW),
        }
    }
}

impl LatencyWindow {
    /// Adds one latency.
    pub fn push(&mut self, ns: u64) {
        if self.values.len() < LATENCY_WINDOW {
            self.values.push(ns);
        } else {
            self.values[self.next] = ns;
        }
        self.next = (self.next + 1) % LATENCY_WINDOW;
    }

    /// Latencies in the window.
    #[cfg(test)]
    fn len(&self) -> usize {
        self.values.len()
    }

    /// The `q`-quantiles (nearest rank, q in [0, 1]) of the window; `None` when empty.
    pub fn quantiles<const N: usize>(&mut self, qs: [f64; N]) -> Option<[u64; N]> {
        if self.values.is_empty() {
            return None;
        }
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.values);
        self.scratch.sort_unstable();
        let n = self.scratch.len();
        let mut out = [0u64; N];
        for (o, q) in out.iter_mut().zip(qs) {
            let rank = (q.clamp(0.0, 1.0) * n as f64).ceil() as usize;
            *o = self.scratch[rank.clamp(1, n) - 1];
        }
        Some(out)
    }
}

/// Everything the daemon counts.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    /// Observations received (answered).
    pub observations: u64,
    /// Action chunks from the policy.
    pub steps: u64,
    /// Context-only observations fed to the policy.
    pub context_steps: u64,
    /// Hold answers, by reason code.
    pub holds_by_reason: [u64; REASONS],
    /// Steps whose chunk the guard changed.
    pub clamped_steps: u64,
    /// Values the guard changed.
    pub clamped_values: u64,
    /// Largest change the guard made, rad (or gripper units).
    pub max_clamp: f64,
    /// Actions that could not be published.
    pub publish_errors: u64,
    /// Latency of the last answer, ns.
    pub last_latency_ns: u64,
    /// Largest latency, ns.
    pub max_latency_ns: u64,
    /// Policy step latencies.
    pub latency: LatencyWindow,
}

impl Counters {
    /// Hold answers in total.
    pub fn holds(&self) -> u64 {
        self.holds_by_reason.iter().sum()
    }

    /// Counts a hold.
    pub fn hold(&mut self, reason: Reason) {
        if let Some(c) = self.holds_by_reason.get_mut(reason.code() as usize) {
            *c += 1;
        }
    }

    /// Records the latency of an answer; `policy` adds it to the percentile window.
    pub fn latency(&mut self, ns: u64, policy: bool) {
        self.last_latency_ns = ns;
        self.max_latency_ns = self.max_latency_ns.max(ns);
        if policy {
            self.latency.push(ns);
        }
    }

    /// `reason=count` for every reason with holds, e.g. `stale=2 non_finite_state=1`.
    pub fn holds_breakdown(&self) -> String {
        let mut parts = Vec::new();
        for (code, n) in self.holds_by_reason.iter().enumerate() {
            if *n > 0 {
                let name = Reason::from_code(code as u32).map_or("unknown", Reason::name);
                parts.push(format!("{name}={n}"));
            }
        }
        parts.join(",")
    }
}

/// `1.23ms` / `45.6us` style.
pub fn fmt_ns(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.2}ms", ns as f64 / 1e6)
    } else {
        format!("{:.1}us", ns as f64 / 1e3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_are_nearest_rank_over_the_window() {
        let mut w = LatencyWindow::default();
        assert_eq!(w.quantiles([0.5]), None);
        for v in 1..=100 {
            w.push(v);
        }
        assert_eq!(w.quantiles([0.5, 0.99, 1.0, 0.0]), Some([50, 99, 100, 1]));
        // The window keeps only the latest LATENCY_WINDOW values.
        for _ in 0..LATENCY_WINDOW {
            w.push(7);
        }
        assert_eq!(w.len(), LATENCY_WINDOW);
        assert_eq!(w.quantiles([0.99]), Some([7]));
    }

    #[test]
    fn holds_are_counted_by_reason() {
        let mut c = Counters::default();
        c.hold(Reason::Stale);
        c.hold(Reason::Stale);
        c.hold(Reason::NonFiniteState);
        assert_eq!(c.holds(), 3);
        assert_eq!(c.holds_breakdown(), "stale=2,non_finite_state=1");
        for code in 0..REASONS as u32 {
            assert!(Reason::from_code(code).is_some());
        }
        assert!(Reason::from_code(REASONS as u32).is_none());
    }
}
