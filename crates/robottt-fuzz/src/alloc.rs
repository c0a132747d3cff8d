//! The bounded allocator and the last-resort reports: what a case may allocate, and what
//! is written when a case breaks a bound that cannot be recovered from in-process.
//!
//! [`BoundedAlloc`] wraps the system allocator (install it with `#[global_allocator]` in
//! a binary or test). While a case runs (armed), one request over
//! [`Bounds::single`] or live growth over [`Bounds::live`] means an allocation sized
//! from an unchecked length: a global allocator must not unwind, so it writes the case
//! (target, seed, index, bytes) to the campaign's report file and aborts. The watchdog
//! uses the same path for a case over its time limit (a true hang cannot be interrupted).
//! `ROBOTTT_FUZZ_BACKTRACE=1` adds the backtrace of the allocation or of the watchdog.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::mem::ManuallyDrop;
use std::os::fd::FromRawFd;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicPtr, AtomicU64, AtomicUsize, Ordering};

/// One MiB.
pub const MIB: usize = 1 << 20;

/// What one case may allocate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bounds {
    /// Largest single request, bytes.
    pub single: usize,
    /// Largest growth of the live total over the case's start, bytes.
    pub live: usize,
}

impl Default for Bounds {
    /// 288 MiB: the episode log's record limit (256 MiB, robot-io `limits::MAX_RECORD`)
    /// is a checked length and must fit, with room for its copy's neighbours.
    fn default() -> Self {
        Self {
            single: 288 * MIB,
            live: 576 * MIB,
        }
    }
}

static INSTALLED: AtomicBool = AtomicBool::new(false);
static ARMED: AtomicBool = AtomicBool::new(false);
static LIVE: AtomicUsize = AtomicUsize::new(0);
static BASE: AtomicUsize = AtomicUsize::new(0);
static SINGLE_BOUND: AtomicUsize = AtomicUsize::new(usize::MAX);
static LIVE_BOUND: AtomicUsize = AtomicUsize::new(usize::MAX);
static MAX_SINGLE: AtomicUsize = AtomicUsize::new(0);
static MAX_GROWTH: AtomicUsize = AtomicUsize::new(0);

// The case in flight, for the last-resort report (read without allocating).
static CASE_PTR: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static CASE_LEN: AtomicUsize = AtomicUsize::new(0);
static CASE_INDEX: AtomicU64 = AtomicU64::new(0);
static CASE_SEED: AtomicU64 = AtomicU64::new(0);
static TARGET_PTR: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static TARGET_LEN: AtomicUsize = AtomicUsize::new(0);
static REPORT_FD: AtomicI32 = AtomicI32::new(-1);

/// The system allocator with per-case bounds (see the module docs).
#[derive(Debug, Default, Clone, Copy)]
pub struct BoundedAlloc;

impl BoundedAlloc {
    fn check(size: usize) {
        if !ARMED.load(Ordering::Relaxed) {
            return;
        }
        if size > SINGLE_BOUND.load(Ordering::Relaxed) {
            emergency(b"over-bound allocation: one request of ", size as u64);
        }
        let growth =
            (LIVE.load(Ordering::Relaxed) + size).saturating_sub(BASE.load(Ordering::Relaxed));
        if growth > LIVE_BOUND.load(Ordering::Relaxed) {
            emergency(b"over-bound allocation: live growth of ", growth as u64);
        }
        MAX_SINGLE.fetch_max(size, Ordering::Relaxed);
        MAX_GROWTH.fetch_max(growth, Ordering::Relaxed);
    }
}

// SAFETY: every call is forwarded to `System` with the caller's layout and pointer; the
// bookkeeping is atomics only and never allocates.
unsafe impl GlobalAlloc for BoundedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        INSTALLED.store(true, Ordering::Relaxed);
        Self::check(layout.size());
        // SAFETY: forwarded as is.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        Self::check(layout.size());
        // SAFETY: forwarded as is.
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded as is.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // Both buffers may be live during the move: count the new one whole.
        Self::check(new_size);
        // SAFETY: forwarded as is.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_add(new_size, Ordering::Relaxed);
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }
}

/// Whether [`BoundedAlloc`] is the global allocator of this process (bounds enforced).
pub fn installed() -> bool {
    // One allocation makes it known.
    drop(std::hint::black_box(Box::new(0u8)));
    INSTALLED.load(Ordering::Relaxed)
}

/// Sets the bounds of the following cases.
pub fn set_bounds(b: Bounds) {
    SINGLE_BOUND.store(b.single, Ordering::Relaxed);
    LIVE_BOUND.store(b.live, Ordering::Relaxed);
}

/// Names the campaign for the last-resort report; `report_fd` is an open file it writes
/// to (or -1 for stderr only). The fd must stay open until [`end_campaign`].
pub fn begin_campaign(target: &'static str, seed: u64, report_fd: i32) {
    TARGET_PTR.store(target.as_ptr().cast_mut(), Ordering::Relaxed);
    TARGET_LEN.store(target.len(), Ordering::Relaxed);
    CASE_SEED.store(seed, Ordering::Relaxed);
    REPORT_FD.store(report_fd, Ordering::Relaxed);
    MAX_SINGLE.store(0, Ordering::Relaxed);
    MAX_GROWTH.store(0, Ordering::Relaxed);
}

/// Forgets the campaign (the report fd may be closed after this).
pub fn end_campaign() {
    ARMED.store(false, Ordering::SeqCst);
    REPORT_FD.store(-1, Ordering::SeqCst);
    CASE_PTR.store(std::ptr::null_mut(), Ordering::SeqCst);
    CASE_LEN.store(0, Ordering::SeqCst);
}

/// Arms the bounds for case `index` whose input is `input` (kept alive by the caller
/// until [`disarm`]).
pub fn arm(index: u64, input: &[u8]) {
    CASE_PTR.store(input.as_ptr().cast_mut(), Ordering::Relaxed);
    CASE_LEN.store(input.len(), Ordering::Relaxed);
    CASE_INDEX.store(index, Ordering::Relaxed);
    BASE.store(LIVE.load(Ordering::Relaxed), Ordering::Relaxed);
    ARMED.store(true, Ordering::SeqCst);
}

/// Disarms the bounds (between cases).
pub fn disarm() {
    ARMED.store(false, Ordering::SeqCst);
}

/// Largest single request and largest live growth of a case since [`begin_campaign`].
pub fn peaks() -> (usize, usize) {
    (
        MAX_SINGLE.load(Ordering::Relaxed),
        MAX_GROWTH.load(Ordering::Relaxed),
    )
}

/// Decimal digits of `v` into `buf`, without allocating.
fn digits(mut v: u64, buf: &mut [u8; 20]) -> &[u8] {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            return &buf[i..];
        }
    }
}

/// Writes the case in flight (a header line, then its bytes) to the report file and a
/// line to stderr, then aborts. Allocates nothing: it runs inside the allocator.
pub fn emergency(what: &[u8], value: u64) -> ! {
    ARMED.store(false, Ordering::SeqCst);
    let (mut a, mut b, mut c) = ([0u8; 20], [0u8; 20], [0u8; 20]);
    let target_ptr = TARGET_PTR.load(Ordering::SeqCst);
    let target: &[u8] = if target_ptr.is_null() {
        b"?"
    } else {
        // SAFETY: set from a `&'static str` in `begin_campaign`.
        unsafe { std::slice::from_raw_parts(target_ptr, TARGET_LEN.load(Ordering::SeqCst)) }
    };
    let line: [&[u8]; 9] = [
        b"robottt-fuzz ",
        what,
        digits(value, &mut a),
        b" target=",
        target,
        b" seed=",
        digits(CASE_SEED.load(Ordering::SeqCst), &mut b),
        b" case=",
        digits(CASE_INDEX.load(Ordering::SeqCst), &mut c),
    ];
    let mut err = std::io::stderr();
    for part in line {
        let _ = err.write_all(part);
    }
    let _ = err.write_all(b"\n");
    let fd = REPORT_FD.load(Ordering::SeqCst);
    if fd >= 0 {
        // SAFETY: the campaign keeps this fd open until `end_campaign`; ManuallyDrop
        // leaves it to its owner.
        let mut f = ManuallyDrop::new(unsafe { std::fs::File::from_raw_fd(fd) });
        for part in line {
            let _ = f.write_all(part);
        }
        let _ = f.write_all(b"\n");
        let ptr = CASE_PTR.load(Ordering::SeqCst);
        if !ptr.is_null() {
            // SAFETY: the engine keeps the input alive while the case is armed or running.
            let bytes = unsafe { std::slice::from_raw_parts(ptr, CASE_LEN.load(Ordering::SeqCst)) };
            let _ = f.write_all(bytes);
        }
        let _ = f.sync_all();
        let _ = err.write_all(b"robottt-fuzz: the case is in the campaign's report file\n");
    }
    if std::env::var_os("ROBOTTT_FUZZ_BACKTRACE").is_some() {
        // Triage only: allocates, which is fine now that the bounds are off.
        let bt = std::backtrace::Backtrace::force_capture().to_string();
        let _ = err.write_all(bt.as_bytes());
    }
    std::process::abort()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digits_without_allocating() {
        let mut b = [0u8; 20];
        assert_eq!(digits(0, &mut b), b"0");
        assert_eq!(digits(u64::MAX, &mut b), b"18446744073709551615");
        assert_eq!(digits(1024, &mut b), b"1024");
    }
}
