//! `checkpoint`: `Policy::load` on a safetensors file (docs/checkpoint.md), then one step
//! of the loaded policy. Structure-aware: the JSON header is parsed and its tensors
//! (dtype, shape, offsets, names) and metadata (version, config, normalization, cameras,
//! instruction) are changed, with the data section repacked to match or left stale.

use std::path::PathBuf;

use robottt::{Error as PolicyError, MixerKind, Policy};
use serde_json::{Map, Value, json};

use crate::engine::{Outcome, Target};
use crate::error::Result;
use crate::micro;
use crate::mutate::{Field, Kind, Rng, special_f32};

/// The checkpoint loader target.
#[derive(Debug)]
pub struct Checkpoint {
    path: PathBuf,
    _dir: micro::Scratch,
}

impl Checkpoint {
    /// The target, with its scratch file.
    pub fn new() -> Result<Self> {
        let dir = micro::Scratch::new("checkpoint")?;
        Ok(Self {
            path: dir.file("case.safetensors"),
            _dir: dir,
        })
    }
}

/// A parsed checkpoint: header JSON and data section.
struct Parsed {
    header: Map<String, Value>,
    data: Vec<u8>,
}

fn parse(input: &[u8]) -> Option<Parsed> {
    let n = usize::try_from(u64::from_le_bytes(input.get(..8)?.try_into().ok()?)).ok()?;
    let json = input.get(8..8usize.checked_add(n)?)?;
    let header = match serde_json::from_slice::<Value>(json).ok()? {
        Value::Object(m) => m,
        _ => return None,
    };
    Some(Parsed {
        header,
        data: input[8 + n..].to_vec(),
    })
}

fn serialize(p: &Parsed) -> Vec<u8> {
    let json = Value::Object(p.header.clone()).to_string();
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(json.as_bytes());
    out.extend_from_slice(&p.data);
    out
}

/// Numbers and other values at the edges of what a config field may hold.
fn interesting_json(rng: &mut Rng) -> Value {
    match rng.below(22) {
        0 => json!(0),
        1 => json!(1),
        2 => json!(-1),
        3 => json!(2),
        4 => json!(3),
        5 => json!(1u64 << 16),
        6 => json!(1u64 << 20),
        7 => json!(1u64 << 24),
        8 => json!(1u64 << 31),
        9 => json!(1u64 << 32),
        10 => json!(1u64 << 40),
        11 => json!(1u64 << 62),
        12 => json!(u64::MAX),
        13 => json!(1e39),
        14 => json!(-1e39),
        15 => json!(1e-39),
        16 => json!(0.5),
        17 => json!("x"),
        18 => Value::Null,
        19 => json!(true),
        20 => json!([]),
        _ => json!(rng.below(300)),
    }
}

/// Changes one value of a JSON object held as a string (the config, the normalization).
fn mutate_json_text(text: &str, rng: &mut Rng) -> String {
    let Ok(mut v) = serde_json::from_str::<Value>(text) else {
        return text.to_owned();
    };
    mutate_value(&mut v, rng, 0);
    v.to_string()
}

fn mutate_value(v: &mut Value, rng: &mut Rng, depth: usize) {
    match v {
        Value::Object(m) if !m.is_empty() => {
            let keys: Vec<String> = m.keys().cloned().collect();
            let k = rng.pick(&keys).clone();
            match rng.below(8) {
                0 => {
                    m.remove(&k);
                }
                1 => {
                    m.insert("rope".into(), json!(true));
                }
                _ => {
                    if let Some(inner) = m.get_mut(&k) {
                        if depth < 3 && (inner.is_object() || inner.is_array()) && rng.chance(3, 4)
                        {
                            mutate_value(inner, rng, depth + 1);
                        } else {
                            *inner = interesting_json(rng);
                        }
                    }
                }
            }
        }
        Value::Array(a) => match rng.below(5) {
            0 => {
                a.pop();
            }
            1 => a.push(interesting_json(rng)),
            2 => {
                let extra: Vec<Value> = a.clone();
                a.extend(extra);
            }
            _ if !a.is_empty() => {
                let i = rng.below(a.len());
                a[i] = interesting_json(rng);
            }
            _ => a.push(json!(1.0)),
        },
        other => *other = interesting_json(rng),
    }
}

fn mutate_metadata(meta: &mut Map<String, Value>, rng: &mut Rng) {
    let key = *rng.pick(&[
        "robottt.format_version",
        "robottt.config",
        "robottt.config",
        "robottt.config",
        "robottt.normalization",
        "robottt.camera_names",
        "robottt.instruction",
    ]);
    let cur = meta
        .get(key)
        .and_then(Value::as_str)
        .unwrap_or("")
        .to_owned();
    let new = match key {
        "robottt.format_version" => {
            (*rng.pick(&["2", "", " 1 ", "1.0", "0", "18446744073709551616"])).to_owned()
        }
        "robottt.camera_names" => (*rng.pick(&[
            "[]",
            "[\"cam0\",\"cam0\"]",
            "[\"a/b\"]",
            "[\"\"]",
            "1",
            "[\"cam0\",\"cam1\"]",
            "[null]",
        ]))
        .to_owned(),
        "robottt.instruction" => match rng.below(3) {
            0 => "\u{0}\u{feff}é".repeat(1 + rng.below(100)),
            1 => "x".repeat(1 << (10 + rng.below(8))),
            _ => String::new(),
        },
        _ => mutate_json_text(&cur, rng),
    };
    if rng.chance(1, 12) {
        meta.remove(key);
    } else {
        meta.insert(key.into(), Value::String(new));
    }
}

fn mutate_tensor(t: &mut Map<String, Value>, rng: &mut Rng) {
    match rng.below(6) {
        0 | 1 => {
            let d = *rng.pick(&[
                "F16", "BF16", "F64", "I64", "U8", "BOOL", "F8_E4M3", "XX", "f32",
            ]);
            t.insert("dtype".into(), json!(d));
        }
        2 | 3 => {
            if let Some(Value::Array(shape)) = t.get_mut("shape") {
                match rng.below(6) {
                    0 => shape.clear(),
                    1 => shape.push(json!(1 + rng.below(3))),
                    2 => {
                        shape.pop();
                    }
                    _ if !shape.is_empty() => {
                        let i = rng.below(shape.len());
                        let cur = shape[i].as_u64().unwrap_or(1);
                        shape[i] = json!(*rng.pick(&[
                            0,
                            cur.saturating_add(1),
                            cur.saturating_mul(2),
                            cur.saturating_sub(1),
                            1 << 31,
                            1 << 62,
                            u64::MAX
                        ]));
                    }
                    _ => shape.push(json!(0)),
                }
            }
        }
        _ => {
            if let Some(Value::Array(off)) = t.get_mut("data_offsets")
                && off.len() == 2
            {
                let (s, e) = (off[0].as_u64().unwrap_or(0), off[1].as_u64().unwrap_or(0));
                let (s, e) = match rng.below(5) {
                    0 => (e, s),
                    1 => (s, e.saturating_add(4)),
                    2 => (s, u64::MAX),
                    3 => (s.saturating_sub(4), e),
                    _ => (0, e),
                };
                *off = vec![json!(s), json!(e)];
            }
        }
    }
}

/// Element size of a safetensors dtype name.
fn dtype_size(d: &str) -> Option<u64> {
    Some(match d {
        "F64" | "I64" | "U64" => 8,
        "F32" | "I32" | "U32" => 4,
        "F16" | "BF16" | "I16" | "U16" => 2,
        "U8" | "I8" | "BOOL" | "F8_E4M3" | "F8_E5M2" => 1,
        _ => return None,
    })
}

/// Rewrites every tensor's offsets and data to match its dtype and shape (keeping the
/// old bytes where they fit), so the file passes the safetensors layer and the loader's
/// own checks are reached. `None` when a tensor would be over 1 MiB.
fn repack(p: &mut Parsed) -> Option<()> {
    let mut entries: Vec<(String, u64, u64)> = Vec::new();
    for (name, v) in &p.header {
        if name == "__metadata__" {
            continue;
        }
        let t = v.as_object()?;
        let size = dtype_size(t.get("dtype")?.as_str()?)?;
        let numel = t
            .get("shape")?
            .as_array()?
            .iter()
            .try_fold(1u64, |a, d| a.checked_mul(d.as_u64()?))?;
        let bytes = numel.checked_mul(size).filter(|b| *b <= 1 << 20)?;
        let start = t.get("data_offsets")?.as_array()?.first()?.as_u64()?;
        entries.push((name.clone(), start, bytes));
    }
    entries.sort_by_key(|e| e.1);
    let mut data = Vec::new();
    for (name, start, bytes) in entries {
        let from = p.data.get(start as usize..).unwrap_or(&[]);
        let at = data.len() as u64;
        let n = bytes as usize;
        data.extend_from_slice(&from[..n.min(from.len())]);
        data.resize(at as usize + n, 0);
        if let Some(Value::Object(t)) = p.header.get_mut(&name) {
            t.insert("data_offsets".into(), json!([at, at + bytes]));
        }
    }
    p.data = data;
    Some(())
}

fn mutate_header(p: &mut Parsed, rng: &mut Rng) {
    let names: Vec<String> = p
        .header
        .keys()
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect();
    match rng.below(10) {
        0..=4 => {
            if let Some(Value::Object(meta)) = p.header.get_mut("__metadata__") {
                mutate_metadata(meta, rng);
            }
        }
        5 | 6 if !names.is_empty() => {
            let n = rng.pick(&names).clone();
            if let Some(Value::Object(t)) = p.header.get_mut(&n) {
                mutate_tensor(t, rng);
            }
        }
        7 if !names.is_empty() => {
            let n = rng.pick(&names).clone();
            let v = p.header.remove(&n).unwrap_or(Value::Null);
            if rng.chance(1, 2) {
                p.header.insert(format!("{n}.x"), v);
            }
        }
        8 if !names.is_empty() => {
            let n = rng.pick(&names).clone();
            let v = p.header.get(&n).cloned().unwrap_or(Value::Null);
            p.header.insert(format!("extra.{n}"), v);
        }
        _ => {
            // NaN/Inf into one tensor's values.
            if p.data.len() >= 4 {
                let at = 4 * rng.below(p.data.len() / 4);
                p.data[at..at + 4].copy_from_slice(&special_f32(rng).to_le_bytes());
            }
        }
    }
}

fn classify(r: robottt::Result<Policy>) -> (Outcome, Option<Policy>) {
    match r {
        Ok(p) => (Outcome::at("5 loaded", ""), Some(p)),
        Err(PolicyError::CheckpointFile { reason, .. }) => {
            (Outcome::at("1 not safetensors", reason), None)
        }
        Err(PolicyError::FormatVersion { found, .. }) => {
            (Outcome::at("2 version refused", found), None)
        }
        Err(PolicyError::Checkpoint { problems, .. }) => {
            let tensors = problems.0.iter().any(|p| p.contains("tensor `"));
            let first = problems.0.first().cloned().unwrap_or_default();
            let depth = if tensors {
                "4 tensors refused"
            } else {
                "3 metadata refused"
            };
            (Outcome::at(depth, first), None)
        }
        Err(e) => (
            Outcome::at("4 tensors refused", e.to_string())
                .violated(format!("load failed with an engine error: {e}")),
            None,
        ),
    }
}

impl Target for Checkpoint {
    fn name(&self) -> &'static str {
        "checkpoint"
    }

    fn seeds(&mut self) -> Result<Vec<Vec<u8>>> {
        let mut v = Vec::new();
        for (i, m) in micro::MIXERS.into_iter().enumerate() {
            v.push(micro::checkpoint_bytes(
                &micro::config(m, 0),
                None,
                i as u64,
            )?);
        }
        v.push(micro::checkpoint_bytes(
            &micro::config(MixerKind::TttMlp, 1),
            Some("stack the cube"),
            9,
        )?);
        Ok(v)
    }

    fn fields(&self, input: &[u8]) -> Vec<Field> {
        let mut f = vec![Field::new(0, 8, Kind::Int)];
        let Some(p) = parse(input) else {
            return f;
        };
        let hl = input.len() - 8 - p.data.len();
        f.push(Field::new(8, hl, Kind::Text));
        for (name, v) in &p.header {
            if name == "__metadata__" {
                continue;
            }
            let off = v.get("data_offsets").and_then(Value::as_array);
            if let Some([s, e]) = off.map(Vec::as_slice)
                && let (Some(s), Some(e)) = (s.as_u64(), e.as_u64())
                && s <= e
                && e as usize <= p.data.len()
            {
                f.push(Field::new(
                    8 + hl + s as usize,
                    (e - s) as usize,
                    Kind::Floats,
                ));
            }
        }
        f
    }

    fn mutate_structured(
        &self,
        input: &[u8],
        _corpus: &[Vec<u8>],
        rng: &mut Rng,
    ) -> Option<Vec<u8>> {
        let mut p = parse(input)?;
        for _ in 0..1 + rng.below(3) {
            mutate_header(&mut p, rng);
        }
        if rng.chance(2, 3) {
            let _ = repack(&mut p);
        }
        Some(serialize(&p))
    }

    fn run(&mut self, input: &[u8]) -> Outcome {
        if let Err(e) = std::fs::write(&self.path, input) {
            return Outcome::at("0 scratch file not written", e.to_string())
                .violated(format!("scratch file: {e}"));
        }
        let (out, policy) = classify(Policy::load(&self.path));
        let Some(mut p) = policy else {
            return out;
        };
        let want = p.config().horizon * p.config().action_dim;
        match micro::step(&mut p, 0, true) {
            Ok(v) if v.len() == want => Outcome::at("6 stepped", ""),
            Ok(v) => out.violated(format!("a step gave {} values, expected {want}", v.len())),
            Err(e) => out.violated(format!("a loaded policy failed a valid step: {e}")),
        }
    }
}
