//! The tanh gate of the temporal branch (docs/design.md §3.3): `h ← h + tanh(α) ⊙ branch`,
//! `α ∈ R^D` (`head.blocks.{i}.gate_alpha`), initialised small (0.1) or 0 (silent).

use crate::error::{Error, Result};
use crate::tensor::Matrix;
use crate::weights::Weights;

/// `tanh(α) ⊙ x` per channel.
#[derive(Debug, Clone)]
pub struct Gate {
    alpha: Vec<f32>,
    tanh_alpha: Vec<f32>,
}

impl Gate {
    /// From `α [D]`.
    pub fn new(alpha: Vec<f32>) -> Self {
        let tanh_alpha = alpha.iter().map(|a| a.tanh()).collect();
        Self { alpha, tanh_alpha }
    }

    /// Loads `gate_alpha [d_model]` under `w`'s prefix (the block).
    pub fn load(w: &Weights, d_model: usize) -> Result<Self> {
        Ok(Self::new(w.vector("gate_alpha", d_model)))
    }

    /// α.
    pub fn alpha(&self) -> &[f32] {
        &self.alpha
    }

    fn check(&self, op: &str, x: &Matrix) -> Result<()> {
        if x.cols() != self.alpha.len() {
            return Err(Error::shape(
                op,
                format!("[n, {}]", self.alpha.len()),
                &x.shape(),
            ));
        }
        Ok(())
    }

    /// `tanh(α) ⊙ x`.
    ///
    /// # Shapes: x [n, D] → [n, D]
    pub fn forward(&self, x: &Matrix) -> Result<Matrix> {
        self.check("Gate input", x)?;
        let mut out = x.clone();
        for i in 0..out.rows() {
            for (v, t) in out.row_mut(i).iter_mut().zip(&self.tanh_alpha) {
                *v *= t;
            }
        }
        Ok(out)
    }

    /// `h ← h + tanh(α) ⊙ branch` (the block's residual add).
    ///
    /// # Shapes: h [n, D], branch [n, D]
    pub fn add_to(&self, h: &mut Matrix, branch: &Matrix) -> Result<()> {
        self.check("Gate residual h", h)?;
        if branch.shape() != h.shape() {
            return Err(Error::shape(
                "Gate branch",
                format!("{:?}", h.shape()),
                &branch.shape(),
            ));
        }
        for i in 0..h.rows() {
            for ((v, b), t) in h
                .row_mut(i)
                .iter_mut()
                .zip(branch.row(i))
                .zip(&self.tanh_alpha)
            {
                *v += t * b;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gate_scales_per_channel_and_zero_is_silent() {
        let g = Gate::new(vec![0.0, 0.5, -1.0]);
        let x = Matrix::from_vec(2, 3, vec![1.0, 2.0, 3.0, -1.0, 0.0, 4.0]).unwrap();
        let y = g.forward(&x).unwrap();
        assert_eq!(y.at(0, 0), 0.0);
        assert!((y.at(0, 1) - 2.0 * 0.5f32.tanh()).abs() < 1e-7);
        assert!((y.at(1, 2) - 4.0 * (-1.0f32).tanh()).abs() < 1e-7);
        let mut h = Matrix::zeros(2, 3);
        g.add_to(&mut h, &x).unwrap();
        assert_eq!(h, y);
        assert!(g.forward(&Matrix::zeros(1, 4)).is_err());
        assert!(g.add_to(&mut h, &Matrix::zeros(1, 3)).is_err());
    }
}
