//! The checkpoint format (docs/design.md §5): one `.safetensors` file, tensors under their
//! PyTorch state_dict names, float32; `__metadata__` with `robottt.format_version`
//! (`"1"`), `robottt.config` (JSON of [`PolicyConfig`]), `robottt.normalization`
//! (JSON `{"state": {"mean", "std"}, "action": {"mean", "std"}}`),
//! `robottt.camera_names` (JSON list), optional `robottt.instruction`.
//!
//! [`tensor_specs`] lists every tensor a config needs; [`random_checkpoint`] writes a
//! randomly initialised file of it (benches, examples, tests: no Python needed).

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use flow_head::FlowHead;
use safetensors::tensor::{Dtype, View};
use serde::{Deserialize, Serialize};
use ttt_core::init::SplitMix64;

use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::vl_encoder::VlEncoder;

/// The format version this engine reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// Metadata key of the format version.
pub const KEY_VERSION: &str = "robottt.format_version";
/// Metadata key of the config JSON.
pub const KEY_CONFIG: &str = "robottt.config";
/// Metadata key of the normalization JSON.
pub const KEY_NORMALIZATION: &str = "robottt.normalization";
/// Metadata key of the camera names JSON.
pub const KEY_CAMERAS: &str = "robottt.camera_names";
/// Metadata key of the optional instruction.
pub const KEY_INSTRUCTION: &str = "robottt.instruction";

/// Mean and std of one quantity, per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Mean `[dim]`.
    pub mean: Vec<f32>,
    /// Standard deviation `[dim]`, all > 0.
    pub std: Vec<f32>,
}

impl Stats {
    /// Zero mean, unit std.
    pub fn identity(dim: usize) -> Self {
        Self {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }
}

/// The normalization of state and action (`robottt.normalization`): the model sees
/// `(q − mean)/std`, actions come out as `a·std + mean`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// State statistics `[S]`.
    pub state: Stats,
    /// Action statistics `[A]`.
    pub action: Stats,
}

impl Normalization {
    /// The identity for a config.
    pub fn identity(cfg: &PolicyConfig) -> Self {
        Self {
            state: Stats::identity(cfg.state_dim),
            action: Stats::identity(cfg.action_dim),
        }
    }

    /// Every problem against `cfg` (lengths, finiteness, std > 0).
    pub fn problems(&self, cfg: &PolicyConfig) -> Vec<String> {
        let mut p = Vec::new();
        for (name, s, dim) in [
            ("state", &self.state, cfg.state_dim),
            ("action", &self.action, cfg.action_dim),
        ] {
            for (key, v) in [("mean", &s.mean), ("std", &s.std)] {
                if v.len() != dim {
                    p.push(format!(
                        "normalization {name}.{key} has {} values, config needs {dim}",
                        v.len()
                    ));
                } else if v.iter().any(|x| !x.is_finite()) {
                    p.push(format!("normalization {name}.{key} has NaN/Inf"));
                } else if key == "std" && v.iter().any(|x| *x <= 0.0) {
                    p.push(format!("normalization {name}.std must be > 0"));
                }
            }
        }
        p
    }
}

/// The parsed metadata of a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Metadata {
    /// The architecture.
    pub config: PolicyConfig,
    /// State/action statistics.
    pub normalization: Normalization,
    /// Camera names in image order.
    pub camera_names: Vec<String>,
    /// The instruction the policy was trained with, if recorded.
    pub instruction: Option<String>,
}

impl Metadata {
    /// The `__metadata__` strings of this metadata (format version 1).
    pub fn to_strings(&self) -> Result<HashMap<String, String>> {
        let json = |e: serde_json::Error| Error::State(format!("metadata to JSON: {e}"));
        let mut m = HashMap::new();
        m.insert(KEY_VERSION.into(), FORMAT_VERSION.to_string());
        m.insert(
            KEY_CONFIG.into(),
            serde_json::to_string(&self.config).map_err(json)?,
        );
        m.insert(
            KEY_NORMALIZATION.into(),
            serde_json::to_string(&self.normalization).map_err(json)?,
        );
        m.insert(
            KEY_CAMERAS.into(),
            serde_json::to_string(&self.camera_names).map_err(json)?,
        );
        if let Some(i) = &self.instruction {
            m.insert(KEY_INSTRUCTION.into(), i.clone());
        }
        Ok(m)
    }

    /// Parses `__metadata__`: the version first (a clear error of its own), then every
    /// other problem collected into one [`Error::Checkpoint`].
    pub fn parse(path: &Path, meta: &HashMap<String, String>) -> Result<Self> {
        match meta.get(KEY_VERSION) {
            Some(v) if v.trim() == FORMAT_VERSION.to_string() => {}
            other => {
                return Err(Error::FormatVersion {
                    path: path.to_path_buf(),
                    found: other.map_or("missing".to_string(), |v| format!("{v:?}")),
                    supported: FORMAT_VERSION,
                });
            }
        }
        let mut problems = Vec::new();
        let config = match meta.get(KEY_CONFIG) {
            None => {
                problems.push(format!("metadata lacks `{KEY_CONFIG}`"));
                None
            }
            Some(s) => match serde_json::from_str::<PolicyConfig>(s) {
                Ok(c) => {
                    let p = c.problems();
                    if p.is_empty() {
                        Some(c)
                    } else {
                        problems.extend(p.into_iter().map(|x| format!("{KEY_CONFIG}: {x}")));
                        None
                    }
                }
                Err(e) => {
                    problems.push(format!("{KEY_CONFIG} is invalid: {e}"));
                    None
                }
            },
        };
        let normalization = match meta.get(KEY_NORMALIZATION) {
            None => {
                problems.push(format!("metadata lacks `{KEY_NORMALIZATION}`"));
                None
            }
            Some(s) => match serde_json::from_str::<Normalization>(s) {
                Ok(n) => {
                    if let Some(c) = &config {
                        problems.extend(n.problems(c));
                    }
                    Some(n)
                }
                Err(e) => {
                    problems.push(format!("{KEY_NORMALIZATION} is invalid: {e}"));
                    None
                }
            },
        };
        let cameras = match meta.get(KEY_CAMERAS) {
            None => {
                problems.push(format!("metadata lacks `{KEY_CAMERAS}`"));
                None
            }
            Some(s) => match serde_json::from_str::<Vec<String>>(s) {
                Ok(v) => {
                    if let Some(c) = &config
                        && v.len() != c.n_cams
                    {
                        problems.push(format!(
                            "{KEY_CAMERAS} names {} camera(s), config has n_cams = {}",
                            v.len(),
                            c.n_cams
                        ));
                    }
                    Some(v)
                }
                Err(e) => {
                    problems.push(format!("{KEY_CAMERAS} must be a JSON list of strings: {e}"));
                    None
                }
            },
        };
        match (config, normalization, cameras) {
            (Some(config), Some(normalization), Some(camera_names)) if problems.is_empty() => {
                Ok(Self {
                    config,
                    normalization,
                    camera_names,
                    instruction: meta.get(KEY_INSTRUCTION).cloned(),
                })
            }
            _ => Err(Error::Checkpoint {
                path: path.to_path_buf(),
                problems: crate::error::Problems(problems),
            }),
        }
    }
}

/// A named float32 tensor: `(state_dict name, shape, row-major values)`.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Every tensor of a policy with `cfg`: `(state_dict name, shape)`, float32.
pub fn tensor_specs(cfg: &PolicyConfig) -> Result<Vec<(String, Vec<usize>)>> {
    let mut v: Vec<(String, Vec<usize>)> = VlEncoder::tensor_specs(cfg)
        .into_iter()
        .map(|(n, s)| (format!("vl.{n}"), s))
        .collect();
    for (n, s) in FlowHead::tensor_specs(&cfg.head(), &cfg.mixer_config())? {
        v.push((format!("head.{n}"), s));
    }
    Ok(v)
}

/// Random float32 values for every tensor of `cfg` (a test/bench init, not a training
/// one): linear weights ~ U(±1/√in), norm weights 1 + U(±0.1), gate α ~ 0.5 + U(±0.1),
/// GDN `A_log = ln U(0.01, 0.11)`, other vectors and embeddings U(±0.1).
pub fn random_tensors(cfg: &PolicyConfig, seed: u64) -> Result<Vec<NamedTensor>> {
    let mut rng = SplitMix64::new(seed);
    let mut out = Vec::new();
    for (name, shape) in tensor_specs(cfg)? {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.ends_with("norm.weight")
            || name.ends_with("norm1.weight")
            || name.ends_with("norm2.weight")
            || name.ends_with("norm_out.weight")
        {
            rng.fill(n, 0.1).into_iter().map(|v| 1.0 + v).collect()
        } else if name.ends_with("gate_alpha") {
            rng.fill(n, 0.1).into_iter().map(|v| 0.5 + v).collect()
        } else if name.ends_with("A_log") {
            (0..n)
                .map(|_| (0.06 + 0.05 * rng.uniform()).ln() as f32)
                .collect()
        } else if shape.len() >= 2 && name.ends_with(".weight") {
            let fan_in = shape[shape.len() - 1];
            rng.fill(n, 1.0 / (fan_in as f64).sqrt())
        } else if shape.len() == 3 {
            // Initial fast weights [nh, rows, cols].
            rng.fill(n, 1.0 / (shape[1] as f64).sqrt())
        } else {
            rng.fill(n, 0.1)
        };
        out.push((name, shape, data));
    }
    Ok(out)
}

/// One float32 tensor to serialize.
struct F32View<'a> {
    shape: &'a [usize],
    bytes: Vec<u8>,
}

impl View for &F32View<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// Writes `tensors` and `meta` as a safetensors checkpoint at `path`.
pub fn write_checkpoint(path: &Path, tensors: &[NamedTensor], meta: &Metadata) -> Result<()> {
    let views: Vec<(String, F32View<'_>)> = tensors
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                F32View {
                    shape: s,
                    bytes: d.iter().flat_map(|x| x.to_le_bytes()).collect(),
                },
            )
        })
        .collect();
    let bytes = safetensors::serialize(
        views.iter().map(|(n, v)| (n.as_str(), v)),
        Some(meta.to_strings()?),
    )
    .map_err(|e| Error::CheckpointFile {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    std::fs::write(path, bytes).map_err(|e| Error::CheckpointFile {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The metadata of a random checkpoint: identity normalization, cameras `cam0..`.
fn random_metadata(cfg: &PolicyConfig) -> Metadata {
    Metadata {
        config: cfg.clone(),
        normalization: Normalization::identity(cfg),
        camera_names: (0..cfg.n_cams).map(|i| format!("cam{i}")).collect(),
        instruction: None,
    }
}

/// Writes a randomly initialised checkpoint of `cfg` (identity normalization, cameras
/// `cam0..`) at `path`.
pub fn random_checkpoint(path: &Path, cfg: &PolicyConfig, seed: u64) -> Result<()> {
    write_checkpoint(path, &random_tensors(cfg, seed)?, &random_metadata(cfg))
}

/// A randomly initialised policy of `cfg`, built in memory (benches, tests, examples).
pub fn random_policy(cfg: &PolicyConfig, seed: u64) -> Result<crate::Policy> {
    let mut src = ttt_core::MapSource::new();
    for (name, shape, data) in random_tensors(cfg, seed)? {
        src.insert(name, &shape, data)?;
    }
    crate::Policy::from_source(random_metadata(cfg), src, Path::new("<random>"))
}
