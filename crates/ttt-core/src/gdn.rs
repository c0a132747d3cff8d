//! Gated DeltaNet (Yang et al. 2024, "Gated Delta Networks"), the `gdn` baseline exactly
//! as docs/model.md: per head `S [d, d]` (key × value), tokens of a step in order,
//! `S ← α_i (S − β_i k_i (k_iᵀ S)) + β_i k_i v_iᵀ`, `o_i = Sᵀ q_i` after token i's update;
//! `α_i = exp(−exp(A_log)·softplus(a_proj x_i + dt_bias))`, `β_i = sigmoid(b_proj x_i)`,
//! q, k L2-normalised per head (no 1/√d), output `o_proj(RMSNorm(o) ⊙ silu(g_proj(x)))`.

use crate::activation::{sigmoid, silu, softplus};
use crate::error::{Error, Result};
use crate::linear::Linear;
use crate::mixer::{MixerConfig, MixerKind, TemporalMixer, check_input, check_kind, check_lens};
use crate::norm::RmsNorm;
use crate::state::{MixerState, Pending, StateTensor};
use crate::tensor::Matrix;
use crate::ttt::l2norm_heads;
use crate::weights::Weights;

/// A Gated DeltaNet temporal mixer.
#[derive(Debug, Clone)]
pub struct Gdn {
    d_model: usize,
    n_heads: usize,
    head_dim: usize,
    eps: f32,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    a_proj: Linear,
    b_proj: Linear,
    g_proj: Linear,
    o_proj: Linear,
    dt_bias: Vec<f32>,
    /// `exp(A_log)`.
    a: Vec<f32>,
    o_norm: RmsNorm,
}

impl Gdn {
    /// Loads the tensors of docs/model.md "GDN".
    pub fn load(cfg: &MixerConfig, w: &Weights) -> Result<Self> {
        let d = cfg.head_dim()?;
        let (dm, nh) = (cfg.d_model, cfg.n_heads);
        Ok(Self {
            d_model: dm,
            n_heads: nh,
            head_dim: d,
            eps: cfg.ln_eps,
            q_proj: Linear::load(&w.pp("q_proj"), dm, dm, false)?,
            k_proj: Linear::load(&w.pp("k_proj"), dm, dm, false)?,
            v_proj: Linear::load(&w.pp("v_proj"), dm, dm, false)?,
            a_proj: Linear::load(&w.pp("a_proj"), dm, nh, false)?,
            b_proj: Linear::load(&w.pp("b_proj"), dm, nh, false)?,
            g_proj: Linear::load(&w.pp("g_proj"), dm, dm, false)?,
            o_proj: Linear::load(&w.pp("o_proj"), dm, dm, false)?,
            dt_bias: w.vector("dt_bias", nh),
            a: w.vector("A_log", nh).into_iter().map(f32::exp).collect(),
            o_norm: RmsNorm::load(&w.pp("o_norm"), d, cfg.ln_eps)?,
        })
    }

    fn specs(&self) -> [(&'static str, Vec<usize>); 1] {
        [("S", vec![self.n_heads, self.head_dim, self.head_dim])]
    }
}

impl TemporalMixer for Gdn {
    fn kind(&self) -> MixerKind {
        MixerKind::Gdn
    }

    fn d_model(&self) -> usize {
        self.d_model
    }

    fn new_state(&self) -> MixerState {
        let [(name, shape)] = self.specs();
        MixerState::fixed(MixerKind::Gdn, vec![StateTensor::zeros(name, &shape)])
    }

    fn reset(&self, state: &mut MixerState) -> Result<()> {
        check_kind(MixerKind::Gdn, state)?;
        check_lens(state, &[self.n_heads * self.head_dim * self.head_dim])?;
        state.tensors_mut()[0].data.fill(0.0);
        state.mark_reset();
        Ok(())
    }

    /// The delta rule over the step's tokens in order, from `S_t`.
    ///
    /// # Shapes: x [n, D] → [n, D]
    fn forward_into(
        &self,
        x: &Matrix,
        state: &MixerState,
        pending: &mut Pending,
        out: &mut Matrix,
    ) -> Result<()> {
        check_input("Gdn", x, self.d_model)?;
        check_kind(MixerKind::Gdn, state)?;
        check_lens(state, &[self.n_heads * self.head_dim * self.head_dim])?;
        let (n, d, nh) = (x.rows(), self.head_dim, self.n_heads);
        pending.prepare_fixed(state);
        let Pending { fixed, work, .. } = pending;
        let (q, k, v) = (&mut work.proj.q, &mut work.proj.k, &mut work.proj.v);
        self.q_proj.forward_into(x, q)?;
        self.k_proj.forward_into(x, k)?;
        self.v_proj.forward_into(x, v)?;
        l2norm_heads(q, nh, self.eps);
        l2norm_heads(k, nh, self.eps);
        let (a_in, b_in) = (&mut work.a, &mut work.b);
        self.a_proj.forward_into(x, a_in)?;
        self.b_proj.forward_into(x, b_in)?;
        let s_new = fixed
            .first_mut()
            .ok_or_else(|| Error::State("Gdn pending holds no S".into()))?;
        s_new.data.copy_from_slice(&state.tensors()[0].data);
        let o = &mut work.z;
        o.reset_zeros(n, self.d_model);
        let u = &mut work.u;
        u.resize(d, 0.0);
        crate::kernels::vectorized(|| {
            for h in 0..nh {
                let s = s_new.slice_mut(h);
                for i in 0..n {
                    let alpha = (-self.a[h] * softplus(a_in.at(i, h) + self.dt_bias[h])).exp();
                    let beta = sigmoid(b_in.at(i, h));
                    let (ki, vi, qi) = (
                        &k.row(i)[h * d..(h + 1) * d],
                        &v.row(i)[h * d..(h + 1) * d],
                        &q.row(i)[h * d..(h + 1) * d],
                    );
                    // u = kᵀ S
                    u.fill(0.0);
                    for (a, &ka) in ki.iter().enumerate() {
                        for (uj, &sj) in u.iter_mut().zip(&s[a * d..(a + 1) * d]) {
                            *uj += ka * sj;
                        }
                    }
                    // S ← α (S − β k uᵀ) + β k vᵀ
                    for (a, &ka) in ki.iter().enumerate() {
                        let bk = beta * ka;
                        for ((sj, &uj), &vj) in
                            s[a * d..(a + 1) * d].iter_mut().zip(u.iter()).zip(vi)
                        {
                            *sj = alpha * (*sj - bk * uj) + bk * vj;
                        }
                    }
                    // o = Sᵀ q
                    let oi = &mut o.row_mut(i)[h * d..(h + 1) * d];
                    for (a, &qa) in qi.iter().enumerate() {
                        for (oj, &sj) in oi.iter_mut().zip(&s[a * d..(a + 1) * d]) {
                            *oj += qa * sj;
                        }
                    }
                }
            }
        });
        let g = &mut work.gate;
        self.g_proj.forward_into(x, g)?;
        for i in 0..n {
            let row = o.row_mut(i);
            for chunk in row.chunks_exact_mut(d) {
                self.o_norm.apply_row(chunk);
            }
            for (v, &gv) in row.iter_mut().zip(g.row(i)) {
                *v *= silu(gv);
            }
        }
        self.o_proj.forward_into(o, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{RandMat, random_weights};

    /// Naive per-token reference with explicit matrices: S ← α(I − β k kᵀ) S + β k vᵀ.
    fn naive(g: &Gdn, steps: &[Matrix]) -> Vec<Matrix> {
        let (d, nh, dm) = (g.head_dim, g.n_heads, g.d_model);
        let mut s = vec![vec![vec![0.0f64; d]; d]; nh];
        let mut outs = Vec::new();
        for x in steps {
            let q = g.q_proj.forward(x).unwrap();
            let k = g.k_proj.forward(x).unwrap();
            let v = g.v_proj.forward(x).unwrap();
            let a = g.a_proj.forward(x).unwrap();
            let b = g.b_proj.forward(x).unwrap();
            let gate = g.g_proj.forward(x).unwrap();
            let mut o = Matrix::<f32>::zeros(x.rows(), dm);
            for i in 0..x.rows() {
                for h in 0..nh {
                    let nrm = |m: &Matrix| {
                        let r: Vec<f64> = (0..d).map(|j| m.at(i, h * d + j) as f64).collect();
                        let l = (r.iter().map(|v| v * v).sum::<f64>() + 1e-6).sqrt();
                        r.iter().map(|v| v / l).collect::<Vec<f64>>()
                    };
                    let (qi, ki) = (nrm(&q), nrm(&k));
                    let vi: Vec<f64> = (0..d).map(|j| v.at(i, h * d + j) as f64).collect();
                    let sp = ((a.at(i, h) + g.dt_bias[h]) as f64).exp().ln_1p();
                    let alpha = (-(g.a[h] as f64) * sp).exp();
                    let beta = 1.0 / (1.0 + (-(b.at(i, h) as f64)).exp());
                    // M = α (I − β k kᵀ); S ← M S + β k vᵀ
                    let sh = &mut s[h];
                    let old = sh.clone();
                    for r in 0..d {
                        for c in 0..d {
                            let mut acc = 0.0;
                            for m in 0..d {
                                let ident = if r == m { 1.0 } else { 0.0 };
                                acc += alpha * (ident - beta * ki[r] * ki[m]) * old[m][c];
                            }
                            sh[r][c] = acc + beta * ki[r] * vi[c];
                        }
                    }
                    let oi: Vec<f64> = (0..d)
                        .map(|c| (0..d).map(|r| sh[r][c] * qi[r]).sum())
                        .collect();
                    let rms = (oi.iter().map(|v| v * v).sum::<f64>() / d as f64 + 1e-6).sqrt();
                    for c in 0..d {
                        let gv = gate.at(i, h * d + c) as f64;
                        let silu = gv / (1.0 + (-gv).exp());
                        o.row_mut(i)[h * d + c] =
                            (oi[c] / rms * g.o_norm.weight()[c] as f64 * silu) as f32;
                    }
                }
            }
            outs.push(g.o_proj.forward(&o).unwrap());
        }
        outs
    }

    #[test]
    fn matches_naive_per_token_reference_over_steps() {
        let mut r = RandMat::new(21);
        let cfg = MixerConfig::new(MixerKind::Gdn, 12, 3);
        let g = random_weights(&cfg, &mut r)
            .build(|w| Gdn::load(&cfg, w))
            .unwrap();
        let steps: Vec<Matrix> = (0..4).map(|t| r.mat(3 + t, 12, 1.0).cast()).collect();
        let want = naive(&g, &steps);
        let mut state = g.new_state();
        let mut pending = Pending::new();
        for (x, w) in steps.iter().zip(&want) {
            let out = g.step(x, &mut state, &mut pending).unwrap();
            let err = out.max_abs_diff(w).unwrap();
            assert!(err < 1e-4, "GDN vs naive: {err}");
        }
        assert!(state.tensors()[0].data.iter().any(|v| v.abs() > 1e-3));
        g.reset(&mut state).unwrap();
        assert!(state.tensors()[0].data.iter().all(|v| *v == 0.0));
    }
}
