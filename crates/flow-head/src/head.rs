//! The action head `head.*` (docs/design.md §3.3, docs/model.md "Action head"): token embedding,
//! the DiT blocks, the final AdaLN and `action_out`, for one evaluation at noise level τ.
//!
//! Token order of an evaluation: `[state, registers 0..R−1, actions 0..H−1]`,
//! `n = 1 + R + H`. On a context-only step the state token is `no_state` and the action
//! tokens are `no_action + action_pos[h]` (evaluated at τ = 0).

use ttt_core::attention::rows_from;
use ttt_core::{
    AttentionScratch, KvCache, Linear, Matrix, MixerConfig, MixerKind, MixerState, Pending,
    TemporalMixer, Weights,
};

use crate::adaln::modulate_into;
use crate::block::{BlockScratch, DitBlock};
use crate::config::HeadConfig;
use crate::embed::{ActionIn, ActionInScratch, StateMlp, TimeMlp, silu_inplace, sinusoidal_into};
use crate::error::{Error, Result};

/// Everything of an evaluation that depends on τ only: the sinusoid, every block's six
/// AdaLN chunks and the final (shift, scale). The K values of τ are fixed, so a policy
/// computes these once at load.
#[derive(Debug, Clone)]
pub struct TimeCond {
    /// τ.
    pub tau: f32,
    /// `sinus(τ)` `[D]`.
    pub sinus: Vec<f32>,
    /// Per block, `adaln(silu(c))` `[6D]`.
    pub blocks: Vec<Vec<f32>>,
    /// `final_adaln(silu(c))` `[2D]` (shift, scale).
    pub final_mod: Vec<f32>,
}

/// Reusable buffers of [`FlowHead::evaluate`] (keep one per policy: no per-step growth).
#[derive(Debug, Clone, Default)]
pub struct EvalScratch {
    h: Matrix,
    act: Matrix,
    act_in: ActionInScratch,
    block: BlockScratch,
    out_in: Matrix,
    v: Matrix,
}

/// One episode of a batched evaluation ([`FlowHead::evaluate_batch`]): its state token,
/// its x_τ, its VL keys/values, its temporal state and where the updates go.
#[derive(Debug)]
pub struct BatchEpisode<'a> {
    /// `state_mlp(q̂)` `[D]`.
    pub state_token: &'a [f32],
    /// x_τ `[H, A]` (the sampler integrates it in place between evaluations).
    pub x: &'a mut Matrix,
    /// Per block, the cross-attention keys/values of this episode's VL tokens.
    pub cross: &'a [KvCache],
    /// The state entering the step, one per temporal block (unchanged).
    pub states: &'a [MixerState],
    /// The updates of the evaluation that advances the state.
    pub pendings: &'a mut [Pending],
    /// Where the other evaluations' updates go (`state_advance = "first"`), if anywhere.
    pub spare: Option<&'a mut [Pending]>,
}

/// Reusable buffers of [`FlowHead::evaluate_batch`].
#[derive(Debug, Clone, Default)]
pub struct BatchScratch {
    one: EvalScratch,
    h: Matrix,
    block: BlockScratch,
    seq: Matrix,
    out_in: Matrix,
    v: Matrix,
}

/// The DiT action head.
#[derive(Debug, Clone)]
pub struct FlowHead {
    cfg: HeadConfig,
    mixer: MixerConfig,
    time_mlp: TimeMlp,
    state_mlp: StateMlp,
    no_state: Vec<f32>,
    registers: Matrix,
    action_in: ActionIn,
    action_pos: Matrix,
    no_action: Vec<f32>,
    blocks: Vec<DitBlock>,
    final_adaln: Linear,
    action_out: Linear,
}

impl FlowHead {
    /// Loads every `head.*` tensor under `w` (the `head` prefix). Problems are recorded
    /// in `w` (see [`ttt_core::Weights`]); call `finish` on the root afterwards.
    pub fn load(cfg: &HeadConfig, mixer: &MixerConfig, w: &Weights) -> Result<Self> {
        cfg.validate()?;
        cfg.check_mixer(mixer)?;
        let (dm, r, hz) = (cfg.d_model, cfg.n_registers, cfg.horizon);
        let blocks = (0..cfg.dit_blocks)
            .map(|i| DitBlock::load(cfg, mixer, &w.pp(format!("blocks.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            mixer: mixer.clone(),
            time_mlp: TimeMlp::load(&w.pp("time_mlp"), dm)?,
            state_mlp: StateMlp::load(&w.pp("state_mlp"), cfg.state_dim, dm)?,
            no_state: w.vector("no_state", dm),
            registers: w.matrix("registers", r, dm),
            action_in: ActionIn::load(&w.pp("action_in"), cfg.action_dim, dm)?,
            action_pos: w.matrix("action_pos", hz, dm),
            no_action: w.vector("no_action", dm),
            blocks,
            final_adaln: Linear::load(&w.pp("final_adaln"), dm, 2 * dm, true)?,
            action_out: Linear::load(&w.pp("action_out"), dm, cfg.action_dim, true)?,
        })
    }

    /// Every tensor the head loads, `(name under the head prefix, shape)`, in load order
    /// (for writers of random checkpoints and for shape reports).
    pub fn tensor_specs(
        cfg: &HeadConfig,
        mixer: &MixerConfig,
    ) -> Result<Vec<(String, Vec<usize>)>> {
        cfg.validate()?;
        cfg.check_mixer(mixer)?;
        let (dm, s, a, r, hz) = (
            cfg.d_model,
            cfg.state_dim,
            cfg.action_dim,
            cfg.n_registers,
            cfg.horizon,
        );
        let hid = cfg.mlp_ratio * dm;
        let mut v: Vec<(String, Vec<usize>)> = Vec::new();
        let lin =
            |v: &mut Vec<(String, Vec<usize>)>, name: &str, o: usize, i: usize, bias: bool| {
                v.push((format!("{name}.weight"), vec![o, i]));
                if bias {
                    v.push((format!("{name}.bias"), vec![o]));
                }
            };
        lin(&mut v, "time_mlp.fc1", dm, dm, true);
        lin(&mut v, "time_mlp.fc2", dm, dm, true);
        lin(&mut v, "state_mlp.fc1", dm, s, true);
        lin(&mut v, "state_mlp.fc2", dm, dm, true);
        v.push(("no_state".into(), vec![dm]));
        v.push(("registers".into(), vec![r, dm]));
        lin(&mut v, "action_in.fc1", dm, a, true);
        lin(&mut v, "action_in.fc2", dm, 2 * dm, true);
        lin(&mut v, "action_in.fc3", dm, dm, true);
        v.push(("action_pos".into(), vec![hz, dm]));
        v.push(("no_action".into(), vec![dm]));
        let mixer_specs = mixer.tensor_specs()?;
        for i in 0..cfg.dit_blocks {
            let b = format!("blocks.{i}");
            lin(&mut v, &format!("{b}.adaln"), 6 * dm, dm, true);
            for att in ["self_attn", "cross_attn"] {
                for p in ["q_proj", "k_proj", "v_proj", "o_proj"] {
                    lin(&mut v, &format!("{b}.{att}.{p}"), dm, dm, true);
                }
            }
            if mixer.mixer != MixerKind::None {
                v.push((format!("{b}.temporal_norm.weight"), vec![dm]));
                v.push((format!("{b}.temporal_norm.bias"), vec![dm]));
                for (name, shape) in &mixer_specs {
                    v.push((format!("{b}.temporal.{name}"), shape.clone()));
                }
                v.push((format!("{b}.gate_alpha"), vec![dm]));
            }
            lin(&mut v, &format!("{b}.ffn.fc1"), hid, dm, true);
            lin(&mut v, &format!("{b}.ffn.fc2"), dm, hid, true);
        }
        lin(&mut v, "final_adaln", 2 * dm, dm, true);
        lin(&mut v, "action_out", a, dm, true);
        Ok(v)
    }

    /// The head's sizes.
    pub fn config(&self) -> &HeadConfig {
        &self.cfg
    }

    /// The temporal mixer config.
    pub fn mixer_config(&self) -> &MixerConfig {
        &self.mixer
    }

    /// The blocks.
    pub fn blocks(&self) -> &[DitBlock] {
        &self.blocks
    }

    /// Number of blocks with a temporal branch (all or none).
    pub fn n_temporal(&self) -> usize {
        if self.mixer.mixer == MixerKind::None {
            0
        } else {
            self.blocks.len()
        }
    }

    /// Fresh temporal states (W0, zero S, empty caches), one per block with a branch.
    pub fn new_states(&self) -> Vec<MixerState> {
        self.blocks
            .iter()
            .filter_map(|b| b.temporal().map(|t| t.mixer().new_state()))
            .collect()
    }

    /// Resets every state in place (on `is_first`).
    pub fn reset_states(&self, states: &mut [MixerState]) -> Result<()> {
        check_count("states", self.n_temporal(), states.len())?;
        let branches = self.blocks.iter().filter_map(|b| b.temporal());
        for (t, s) in branches.zip(states) {
            t.mixer().reset(s)?;
        }
        Ok(())
    }

    /// Pulls every temporal state part of the way back to its `W0`
    /// ([`TemporalMixer::decay_toward_init`]).
    pub fn decay_states(&self, states: &mut [MixerState], lambda: f32) -> Result<()> {
        check_count("states", self.n_temporal(), states.len())?;
        let branches = self.blocks.iter().filter_map(|b| b.temporal());
        for (t, s) in branches.zip(states) {
            t.mixer().decay_toward_init(s, lambda)?;
        }
        Ok(())
    }

    /// The τ-only parts of an evaluation.
    pub fn time_cond(&self, tau: f32) -> Result<TimeCond> {
        let mut c = self.time_mlp.forward(tau)?;
        silu_inplace(&mut c);
        let blocks = self
            .blocks
            .iter()
            .map(|b| b.modulation(&c))
            .collect::<Result<Vec<_>>>()?;
        let mut sinus = vec![0.0; self.cfg.d_model];
        sinusoidal_into(tau, &mut sinus);
        Ok(TimeCond {
            tau,
            sinus,
            blocks,
            final_mod: self.final_adaln.forward(&c)?.into_vec(),
        })
    }

    /// Per block, the cross-attention keys/values of the VL tokens (once per step, reused
    /// by every evaluation).
    ///
    /// # Shapes: vl [m, D] → per block k, v [m, D]
    pub fn cross_kv(&self, vl: &Matrix) -> Result<Vec<KvCache>> {
        let mut caches = Vec::new();
        self.cross_kv_into(vl, &mut caches, &mut AttentionScratch::default())?;
        Ok(caches)
    }

    /// [`FlowHead::cross_kv`] into `caches` (one per block), reusing their buffers.
    pub fn cross_kv_into(
        &self,
        vl: &Matrix,
        caches: &mut Vec<KvCache>,
        s: &mut AttentionScratch,
    ) -> Result<()> {
        caches.resize_with(self.blocks.len(), KvCache::default);
        for (b, c) in self.blocks.iter().zip(caches.iter_mut()) {
            b.cross_kv_into(vl, c, s)?;
        }
        Ok(())
    }

    /// The state token `state_mlp(q̂)`.
    ///
    /// # Shapes: q̂ [S] (normalized) → [D]
    pub fn state_token(&self, q_hat: &[f32]) -> Result<Vec<f32>> {
        let q = Matrix::from_vec(1, q_hat.len(), q_hat.to_vec())?;
        let (mut h, mut out) = (Matrix::default(), Matrix::default());
        self.state_token_into(&q, &mut h, &mut out)?;
        Ok(out.into_vec())
    }

    /// [`FlowHead::state_token`] from `q̂ [1, S]` into `out [1, D]` (`h`: hidden buffer).
    pub fn state_token_into(&self, q_hat: &Matrix, h: &mut Matrix, out: &mut Matrix) -> Result<()> {
        self.state_mlp.forward_into(q_hat, h, out)
    }

    /// Fills `s.h` with the evaluation's input tokens. `acting = Some((state token, x_τ))`
    /// for an acting step, `None` for a context-only step (`no_state`, `no_action`).
    fn embed_tokens(
        &self,
        acting: Option<(&[f32], &Matrix)>,
        tc: &TimeCond,
        s: &mut EvalScratch,
    ) -> Result<()> {
        let (dm, r, hz) = (self.cfg.d_model, self.cfg.n_registers, self.cfg.horizon);
        let n = self.cfg.n_tokens();
        if s.h.shape() != [n, dm] {
            s.h.reset_zeros(n, dm);
        }
        match acting {
            Some((state_tok, x)) => {
                if state_tok.len() != dm || x.shape() != [hz, self.cfg.action_dim] {
                    return Err(Error::Input {
                        field: "tokens",
                        expected: format!(
                            "state token [{dm}], x_τ [{hz}, {}]",
                            self.cfg.action_dim
                        ),
                        got: format!("state token [{}], x_τ {:?}", state_tok.len(), x.shape()),
                    });
                }
                s.h.row_mut(0).copy_from_slice(state_tok);
                self.action_in
                    .forward_into(x, &tc.sinus, &mut s.act, &mut s.act_in)?;
                for j in 0..hz {
                    let dst = s.h.row_mut(1 + r + j);
                    for ((o, a), p) in dst.iter_mut().zip(s.act.row(j)).zip(self.action_pos.row(j))
                    {
                        *o = a + p;
                    }
                }
            }
            None => {
                s.h.row_mut(0).copy_from_slice(&self.no_state);
                for j in 0..hz {
                    let dst = s.h.row_mut(1 + r + j);
                    for ((o, a), p) in dst
                        .iter_mut()
                        .zip(&self.no_action)
                        .zip(self.action_pos.row(j))
                    {
                        *o = a + p;
                    }
                }
            }
        }
        for i in 0..r {
            s.h.row_mut(1 + i).copy_from_slice(self.registers.row(i));
        }
        Ok(())
    }

    /// One DiT pass at `tc.tau`. Every temporal branch reads `states[i]` (the state
    /// entering the step, unchanged) and writes its update into `pendings[i]`; the caller
    /// commits the pendings of the step's last evaluation.
    ///
    /// `acting`: `Some((state token [D], x_τ [H, A]))`, or `None` for a context-only
    /// evaluation. Returns the velocity.
    ///
    /// # Shapes: cross per block k, v [m, D]; states, pendings [n_temporal] → v [H, A]
    pub fn evaluate<'s>(
        &self,
        acting: Option<(&[f32], &Matrix)>,
        tc: &TimeCond,
        cross: &[KvCache],
        states: &[MixerState],
        pendings: &mut [Pending],
        s: &'s mut EvalScratch,
    ) -> Result<&'s Matrix> {
        check_count("cross keys/values", self.blocks.len(), cross.len())?;
        check_count("time conditioning", self.blocks.len(), tc.blocks.len())?;
        check_count("states", self.n_temporal(), states.len())?;
        check_count("pendings", self.n_temporal(), pendings.len())?;
        self.embed_tokens(acting, tc, s)?;
        let mut t = 0;
        for (i, b) in self.blocks.iter().enumerate() {
            let temporal = if b.temporal().is_some() {
                let pair = (&states[t], &mut pendings[t]);
                t += 1;
                Some(pair)
            } else {
                None
            };
            b.forward(&mut s.h, &tc.blocks[i], &cross[i], temporal, &mut s.block)?;
        }
        let (dm, hz) = (self.cfg.d_model, self.cfg.horizon);
        let n = s.h.rows();
        let (shift, scale) = tc.final_mod.split_at(dm);
        modulate_into(
            &s.h,
            n - hz..n,
            shift,
            scale,
            self.cfg.ln_eps,
            &mut s.out_in,
        )?;
        self.action_out.forward_into(&s.out_in, &mut s.v)?;
        Ok(&s.v)
    }
}

impl FlowHead {
    /// [`FlowHead::evaluate`] of an acting step for `episodes.len()` independent episodes
    /// at once: their tokens are stacked, so every product reads its weights once for the
    /// batch, while the attention and the temporal mixers run per episode. Each episode's
    /// updates go to its `pendings` (or its `spare` when `into_spare`). Returns the
    /// velocities, episode `b`'s in rows `b·H..(b+1)·H`; each equals what
    /// [`FlowHead::evaluate`] returns for that episode alone.
    ///
    /// # Shapes: per episode state token [D], x_τ [H, A] → v [B·H, A]
    pub fn evaluate_batch<'s>(
        &self,
        episodes: &mut [BatchEpisode<'_>],
        tc: &TimeCond,
        into_spare: bool,
        s: &'s mut BatchScratch,
    ) -> Result<&'s Matrix> {
        check_count("time conditioning", self.blocks.len(), tc.blocks.len())?;
        if episodes.is_empty() {
            return Err(Error::Input {
                field: "episodes",
                expected: "at least one episode".into(),
                got: "0".into(),
            });
        }
        for e in episodes.iter() {
            check_count("cross keys/values", self.blocks.len(), e.cross.len())?;
            check_count("states", self.n_temporal(), e.states.len())?;
            check_count("pendings", self.n_temporal(), e.pendings.len())?;
            if into_spare {
                let spare = e.spare.as_deref().map_or(0, <[Pending]>::len);
                check_count("spare pendings", self.n_temporal(), spare)?;
            }
        }
        let (dm, hz, n, b) = (
            self.cfg.d_model,
            self.cfg.horizon,
            self.cfg.n_tokens(),
            episodes.len(),
        );
        if s.h.shape() != [b * n, dm] {
            s.h.reset_zeros(b * n, dm);
        }
        for (i, e) in episodes.iter().enumerate() {
            self.embed_tokens(Some((e.state_token, &*e.x)), tc, &mut s.one)?;
            rows_from(&mut s.h, i * n, &s.one.h);
        }
        let mut t = 0;
        for (i, blk) in self.blocks.iter().enumerate() {
            let slot = blk.temporal().map(|_| {
                t += 1;
                (t - 1, into_spare)
            });
            blk.forward_batch(&mut s.h, &tc.blocks[i], episodes, i, slot, &mut s.block)?;
        }
        let (shift, scale) = tc.final_mod.split_at(dm);
        if s.out_in.shape() != [b * hz, dm] {
            s.out_in.reset_zeros(b * hz, dm);
        }
        for i in 0..b {
            let end = (i + 1) * n;
            modulate_into(
                &s.h,
                end - hz..end,
                shift,
                scale,
                self.cfg.ln_eps,
                &mut s.seq,
            )?;
            rows_from(&mut s.out_in, i * hz, &s.seq);
        }
        self.action_out.forward_into(&s.out_in, &mut s.v)?;
        Ok(&s.v)
    }
}

fn check_count(field: &'static str, want: usize, got: usize) -> Result<()> {
    if want != got {
        return Err(Error::Input {
            field,
            expected: format!("{want} entries"),
            got: format!("{got}"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampler::{euler_taus, sample};
    use ttt_core::MapSource;
    use ttt_core::init::SplitMix64;

    fn small() -> HeadConfig {
        HeadConfig {
            d_model: 16,
            n_heads: 2,
            dit_blocks: 2,
            n_registers: 2,
            horizon: 3,
            num_inference_steps: 3,
            state_dim: 4,
            action_dim: 5,
            mlp_ratio: 2,
            ln_eps: 1e-6,
        }
    }

    fn random_head(cfg: &HeadConfig, kind: MixerKind, gate: f32) -> FlowHead {
        let mixer = MixerConfig::new(kind, cfg.d_model, cfg.n_heads);
        let mut rng = SplitMix64::new(11);
        let mut m = MapSource::new();
        for (name, shape) in FlowHead::tensor_specs(cfg, &mixer).unwrap() {
            let n: usize = shape.iter().product();
            let data = if name.ends_with("gate_alpha") {
                vec![gate; n]
            } else if name.ends_with("A_log") {
                vec![-2.0; n]
            } else {
                rng.fill(n, 0.4)
            };
            m.insert(format!("head.{name}"), &shape, data).unwrap();
        }
        let w = Weights::new(m);
        let head = FlowHead::load(cfg, &mixer, &w.pp("head")).unwrap();
        w.finish().unwrap();
        assert!(w.unused().is_empty(), "specs list more than the head loads");
        head
    }

    fn run(head: &FlowHead, states: &mut [MixerState], vl: &Matrix, steps: usize) -> Vec<f32> {
        let cfg = head.config();
        let conds: Vec<TimeCond> = euler_taus(cfg.num_inference_steps)
            .into_iter()
            .map(|t| head.time_cond(t).unwrap())
            .collect();
        let cross = head.cross_kv(vl).unwrap();
        let mut pend: Vec<Pending> = states.iter().map(|_| Pending::new()).collect();
        let mut sc = EvalScratch::default();
        let mut out = Vec::new();
        for t in 0..steps {
            let q: Vec<f32> = (0..cfg.state_dim).map(|i| (i + t) as f32 * 0.1).collect();
            let tok = head.state_token(&q).unwrap();
            let mut x = Matrix::from_fn(cfg.horizon, cfg.action_dim, |i, j| {
                ((i * 7 + j * 3 + t) as f32).sin()
            });
            sample(
                head, &tok, &mut x, &conds, &cross, states, &mut pend, None, &mut sc,
            )
            .unwrap();
            for (s, p) in states.iter_mut().zip(pend.iter_mut()) {
                s.commit(p).unwrap();
            }
            out.extend_from_slice(x.data());
        }
        out
    }

    #[test]
    fn specs_load_and_silent_gate_equals_no_branch() {
        let cfg = small();
        let vl = Matrix::from_fn(7, cfg.d_model, |i, j| ((i * 5 + j) as f32 * 0.3).cos());
        let none = random_head(&cfg, MixerKind::None, 0.0);
        assert_eq!(none.n_temporal(), 0);
        let base = run(&none, &mut [], &vl, 3);
        for kind in [
            MixerKind::TttMlp,
            MixerKind::TttLinear,
            MixerKind::Gdn,
            MixerKind::KvAttention,
        ] {
            // Same weights but the gate: a live gate must change the actions.
            let silent = random_head(&cfg, kind, 0.0);
            let live = random_head(&cfg, kind, 0.5);
            let mut s0 = silent.new_states();
            let mut s1 = live.new_states();
            let a = run(&silent, &mut s0, &vl, 3);
            let b = run(&live, &mut s1, &vl, 3);
            assert_eq!(a.len(), base.len());
            let diff = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(
                diff > 1e-4,
                "{kind}: the gated branch changed nothing ({diff})"
            );
            // The silent run does not depend on the temporal state: a reset mid-way
            // gives the same actions.
            let mut s2 = silent.new_states();
            let first = run(&silent, &mut s2, &vl, 2);
            silent.reset_states(&mut s2).unwrap();
            assert!(s2.iter().all(|s| s.steps() == 0));
            let again = run(&silent, &mut s2, &vl, 1);
            let whole = [first, again].concat();
            let mut s3 = silent.new_states();
            let fresh = run(&silent, &mut s3, &vl, 2);
            assert_eq!(&whole[..fresh.len()], &fresh[..]);
            assert!(s1.iter().all(|s| s.steps() == 3));
        }
    }

    #[test]
    fn evaluations_read_the_same_state_and_context_tokens_differ() {
        let cfg = small();
        let head = random_head(&cfg, MixerKind::TttMlp, 0.5);
        let vl = Matrix::from_fn(5, cfg.d_model, |i, j| ((i + 2 * j) as f32 * 0.2).sin());
        let cross = head.cross_kv(&vl).unwrap();
        let states = head.new_states();
        let before = states.clone();
        let mut pend: Vec<Pending> = states.iter().map(|_| Pending::new()).collect();
        let mut sc = EvalScratch::default();
        let tc = head.time_cond(0.0).unwrap();
        let ctx = head
            .evaluate(None, &tc, &cross, &states, &mut pend, &mut sc)
            .unwrap()
            .clone();
        assert_eq!(states, before, "an evaluation must not touch the state");
        assert!(pend.iter().all(|p| p.is_ready()));
        let tok = head.state_token(&[0.1, -0.2, 0.3, 0.0]).unwrap();
        let x = Matrix::zeros(cfg.horizon, cfg.action_dim);
        let act = head
            .evaluate(Some((&tok, &x)), &tc, &cross, &states, &mut pend, &mut sc)
            .unwrap()
            .clone();
        assert!(ctx.max_abs_diff(&act).unwrap() > 1e-4);
        // Wrong counts are errors, not panics.
        assert!(
            head.evaluate(None, &tc, &cross[..1], &states, &mut pend, &mut sc)
                .is_err()
        );
        assert!(
            head.evaluate(None, &tc, &cross, &states[..1], &mut pend, &mut sc)
                .is_err()
        );
        let bad = Matrix::zeros(cfg.horizon + 1, cfg.action_dim);
        assert!(
            head.evaluate(Some((&tok, &bad)), &tc, &cross, &states, &mut pend, &mut sc)
                .is_err()
        );
    }

    #[test]
    fn with_spare_pendings_the_first_evaluation_advances() {
        // sample(.., Some(spare), ..) leaves the τ = 0 evaluation's update in `pendings`:
        // the same update as a one-step sampler (K = 1: τ = 0 only) from the same x_0.
        let cfg = small();
        let vl = Matrix::from_fn(6, cfg.d_model, |i, j| ((i * 3 + j) as f32 * 0.1).sin());
        for kind in [MixerKind::TttMlp, MixerKind::Gdn, MixerKind::KvAttention] {
            let head = random_head(&cfg, kind, 0.5);
            let cross = head.cross_kv(&vl).unwrap();
            let conds: Vec<TimeCond> = euler_taus(cfg.num_inference_steps)
                .into_iter()
                .map(|t| head.time_cond(t).unwrap())
                .collect();
            let tok = head.state_token(&[0.1, -0.2, 0.3, 0.0]).unwrap();
            let x0 = Matrix::from_fn(cfg.horizon, cfg.action_dim, |i, j| {
                ((i * 7 + j * 3) as f32).sin()
            });
            let mut sc = EvalScratch::default();
            let advance = |conds: &[TimeCond], spare: bool, sc: &mut EvalScratch| {
                let mut states = head.new_states();
                let mut pend: Vec<Pending> = states.iter().map(|_| Pending::new()).collect();
                let mut extra: Vec<Pending> = states.iter().map(|_| Pending::new()).collect();
                let mut x = x0.clone();
                let sp = if spare { Some(&mut extra[..]) } else { None };
                sample(
                    &head, &tok, &mut x, conds, &cross, &states, &mut pend, sp, sc,
                )
                .unwrap();
                for (s, p) in states.iter_mut().zip(pend.iter_mut()) {
                    s.commit(p).unwrap();
                }
                (states, x)
            };
            let (first, x_first) = advance(&conds, true, &mut sc);
            let (one, _) = advance(&conds[..1], false, &mut sc);
            let (last, x_last) = advance(&conds, false, &mut sc);
            assert_eq!(
                first, one,
                "{kind}: the kept update is the τ = 0 evaluation's"
            );
            assert_ne!(first, last, "{kind}: the last evaluation's update differs");
            assert_eq!(
                x_first, x_last,
                "{kind}: the chunk does not depend on which is kept"
            );
        }
    }

    #[test]
    // One scenario read top to bottom (tests and benches are exempt from the length bound).
    #[allow(clippy::too_many_lines)]
    fn a_batch_of_episodes_steps_as_each_episode_alone() {
        // Three episodes with their own VL tokens, states (advanced by different steps
        // first) and noise: sample_batch gives each the chunk and the update that sample
        // gives it alone, bit for bit, for every mixer and both state_advance rules.
        use crate::sampler::sample_batch;
        let cfg = small();
        for kind in [
            MixerKind::None,
            MixerKind::TttMlp,
            MixerKind::TttLinear,
            MixerKind::Gdn,
            MixerKind::KvAttention,
        ] {
            let head = random_head(&cfg, kind, 0.5);
            let conds: Vec<TimeCond> = euler_taus(cfg.num_inference_steps)
                .into_iter()
                .map(|t| head.time_cond(t).unwrap())
                .collect();
            let b = 3;
            let vls: Vec<Matrix> = (0..b)
                .map(|e| {
                    Matrix::from_fn(4 + e, cfg.d_model, |i, j| {
                        ((i * 3 + j + 5 * e) as f32 * 0.17).sin()
                    })
                })
                .collect();
            let cross: Vec<Vec<KvCache>> = vls.iter().map(|v| head.cross_kv(v).unwrap()).collect();
            let mut states: Vec<Vec<MixerState>> = Vec::new();
            for e in 0..b {
                let mut st = head.new_states();
                run(&head, &mut st, &vls[e], e + 1);
                states.push(st);
            }
            let toks: Vec<Vec<f32>> = (0..b)
                .map(|e| {
                    head.state_token(&[0.1 * e as f32, -0.2, 0.3, 0.05])
                        .unwrap()
                })
                .collect();
            let x0: Vec<Matrix> = (0..b)
                .map(|e| {
                    Matrix::from_fn(cfg.horizon, cfg.action_dim, |i, j| {
                        ((i * 7 + j * 3 + 11 * e) as f32).sin()
                    })
                })
                .collect();
            for spare in [false, true] {
                let nt = head.n_temporal();
                let mut sc = EvalScratch::default();
                let mut alone = Vec::new();
                for e in 0..b {
                    let mut x = x0[e].clone();
                    let mut pend: Vec<Pending> = (0..nt).map(|_| Pending::new()).collect();
                    let mut extra: Vec<Pending> = (0..nt).map(|_| Pending::new()).collect();
                    let sp = if spare { Some(&mut extra[..]) } else { None };
                    sample(
                        &head, &toks[e], &mut x, &conds, &cross[e], &states[e], &mut pend, sp,
                        &mut sc,
                    )
                    .unwrap();
                    let mut st = states[e].clone();
                    for (s, p) in st.iter_mut().zip(pend.iter_mut()) {
                        s.commit(p).unwrap();
                    }
                    alone.push((x, st));
                }
                let mut xs = x0.clone();
                let mut pends: Vec<Vec<Pending>> = (0..b)
                    .map(|_| (0..nt).map(|_| Pending::new()).collect())
                    .collect();
                let mut extras: Vec<Vec<Pending>> = pends.clone();
                let mut eps: Vec<BatchEpisode<'_>> = xs
                    .iter_mut()
                    .zip(pends.iter_mut())
                    .zip(extras.iter_mut())
                    .enumerate()
                    .map(|(e, ((x, p), ex))| BatchEpisode {
                        state_token: &toks[e],
                        x,
                        cross: &cross[e],
                        states: &states[e],
                        pendings: p,
                        spare: if spare { Some(ex) } else { None },
                    })
                    .collect();
                let mut bs = BatchScratch::default();
                sample_batch(&head, &mut eps, &conds, spare, &mut bs).unwrap();
                drop(eps);
                for e in 0..b {
                    let mut st = states[e].clone();
                    for (s, p) in st.iter_mut().zip(pends[e].iter_mut()) {
                        s.commit(p).unwrap();
                    }
                    assert_eq!(
                        xs[e], alone[e].0,
                        "{kind}, spare {spare}: chunk of episode {e}"
                    );
                    assert_eq!(
                        st, alone[e].1,
                        "{kind}, spare {spare}: state of episode {e}"
                    );
                }
            }
            // An empty batch is an error, not a panic.
            let mut bs = BatchScratch::default();
            assert!(
                head.evaluate_batch(&mut [], &conds[0], false, &mut bs)
                    .is_err()
            );
        }
    }
}
