//! An opt-in account of the time a step spends in its matrix products, for finding what
//! bounds the step (docs/benchmarks.md, "What stays on one thread"): off by default, one
//! relaxed load per product then; on, one clock read at each end of a product.
//!
//! Products are counted at the three entries every product of a step goes through
//! ([`crate::tensor::gemm`], [`crate::tensor::gemm_from`],
//! [`crate::kernels::PackedMatrix::matmul_into`]) and sorted by whether
//! [`crate::kernels::set_threads`] would split them (at least
//! [`crate::kernels::PAR_MIN_MACS`] multiply-adds and two column blocks) or keep them on
//! the calling thread. The time is the calling thread's wall time, so with two threads a
//! split product counts until its last block is done. Counting is per thread: the products
//! a thread calls (a step's, on the thread that steps), whatever other threads do.

use std::cell::Cell;
use std::time::Instant;

thread_local! {
    static ON: Cell<bool> = const { Cell::new(false) };
    /// Products kept on one thread (index 0) and products a thread team splits (1).
    static COUNTS: Cell<[Products; 2]> = const { Cell::new([Products::ZERO; 2]) };
}

/// One class of products in a [`Ledger`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Products {
    /// How many products.
    pub calls: u64,
    /// Their summed wall time on the calling thread, ns.
    pub nanos: u64,
    /// Their summed multiply-adds (m·k·n; one is 2 FLOP).
    pub macs: u64,
}

impl Products {
    const ZERO: Self = Self {
        calls: 0,
        nanos: 0,
        macs: 0,
    };

    /// Their time, ms.
    pub fn ms(&self) -> f64 {
        self.nanos as f64 * 1e-6
    }

    /// Their rate, GFLOP/s (0 when no time was counted).
    pub fn gflops(&self) -> f64 {
        if self.nanos == 0 {
            0.0
        } else {
            2.0 * self.macs as f64 / self.nanos as f64
        }
    }
}

/// What [`take`] returns: the products since the last take.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Ledger {
    /// Products under the split threshold: always on the calling thread.
    pub single: Products,
    /// Products that [`crate::kernels::set_threads`] splits when it has more than one thread.
    pub split: Products,
}

/// Starts (`true`) or stops counting the products this thread calls.
pub fn count(on: bool) {
    ON.set(on);
}

/// This thread's counts since its last call, and resets them.
pub fn take() -> Ledger {
    let [single, split] = COUNTS.replace([Products::ZERO; 2]);
    Ledger { single, split }
}

/// One product being counted: made at its start, counted when dropped.
pub(crate) struct Entry {
    start: Option<(Instant, u64, usize)>,
}

impl Entry {
    /// An `m × k × n` product starting now (nothing kept while counting is off).
    #[inline]
    pub(crate) fn new(m: usize, k: usize, n: usize) -> Self {
        if !ON.get() {
            return Self { start: None };
        }
        let macs = m.saturating_mul(k).saturating_mul(n);
        let class = usize::from(crate::kernels::splittable(m, k, n));
        Self {
            start: Some((Instant::now(), macs as u64, class)),
        }
    }
}

impl Drop for Entry {
    fn drop(&mut self) {
        if let Some((t0, macs, class)) = self.start {
            let ns = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
            let mut counts = COUNTS.get();
            let c = &mut counts[class];
            c.calls += 1;
            c.nanos = c.nanos.saturating_add(ns);
            c.macs = c.macs.saturating_add(macs);
            COUNTS.set(counts);
        }
    }
}

/// Best GFLOP/s of a 512³ f32 product on one thread, by faer and by the packed kernel
/// ([`crate::kernels::PackedMatrix`]), 40 tries each: this machine's GEMM peak as the
/// engine can reach it, the figure a step's FLOP/s are read against. Measured on the
/// calling thread whatever [`crate::kernels::set_threads`] says (restored after).
pub fn gemm_peak() -> (f64, f64) {
    use crate::tensor::Matrix;
    use faer::{Accum, Par};
    use std::hint::black_box;
    let threads = crate::kernels::threads();
    crate::kernels::set_threads(1);
    let n = 512;
    let a = Matrix::<f32>::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.01);
    let b = Matrix::<f32>::from_fn(n, n, |i, j| ((i * 5 + j) % 11) as f32 * 0.01);
    let packed = crate::kernels::PackedMatrix::pack(n, n, b.data());
    let mut c = Matrix::<f32>::zeros(n, n);
    let flops = 2.0 * (n * n * n) as f64;
    let best = |f: &mut dyn FnMut()| {
        let mut best = f64::INFINITY;
        for _ in 0..40 {
            let t = Instant::now();
            f();
            best = best.min(t.elapsed().as_secs_f64());
        }
        flops / best / 1e9
    };
    let faer_gf = best(&mut || {
        faer::linalg::matmul::matmul(
            c.as_mut(),
            Accum::Replace,
            a.as_ref(),
            b.as_ref(),
            1.0,
            Par::Seq,
        );
        black_box(&c);
    });
    let kernel_gf = best(&mut || {
        packed.matmul_into(c.as_mut(), a.as_ref(), 1.0, false);
        black_box(&c);
    });
    crate::kernels::set_threads(threads);
    (faer_gf, kernel_gf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::{Matrix, gemm};
    use faer::Accum;

    #[test]
    fn counts_products_by_class_only_while_on() {
        let small = (Matrix::<f32>::zeros(4, 8), Matrix::<f32>::zeros(8, 16));
        let big = (Matrix::<f32>::zeros(64, 128), Matrix::<f32>::zeros(128, 64));
        let run = |a: &Matrix<f32>, b: &Matrix<f32>| {
            let mut c = Matrix::<f32>::zeros(a.rows(), b.cols());
            gemm(c.as_mut(), Accum::Replace, a.as_ref(), b.as_ref(), 1.0);
        };
        take();
        run(&small.0, &small.1);
        assert_eq!(take(), Ledger::default(), "counted while off");
        count(true);
        run(&small.0, &small.1);
        run(&big.0, &big.1);
        run(&big.0, &big.1);
        count(false);
        run(&big.0, &big.1);
        let l = take();
        assert_eq!((l.single.calls, l.single.macs), (1, 4 * 8 * 16));
        assert_eq!((l.split.calls, l.split.macs), (2, 2 * 64 * 128 * 64));
        assert!(l.split.nanos > 0 && l.split.gflops() > 0.0);
        assert_eq!(take(), Ledger::default(), "take resets");
    }
}
