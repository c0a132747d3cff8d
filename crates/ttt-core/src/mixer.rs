//! The temporal mixers behind one trait (docs/design.md §3.5): `ttt_mlp`, `ttt_linear`, `gdn`,
//! `kv_attention`, `none`, with the config read from the trainer's `robottt.config` JSON.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::gdn::Gdn;
use crate::kv_attention::KvAttention;
use crate::state::{MixerState, Pending};
use crate::tensor::Matrix;
use crate::ttt_linear::TttLinear;
use crate::ttt_mlp::TttMlp;
use crate::weights::Weights;

/// Which temporal mixer fills a block's temporal slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MixerKind {
    /// TTT with an MLP inner model (the default).
    #[default]
    TttMlp,
    /// TTT with a linear inner model.
    TttLinear,
    /// Gated DeltaNet.
    Gdn,
    /// Attention over a KV cache of all earlier steps.
    KvAttention,
    /// No temporal branch.
    None,
}

impl MixerKind {
    /// All kinds, in code order.
    pub const ALL: [MixerKind; 5] = [
        Self::None,
        Self::TttLinear,
        Self::TttMlp,
        Self::Gdn,
        Self::KvAttention,
    ];

    /// The config name (`ttt_mlp`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::TttMlp => "ttt_mlp",
            Self::TttLinear => "ttt_linear",
            Self::Gdn => "gdn",
            Self::KvAttention => "kv_attention",
            Self::None => "none",
        }
    }

    /// The code stored in state snapshots.
    pub fn code(self) -> u32 {
        match self {
            Self::None => 0,
            Self::TttLinear => 1,
            Self::TttMlp => 2,
            Self::Gdn => 3,
            Self::KvAttention => 4,
        }
    }

    /// Inverse of [`MixerKind::code`].
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.code() == code)
    }
}

impl fmt::Display for MixerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MixerKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                Error::Input(format!(
                    "unknown mixer `{s}` (expected one of ttt_mlp, ttt_linear, gdn, kv_attention, none)"
                ))
            })
    }
}

fn d_d_model() -> usize {
    128
}
fn d_n_heads() -> usize {
    4
}
fn d_true() -> bool {
    true
}
fn d_gdn_a_init() -> [f32; 2] {
    [0.01, 0.11]
}
fn d_ln_eps() -> f32 {
    1e-6
}

/// Mixer configuration; field names are those of the trainer's `PolicyConfig`
/// (docs/model.md), so the whole `robottt.config` JSON deserialises into it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixerConfig {
    /// Which mixer.
    #[serde(default)]
    pub mixer: MixerKind,
    /// Width D.
    #[serde(default = "d_d_model")]
    pub d_model: usize,
    /// Heads nh (d = D / nh).
    #[serde(default = "d_n_heads")]
    pub n_heads: usize,
    /// Inner learning rate; `None` → 1.0 for `ttt_linear`, 0.1 for `ttt_mlp`.
    #[serde(default)]
    pub ttt_base_lr: Option<f32>,
    /// L2-normalise x_K and x_Q per head.
    #[serde(default)]
    pub ttt_qk_l2_norm: bool,
    /// SiLU output gate `g_proj` in the TTT layer.
    #[serde(default = "d_true")]
    pub ttt_use_gate: bool,
    /// GDN decay init range (training only; recorded for reports).
    #[serde(default = "d_gdn_a_init")]
    pub gdn_a_init: [f32; 2],
    /// ε of every norm.
    #[serde(default = "d_ln_eps")]
    pub ln_eps: f32,
}

impl Default for MixerConfig {
    fn default() -> Self {
        Self {
            mixer: MixerKind::default(),
            d_model: d_d_model(),
            n_heads: d_n_heads(),
            ttt_base_lr: None,
            ttt_qk_l2_norm: false,
            ttt_use_gate: true,
            gdn_a_init: d_gdn_a_init(),
            ln_eps: d_ln_eps(),
        }
    }
}

impl MixerConfig {
    /// A default config of `kind` with width `d_model` and `n_heads` heads.
    pub fn new(kind: MixerKind, d_model: usize, n_heads: usize) -> Self {
        Self {
            mixer: kind,
            d_model,
            n_heads,
            ..Self::default()
        }
    }

    /// Head width d; errors unless `n_heads ≥ 1` divides `d_model`.
    pub fn head_dim(&self) -> Result<usize> {
        if self.n_heads == 0 || self.d_model == 0 || !self.d_model.is_multiple_of(self.n_heads) {
            return Err(Error::Config(format!(
                "d_model {} must be a positive multiple of n_heads {}",
                self.d_model, self.n_heads
            )));
        }
        Ok(self.d_model / self.n_heads)
    }

    /// The inner learning rate after defaults (docs/design.md §3.4).
    pub fn base_lr(&self) -> f32 {
        self.ttt_base_lr.unwrap_or(match self.mixer {
            MixerKind::TttLinear => 1.0,
            _ => 0.1,
        })
    }

    /// Every weight the mixer loads: `(name under the mixer prefix, shape)`.
    pub fn tensor_specs(&self) -> Result<Vec<(String, Vec<usize>)>> {
        let (dm, nh) = (self.d_model, self.n_heads);
        let d = self.head_dim()?;
        let mut v: Vec<(&str, Vec<usize>)> = Vec::new();
        match self.mixer {
            MixerKind::TttLinear | MixerKind::TttMlp => {
                v.extend([
                    ("q_proj.weight", vec![dm, dm]),
                    ("k_proj.weight", vec![dm, dm]),
                    ("v_proj.weight", vec![dm, dm]),
                    ("lr_proj.weight", vec![nh, dm]),
                    ("lr_proj.bias", vec![nh]),
                    ("ttt_norm.weight", vec![nh, d]),
                    ("ttt_norm.bias", vec![nh, d]),
                ]);
                if self.mixer == MixerKind::TttLinear {
                    v.extend([("W0", vec![nh, d, d]), ("b0", vec![nh, d])]);
                } else {
                    v.extend([
                        ("W1_0", vec![nh, d, 4 * d]),
                        ("b1_0", vec![nh, 4 * d]),
                        ("W2_0", vec![nh, 4 * d, d]),
                        ("b2_0", vec![nh, d]),
                    ]);
                }
                v.extend([("post_norm.weight", vec![dm]), ("post_norm.bias", vec![dm])]);
                if self.ttt_use_gate {
                    v.push(("g_proj.weight", vec![dm, dm]));
                }
                v.push(("o_proj.weight", vec![dm, dm]));
            }
            MixerKind::Gdn => v.extend([
                ("q_proj.weight", vec![dm, dm]),
                ("k_proj.weight", vec![dm, dm]),
                ("v_proj.weight", vec![dm, dm]),
                ("a_proj.weight", vec![nh, dm]),
                ("dt_bias", vec![nh]),
                ("A_log", vec![nh]),
                ("b_proj.weight", vec![nh, dm]),
                ("g_proj.weight", vec![dm, dm]),
                ("o_norm.weight", vec![d]),
                ("o_proj.weight", vec![dm, dm]),
            ]),
            MixerKind::KvAttention => v.extend([
                ("q_proj.weight", vec![dm, dm]),
                ("k_proj.weight", vec![dm, dm]),
                ("v_proj.weight", vec![dm, dm]),
                ("o_proj.weight", vec![dm, dm]),
            ]),
            MixerKind::None => {}
        }
        Ok(v.into_iter().map(|(n, s)| (n.to_string(), s)).collect())
    }
}

/// A temporal mixer: maps one evaluation's tokens `[n, D]` to `[n, D]` given the state
/// entering the step, without changing it; the evaluation's new state goes to a
/// [`Pending`] that [`MixerState::commit`] makes current (see `state.rs`).
pub trait TemporalMixer {
    /// Which mixer.
    fn kind(&self) -> MixerKind;
    /// Width D.
    fn d_model(&self) -> usize;
    /// A fresh state (learned `W0`, zero `S`, empty cache).
    fn new_state(&self) -> MixerState;
    /// Resets `state` in place (on `is_first`); errors if it belongs to another mixer.
    fn reset(&self, state: &mut MixerState) -> Result<()>;
    /// Pulls the fast weights part of the way back to `W0`: `W ← W0 + (1 − λ)(W − W0)`, an
    /// inference option that bounds their drift over very long episodes (docs/model.md
    /// "State decay"). A no-op for mixers without fast weights (GDN's state has its own
    /// learned decay).
    fn decay_toward_init(&self, state: &mut MixerState, lambda: f32) -> Result<()> {
        let _ = (state, lambda);
        Ok(())
    }
    /// One evaluation from `state` into `out` (reshaped to `[n, D]`); its update goes to
    /// `pending`, whose buffers it reuses (no allocation once warm).
    ///
    /// # Shapes: x [n, D] → out [n, D]
    fn forward_into(
        &self,
        x: &Matrix,
        state: &MixerState,
        pending: &mut Pending,
        out: &mut Matrix,
    ) -> Result<()>;

    /// [`TemporalMixer::forward_into`] into a new matrix.
    ///
    /// # Shapes: x [n, D] → [n, D]
    fn forward(&self, x: &Matrix, state: &MixerState, pending: &mut Pending) -> Result<Matrix> {
        let mut out = Matrix::default();
        self.forward_into(x, state, pending, &mut out)?;
        Ok(out)
    }

    /// One evaluation that advances the state at once (training-style step).
    ///
    /// # Shapes: x [n, D] → [n, D]
    fn step(&self, x: &Matrix, state: &mut MixerState, pending: &mut Pending) -> Result<Matrix> {
        let out = self.forward(x, state, pending)?;
        state.commit(pending)?;
        Ok(out)
    }
}

/// The no-branch baseline: outputs zeros and keeps an empty state (a block should skip
/// the branch instead; this exists so every config runs through the same code).
#[derive(Debug, Clone)]
pub struct NoMixer {
    d_model: usize,
}

impl NoMixer {
    /// For width `d_model`.
    pub fn new(d_model: usize) -> Self {
        Self { d_model }
    }
}

impl TemporalMixer for NoMixer {
    fn kind(&self) -> MixerKind {
        MixerKind::None
    }
    fn d_model(&self) -> usize {
        self.d_model
    }
    fn new_state(&self) -> MixerState {
        MixerState::fixed(MixerKind::None, Vec::new())
    }
    fn reset(&self, state: &mut MixerState) -> Result<()> {
        check_kind(MixerKind::None, state)?;
        state.mark_reset();
        Ok(())
    }
    fn forward_into(
        &self,
        x: &Matrix,
        state: &MixerState,
        pending: &mut Pending,
        out: &mut Matrix,
    ) -> Result<()> {
        check_input("none", x, self.d_model)?;
        check_kind(MixerKind::None, state)?;
        pending.prepare_fixed(state);
        out.reset_zeros(x.rows(), self.d_model);
        Ok(())
    }
}

/// Errors unless `state` belongs to a `kind` mixer.
pub(crate) fn check_kind(kind: MixerKind, state: &MixerState) -> Result<()> {
    if state.kind() != kind {
        return Err(Error::State(format!(
            "a `{kind}` mixer was given a `{}` state",
            state.kind()
        )));
    }
    Ok(())
}

/// Errors unless `x` is `[n ≥ 1, d_model]`.
pub(crate) fn check_input(op: &str, x: &Matrix, d_model: usize) -> Result<()> {
    if x.cols() != d_model || x.rows() == 0 {
        return Err(Error::shape(
            format!("{op} input x"),
            format!("[n >= 1, {d_model}]"),
            &x.shape(),
        ));
    }
    Ok(())
}

/// The per-evaluation and reset check (no allocation): the state holds `lens.len()`
/// tensors with these element counts, so every head slice is in bounds. Names and shapes
/// are fixed when the state is made ([`TemporalMixer::new_state`]) and checked against
/// it by [`crate::FastWeightState::restore`].
pub(crate) fn check_lens(state: &MixerState, lens: &[usize]) -> Result<()> {
    let t = state.tensors();
    if t.len() != lens.len() || t.iter().zip(lens).any(|(t, &n)| t.data.len() != n) {
        let got: Vec<usize> = t.iter().map(|t| t.data.len()).collect();
        return Err(Error::State(format!(
            "`{}` state holds tensors of {got:?} elements, this layer needs {lens:?}",
            state.kind()
        )));
    }
    Ok(())
}

/// Any temporal mixer, chosen by [`MixerConfig::mixer`].
#[derive(Debug, Clone)]
pub enum Mixer {
    /// TTT-MLP.
    TttMlp(TttMlp),
    /// TTT-Linear.
    TttLinear(TttLinear),
    /// Gated DeltaNet.
    Gdn(Gdn),
    /// KV-cache attention.
    KvAttention(KvAttention),
    /// No branch.
    None(NoMixer),
}

impl Mixer {
    /// Loads the mixer named by `cfg.mixer` from `w` (the `...temporal` prefix).
    pub fn load(cfg: &MixerConfig, w: &Weights) -> Result<Self> {
        Ok(match cfg.mixer {
            MixerKind::TttMlp => Self::TttMlp(TttMlp::load(cfg, w)?),
            MixerKind::TttLinear => Self::TttLinear(TttLinear::load(cfg, w)?),
            MixerKind::Gdn => Self::Gdn(Gdn::load(cfg, w)?),
            MixerKind::KvAttention => Self::KvAttention(KvAttention::load(cfg, w)?),
            MixerKind::None => Self::None(NoMixer::new(cfg.d_model)),
        })
    }

    fn inner(&self) -> &dyn TemporalMixer {
        match self {
            Self::TttMlp(m) => m,
            Self::TttLinear(m) => m,
            Self::Gdn(m) => m,
            Self::KvAttention(m) => m,
            Self::None(m) => m,
        }
    }
}

impl TemporalMixer for Mixer {
    fn kind(&self) -> MixerKind {
        self.inner().kind()
    }
    fn d_model(&self) -> usize {
        self.inner().d_model()
    }
    fn new_state(&self) -> MixerState {
        self.inner().new_state()
    }
    fn reset(&self, state: &mut MixerState) -> Result<()> {
        self.inner().reset(state)
    }
    fn decay_toward_init(&self, state: &mut MixerState, lambda: f32) -> Result<()> {
        self.inner().decay_toward_init(state, lambda)
    }
    fn forward_into(
        &self,
        x: &Matrix,
        state: &MixerState,
        pending: &mut Pending,
        out: &mut Matrix,
    ) -> Result<()> {
        self.inner().forward_into(x, state, pending, out)
    }
}

/// `w ← w0 + keep·(w − w0)` elementwise (the state decay of [`TemporalMixer`]).
pub(crate) fn pull_toward(w: &mut [f32], w0: &[f32], keep: f32) {
    for (w, &w0) in w.iter_mut().zip(w0) {
        *w = w0 + keep * (*w - w0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decay_pulls_fast_weights_toward_w0_and_leaves_other_states() {
        use crate::test_util::{RandMat, random_weights};
        let mut r = RandMat::new(11);
        for kind in MixerKind::ALL {
            let cfg = MixerConfig::new(kind, 16, 2);
            let w = random_weights(&cfg, &mut r);
            let m = w.build(|w| Mixer::load(&cfg, w)).unwrap();
            let w0 = m.new_state();
            let x = r.mat(5, 16, 1.0).cast::<f32>();
            let mut state = m.new_state();
            let mut pending = Pending::new();
            for _ in 0..3 {
                m.forward(&x, &state, &mut pending).unwrap();
                state.commit(&mut pending).unwrap();
            }
            let before = state.clone();
            m.decay_toward_init(&mut state, 0.25).unwrap();
            let ttt = matches!(kind, MixerKind::TttMlp | MixerKind::TttLinear);
            for ((t, b), t0) in state
                .tensors()
                .iter()
                .zip(before.tensors())
                .zip(w0.tensors())
            {
                for ((&v, &vb), &v0) in t.data.iter().zip(&b.data).zip(&t0.data) {
                    let want = if ttt { v0 + 0.75 * (vb - v0) } else { vb };
                    assert!(
                        (v - want).abs() <= 1e-6 * want.abs().max(1.0),
                        "{kind} {}",
                        t.name
                    );
                }
            }
            assert_eq!(
                state.steps(),
                before.steps(),
                "{kind}: the step count is kept"
            );
            if ttt {
                assert_ne!(state.tensors(), before.tensors(), "{kind}: moved");
                // Another mixer's state is refused, not decayed.
                let other = if kind == MixerKind::TttMlp {
                    MixerKind::TttLinear
                } else {
                    MixerKind::TttMlp
                };
                let oc = MixerConfig::new(other, 16, 2);
                let om = random_weights(&oc, &mut r)
                    .build(|w| Mixer::load(&oc, w))
                    .unwrap();
                assert!(m.decay_toward_init(&mut om.new_state(), 0.1).is_err());
            }
        }
    }

    #[test]
    fn kinds_parse_and_round_trip() {
        for k in MixerKind::ALL {
            assert_eq!(k.name().parse::<MixerKind>().unwrap(), k);
            assert_eq!(MixerKind::from_code(k.code()), Some(k));
        }
        assert!("ttt-mlp".parse::<MixerKind>().is_err());
        assert_eq!(MixerKind::from_code(9), None);
    }

    #[test]
    fn config_reads_policy_json_with_defaults() {
        let json = r#"{"name": "small", "d_model": 256, "n_heads": 4, "mixer": "ttt_linear",
                       "ttt_qk_l2_norm": true, "horizon": 16}"#;
        let c: MixerConfig = serde_json::from_str(json).unwrap();
        assert_eq!(c.mixer, MixerKind::TttLinear);
        assert_eq!(c.head_dim().unwrap(), 64);
        assert!(c.ttt_qk_l2_norm && c.ttt_use_gate);
        assert_eq!(c.base_lr(), 1.0);
        assert_eq!(MixerConfig::default().base_lr(), 0.1);
        assert_eq!(c.ln_eps, 1e-6);
        assert!(serde_json::from_str::<MixerConfig>(r#"{"mixer": "lstm"}"#).is_err());
        assert!(MixerConfig::new(MixerKind::Gdn, 10, 3).head_dim().is_err());
        let specs = MixerConfig::new(MixerKind::TttMlp, 8, 2)
            .tensor_specs()
            .unwrap();
        assert!(specs.contains(&("W1_0".to_string(), vec![2, 4, 16])));
    }
}
