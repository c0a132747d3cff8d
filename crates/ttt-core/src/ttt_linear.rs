//! TTT-Linear (Sun et al. 2024, "Learning to (Learn at Test Time)"), docs/design.md §3.4:
//! inner model `f(x; W, b) = x + LN(xW + b)`, one gradient step per control step on all
//! of the step's tokens at `W_t`, then read-out of every token with `W'`.
//!
//! Inner loss `ℓ_i = ½‖LN(x_K,i W + b) − (x_V,i − x_K,i)‖²`; update
//! `W' = W − (1/n) Σ_i η_i x_K,iᵀ g_Z,i`, `b' = b − (1/n) Σ_i η_i g_Z,i`.

use faer::{Accum, MatMut, MatRef};

use crate::error::Result;
use crate::mixer::{MixerConfig, MixerKind, TemporalMixer, check_kind, check_lens};
use crate::state::{MixerState, Pending, StateTensor};
use crate::tensor::{Matrix, Real, copy_mat, gemm, gemm_from};
use crate::ttt::{InnerNorm, TttShell, add_bias_rows, sub_row_sum, target, target_into};
use crate::weights::Weights;

/// Reusable buffers of one head's update and read-out.
#[derive(Debug, Clone, Default)]
pub struct LinWork<T> {
    z: Matrix<T>,
    tgt: Matrix<T>,
    xhat: Vec<T>,
}

/// `Z = x W + b`.
fn pre_ln<T: Real>(x: MatRef<'_, T>, w: MatRef<'_, T>, b: &[T]) -> Matrix<T> {
    let mut z = Matrix::default();
    pre_ln_into(x, w, b, &mut z);
    z
}

/// [`pre_ln`] into `z`.
fn pre_ln_into<T: Real>(x: MatRef<'_, T>, w: MatRef<'_, T>, b: &[T], z: &mut Matrix<T>) {
    if z.shape() != [x.nrows(), w.ncols()] {
        z.reset_zeros(x.nrows(), w.ncols());
    }
    gemm(z.as_mut(), Accum::Replace, x, w, T::one_impl());
    add_bias_rows(z, b);
}

/// One head's update: `W' = W − x_Kᵀ G`, `b' = b − Σ_i G_i` with `G_i = scale_i g_Z,i`
/// (`scale_i = η_i / n`), gradients at `W` (docs/design.md §3.4 hand gradient).
///
/// # Shapes: xk, xv [n, d], scale [n], w [d, d], b [d] → w_new [d, d], b_new [d]
#[allow(clippy::too_many_arguments)]
pub fn inner_update<T: Real>(
    xk: MatRef<'_, T>,
    xv: MatRef<'_, T>,
    scale: &[T],
    w: MatRef<'_, T>,
    b: &[T],
    norm: InnerNorm<'_, T>,
    w_new: MatMut<'_, T>,
    b_new: &mut [T],
) {
    inner_update_with(
        xk,
        xv,
        scale,
        w,
        b,
        norm,
        w_new,
        b_new,
        &mut LinWork::default(),
    );
}

/// [`inner_update`] with reusable buffers.
#[allow(clippy::too_many_arguments)]
pub fn inner_update_with<T: Real>(
    xk: MatRef<'_, T>,
    xv: MatRef<'_, T>,
    scale: &[T],
    w: MatRef<'_, T>,
    b: &[T],
    norm: InnerNorm<'_, T>,
    w_new: MatMut<'_, T>,
    b_new: &mut [T],
    k: &mut LinWork<T>,
) {
    pre_ln_into(xk, w, b, &mut k.z);
    target_into(xk, xv, &mut k.tgt);
    norm.backward_rows(&mut k.z, &k.tgt, scale, &mut k.xhat);
    gemm_from(w_new, w, xk.transpose(), k.z.as_ref(), T::from_f64(-1.0));
    b_new.copy_from_slice(b);
    sub_row_sum(b_new, &k.z);
}

/// One head's read-out `z_i = x_i + LN(x_i W + b)`.
///
/// # Shapes: xq [n, d], w [d, d], b [d] → out [n, d]
pub fn inner_read<T: Real>(
    xq: MatRef<'_, T>,
    w: MatRef<'_, T>,
    b: &[T],
    norm: InnerNorm<'_, T>,
    out: MatMut<'_, T>,
) {
    inner_read_with(xq, w, b, norm, out, &mut LinWork::default());
}

/// [`inner_read`] with reusable buffers.
pub fn inner_read_with<T: Real>(
    xq: MatRef<'_, T>,
    w: MatRef<'_, T>,
    b: &[T],
    norm: InnerNorm<'_, T>,
    out: MatMut<'_, T>,
    k: &mut LinWork<T>,
) {
    pre_ln_into(xq, w, b, &mut k.z);
    norm.residual_rows(&mut k.z, xq, &mut k.xhat);
    copy_mat(out, k.z.as_ref());
}

/// The weighted inner loss `Σ_i scale_i ℓ_i` whose gradient [`inner_update`] subtracts.
///
/// # Shapes: xk, xv [n, d], scale [n], w [d, d], b [d]
pub fn inner_loss<T: Real>(
    xk: MatRef<'_, T>,
    xv: MatRef<'_, T>,
    scale: &[T],
    w: MatRef<'_, T>,
    b: &[T],
    norm: InnerNorm<'_, T>,
) -> T {
    norm.loss_rows(&pre_ln(xk, w, b), &target(xk, xv), scale)
}

/// A TTT-Linear temporal mixer (weights `head.blocks.{i}.temporal.*`, docs/model.md).
#[derive(Debug, Clone)]
pub struct TttLinear {
    shell: TttShell,
    w0: Vec<f32>,
    b0: Vec<f32>,
}

impl TttLinear {
    /// Loads the slow weights and `W0 [nh, d, d]`, `b0 [nh, d]` (`base_lr` defaults to 1.0).
    pub fn load(cfg: &MixerConfig, w: &Weights) -> Result<Self> {
        let cfg = MixerConfig {
            mixer: MixerKind::TttLinear,
            ..cfg.clone()
        };
        let shell = TttShell::load(&cfg, w)?;
        let (nh, d) = (shell.n_heads, shell.head_dim);
        Ok(Self {
            w0: w.tensor("W0", &[nh, d, d]),
            b0: w.tensor("b0", &[nh, d]),
            shell,
        })
    }

    fn specs(&self) -> [(&'static str, Vec<usize>); 2] {
        let (nh, d) = (self.shell.n_heads, self.shell.head_dim);
        [("W", vec![nh, d, d]), ("b", vec![nh, d])]
    }
}

impl TemporalMixer for TttLinear {
    fn kind(&self) -> MixerKind {
        MixerKind::TttLinear
    }

    fn d_model(&self) -> usize {
        self.shell.d_model
    }

    fn new_state(&self) -> MixerState {
        let [(wn, ws), (bn, bs)] = self.specs();
        MixerState::fixed(
            MixerKind::TttLinear,
            vec![
                StateTensor {
                    name: wn,
                    shape: ws,
                    data: self.w0.clone(),
                },
                StateTensor {
                    name: bn,
                    shape: bs,
                    data: self.b0.clone(),
                },
            ],
        )
    }

    fn reset(&self, state: &mut MixerState) -> Result<()> {
        check_kind(MixerKind::TttLinear, state)?;
        let (nh, d) = (self.shell.n_heads, self.shell.head_dim);
        check_lens(state, &[nh * d * d, nh * d])?;
        let t = state.tensors_mut();
        t[0].data.copy_from_slice(&self.w0);
        t[1].data.copy_from_slice(&self.b0);
        state.mark_reset();
        Ok(())
    }

    fn decay_toward_init(&self, state: &mut MixerState, lambda: f32) -> Result<()> {
        check_kind(MixerKind::TttLinear, state)?;
        let (nh, d) = (self.shell.n_heads, self.shell.head_dim);
        check_lens(state, &[nh * d * d, nh * d])?;
        let t = state.tensors_mut();
        crate::mixer::pull_toward(&mut t[0].data, &self.w0, 1.0 - lambda);
        crate::mixer::pull_toward(&mut t[1].data, &self.b0, 1.0 - lambda);
        Ok(())
    }

    /// Update at `W_t` with all n tokens, read out with `W'`, output path (docs/model.md).
    ///
    /// # Shapes: x [n, D] → [n, D]
    fn forward_into(
        &self,
        x: &Matrix,
        state: &MixerState,
        pending: &mut Pending,
        out: &mut Matrix,
    ) -> Result<()> {
        check_kind(MixerKind::TttLinear, state)?;
        let s = &self.shell;
        let (nh, d) = (s.n_heads, s.head_dim);
        check_lens(state, &[nh * d * d, nh * d])?;
        pending.prepare_fixed(state);
        let Pending { fixed, work, .. } = pending;
        let p = &mut work.proj;
        s.project("TttLinear", x, p)?;
        let (n, d) = (x.rows(), s.head_dim);
        let st = state.tensors();
        if work.z.shape() != [n, s.d_model] {
            work.z.reset_zeros(n, s.d_model);
        }
        for h in 0..s.n_heads {
            let c = h * d;
            let (xq, xk, xv) = (
                p.q.cols_view(c, d),
                p.k.cols_view(c, d),
                p.v.cols_view(c, d),
            );
            let w = MatRef::from_row_major_slice(st[0].slice(h), d, d);
            let (pw, pb) = fixed.split_at_mut(1);
            let w_new = MatMut::from_row_major_slice_mut(pw[0].slice_mut(h), d, d);
            inner_update_with(
                xk,
                xv,
                p.scale.row(h),
                w,
                st[1].slice(h),
                s.norm(h),
                w_new,
                pb[0].slice_mut(h),
                &mut work.lin,
            );
            let w_new = MatRef::from_row_major_slice(pw[0].slice(h), d, d);
            inner_read_with(
                xq,
                w_new,
                pb[0].slice(h),
                s.norm(h),
                work.z.as_mut().subcols_mut(c, d),
                &mut work.lin,
            );
        }
        s.output(x, &mut work.z, &mut work.gate, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{RandMat, fd_check, random_weights};

    #[test]
    fn hand_gradient_matches_finite_differences_f64() {
        let mut r = RandMat::new(7);
        for &(n, d) in &[(1, 2), (3, 4), (20, 8), (5, 16)] {
            let xk = r.mat(n, d, 1.0);
            let xv = r.mat(n, d, 1.0);
            let w = r.mat(d, d, 0.5);
            let b = r.vec(d, 0.3);
            let gamma: Vec<f64> = r.vec(d, 0.3).iter().map(|v| 1.0 + v).collect();
            let beta = r.vec(d, 0.2);
            let scale: Vec<f64> = r.vec(n, 1.0).iter().map(|v| 0.1 + v.abs()).collect();
            let norm = InnerNorm {
                gamma: &gamma,
                beta: &beta,
                eps: 1e-6,
            };
            let mut w_new = Matrix::<f64>::zeros(d, d);
            let mut b_new = vec![0.0; d];
            inner_update(
                xk.as_ref(),
                xv.as_ref(),
                &scale,
                w.as_ref(),
                &b,
                norm,
                w_new.as_mut(),
                &mut b_new,
            );
            // The update subtracts the gradient: ∇ = W − W'.
            let gw: Vec<f64> = w
                .data()
                .iter()
                .zip(w_new.data())
                .map(|(a, b)| a - b)
                .collect();
            let gb: Vec<f64> = b.iter().zip(&b_new).map(|(a, b)| a - b).collect();
            let loss = |wd: &[f64], bd: &[f64]| {
                let wm = Matrix::from_vec(d, d, wd.to_vec()).unwrap();
                inner_loss(xk.as_ref(), xv.as_ref(), &scale, wm.as_ref(), bd, norm)
            };
            fd_check("W", &gw, w.data(), |p| loss(p, &b));
            fd_check("b", &gb, &b, |p| loss(w.data(), p));
        }
    }

    /// The naive reference of one step, loops only: per-token gradients at W_t,
    /// W' = W_t − (1/n) Σ η_i ∇ℓ_i, then z_i = x_Q,i + LN(x_Q,i W' + b').
    #[allow(clippy::too_many_arguments)]
    fn naive_step(
        xk: &Matrix<f64>,
        xv: &Matrix<f64>,
        xq: &Matrix<f64>,
        eta: &[f64],
        w: &Matrix<f64>,
        b: &[f64],
        g: &[f64],
        be: &[f64],
    ) -> (Matrix<f64>, Vec<f64>, Matrix<f64>) {
        let (n, d) = (xk.rows(), xk.cols());
        let ln = |z: &[f64]| -> (Vec<f64>, f64) {
            let mu = z.iter().sum::<f64>() / d as f64;
            let var = z.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / d as f64;
            let sigma = (var + 1e-6).sqrt();
            (z.iter().map(|v| (v - mu) / sigma).collect(), sigma)
        };
        let mut w_new = w.clone();
        let mut b_new = b.to_vec();
        for i in 0..n {
            let z: Vec<f64> = (0..d)
                .map(|j| b[j] + (0..d).map(|a| xk.at(i, a) * w.at(a, j)).sum::<f64>())
                .collect();
            let (xh, sigma) = ln(&z);
            let gxh: Vec<f64> = (0..d)
                .map(|j| (g[j] * xh[j] + be[j] - (xv.at(i, j) - xk.at(i, j))) * g[j])
                .collect();
            let s1: f64 = gxh.iter().sum();
            let s2: f64 = (0..d).map(|j| gxh[j] * xh[j]).sum();
            for j in 0..d {
                let gz = (d as f64 * gxh[j] - s1 - xh[j] * s2) / (d as f64 * sigma);
                b_new[j] -= eta[i] / n as f64 * gz;
                for a in 0..d {
                    w_new.row_mut(a)[j] -= eta[i] / n as f64 * xk.at(i, a) * gz;
                }
            }
        }
        let mut out = Matrix::zeros(n, d);
        for i in 0..n {
            let z: Vec<f64> = (0..d)
                .map(|j| b_new[j] + (0..d).map(|a| xq.at(i, a) * w_new.at(a, j)).sum::<f64>())
                .collect();
            let (xh, _) = ln(&z);
            for j in 0..d {
                out.row_mut(i)[j] = xq.at(i, j) + g[j] * xh[j] + be[j];
            }
        }
        (w_new, b_new, out)
    }

    #[test]
    fn update_then_read_matches_naive_loop() {
        let mut r = RandMat::new(11);
        for &(dm, nh, n) in &[(8, 2, 5), (16, 4, 20)] {
            let cfg = MixerConfig::new(MixerKind::TttLinear, dm, nh);
            let w = random_weights(&cfg, &mut r);
            let layer = w.build(|w| TttLinear::load(&cfg, w)).unwrap();
            let x = r.mat(n, dm, 1.0).cast::<f32>();
            let state = layer.new_state();
            let mut pending = Pending::new();
            let out = layer.forward(&x, &state, &mut pending).unwrap();
            let s = &layer.shell;
            let d = s.head_dim;
            let mut p = crate::ttt::Projected::default();
            s.project("t", &x, &mut p).unwrap();
            let mut z = Matrix::<f32>::zeros(n, dm);
            let mut z_old = Matrix::<f32>::zeros(n, dm);
            for h in 0..nh {
                let col = |m: &Matrix| Matrix::from_fn(n, d, |i, j| m.at(i, h * d + j) as f64);
                let eta: Vec<f64> = p
                    .scale
                    .row(h)
                    .iter()
                    .map(|v| *v as f64 * n as f64)
                    .collect();
                let w0 = Matrix::from_vec(d, d, state.tensors()[0].slice(h).to_vec())
                    .unwrap()
                    .cast::<f64>();
                let b0: Vec<f64> = state.tensors()[1]
                    .slice(h)
                    .iter()
                    .map(|v| *v as f64)
                    .collect();
                let g: Vec<f64> = s.norm(h).gamma.iter().map(|v| *v as f64).collect();
                let be: Vec<f64> = s.norm(h).beta.iter().map(|v| *v as f64).collect();
                let (wn, bn, zh) =
                    naive_step(&col(&p.k), &col(&p.v), &col(&p.q), &eta, &w0, &b0, &g, &be);
                let got_w = pending.tensor("W").unwrap().slice(h);
                let got_b = pending.tensor("b").unwrap().slice(h);
                for (a, b) in got_w.iter().zip(wn.data()) {
                    assert!((*a as f64 - b).abs() < 1e-5, "W' {a} vs {b}");
                }
                for (a, b) in got_b.iter().zip(&bn) {
                    assert!((*a as f64 - b).abs() < 1e-5, "b' {a} vs {b}");
                }
                // The update must be visible (non-trivial test).
                assert!(wn.max_abs_diff(&w0).unwrap() > 1e-4);
                for i in 0..n {
                    for j in 0..d {
                        z.row_mut(i)[h * d + j] = zh.at(i, j) as f32;
                    }
                }
                let (_, _, zh_old) = naive_step(
                    &col(&p.k),
                    &col(&p.v),
                    &col(&p.q),
                    &vec![0.0; n],
                    &w0,
                    &b0,
                    &g,
                    &be,
                );
                for i in 0..n {
                    for j in 0..d {
                        z_old.row_mut(i)[h * d + j] = zh_old.at(i, j) as f32;
                    }
                }
            }
            let want = s.output_owned(&x, z).unwrap();
            let with_old = s.output_owned(&x, z_old).unwrap();
            assert!(out.max_abs_diff(&want).unwrap() < 1e-4);
            // Reading out with W_t instead of W' gives something else.
            assert!(out.max_abs_diff(&with_old).unwrap() > 1e-3);
        }
    }
}
