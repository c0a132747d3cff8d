//! Input embeddings of the head (docs/model.md "Action head"): the sinusoidal τ
//! embedding, `time_mlp`, `state_mlp`, `action_in`.

use ttt_core::activation::silu;
use ttt_core::{Linear, Matrix, Weights};

use crate::error::Result;

/// Sinusoidal embedding of τ: `half = dim/2`, `f_j = exp(−ln(10000)·j/half)`,
/// `arg_j = 1000·τ·f_j`, `emb = [cos(arg), sin(arg)]` (float32, as PyTorch computes it).
///
/// # Shapes: τ scalar → out [dim]
pub fn sinusoidal_into(tau: f32, out: &mut [f32]) {
    let half = out.len() / 2;
    let ln = 10000.0f64.ln() as f32;
    for j in 0..half {
        let f = (-ln * j as f32 / half as f32).exp();
        let arg = 1000.0f32 * tau * f;
        out[j] = arg.cos();
        out[half + j] = arg.sin();
    }
}

/// `silu` applied in place to every element.
pub fn silu_inplace(x: &mut Matrix) {
    for v in x.data_mut() {
        *v = silu(*v);
    }
}

/// `head.time_mlp`: `c = fc2(silu(fc1(sinus(τ))))`, fc1, fc2 `[D, D]`.
#[derive(Debug, Clone)]
pub struct TimeMlp {
    fc1: Linear,
    fc2: Linear,
}

impl TimeMlp {
    /// Loads `fc1`, `fc2` under `w` (`head.time_mlp`).
    pub fn load(w: &Weights, d_model: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::load(&w.pp("fc1"), d_model, d_model, true)?,
            fc2: Linear::load(&w.pp("fc2"), d_model, d_model, true)?,
        })
    }

    /// # Shapes: τ scalar → c [1, D]
    pub fn forward(&self, tau: f32) -> Result<Matrix> {
        let mut e = Matrix::zeros(1, self.fc1.in_dim());
        sinusoidal_into(tau, e.row_mut(0));
        let mut h = self.fc1.forward(&e)?;
        silu_inplace(&mut h);
        Ok(self.fc2.forward(&h)?)
    }
}

/// `head.state_mlp`: the state token `fc2(silu(fc1(q̂)))`, fc1 `[D, S]`, fc2 `[D, D]`.
#[derive(Debug, Clone)]
pub struct StateMlp {
    fc1: Linear,
    fc2: Linear,
}

impl StateMlp {
    /// Loads `fc1`, `fc2` under `w` (`head.state_mlp`).
    pub fn load(w: &Weights, state_dim: usize, d_model: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::load(&w.pp("fc1"), state_dim, d_model, true)?,
            fc2: Linear::load(&w.pp("fc2"), d_model, d_model, true)?,
        })
    }

    /// # Shapes: q̂ [1, S] (normalized) → [1, D]
    pub fn forward(&self, q: &Matrix) -> Result<Matrix> {
        let (mut h, mut out) = (Matrix::default(), Matrix::default());
        self.forward_into(q, &mut h, &mut out)?;
        Ok(out)
    }

    /// [`StateMlp::forward`] into `out`, with `h` the hidden buffer.
    pub fn forward_into(&self, q: &Matrix, h: &mut Matrix, out: &mut Matrix) -> Result<()> {
        self.fc1.forward_into(q, h)?;
        silu_inplace(h);
        Ok(self.fc2.forward_into(h, out)?)
    }
}

/// `head.action_in`: action tokens `fc3(silu(fc2([fc1(x_τ); sinus(τ)])))`, fc1 `[D, A]`,
/// fc2 `[D, 2D]`, fc3 `[D, D]` (`action_pos` is added by the head).
#[derive(Debug, Clone)]
pub struct ActionIn {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

/// Reusable buffers of [`ActionIn::forward_into`].
#[derive(Debug, Clone, Default)]
pub struct ActionInScratch {
    a: Matrix,
    cat: Matrix,
    h: Matrix,
}

impl ActionIn {
    /// Loads `fc1`, `fc2`, `fc3` under `w` (`head.action_in`).
    pub fn load(w: &Weights, action_dim: usize, d_model: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::load(&w.pp("fc1"), action_dim, d_model, true)?,
            fc2: Linear::load(&w.pp("fc2"), 2 * d_model, d_model, true)?,
            fc3: Linear::load(&w.pp("fc3"), d_model, d_model, true)?,
        })
    }

    /// `sinus` is the τ embedding `[D]` (shared by all H tokens).
    ///
    /// # Shapes: x_τ [H, A], sinus [D] → out [H, D]
    pub fn forward_into(
        &self,
        x: &Matrix,
        sinus: &[f32],
        out: &mut Matrix,
        s: &mut ActionInScratch,
    ) -> Result<()> {
        let d = self.fc3.out_dim();
        self.fc1.forward_into(x, &mut s.a)?;
        if s.cat.shape() != [x.rows(), 2 * d] {
            s.cat.reset_zeros(x.rows(), 2 * d);
        }
        for i in 0..x.rows() {
            let row = s.cat.row_mut(i);
            row[..d].copy_from_slice(s.a.row(i));
            row[d..].copy_from_slice(sinus);
        }
        self.fc2.forward_into(&s.cat, &mut s.h)?;
        silu_inplace(&mut s.h);
        self.fc3.forward_into(&s.h, out)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinusoid_matches_definition() {
        let mut e = vec![0.0f32; 8];
        sinusoidal_into(0.25, &mut e);
        for j in 0..4 {
            let f = (-(10000.0f64).ln() * j as f64 / 4.0).exp();
            let arg = 1000.0 * 0.25 * f;
            assert!((e[j] as f64 - arg.cos()).abs() < 1e-4, "cos {j}");
            assert!((e[4 + j] as f64 - arg.sin()).abs() < 1e-4, "sin {j}");
        }
        sinusoidal_into(0.0, &mut e);
        assert_eq!(e, [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
    }
}
