//! Hand-written f32 kernels for the engine's shapes, chosen at run time by the CPU's
//! features (AVX-512F, else AVX2 + FMA, else none: the callers fall back to faer).
//!
//! Why not faer alone: the step's products are thin (21 head tokens, 240 VL tokens) and
//! faer packs an operand on every call; with the weights constant, that packing was 22% of
//! a `small` step (perf, docs/benchmarks.md "Where the step's time goes"). These kernels
//! compute `C = α·A·B (+ C)` with `A` at any strides (its elements are broadcast one at a
//! time) and `B` either row-major in place or a [`PackedMatrix`] (the weights, packed once
//! at load into column panels of [`PANEL`]). Register tiles: AVX-512, 4 rows × 6 vectors
//! (96 columns), the k block read next prefetched while one is computed on; AVX2, 6 rows ×
//! 2 vectors.
//!
//! On AVX2 the products go through faer instead ([`faer_products`]): measured on AMD Zen 3,
//! faer wins on every shape there even with the packing it does itself.
//!
//! The elementwise kernels (`exp`, `gelu_tanh`, its derivative, softmax) are plain Rust
//! compiled three times (AVX-512F / AVX2+FMA / baseline) so LLVM vectorizes them; `exp`
//! is a range-reduced polynomial (relative error < 2e-7 on the range used; tests below).

use std::sync::atomic::{AtomicBool, AtomicU8, AtomicUsize, Ordering};

/// The vector instruction set the kernels use on this CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F (16 f32 lanes).
    Avx512,
    /// AVX2 + FMA (8 lanes).
    Avx2,
    /// Neither: the GEMM falls back to faer, elementwise kernels run unvectorized.
    Scalar,
}

static ISA: AtomicU8 = AtomicU8::new(0);

/// The detected instruction set (cached after the first call). `ROBOTTT_ISA=avx2|scalar`
/// caps it, for tests and for comparing the paths on one machine.
pub fn isa() -> Isa {
    match ISA.load(Ordering::Relaxed) {
        1 => Isa::Avx512,
        2 => Isa::Avx2,
        3 => Isa::Scalar,
        _ => {
            let cap = std::env::var("ROBOTTT_ISA").unwrap_or_default();
            let detected = detect();
            let chosen = match (cap.as_str(), detected) {
                ("scalar", _) => Isa::Scalar,
                ("avx2", Isa::Avx512) => Isa::Avx2,
                (_, d) => d,
            };
            ISA.store(
                match chosen {
                    Isa::Avx512 => 1,
                    Isa::Avx2 => 2,
                    Isa::Scalar => 3,
                },
                Ordering::Relaxed,
            );
            chosen
        }
    }
}

static FAER: AtomicU8 = AtomicU8::new(0);
static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Products of at least this many multiply-adds (m·k·n) are split across the threads of
/// [`set_threads`]; smaller ones stay on the calling thread, where a hand-off would cost
/// more than it saves (docs/benchmarks.md, "Two threads").
pub const PAR_MIN_MACS: usize = 1 << 18;

/// Sets how many threads one product may use (1, the default: the calling thread only).
/// Process-wide; the helper threads are started here, once (crate::team), so a step
/// spawns nothing. Results are the same bit for bit: a product is split by output
/// columns, never along k.
pub fn set_threads(n: usize) {
    let n = n.max(1);
    crate::team::ensure_helpers(n - 1);
    THREADS.store(n, Ordering::Relaxed);
}

/// The thread count of [`set_threads`].
pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

/// faer's `C = α·A·B` (`Accum::Replace`) or `C += α·A·B`, split by output columns across
/// the [`set_threads`] pool as the kernels' products are ([`split_columns`]); each block is
/// one sequential faer product. faer's own parallel products allocate on every call
/// (tests/threads.rs counts them), so the split is ours.
///
/// # Shapes: c [m, n], a [m, k], b [k, n]
pub fn faer_matmul<T: crate::tensor::Real>(
    c: faer::MatMut<'_, T>,
    accum: faer::Accum,
    a: faer::MatRef<'_, T>,
    b: faer::MatRef<'_, T>,
    alpha: T,
) {
    let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
    let parts = split_parts(m, k, n);
    if parts <= 1 {
        faer::linalg::matmul::matmul(c, accum, a, b, alpha, faer::Par::Seq);
        return;
    }
    assert!(
        c.nrows() == m && c.ncols() == n && b.nrows() == k,
        "product shapes"
    );
    let dst = &FaerDst::new(c); // the whole struct (Sync) goes into the closure
    split_columns(n, parts, &|j0, j1| {
        // SAFETY: the blocks of a split are disjoint and the borrow outlives the join.
        let block = unsafe { dst.cols(j0, j1) };
        faer::linalg::matmul::matmul(
            block,
            accum,
            a,
            b.subcols(j0, j1 - j0),
            alpha,
            faer::Par::Seq,
        );
    });
}

/// C of a split faer product, shared by the threads that write its column blocks.
struct FaerDst<T> {
    ptr: *mut T,
    m: usize,
    rs: isize,
    cs: isize,
}

// SAFETY: each thread writes only its own column block (`split_columns` hands a range
// out once).
unsafe impl<T> Sync for FaerDst<T> {}

impl<T> FaerDst<T> {
    fn new(c: faer::MatMut<'_, T>) -> Self {
        FaerDst {
            ptr: c.as_ptr_mut(),
            m: c.nrows(),
            rs: c.row_stride(),
            cs: c.col_stride(),
        }
    }

    /// Columns `j0..j1` of C.
    ///
    /// # Safety
    /// `j0 ≤ j1 ≤` C's column count; no other live view of C overlaps these columns, and
    /// the borrow `new` took outlives the view.
    unsafe fn cols<'a>(&self, j0: usize, j1: usize) -> faer::MatMut<'a, T> {
        // SAFETY: the caller's contract; the view lies inside the C of `new`.
        unsafe {
            faer::MatMut::from_raw_parts_mut(
                self.ptr.wrapping_offset(j0 as isize * self.cs),
                self.m,
                j1 - j0,
                self.rs,
                self.cs,
            )
        }
    }
}

/// Whether the products go through faer rather than the hand-written GEMM kernels.
///
/// On AVX-512 the kernels win. On AVX2 (AMD Zen 3) faer beats them on every shape of
/// the step, 21 to 240 rows, even reading the weights' packed panels in place
/// (`cargo run --release --example gemm_shapes`, docs/benchmarks.md), so there it is
/// faer. `ROBOTTT_GEMM=kernel|faer` chooses either, for comparing the paths on one
/// machine. Without a kernel (scalar) it is always faer. The elementwise kernels are
/// used either way.
pub fn faer_products() -> bool {
    match FAER.load(Ordering::Relaxed) {
        1 => true,
        2 => false,
        _ => {
            let choice = std::env::var("ROBOTTT_GEMM").unwrap_or_default();
            let faer = match (isa(), choice.as_str()) {
                (Isa::Scalar, _) | (_, "faer") => true,
                (_, "kernel") => false,
                (i, _) => i == Isa::Avx2,
            };
            FAER.store(if faer { 1 } else { 2 }, Ordering::Relaxed);
            faer
        }
    }
}

/// Chooses faer's products (`true`) or the kernels' for the rest of the process, as
/// `ROBOTTT_GEMM` does at start: for comparing the two paths in one process (tests,
/// benches). Without a kernel (scalar) it stays faer.
pub fn use_faer_products(faer: bool) {
    let faer = faer || isa() == Isa::Scalar;
    FAER.store(if faer { 1 } else { 2 }, Ordering::Relaxed);
}

static PREFETCH: AtomicBool = AtomicBool::new(true);

/// Whether the AVX-512 kernel prefetches the block of B it reads next (on by default:
/// docs/benchmarks.md, "Prefetching the weights").
pub fn prefetch() -> bool {
    PREFETCH.load(Ordering::Relaxed)
}

/// Turns the kernel's prefetching on or off for the rest of the process: for comparing
/// the two in one process (`examples/threads_step.rs --prefetch on,off`). Results are the
/// same bit for bit either way.
pub fn use_prefetch(on: bool) {
    PREFETCH.store(on, Ordering::Relaxed);
}

fn detect() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Isa::Avx2;
        }
    }
    Isa::Scalar
}

/// A row-major f32 operand: element `(i, j)` at `ptr + i·rs + j·cs`.
#[derive(Clone, Copy, Debug)]
pub struct Strided {
    /// First element.
    pub ptr: *const f32,
    /// Row stride (elements).
    pub rs: isize,
    /// Column stride (elements).
    pub cs: isize,
}

/// `C = α·A·B` (`add = false`) or `C += α·A·B`, with `B` and `C` rows contiguous.
/// Returns `false` (nothing done) when this CPU has no kernel; the caller then uses faer.
///
/// # Shapes: A [m, k], B [k, n] (row stride `brs`), C [m, n] (row stride `crs`)
///
/// # Safety
/// Every element addressed by the shapes and strides must be valid; `C` must not overlap
/// `A` or `B`.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_nn(
    m: usize,
    n: usize,
    k: usize,
    a: Strided,
    b: *const f32,
    brs: isize,
    c: *mut f32,
    crs: isize,
    alpha: f32,
    add: bool,
) -> bool {
    let src = add.then_some((c as *const f32, crs));
    // SAFETY: the caller's contract; src = C itself.
    unsafe { gemm_nn_from(m, n, k, a, b, brs, c, crs, alpha, src) }
}

/// `C = S + α·A·B` with `S` another matrix of C's shape (row stride `srs`; `None`: S = 0):
/// an update `W' = W − Aᵀ G` written once, without copying `W` first.
///
/// # Safety
/// As [`gemm_nn`]; `S` may be `C` itself but must not otherwise overlap it.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_nn_from(
    m: usize,
    n: usize,
    k: usize,
    a: Strided,
    b: *const f32,
    brs: isize,
    c: *mut f32,
    crs: isize,
    alpha: f32,
    src: Option<(*const f32, isize)>,
) -> bool {
    if isa() == Isa::Scalar {
        return false;
    }
    let job = Columns {
        m,
        k,
        a,
        b,
        brs,
        c,
        crs,
        alpha,
        src,
        then: None,
    };
    let parts = split_parts(m, k, n);
    if parts > 1 {
        // SAFETY: the caller's contract; the ranges are disjoint column blocks of C.
        split_columns(n, parts, &|j0, j1| {
            // SAFETY: as above.
            unsafe { job.run(j0, j1) };
        });
        return true;
    }
    // SAFETY: the caller's contract.
    unsafe { job.run(0, n) }
}

/// Columns per unit of a split product: one AVX-512 vector. Each column of C is the same
/// chain of multiply-adds whichever block it lands in, so a split product is bit for bit
/// the one-thread product (tests/threads.rs).
const SPLIT_COLS: usize = 16;

/// Whether an `m × k × n` product is split when [`set_threads`] has more than one thread:
/// at least [`PAR_MIN_MACS`] multiply-adds and two column blocks.
pub fn splittable(m: usize, k: usize, n: usize) -> bool {
    n >= 2 * SPLIT_COLS && m.saturating_mul(k).saturating_mul(n) >= PAR_MIN_MACS
}

/// Into how many column blocks the kernels split an `m × k × n` product (1: not split).
fn split_parts(m: usize, k: usize, n: usize) -> usize {
    let t = threads();
    if t > 1 && splittable(m, k, n) {
        t.min(n / SPLIT_COLS)
    } else {
        1
    }
}

/// Runs `f(j0, j1)` over the columns `0..n` cut into `parts` contiguous ranges (their ends
/// at multiples of [`SPLIT_COLS`]) on the calling thread and the helpers of
/// [`set_threads`] (crate::team), and returns when all are done. Allocates nothing.
fn split_columns(n: usize, parts: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let units = n.div_ceil(SPLIT_COLS);
    let parts = parts.clamp(1, units.max(1));
    crate::team::fork(parts, &|p| {
        let (u0, u1) = (p * units / parts, (p + 1) * units / parts);
        f(u0 * SPLIT_COLS, (u1 * SPLIT_COLS).min(n));
    });
}

/// One product's operands, shared by the threads that compute its column blocks.
struct Columns {
    m: usize,
    k: usize,
    a: Strided,
    b: *const f32,
    brs: isize,
    c: *mut f32,
    crs: isize,
    alpha: f32,
    src: Option<(*const f32, isize)>,
    /// The B read after this one (a packed matrix's next column panel: its first row, row
    /// stride and columns), prefetched while this one is finished.
    then: Option<(*const f32, isize, usize)>,
}

// SAFETY: the threads only read A, B and S and write disjoint column blocks of C
// (`split_columns` hands each range out once); the caller's borrow outlives the join.
unsafe impl Sync for Columns {}

impl Columns {
    /// Columns `j0..j1` of the product on the calling thread; false without a kernel for
    /// the CPU (nothing written).
    ///
    /// # Safety
    /// As [`gemm_nn_from`], for the operands it was made from; `j1 ≤ n`.
    unsafe fn run(&self, j0: usize, j1: usize) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: column j0 onwards of B, C and S stay inside the caller's operands.
            let (b, c, src) = unsafe {
                (
                    self.b.add(j0),
                    self.c.add(j0),
                    self.src.map(|(p, s)| (p.add(j0), s)),
                )
            };
            let (sp, srs) = src.unwrap_or((std::ptr::null(), 0));
            let g = Gemm {
                k: self.k,
                a: self.a,
                b,
                brs: self.brs,
                c,
                crs: self.crs,
                alpha: self.alpha,
                add: src.is_some(),
                src: sp,
                srs,
                then: self.then,
            };
            match isa() {
                // SAFETY: the feature is present (isa() checked it); the caller's contract
                // covers the memory.
                Isa::Avx512 => unsafe { x86::gemm_avx512(self.m, j1 - j0, &g) },
                // SAFETY: as above.
                Isa::Avx2 => unsafe { x86::gemm_avx2(self.m, j1 - j0, &g) },
                Isa::Scalar => return false,
            }
            true
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (j0, j1);
            false
        }
    }
}

/// A product with a [`PackedMatrix`], shared by the threads that compute its column blocks.
struct PackedColumns<'a> {
    packed: &'a PackedMatrix,
    m: usize,
    a: Strided,
    c: *mut f32,
    crs: isize,
    alpha: f32,
    add: bool,
}

// SAFETY: as for `Columns`: A and the panels are only read, C's column blocks are disjoint.
unsafe impl Sync for PackedColumns<'_> {}

impl PackedColumns<'_> {
    /// Columns `j0..j1` of the product, panel by panel (a block may start or end inside a
    /// panel: a panel's rows are `w` floats apart, read as a strided B).
    ///
    /// # Safety
    /// `c` addresses `m` rows of the packed matrix's `n` columns (row stride `crs`), a unique
    /// borrow overlapping neither A nor the panels; `j1 ≤ n`.
    unsafe fn run(&self, j0: usize, j1: usize) {
        let p = self.packed;
        for (q, &(pj, w, off)) in p.panels.iter().enumerate() {
            let (lo, hi) = (j0.max(pj), j1.min(pj + (p.n - pj).min(PANEL)));
            if lo >= hi {
                continue;
            }
            // The next panel, if this range reads it: its first k block is prefetched.
            let then = p
                .panels
                .get(q + 1)
                .filter(|n| n.0 < j1)
                .map(|&(nj, nw, noff)| {
                    // SAFETY: `noff` is that panel's start inside `data`.
                    let ptr = unsafe { p.data.as_ptr().add(noff) };
                    (ptr, nw as isize, (j1 - nj).min(nw))
                });
            // SAFETY: the panel holds k rows of w ≥ hi − pj floats; columns lo..hi of C
            // lie inside the caller's `c`.
            let done = unsafe {
                let c = self.c.add(lo);
                Columns {
                    m: self.m,
                    k: p.k,
                    a: self.a,
                    b: p.data.as_ptr().add(off + (lo - pj)),
                    brs: w as isize,
                    c,
                    crs: self.crs,
                    alpha: self.alpha,
                    src: self.add.then_some((c as *const f32, self.crs)),
                    then,
                }
                .run(0, hi - lo)
            };
            debug_assert!(done);
        }
    }
}

/// Column panel width of the packed layout (six AVX-512 vectors).
pub const PANEL: usize = 96;

/// A constant right-hand side `B [k, n]` stored as column panels (the weights of a
/// `Linear`, packed once at load): panel `p` holds columns `96p .. 96p + w` as `k` rows of
/// `w` contiguous floats, `w` the panel's width rounded up to 16 (zero padding). Rows of
/// a panel are consecutive in memory, so a product streams it without the cache-set
/// conflicts of a row stride of 2–4 KiB. Without a kernel for the CPU the layout is
/// plain row-major `B` (one panel of width `n`) and products go through faer.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PackedMatrix {
    k: usize,
    n: usize,
    /// `(first column, stored width, offset into data)` per panel.
    panels: Vec<(usize, usize, usize)>,
    data: Vec<f32>,
}

impl PackedMatrix {
    /// Packs `b [k, n]` (element `(p, j)` at `b[p * n + j]`).
    pub fn pack(k: usize, n: usize, b: &[f32]) -> Self {
        assert_eq!(
            b.len(),
            k * n,
            "PackedMatrix::pack: {} values for [{k}, {n}]",
            b.len()
        );
        if isa() == Isa::Scalar {
            return Self {
                k,
                n,
                panels: vec![(0, n, 0)],
                data: b.to_vec(),
            };
        }
        let mut panels = Vec::new();
        let mut data = Vec::new();
        let mut j = 0;
        while j < n {
            let nc = (n - j).min(PANEL);
            let w = nc.div_ceil(16) * 16;
            panels.push((j, w, data.len()));
            for p in 0..k {
                data.extend_from_slice(&b[p * n + j..p * n + j + nc]);
                data.resize(data.len() + (w - nc), 0.0);
            }
            j += PANEL;
        }
        Self { k, n, panels, data }
    }

    /// Rows `k`.
    pub fn rows(&self) -> usize {
        self.k
    }

    /// Columns `n`.
    pub fn cols(&self) -> usize {
        self.n
    }

    /// Element `(p, j)` (for tests and inspection).
    pub fn at(&self, p: usize, j: usize) -> f32 {
        let &(j0, w, off) = self
            .panels
            .iter()
            .rev()
            .find(|(j0, _, _)| *j0 <= j)
            .expect("column inside the matrix");
        self.data[off + p * w + (j - j0)]
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.data.len() * 4
    }

    fn check(&self, c: &faer::MatMut<'_, f32>, a: &faer::MatRef<'_, f32>) {
        assert!(
            a.ncols() == self.k && c.nrows() == a.nrows() && c.ncols() == self.n,
            "PackedMatrix product: a {:?}, c {:?}, b [{}, {}]",
            (a.nrows(), a.ncols()),
            (c.nrows(), c.ncols()),
            self.k,
            self.n
        );
    }

    /// [`PackedMatrix::matmul_into`] through faer, one product per panel (each panel is a
    /// row-major `[k, w]` block, read in place).
    ///
    /// # Shapes: a [m, k], c [m, n]
    pub fn matmul_faer_into(
        &self,
        c: faer::MatMut<'_, f32>,
        a: faer::MatRef<'_, f32>,
        alpha: f32,
        add: bool,
    ) {
        self.check(&c, &a);
        let accum = if add {
            faer::Accum::Add
        } else {
            faer::Accum::Replace
        };
        // One fork for the whole product: each block of columns runs its share of every
        // panel it overlaps (a panel's rows are `w` floats apart, read in place).
        let (m, k, n) = (a.nrows(), self.k, self.n);
        let dst = &FaerDst::new(c); // the whole struct (Sync) goes into the closure
        let block = |j0: usize, j1: usize| {
            for &(pj, w, off) in &self.panels {
                let (lo, hi) = (j0.max(pj), j1.min(pj + (n - pj).min(w)));
                if lo >= hi {
                    continue;
                }
                let panel = faer::MatRef::from_row_major_slice(&self.data[off..off + k * w], k, w);
                // SAFETY: columns lo..hi of C (its shape checked above); blocks of a split
                // are disjoint and the borrow outlives the fork.
                let cb = unsafe { dst.cols(lo, hi) };
                faer::linalg::matmul::matmul(
                    cb,
                    accum,
                    a,
                    panel.subcols(lo - pj, hi - lo),
                    alpha,
                    faer::Par::Seq,
                );
            }
        };
        let parts = split_parts(m, k, n);
        if parts > 1 {
            split_columns(n, parts, &block);
        } else {
            block(0, n);
        }
        crate::tensor::clear_simd_upper();
    }

    /// `C = α·A·B` or `C += α·A·B` (`add`).
    ///
    /// # Shapes: a [m, k] (any strides), c [m, n] rows contiguous
    pub fn matmul_into(
        &self,
        c: faer::MatMut<'_, f32>,
        a: faer::MatRef<'_, f32>,
        alpha: f32,
        add: bool,
    ) {
        let _entry = crate::ledger::Entry::new(a.nrows(), self.k, self.n);
        // Each path checks the shapes; without a kernel the layout is one plain panel.
        if faer_products() {
            self.matmul_faer_into(c, a, alpha, add);
        } else {
            self.matmul_kernel_into(c, a, alpha, add);
        }
    }

    /// [`PackedMatrix::matmul_into`] through the hand-written kernel whatever
    /// [`faer_products`] says (faer only without a kernel), for comparing the two.
    ///
    /// # Shapes: a [m, k] (any strides), c [m, n] rows contiguous
    pub fn matmul_kernel_into(
        &self,
        c: faer::MatMut<'_, f32>,
        a: faer::MatRef<'_, f32>,
        alpha: f32,
        add: bool,
    ) {
        let m = a.nrows();
        self.check(&c, &a);
        if m == 0 || self.n == 0 {
            return;
        }
        let rows_ok = c.col_stride() == 1 && (m <= 1 || c.row_stride() >= 0);
        if isa() != Isa::Scalar && rows_ok && self.k > 0 {
            let sa = Strided {
                ptr: a.as_ptr(),
                rs: a.row_stride(),
                cs: a.col_stride(),
            };
            let job = PackedColumns {
                packed: self,
                m,
                a: sa,
                c: c.as_ptr_mut(),
                crs: c.row_stride(),
                alpha,
                add,
            };
            let parts = split_parts(m, self.k, self.n);
            if parts > 1 {
                // SAFETY: the ranges are disjoint column blocks of C.
                split_columns(self.n, parts, &|j0, j1| unsafe { job.run(j0, j1) });
            } else {
                // SAFETY: all of C's columns.
                unsafe { job.run(0, self.n) };
            }
            return;
        }
        // Plain layout (a CPU without a kernel) or an unusual destination: through faer.
        let accum = if add {
            faer::Accum::Add
        } else {
            faer::Accum::Replace
        };
        let plain;
        let b = if self.panels.len() == 1 && self.panels[0].1 == self.n {
            faer::MatRef::from_row_major_slice(&self.data, self.k, self.n)
        } else {
            plain = crate::tensor::Matrix::from_fn(self.k, self.n, |p, j| self.at(p, j));
            plain.as_ref()
        };
        faer::linalg::matmul::matmul(c, accum, a, b, alpha, faer::Par::Seq);
        crate::tensor::clear_simd_upper();
    }
}

/// The operands of one [`gemm_nn`] call.
#[allow(dead_code)]
#[derive(Clone, Copy)]
struct Gemm {
    k: usize,
    a: Strided,
    b: *const f32,
    brs: isize,
    c: *mut f32,
    crs: isize,
    alpha: f32,
    /// Whether to add `src` (`S`, row stride `srs`) to the product.
    add: bool,
    src: *const f32,
    srs: isize,
    /// See `Columns::then`.
    then: Option<(*const f32, isize, usize)>,
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::Gemm;

    /// Rows per register tile (AVX2).
    const MR: usize = 6;
    /// Depth of a k block (AVX-512).
    const KC: usize = 64;
    /// Columns of a register tile (AVX-512): whole 96-column rows of a panel. (Tiles of 7 ×
    /// 48 waste no rows at m = 21, the head's tokens, and ran faster with B in cache, but
    /// their half-rows defeated the prefetch: in the step, whole rows won.)
    const WIDTH: usize = 96;

    /// Column panels of 96 (six zmm), row tiles of up to 4: 24 accumulators, 6 loads and
    /// 4 broadcasts per 24 FMAs (the shape of faer's own f32 microkernel).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm_avx512(m: usize, n: usize, g: &Gemm) {
        let tiles = m.div_ceil(4);
        let mut j = 0;
        while j < n {
            let nc = (n - j).min(WIDTH);
            let mut masks = [0u16; 6];
            for (v, mk) in masks.iter_mut().enumerate() {
                *mk = lane_mask16(nc.saturating_sub(16 * v));
            }
            let nv = nc.div_ceil(16);
            // k in blocks of KC: a panel of B then stays in L1 (≤ 24 KiB) while every row
            // tile of A passes over it.
            let mut kb = 0;
            while kb < g.k {
                // Later k blocks accumulate onto C itself.
                let blk = if kb == 0 {
                    Gemm {
                        k: g.k.min(KC),
                        ..*g
                    }
                } else {
                    Gemm {
                        k: (g.k - kb).min(KC),
                        add: true,
                        src: g.c,
                        srs: g.crs,
                        ..*g
                    }
                };
                let next = super::prefetch()
                    .then(|| ahead_block(g, kb, j, nc, n))
                    .flatten();
                // One cursor over the block, a few lines each k step of every row tile in
                // turn, until the block is covered.
                let mut ahead = next.map_or(Ahead::NONE, |(base, rs, rows, cols)| {
                    Ahead::new(base, rs, rows, cols, tiles * blk.k)
                });
                let mut i = 0;
                while i < m {
                    let mr = (m - i).min(4);
                    // SAFETY: (i, j) is inside C; the tile reads rows i..i+mr, columns
                    // kb..kb+KC of A and rows kb..kb+KC, columns j..j+nc of B (masked beyond
                    // nc), all inside the caller's operands.
                    unsafe {
                        let a = g.a.ptr.offset(i as isize * g.a.rs + kb as isize * g.a.cs);
                        let b = g.b.offset(kb as isize * g.brs).add(j);
                        let c = g.c.offset(i as isize * g.crs).add(j);
                        let sp = if blk.add {
                            blk.src.offset(i as isize * blk.srs).add(j)
                        } else {
                            c
                        };
                        tile512_of(mr, nv, &blk, a, b, c, sp, &masks, &mut ahead);
                    }
                    i += mr;
                }
                kb += KC;
            }
            j += WIDTH;
        }
    }

    /// The k block of B read after block `kb` of columns `j..j + nc`: this panel's next,
    /// the next 96 columns' first, or the next packed panel's first (as first row, row
    /// stride, rows and columns). B comes from L3 or memory at most uses (the head's ~23 MB
    /// of weights, every evaluation), so that block is prefetched a few lines each k step
    /// of this block's row tiles and streams in while this block, in L1, is computed on.
    /// Without it the 21-row products ran at a third of their in-cache speed
    /// (docs/benchmarks.md, "Prefetching the weights").
    fn ahead_block(
        g: &Gemm,
        kb: usize,
        j: usize,
        nc: usize,
        n: usize,
    ) -> Option<(*const f32, isize, usize, usize)> {
        if kb + KC < g.k {
            let rows = (g.k - kb - KC).min(KC);
            let base = g.b.wrapping_offset((kb + KC) as isize * g.brs);
            Some((base.wrapping_add(j), g.brs, rows, nc))
        } else if j + WIDTH < n {
            let cols = (n - j - WIDTH).min(WIDTH);
            Some((g.b.wrapping_add(j + WIDTH), g.brs, g.k.min(KC), cols))
        } else {
            g.then
                .map(|(b, rs, cols)| (b, rs, g.k.min(KC), cols.min(WIDTH)))
        }
    }

    /// A cursor over the lines of the block of B read next: `per` prefetched each k step.
    #[derive(Clone, Copy)]
    struct Ahead {
        row: *const f32,
        rs: isize,
        lpr: usize,
        col: usize,
        left: usize,
        per: usize,
    }

    impl Ahead {
        const NONE: Self = Self {
            row: std::ptr::null(),
            rs: 0,
            lpr: 1,
            col: 0,
            left: 0,
            per: 0,
        };

        /// The 64-byte lines of a block of `rows` rows × `cols` floats from `base`, rows `rs`
        /// floats apart, spread over `steps` k steps.
        fn new(base: *const f32, rs: isize, rows: usize, cols: usize, steps: usize) -> Self {
            let lpr = cols.div_ceil(16).max(1);
            let lines = rows * lpr;
            Self {
                row: base,
                rs,
                lpr,
                col: 0,
                left: lines,
                per: lines.div_ceil(steps.max(1)),
            }
        }

        /// Prefetch this k step's lines (a hint: the addresses need not be valid).
        #[inline(always)]
        fn touch(&mut self) {
            for _ in 0..self.per.min(self.left) {
                // SAFETY: a prefetch never faults and reads nothing into the program.
                unsafe {
                    _mm_prefetch::<_MM_HINT_T0>(self.row.wrapping_add(16 * self.col) as *const i8)
                };
                self.left -= 1;
                self.col += 1;
                if self.col == self.lpr {
                    self.col = 0;
                    self.row = self.row.wrapping_offset(self.rs);
                }
            }
        }
    }

    #[inline]
    fn lane_mask16(n: usize) -> __mmask16 {
        if n >= 16 {
            0xffff
        } else {
            ((1u32 << n) - 1) as u16
        }
    }

    /// The [`tile512`] of `mr` ≤ 4 rows × `nv` vectors.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile512_of(
        mr: usize,
        nv: usize,
        g: &Gemm,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        src: *const f32,
        masks: &[__mmask16; 6],
        ahead: &mut Ahead,
    ) {
        macro_rules! rows {
            ($v:literal) => {
                match mr {
                    4 => tile512::<4, $v>(g, a, b, c, src, masks, ahead),
                    3 => tile512::<3, $v>(g, a, b, c, src, masks, ahead),
                    2 => tile512::<2, $v>(g, a, b, c, src, masks, ahead),
                    _ => tile512::<1, $v>(g, a, b, c, src, masks, ahead),
                }
            };
        }
        // SAFETY: the caller's contract for the tile (gemm_avx512).
        unsafe {
            match nv {
                6 => rows!(6),
                5 => rows!(5),
                4 => rows!(4),
                3 => rows!(3),
                2 => rows!(2),
                _ => rows!(1),
            }
        }
    }

    /// `R` rows × `V` vectors of C from row pointer `a`, panel `b`, tile `c`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile512<const R: usize, const V: usize>(
        g: &Gemm,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        src: *const f32,
        masks: &[__mmask16; 6],
        ahead: &mut Ahead,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let (ars, acs) = (g.a.rs, g.a.cs);
        // A local copy in registers through the loop, written back for the next tile.
        let mut pf = *ahead;
        // SAFETY (whole body): addresses stay within the caller's operands; masked lanes
        // are neither read nor written.
        unsafe {
            for p in 0..g.k {
                pf.touch();
                let bp = b.offset(p as isize * g.brs);
                let mut bv = [_mm512_setzero_ps(); V];
                for v in 0..V {
                    bv[v] = _mm512_maskz_loadu_ps(masks[v], bp.add(16 * v));
                }
                let ap = a.offset(p as isize * acs);
                for r in 0..R {
                    let x = _mm512_set1_ps(*ap.offset(r as isize * ars));
                    for v in 0..V {
                        acc[r][v] = _mm512_fmadd_ps(x, bv[v], acc[r][v]);
                    }
                }
            }
            *ahead = pf;
            let al = _mm512_set1_ps(g.alpha);
            for r in 0..R {
                let cr = c.offset(r as isize * g.crs);
                let sr = src.offset(r as isize * g.srs);
                for v in 0..V {
                    let p = cr.add(16 * v);
                    let out = if g.add {
                        let s = _mm512_maskz_loadu_ps(masks[v], sr.add(16 * v));
                        _mm512_fmadd_ps(acc[r][v], al, s)
                    } else {
                        _mm512_mul_ps(acc[r][v], al)
                    };
                    _mm512_mask_storeu_ps(p, masks[v], out);
                }
            }
        }
    }

    /// Column panels of 16 (two ymm), row tiles of up to 6: 12 accumulators.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gemm_avx2(m: usize, n: usize, g: &Gemm) {
        let mut j = 0;
        while j < n {
            let nc = (n - j).min(16);
            let m0 = lane_mask8(nc.min(8));
            let m1 = lane_mask8(nc.saturating_sub(8));
            let mut i = 0;
            while i < m {
                let mr = (m - i).min(MR);
                // SAFETY: as in gemm_avx512.
                unsafe {
                    let a = g.a.ptr.offset(i as isize * g.a.rs);
                    let b = g.b.add(j);
                    let c = g.c.offset(i as isize * g.crs).add(j);
                    let sp = if g.add {
                        g.src.offset(i as isize * g.srs).add(j)
                    } else {
                        c
                    };
                    match mr {
                        6 => tile256::<6>(g, a, b, c, sp, m0, m1),
                        5 => tile256::<5>(g, a, b, c, sp, m0, m1),
                        4 => tile256::<4>(g, a, b, c, sp, m0, m1),
                        3 => tile256::<3>(g, a, b, c, sp, m0, m1),
                        2 => tile256::<2>(g, a, b, c, sp, m0, m1),
                        _ => tile256::<1>(g, a, b, c, sp, m0, m1),
                    }
                }
                i += mr;
            }
            j += 16;
        }
    }

    #[inline]
    #[target_feature(enable = "avx2")]
    fn lane_mask8(n: usize) -> __m256i {
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lanes)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile256<const R: usize>(
        g: &Gemm,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        src: *const f32,
        m0: __m256i,
        m1: __m256i,
    ) {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let masks = [m0, m1];
        let (ars, acs) = (g.a.rs, g.a.cs);
        // SAFETY (whole body): as in tile512.
        unsafe {
            for p in 0..g.k {
                let bp = b.offset(p as isize * g.brs);
                let b0 = _mm256_maskload_ps(bp, m0);
                let b1 = _mm256_maskload_ps(bp.add(8), m1);
                let ap = a.offset(p as isize * acs);
                for r in 0..R {
                    let x = _mm256_broadcast_ss(&*ap.offset(r as isize * ars));
                    acc[r][0] = _mm256_fmadd_ps(x, b0, acc[r][0]);
                    acc[r][1] = _mm256_fmadd_ps(x, b1, acc[r][1]);
                }
            }
            let al = _mm256_set1_ps(g.alpha);
            for r in 0..R {
                let cr = c.offset(r as isize * g.crs);
                let sr = src.offset(r as isize * g.srs);
                for v in 0..2 {
                    let p = cr.add(8 * v);
                    let out = if g.add {
                        let s = _mm256_maskload_ps(sr.add(8 * v), masks[v]);
                        _mm256_fmadd_ps(acc[r][v], al, s)
                    } else {
                        _mm256_mul_ps(acc[r][v], al)
                    };
                    _mm256_maskstore_ps(p, masks[v], out);
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// Elementwise kernels.

const LOG2E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in a part exact in f32 and the rest (Cody–Waite range reduction).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
// Round-to-nearest by adding and subtracting 1.5·2²³.
const ROUND: f32 = 12_582_912.0;

/// `e^x` for f32, vectorizable: `x = n·ln2 + r`, `|r| ≤ ln2/2`, degree-6 polynomial for
/// `e^r`, `2ⁿ` from the exponent bits. Inputs are clamped to [−87, 88] (results below
/// e^−87 ≈ 1.6e−38 become that value; every caller adds it to ≥ 1 or multiplies it away).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    // t = 1.5·2²³ + round(x·log2 e): in that binade one ulp is 1, so t's bit pattern is
    // ROUND's plus n (no float→int conversion, which would not vectorize).
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    // Cephes' expf minimax coefficients on |r| ≤ ln2/2.
    let p = 1.0
        + r
        + r * r
            * (0.5
                + r * (0.166_666_65
                    + r * (0.041_665_796
                        + r * (0.008_333_452 + r * (0.001_398_2 + r * 0.000_198_756_9)))));
    let scale = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    p * scale
}

/// `tanh(u) = 1 − 2 / (e^{2u} + 1)` on [`exp_f32`].
#[inline(always)]
fn tanh_f32(u: f32) -> f32 {
    1.0 - 2.0 / (exp_f32(u + u) + 1.0)
}

const GELU_K: f32 = 0.797_884_6; // √(2/π)
const GELU_A: f32 = 0.044_715;

#[inline(always)]
fn gelu_f32(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_f32(GELU_K * (x + GELU_A * x * x * x)))
}

#[inline(always)]
fn gelu_grad_f32(x: f32) -> f32 {
    let t = tanh_f32(GELU_K * (x + GELU_A * x * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_K * (1.0 + 3.0 * GELU_A * x * x)
}

/// Defines `pub fn $name(xs: &mut [f32])` applying `$f` to every element, dispatched to a
/// copy compiled for the CPU's vector width.
macro_rules! elementwise {
    ($(#[$doc:meta])* $name:ident, $f:ident) => {
        $(#[$doc])*
        pub fn $name(xs: &mut [f32]) {
            #[inline(always)]
            fn body(xs: &mut [f32]) {
                for x in xs.iter_mut() {
                    *x = $f(*x);
                }
            }
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide(xs: &mut [f32]) {
                    body(xs)
                }
                #[target_feature(enable = "avx2,fma")]
                fn mid(xs: &mut [f32]) {
                    body(xs)
                }
                match isa() {
                    // SAFETY: the feature is present (isa() checked it).
                    Isa::Avx512 => return unsafe { wide(xs) },
                    // SAFETY: as above.
                    Isa::Avx2 => return unsafe { mid(xs) },
                    Isa::Scalar => {}
                }
            }
            body(xs)
        }
    };
}

elementwise!(
    /// `x ← e^x` ([`exp_f32`]).
    exp_inplace,
    exp_f32
);
elementwise!(
    /// `x ← gelu_tanh(x)` (docs/model.md, Conventions).
    gelu_tanh_inplace,
    gelu_f32
);
elementwise!(
    /// `x ← gelu_tanh'(x)` (the TTT-MLP hand gradient).
    gelu_tanh_grad_inplace,
    gelu_grad_f32
);

/// Runs `f` in a copy compiled for this CPU's vector width, so that LLVM vectorizes the
/// loops inlined into it (for scalar-looking numeric code such as GDN's delta rule).
#[inline]
pub fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn wide<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[target_feature(enable = "avx2,fma")]
        fn mid<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        match isa() {
            // SAFETY: the feature is present (isa() checked it).
            Isa::Avx512 => return unsafe { wide(f) },
            // SAFETY: as above.
            Isa::Avx2 => return unsafe { mid(f) },
            Isa::Scalar => {}
        }
    }
    f()
}

/// Softmax of one row in place (max-subtracted), on [`exp_inplace`].
pub fn softmax_inplace(row: &mut [f32]) {
    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for v in row.iter_mut() {
        *v -= m;
    }
    exp_inplace(row);
    let s: f32 = row.iter().sum();
    let inv = 1.0 / s;
    for v in row.iter_mut() {
        *v *= inv;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
        let mut c = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k)
                    .map(|p| a[i * k + p] as f64 * b[p * n + j] as f64)
                    .sum();
            }
        }
        c
    }

    #[test]
    fn gemm_matches_naive_on_every_tile_edge() {
        if isa() == Isa::Scalar {
            return; // faer's path is tested in tensor.rs
        }
        // m covers every tile height 1..6 and a remainder; n covers partial vectors/panels.
        for &(m, n, k) in &[
            (1, 1, 1),
            (7, 13, 5),
            (21, 64, 64),
            (13, 33, 17),
            (6, 48, 3),
            // Several k blocks and 96-column panels: the prefetch of the block read next.
            (21, 200, 150),
        ] {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.1)
                .collect();
            let b: Vec<f32> = (0..k * n)
                .map(|i| ((i * 5 % 11) as f32 - 5.0) * 0.2)
                .collect();
            let want = naive(m, n, k, &a, &b);
            for add in [false, true] {
                let mut c = vec![1.0f32; m * n + 3]; // a sentinel tail must survive
                let sa = Strided {
                    ptr: a.as_ptr(),
                    rs: k as isize,
                    cs: 1,
                };
                // SAFETY: shapes and strides match the buffers.
                let done = unsafe {
                    gemm_nn(
                        m,
                        n,
                        k,
                        sa,
                        b.as_ptr(),
                        n as isize,
                        c.as_mut_ptr(),
                        n as isize,
                        0.5,
                        add,
                    )
                };
                assert!(done);
                for i in 0..m * n {
                    let w = 0.5 * want[i] + if add { 1.0 } else { 0.0 };
                    assert!(
                        (c[i] as f64 - w).abs() < 1e-4,
                        "{m}x{n}x{k} add={add} at {i}"
                    );
                }
                assert_eq!(&c[m * n..], &[1.0; 3]);
            }
            // A transposed (column stride k... read as Aᵀ of a [k, m] buffer).
            let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
            let sa = Strided {
                ptr: at.as_ptr(),
                rs: 1,
                cs: m as isize,
            };
            let mut c = vec![0.0f32; m * n];
            // SAFETY: shapes and strides match the buffers.
            unsafe {
                gemm_nn(
                    m,
                    n,
                    k,
                    sa,
                    b.as_ptr(),
                    n as isize,
                    c.as_mut_ptr(),
                    n as isize,
                    1.0,
                    false,
                )
            };
            for i in 0..m * n {
                assert!((c[i] as f64 - want[i]).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn gemm_from_adds_a_separate_source() {
        if isa() == Isa::Scalar {
            return;
        }
        // k = 150 spans three k blocks; S is neither zero nor C.
        for &(m, n, k) in &[(21, 70, 150), (5, 16, 3), (9, 250, 130)] {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.05)
                .collect();
            let b: Vec<f32> = (0..k * n)
                .map(|i| ((i * 5 % 11) as f32 - 5.0) * 0.05)
                .collect();
            let src: Vec<f32> = (0..m * n).map(|i| (i % 9) as f32 - 4.0).collect();
            let want = naive(m, n, k, &a, &b);
            let mut c = vec![f32::NAN; m * n];
            let sa = Strided {
                ptr: a.as_ptr(),
                rs: k as isize,
                cs: 1,
            };
            // SAFETY: shapes and strides match the buffers; src and c are distinct.
            let done = unsafe {
                gemm_nn_from(
                    m,
                    n,
                    k,
                    sa,
                    b.as_ptr(),
                    n as isize,
                    c.as_mut_ptr(),
                    n as isize,
                    -1.0,
                    Some((src.as_ptr(), n as isize)),
                )
            };
            assert!(done);
            for i in 0..m * n {
                assert!(
                    (c[i] as f64 - (src[i] as f64 - want[i])).abs() < 1e-4,
                    "{m}x{n}x{k} at {i}"
                );
            }
        }
    }

    #[test]
    fn exp_is_accurate_and_saturates() {
        let mut worst = 0.0f64;
        for i in -8700..=8800 {
            let x = i as f32 * 0.01;
            let got = exp_f32(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 2e-7, "relative error {worst}");
        assert!(exp_f32(-1e4) > 0.0 && exp_f32(-1e4) < 2e-38);
        assert!(exp_f32(1e4).is_finite());
        let mut xs: Vec<f32> = (-50..50).map(|i| i as f32 * 0.3).collect();
        let want: Vec<f32> = xs.iter().map(|&x| exp_f32(x)).collect();
        exp_inplace(&mut xs); // the dispatched copy computes the same function
        for (a, b) in xs.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-6 * b.abs());
        }
    }

    #[test]
    fn gelu_and_grad_match_the_reference_formulas() {
        let xs: Vec<f32> = (-600..600).map(|i| i as f32 * 0.01).collect();
        let mut g = xs.clone();
        gelu_tanh_inplace(&mut g);
        let mut d = xs.clone();
        gelu_tanh_grad_inplace(&mut d);
        for ((&x, &gv), &dv) in xs.iter().zip(&g).zip(&d) {
            let xd = x as f64;
            let want = crate::activation::gelu_tanh(xd);
            let want_d = crate::activation::gelu_tanh_grad(xd);
            assert!((gv as f64 - want).abs() < 1e-6, "gelu({x})");
            // 1 − t² cancels as t → ±1: f32 rounding of t, amplified by x (as in the
            // scalar f32 formula).
            assert!((dv as f64 - want_d).abs() < 5e-6, "gelu'({x})");
        }
    }

    #[test]
    fn softmax_sums_to_one_and_survives_large_logits() {
        let mut r = vec![1000.0f32, 999.0, -1e30, 0.0];
        softmax_inplace(&mut r);
        assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((r[0] / r[1] - std::f32::consts::E).abs() < 1e-4);
        assert!(r[2] < 1e-30 && r[3] < 1e-30);
    }

    #[test]
    fn split_products_equal_the_one_thread_product_bit_for_bit() {
        if isa() == Isa::Scalar {
            return; // no kernel: faer's products, split by faer
        }
        // n not a multiple of a panel or of SPLIT_COLS; k over several KC blocks.
        let (m, k, n) = (37, 300, 250);
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 7 % 13) as f32 - 6.0) * 0.1)
            .collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 5 % 11) as f32 - 5.0) * 0.2)
            .collect();
        let s: Vec<f32> = (0..m * n).map(|i| (i % 9) as f32 * 0.3).collect();
        let sa = Strided {
            ptr: a.as_ptr(),
            rs: k as isize,
            cs: 1,
        };
        let packed = PackedMatrix::pack(k, n, &b);
        for src in [None, Some((s.as_ptr(), n as isize))] {
            let mut whole = vec![0.0f32; m * n];
            let job = Columns {
                m,
                k,
                a: sa,
                b: b.as_ptr(),
                brs: n as isize,
                c: whole.as_mut_ptr(),
                crs: n as isize,
                alpha: 0.5,
                src,
                then: None,
            };
            // SAFETY: shapes and strides match the buffers.
            unsafe { job.run(0, n) };
            for parts in [2, 3, 5] {
                let mut split = vec![0.0f32; m * n];
                let job = Columns {
                    c: split.as_mut_ptr(),
                    ..job
                };
                // SAFETY: as above; the blocks are disjoint.
                split_columns(n, parts, &|j0, j1| {
                    unsafe { job.run(j0, j1) };
                });
                assert_eq!(whole, split, "plain product in {parts} parts");
            }
            // The packed panels, whole and split, with C's old values as the addend.
            let add = src.is_some();
            let mut pw = s.clone();
            let job = PackedColumns {
                packed: &packed,
                m,
                a: sa,
                c: pw.as_mut_ptr(),
                crs: n as isize,
                alpha: 0.5,
                add,
            };
            // SAFETY: C is m × n, row stride n, its own buffer.
            unsafe { job.run(0, n) };
            if !add {
                assert_eq!(whole, pw, "packed and plain products differ");
            }
            for parts in [2, 3, 5] {
                let mut ps = s.clone();
                let job = PackedColumns {
                    c: ps.as_mut_ptr(),
                    ..job
                };
                // SAFETY: as above; the blocks are disjoint.
                split_columns(n, parts, &|j0, j1| unsafe { job.run(j0, j1) });
                assert_eq!(pw, ps, "packed product in {parts} parts, add={add}");
            }
        }
    }
}
