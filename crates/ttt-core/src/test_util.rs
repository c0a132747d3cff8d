//! Test helpers: random f64 matrices, finite-difference checks, random layer weights.

use crate::init::{SplitMix64, random_mixer_weights};
use crate::mixer::MixerConfig;
use crate::tensor::Matrix;
use crate::weights::Weights;

pub struct RandMat(pub SplitMix64);

impl RandMat {
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }
    pub fn mat(&mut self, r: usize, c: usize, scale: f64) -> Matrix<f64> {
        Matrix::from_fn(r, c, |_, _| self.0.uniform() * scale)
    }
    pub fn vec(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n).map(|_| self.0.uniform() * scale).collect()
    }
}

/// Central differences of `f` at `params` against `grad`: relative error (2-norm) ≤ 1e-6.
/// The 5-point stencil (error O(h⁴)) with h = 1e-3 keeps both truncation and rounding
/// far below the tolerance even where the gradient is small.
pub fn fd_check(name: &str, grad: &[f64], params: &[f64], f: impl Fn(&[f64]) -> f64) {
    let h = 1e-3;
    let mut p = params.to_vec();
    let mut fd = vec![0.0; p.len()];
    for k in 0..p.len() {
        let x = p[k];
        let mut at = |dx: f64| {
            p[k] = x + dx;
            f(&p)
        };
        let (f2, f1, m1, m2) = (at(2.0 * h), at(h), at(-h), at(-2.0 * h));
        p[k] = x;
        fd[k] = (-f2 + 8.0 * f1 - 8.0 * m1 + m2) / (12.0 * h);
    }
    let diff: f64 = grad
        .iter()
        .zip(&fd)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f64>()
        .sqrt();
    let norm: f64 = fd.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(
        norm > 1e-8,
        "{name}: gradient vanishes, test would be vacuous"
    );
    let rel = diff / norm;
    assert!(
        rel <= 1e-6,
        "{name}: relative error {rel:e} (|fd| = {norm:e})"
    );
}

/// Random weights for `cfg` at the root prefix.
pub fn random_weights(cfg: &MixerConfig, r: &mut RandMat) -> Weights {
    Weights::new(random_mixer_weights(cfg, "", r.0.next_u64()).unwrap())
}
