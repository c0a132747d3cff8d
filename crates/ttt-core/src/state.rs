//! Temporal state of the mixers (fast weights, the GDN matrix, the KV cache), kept apart
//! from the weights (docs/design.md §3.4 "Fast-weight state", docs/model.md "Temporal state").
//!
//! A step is evaluated from `W_t` without touching it: `mixer.forward(x, &state, &mut
//! pending)` writes the evaluation's `W'` (or `S'`, or the step's keys/values) into a
//! [`Pending`]. The K denoising evaluations of one step each reuse the same `&state`;
//! `state.commit(&mut pending)` then makes the *last* evaluation's result `W_{t+1}`.
//! Commit swaps buffers, so a `Pending` kept across steps does not allocate.
//!
//! # Snapshot format (little endian)
//! ```text
//! magic  b"RTTTFWS\0"            8 bytes
//! version u32 = 1
//! n_layers u32
//! per layer: kind u32 (MixerKind::code), steps u64, n_tensors u32,
//!            per tensor: name_len u32, name (UTF-8), ndim u32, dims u64 × ndim,
//!                        data f32 × Π dims
//! ```
//! Tensors are those of docs/model.md: `W [nh,d,d], b [nh,d]` (ttt_linear),
//! `W1, b1, W2, b2` (ttt_mlp), `S [nh,d,d]` (gdn), `k_cache, v_cache [nh,L,d]`
//! (kv_attention).

use crate::bytes::ByteReader;
use crate::error::{Error, Result};
use crate::mixer::MixerKind;
use crate::tensor::Matrix;

/// Snapshot magic.
pub const SNAPSHOT_MAGIC: &[u8; 8] = b"RTTTFWS\0";
/// Snapshot format version.
pub const SNAPSHOT_VERSION: u32 = 1;

/// A named float32 tensor of fixed shape, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct StateTensor {
    /// Name within the layer (`W`, `b1`, `S`, ...).
    pub name: &'static str,
    /// Shape, e.g. `[nh, d, d]`.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl StateTensor {
    /// Zeros of `shape`.
    pub fn zeros(name: &'static str, shape: &[usize]) -> Self {
        Self {
            name,
            shape: shape.to_vec(),
            data: vec![0.0; shape.iter().product()],
        }
    }

    /// The `i`-th slice along the first axis (e.g. head `i` of `[nh, d, d]`).
    pub fn slice(&self, i: usize) -> &[f32] {
        let per = self.data.len() / self.shape.first().copied().unwrap_or(1).max(1);
        &self.data[i * per..(i + 1) * per]
    }

    /// The `i`-th slice along the first axis, mutable.
    pub fn slice_mut(&mut self, i: usize) -> &mut [f32] {
        let per = self.data.len() / self.shape.first().copied().unwrap_or(1).max(1);
        &mut self.data[i * per..(i + 1) * per]
    }
}

/// The growing key/value cache of `kv_attention`, with spare capacity so appending a
/// step rarely reallocates: values per head `[L, d]` (stored `[nh, cap, d]`), keys per
/// head transposed `[d, L]` (stored `[nh, d, cap]`), so that both products of attention
/// read row-contiguous operands ([`crate::kernels`]) with no per-call packing of the cache.
#[derive(Debug, Clone)]
pub struct KvStore {
    n_heads: usize,
    head_dim: usize,
    len: usize,
    cap: usize,
    kt: Vec<f32>,
    v: Vec<f32>,
}

impl KvStore {
    /// An empty cache with room for `cap` tokens before growing.
    pub fn new(n_heads: usize, head_dim: usize, cap: usize) -> Self {
        let size = n_heads * cap * head_dim;
        Self {
            n_heads,
            head_dim,
            len: 0,
            cap,
            kt: vec![0.0; size],
            v: vec![0.0; size],
        }
    }

    /// Cached tokens L.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Heads.
    pub fn n_heads(&self) -> usize {
        self.n_heads
    }

    /// Head width d.
    pub fn head_dim(&self) -> usize {
        self.head_dim
    }

    /// Keys of head `h`, `[L, d]` row-major (gathered from the transposed store).
    pub fn keys(&self, h: usize) -> Vec<f32> {
        let kt = self.keys_t(h);
        let mut out = Vec::with_capacity(self.len * self.head_dim);
        for j in 0..self.len {
            out.extend((0..self.head_dim).map(|a| kt[(a, j)]));
        }
        out
    }

    /// Keys of head `h` transposed, a `[d, L]` view (row stride = capacity).
    pub fn keys_t(&self, h: usize) -> faer::MatRef<'_, f32> {
        let (d, cap) = (self.head_dim, self.cap);
        let block = &self.kt[h * d * cap..(h + 1) * d * cap];
        if self.len == 0 {
            return faer::MatRef::from_row_major_slice(&block[..0], d, 0);
        }
        faer::MatRef::from_row_major_slice_with_stride(
            &block[..(d - 1) * cap + self.len],
            d,
            self.len,
            cap,
        )
    }

    /// Values of head `h`, `[L, d]` row-major.
    pub fn values(&self, h: usize) -> &[f32] {
        let s = h * self.cap * self.head_dim;
        &self.v[s..s + self.len * self.head_dim]
    }

    /// Empties the cache (keeps capacity).
    pub fn clear(&mut self) {
        self.len = 0;
    }

    fn grow_to(&mut self, need: usize) {
        if need <= self.cap {
            return;
        }
        let new_cap = need.max(2 * self.cap).max(16);
        let (nh, d, len) = (self.n_heads, self.head_dim, self.len);
        let mut nv = vec![0.0; nh * new_cap * d];
        let mut nk = vec![0.0; nh * new_cap * d];
        for h in 0..nh {
            let (src, dst) = (h * self.cap * d, h * new_cap * d);
            nv[dst..dst + len * d].copy_from_slice(&self.v[src..src + len * d]);
            for a in 0..d {
                let (s0, d0) = (src + a * self.cap, dst + a * new_cap);
                nk[d0..d0 + len].copy_from_slice(&self.kt[s0..s0 + len]);
            }
        }
        self.kt = nk;
        self.v = nv;
        self.cap = new_cap;
    }

    /// Appends `n` tokens given full-width `k, v [n, nh·d]` (heads contiguous columns).
    pub fn append(&mut self, k: &Matrix, v: &Matrix) -> Result<()> {
        let width = self.n_heads * self.head_dim;
        if k.cols() != width || v.shape() != k.shape() {
            return Err(Error::shape(
                "KvStore::append",
                format!("k, v [n, {width}]"),
                &[k.rows(), k.cols(), v.rows(), v.cols()],
            ));
        }
        let n = k.rows();
        self.grow_to(self.len + n);
        let d = self.head_dim;
        for h in 0..self.n_heads {
            let base = h * self.cap * d + self.len * d;
            let kbase = h * self.cap * d + self.len;
            for i in 0..n {
                let dst = base + i * d;
                self.v[dst..dst + d].copy_from_slice(&v.row(i)[h * d..(h + 1) * d]);
                for (a, &x) in k.row(i)[h * d..(h + 1) * d].iter().enumerate() {
                    self.kt[kbase + a * self.cap + i] = x;
                }
            }
        }
        self.len += n;
        Ok(())
    }

    /// `[nh, L, d]` compact copies of keys and values.
    fn compact(&self) -> (Vec<f32>, Vec<f32>) {
        let mut k = Vec::with_capacity(self.n_heads * self.len * self.head_dim);
        let mut v = Vec::with_capacity(k.capacity());
        for h in 0..self.n_heads {
            k.extend_from_slice(&self.keys(h));
            v.extend_from_slice(self.values(h));
        }
        (k, v)
    }

    /// Replaces the content from compact `[nh, L, d]` keys and values.
    fn load_compact(&mut self, len: usize, k: &[f32], v: &[f32]) {
        self.len = 0;
        self.grow_to(len);
        let d = self.head_dim;
        for h in 0..self.n_heads {
            let dst = h * self.cap * d;
            self.v[dst..dst + len * d].copy_from_slice(&v[h * len * d..(h + 1) * len * d]);
            for j in 0..len {
                for a in 0..d {
                    self.kt[dst + a * self.cap + j] = k[(h * len + j) * d + a];
                }
            }
        }
        self.len = len;
    }
}

impl PartialEq for KvStore {
    /// Equal when the cached tokens are (capacity is not compared).
    fn eq(&self, other: &Self) -> bool {
        self.n_heads == other.n_heads
            && self.head_dim == other.head_dim
            && self.len == other.len
            && (0..self.n_heads)
                .all(|h| self.keys(h) == other.keys(h) && self.values(h) == other.values(h))
    }
}

/// The state of one temporal mixer (one block).
#[derive(Debug, Clone, PartialEq)]
pub struct MixerState {
    kind: MixerKind,
    fixed: Vec<StateTensor>,
    kv: Option<KvStore>,
    steps: u64,
}

impl MixerState {
    /// A state of fixed-size tensors (TTT fast weights, GDN `S`, or none).
    pub fn fixed(kind: MixerKind, tensors: Vec<StateTensor>) -> Self {
        Self {
            kind,
            fixed: tensors,
            kv: None,
            steps: 0,
        }
    }

    /// An empty KV-cache state.
    pub fn kv_cache(n_heads: usize, head_dim: usize, cap: usize) -> Self {
        Self {
            kind: MixerKind::KvAttention,
            fixed: Vec::new(),
            kv: Some(KvStore::new(n_heads, head_dim, cap)),
            steps: 0,
        }
    }

    /// Which mixer this state belongs to.
    pub fn kind(&self) -> MixerKind {
        self.kind
    }

    /// Bytes of the fixed-size tensors (fast weights, GDN `S`): constant in the context.
    pub fn fixed_bytes(&self) -> usize {
        self.fixed.iter().map(|t| t.data.len() * 4).sum()
    }

    /// Bytes of the cached keys and values in use (`2 · nh · L · d · 4`): grows with
    /// the context (allocated capacity may be up to twice this).
    pub fn kv_bytes(&self) -> usize {
        self.kv
            .as_ref()
            .map_or(0, |kv| 2 * kv.n_heads * kv.len * kv.head_dim * 4)
    }

    /// Steps committed since the last reset (the context length in steps).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The fixed-size tensors.
    pub fn tensors(&self) -> &[StateTensor] {
        &self.fixed
    }

    /// The fixed-size tensors, mutable (for resets by the owning mixer).
    pub fn tensors_mut(&mut self) -> &mut [StateTensor] {
        &mut self.fixed
    }

    /// The tensor called `name`.
    pub fn tensor(&self, name: &str) -> Option<&StateTensor> {
        self.fixed.iter().find(|t| t.name == name)
    }

    /// The KV cache (kv_attention only).
    pub fn kv(&self) -> Option<&KvStore> {
        self.kv.as_ref()
    }

    /// Marks the state as freshly reset (step count 0, empty KV cache); the owning mixer
    /// writes `W0` into the tensors.
    pub(crate) fn mark_reset(&mut self) {
        self.steps = 0;
        if let Some(kv) = &mut self.kv {
            kv.clear();
        }
    }

    /// Makes an evaluation's result the new state: swaps in `pending`'s fast weights
    /// (or appends its keys/values to the cache). The pending is emptied and can be reused.
    pub fn commit(&mut self, pending: &mut Pending) -> Result<()> {
        if !pending.ready {
            return Err(Error::State(
                "commit of a pending update that holds no evaluation".into(),
            ));
        }
        if pending.kind != self.kind {
            return Err(Error::State(format!(
                "commit of a `{}` evaluation into a `{}` state",
                pending.kind, self.kind
            )));
        }
        if let Some(kv) = &mut self.kv {
            kv.append(&pending.k_new, &pending.v_new)?;
        } else {
            let same = pending.fixed.len() == self.fixed.len()
                && pending
                    .fixed
                    .iter()
                    .zip(&self.fixed)
                    .all(|(a, b)| a.name == b.name && a.shape == b.shape);
            if !same {
                return Err(Error::State(format!(
                    "pending tensors {:?} do not match state tensors {:?}",
                    shapes(&pending.fixed),
                    shapes(&self.fixed)
                )));
            }
            for (s, p) in self.fixed.iter_mut().zip(pending.fixed.iter_mut()) {
                std::mem::swap(&mut s.data, &mut p.data);
            }
        }
        pending.ready = false;
        // A restored count may be anything (found by fuzzing, docs/reliability.md).
        self.steps = self.steps.saturating_add(1);
        Ok(())
    }

    /// (name, shape) of every tensor as the snapshot stores it.
    pub fn shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut v: Vec<(String, Vec<usize>)> = self
            .fixed
            .iter()
            .map(|t| (t.name.to_string(), t.shape.clone()))
            .collect();
        if let Some(kv) = &self.kv {
            let s = vec![kv.n_heads, kv.len, kv.head_dim];
            v.push(("k_cache".into(), s.clone()));
            v.push(("v_cache".into(), s));
        }
        v
    }

    fn write(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.kind.code().to_le_bytes());
        out.extend_from_slice(&self.steps.to_le_bytes());
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = self
            .fixed
            .iter()
            .map(|t| (t.name.to_string(), t.shape.clone(), t.data.clone()))
            .collect();
        if let Some(kv) = &self.kv {
            let (k, v) = kv.compact();
            let s = vec![kv.n_heads, kv.len, kv.head_dim];
            tensors.push(("k_cache".into(), s.clone(), k));
            tensors.push(("v_cache".into(), s, v));
        }
        out.extend_from_slice(&(tensors.len() as u32).to_le_bytes());
        for (name, shape, data) in tensors {
            out.extend_from_slice(&(name.len() as u32).to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(&(shape.len() as u32).to_le_bytes());
            for d in &shape {
                out.extend_from_slice(&(*d as u64).to_le_bytes());
            }
            for x in data {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
    }
}

fn shapes(t: &[StateTensor]) -> Vec<(&'static str, Vec<usize>)> {
    t.iter().map(|t| (t.name, t.shape.clone())).collect()
}

/// The result of one evaluation not yet committed: the evaluation's `W'` (or `S'`, or the
/// step's keys/values). Reuse one per layer across steps to avoid allocation.
#[derive(Debug, Clone, Default)]
pub struct Pending {
    pub(crate) kind: MixerKind,
    pub(crate) ready: bool,
    pub(crate) fixed: Vec<StateTensor>,
    pub(crate) k_new: Matrix,
    pub(crate) v_new: Matrix,
    /// The evaluation's working buffers, kept here so that a warm step allocates nothing.
    pub(crate) work: Work,
}

/// Reusable working buffers of one layer's evaluations (contents are scratch: nothing
/// here is state). Sized on first use, reused while the shapes stay the same.
#[derive(Debug, Clone, Default)]
pub(crate) struct Work {
    pub proj: crate::ttt::Projected,
    /// Mixer output before the output path `[n, D]`.
    pub z: Matrix,
    /// Output gate projection `[n, D]`.
    pub gate: Matrix,
    /// Per-head buffers of the TTT inner models.
    pub mlp: crate::ttt_mlp::MlpWork<f32>,
    pub lin: crate::ttt_linear::LinWork<f32>,
    /// GDN's α/β projections, kv_attention's scores.
    pub a: Matrix,
    pub b: Matrix,
    pub u: Vec<f32>,
}

impl Pending {
    /// An empty pending update.
    pub fn new() -> Self {
        Self::default()
    }

    /// Drops the evaluation it holds, if any (keeps the buffers).
    pub fn discard(&mut self) {
        self.ready = false;
    }

    /// True when it holds an evaluation that was not committed yet.
    pub fn is_ready(&self) -> bool {
        self.ready
    }

    /// The updated tensor called `name` (e.g. `W` = `W'` of the last evaluation).
    pub fn tensor(&self, name: &str) -> Option<&StateTensor> {
        self.fixed.iter().find(|t| t.name == name)
    }

    /// Prepares the fixed tensors to mirror `state`'s names and shapes (allocating only
    /// when they differ) and marks the pending as holding an evaluation of `kind`.
    pub(crate) fn prepare_fixed(&mut self, state: &MixerState) {
        let same = self.fixed.len() == state.fixed.len()
            && self
                .fixed
                .iter()
                .zip(&state.fixed)
                .all(|(a, b)| a.name == b.name && a.shape == b.shape);
        if !same {
            self.fixed = state
                .fixed
                .iter()
                .map(|t| StateTensor::zeros(t.name, &t.shape))
                .collect();
        }
        self.kind = state.kind;
        self.ready = true;
    }
}

/// The temporal state of a whole model: one [`MixerState`] per layer with a branch.
#[derive(Debug, Clone, PartialEq)]
pub struct FastWeightState {
    /// Per-layer states, in block order.
    pub layers: Vec<MixerState>,
}

/// One parsed snapshot tensor.
type SnapTensor = (String, Vec<usize>, Vec<f32>);

impl FastWeightState {
    /// From per-layer states.
    pub fn new(layers: Vec<MixerState>) -> Self {
        Self { layers }
    }

    /// Serialises every layer (see the module docs for the format).
    pub fn snapshot(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(SNAPSHOT_MAGIC);
        out.extend_from_slice(&SNAPSHOT_VERSION.to_le_bytes());
        out.extend_from_slice(&(self.layers.len() as u32).to_le_bytes());
        for l in &self.layers {
            l.write(&mut out);
        }
        out
    }

    /// Replaces the state with a snapshot. Refuses (and leaves `self` unchanged) a
    /// snapshot whose layer count, mixer kinds or tensor shapes differ from this state's
    /// (a KV cache may hold any number of tokens), naming both.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<()> {
        let mut r = ByteReader::new(bytes);
        if r.take(8, "magic")? != SNAPSHOT_MAGIC {
            return Err(Error::State(
                "not a fast-weight snapshot (bad magic)".into(),
            ));
        }
        let version = r.u32("version")?;
        if version != SNAPSHOT_VERSION {
            return Err(Error::State(format!(
                "snapshot version {version}, this engine reads version {SNAPSHOT_VERSION}"
            )));
        }
        let n_layers = r.u32("layer count")? as usize;
        if n_layers != self.layers.len() {
            return Err(Error::State(format!(
                "snapshot has {n_layers} layer(s), this model has {}",
                self.layers.len()
            )));
        }
        let mut parsed: Vec<(u64, Vec<SnapTensor>)> = Vec::with_capacity(n_layers);
        for (li, layer) in self.layers.iter().enumerate() {
            let code = r.u32("mixer kind")?;
            let kind = MixerKind::from_code(code).ok_or_else(|| {
                Error::State(format!("layer {li}: unknown mixer kind code {code}"))
            })?;
            if kind != layer.kind {
                return Err(Error::State(format!(
                    "layer {li}: snapshot is `{kind}`, this model's layer is `{}`",
                    layer.kind
                )));
            }
            let steps = r.u64("step count")?;
            let n_t = r.u32("tensor count")? as usize;
            let want = layer.shapes();
            if n_t != want.len() {
                return Err(Error::State(format!(
                    "layer {li}: snapshot has {n_t} tensor(s), this model's layer has {want:?}"
                )));
            }
            let mut tensors = Vec::with_capacity(n_t);
            for (wname, wshape) in &want {
                let name_len = r.u32("name length")? as usize;
                let name = String::from_utf8_lossy(r.take(name_len, "name")?).into_owned();
                let ndim = r.u32("rank")? as usize;
                if ndim > 8 {
                    return Err(Error::State(format!(
                        "layer {li}: tensor `{name}` has rank {ndim}"
                    )));
                }
                let mut shape = Vec::with_capacity(ndim);
                for _ in 0..ndim {
                    shape.push(r.u64("dimension")? as usize);
                }
                let kv_like = layer.kv.is_some() && shape.len() == 3 && wshape.len() == 3;
                let shape_ok = if kv_like {
                    shape[0] == wshape[0] && shape[2] == wshape[2]
                } else {
                    &shape == wshape
                };
                if &name != wname || !shape_ok {
                    return Err(Error::State(format!(
                        "layer {li}: snapshot tensor `{name}` {shape:?}, this model expects `{wname}` {wshape:?}"
                    )));
                }
                // Checked before allocating: the bytes must be there.
                let numel = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
                let bytes = numel.and_then(|n| n.checked_mul(4)).ok_or_else(|| {
                    Error::State(format!("layer {li}: tensor `{name}` {shape:?} too large"))
                })?;
                let raw = r.take(bytes, "tensor data")?;
                let data = raw
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                tensors.push((name, shape, data));
            }
            parsed.push((steps, tensors));
        }
        r.finish()?;
        for (li, (layer, (_, tensors))) in self.layers.iter().zip(&parsed).enumerate() {
            // Keys and values are read together: one length for both (found by fuzzing,
            // docs/reliability.md).
            if layer.kv.is_some() && tensors[0].1 != tensors[1].1 {
                return Err(Error::State(format!(
                    "layer {li}: k_cache {:?} and v_cache {:?} differ in shape",
                    tensors[0].1, tensors[1].1
                )));
            }
        }
        for (layer, (steps, tensors)) in self.layers.iter_mut().zip(parsed) {
            layer.steps = steps;
            if let Some(kv) = &mut layer.kv {
                let len = tensors[0].1[1];
                kv.load_compact(len, &tensors[0].2, &tensors[1].2);
            } else {
                for (t, (_, _, data)) in layer.fixed.iter_mut().zip(tensors) {
                    t.data.copy_from_slice(&data);
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fuzzing regressions (docs/reliability.md): a snapshot whose `v_cache` holds fewer
    /// tokens than its `k_cache` panicked in `load_compact`; a restored step count of
    /// `u64::MAX` overflowed at the next commit.
    #[test]
    fn restore_refuses_mismatched_kv_and_a_huge_step_count_saturates() {
        let fresh = || FastWeightState::new(vec![MixerState::kv_cache(2, 3, 4)]);
        let mut s = fresh();
        let (k, v) = (
            Matrix::from_fn(2, 6, |i, j| (i * 6 + j) as f32),
            Matrix::zeros(2, 6),
        );
        s.layers[0].kv.as_mut().unwrap().append(&k, &v).unwrap();
        let snap = s.snapshot();
        // The v_cache's token count (its second dim) one smaller, its data one token shorter.
        let v_at = snap.windows(7).rposition(|w| w == b"v_cache").unwrap() + 7;
        let mut bad = snap[..v_at].to_vec();
        bad.extend_from_slice(&3u32.to_le_bytes());
        for d in [2u64, 1, 3] {
            bad.extend_from_slice(&d.to_le_bytes());
        }
        bad.extend_from_slice(&[0u8; 2 * 3 * 4]);
        let mut t = fresh();
        let e = t.restore(&bad).unwrap_err().to_string();
        assert!(e.contains("differ in shape"), "{e}");
        assert_eq!(t, fresh(), "a refused snapshot leaves the state as it was");

        let mut huge = snap.clone();
        // steps u64 of layer 0: after magic, version, layer count, kind.
        huge[20..28].copy_from_slice(&u64::MAX.to_le_bytes());
        let mut t = fresh();
        t.restore(&huge).unwrap();
        let mut p = Pending::new();
        p.kind = MixerKind::KvAttention;
        p.ready = true;
        p.k_new = Matrix::zeros(1, 6);
        p.v_new = Matrix::zeros(1, 6);
        t.layers[0].commit(&mut p).unwrap();
        assert_eq!(t.layers[0].steps(), u64::MAX);
    }

    #[test]
    fn kv_store_grows_keeps_tokens_and_round_trips() {
        let (nh, d) = (3, 4);
        let mut kv = KvStore::new(nh, d, 2);
        let mut all_k: Vec<Matrix> = Vec::new();
        let mut all_v: Vec<Matrix> = Vec::new();
        for step in 0..7 {
            let n = 1 + step % 3;
            let k = Matrix::from_fn(n, nh * d, |i, j| (step * 100 + i * 10 + j) as f32);
            let v = Matrix::from_fn(n, nh * d, |i, j| -((step * 100 + i * 10 + j) as f32));
            kv.append(&k, &v).unwrap();
            all_k.push(k);
            all_v.push(v);
        }
        let rows = |ms: &[Matrix], h: usize| -> Vec<f32> {
            ms.iter()
                .flat_map(|m| {
                    (0..m.rows()).flat_map(move |i| m.row(i)[h * d..(h + 1) * d].to_vec())
                })
                .collect()
        };
        assert_eq!(kv.len(), all_k.iter().map(|m| m.rows()).sum::<usize>());
        for h in 0..nh {
            assert_eq!(kv.keys(h), rows(&all_k, h), "keys of head {h}");
            assert_eq!(
                kv.values(h),
                rows(&all_v, h).as_slice(),
                "values of head {h}"
            );
            let kt = kv.keys_t(h);
            assert_eq!((kt.nrows(), kt.ncols()), (d, kv.len()));
            assert_eq!(kt[(2, 5)], kv.keys(h)[5 * d + 2]);
        }
        let (k, v) = kv.compact();
        let mut back = KvStore::new(nh, d, 1);
        back.load_compact(kv.len(), &k, &v);
        assert_eq!(back, kv);
        assert!(
            KvStore::new(nh, d, 4)
                .append(&Matrix::zeros(1, 5), &Matrix::zeros(1, 5))
                .is_err()
        );
    }
}
