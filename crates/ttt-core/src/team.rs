//! The helper threads that share a split product (kernels::set_threads): started once,
//! parked between products, handed each product's blocks without allocating.
//!
//! Why not rayon's pool: a `join` from outside the pool goes through its global injector,
//! which allocates a block every 63 jobs, and faer's parallel products allocate on every
//! call; a control step must allocate nothing (tests/threads.rs counts every thread). This
//! is the one pattern the step needs, a fork of `parts` blocks and a join, on std's futex
//! `Mutex`/`Condvar`, with a short spin before parking so that a helper picks a product up
//! in well under a microsecond while the step is running.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, OnceLock};

/// Spins of a waiting thread before it parks (about 20–60 µs on the machines of
/// docs/benchmarks.md): longer than the gap between two products of a step.
const SPINS: u32 = 1 << 14;

/// A block job: `f(part)` for `part` in `0..parts`.
type Job = dyn Fn(usize) + Sync;

/// The erased borrow of the running product's job.
#[derive(Clone, Copy)]
struct JobRef(*const Job);

// SAFETY: the pointer is only dereferenced while `fork` keeps the borrow alive (it returns
// only after every block has finished), and the job is `Sync`.
unsafe impl Send for JobRef {}

/// The product being run: which job, and how many blocks.
struct Round {
    job: Option<JobRef>,
    parts: usize,
}

struct Team {
    /// Generation of the current product (helpers wait for it to change).
    generation: AtomicU64,
    /// The claim word: the product's generation (high 32 bits) and its next block (low
    /// 32), so that a helper still holding an old product's job can never claim a block
    /// of the next one.
    claim: AtomicU64,
    /// Blocks of the current product not finished yet.
    left: AtomicUsize,
    /// A block panicked (the panic is resumed on the calling thread).
    panicked: AtomicBool,
    /// One product at a time; a second caller meanwhile runs its blocks alone.
    busy: AtomicBool,
    round: Mutex<Round>,
    /// Helpers park here for a new generation; the caller for `left == 0`.
    wake: Condvar,
    done: Condvar,
    /// Helpers started so far (only grows).
    helpers: Mutex<usize>,
}

fn team() -> &'static Team {
    static TEAM: OnceLock<Team> = OnceLock::new();
    TEAM.get_or_init(|| Team {
        generation: AtomicU64::new(0),
        claim: AtomicU64::new(0),
        left: AtomicUsize::new(0),
        panicked: AtomicBool::new(false),
        busy: AtomicBool::new(false),
        round: Mutex::new(Round {
            job: None,
            parts: 0,
        }),
        wake: Condvar::new(),
        done: Condvar::new(),
        helpers: Mutex::new(0),
    })
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A poisoned lock only means a block panicked; the state it guards stays consistent.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Starts helper threads until there are `n` (never stops any). Called by
/// `kernels::set_threads`, so that a step spawns nothing.
pub(crate) fn ensure_helpers(n: usize) {
    let t = team();
    let mut started = lock(&t.helpers);
    while *started < n {
        let seen = t.generation.load(Ordering::Acquire);
        let spawned = std::thread::Builder::new()
            .name(format!("robottt-gemm-{}", *started + 1))
            .spawn(move || helper(team(), seen));
        if spawned.is_err() {
            break; // no more threads: the products run on fewer (fork claims any block)
        }
        *started += 1;
    }
}

/// Runs `f(part)` for every `part` in `0..parts`, on the calling thread and the helpers,
/// and returns when all have finished. Which thread runs a block does not change what it
/// computes. Allocates nothing.
pub(crate) fn fork(parts: usize, f: &(dyn Fn(usize) + Sync)) {
    let t = team();
    if parts <= 1 || t.busy.swap(true, Ordering::Acquire) {
        (0..parts).for_each(f);
        return;
    }
    // SAFETY: the borrow is erased only until this function returns, which is after every
    // block is done (`left == 0`) and the job is taken back out of the round.
    let job = JobRef(unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static Job>(f) });
    t.left.store(parts, Ordering::Relaxed);
    let generation = {
        let mut r = lock(&t.round);
        r.job = Some(job);
        r.parts = parts;
        let g = t.generation.load(Ordering::Relaxed) + 1;
        t.claim.store(g << 32, Ordering::Release);
        t.generation.store(g, Ordering::Release);
        g
    };
    t.wake.notify_all();
    run_blocks(t, job, parts, generation);
    let mut spins = 0;
    while t.left.load(Ordering::Acquire) != 0 && spins < SPINS {
        std::hint::spin_loop();
        spins += 1;
    }
    let mut r = lock(&t.round);
    while t.left.load(Ordering::Acquire) != 0 {
        r = t.done.wait(r).unwrap_or_else(|e| e.into_inner());
    }
    r.job = None;
    drop(r);
    t.busy.store(false, Ordering::Release);
    if t.panicked.swap(false, Ordering::AcqRel) {
        panic!("a block of a split product panicked (its message is above)");
    }
}

/// Claims and runs blocks of product `generation` until none is left (or another
/// product has begun: then this one is done).
fn run_blocks(t: &Team, job: JobRef, parts: usize, generation: u64) {
    let mut word = t.claim.load(Ordering::Acquire);
    loop {
        let part = (word & 0xffff_ffff) as usize;
        if word >> 32 != generation & 0xffff_ffff || part >= parts {
            return;
        }
        if let Err(now) =
            t.claim
                .compare_exchange_weak(word, word + 1, Ordering::AcqRel, Ordering::Acquire)
        {
            word = now;
            continue;
        }
        word += 1;
        // SAFETY: `fork` keeps the job alive until every block is done.
        let f = unsafe { &*job.0 };
        if catch_unwind(AssertUnwindSafe(|| f(part))).is_err() {
            t.panicked.store(true, Ordering::Release);
        }
        if t.left.fetch_sub(1, Ordering::AcqRel) == 1 {
            // The caller may be parked: take the lock so the wake-up cannot be lost.
            drop(lock(&t.round));
            t.done.notify_one();
        }
    }
}

/// A helper thread: waits for a product's generation, then claims its blocks.
fn helper(t: &'static Team, mut seen: u64) {
    loop {
        let mut spins = 0;
        while t.generation.load(Ordering::Acquire) == seen && spins < SPINS {
            std::hint::spin_loop();
            spins += 1;
        }
        let mut r = lock(&t.round);
        while t.generation.load(Ordering::Acquire) == seen {
            r = t.wake.wait(r).unwrap_or_else(|e| e.into_inner());
        }
        seen = t.generation.load(Ordering::Acquire);
        let (job, parts) = (r.job, r.parts);
        drop(r);
        if let Some(job) = job {
            run_blocks(t, job, parts, seen);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    fn every_block_runs_once_per_product() {
        ensure_helpers(2);
        for parts in [1, 2, 3, 7] {
            for _ in 0..200 {
                let hits: Vec<AtomicU32> = (0..parts).map(|_| AtomicU32::new(0)).collect();
                fork(parts, &|p| {
                    hits[p].fetch_add(1, Ordering::Relaxed);
                });
                assert!(
                    hits.iter().all(|h| h.load(Ordering::Relaxed) == 1),
                    "{parts}"
                );
            }
        }
    }

    #[test]
    fn concurrent_callers_each_get_all_their_blocks() {
        ensure_helpers(1);
        std::thread::scope(|s| {
            for _ in 0..3 {
                s.spawn(|| {
                    for _ in 0..300 {
                        let sum = AtomicUsize::new(0);
                        fork(4, &|p| {
                            sum.fetch_add(p + 1, Ordering::Relaxed);
                        });
                        assert_eq!(sum.load(Ordering::Relaxed), 10);
                    }
                });
            }
        });
    }

    #[test]
    fn a_panicking_block_panics_the_caller_and_the_team_survives() {
        ensure_helpers(1);
        let r = catch_unwind(|| fork(2, &|p| assert!(p != 1, "block 1 fails")));
        assert!(r.is_err());
        let sum = AtomicUsize::new(0);
        fork(2, &|p| {
            sum.fetch_add(p + 1, Ordering::Relaxed);
        });
        assert_eq!(sum.load(Ordering::Relaxed), 3);
    }
}
