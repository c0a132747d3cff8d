//! A warm control step allocates nothing: every buffer of the VL encoder, the head, the
//! temporal mixers and the state is reused (issue #8). Counted by a wrapping global
//! allocator over ten steps after three warm-up steps, for `Policy::step_into` and
//! `Policy::observe_context`, every mixer with a fixed-size state, and `hist_frames = 1`.
//! (`kv_attention` allocates when its cache outgrows its capacity, by doubling.) Only
//! the measuring thread's allocations count: the test harness's own thread allocates
//! too (its "running for over 60 seconds" notice on a loaded machine).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use robottt::checkpoint::random_policy;
use robottt::{Frame, MixerKind, Observation, Policy, PolicyConfig, StateAdvance, TensorRef};

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);

thread_local! {
    /// Set by `allocations` on the thread being measured.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn count(size: usize) {
    if COUNTING.with(Cell::get) {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        BYTES.fetch_add(size as u64, Ordering::Relaxed);
    }
}

// SAFETY: forwards to the system allocator unchanged, only counting.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count(l.size());
        // SAFETY: the caller's contract is passed on.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count(n);
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn policy(mixer: MixerKind, hist_frames: usize, state_advance: StateAdvance) -> Policy {
    let cfg = PolicyConfig {
        hist_frames,
        state_advance,
        ..PolicyConfig::preset("tiny", mixer).expect("preset")
    };
    random_policy(&cfg, 3).expect("policy")
}

fn allocations(f: impl FnOnce()) -> (u64, u64) {
    let (a0, b0) = (
        ALLOCS.load(Ordering::Relaxed),
        BYTES.load(Ordering::Relaxed),
    );
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    (
        ALLOCS.load(Ordering::Relaxed) - a0,
        BYTES.load(Ordering::Relaxed) - b0,
    )
}

#[test]
fn a_warm_step_allocates_nothing() {
    let cases = [
        (MixerKind::TttMlp, 0, StateAdvance::Last),
        (MixerKind::TttMlp, 0, StateAdvance::First),
        (MixerKind::TttLinear, 0, StateAdvance::Last),
        (MixerKind::Gdn, 0, StateAdvance::Last),
        (MixerKind::None, 0, StateAdvance::Last),
        (MixerKind::None, 1, StateAdvance::Last),
    ];
    for (mixer, hist, advance) in cases {
        let mut p = policy(mixer, hist, advance);
        let cfg = p.config().clone();
        let frames: Vec<Vec<u8>> = (0..3)
            .map(|f| vec![40 * f as u8; cfg.frame_len()])
            .collect();
        let shape = [cfg.n_cams, cfg.image_size, cfg.image_size, 3];
        let state = vec![0.1f32; cfg.state_dim];
        let mut out = vec![0.0f32; cfg.horizon * cfg.action_dim];
        let mut run = |p: &mut Policy, t: usize| {
            let obs = Observation {
                images: TensorRef::new(&frames[t % 3], &shape),
                state: TensorRef::vector(&state),
                instruction: "pick up the cube",
                is_first: t == 0,
                noise: None,
            };
            p.step_into(&obs, &mut out).expect("step");
        };
        for t in 0..3 {
            run(&mut p, t);
        }
        let (n, bytes) = allocations(|| {
            for t in 3..13 {
                run(&mut p, t);
            }
        });
        assert_eq!(
            (n, bytes),
            (0, 0),
            "{mixer} (hist {hist}, state_advance {advance:?}): allocations, bytes in 10 steps"
        );
        let ctx = |p: &mut Policy, t: usize| {
            let f = Frame {
                images: TensorRef::new(&frames[t % 3], &shape),
                instruction: "pick up the cube",
                is_first: false,
            };
            p.observe_context(&f).expect("context step");
        };
        ctx(&mut p, 0);
        let (n, _) = allocations(|| {
            for t in 1..6 {
                ctx(&mut p, t);
            }
        });
        assert_eq!(n, 0, "{mixer}: allocations in 5 context-only steps");
        // A reset (is_first) reuses the buffers too.
        let (n, _) = allocations(|| run(&mut p, 0));
        assert_eq!(n, 0, "{mixer}: allocations in an is_first step");
    }
}
