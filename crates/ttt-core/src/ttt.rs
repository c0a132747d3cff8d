//! Parts shared by the two TTT layers (docs/design.md §3.4, docs/model.md "TTT"): the slow
//! projections, the per-token inner learning rate, the inner LayerNorm's forward and
//! hand backward, and the output path `o_proj(post_norm(z) ⊙ silu(g_proj(x)))`.

use faer::MatRef;

use crate::activation::{sigmoid, silu};
use crate::error::Result;
use crate::linear::Linear;
use crate::mixer::{MixerConfig, check_input};
use crate::norm::{LayerNorm, normalize_row};
use crate::tensor::{Matrix, Real};
use crate::weights::Weights;

/// The inner LayerNorm of one head: γ, β `[d]`, ε.
#[derive(Debug, Clone, Copy)]
pub struct InnerNorm<'a, T> {
    /// γ `[d]`.
    pub gamma: &'a [T],
    /// β `[d]`.
    pub beta: &'a [T],
    /// ε.
    pub eps: T,
}

impl<T: Real> InnerNorm<'_, T> {
    /// Turns each row `z_i = g(x_K,i)` into `g_Z,i = (η_i/n) ∂ℓ_i/∂Z_i` in place, with
    /// `ℓ_i = ½‖LN(z_i) − target_i‖²` (docs/design.md §3.4 hand gradient):
    /// `g_x̂ = (y − target) ⊙ γ`, `g_Z = (1/(d σ)) (d g_x̂ − Σ g_x̂ − x̂ Σ g_x̂ x̂)`.
    /// `scale[i] = η_i / n` multiplies row i.
    ///
    /// # Shapes: z [n, d], target [n, d], scale [n]
    pub fn backward_rows(
        &self,
        z: &mut Matrix<T>,
        target: &Matrix<T>,
        scale: &[T],
        xhat: &mut Vec<T>,
    ) {
        let d = z.cols();
        let df = T::from_f64(d as f64);
        xhat.resize(d, T::zero_impl());
        for i in 0..z.rows() {
            let inv = normalize_row(z.row(i), xhat, self.eps);
            let t = target.row(i);
            let g = z.row_mut(i);
            let (mut s1, mut s2) = (T::zero_impl(), T::zero_impl());
            for j in 0..d {
                let y = self.gamma[j] * xhat[j] + self.beta[j];
                let gx = (y - t[j]) * self.gamma[j];
                g[j] = gx;
                s1 += gx;
                s2 += gx * xhat[j];
            }
            let c = scale[i] * inv / df;
            for j in 0..d {
                g[j] = c * (df * g[j] - s1 - xhat[j] * s2);
            }
        }
    }

    /// `Σ_i scale_i · ½‖LN(z_i) − target_i‖²` (the weighted inner loss; for tests).
    ///
    /// # Shapes: z [n, d], target [n, d], scale [n]
    pub fn loss_rows(&self, z: &Matrix<T>, target: &Matrix<T>, scale: &[T]) -> T {
        let mut xhat = vec![T::zero_impl(); z.cols()];
        let mut total = T::zero_impl();
        for i in 0..z.rows() {
            normalize_row(z.row(i), &mut xhat, self.eps);
            let mut l = T::zero_impl();
            for (j, &x) in xhat.iter().enumerate() {
                let r = self.gamma[j] * x + self.beta[j] - target.at(i, j);
                l += r * r;
            }
            total += scale[i] * T::from_f64(0.5) * l;
        }
        total
    }

    /// `z_i ← x_i + LN(z_i)` in place (the inner model's residual read-out).
    ///
    /// # Shapes: z [n, d], x [n, d]
    pub fn residual_rows(&self, z: &mut Matrix<T>, x: MatRef<'_, T>, xhat: &mut Vec<T>) {
        let d = z.cols();
        xhat.resize(d, T::zero_impl());
        for i in 0..z.rows() {
            normalize_row(z.row(i), xhat, self.eps);
            let row = z.row_mut(i);
            for j in 0..d {
                row[j] = x[(i, j)] + self.gamma[j] * xhat[j] + self.beta[j];
            }
        }
    }
}

/// `x_V − x_K`, the inner model's reconstruction target.
///
/// # Shapes: xk, xv [n, d] → [n, d]
pub fn target<T: Real>(xk: MatRef<'_, T>, xv: MatRef<'_, T>) -> Matrix<T> {
    let mut t = Matrix::default();
    target_into(xk, xv, &mut t);
    t
}

/// [`target`] into `out`, reusing its buffer.
pub fn target_into<T: Real>(xk: MatRef<'_, T>, xv: MatRef<'_, T>, out: &mut Matrix<T>) {
    let (n, d) = (xk.nrows(), xk.ncols());
    if out.shape() != [n, d] {
        out.reset_zeros(n, d);
    }
    for i in 0..n {
        let row = out.row_mut(i);
        for j in 0..d {
            row[j] = xv[(i, j)] - xk[(i, j)];
        }
    }
}

/// `z ← z + 1·bᵀ` (a bias added to every row).
pub fn add_bias_rows<T: Real>(z: &mut Matrix<T>, b: &[T]) {
    for i in 0..z.rows() {
        for (v, &bj) in z.row_mut(i).iter_mut().zip(b) {
            *v += bj;
        }
    }
}

/// `b ← b − Σ_i g_i` (the bias update from scaled per-token gradients).
pub fn sub_row_sum<T: Real>(b: &mut [T], g: &Matrix<T>) {
    for i in 0..g.rows() {
        for (bj, &gj) in b.iter_mut().zip(g.row(i)) {
            *bj -= gj;
        }
    }
}

/// One step's projections: per-head inputs of the inner model and the inner rates.
#[derive(Debug, Clone, Default)]
pub(crate) struct Projected {
    pub q: Matrix,
    pub k: Matrix,
    pub v: Matrix,
    /// `η_i,h / n`, `[nh, n]` (row h = head h).
    pub scale: Matrix,
    /// `lr_proj(x)` `[n, nh]` (buffer).
    pub lr: Matrix,
}

/// The slow weights around a TTT inner model.
#[derive(Debug, Clone)]
pub(crate) struct TttShell {
    pub d_model: usize,
    pub n_heads: usize,
    pub head_dim: usize,
    pub base_lr: f32,
    pub qk_l2: bool,
    pub eps: f32,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    lr_proj: Linear,
    /// γ, β per head, `[nh·d]` row-major `[nh, d]`.
    pub norm_w: Vec<f32>,
    pub norm_b: Vec<f32>,
    post_norm: LayerNorm,
    g_proj: Option<Linear>,
    o_proj: Linear,
}

impl TttShell {
    pub fn load(cfg: &MixerConfig, w: &Weights) -> Result<Self> {
        let d = cfg.head_dim()?;
        let (dm, nh) = (cfg.d_model, cfg.n_heads);
        Ok(Self {
            d_model: dm,
            n_heads: nh,
            head_dim: d,
            base_lr: cfg.base_lr(),
            qk_l2: cfg.ttt_qk_l2_norm,
            eps: cfg.ln_eps,
            q_proj: Linear::load(&w.pp("q_proj"), dm, dm, false)?,
            k_proj: Linear::load(&w.pp("k_proj"), dm, dm, false)?,
            v_proj: Linear::load(&w.pp("v_proj"), dm, dm, false)?,
            lr_proj: Linear::load(&w.pp("lr_proj"), dm, nh, true)?,
            norm_w: w.tensor("ttt_norm.weight", &[nh, d]),
            norm_b: w.tensor("ttt_norm.bias", &[nh, d]),
            post_norm: LayerNorm::load(&w.pp("post_norm"), dm, cfg.ln_eps)?,
            g_proj: if cfg.ttt_use_gate {
                Some(Linear::load(&w.pp("g_proj"), dm, dm, false)?)
            } else {
                None
            },
            o_proj: Linear::load(&w.pp("o_proj"), dm, dm, false)?,
        })
    }

    /// The inner norm of head `h`.
    pub fn norm(&self, h: usize) -> InnerNorm<'_, f32> {
        let d = self.head_dim;
        InnerNorm {
            gamma: &self.norm_w[h * d..(h + 1) * d],
            beta: &self.norm_b[h * d..(h + 1) * d],
            eps: self.eps,
        }
    }

    /// q, k, v (L2-normalised per head if configured) and `η_i,h / n`.
    ///
    /// # Shapes: x [n, D] → q, k, v [n, D], scale [nh, n]
    pub fn project(&self, op: &str, x: &Matrix, p: &mut Projected) -> Result<()> {
        check_input(op, x, self.d_model)?;
        self.q_proj.forward_into(x, &mut p.q)?;
        self.k_proj.forward_into(x, &mut p.k)?;
        self.v_proj.forward_into(x, &mut p.v)?;
        if self.qk_l2 {
            l2norm_heads(&mut p.q, self.n_heads, self.eps);
            l2norm_heads(&mut p.k, self.n_heads, self.eps);
        }
        // η_i,h = base_lr · sigmoid(w_h·x_i + b_h) / d; the update takes the mean over
        // the n tokens, so store η/n.
        self.lr_proj.forward_into(x, &mut p.lr)?;
        let n = x.rows();
        let c = self.base_lr / (self.head_dim as f32 * n as f32);
        if p.scale.shape() != [self.n_heads, n] {
            p.scale.reset_zeros(self.n_heads, n);
        }
        for i in 0..n {
            for h in 0..self.n_heads {
                p.scale.row_mut(h)[i] = c * sigmoid(p.lr.at(i, h));
            }
        }
        Ok(())
    }

    /// `o_proj(post_norm(z) ⊙ silu(g_proj(x)))` (or without the gate).
    ///
    /// # Shapes: x [n, D], z [n, D] → [n, D]
    pub fn output(
        &self,
        x: &Matrix,
        z: &mut Matrix,
        gate: &mut Matrix,
        out: &mut Matrix,
    ) -> Result<()> {
        self.post_norm.forward_inplace(z)?;
        if let Some(g) = &self.g_proj {
            g.forward_into(x, gate)?;
            for (v, &gv) in z.data_mut().iter_mut().zip(gate.data()) {
                *v *= silu(gv);
            }
        }
        self.o_proj.forward_into(z, out)
    }
}

#[cfg(test)]
impl TttShell {
    /// [`TttShell::output`] with fresh buffers.
    pub fn output_owned(&self, x: &Matrix, mut z: Matrix) -> Result<Matrix> {
        let (mut gate, mut out) = (Matrix::default(), Matrix::default());
        self.output(x, &mut z, &mut gate, &mut out)?;
        Ok(out)
    }
}

/// `l2norm(x) = x / sqrt(Σ x² + ε)` over each head's d columns (docs/model.md).
///
/// # Shapes: x [n, nh·d] → same
pub fn l2norm_heads(x: &mut Matrix, n_heads: usize, eps: f32) {
    let d = x.cols() / n_heads.max(1);
    for i in 0..x.rows() {
        for chunk in x.row_mut(i).chunks_exact_mut(d.max(1)) {
            let inv = 1.0 / (chunk.iter().map(|v| v * v).sum::<f32>() + eps).sqrt();
            for v in chunk {
                *v *= inv;
            }
        }
    }
}
