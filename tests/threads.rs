//! Products split across two threads (`Policy::set_threads`) give the same chunks, bit for
//! bit, as one thread, on both paths of the products (faer's and the hand-written kernels':
//! both split by output columns, never along k), and a warm two-thread step spawns no
//! thread and allocates nothing on any thread. Its own test binary: the thread count, the
//! product path and the allocation count are process-wide.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use robottt::checkpoint::random_policy;
use robottt::{MixerKind, Observation, Policy, PolicyConfig, TensorRef};
use ttt_core::kernels;

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator unchanged, only counting.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: the caller's contract is passed on.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The observation and chunk buffers of [`run`], made before any allocation is counted.
struct Feed {
    img: Vec<u8>,
    q: Vec<f32>,
    chunk: Vec<f32>,
}

impl Feed {
    fn new(cfg: &PolicyConfig) -> Self {
        Self {
            img: vec![0u8; cfg.frame_len()],
            q: vec![0.0f32; cfg.state_dim],
            chunk: vec![0.0f32; cfg.horizon * cfg.action_dim],
        }
    }
}

/// Steps `p` through `steps` observations from `t0` on, collecting the chunks into `out`
/// while it has room (without growing it).
fn run(
    p: &mut Policy,
    cfg: &PolicyConfig,
    feed: &mut Feed,
    t0: usize,
    steps: usize,
    out: &mut Vec<f32>,
) {
    let shape = [cfg.n_cams, cfg.image_size, cfg.image_size, 3];
    for t in t0..t0 + steps {
        for (i, v) in feed.img.iter_mut().enumerate() {
            *v = ((i * 7 + t * 31) % 251) as u8;
        }
        for (i, v) in feed.q.iter_mut().enumerate() {
            *v = (i + t) as f32 * 0.1;
        }
        let o = Observation {
            images: TensorRef::new(&feed.img, &shape),
            state: TensorRef::vector(&feed.q),
            instruction: "pick",
            is_first: t == 0,
            noise: None,
        };
        p.step_into(&o, &mut feed.chunk).expect("step");
        if out.capacity() - out.len() >= feed.chunk.len() {
            out.extend_from_slice(&feed.chunk);
        }
    }
}

#[test]
fn two_threads_step_as_one_thread_does() {
    // `small`: its VL encoder's products are above the size that is split at all.
    let cfg = PolicyConfig {
        gate_init: 0.5,
        ..PolicyConfig::preset("small", MixerKind::TttMlp).expect("preset")
    };
    let base = random_policy(&cfg, 5).expect("policy");
    let chunks = |p: &mut Policy| {
        let mut out = Vec::with_capacity(4 * cfg.horizon * cfg.action_dim);
        run(p, &cfg, &mut Feed::new(&cfg), 0, 4, &mut out);
        out
    };
    let mut paths = vec![true];
    if kernels::isa() != kernels::Isa::Scalar {
        paths.push(false);
    }
    for faer in paths {
        kernels::use_faer_products(faer);
        let path = if faer { "faer" } else { "kernels" };
        // The count is process-wide: set just before each policy's steps.
        let mut one = base.clone();
        one.set_threads(1).expect("threads");
        let want = chunks(&mut one);
        let mut two = base.clone();
        two.set_threads(2).expect("threads");
        assert_eq!(two.threads(), 2);
        assert_eq!(
            want,
            chunks(&mut two),
            "{path}: two threads changed the chunks"
        );

        // Warm (the pool started, the buffers grown), then count every thread's allocations.
        let (mut feed, mut none) = (Feed::new(&cfg), Vec::new());
        run(&mut two, &cfg, &mut feed, 4, 3, &mut none);
        ALLOCS.store(0, Ordering::Relaxed);
        COUNTING.store(true, Ordering::Relaxed);
        run(&mut two, &cfg, &mut feed, 7, 10, &mut none);
        COUNTING.store(false, Ordering::Relaxed);
        let n = ALLOCS.load(Ordering::Relaxed);
        assert_eq!(
            n, 0,
            "{path}: ten warm two-thread steps allocated {n} times"
        );
    }
    kernels::use_faer_products(kernels::isa() != kernels::Isa::Avx512);
    let mut p = base.clone();
    assert!(p.set_threads(0).is_err());
    assert!(p.set_threads(1025).is_err());
}
