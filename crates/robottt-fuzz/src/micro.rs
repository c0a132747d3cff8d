//! Micro policies: the smallest valid configs of every mixer, so a checkpoint is a few
//! KiB and a load or a step takes microseconds (the seeds and the engine of the targets).

use std::path::{Path, PathBuf};

use robottt::checkpoint::{Metadata, Normalization, random_tensors, write_checkpoint};
use robottt::{MixerKind, Observation, Policy, PolicyConfig, TensorRef};

use crate::error::{Error, Result};

/// Every mixer, in a fixed order (the snapshot target's policy index).
pub const MIXERS: [MixerKind; 5] = [
    MixerKind::TttMlp,
    MixerKind::TttLinear,
    MixerKind::Gdn,
    MixerKind::KvAttention,
    MixerKind::None,
];

/// The micro config of `mixer` with `hist_frames` history frames.
pub fn config(mixer: MixerKind, hist_frames: usize) -> PolicyConfig {
    PolicyConfig {
        name: "micro".into(),
        d_model: 16,
        n_heads: 2,
        vl_layers: 1,
        dit_blocks: 1,
        n_registers: 1,
        horizon: 2,
        num_inference_steps: 2,
        n_cams: 1,
        image_size: 8,
        patch_size: 4,
        state_dim: 3,
        action_dim: 2,
        max_lang_tokens: 4,
        mlp_ratio: 1,
        mixer,
        hist_frames,
        ..PolicyConfig::default()
    }
}

/// The metadata of a micro checkpoint (identity normalization, camera `cam0`).
pub fn metadata(cfg: &PolicyConfig, instruction: Option<&str>) -> Metadata {
    Metadata {
        config: cfg.clone(),
        normalization: Normalization::identity(cfg),
        camera_names: (0..cfg.n_cams).map(|i| format!("cam{i}")).collect(),
        instruction: instruction.map(str::to_owned),
    }
}

/// A scratch folder of this process for a target's files, removed on drop (in memory
/// when `/dev/shm` is there: a checkpoint or a log is written once per case).
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl Scratch {
    /// A new folder named after `target`.
    pub fn new(target: &str) -> Result<Self> {
        let shm = Path::new("/dev/shm");
        let base = if shm.is_dir() {
            shm.to_path_buf()
        } else {
            std::env::temp_dir()
        };
        let dir = base.join(format!("robottt-fuzz-{}-{target}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io("create", &dir, e))?;
        Ok(Self(dir))
    }

    /// The path of `name` in the folder.
    pub fn file(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The bytes of a random micro checkpoint of `cfg`.
pub fn checkpoint_bytes(
    cfg: &PolicyConfig,
    instruction: Option<&str>,
    seed: u64,
) -> Result<Vec<u8>> {
    let dir = Scratch::new("seed")?;
    let path = dir.file(&format!("seed-{seed}.safetensors"));
    let tensors = random_tensors(cfg, seed).map_err(|e| Error::seed("checkpoint", e))?;
    write_checkpoint(&path, &tensors, &metadata(cfg, instruction))
        .map_err(|e| Error::seed("checkpoint", e))?;
    std::fs::read(&path).map_err(|e| Error::io("read", &path, e))
}

/// A random micro policy of `cfg`, built in memory.
pub fn policy(cfg: &PolicyConfig, seed: u64) -> Result<Policy> {
    robottt::checkpoint::random_policy(cfg, seed).map_err(|e| Error::seed("policy", e))
}

/// A valid observation of `cfg`: images and state, varied by `t`.
pub fn observation_data(cfg: &PolicyConfig, t: u64) -> (Vec<u8>, Vec<f32>) {
    let images: Vec<u8> = (0..cfg.frame_len())
        .map(|i| (i as u64).wrapping_mul(31).wrapping_add(t * 7) as u8)
        .collect();
    let state: Vec<f32> = (0..cfg.state_dim)
        .map(|i| 0.1 * i as f32 - 0.05 * t as f32)
        .collect();
    (images, state)
}

/// One step of `p` on a valid observation (`t` varies it).
pub fn step(p: &mut Policy, t: u64, is_first: bool) -> robottt::Result<Vec<f32>> {
    let cfg = p.config().clone();
    let (images, state) = observation_data(&cfg, t);
    let chunk = p.step(&Observation {
        images: TensorRef::new(&images, &[cfg.n_cams, cfg.image_size, cfg.image_size, 3]),
        state: TensorRef::vector(&state),
        instruction: "go",
        is_first,
        noise: None,
    })?;
    Ok(chunk.values)
}
