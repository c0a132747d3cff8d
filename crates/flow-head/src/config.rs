//! `HeadConfig`: the sizes of the action head, read from the trainer's `robottt.config`
//! JSON (field names of python's `PolicyConfig`; unknown fields are ignored here, the
//! facade validates the whole config).

use serde::{Deserialize, Serialize};
use ttt_core::MixerConfig;

use crate::error::{Error, Result};

fn d_d_model() -> usize {
    128
}
fn d_n_heads() -> usize {
    4
}
fn d_dit_blocks() -> usize {
    2
}
fn d_n_registers() -> usize {
    4
}
fn d_horizon() -> usize {
    16
}
fn d_k() -> usize {
    4
}
fn d_dim() -> usize {
    14
}
fn d_mlp_ratio() -> usize {
    4
}
fn d_ln_eps() -> f32 {
    1e-6
}

/// Sizes of the DiT head; defaults are the `tiny` preset (docs/model.md, Configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadConfig {
    /// Width D.
    #[serde(default = "d_d_model")]
    pub d_model: usize,
    /// Attention heads (also the temporal mixer's heads).
    #[serde(default = "d_n_heads")]
    pub n_heads: usize,
    /// DiT blocks L.
    #[serde(default = "d_dit_blocks")]
    pub dit_blocks: usize,
    /// Register tokens R.
    #[serde(default = "d_n_registers")]
    pub n_registers: usize,
    /// Chunk length H.
    #[serde(default = "d_horizon")]
    pub horizon: usize,
    /// Euler steps K.
    #[serde(default = "d_k")]
    pub num_inference_steps: usize,
    /// Proprioception width S.
    #[serde(default = "d_dim")]
    pub state_dim: usize,
    /// Action width A.
    #[serde(default = "d_dim")]
    pub action_dim: usize,
    /// FFN hidden = mlp_ratio · D.
    #[serde(default = "d_mlp_ratio")]
    pub mlp_ratio: usize,
    /// ε of every norm.
    #[serde(default = "d_ln_eps")]
    pub ln_eps: f32,
}

impl Default for HeadConfig {
    fn default() -> Self {
        Self {
            d_model: d_d_model(),
            n_heads: d_n_heads(),
            dit_blocks: d_dit_blocks(),
            n_registers: d_n_registers(),
            horizon: d_horizon(),
            num_inference_steps: d_k(),
            state_dim: d_dim(),
            action_dim: d_dim(),
            mlp_ratio: d_mlp_ratio(),
            ln_eps: d_ln_eps(),
        }
    }
}

impl HeadConfig {
    /// Tokens of one evaluation, `n = 1 + R + H`.
    pub fn n_tokens(&self) -> usize {
        1 + self.n_registers + self.horizon
    }

    /// Errors naming every bad size (zero sizes, D not divisible by heads or odd).
    pub fn validate(&self) -> Result<()> {
        let mut problems = Vec::new();
        for (name, v) in [
            ("d_model", self.d_model),
            ("n_heads", self.n_heads),
            ("dit_blocks", self.dit_blocks),
            ("horizon", self.horizon),
            ("num_inference_steps", self.num_inference_steps),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("mlp_ratio", self.mlp_ratio),
        ] {
            if v == 0 {
                problems.push(format!("{name} must be ≥ 1"));
            }
        }
        if problems.is_empty() {
            if !self.d_model.is_multiple_of(self.n_heads) {
                problems.push(format!(
                    "d_model {} not divisible by n_heads {}",
                    self.d_model, self.n_heads
                ));
            }
            if !self.d_model.is_multiple_of(2) {
                problems.push(format!("d_model {} must be even", self.d_model));
            }
        }
        if self.ln_eps.is_nan() || self.ln_eps <= 0.0 {
            problems.push(format!("ln_eps must be > 0, got {}", self.ln_eps));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Config(problems.join("; ")))
        }
    }

    /// Check that a mixer config agrees with this head (same width and heads).
    pub fn check_mixer(&self, m: &MixerConfig) -> Result<()> {
        if m.d_model != self.d_model || m.n_heads != self.n_heads {
            return Err(Error::Config(format!(
                "mixer is {}×{} heads, head is {}×{} heads",
                m.d_model, m.n_heads, self.d_model, self.n_heads
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_policy_json_and_validates() {
        let c: HeadConfig = serde_json::from_str(
            r#"{"name":"small","d_model":256,"dit_blocks":4,"mixer":"gdn","horizon":8}"#,
        )
        .unwrap();
        assert_eq!((c.d_model, c.dit_blocks, c.horizon), (256, 4, 8));
        assert_eq!(c.n_tokens(), 1 + 4 + 8);
        c.validate().unwrap();
        let bad = HeadConfig {
            d_model: 130,
            n_heads: 4,
            horizon: 0,
            ..HeadConfig::default()
        };
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("horizon"), "{e}");
        let odd = HeadConfig {
            d_model: 129,
            n_heads: 3,
            ..HeadConfig::default()
        };
        let e = odd.validate().unwrap_err().to_string();
        assert!(e.contains("even"), "{e}");
    }
}
