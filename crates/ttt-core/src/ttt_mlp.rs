//! TTT-MLP (Sun et al. 2024), docs/design.md §3.4: inner model
//! `f(x) = x + LN(gelu_tanh(x W1 + b1) W2 + b2)`, hidden 4d, one gradient step per control
//! step on all of the step's tokens at `W_t`, read-out of every token with `W'`.
//!
//! Hand gradient: `g_Z2` as for TTT-Linear (LN backward), then
//! `∇W2 = Aᵀ g_Z2`, `∇b2 = g_Z2`, `g_Z1 = (g_Z2 W2ᵀ) ⊙ gelu'(Z1)`, `∇W1 = x_Kᵀ g_Z1`,
//! `∇b1 = g_Z1`, with `A = gelu_tanh(Z1)`, all at `W_t`; each term weighted by `η_i / n`.

use faer::{Accum, MatMut, MatRef};

use crate::error::{Error, Result};
use crate::mixer::{MixerConfig, MixerKind, TemporalMixer, check_kind, check_lens};
use crate::state::{MixerState, Pending, StateTensor};
use crate::tensor::{Matrix, Real, copy_mat, gemm, gemm_from};
use crate::ttt::{InnerNorm, TttShell, add_bias_rows, sub_row_sum, target, target_into};
use crate::weights::Weights;

/// One head's fast weights (views): `W1 [d, 4d], b1 [4d], W2 [4d, d], b2 [d]`.
#[derive(Debug, Clone, Copy)]
pub struct MlpWeights<'a, T> {
    /// `W1 [d, 4d]`.
    pub w1: MatRef<'a, T>,
    /// `b1 [4d]`.
    pub b1: &'a [T],
    /// `W2 [4d, d]`.
    pub w2: MatRef<'a, T>,
    /// `b2 [d]`.
    pub b2: &'a [T],
}

/// One head's updated fast weights (outputs of [`inner_update`]).
#[derive(Debug)]
pub struct MlpWeightsMut<'a, T> {
    /// `W1' [d, 4d]`.
    pub w1: MatMut<'a, T>,
    /// `b1' [4d]`.
    pub b1: &'a mut [T],
    /// `W2' [4d, d]`.
    pub w2: MatMut<'a, T>,
    /// `b2' [d]`.
    pub b2: &'a mut [T],
}

/// Reusable buffers of one head's update and read-out.
#[derive(Debug, Clone, Default)]
pub struct MlpWork<T> {
    z1: Matrix<T>,
    a: Matrix<T>,
    z2: Matrix<T>,
    g1: Matrix<T>,
    tgt: Matrix<T>,
    xhat: Vec<T>,
}

/// `Z1 = x W1 + b1`, `A = gelu(Z1)`, `Z2 = A W2 + b2` into the buffers.
fn hidden_into<T: Real>(
    x: MatRef<'_, T>,
    w: &MlpWeights<'_, T>,
    z1: &mut Matrix<T>,
    a: &mut Matrix<T>,
    z2: &mut Matrix<T>,
) {
    let n = x.nrows();
    if z1.shape() != [n, w.w1.ncols()] {
        z1.reset_zeros(n, w.w1.ncols());
    }
    gemm(z1.as_mut(), Accum::Replace, x, w.w1, T::one_impl());
    add_bias_rows(z1, w.b1);
    a.clone_from(z1);
    T::gelu_tanh_slice(a.data_mut());
    if z2.shape() != [n, w.w2.ncols()] {
        z2.reset_zeros(n, w.w2.ncols());
    }
    gemm(z2.as_mut(), Accum::Replace, a.as_ref(), w.w2, T::one_impl());
    add_bias_rows(z2, w.b2);
}

/// One head's update: every fast tensor `P' = P − Σ_i (η_i/n) ∇_P ℓ_i`, gradients at `W_t`.
///
/// # Shapes: xk, xv [n, d], scale [n]; weights as [`MlpWeights`] → out the same shapes
pub fn inner_update<T: Real>(
    xk: MatRef<'_, T>,
    xv: MatRef<'_, T>,
    scale: &[T],
    w: &MlpWeights<'_, T>,
    norm: InnerNorm<'_, T>,
    out: MlpWeightsMut<'_, T>,
) {
    inner_update_with(xk, xv, scale, w, norm, out, &mut MlpWork::default());
}

/// [`inner_update`] with reusable buffers.
pub fn inner_update_with<T: Real>(
    xk: MatRef<'_, T>,
    xv: MatRef<'_, T>,
    scale: &[T],
    w: &MlpWeights<'_, T>,
    norm: InnerNorm<'_, T>,
    out: MlpWeightsMut<'_, T>,
    k: &mut MlpWork<T>,
) {
    hidden_into(xk, w, &mut k.z1, &mut k.a, &mut k.z2);
    let g2 = &mut k.z2;
    // g2 ← diag(η/n) g_Z2
    target_into(xk, xv, &mut k.tgt);
    norm.backward_rows(g2, &k.tgt, scale, &mut k.xhat);
    // g1 ← (g2 W2ᵀ) ⊙ gelu'(Z1), reusing z1's buffer for gelu'
    T::gelu_tanh_grad_slice(k.z1.data_mut());
    if k.g1.shape() != k.z1.shape() {
        k.g1.reset_zeros(k.z1.rows(), k.z1.cols());
    }
    gemm(
        k.g1.as_mut(),
        Accum::Replace,
        g2.as_ref(),
        w.w2.transpose(),
        T::one_impl(),
    );
    for (g, d) in k.g1.data_mut().iter_mut().zip(k.z1.data()) {
        *g *= *d;
    }
    let minus = T::from_f64(-1.0);
    let MlpWeightsMut { w1, b1, w2, b2 } = out;
    gemm_from(w2, w.w2, k.a.as_ref().transpose(), g2.as_ref(), minus);
    b2.copy_from_slice(w.b2);
    sub_row_sum(b2, g2);
    gemm_from(w1, w.w1, xk.transpose(), k.g1.as_ref(), minus);
    b1.copy_from_slice(w.b1);
    sub_row_sum(b1, &k.g1);
}

/// One head's read-out `z_i = x_i + LN(gelu(x_i W1 + b1) W2 + b2)`.
///
/// # Shapes: xq [n, d] → out [n, d]
pub fn inner_read<T: Real>(
    xq: MatRef<'_, T>,
    w: &MlpWeights<'_, T>,
    norm: InnerNorm<'_, T>,
    out: MatMut<'_, T>,
) {
    inner_read_with(xq, w, norm, out, &mut MlpWork::default());
}

/// [`inner_read`] with reusable buffers.
pub fn inner_read_with<T: Real>(
    xq: MatRef<'_, T>,
    w: &MlpWeights<'_, T>,
    norm: InnerNorm<'_, T>,
    out: MatMut<'_, T>,
    k: &mut MlpWork<T>,
) {
    hidden_into(xq, w, &mut k.z1, &mut k.a, &mut k.z2);
    norm.residual_rows(&mut k.z2, xq, &mut k.xhat);
    copy_mat(out, k.z2.as_ref());
}

/// The weighted inner loss `Σ_i scale_i ℓ_i` whose gradient [`inner_update`] subtracts.
///
/// # Shapes: xk, xv [n, d], scale [n]
pub fn inner_loss<T: Real>(
    xk: MatRef<'_, T>,
    xv: MatRef<'_, T>,
    scale: &[T],
    w: &MlpWeights<'_, T>,
    norm: InnerNorm<'_, T>,
) -> T {
    let mut k = MlpWork::default();
    hidden_into(xk, w, &mut k.z1, &mut k.a, &mut k.z2);
    norm.loss_rows(&k.z2, &target(xk, xv), scale)
}

/// A TTT-MLP temporal mixer (weights `head.blocks.{i}.temporal.*`, docs/model.md).
#[derive(Debug, Clone)]
pub struct TttMlp {
    shell: TttShell,
    init: [Vec<f32>; 4],
}

impl TttMlp {
    /// Loads the slow weights and `W1_0, b1_0, W2_0, b2_0` (`base_lr` defaults to 0.1).
    pub fn load(cfg: &MixerConfig, w: &Weights) -> Result<Self> {
        let cfg = MixerConfig {
            mixer: MixerKind::TttMlp,
            ..cfg.clone()
        };
        let shell = TttShell::load(&cfg, w)?;
        let (nh, d) = (shell.n_heads, shell.head_dim);
        Ok(Self {
            init: [
                w.tensor("W1_0", &[nh, d, 4 * d]),
                w.tensor("b1_0", &[nh, 4 * d]),
                w.tensor("W2_0", &[nh, 4 * d, d]),
                w.tensor("b2_0", &[nh, d]),
            ],
            shell,
        })
    }

    fn specs(&self) -> [(&'static str, Vec<usize>); 4] {
        let (nh, d) = (self.shell.n_heads, self.shell.head_dim);
        [
            ("W1", vec![nh, d, 4 * d]),
            ("b1", vec![nh, 4 * d]),
            ("W2", vec![nh, 4 * d, d]),
            ("b2", vec![nh, d]),
        ]
    }
}

impl TemporalMixer for TttMlp {
    fn kind(&self) -> MixerKind {
        MixerKind::TttMlp
    }

    fn d_model(&self) -> usize {
        self.shell.d_model
    }

    fn new_state(&self) -> MixerState {
        let tensors = self
            .specs()
            .into_iter()
            .zip(&self.init)
            .map(|((name, shape), data)| StateTensor {
                name,
                shape,
                data: data.clone(),
            })
            .collect();
        MixerState::fixed(MixerKind::TttMlp, tensors)
    }

    fn reset(&self, state: &mut MixerState) -> Result<()> {
        check_kind(MixerKind::TttMlp, state)?;
        let (nh, d) = (self.shell.n_heads, self.shell.head_dim);
        check_lens(state, &[nh * d * 4 * d, nh * 4 * d, nh * 4 * d * d, nh * d])?;
        for (t, w0) in state.tensors_mut().iter_mut().zip(&self.init) {
            t.data.copy_from_slice(w0);
        }
        state.mark_reset();
        Ok(())
    }

    fn decay_toward_init(&self, state: &mut MixerState, lambda: f32) -> Result<()> {
        check_kind(MixerKind::TttMlp, state)?;
        let (nh, d) = (self.shell.n_heads, self.shell.head_dim);
        check_lens(state, &[nh * d * 4 * d, nh * 4 * d, nh * 4 * d * d, nh * d])?;
        for (t, w0) in state.tensors_mut().iter_mut().zip(&self.init) {
            crate::mixer::pull_toward(&mut t.data, w0, 1.0 - lambda);
        }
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
        check_kind(MixerKind::TttMlp, state)?;
        let s = &self.shell;
        let (nh, d) = (s.n_heads, s.head_dim);
        check_lens(state, &[nh * d * 4 * d, nh * 4 * d, nh * 4 * d * d, nh * d])?;
        pending.prepare_fixed(state);
        let Pending { fixed, work, .. } = pending;
        let p = &mut work.proj;
        s.project("TttMlp", x, p)?;
        let (n, d) = (x.rows(), s.head_dim);
        let hd = 4 * d;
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
            let w = MlpWeights {
                w1: MatRef::from_row_major_slice(st[0].slice(h), d, hd),
                b1: st[1].slice(h),
                w2: MatRef::from_row_major_slice(st[2].slice(h), hd, d),
                b2: st[3].slice(h),
            };
            let [pw1, pb1, pw2, pb2] = &mut fixed[..] else {
                return Err(Error::State(
                    "TttMlp pending does not hold W1, b1, W2, b2".into(),
                ));
            };
            let upd = MlpWeightsMut {
                w1: MatMut::from_row_major_slice_mut(pw1.slice_mut(h), d, hd),
                b1: pb1.slice_mut(h),
                w2: MatMut::from_row_major_slice_mut(pw2.slice_mut(h), hd, d),
                b2: pb2.slice_mut(h),
            };
            inner_update_with(xk, xv, p.scale.row(h), &w, s.norm(h), upd, &mut work.mlp);
            let w_new = MlpWeights {
                w1: MatRef::from_row_major_slice(pw1.slice(h), d, hd),
                b1: pb1.slice(h),
                w2: MatRef::from_row_major_slice(pw2.slice(h), hd, d),
                b2: pb2.slice(h),
            };
            inner_read_with(
                xq,
                &w_new,
                s.norm(h),
                work.z.as_mut().subcols_mut(c, d),
                &mut work.mlp,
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
        let mut r = RandMat::new(3);
        for &(n, d) in &[(1, 2), (4, 4), (20, 8), (6, 16)] {
            let hd = 4 * d;
            let xk = r.mat(n, d, 1.0);
            let xv = r.mat(n, d, 1.0);
            let w1 = r.mat(d, hd, 1.0 / (d as f64).sqrt());
            let b1 = r.vec(hd, 0.3);
            let w2 = r.mat(hd, d, 1.0 / (hd as f64).sqrt());
            let b2 = r.vec(d, 0.3);
            let gamma: Vec<f64> = r.vec(d, 0.3).iter().map(|v| 1.0 + v).collect();
            let beta = r.vec(d, 0.2);
            let scale: Vec<f64> = r.vec(n, 1.0).iter().map(|v| 0.1 + v.abs()).collect();
            let norm = InnerNorm {
                gamma: &gamma,
                beta: &beta,
                eps: 1e-6,
            };
            let w = MlpWeights {
                w1: w1.as_ref(),
                b1: &b1,
                w2: w2.as_ref(),
                b2: &b2,
            };
            let (mut n1, mut nb1, mut n2, mut nb2) =
                (w1.clone(), b1.clone(), w2.clone(), b2.clone());
            inner_update(
                xk.as_ref(),
                xv.as_ref(),
                &scale,
                &w,
                norm,
                MlpWeightsMut {
                    w1: n1.as_mut(),
                    b1: &mut nb1,
                    w2: n2.as_mut(),
                    b2: &mut nb2,
                },
            );
            let diff =
                |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<_>>();
            let loss = |p1: &[f64], q1: &[f64], p2: &[f64], q2: &[f64]| {
                let m1 = Matrix::from_vec(d, hd, p1.to_vec()).unwrap();
                let m2 = Matrix::from_vec(hd, d, p2.to_vec()).unwrap();
                let w = MlpWeights {
                    w1: m1.as_ref(),
                    b1: q1,
                    w2: m2.as_ref(),
                    b2: q2,
                };
                inner_loss(xk.as_ref(), xv.as_ref(), &scale, &w, norm)
            };
            fd_check("W1", &diff(w1.data(), n1.data()), w1.data(), |p| {
                loss(p, &b1, w2.data(), &b2)
            });
            fd_check("b1", &diff(&b1, &nb1), &b1, |p| {
                loss(w1.data(), p, w2.data(), &b2)
            });
            fd_check("W2", &diff(w2.data(), n2.data()), w2.data(), |p| {
                loss(w1.data(), &b1, p, &b2)
            });
            fd_check("b2", &diff(&b2, &nb2), &b2, |p| {
                loss(w1.data(), &b1, w2.data(), p)
            });
        }
    }

    #[test]
    // One scenario read top to bottom (tests and benches are exempt from the length bound).
    #[allow(clippy::too_many_lines)]
    fn state_after_step_is_w_minus_mean_of_per_token_updates() {
        // Running the update on each token alone (n = 1, scale η_i) gives the per-token
        // update Δ_i; the step's update with all n tokens must be (1/n) Σ Δ_i, and the
        // read-out must use that W'.
        let mut r = RandMat::new(5);
        let (dm, nh, n) = (16, 2, 6);
        let cfg = MixerConfig::new(MixerKind::TttMlp, dm, nh);
        let layer = {
            let w = random_weights(&cfg, &mut r);
            w.build(|w| TttMlp::load(&cfg, w)).unwrap()
        };
        let x = r.mat(n, dm, 1.0).cast::<f32>();
        let mut state = layer.new_state();
        let mut pending = Pending::new();
        let out = layer.forward(&x, &state, &mut pending).unwrap();
        let s = &layer.shell;
        let d = s.head_dim;
        let mut p = crate::ttt::Projected::default();
        s.project("t", &x, &mut p).unwrap();
        let mut z = Matrix::<f32>::zeros(n, dm);
        for h in 0..nh {
            let st = state.tensors();
            let col = |m: &Matrix| Matrix::from_fn(n, d, |i, j| m.at(i, h * d + j) as f64);
            let (xk, xv, xq) = (col(&p.k), col(&p.v), col(&p.q));
            let f64v = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
            let (w1, b1) = (
                Matrix::from_vec(d, 4 * d, f64v(st[0].slice(h))).unwrap(),
                f64v(st[1].slice(h)),
            );
            let (w2, b2) = (
                Matrix::from_vec(4 * d, d, f64v(st[2].slice(h))).unwrap(),
                f64v(st[3].slice(h)),
            );
            let (g, be) = (f64v(s.norm(h).gamma), f64v(s.norm(h).beta));
            let norm = InnerNorm {
                gamma: &g,
                beta: &be,
                eps: 1e-6,
            };
            let w = MlpWeights {
                w1: w1.as_ref(),
                b1: &b1,
                w2: w2.as_ref(),
                b2: &b2,
            };
            let mut acc = [
                w1.data().to_vec(),
                b1.clone(),
                w2.data().to_vec(),
                b2.clone(),
            ];
            for i in 0..n {
                let one = |m: &Matrix<f64>| Matrix::from_fn(1, d, |_, j| m.at(i, j));
                let eta_i = p.scale.row(h)[i] as f64 * n as f64;
                let (mut a1, mut c1, mut a2, mut c2) =
                    (w1.clone(), b1.clone(), w2.clone(), b2.clone());
                let o = MlpWeightsMut {
                    w1: a1.as_mut(),
                    b1: &mut c1,
                    w2: a2.as_mut(),
                    b2: &mut c2,
                };
                inner_update(one(&xk).as_ref(), one(&xv).as_ref(), &[eta_i], &w, norm, o);
                let parts: [(&[f64], &[f64]); 4] = [
                    (w1.data(), a1.data()),
                    (&b1, &c1),
                    (w2.data(), a2.data()),
                    (&b2, &c2),
                ];
                for (k, (old, new)) in parts.iter().enumerate() {
                    for (a, (o, nw)) in acc[k].iter_mut().zip(old.iter().zip(new.iter())) {
                        *a -= (o - nw) / n as f64;
                    }
                }
            }
            for (k, name) in ["W1", "b1", "W2", "b2"].iter().enumerate() {
                let got = pending.tensor(name).unwrap().slice(h);
                let moved = got
                    .iter()
                    .zip(st[k].slice(h))
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(moved > 1e-5, "{name} did not move");
                for (a, b) in got.iter().zip(&acc[k]) {
                    assert!((*a as f64 - b).abs() < 1e-5, "{name}: {a} vs {b}");
                }
            }
            let nw1 = Matrix::from_vec(d, 4 * d, acc[0].clone()).unwrap();
            let nw2 = Matrix::from_vec(4 * d, d, acc[2].clone()).unwrap();
            let wn = MlpWeights {
                w1: nw1.as_ref(),
                b1: &acc[1],
                w2: nw2.as_ref(),
                b2: &acc[3],
            };
            let mut zh = Matrix::<f64>::zeros(n, d);
            inner_read(xq.as_ref(), &wn, norm, zh.as_mut());
            for i in 0..n {
                for j in 0..d {
                    z.row_mut(i)[h * d + j] = zh.at(i, j) as f32;
                }
            }
        }
        let want = s.output_owned(&x, z).unwrap();
        assert!(out.max_abs_diff(&want).unwrap() < 1e-4);
        let before = state.clone();
        state.commit(&mut pending).unwrap();
        assert_ne!(state.tensors(), before.tensors());
        assert_eq!(state.steps(), 1);
        assert!(
            state.commit(&mut pending).is_err(),
            "a pending commits once"
        );
    }
}
