//! Deterministic random weights for demos, benches and tests (not a training init):
//! a splitmix64 generator and a filler for every tensor a mixer loads.

use crate::error::Result;
use crate::mixer::{MixerConfig, MixerKind};
use crate::weights::MapSource;

/// splitmix64 (Steele et al. 2014): small, fast, reproducible across platforms.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    /// Seeded generator.
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// The generator's whole state (a crash-resume file keeps it, docs/serve.md).
    pub fn state(&self) -> u64 {
        self.0
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    /// `n` values uniform in [-scale, scale).
    pub fn fill(&mut self, n: usize, scale: f64) -> Vec<f32> {
        (0..n).map(|_| (self.uniform() * scale) as f32).collect()
    }
}

/// Random weights for every tensor of `cfg`'s mixer, named `{prefix}.{name}` (no dot
/// when `prefix` is empty). Linear maps ~ U(±1/√in), norm weights ~ 1 + U(±0.1),
/// biases ~ U(±0.1), fast weights ~ U(±1/√rows), GDN decay from `cfg.gdn_a_init`.
pub fn random_mixer_weights(cfg: &MixerConfig, prefix: &str, seed: u64) -> Result<MapSource> {
    let mut rng = SplitMix64::new(seed);
    let mut m = MapSource::new();
    for (name, shape) in cfg.tensor_specs()? {
        let numel: usize = shape.iter().product();
        let fan_in = shape
            .get(shape.len().saturating_sub(2))
            .copied()
            .unwrap_or(1);
        let data = if name.ends_with("norm.weight") {
            rng.fill(numel, 0.1).into_iter().map(|v| 1.0 + v).collect()
        } else if name.ends_with(".weight") {
            let in_dim = *shape.last().unwrap_or(&1);
            rng.fill(numel, 1.0 / (in_dim as f64).sqrt())
        } else if name.ends_with(".bias") || name.starts_with('b') {
            rng.fill(numel, 0.1)
        } else if name == "A_log" {
            let [lo, hi] = cfg.gdn_a_init;
            (0..numel)
                .map(|_| (lo + (hi - lo) * (rng.uniform() as f32 * 0.5 + 0.5)).ln())
                .collect()
        } else if name == "dt_bias" {
            rng.fill(numel, 1.0).into_iter().map(|v| v - 3.0).collect()
        } else {
            rng.fill(numel, 1.0 / (fan_in as f64).sqrt())
        };
        let full = if prefix.is_empty() {
            name
        } else {
            format!("{prefix}.{name}")
        };
        m.insert(full, &shape, data)?;
    }
    if cfg.mixer != MixerKind::None {
        let g = if prefix.is_empty() {
            "gate_alpha".to_string()
        } else {
            format!("{prefix}.gate_alpha")
        };
        m.insert(g, &[cfg.d_model], vec![0.1; cfg.d_model])?;
    }
    Ok(m)
}
