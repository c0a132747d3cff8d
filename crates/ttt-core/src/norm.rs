//! `LayerNorm` and `RmsNorm` over the last axis (docs/model.md: ε = 1e-6, biased variance).

use crate::error::{Error, Result};
use crate::tensor::{Matrix, Real};
use crate::weights::Weights;

/// Default ε of every norm in the model.
pub const LN_EPS: f32 = 1e-6;

/// Normalises one row: `out = (x − μ)/σ`, `σ = sqrt(mean((x−μ)²) + ε)`; returns `1/σ`.
#[inline]
pub fn normalize_row<T: Real>(x: &[T], out: &mut [T], eps: T) -> T {
    let n = T::from_f64(x.len() as f64);
    let mut mean = T::zero_impl();
    for &v in x {
        mean += v;
    }
    mean /= n;
    let mut var = T::zero_impl();
    for &v in x {
        let c = v - mean;
        var += c * c;
    }
    var /= n;
    let inv = T::one_impl() / (var + eps).sqrt();
    for (o, &v) in out.iter_mut().zip(x) {
        *o = (v - mean) * inv;
    }
    inv
}

/// LayerNorm over the last axis, with or without affine `(weight, bias)`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    dim: usize,
    eps: f32,
    affine: Option<(Vec<f32>, Vec<f32>)>,
}

impl LayerNorm {
    /// An affine LayerNorm from `weight` and `bias` `[dim]`.
    pub fn new(weight: Vec<f32>, bias: Vec<f32>, eps: f32) -> Result<Self> {
        if weight.len() != bias.len() {
            return Err(Error::shape(
                "LayerNorm.bias",
                format!("[{}]", weight.len()),
                &[bias.len()],
            ));
        }
        Ok(Self {
            dim: weight.len(),
            eps,
            affine: Some((weight, bias)),
        })
    }

    /// A LayerNorm without parameters (AdaLN's LN₀).
    pub fn no_affine(dim: usize, eps: f32) -> Self {
        Self {
            dim,
            eps,
            affine: None,
        }
    }

    /// Loads `{prefix}.weight` and `{prefix}.bias` `[dim]`.
    pub fn load(w: &Weights, dim: usize, eps: f32) -> Result<Self> {
        Self::new(w.vector("weight", dim), w.vector("bias", dim), eps)
    }

    /// Normalised width.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// # Shapes: x [n, dim] → [n, dim]
    pub fn forward(&self, x: &Matrix) -> Result<Matrix> {
        let mut out = x.clone();
        self.forward_inplace(&mut out)?;
        Ok(out)
    }

    /// In place.
    ///
    /// # Shapes: x [n, dim] → [n, dim]
    pub fn forward_inplace(&self, x: &mut Matrix) -> Result<()> {
        if x.cols() != self.dim {
            return Err(Error::shape(
                "LayerNorm input",
                format!("[n, {}]", self.dim),
                &x.shape(),
            ));
        }
        let nf = self.dim as f32;
        for i in 0..x.rows() {
            let out = x.row_mut(i);
            // normalize_row's arithmetic, in place.
            let mean = out.iter().sum::<f32>() / nf;
            let var = out.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / nf;
            let inv = 1.0 / (var + self.eps).sqrt();
            for v in out.iter_mut() {
                *v = (*v - mean) * inv;
            }
            if let Some((g, b)) = &self.affine {
                for ((o, g), b) in out.iter_mut().zip(g).zip(b) {
                    *o = *o * g + b;
                }
            }
        }
        Ok(())
    }
}

/// RMSNorm: `x / sqrt(mean(x²) + ε) · weight`.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Vec<f32>,
    eps: f32,
}

impl RmsNorm {
    /// From `weight` `[dim]`.
    pub fn new(weight: Vec<f32>, eps: f32) -> Self {
        Self { weight, eps }
    }

    /// Loads `{prefix}.weight` `[dim]`.
    pub fn load(w: &Weights, dim: usize, eps: f32) -> Result<Self> {
        Ok(Self::new(w.vector("weight", dim), eps))
    }

    /// Normalised width.
    pub fn dim(&self) -> usize {
        self.weight.len()
    }

    /// The weight `[dim]`.
    pub fn weight(&self) -> &[f32] {
        &self.weight
    }

    /// Normalises one row in place (`row.len() == dim`, checked by callers).
    #[inline]
    pub fn apply_row(&self, row: &mut [f32]) {
        let ms = row.iter().map(|v| v * v).sum::<f32>() / row.len().max(1) as f32;
        let inv = 1.0 / (ms + self.eps).sqrt();
        for (v, g) in row.iter_mut().zip(&self.weight) {
            *v *= inv * g;
        }
    }

    /// # Shapes: x [n, dim] → [n, dim]
    pub fn forward(&self, x: &Matrix) -> Result<Matrix> {
        if x.cols() != self.dim() {
            return Err(Error::shape(
                "RmsNorm input",
                format!("[n, {}]", self.dim()),
                &x.shape(),
            ));
        }
        let mut out = x.clone();
        for i in 0..out.rows() {
            self.apply_row(out.row_mut(i));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_matches_definition() {
        let x = Matrix::from_vec(1, 4, vec![1.0, 2.0, 3.0, 6.0]).unwrap();
        let ln = LayerNorm::new(vec![2.0; 4], vec![1.0; 4], 1e-6).unwrap();
        let y = ln.forward(&x).unwrap();
        let mean = 3.0f32;
        let var = (4.0 + 1.0 + 0.0 + 9.0) / 4.0;
        for j in 0..4 {
            let want = (x.at(0, j) - mean) / (var + 1e-6f32).sqrt() * 2.0 + 1.0;
            assert!((y.at(0, j) - want).abs() < 1e-6);
        }
        assert!(ln.forward(&Matrix::zeros(2, 3)).is_err());
        let plain = LayerNorm::no_affine(4, 1e-6).forward(&x).unwrap();
        assert!((plain.data().iter().sum::<f32>()).abs() < 1e-5);
    }

    #[test]
    fn rms_norm_matches_definition() {
        let x = Matrix::from_vec(1, 2, vec![3.0, 4.0]).unwrap();
        let y = RmsNorm::new(vec![1.0, 0.5], 1e-6).forward(&x).unwrap();
        let r = (12.5f32 + 1e-6).sqrt();
        assert!((y.at(0, 0) - 3.0 / r).abs() < 1e-6);
        assert!((y.at(0, 1) - 2.0 / r).abs() < 1e-6);
        assert!(RmsNorm::new(vec![1.0; 3], 1e-6).forward(&x).is_err());
    }
}
