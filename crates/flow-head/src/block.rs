//! One DiT block of the head, `head.blocks.{i}` (docs/design.md §3.3):
//!
//! ```text
//! h += SelfAttn(AdaLN_sa(h))
//! h += CrossAttn(AdaLN_ca(h), VL keys/values)
//! h += tanh(α) ⊙ Temporal(temporal_norm(h); state)      (absent for mixer `none`)
//! h += fc2(gelu_tanh(fc1(AdaLN_ffn(h))))
//! ```
//! `AdaLN(h) = LN₀(h)·(1 + scale) + shift`; the six (shift, scale) chunks come from
//! `adaln(silu(c))` in the order sa, ca, ffn ([`crate::TimeCond`] holds them per τ).

use ttt_core::attention::{rows_from, rows_into};
use ttt_core::kernels::gelu_tanh_inplace;
use ttt_core::{
    Attention, AttentionScratch, Gate, KvCache, LayerNorm, Linear, Matrix, Mixer, MixerConfig,
    MixerKind, MixerState, Pending, TemporalMixer, Weights,
};

use crate::adaln::modulate_into;
use crate::config::HeadConfig;
use crate::error::{Error, Result};
use crate::head::BatchEpisode;

/// The gated temporal branch: `temporal_norm`, the mixer, `gate_alpha`.
#[derive(Debug, Clone)]
pub struct TemporalBranch {
    norm: LayerNorm,
    mixer: Mixer,
    gate: Gate,
}

impl TemporalBranch {
    /// The mixer.
    pub fn mixer(&self) -> &Mixer {
        &self.mixer
    }
}

/// Reusable buffers of [`DitBlock::forward`].
#[derive(Debug, Clone, Default)]
pub struct BlockScratch {
    a: Matrix,
    y: Matrix,
    ff: Matrix,
    ff_out: Matrix,
    attn: AttentionScratch,
    /// One episode's rows of a batch, into and out of its temporal mixer.
    seq_x: Matrix,
    seq_y: Matrix,
}

/// A DiT block.
#[derive(Debug, Clone)]
pub struct DitBlock {
    d_model: usize,
    eps: f32,
    adaln: Linear,
    self_attn: Attention,
    cross_attn: Attention,
    temporal: Option<TemporalBranch>,
    fc1: Linear,
    fc2: Linear,
}

impl DitBlock {
    /// Loads `adaln`, `self_attn`, `cross_attn`, `temporal_norm`, `temporal.*`,
    /// `gate_alpha`, `ffn.fc1/fc2` under `w` (`head.blocks.{i}`); no temporal tensors
    /// when `mixer.mixer` is `none`.
    pub fn load(cfg: &HeadConfig, mixer: &MixerConfig, w: &Weights) -> Result<Self> {
        cfg.check_mixer(mixer)?;
        let (dm, nh) = (cfg.d_model, cfg.n_heads);
        let temporal = if mixer.mixer == MixerKind::None {
            None
        } else {
            Some(TemporalBranch {
                norm: LayerNorm::load(&w.pp("temporal_norm"), dm, cfg.ln_eps)?,
                mixer: Mixer::load(mixer, &w.pp("temporal"))?,
                gate: Gate::load(w, dm)?,
            })
        };
        let hidden = cfg.mlp_ratio * dm;
        Ok(Self {
            d_model: dm,
            eps: cfg.ln_eps,
            adaln: Linear::load(&w.pp("adaln"), dm, 6 * dm, true)?,
            self_attn: Attention::load(&w.pp("self_attn"), dm, dm, nh, true)?,
            cross_attn: Attention::load(&w.pp("cross_attn"), dm, dm, nh, true)?,
            temporal,
            fc1: Linear::load(&w.pp("ffn.fc1"), dm, hidden, true)?,
            fc2: Linear::load(&w.pp("ffn.fc2"), hidden, dm, true)?,
        })
    }

    /// The temporal branch, if any.
    pub fn temporal(&self) -> Option<&TemporalBranch> {
        self.temporal.as_ref()
    }

    /// The six AdaLN chunks `adaln(silu(c))` for a conditioning `silu(c)`.
    ///
    /// # Shapes: c_act [1, D] → [6D]
    pub fn modulation(&self, c_act: &Matrix) -> Result<Vec<f32>> {
        Ok(self.adaln.forward(c_act)?.into_vec())
    }

    /// Cross-attention keys/values of the VL tokens (once per control step).
    ///
    /// # Shapes: vl [m, D] → k, v [m, D]
    pub fn cross_kv(&self, vl: &Matrix) -> Result<KvCache> {
        Ok(self.cross_attn.kv(vl)?)
    }

    /// [`DitBlock::cross_kv`] into `cache`, reusing its buffers and `s`'s.
    pub fn cross_kv_into(
        &self,
        vl: &Matrix,
        cache: &mut KvCache,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        Ok(self.cross_attn.kv_into(vl, cache, s)?)
    }

    /// One block in place. `modulation` is [`DitBlock::modulation`] of this evaluation's τ;
    /// `temporal` is the state entering the step and the evaluation's pending update
    /// (required iff the block has a temporal branch; the state is not modified).
    ///
    /// # Shapes: h [n, D], modulation [6D], cross k/v [m, D] → h [n, D]
    pub fn forward(
        &self,
        h: &mut Matrix,
        modulation: &[f32],
        cross: &KvCache,
        temporal: Option<(&MixerState, &mut Pending)>,
        s: &mut BlockScratch,
    ) -> Result<()> {
        let d = self.d_model;
        if modulation.len() != 6 * d || h.cols() != d {
            return Err(Error::Input {
                field: "block input",
                expected: format!("h [n, {d}], modulation [{}]", 6 * d),
                got: format!("h {:?}, modulation [{}]", h.shape(), modulation.len()),
            });
        }
        let chunk = |k: usize| &modulation[k * d..(k + 1) * d];
        let n = h.rows();
        // Self-attention.
        modulate_into(h, 0..n, chunk(0), chunk(1), self.eps, &mut s.a)?;
        self.self_attn
            .forward_self_into(&s.a, &mut s.y, &mut s.attn)?;
        add_inplace(h, &s.y);
        // Cross-attention to the VL tokens.
        modulate_into(h, 0..n, chunk(2), chunk(3), self.eps, &mut s.a)?;
        self.cross_attn
            .forward_cross_into(&s.a, cross, &mut s.y, &mut s.attn)?;
        add_inplace(h, &s.y);
        // Gated temporal branch.
        match (&self.temporal, temporal) {
            (Some(t), Some((state, pending))) => {
                s.a.clone_from(h);
                t.norm.forward_inplace(&mut s.a)?;
                t.mixer.forward_into(&s.a, state, pending, &mut s.y)?;
                t.gate.add_to(h, &s.y)?;
            }
            (None, None) => {}
            (t, _) => return Err(temporal_mismatch(t.is_some(), "a state and pending")),
        }
        self.ffn(h, chunk(4), chunk(5), s)
    }

    /// `h += fc2(gelu_tanh(fc1(AdaLN_ffn(h))))` over every row.
    fn ffn(
        &self,
        h: &mut Matrix,
        shift: &[f32],
        scale: &[f32],
        s: &mut BlockScratch,
    ) -> Result<()> {
        modulate_into(h, 0..h.rows(), shift, scale, self.eps, &mut s.a)?;
        self.fc1.forward_into(&s.a, &mut s.ff)?;
        gelu_tanh_inplace(s.ff.data_mut());
        self.fc2.forward_into(&s.ff, &mut s.ff_out)?;
        add_inplace(h, &s.ff_out);
        Ok(())
    }

    /// [`DitBlock::forward`] over `episodes.len()` independent episodes whose tokens are
    /// stacked in `h` (n rows each): every product runs once over all rows, the attention
    /// and the temporal mixer per episode (its own VL keys/values `cross[index]`, its own
    /// state `states[slot]`, its own pending, or spare pending when `temporal` is `(slot,
    /// true)`). Each episode's rows come out as
    /// [`DitBlock::forward`] computes them alone.
    ///
    /// # Shapes: h [B·n, D], modulation [6D] → h [B·n, D]
    pub fn forward_batch(
        &self,
        h: &mut Matrix,
        modulation: &[f32],
        episodes: &mut [BatchEpisode<'_>],
        index: usize,
        temporal: Option<(usize, bool)>,
        s: &mut BlockScratch,
    ) -> Result<()> {
        let (d, b) = (self.d_model, episodes.len());
        if modulation.len() != 6 * d || h.cols() != d || b == 0 || !h.rows().is_multiple_of(b) {
            return Err(Error::Input {
                field: "block input",
                expected: format!("h [B·n, {d}] for B = {b} episodes, modulation [{}]", 6 * d),
                got: format!("h {:?}, modulation [{}]", h.shape(), modulation.len()),
            });
        }
        let chunk = |k: usize| &modulation[k * d..(k + 1) * d];
        let (rows, n) = (h.rows(), h.rows() / b);
        modulate_into(h, 0..rows, chunk(0), chunk(1), self.eps, &mut s.a)?;
        self.self_attn
            .forward_self_batch_into(&s.a, b, &mut s.y, &mut s.attn)?;
        add_inplace(h, &s.y);
        modulate_into(h, 0..rows, chunk(2), chunk(3), self.eps, &mut s.a)?;
        for e in episodes.iter() {
            if e.cross.len() <= index {
                return Err(Error::Input {
                    field: "cross keys/values",
                    expected: format!("an entry for block {index}"),
                    got: format!("{} entries", e.cross.len()),
                });
            }
        }
        self.cross_attn.forward_cross_batch_into(
            &s.a,
            b,
            |i| &episodes[i].cross[index],
            &mut s.y,
            &mut s.attn,
        )?;
        add_inplace(h, &s.y);
        match (&self.temporal, temporal) {
            (Some(t), Some((slot, into_spare))) => {
                s.a.clone_from(h);
                t.norm.forward_inplace(&mut s.a)?;
                if s.y.shape() != [rows, d] {
                    s.y.reset_zeros(rows, d);
                }
                for (i, e) in episodes.iter_mut().enumerate() {
                    let pending = match (into_spare, e.spare.as_deref_mut()) {
                        (false, _) => e.pendings.get_mut(slot),
                        (true, Some(spare)) => spare.get_mut(slot),
                        (true, None) => None,
                    };
                    let (Some(state), Some(pending)) = (e.states.get(slot), pending) else {
                        return Err(Error::Input {
                            field: "temporal state",
                            expected: format!("a state and a pending for temporal block {slot}"),
                            got: format!(
                                "{} states, {} pendings",
                                e.states.len(),
                                e.pendings.len()
                            ),
                        });
                    };
                    rows_into(&s.a, i * n, n, &mut s.seq_x);
                    t.mixer
                        .forward_into(&s.seq_x, state, pending, &mut s.seq_y)?;
                    rows_from(&mut s.y, i * n, &s.seq_y);
                }
                t.gate.add_to(h, &s.y)?;
            }
            (None, None) => {}
            (t, _) => return Err(temporal_mismatch(t.is_some(), "a temporal slot")),
        }
        self.ffn(h, chunk(4), chunk(5), s)
    }
}

/// A temporal argument that does not match the block: `what` is missing for its branch,
/// or given to a block without one.
fn temporal_mismatch(has_branch: bool, what: &str) -> Error {
    Error::Input {
        field: "temporal state",
        expected: if has_branch {
            format!("{what} for the temporal branch")
        } else {
            "none (the block has no temporal branch)".into()
        },
        got: if has_branch {
            "none".into()
        } else {
            what.into()
        },
    }
}

/// `h += y` (same shapes, checked by the callers' projections).
fn add_inplace(h: &mut Matrix, y: &Matrix) {
    for (a, b) in h.data_mut().iter_mut().zip(y.data()) {
        *a += b;
    }
}
