//! `snapshot`: `Policy::restore` of a state snapshot (the policy header, the image
//! history and ttt-core's fast-weight snapshot, docs/model.md "Temporal state"), into
//! micro policies of every mixer after a few steps. An accepted snapshot must
//! round-trip and the policy must step; a refused one must leave the state unchanged.

use robottt::{Error as PolicyError, MixerKind, Policy};

use crate::engine::{Outcome, Target};
use crate::error::Result;
use crate::micro;
use crate::mutate::{Field, Kind, Rng, Walker, special_f32};

/// The snapshot restore target. Input: one byte choosing the policy, then the snapshot.
#[derive(Debug, Default)]
pub struct Snapshot {
    policies: Vec<Policy>,
}

impl Snapshot {
    /// The target (its policies are made with the seeds).
    pub fn new() -> Self {
        Self::default()
    }
}

/// Fields of a fast-weight snapshot (ttt-core `state.rs`, "Snapshot format").
fn fast_fields(w: &mut Walker<'_>) -> Option<()> {
    w.region(8, Kind::Bytes)?;
    w.int(4)?;
    let layers = w.int(4)?;
    for _ in 0..layers.min(64) {
        w.int(4)?;
        w.int(8)?;
        let tensors = w.int(4)?;
        for _ in 0..tensors.min(64) {
            w.string()?;
            let ndim = w.int(4)?;
            let mut numel = 1usize;
            for _ in 0..ndim.min(8) {
                numel = numel.checked_mul(usize::try_from(w.int(8)?).ok()?)?;
            }
            w.region(numel.checked_mul(4)?, Kind::Floats)?;
        }
    }
    Some(())
}

/// Fields of a policy snapshot (facade `Policy::state`).
fn policy_fields(w: &mut Walker<'_>) -> Option<()> {
    w.region(8, Kind::Bytes)?;
    w.int(4)?;
    w.int(8)?;
    w.int(1)?;
    let hist = usize::try_from(w.int(8)?).ok()?;
    w.region(hist, Kind::Bytes)?;
    w.int(8)?;
    fast_fields(w)
}

/// A parsed policy snapshot: the policy header (magic to history flag), the history,
/// the fast-weight header, and per layer its header and tensors.
struct Parsed {
    head: Vec<u8>,
    history: Vec<u8>,
    fast_head: Vec<u8>,
    layers: Vec<Layer>,
}

struct Layer {
    kind: u32,
    steps: u64,
    tensors: Vec<(Vec<u8>, Vec<u64>, Vec<u8>)>,
}

fn parse(b: &[u8]) -> Option<Parsed> {
    let mut w = Walker::new(b, 0);
    // Magic, version, steps, history flag.
    let head = w.region(21, Kind::Bytes)?.to_vec();
    let hist = usize::try_from(w.int(8)?).ok()?;
    let history = w.region(hist, Kind::Bytes)?.to_vec();
    w.int(8)?;
    // Magic, version, layer count.
    let fast_head = w.region(16, Kind::Bytes)?.to_vec();
    let n = u32::from_le_bytes(fast_head[12..16].try_into().ok()?);
    let mut layers = Vec::new();
    for _ in 0..n.min(64) {
        let kind = w.int(4)? as u32;
        let steps = w.int(8)?;
        let mut tensors = Vec::new();
        for _ in 0..w.int(4)?.min(64) {
            let name = w.string()?.to_vec();
            let ndim = w.int(4)?;
            let dims: Vec<u64> = (0..ndim.min(8)).map(|_| w.int(8)).collect::<Option<_>>()?;
            let numel = dims
                .iter()
                .try_fold(1usize, |a, &d| a.checked_mul(usize::try_from(d).ok()?))?;
            let data = w.region(numel.checked_mul(4)?, Kind::Floats)?.to_vec();
            tensors.push((name, dims, data));
        }
        layers.push(Layer {
            kind,
            steps,
            tensors,
        });
    }
    Some(Parsed {
        head,
        history,
        fast_head,
        layers,
    })
}

fn serialize(p: &Parsed) -> Vec<u8> {
    // The layer count as parsed: a changed one is the generic mutators' job.
    let mut fast = p.fast_head.clone();
    for l in &p.layers {
        fast.extend_from_slice(&l.kind.to_le_bytes());
        fast.extend_from_slice(&l.steps.to_le_bytes());
        fast.extend_from_slice(&(l.tensors.len() as u32).to_le_bytes());
        for (name, dims, data) in &l.tensors {
            fast.extend_from_slice(&(name.len() as u32).to_le_bytes());
            fast.extend_from_slice(name);
            fast.extend_from_slice(&(dims.len() as u32).to_le_bytes());
            for d in dims {
                fast.extend_from_slice(&d.to_le_bytes());
            }
            fast.extend_from_slice(data);
        }
    }
    let mut out = p.head.clone();
    out.extend_from_slice(&(p.history.len() as u64).to_le_bytes());
    out.extend_from_slice(&p.history);
    out.extend_from_slice(&(fast.len() as u64).to_le_bytes());
    out.extend_from_slice(&fast);
    out
}

/// One structural change, every length recomputed: a tensor's dimension (its data
/// resized to match), name, rank or values; a layer's kind or step count; a tensor or
/// the history removed, added or resized.
fn mutate_parsed(p: &mut Parsed, rng: &mut Rng) {
    if p.layers.is_empty() || rng.chance(1, 8) {
        let n = *rng.pick(&[
            0usize,
            1,
            p.history.len() + 1,
            p.history.len().saturating_sub(1),
        ]);
        p.history.resize(n, 7);
        return;
    }
    let li = rng.below(p.layers.len());
    let l = &mut p.layers[li];
    if l.tensors.is_empty() || rng.chance(1, 6) {
        match rng.below(3) {
            0 => l.kind = rng.below(6) as u32,
            1 => l.steps = *rng.pick(&[0, u64::MAX, 1 << 40]),
            _ => {
                let t = l.tensors.pop();
                if let Some(t) = t.filter(|_| rng.chance(1, 2)) {
                    l.tensors.push(t.clone());
                    l.tensors.push(t);
                }
            }
        }
        return;
    }
    let ti = rng.below(l.tensors.len());
    let (name, dims, data) = &mut l.tensors[ti];
    match rng.below(5) {
        0 | 1 if !dims.is_empty() => {
            let di = rng.below(dims.len());
            let cur = dims[di];
            dims[di] = *rng.pick(&[
                0,
                1,
                cur.saturating_add(1),
                cur.saturating_sub(1),
                cur.saturating_mul(2),
            ]);
            let numel = dims.iter().fold(1u64, |a, d| a.saturating_mul(*d));
            data.resize(numel.min(1 << 20) as usize * 4, 0);
        }
        2 => {
            *name = (*rng.pick(&[
                &b"W"[..],
                b"b",
                b"W1",
                b"S",
                b"k_cache",
                b"v_cache",
                b"\xff",
            ]))
            .to_vec()
        }
        3 => {
            dims.push(1);
        }
        _ if data.len() >= 4 => {
            let at = 4 * rng.below(data.len() / 4);
            data[at..at + 4].copy_from_slice(&special_f32(rng).to_le_bytes());
        }
        _ => {}
    }
}

/// How far a refused snapshot got, from the error's text (ttt-core `bytes.rs`,
/// `state.rs` and the facade's `restore` name what they were reading).
fn refused_depth(msg: &str) -> &'static str {
    let has = |words: &[&str]| words.iter().any(|w| msg.contains(w));
    if has(&["trailing"]) {
        "6 trailing bytes refused"
    } else if has(&["history"]) {
        "2 history refused"
    } else if has(&[
        "name length",
        "reading name",
        "rank",
        "dimension",
        "tensor data",
        "snapshot tensor",
        "too large",
        "NaN",
    ]) {
        "5 tensor refused"
    } else if has(&[
        "mixer kind",
        "step count",
        "tensor count",
        "tensor(s)",
        "snapshot is `",
    ]) {
        "4 layer refused"
    } else if has(&["fast", "layer count", "layer(s)", "reads version"]) {
        "3 fast-weight header refused"
    } else {
        "1 policy header refused"
    }
}

impl Target for Snapshot {
    fn name(&self) -> &'static str {
        "snapshot"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        let mut cfgs: Vec<_> = micro::MIXERS.iter().map(|m| micro::config(*m, 0)).collect();
        cfgs.push(micro::config(MixerKind::TttMlp, 2));
        self.policies.clear();
        let mut seeds = Vec::new();
        for (i, cfg) in cfgs.iter().enumerate() {
            let mut p = micro::policy(cfg, i as u64)?;
            if cfg.mixer == MixerKind::KvAttention {
                // The empty cache of a fresh episode, restored into a policy that has one.
                let mut fresh = vec![i as u8];
                fresh.extend_from_slice(&p.state());
                seeds.push(fresh);
            }
            for t in 0..3 {
                micro::step(&mut p, t, t == 0)
                    .map_err(|e| crate::error::Error::seed("snapshot", e))?;
            }
            let mut s = vec![i as u8];
            s.extend_from_slice(&p.state());
            seeds.push(s);
            self.policies.push(p);
        }
        Ok(seeds)
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        let mut w = Walker::new(input, 0);
        w.int(1);
        let _ = policy_fields(&mut w);
        w.fields
    }

    fn mutate_structured(&self, input: &[u8], _c: &[Vec<u8>], rng: &mut Rng) -> Option<Vec<u8>> {
        let (&which, bytes) = input.split_first()?;
        let mut p = parse(bytes)?;
        for _ in 0..1 + rng.below(2) {
            mutate_parsed(&mut p, rng);
        }
        let which = if rng.chance(1, 8) {
            rng.below(256) as u8
        } else {
            which
        };
        let mut out = vec![which];
        out.extend_from_slice(&serialize(&p));
        Some(out)
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        let Some((&which, bytes)) = input.split_first() else {
            return Outcome::at("0 empty", "");
        };
        let Some(mut p) = self
            .policies
            .get(which as usize % self.policies.len().max(1))
            .cloned()
        else {
            return Outcome::at("0 no policy", "");
        };
        let before = p.state();
        match p.restore(bytes) {
            Err(PolicyError::State(msg)) => {
                let o = Outcome::at(refused_depth(&msg), msg);
                if p.state() != before {
                    o.violated("a refused snapshot changed the state")
                } else {
                    o
                }
            }
            Err(e) => Outcome::at("1 policy header refused", e.to_string()).violated(format!(
                "restore failed with an error other than State: {e}"
            )),
            Ok(()) => {
                let s1 = p.state();
                let o = Outcome::at("6 restored", "");
                if let Err(e) = p.restore(&s1) {
                    return o.violated(format!("an accepted snapshot does not restore again: {e}"));
                }
                if p.state() != s1 {
                    return o.violated("an accepted snapshot does not round-trip");
                }
                match micro::step(&mut p, 5, false) {
                    Ok(_) => Outcome::at("7 stepped", ""),
                    Err(e) => o.violated(format!("a restored policy failed a valid step: {e}")),
                }
            }
        }
    }
}
