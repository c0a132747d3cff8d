//! Pointwise activations (docs/model.md, Conventions), generic over [`Real`].

use crate::tensor::Real;

#[inline]
fn c<T: Real>(x: f64) -> T {
    T::from_f64(x)
}

/// `tanh(u) = 1 − 2 / (e^{2u} + 1)`: one `exp` instead of libm's slower `tanhf` (the
/// TTT-MLP step spends most of its time here); absolute error ~1 ulp of 1, saturates
/// cleanly (e^{2u} = ∞ → 1, 0 → −1).
#[inline]
pub fn tanh_exp<T: Real>(u: T) -> T {
    let one = T::one_impl();
    one - c::<T>(2.0) / ((u + u).exp() + one)
}

/// `gelu_tanh(x) = 0.5 x (1 + tanh(√(2/π) (x + 0.044715 x³)))`.
#[inline]
pub fn gelu_tanh<T: Real>(x: T) -> T {
    let k: T = c(0.797_884_560_802_865_4); // √(2/π)
    let inner = k * (x + c::<T>(0.044715) * x * x * x);
    c::<T>(0.5) * x * (T::one_impl() + tanh_exp(inner))
}

/// d/dx gelu_tanh(x), for the TTT-MLP hand gradient.
#[inline]
pub fn gelu_tanh_grad<T: Real>(x: T) -> T {
    let k: T = c(0.797_884_560_802_865_4);
    let a: T = c(0.044715);
    let t = tanh_exp(k * (x + a * x * x * x));
    let half: T = c(0.5);
    let three: T = c(3.0);
    half * (T::one_impl() + t)
        + half * x * (T::one_impl() - t * t) * k * (T::one_impl() + three * a * x * x)
}

/// `sigmoid(x) = 1 / (1 + e^{-x})`, stable for large |x|.
#[inline]
pub fn sigmoid<T: Real>(x: T) -> T {
    let one = T::one_impl();
    if x >= T::zero_impl() {
        one / (one + (-x).exp())
    } else {
        let e = x.exp();
        e / (one + e)
    }
}

/// `silu(x) = x · sigmoid(x)`.
#[inline]
pub fn silu<T: Real>(x: T) -> T {
    x * sigmoid(x)
}

/// `softplus(x) = ln(1 + e^x)`, stable (PyTorch's threshold 20: identity above).
#[inline]
pub fn softplus<T: Real>(x: T) -> T {
    if x > c(20.0) {
        x
    } else if x >= T::zero_impl() {
        x + (-x).exp().ln_1p()
    } else {
        x.exp().ln_1p()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_values() {
        // Values of the same formulas evaluated independently (Python math, float64).
        assert!((gelu_tanh(1.0f64) - 0.841_191_990_608_276_8).abs() < 1e-12);
        assert!((gelu_tanh(-2.0f64) - (-0.045_402_305_912_224_94)).abs() < 1e-12);
        assert!((sigmoid(0.0f64) - 0.5).abs() < 1e-15);
        assert!((sigmoid(-800.0f64)).abs() < 1e-300);
        assert!((silu(2.0f64) - 1.761_594_155_955_764_6).abs() < 1e-12);
        assert!((softplus(0.0f64) - std::f64::consts::LN_2).abs() < 1e-15);
        assert!((softplus(-3.0f64) - 0.048_587_351_573_742_06).abs() < 1e-12);
        assert!((softplus(30.0f32) - 30.0).abs() < 1e-6);
    }

    #[test]
    fn tanh_exp_matches_std_tanh() {
        for i in -400..=400 {
            let u = i as f32 * 0.05;
            assert!((tanh_exp(u) - u.tanh()).abs() <= 2.5e-7, "u={u}");
            let v = u as f64;
            assert!((tanh_exp(v) - v.tanh()).abs() <= 1e-15, "u={v}");
        }
        assert_eq!(tanh_exp(100.0f32), 1.0);
        assert_eq!(tanh_exp(-100.0f32), -1.0);
    }

    #[test]
    fn gelu_grad_matches_finite_difference() {
        for &x in &[-3.0f64, -0.7, 0.0, 0.3, 1.9, 4.0] {
            let h = 1e-6;
            let fd = (gelu_tanh(x + h) - gelu_tanh(x - h)) / (2.0 * h);
            assert!((gelu_tanh_grad(x) - fd).abs() < 1e-8, "x={x}");
        }
    }
}
