//! Row-major matrices over faer, and the `Real` scalar trait (f32 / f64).
//!
//! Convention: a token sequence is a [`Matrix`] of shape `[n, width]`, one token per row,
//! rows contiguous (the layout of a PyTorch tensor). Products go through faer views
//! ([`Matrix::as_ref`]) with [`faer::Par::Seq`]: the matrices here are small, and
//! sequential beats rayon at these sizes (64³: 3.6 µs against 27 µs, docs/experiments/early-findings.md).

use std::fmt::Debug;

use faer::{Accum, MatMut, MatRef, Par};

use crate::error::{Error, Result};

/// A real scalar the numerics are generic over: `f32` in the engine, `f64` in gradient tests.
pub trait Real: faer::traits::RealField + Copy + Debug + Default + Send + Sync + 'static {
    /// Converts from f64 (rounding for f32).
    fn from_f64(x: f64) -> Self;
    /// Converts to f64.
    fn to_f64(self) -> f64;
    /// Square root.
    fn sqrt(self) -> Self;
    /// e^x.
    fn exp(self) -> Self;
    /// Hyperbolic tangent.
    fn tanh(self) -> Self;
    /// Natural log of 1 + x.
    fn ln_1p(self) -> Self;
    /// True when neither NaN nor infinite.
    fn finite(self) -> bool;
    /// `x ← gelu_tanh(x)` over a slice (vectorized for f32, [`crate::kernels`]).
    fn gelu_tanh_slice(xs: &mut [Self]) {
        for x in xs {
            *x = crate::activation::gelu_tanh(*x);
        }
    }
    /// `x ← gelu_tanh'(x)` over a slice.
    fn gelu_tanh_grad_slice(xs: &mut [Self]) {
        for x in xs {
            *x = crate::activation::gelu_tanh_grad(*x);
        }
    }
    /// [`gemm`] through the hand-written kernels when this type, the CPU and the layout
    /// allow (f32, `rhs` and `dst` rows contiguous); `false` means nothing was done.
    fn gemm_fast(
        _dst: &mut MatMut<'_, Self>,
        _accum: Accum,
        _lhs: MatRef<'_, Self>,
        _rhs: MatRef<'_, Self>,
        _alpha: Self,
    ) -> bool {
        false
    }
    /// [`gemm_from`] through the kernels (same conditions, `src` rows contiguous too).
    fn gemm_from_fast(
        _dst: &mut MatMut<'_, Self>,
        _src: MatRef<'_, Self>,
        _lhs: MatRef<'_, Self>,
        _rhs: MatRef<'_, Self>,
        _alpha: Self,
    ) -> bool {
        false
    }
}

macro_rules! impl_real {
    ($t:ty { $($extra:tt)* }) => {
        impl Real for $t {
            $($extra)*
            #[inline]
            fn from_f64(x: f64) -> Self {
                x as $t
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            #[inline]
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            #[inline]
            fn tanh(self) -> Self {
                <$t>::tanh(self)
            }
            #[inline]
            fn ln_1p(self) -> Self {
                <$t>::ln_1p(self)
            }
            #[inline]
            fn finite(self) -> bool {
                <$t>::is_finite(self)
            }
        }
    };
}
impl_real!(f32 {
    fn gelu_tanh_slice(xs: &mut [f32]) {
        crate::kernels::gelu_tanh_inplace(xs)
    }
    fn gelu_tanh_grad_slice(xs: &mut [f32]) {
        crate::kernels::gelu_tanh_grad_inplace(xs)
    }
    fn gemm_fast(
        dst: &mut MatMut<'_, f32>,
        accum: Accum,
        lhs: MatRef<'_, f32>,
        rhs: MatRef<'_, f32>,
        alpha: f32,
    ) -> bool {
        if crate::kernels::faer_products() {
            return false;
        }
        let c = dst.as_ptr_mut() as *const f32;
        let src = matches!(accum, Accum::Add).then_some((c, dst.row_stride()));
        gemm_kernel(dst, src, lhs, rhs, alpha)
    }
    fn gemm_from_fast(
        dst: &mut MatMut<'_, f32>,
        src: MatRef<'_, f32>,
        lhs: MatRef<'_, f32>,
        rhs: MatRef<'_, f32>,
        alpha: f32,
    ) -> bool {
        if src.nrows() != dst.nrows()
            || src.ncols() != dst.ncols()
            || !contiguous_rows(src.col_stride(), src.row_stride(), src.nrows())
        {
            return false;
        }
        gemm_kernel(dst, Some((src.as_ptr(), src.row_stride())), lhs, rhs, alpha)
    }
});
impl_real!(f64 {});

fn contiguous_rows(cs: isize, rs: isize, rows: usize) -> bool {
    cs == 1 && (rows <= 1 || rs >= 0)
}

/// `dst = (src) + α·lhs·rhs` through [`crate::kernels`], when the layout allows.
fn gemm_kernel(
    dst: &mut MatMut<'_, f32>,
    src: Option<(*const f32, isize)>,
    lhs: MatRef<'_, f32>,
    rhs: MatRef<'_, f32>,
    alpha: f32,
) -> bool {
    let (m, n, k) = (dst.nrows(), dst.ncols(), lhs.ncols());
    if m == 0
        || n == 0
        || k == 0
        || lhs.nrows() != m
        || rhs.nrows() != k
        || rhs.ncols() != n
        || !contiguous_rows(rhs.col_stride(), rhs.row_stride(), k)
        || !contiguous_rows(dst.col_stride(), dst.row_stride(), m)
    {
        return false;
    }
    let a = crate::kernels::Strided {
        ptr: lhs.as_ptr(),
        rs: lhs.row_stride(),
        cs: lhs.col_stride(),
    };
    // SAFETY: the views' shapes and strides address only their own elements; `dst` is a
    // unique borrow, so it overlaps neither input (src is dst itself or a shared view,
    // which cannot alias a unique borrow).
    unsafe {
        crate::kernels::gemm_nn_from(
            m,
            n,
            k,
            a,
            rhs.as_ptr(),
            rhs.row_stride(),
            dst.as_ptr_mut(),
            dst.row_stride(),
            alpha,
            src,
        )
    }
}

/// A dense row-major matrix: `rows × cols`, element `(i, j)` at `data[i * cols + j]`.
#[derive(Debug, PartialEq, Default)]
pub struct Matrix<T = f32> {
    data: Vec<T>,
    rows: usize,
    cols: usize,
}

impl<T: Clone> Clone for Matrix<T> {
    fn clone(&self) -> Self {
        Self {
            data: self.data.clone(),
            rows: self.rows,
            cols: self.cols,
        }
    }

    /// Reuses `self`'s allocation (the derived `clone_from` would not).
    fn clone_from(&mut self, src: &Self) {
        self.data.clone_from(&src.data);
        self.rows = src.rows;
        self.cols = src.cols;
    }
}

impl<T: Real> Matrix<T> {
    /// A zero matrix.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self {
            data: vec![T::zero_impl(); rows * cols],
            rows,
            cols,
        }
    }

    /// Wraps row-major `data`; errors unless `data.len() == rows * cols`.
    pub fn from_vec(rows: usize, cols: usize, data: Vec<T>) -> Result<Self> {
        if data.len() != rows * cols {
            return Err(Error::Shape {
                op: "Matrix::from_vec".into(),
                expected: format!("{} values for [{rows}, {cols}]", rows * cols),
                got: format!("{} values", data.len()),
            });
        }
        Ok(Self { data, rows, cols })
    }

    /// Builds element `(i, j)` as `f(i, j)`.
    pub fn from_fn(rows: usize, cols: usize, mut f: impl FnMut(usize, usize) -> T) -> Self {
        let mut data = Vec::with_capacity(rows * cols);
        for i in 0..rows {
            for j in 0..cols {
                data.push(f(i, j));
            }
        }
        Self { data, rows, cols }
    }

    /// Number of rows (tokens).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Number of columns (width).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// `[rows, cols]`.
    pub fn shape(&self) -> [usize; 2] {
        [self.rows, self.cols]
    }

    /// The row-major data.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The row-major data, mutable.
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Consumes the matrix into its row-major data.
    pub fn into_vec(self) -> Vec<T> {
        self.data
    }

    /// Row `i` (panics if `i >= rows`, like slice indexing).
    pub fn row(&self, i: usize) -> &[T] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// Row `i`, mutable.
    pub fn row_mut(&mut self, i: usize) -> &mut [T] {
        let c = self.cols;
        &mut self.data[i * c..(i + 1) * c]
    }

    /// Element `(i, j)`.
    pub fn at(&self, i: usize, j: usize) -> T {
        self.data[i * self.cols + j]
    }

    /// Reshapes in place to `[rows, cols]` and zeroes, reusing the allocation when it fits.
    pub fn reset_zeros(&mut self, rows: usize, cols: usize) {
        self.data.clear();
        self.data.resize(rows * cols, T::zero_impl());
        self.rows = rows;
        self.cols = cols;
    }

    /// A faer view.
    pub fn as_ref(&self) -> MatRef<'_, T> {
        MatRef::from_row_major_slice(&self.data, self.rows, self.cols)
    }

    /// A mutable faer view.
    pub fn as_mut(&mut self) -> MatMut<'_, T> {
        MatMut::from_row_major_slice_mut(&mut self.data, self.rows, self.cols)
    }

    /// Columns `start .. start + width` of every row (e.g. one attention head).
    pub fn cols_view(&self, start: usize, width: usize) -> MatRef<'_, T> {
        self.as_ref().subcols(start, width)
    }

    /// `self @ rhs`.
    ///
    /// # Shapes: self [m, k], rhs [k, n] → [m, n]
    pub fn matmul(&self, rhs: &Matrix<T>) -> Result<Matrix<T>> {
        if self.cols != rhs.rows {
            return Err(Error::Shape {
                op: "matmul".into(),
                expected: format!("rhs [{}, _]", self.cols),
                got: format!("lhs {:?}, rhs {:?}", self.shape(), rhs.shape()),
            });
        }
        let mut out = Matrix::zeros(self.rows, rhs.cols);
        gemm(
            out.as_mut(),
            Accum::Replace,
            self.as_ref(),
            rhs.as_ref(),
            T::one_impl(),
        );
        Ok(out)
    }

    /// The transpose, materialised.
    ///
    /// # Shapes: self [m, n] → [n, m]
    pub fn transpose(&self) -> Matrix<T> {
        Matrix::from_fn(self.cols, self.rows, |i, j| self.at(j, i))
    }

    /// Converts every element (e.g. f32 → f64 for tests).
    pub fn cast<U: Real>(&self) -> Matrix<U> {
        Matrix {
            data: self.data.iter().map(|&x| U::from_f64(x.to_f64())).collect(),
            rows: self.rows,
            cols: self.cols,
        }
    }

    /// Largest absolute elementwise difference, or an error if the shapes differ.
    pub fn max_abs_diff(&self, other: &Matrix<T>) -> Result<f64> {
        if self.shape() != other.shape() {
            return Err(Error::shape(
                "max_abs_diff",
                format!("{:?}", self.shape()),
                &other.shape(),
            ));
        }
        Ok(self
            .data
            .iter()
            .zip(&other.data)
            .map(|(a, b)| (a.to_f64() - b.to_f64()).abs())
            .fold(0.0, f64::max))
    }
}

/// `dst = alpha · lhs · rhs` (`Accum::Replace`) or `dst += alpha · lhs · rhs` (`Accum::Add`),
/// sequential. Shapes must agree (callers check them; faer asserts).
///
/// # Shapes: dst [m, n], lhs [m, k], rhs [k, n]
///
/// Clears the upper SIMD register state afterwards (see [`clear_simd_upper`]).
#[inline]
pub fn gemm<T: Real>(
    mut dst: MatMut<'_, T>,
    accum: Accum,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    alpha: T,
) {
    let _entry = crate::ledger::Entry::new(lhs.nrows(), lhs.ncols(), rhs.ncols());
    if !T::gemm_fast(&mut dst, accum, lhs, rhs, alpha) {
        crate::kernels::faer_matmul(dst, accum, lhs, rhs, alpha);
    }
    clear_simd_upper();
}

/// `dst = src + alpha · lhs · rhs` (an update written once, without copying `src` first).
///
/// # Shapes: dst, src [m, n], lhs [m, k], rhs [k, n]
#[inline]
pub fn gemm_from<T: Real>(
    mut dst: MatMut<'_, T>,
    src: MatRef<'_, T>,
    lhs: MatRef<'_, T>,
    rhs: MatRef<'_, T>,
    alpha: T,
) {
    let _entry = crate::ledger::Entry::new(lhs.nrows(), lhs.ncols(), rhs.ncols());
    if !T::gemm_from_fast(&mut dst, src, lhs, rhs, alpha) {
        dst.copy_from(src);
        faer::linalg::matmul::matmul(dst, Accum::Add, lhs, rhs, alpha, Par::Seq);
    }
    clear_simd_upper();
}

/// `dst ← src` through faer, then [`clear_simd_upper`].
///
/// # Shapes: dst [m, n], src [m, n]
#[inline]
pub fn copy_mat<T: Real>(mut dst: MatMut<'_, T>, src: MatRef<'_, T>) {
    dst.copy_from(src);
    clear_simd_upper();
}

/// Issues `vzeroupper` after faer's AVX-512 kernels. faer 0.24 returns with the upper
/// halves of the vector registers dirty; the SSE-encoded code that follows (libm's `expf`,
/// our baseline-x86-64 loops) then ran about 250× slower here (5120 `expf`: 11 µs before a
/// gemm, 2.7 ms after, 11 µs after `vzeroupper`). Call it after any other faer kernel.
#[inline]
pub fn clear_simd_upper() {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: AVX is present (checked above); vzeroupper only zeroes the upper
        // halves of ymm/zmm registers, which hold no live values between Rust statements.
        unsafe { std::arch::x86_64::_mm256_zeroupper() }
    }
}

/// Checks that `x` is `[_, cols]` and has at least one row.
#[allow(dead_code)]
pub(crate) fn check_width<T: Real>(op: &str, x: &Matrix<T>, cols: usize) -> Result<()> {
    if x.cols() != cols || x.rows() == 0 {
        return Err(Error::shape(op, format!("[n >= 1, {cols}]"), &x.shape()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_matches_naive_and_checks_shapes() {
        let a = Matrix::<f64>::from_fn(3, 4, |i, j| (i * 4 + j) as f64 * 0.5 - 2.0);
        let b = Matrix::<f64>::from_fn(4, 2, |i, j| (i as f64) - (j as f64) * 1.5);
        let c = a.matmul(&b).unwrap();
        for i in 0..3 {
            for j in 0..2 {
                let naive: f64 = (0..4).map(|k| a.at(i, k) * b.at(k, j)).sum();
                assert!((c.at(i, j) - naive).abs() < 1e-12);
            }
        }
        assert!(matches!(a.matmul(&a), Err(Error::Shape { .. })));
        assert!(Matrix::<f32>::from_vec(2, 2, vec![0.0; 3]).is_err());
        assert_eq!(a.transpose().at(3, 1), a.at(1, 3));
    }

    #[test]
    fn cols_view_selects_a_head() {
        let a = Matrix::<f32>::from_fn(2, 6, |i, j| (i * 10 + j) as f32);
        let h = a.cols_view(2, 2);
        assert_eq!(h.nrows(), 2);
        assert_eq!(h[(1, 1)], 13.0);
    }
}
