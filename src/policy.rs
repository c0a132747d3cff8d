//! `Policy`: the VL encoder, the flow head and the temporal state, put together
//! (docs/design.md §3.1, §3.4, §6; mirrors python's `RoboTTTPolicy` inference path).
//!
//! A control step ([`Policy::step`]): reset on `is_first`; encode the current frame (and
//! `hist_frames` previous ones) with the instruction; compute every block's
//! cross-attention keys/values once; normalize the state; K Euler evaluations from the
//! noise, each running the temporal mixers from the same `W_t` into the blocks'
//! [`Pending`]s; commit the last evaluation's pendings (`W_{t+1}`); de-normalize the
//! chunk. A context-only step ([`Policy::observe_context`]) is one evaluation at τ = 0
//! with the `no_state` / `no_action` tokens, and advances the state the same way.

use std::path::{Path, PathBuf};

use flow_head::sampler::{sample, sample_batch};
use flow_head::{
    BatchEpisode, BatchScratch, EvalScratch, FlowHead, NoiseRng, TimeCond, euler_taus,
};
use ttt_core::bytes::ByteReader;
use ttt_core::weights::check_specs;
use ttt_core::{
    AttentionScratch, FastWeightState, KvCache, Matrix, Pending, SafetensorsFile, WeightSource,
    Weights,
};

use crate::checkpoint::Metadata;
use crate::config::{PolicyConfig, StateAdvance};
use crate::error::{Error, Problems, Result};
use crate::vl_encoder::{VlEncoder, VlScratch};

/// Most dimensions a [`TensorRef`] records.
pub const MAX_DIMS: usize = 8;

/// A borrowed row-major tensor: data and shape (checked against the policy on use).
#[derive(Debug, Clone, Copy)]
pub struct TensorRef<'a, T> {
    /// Row-major values.
    pub data: &'a [T],
    dims: [usize; MAX_DIMS],
    ndim: usize,
}

impl<'a, T> TensorRef<'a, T> {
    /// `data` with `shape` (a shape of more than [`MAX_DIMS`] axes is kept truncated and
    /// refused on use).
    pub fn new(data: &'a [T], shape: &[usize]) -> Self {
        let mut dims = [0; MAX_DIMS];
        let ndim = shape.len().min(MAX_DIMS);
        dims[..ndim].copy_from_slice(&shape[..ndim]);
        Self {
            data,
            dims,
            // One more than fits marks an over-long shape.
            ndim: if shape.len() > MAX_DIMS {
                MAX_DIMS + 1
            } else {
                ndim
            },
        }
    }

    /// A vector `[data.len()]`.
    pub fn vector(data: &'a [T]) -> Self {
        Self::new(data, &[data.len()])
    }

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.dims[..self.ndim.min(MAX_DIMS)]
    }

    /// True when the shape is `want` and the data holds exactly its elements.
    fn is(&self, want: &[usize]) -> bool {
        self.ndim <= MAX_DIMS
            && self.shape() == want
            && self.data.len() == want.iter().product::<usize>()
    }

    fn describe(&self) -> String {
        let extra = if self.ndim > MAX_DIMS { " (…)" } else { "" };
        if self.data.len() == self.shape().iter().product::<usize>() {
            format!("{:?}{extra}", self.shape())
        } else {
            format!("{:?}{extra} with {} values", self.shape(), self.data.len())
        }
    }
}

/// The inputs of one control step.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Camera images, uint8 `[n_cams, H, W, 3]`, in the checkpoint's camera order.
    pub images: TensorRef<'a, u8>,
    /// Proprioception in physical units (e.g. radians), `[state_dim]`, finite.
    pub state: TensorRef<'a, f32>,
    /// The language instruction (UTF-8; bytes past `max_lang_tokens` are dropped).
    pub instruction: &'a str,
    /// Episode start: the temporal state is reset to `W0` first.
    pub is_first: bool,
    /// The noise x_0 `[horizon, action_dim]` (normalized units); `None` draws it from
    /// the policy's seeded generator.
    pub noise: Option<TensorRef<'a, f32>>,
}

/// The inputs of a context-only step (e.g. a frame of a human video): no state, no action.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Camera images, uint8 `[n_cams, H, W, 3]`.
    pub images: TensorRef<'a, u8>,
    /// The language instruction.
    pub instruction: &'a str,
    /// Episode start.
    pub is_first: bool,
}

/// An action chunk in physical units (e.g. absolute joint targets in radians).
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// H.
    pub horizon: usize,
    /// A.
    pub action_dim: usize,
    /// Row-major `[horizon, action_dim]`.
    pub values: Vec<f32>,
}

impl ActionChunk {
    /// Action `a` of chunk step `h`.
    pub fn at(&self, h: usize, a: usize) -> f32 {
        self.values[h * self.action_dim + a]
    }

    /// Chunk step `h`, `[action_dim]`.
    pub fn row(&self, h: usize) -> &[f32] {
        &self.values[h * self.action_dim..(h + 1) * self.action_dim]
    }
}

/// Values of one named state tensor (see [`Policy::state_tensors`]).
#[derive(Debug, Clone, PartialEq)]
pub enum StateData {
    /// Float32 (fast weights, GDN matrices, KV caches).
    F32(Vec<f32>),
    /// uint8 (the image history).
    U8(Vec<u8>),
}

/// One named tensor of the temporal state (docs/model.md "Temporal state").
#[derive(Debug, Clone, PartialEq)]
pub struct NamedState {
    /// E.g. `head.blocks.0.temporal.W1` or `vl.history`.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: StateData,
}

/// Memory of the temporal state, in bytes (every block together).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateBytes {
    /// Fixed-size state: TTT fast weights or the GDN matrix (constant in the context).
    pub fast_weights: usize,
    /// The `kv_attention` key/value cache in use (grows with the context).
    pub kv_cache: usize,
    /// The image history of `hist_frames` (constant).
    pub history: usize,
}

impl StateBytes {
    /// All of it.
    pub fn total(&self) -> usize {
        self.fast_weights + self.kv_cache + self.history
    }
}

/// Everything that changes from step to step.
#[derive(Debug, Clone)]
struct Runtime {
    fast: FastWeightState,
    pendings: Vec<Pending>,
    /// `[hist_frames, n_cams, H, W, 3]`, index 0 the latest frame.
    history: Vec<u8>,
    history_valid: bool,
    steps: u64,
}

/// One episode's temporal state and noise generator, kept apart from the policy's weights,
/// for [`Policy::step_batch`]: several robots on one daemon, or evaluation episodes, each
/// with its own context. Made by [`Policy::new_episode`]; it belongs to the policy that made
/// it (another policy refuses it).
#[derive(Debug, Clone)]
pub struct Episode {
    rt: Runtime,
    rng: NoiseRng,
    /// This step's cross-attention keys/values, state token, chunk and spare updates.
    cross: Vec<KvCache>,
    tok: Matrix,
    x: Matrix,
    spare: Vec<Pending>,
}

impl Episode {
    /// Steps since the episode's last reset (its context length).
    pub fn context_len(&self) -> u64 {
        self.rt.steps
    }

    /// Reseeds the noise generator used when an observation carries no noise.
    pub fn set_seed(&mut self, seed: u64) {
        self.rng = NoiseRng::new(seed);
    }
}

impl Runtime {
    /// An episode start: every state at `W0`, no history, step 0.
    fn new(head: &FlowHead, cfg: &PolicyConfig) -> Self {
        let layers = head.new_states();
        Self {
            pendings: layers.iter().map(|_| Pending::new()).collect(),
            fast: FastWeightState::new(layers),
            history: vec![0; cfg.hist_frames * cfg.frame_len()],
            history_valid: false,
            steps: 0,
        }
    }
}

const STATE_MAGIC: &[u8; 8] = b"RTTTPOL\0";
const STATE_VERSION: u32 = 1;

/// A loaded RoboTTT policy.
#[derive(Debug, Clone)]
pub struct Policy {
    meta: Metadata,
    vl: VlEncoder,
    head: FlowHead,
    conds: Vec<TimeCond>,
    ctx_cond: TimeCond,
    rt: Runtime,
    rng: NoiseRng,
    vl_scratch: VlScratch,
    eval_scratch: EvalScratch,
    /// The updates of the evaluations that do not advance the state (`state_advance =
    /// "first"`: evaluations 2…K), never committed.
    spare_pendings: Vec<Pending>,
    /// This step's VL tokens and, per block, their cross-attention keys/values.
    vl_tokens: Matrix,
    cross: Vec<KvCache>,
    kv_scratch: AttentionScratch,
    x: Matrix,
    /// Buffers of [`Policy::step_batch`]'s evaluations.
    batch_scratch: BatchScratch,
    /// Normalized proprioception `[1, S]`, the state token `[1, D]` and its hidden buffer.
    q_hat: Matrix,
    tok: Matrix,
    tok_hidden: Matrix,
    /// λ of the state decay after each commit (docs/model.md "State decay"); 0 = off.
    state_decay: f32,
}

impl Policy {
    /// Loads a `.safetensors` checkpoint (memory-mapped): checks the format version,
    /// parses the metadata, and checks every tensor name, dtype, shape and value against
    /// the config, reporting all mismatches (and unexpected tensors) in one error.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let file = SafetensorsFile::open(path).map_err(|e| Error::CheckpointFile {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let meta = Metadata::parse(path, file.metadata())?;
        Self::from_source(meta, file, path)
    }

    /// Builds a policy from metadata and any weight source (e.g. an in-memory
    /// [`ttt_core::MapSource`]), with the same checks as [`Policy::load`].
    pub fn from_source(
        meta: Metadata,
        source: impl WeightSource + 'static,
        origin: &Path,
    ) -> Result<Self> {
        let cfg = meta.config.clone();
        let mut problems: Vec<String> = cfg.problems();
        problems.extend(meta.normalization.problems(&cfg));
        if !problems.is_empty() {
            return Err(checkpoint_error(origin, problems));
        }
        // Names, shapes and dtypes first, from the stored shapes alone: building with a
        // missing or misshapen tensor allocates zeros of the config's shape, which a
        // file's header must not choose (docs/reliability.md, "Fuzzing").
        let specs = crate::checkpoint::tensor_specs(&cfg)?;
        let known: std::collections::HashSet<&str> =
            specs.iter().map(|(n, _)| n.as_str()).collect();
        let unexpected: Vec<String> = source
            .names()
            .into_iter()
            .filter(|n| !known.contains(n.as_str()))
            .map(|n| format!("unexpected tensor `{n}` (not part of this config)"))
            .collect();
        if !check_specs(&source, &specs, false).is_empty() || !unexpected.is_empty() {
            // Every problem at once: the values of the tensors that do fit too.
            let issues = check_specs(&source, &specs, true);
            problems.extend(issues.iter().map(ToString::to_string));
            problems.extend(unexpected);
            return Err(checkpoint_error(origin, problems));
        }
        let w = Weights::new(source);
        let vl = VlEncoder::load(&cfg, &w.pp("vl"));
        let head = FlowHead::load(&cfg.head(), &cfg.mixer_config(), &w.pp("head"));
        problems.extend(w.issues().iter().map(|i| i.to_string()));
        problems.extend(
            w.unused()
                .into_iter()
                .map(|n| format!("unexpected tensor `{n}` (not part of this config)")),
        );
        if !problems.is_empty() {
            return Err(checkpoint_error(origin, problems));
        }
        let (vl, head) = (vl?, head?);
        let conds = euler_taus(cfg.num_inference_steps)
            .into_iter()
            .map(|t| head.time_cond(t))
            .collect::<flow_head::Result<Vec<_>>>()?;
        let ctx_cond = head.time_cond(0.0)?;
        let n_temporal = head.n_temporal();
        let rt = Runtime::new(&head, &cfg);
        Ok(Self {
            x: Matrix::zeros(cfg.horizon, cfg.action_dim),
            batch_scratch: BatchScratch::default(),
            q_hat: Matrix::zeros(1, cfg.state_dim),
            tok: Matrix::default(),
            tok_hidden: Matrix::default(),
            state_decay: 0.0,
            meta,
            vl,
            head,
            conds,
            ctx_cond,
            rt,
            rng: NoiseRng::new(0),
            vl_scratch: VlScratch::default(),
            eval_scratch: EvalScratch::default(),
            spare_pendings: (0..n_temporal).map(|_| Pending::new()).collect(),
            vl_tokens: Matrix::default(),
            cross: Vec::new(),
            kv_scratch: AttentionScratch::default(),
        })
    }

    /// The architecture.
    pub fn config(&self) -> &PolicyConfig {
        &self.meta.config
    }

    /// The checkpoint's metadata (config, normalization, camera names, instruction).
    pub fn metadata(&self) -> &Metadata {
        &self.meta
    }

    /// Sets λ of the state decay: after every step the fast weights are pulled part of the
    /// way back to `W0`, `W ← W0 + (1 − λ)(W − W0)` (TTT mixers; GDN decays by itself), which
    /// bounds their drift over very long episodes (docs/model.md "State decay"). 0, the
    /// default, is the trained recipe; λ must be in [0, 1).
    pub fn set_state_decay(&mut self, lambda: f32) -> Result<()> {
        if !(0.0..1.0).contains(&lambda) {
            return Err(Error::Setting(format!(
                "state decay must be in [0, 1), got {lambda}"
            )));
        }
        self.state_decay = lambda;
        Ok(())
    }

    /// Sets how many threads a step's large products may use (1, the default, runs the
    /// step on the calling thread). The setting is process-wide (every policy in the
    /// process), the threads are started once, and the chunks are the same bit for bit
    /// whatever the count. Whether two pay depends on the CPU: on one 2-vCPU machine they
    /// cut the step by a quarter, on another they slowed it (docs/benchmarks.md, "Two
    /// threads"); 1 to 1024.
    pub fn set_threads(&mut self, n: usize) -> Result<()> {
        if !(1..=1024).contains(&n) {
            return Err(Error::Setting(format!(
                "threads must be 1 to 1024, got {n}"
            )));
        }
        ttt_core::kernels::set_threads(n);
        Ok(())
    }

    /// The thread count of [`Policy::set_threads`].
    pub fn threads(&self) -> usize {
        ttt_core::kernels::threads()
    }

    /// λ of the state decay ([`Policy::set_state_decay`]).
    pub fn state_decay(&self) -> f32 {
        self.state_decay
    }

    /// Reseeds the noise generator used when an observation carries no noise.
    pub fn set_seed(&mut self, seed: u64) {
        self.rng = NoiseRng::new(seed);
    }

    /// The noise generator's state (`(splitmix64 word, spare normal)`), which
    /// [`Policy::state`] leaves out: a crash-resume file keeps it so that the next step
    /// draws the same noise (docs/serve.md "Crash-resume").
    pub fn noise_state(&self) -> (u64, Option<f64>) {
        self.rng.state()
    }

    /// Sets the noise generator to a [`Policy::noise_state`].
    pub fn set_noise_state(&mut self, bits: u64, spare: Option<f64>) {
        self.rng = NoiseRng::from_state(bits, spare);
    }

    /// Forgets the episode: the temporal state back to `W0`, empty history, step 0.
    pub fn reset(&mut self) -> Result<()> {
        self.head.reset_states(&mut self.rt.fast.layers)?;
        for p in &mut self.rt.pendings {
            p.discard();
        }
        self.rt.history_valid = false;
        self.rt.steps = 0;
        Ok(())
    }

    /// Steps since the last reset (acting and context-only), the context length.
    pub fn context_len(&self) -> u64 {
        self.rt.steps
    }

    /// Memory held by the temporal state now.
    pub fn state_bytes(&self) -> StateBytes {
        let layers = &self.rt.fast.layers;
        StateBytes {
            fast_weights: layers.iter().map(|l| l.fixed_bytes()).sum(),
            kv_cache: layers.iter().map(|l| l.kv_bytes()).sum(),
            history: self.rt.history.len(),
        }
    }

    fn check_images(&self, images: &TensorRef<'_, u8>) -> Result<()> {
        let c = &self.meta.config;
        let want = [c.n_cams, c.image_size, c.image_size, 3];
        if !images.is(&want) {
            return Err(Error::Observation {
                field: "images",
                expected: format!("uint8 {want:?} (n_cams, height, width, rgb)"),
                got: images.describe(),
            });
        }
        Ok(())
    }

    fn check_finite(field: &'static str, t: &TensorRef<'_, f32>, want: &[usize]) -> Result<()> {
        if !t.is(want) {
            return Err(Error::Observation {
                field,
                expected: format!("float32 {want:?}"),
                got: t.describe(),
            });
        }
        let bad = t.data.iter().filter(|v| !v.is_finite()).count();
        if bad > 0 {
            return Err(Error::Observation {
                field,
                expected: format!("finite float32 {want:?}"),
                got: format!("{bad} NaN/Inf value(s) in {:?}", t.shape()),
            });
        }
        Ok(())
    }

    /// The images, the state and any noise of an acting observation, checked.
    fn check_observation(&self, obs: &Observation<'_>) -> Result<()> {
        let c = &self.meta.config;
        self.check_images(&obs.images)?;
        Self::check_finite("state", &obs.state, &[c.state_dim])?;
        match &obs.noise {
            Some(n) => Self::check_finite("noise", n, &[c.horizon, c.action_dim]),
            None => Ok(()),
        }
    }

    /// The chunk in physical units from x₁ (normalized), into `out`.
    fn denormalize(&self, x: &[f32], out: &mut [f32]) {
        let norm = &self.meta.normalization;
        let a = self.meta.config.action_dim;
        for (i, (o, v)) in out.iter_mut().zip(x).enumerate() {
            let j = i % a;
            *o = v * norm.action.std[j] + norm.action.mean[j];
        }
    }

    /// Resets on `is_first`.
    fn begin(&mut self, is_first: bool) -> Result<()> {
        if is_first {
            self.reset()?;
        }
        Ok(())
    }

    /// The VL tokens of the current frame (with history) and the instruction, and their
    /// cross-attention keys/values (into `self.vl_tokens`, `self.cross`).
    fn encode(&mut self, images: &[u8], instruction: &str) -> Result<()> {
        let k = self.meta.config.hist_frames;
        let fl = self.meta.config.frame_len();
        // Frame j = j steps back; on the stack for up to 7 history frames.
        let frame = |j: usize| -> &[u8] {
            if j == 0 || !self.rt.history_valid {
                images
            } else {
                &self.rt.history[(j - 1) * fl..j * fl]
            }
        };
        let mut few: [&[u8]; 8] = [&[]; 8];
        let many: Vec<&[u8]>;
        let frames: &[&[u8]] = if k < few.len() {
            for (j, f) in few.iter_mut().enumerate().take(k + 1) {
                *f = frame(j);
            }
            &few[..k + 1]
        } else {
            many = (0..=k).map(frame).collect();
            &many
        };
        self.vl.forward_into(
            frames,
            instruction.as_bytes(),
            &mut self.vl_tokens,
            &mut self.vl_scratch,
        )?;
        self.head
            .cross_kv_into(&self.vl_tokens, &mut self.cross, &mut self.kv_scratch)?;
        Ok(())
    }

    /// Commits the last evaluation and pushes the frame into the history.
    fn advance(&mut self, images: &[u8]) -> Result<()> {
        for (s, p) in self.rt.fast.layers.iter_mut().zip(&mut self.rt.pendings) {
            s.commit(p)?;
        }
        if self.state_decay > 0.0 {
            self.head
                .decay_states(&mut self.rt.fast.layers, self.state_decay)?;
        }
        let k = self.meta.config.hist_frames;
        let fl = self.meta.config.frame_len();
        if k > 0 {
            if self.rt.history_valid {
                self.rt.history.copy_within(0..(k - 1) * fl, fl);
                self.rt.history[..fl].copy_from_slice(images);
            } else {
                for j in 0..k {
                    self.rt.history[j * fl..(j + 1) * fl].copy_from_slice(images);
                }
            }
        }
        self.rt.history_valid = true;
        // A restored count may be anything (found by fuzzing, docs/reliability.md).
        self.rt.steps = self.rt.steps.saturating_add(1);
        Ok(())
    }

    /// The part of a step before the sampler: reset on `is_first`, encode, the state token
    /// (into `self.tok`) and the noise (into `self.x`).
    fn prepare(&mut self, obs: &Observation<'_>) -> Result<()> {
        self.begin(obs.is_first)?;
        self.encode(obs.images.data, obs.instruction)?;
        let norm = &self.meta.normalization;
        for (i, q) in self.q_hat.data_mut().iter_mut().enumerate() {
            *q = (obs.state.data[i] - norm.state.mean[i]) / norm.state.std[i];
        }
        self.head
            .state_token_into(&self.q_hat, &mut self.tok_hidden, &mut self.tok)?;
        match &obs.noise {
            Some(n) => self.x.data_mut().copy_from_slice(n.data),
            None => self.rng.fill(self.x.data_mut()),
        }
        Ok(())
    }

    /// One control step: the action chunk `[horizon, action_dim]` in physical units.
    pub fn step(&mut self, obs: &Observation<'_>) -> Result<ActionChunk> {
        let c = &self.meta.config;
        let mut values = vec![0.0; c.horizon * c.action_dim];
        let (horizon, action_dim) = (c.horizon, c.action_dim);
        self.step_into(obs, &mut values)?;
        Ok(ActionChunk {
            horizon,
            action_dim,
            values,
        })
    }

    /// [`Policy::step`] into a caller's buffer of `horizon · action_dim` values (no
    /// allocation for the result). A wrong-shaped or non-finite observation is an
    /// [`Error::Observation`] and leaves the state unchanged.
    pub fn step_into(&mut self, obs: &Observation<'_>, out: &mut [f32]) -> Result<()> {
        let c = &self.meta.config;
        let (h, a) = (c.horizon, c.action_dim);
        self.check_observation(obs)?;
        if out.len() != h * a {
            return Err(Error::Observation {
                field: "out",
                expected: format!("{} values ([{h}, {a}])", h * a),
                got: format!("{}", out.len()),
            });
        }
        self.prepare(obs)?;
        sample(
            &self.head,
            self.tok.data(),
            &mut self.x,
            &self.conds,
            &self.cross,
            &self.rt.fast.layers,
            &mut self.rt.pendings,
            match self.meta.config.state_advance {
                StateAdvance::First => Some(&mut self.spare_pendings),
                StateAdvance::Last => None,
            },
            &mut self.eval_scratch,
        )?;
        self.advance(obs.images.data)?;
        self.denormalize(self.x.data(), out);
        Ok(())
    }

    /// A context-only step: one evaluation at τ = 0 with `no_state` / `no_action`; the
    /// state advances, no action is produced.
    pub fn observe_context(&mut self, frame: &Frame<'_>) -> Result<()> {
        self.check_images(&frame.images)?;
        self.begin(frame.is_first)?;
        self.encode(frame.images.data, frame.instruction)?;
        self.head.evaluate(
            None,
            &self.ctx_cond,
            &self.cross,
            &self.rt.fast.layers,
            &mut self.rt.pendings,
            &mut self.eval_scratch,
        )?;
        self.advance(frame.images.data)
    }

    /// A new episode for [`Policy::step_batch`]: the state at `W0`, no history, step 0,
    /// its noise generator seeded with `seed`.
    pub fn new_episode(&self, seed: u64) -> Episode {
        let c = &self.meta.config;
        Episode {
            rt: Runtime::new(&self.head, c),
            rng: NoiseRng::new(seed),
            cross: Vec::new(),
            tok: Matrix::default(),
            x: Matrix::zeros(c.horizon, c.action_dim),
            spare: (0..self.head.n_temporal())
                .map(|_| Pending::new())
                .collect(),
        }
    }

    /// Forgets an episode of [`Policy::step_batch`] (as [`Policy::reset`] the policy's own).
    pub fn reset_episode(&mut self, episode: &mut Episode) -> Result<()> {
        self.check_episode(episode)?;
        self.with_episode(episode, Self::reset)
    }

    /// A context-only step of an episode of [`Policy::step_batch`] (as
    /// [`Policy::observe_context`] for the policy's own): the video pre-roll of one evaluation
    /// episode among a batch. Context-only steps are few, so they run one episode at a time.
    pub fn observe_context_episode(
        &mut self,
        episode: &mut Episode,
        frame: &Frame<'_>,
    ) -> Result<()> {
        self.check_episode(episode)?;
        self.with_episode(episode, |p| p.observe_context(frame))
    }

    /// Runs `f` on the policy with `episode`'s state and noise generator swapped in for its
    /// own (O(1), no copy), so that the one-episode steps serve an episode of a batch.
    fn with_episode<T>(
        &mut self,
        episode: &mut Episode,
        f: impl FnOnce(&mut Self) -> Result<T>,
    ) -> Result<T> {
        std::mem::swap(&mut self.rt, &mut episode.rt);
        std::mem::swap(&mut self.rng, &mut episode.rng);
        let r = f(self);
        std::mem::swap(&mut self.rt, &mut episode.rt);
        std::mem::swap(&mut self.rng, &mut episode.rng);
        r
    }

    fn check_episode(&self, e: &Episode) -> Result<()> {
        let same = e.rt.fast.layers.len() == self.rt.fast.layers.len()
            && e.rt.history.len() == self.rt.history.len()
            && e.x.shape() == self.x.shape()
            && e.rt
                .fast
                .layers
                .iter()
                .zip(&self.rt.fast.layers)
                .all(|(a, b)| {
                    a.kind() == b.kind()
                        && a.tensors().len() == b.tensors().len()
                        && a.tensors()
                            .iter()
                            .zip(b.tensors())
                            .all(|(x, y)| x.shape == y.shape)
                });
        if !same {
            return Err(Error::Setting(
                "this episode was made by another policy (its state has another shape)".into(),
            ));
        }
        Ok(())
    }

    /// One control step of `episodes.len()` independent episodes at once (several robots,
    /// or evaluation episodes): observation `b` steps episode `b`, and its chunk goes to
    /// `out[b·H·A..(b+1)·H·A]`. Each episode's chunk and state are those
    /// [`Policy::step_into`] gives it alone, bit for bit; the head's products run once over
    /// every episode's tokens, so each weight is read once per evaluation for the batch
    /// (docs/benchmarks.md, "Batched episodes"). Every observation is checked before any
    /// episode changes: one bad observation is an [`Error::Observation`] naming its index
    /// and no episode advances. The policy's own episode ([`Policy::step`]) is untouched.
    pub fn step_batch(
        &mut self,
        episodes: &mut [Episode],
        obs: &[Observation<'_>],
        out: &mut [f32],
    ) -> Result<()> {
        let c = &self.meta.config;
        let (h, a) = (c.horizon, c.action_dim);
        let b = episodes.len();
        if obs.len() != b || out.len() != b * h * a || b == 0 {
            return Err(Error::Observation {
                field: "batch",
                expected: format!(
                    "as many observations as episodes (at least one) and {} output values per episode",
                    h * a
                ),
                got: format!(
                    "{b} episodes, {} observations, {} output values",
                    obs.len(),
                    out.len()
                ),
            });
        }
        for (i, (o, e)) in obs.iter().zip(episodes.iter()).enumerate() {
            self.check_episode(e)?;
            let checked = self.check_observation(o);
            if let Err(Error::Observation {
                field,
                expected,
                got,
            }) = checked
            {
                return Err(Error::Observation {
                    field,
                    expected,
                    got: format!("{got} (observation {i} of the batch)"),
                });
            }
            checked?;
        }
        // Per episode: reset, encode, state token and noise, in the policy's buffers with
        // the episode's state swapped in (O(1)), then kept in the episode's own.
        for (o, e) in obs.iter().zip(episodes.iter_mut()) {
            self.with_episode(e, |p| p.prepare(o))?;
            // The step's buffers move into the episode (each is written whole next time).
            std::mem::swap(&mut self.cross, &mut e.cross);
            std::mem::swap(&mut self.tok, &mut e.tok);
            std::mem::swap(&mut self.x, &mut e.x);
        }
        let first = matches!(self.meta.config.state_advance, StateAdvance::First);
        {
            let mut batch: Vec<BatchEpisode<'_>> = Vec::with_capacity(b);
            for e in episodes.iter_mut() {
                batch.push(BatchEpisode {
                    state_token: e.tok.data(),
                    x: &mut e.x,
                    cross: &e.cross,
                    states: &e.rt.fast.layers,
                    pendings: &mut e.rt.pendings,
                    spare: if first { Some(&mut e.spare) } else { None },
                });
            }
            sample_batch(
                &self.head,
                &mut batch,
                &self.conds,
                first,
                &mut self.batch_scratch,
            )?;
        }
        for (e, chunk) in episodes.iter().zip(out.chunks_mut(h * a)) {
            self.denormalize(e.x.data(), chunk);
        }
        for (o, e) in obs.iter().zip(episodes.iter_mut()) {
            self.with_episode(e, |p| p.advance(o.images.data))?;
        }
        Ok(())
    }

    /// The temporal state as named tensors, as python's `PolicyState.to_flat_dict()`:
    /// `head.blocks.{i}.temporal.{W, b | W1, b1, W2, b2 | S | k_cache, v_cache}` and
    /// `vl.history` (when `hist_frames > 0`).
    pub fn state_tensors(&self) -> Vec<NamedState> {
        let mut out = Vec::new();
        for (i, layer) in self.rt.fast.layers.iter().enumerate() {
            let p = format!("head.blocks.{i}.temporal");
            for t in layer.tensors() {
                out.push(NamedState {
                    name: format!("{p}.{}", t.name),
                    shape: t.shape.clone(),
                    data: StateData::F32(t.data.clone()),
                });
            }
            if let Some(kv) = layer.kv() {
                let shape = vec![kv.n_heads(), kv.len(), kv.head_dim()];
                let (mut k, mut v) = (Vec::new(), Vec::new());
                for h in 0..kv.n_heads() {
                    k.extend_from_slice(&kv.keys(h));
                    v.extend_from_slice(kv.values(h));
                }
                out.push(NamedState {
                    name: format!("{p}.k_cache"),
                    shape: shape.clone(),
                    data: StateData::F32(k),
                });
                out.push(NamedState {
                    name: format!("{p}.v_cache"),
                    shape,
                    data: StateData::F32(v),
                });
            }
        }
        let c = &self.meta.config;
        if c.hist_frames > 0 {
            out.push(NamedState {
                name: "vl.history".into(),
                shape: vec![c.hist_frames, c.n_cams, c.image_size, c.image_size, 3],
                data: StateData::U8(self.rt.history.clone()),
            });
        }
        out
    }

    /// A snapshot of the whole temporal state: every block's mixer state, the step
    /// counter and the image history.
    ///
    /// ```text
    /// magic b"RTTTPOL\0", version u32 = 1, steps u64, history_valid u8,
    /// history_len u64, history bytes, fast_len u64, ttt-core FastWeightState snapshot
    /// ```
    pub fn state(&self) -> Vec<u8> {
        let fast = self.rt.fast.snapshot();
        let mut out = Vec::with_capacity(37 + self.rt.history.len() + fast.len());
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&STATE_VERSION.to_le_bytes());
        out.extend_from_slice(&self.rt.steps.to_le_bytes());
        out.push(u8::from(self.rt.history_valid));
        out.extend_from_slice(&(self.rt.history.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.rt.history);
        out.extend_from_slice(&(fast.len() as u64).to_le_bytes());
        out.extend_from_slice(&fast);
        out
    }

    /// Restores a [`Policy::state`] snapshot; refuses (leaving the state unchanged) one of
    /// another shape (other mixer, layer count, head sizes, history size) or a corrupt one.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let state_err = |e: ttt_core::Error| match e {
            ttt_core::Error::State(s) => Error::State(s),
            other => Error::Core(other),
        };
        let mut r = ByteReader::new(bytes);
        if r.take(8, "magic").map_err(state_err)? != STATE_MAGIC {
            return Err(Error::State(
                "not a policy state snapshot (bad magic)".into(),
            ));
        }
        let version = r.u32("version").map_err(state_err)?;
        if version != STATE_VERSION {
            return Err(Error::State(format!(
                "snapshot version {version}, this engine reads {STATE_VERSION}"
            )));
        }
        let steps = r.u64("steps").map_err(state_err)?;
        let valid = r.u8("history flag").map_err(state_err)? != 0;
        let hist_len = r.u64("history length").map_err(state_err)?;
        if hist_len != self.rt.history.len() as u64 {
            return Err(Error::State(format!(
                "snapshot history holds {hist_len} bytes, this policy's {} (hist_frames {} × {} bytes)",
                self.rt.history.len(),
                self.meta.config.hist_frames,
                self.meta.config.frame_len()
            )));
        }
        let hist = r
            .take(hist_len as usize, "history")
            .map_err(state_err)?
            .to_vec();
        let fast = r.len_prefixed("fast weights").map_err(state_err)?;
        r.finish().map_err(state_err)?;
        self.rt.fast.restore(fast).map_err(|e| match e {
            ttt_core::Error::State(s) => Error::State(s),
            other => Error::Core(other),
        })?;
        self.rt.history = hist;
        self.rt.history_valid = valid;
        self.rt.steps = steps;
        for p in &mut self.rt.pendings {
            *p = Pending::new();
        }
        Ok(())
    }
}

fn checkpoint_error(origin: &Path, problems: Vec<String>) -> Error {
    Error::Checkpoint {
        path: PathBuf::from(origin),
        problems: Problems(problems),
    }
}
