//! The `kv_attention` baseline (docs/model.md): this evaluation's queries attend to the
//! cached keys/values of all earlier steps plus the evaluation's own n keys/values (no
//! mask inside a step, no positional encoding); committing appends the step's n keys and
//! values to the cache, so the per-step cost grows linearly with the context.

use faer::{Accum, MatRef};

use crate::attention::softmax_row;
use crate::error::{Error, Result};
use crate::linear::Linear;
use crate::mixer::{MixerConfig, MixerKind, TemporalMixer, check_input, check_kind};
use crate::state::{MixerState, Pending};
use crate::tensor::{Matrix, gemm};
use crate::weights::Weights;

/// Initial cache capacity in tokens (grows by doubling).
const INITIAL_CAPACITY: usize = 1024;

/// Attention over a growing per-step KV cache.
#[derive(Debug, Clone)]
pub struct KvAttention {
    d_model: usize,
    n_heads: usize,
    head_dim: usize,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
}

impl KvAttention {
    /// Loads `{q,k,v,o}_proj.weight [D, D]` (no biases).
    pub fn load(cfg: &MixerConfig, w: &Weights) -> Result<Self> {
        let d = cfg.head_dim()?;
        let dm = cfg.d_model;
        Ok(Self {
            d_model: dm,
            n_heads: cfg.n_heads,
            head_dim: d,
            q_proj: Linear::load(&w.pp("q_proj"), dm, dm, false)?,
            k_proj: Linear::load(&w.pp("k_proj"), dm, dm, false)?,
            v_proj: Linear::load(&w.pp("v_proj"), dm, dm, false)?,
            o_proj: Linear::load(&w.pp("o_proj"), dm, dm, false)?,
        })
    }

    fn check_state(&self, state: &MixerState) -> Result<()> {
        check_kind(MixerKind::KvAttention, state)?;
        match state.kv() {
            Some(kv) if kv.n_heads() == self.n_heads && kv.head_dim() == self.head_dim => Ok(()),
            other => Err(Error::State(format!(
                "kv_attention layer with {} heads of {} got a cache of {:?}",
                self.n_heads,
                self.head_dim,
                other.map(|kv| (kv.n_heads(), kv.head_dim()))
            ))),
        }
    }
}

impl TemporalMixer for KvAttention {
    fn kind(&self) -> MixerKind {
        MixerKind::KvAttention
    }

    fn d_model(&self) -> usize {
        self.d_model
    }

    fn new_state(&self) -> MixerState {
        MixerState::kv_cache(self.n_heads, self.head_dim, INITIAL_CAPACITY)
    }

    fn reset(&self, state: &mut MixerState) -> Result<()> {
        self.check_state(state)?;
        state.mark_reset();
        Ok(())
    }

    /// Attention to the cache plus the evaluation's own tokens.
    ///
    /// # Shapes: x [n, D] → [n, D]
    fn forward_into(
        &self,
        x: &Matrix,
        state: &MixerState,
        pending: &mut Pending,
        out: &mut Matrix,
    ) -> Result<()> {
        check_input("KvAttention", x, self.d_model)?;
        self.check_state(state)?;
        let kv = state
            .kv()
            .ok_or_else(|| Error::State("kv_attention state without a cache".into()))?;
        let (n, d, l) = (x.rows(), self.head_dim, kv.len());
        let Pending {
            k_new, v_new, work, ..
        } = pending;
        let q = &mut work.proj.q;
        self.q_proj.forward_into(x, q)?;
        self.k_proj.forward_into(x, k_new)?;
        self.v_proj.forward_into(x, v_new)?;
        let (k, v) = (&*k_new, &*v_new);
        let scale = 1.0 / (d as f32).sqrt();
        let att = &mut work.z;
        if att.shape() != [n, self.d_model] {
            att.reset_zeros(n, self.d_model);
        }
        let scores = &mut work.a;
        if scores.shape() != [n, l + n] {
            scores.reset_zeros(n, l + n);
        }
        for h in 0..self.n_heads {
            let c = h * d;
            let qh = q.cols_view(c, d);
            let kc = kv.keys_t(h);
            let vc = MatRef::from_row_major_slice(kv.values(h), l, d);
            {
                let mut s = scores.as_mut();
                if l > 0 {
                    gemm(s.as_mut().subcols_mut(0, l), Accum::Replace, qh, kc, scale);
                }
                gemm(
                    s.subcols_mut(l, n),
                    Accum::Replace,
                    qh,
                    k.cols_view(c, d).transpose(),
                    scale,
                );
            }
            for i in 0..n {
                softmax_row(scores.row_mut(i));
            }
            let s = scores.as_ref();
            let mut o = att.as_mut().subcols_mut(c, d);
            gemm(
                o.as_mut(),
                Accum::Replace,
                s.subcols(l, n),
                v.cols_view(c, d),
                1.0,
            );
            if l > 0 {
                gemm(o, Accum::Add, s.subcols(0, l), vc, 1.0);
            }
        }
        self.o_proj.forward_into(att, out)?;
        pending.kind = MixerKind::KvAttention;
        pending.ready = true;
        pending.fixed.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::{AttnScratch, KvCache, attend_into};
    use crate::test_util::{RandMat, random_weights};

    #[test]
    fn after_t_steps_equals_block_causal_attention() {
        let mut r = RandMat::new(8);
        let cfg = MixerConfig::new(MixerKind::KvAttention, 12, 3);
        let m = random_weights(&cfg, &mut r)
            .build(|w| KvAttention::load(&cfg, w))
            .unwrap();
        let n = 4;
        let steps: Vec<Matrix> = (0..5).map(|_| r.mat(n, 12, 1.0).cast()).collect();
        let mut state = m.new_state();
        let mut pending = Pending::new();
        // All steps stacked: [T·n, D]; step t's queries see keys of steps 0..=t.
        let all = Matrix::from_fn(5 * n, 12, |i, j| steps[i / n].at(i % n, j));
        let (k_all, v_all) = (
            m.k_proj.forward(&all).unwrap(),
            m.v_proj.forward(&all).unwrap(),
        );
        for (t, x) in steps.iter().enumerate() {
            // A discarded evaluation must not leak into the cache.
            let _ = m
                .forward(&steps[(t + 1) % 5], &state, &mut pending)
                .unwrap();
            let out = m.step(x, &mut state, &mut pending).unwrap();
            let upto = (t + 1) * n;
            let take = |a: &Matrix| Matrix::from_fn(upto, 12, |i, j| a.at(i, j));
            let q = m.q_proj.forward(x).unwrap();
            let mut att = Matrix::default();
            let kv = KvCache::new(&take(&k_all), &take(&v_all), 3).unwrap();
            attend_into(&q, &kv, &mut att, &mut AttnScratch::default()).unwrap();
            let want = m.o_proj.forward(&att).unwrap();
            assert!(out.max_abs_diff(&want).unwrap() < 1e-5, "step {t}");
            assert_eq!(state.kv().unwrap().len(), upto);
        }
        m.reset(&mut state).unwrap();
        assert!(state.kv().unwrap().is_empty());
    }
}
