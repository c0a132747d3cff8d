//! `PolicyConfig`: the architecture of a policy, the `robottt.config` JSON of a checkpoint
//! (field names and defaults of python's `PolicyConfig`, docs/model.md "Configuration").

use flow_head::HeadConfig;
use serde::{Deserialize, Serialize};
use ttt_core::{MixerConfig, MixerKind};

fn d_name() -> String {
    "tiny".into()
}
macro_rules! default_fn {
    ($($name:ident: $t:ty = $v:expr;)*) => { $(fn $name() -> $t { $v })* };
}
default_fn! {
    d_d_model: usize = 128;
    d_n_heads: usize = 4;
    d_vl_layers: usize = 2;
    d_dit_blocks: usize = 2;
    d_n_registers: usize = 4;
    d_horizon: usize = 16;
    d_k: usize = 4;
    d_n_cams: usize = 1;
    d_image_size: usize = 48;
    d_patch_size: usize = 8;
    d_dim: usize = 14;
    d_max_lang: usize = 48;
    d_mlp_ratio: usize = 4;
    d_gate_init: f64 = 0.1;
    d_true: bool = true;
    d_gdn_a_init: [f32; 2] = [0.01, 0.11];
    d_ln_eps: f32 = 1e-6;
}

/// The largest value of each size field a config may hold (`PolicyConfig::problems`,
/// docs/checkpoint.md "Validation when loading"): far above the presets, low enough that
/// no shape product overflows and that a field no tensor depends on (K, the layer
/// counts) cannot make a load loop or allocate without end.
pub const SIZE_LIMITS: [(&str, usize); 15] = [
    ("d_model", 8192),
    ("n_heads", 128),
    ("vl_layers", 128),
    ("dit_blocks", 128),
    ("n_registers", 1024),
    ("horizon", 1024),
    ("num_inference_steps", 1024),
    ("n_cams", 16),
    ("image_size", 4096),
    ("patch_size", 4096),
    ("state_dim", 256),
    ("action_dim", 256),
    ("max_lang_tokens", 65536),
    ("mlp_ratio", 64),
    ("hist_frames", 64),
];

/// Which denoising evaluation's update becomes the next step's state (docs/model.md,
/// "When the state advances").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StateAdvance {
    /// The K-th evaluation's (docs/design.md §3.4).
    #[default]
    Last,
    /// The first evaluation's (τ = 0, the chunk input is the noise alone): the state
    /// carries the observations and nothing of the chunk being denoised.
    First,
}

/// The architecture; defaults are the `tiny` preset. Unknown fields are refused (a
/// checkpoint from a newer trainer must not load silently with a field ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Size preset name (`tiny`, `small`, `base`).
    #[serde(default = "d_name")]
    pub name: String,
    /// Width D.
    #[serde(default = "d_d_model")]
    pub d_model: usize,
    /// Heads (attention and temporal mixer).
    #[serde(default = "d_n_heads")]
    pub n_heads: usize,
    /// VL encoder layers.
    #[serde(default = "d_vl_layers")]
    pub vl_layers: usize,
    /// DiT blocks.
    #[serde(default = "d_dit_blocks")]
    pub dit_blocks: usize,
    /// Register tokens R.
    #[serde(default = "d_n_registers")]
    pub n_registers: usize,
    /// Action chunk length H.
    #[serde(default = "d_horizon")]
    pub horizon: usize,
    /// Euler steps K.
    #[serde(default = "d_k")]
    pub num_inference_steps: usize,
    /// Cameras.
    #[serde(default = "d_n_cams")]
    pub n_cams: usize,
    /// Square image side in pixels.
    #[serde(default = "d_image_size")]
    pub image_size: usize,
    /// Patch side P.
    #[serde(default = "d_patch_size")]
    pub patch_size: usize,
    /// Proprioception width S.
    #[serde(default = "d_dim")]
    pub state_dim: usize,
    /// Action width A.
    #[serde(default = "d_dim")]
    pub action_dim: usize,
    /// UTF-8 bytes of the instruction kept (longer ones are truncated).
    #[serde(default = "d_max_lang")]
    pub max_lang_tokens: usize,
    /// FFN hidden = mlp_ratio · D.
    #[serde(default = "d_mlp_ratio")]
    pub mlp_ratio: usize,
    /// Temporal mixer.
    #[serde(default)]
    pub mixer: MixerKind,
    /// Extra previous frames fed to the VL encoder.
    #[serde(default)]
    pub hist_frames: usize,
    /// Initial gate α (training only; recorded).
    #[serde(default = "d_gate_init")]
    pub gate_init: f64,
    /// TTT inner learning rate (null → 1.0 for ttt_linear, 0.1 for ttt_mlp).
    #[serde(default)]
    pub ttt_base_lr: Option<f32>,
    /// L2-normalize x_K, x_Q per head.
    #[serde(default)]
    pub ttt_qk_l2_norm: bool,
    /// SiLU output gate in the TTT layer.
    #[serde(default = "d_true")]
    pub ttt_use_gate: bool,
    /// GDN decay init range (training only; recorded).
    #[serde(default = "d_gdn_a_init")]
    pub gdn_a_init: [f32; 2],
    /// ε of every norm.
    #[serde(default = "d_ln_eps")]
    pub ln_eps: f32,
    /// Which evaluation of a step advances the state.
    #[serde(default)]
    pub state_advance: StateAdvance,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            name: d_name(),
            d_model: d_d_model(),
            n_heads: d_n_heads(),
            vl_layers: d_vl_layers(),
            dit_blocks: d_dit_blocks(),
            n_registers: d_n_registers(),
            horizon: d_horizon(),
            num_inference_steps: d_k(),
            n_cams: d_n_cams(),
            image_size: d_image_size(),
            patch_size: d_patch_size(),
            state_dim: d_dim(),
            action_dim: d_dim(),
            max_lang_tokens: d_max_lang(),
            mlp_ratio: d_mlp_ratio(),
            mixer: MixerKind::default(),
            hist_frames: 0,
            gate_init: d_gate_init(),
            ttt_base_lr: None,
            ttt_qk_l2_norm: false,
            ttt_use_gate: true,
            gdn_a_init: d_gdn_a_init(),
            ln_eps: d_ln_eps(),
            state_advance: StateAdvance::Last,
        }
    }
}

impl PolicyConfig {
    /// A named size of docs/design.md §3.5b (`tiny`, `small`, `base`) with `mixer`.
    pub fn preset(name: &str, mixer: MixerKind) -> Option<Self> {
        let base = Self {
            mixer,
            ..Self::default()
        };
        Some(match name {
            "tiny" => base,
            "small" => Self {
                name: "small".into(),
                d_model: 256,
                dit_blocks: 4,
                n_cams: 3,
                image_size: 64,
                ..base
            },
            "base" => Self {
                name: "base".into(),
                d_model: 512,
                n_heads: 8,
                vl_layers: 4,
                dit_blocks: 8,
                n_registers: 8,
                n_cams: 3,
                image_size: 128,
                patch_size: 16,
                ..base
            },
            _ => return None,
        })
    }

    /// Every problem of the config (empty when valid), as python's `__post_init__`.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.name.is_empty() {
            p.push("name must be a non-empty string".to_string());
        }
        for (f, v) in [
            ("d_model", self.d_model),
            ("n_heads", self.n_heads),
            ("vl_layers", self.vl_layers),
            ("dit_blocks", self.dit_blocks),
            ("horizon", self.horizon),
            ("num_inference_steps", self.num_inference_steps),
            ("n_cams", self.n_cams),
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("max_lang_tokens", self.max_lang_tokens),
            ("mlp_ratio", self.mlp_ratio),
        ] {
            if v == 0 {
                p.push(format!("{f} must be a positive integer, got 0"));
            }
        }
        for ((f, v), (_, max)) in self.sizes().into_iter().zip(SIZE_LIMITS) {
            if v > max {
                p.push(format!("{f} must be at most {max}, got {v}"));
            }
        }
        if p.is_empty() {
            if !self.d_model.is_multiple_of(self.n_heads) {
                p.push(format!(
                    "d_model ({}) must be divisible by n_heads ({})",
                    self.d_model, self.n_heads
                ));
            }
            if !self.d_model.is_multiple_of(2) {
                p.push(format!("d_model ({}) must be even", self.d_model));
            }
            if !self.image_size.is_multiple_of(self.patch_size) {
                p.push(format!(
                    "image_size ({}) must be divisible by patch_size ({})",
                    self.image_size, self.patch_size
                ));
            }
        }
        if let Some(lr) = self.ttt_base_lr
            && (lr.is_nan() || lr <= 0.0 || lr.is_infinite())
        {
            p.push(format!(
                "ttt_base_lr must be null or a positive number, got {lr}"
            ));
        }
        let [lo, hi] = self.gdn_a_init;
        if lo.is_nan() || hi.is_nan() || lo <= 0.0 || lo >= hi {
            p.push(format!(
                "gdn_a_init must be [lo, hi] with 0 < lo < hi, got [{lo}, {hi}]"
            ));
        }
        if self.ln_eps.is_nan() || self.ln_eps <= 0.0 {
            p.push(format!(
                "ln_eps must be a positive number, got {}",
                self.ln_eps
            ));
        }
        if !self.gate_init.is_finite() {
            p.push(format!(
                "gate_init must be a finite number, got {}",
                self.gate_init
            ));
        }
        p
    }

    /// The size fields, in the order of [`SIZE_LIMITS`].
    fn sizes(&self) -> [(&'static str, usize); 15] {
        [
            ("d_model", self.d_model),
            ("n_heads", self.n_heads),
            ("vl_layers", self.vl_layers),
            ("dit_blocks", self.dit_blocks),
            ("n_registers", self.n_registers),
            ("horizon", self.horizon),
            ("num_inference_steps", self.num_inference_steps),
            ("n_cams", self.n_cams),
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("max_lang_tokens", self.max_lang_tokens),
            ("mlp_ratio", self.mlp_ratio),
            ("hist_frames", self.hist_frames),
        ]
    }

    /// Head width d = D / nh.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.n_heads.max(1)
    }

    /// Patches per camera and frame.
    pub fn n_patches(&self) -> usize {
        let s = self.image_size / self.patch_size.max(1);
        s * s
    }

    /// Bytes of one frame of all cameras, `n_cams · image_size² · 3`.
    pub fn frame_len(&self) -> usize {
        self.n_cams * self.image_size * self.image_size * 3
    }

    /// The action head's sizes.
    pub fn head(&self) -> HeadConfig {
        HeadConfig {
            d_model: self.d_model,
            n_heads: self.n_heads,
            dit_blocks: self.dit_blocks,
            n_registers: self.n_registers,
            horizon: self.horizon,
            num_inference_steps: self.num_inference_steps,
            state_dim: self.state_dim,
            action_dim: self.action_dim,
            mlp_ratio: self.mlp_ratio,
            ln_eps: self.ln_eps,
        }
    }

    /// The temporal mixer's config.
    pub fn mixer_config(&self) -> MixerConfig {
        MixerConfig {
            mixer: self.mixer,
            d_model: self.d_model,
            n_heads: self.n_heads,
            ttt_base_lr: self.ttt_base_lr,
            ttt_qk_l2_norm: self.ttt_qk_l2_norm,
            ttt_use_gate: self.ttt_use_gate,
            gdn_a_init: self.gdn_a_init,
            ln_eps: self.ln_eps,
        }
    }
}

/// Matrix-product FLOPs of one control step (2·m·k·n per product; elementwise work,
/// norms and softmax not counted), by part. See [`PolicyConfig::step_flops`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepFlops {
    /// VL encoder: patch embedding and the transformer layers.
    pub vl: f64,
    /// Cross-attention keys/values of the VL tokens (once per step, every block).
    pub cross_kv: f64,
    /// The K head evaluations without the temporal mixer.
    pub head: f64,
    /// The temporal mixer in the K evaluations.
    pub mixer: f64,
}

impl StepFlops {
    /// All of it.
    pub fn total(&self) -> f64 {
        self.vl + self.cross_kv + self.head + self.mixer
    }
}

impl PolicyConfig {
    /// FLOPs of one action step ([`crate::Policy::step`], K evaluations) with an
    /// instruction of `lang_bytes` bytes after `context` earlier steps (only
    /// `kv_attention` depends on it: its attention reads `context · n` cached tokens).
    pub fn step_flops(&self, lang_bytes: usize, context: u64) -> StepFlops {
        let f = |m: usize, k: usize, n: usize| 2.0 * m as f64 * k as f64 * n as f64;
        let (dm, hid) = (self.d_model, self.mlp_ratio * self.d_model);
        let p = self.patch_size;
        let img = self.n_cams * self.n_patches() * (1 + self.hist_frames);
        let m = img + lang_bytes.min(self.max_lang_tokens);
        // VL: patch embedding; per layer q, k, v, o, scores and values, FFN.
        let vl = f(img, 3 * p * p, dm)
            + self.vl_layers as f64
                * (4.0 * f(m, dm, dm) + 2.0 * f(m, dm, m) + 2.0 * f(m, dm, hid));
        let blocks = self.dit_blocks as f64;
        let cross_kv = blocks * 2.0 * f(m, dm, dm);
        let n = 1 + self.n_registers + self.horizon;
        let (hz, a, s) = (self.horizon, self.action_dim, self.state_dim);
        // Per evaluation: action embedding, blocks (self-attention, cross-attention with
        // cached k/v, FFN; AdaLN modulations are precomputed per τ), action_out.
        let per_eval_head = f(hz, a, dm)
            + f(hz, 2 * dm, dm)
            + f(hz, dm, dm)
            + blocks
                * (4.0 * f(n, dm, dm)
                    + 2.0 * f(n, dm, n)
                    + 2.0 * f(n, dm, dm)
                    + 2.0 * f(n, dm, m)
                    + 2.0 * f(n, dm, hid))
            + f(hz, dm, a);
        let (nh, d) = (self.n_heads, dm / self.n_heads.max(1));
        let proj = |count: f64| count * f(n, dm, dm);
        let gate = if self.ttt_use_gate { 1.0 } else { 0.0 };
        let per_eval_mixer = blocks
            * match self.mixer {
                MixerKind::None => 0.0,
                // q, k, v, (g), o and η; per head forward, gradient, update, read-out.
                MixerKind::TttLinear => {
                    proj(4.0 + gate) + f(n, dm, nh) + nh as f64 * (2.0 * f(n, d, d) + f(d, n, d))
                }
                MixerKind::TttMlp => {
                    let h4 = 4 * d;
                    proj(4.0 + gate)
                        + f(n, dm, nh)
                        + nh as f64
                            * (2.0 * (f(n, d, h4) + f(n, h4, d))
                                + f(n, d, h4)
                                + f(h4, n, d)
                                + f(d, n, h4))
                }
                // q, k, v, g, o, α/β; per token and head kᵀS, the rank-1 updates, Sᵀq.
                MixerKind::Gdn => {
                    proj(5.0) + 2.0 * f(n, dm, nh) + (n * nh) as f64 * 4.0 * f(1, d, d)
                }
                // q, k, v, o; attention over the cache and the step's own tokens.
                MixerKind::KvAttention => {
                    let keys = context as usize * n + n;
                    proj(4.0) + 2.0 * f(n, dm, keys)
                }
            };
        let k = self.num_inference_steps as f64;
        let state = f(1, s, dm) + f(1, dm, dm);
        StepFlops {
            vl,
            cross_kv,
            head: k * per_eval_head + state,
            mixer: k * per_eval_mixer,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_flops_match_a_hand_count_and_grow_only_for_kv_attention() {
        // `small` ttt_mlp, 35-byte instruction: hand count (m = 192 + 35 VL tokens, n = 21
        // head tokens): VL 838.5M, cross k/v 238.0M, head 4 × 182.1M, TTT-MLP 4 × 4 × 33.1M.
        let c = PolicyConfig::preset("small", MixerKind::TttMlp).unwrap();
        let f = c.step_flops(35, 0);
        assert!((f.total() / 2.334e9 - 1.0).abs() < 0.005, "{f:?}");
        assert!((f.mixer / 529.0e6 - 1.0).abs() < 0.005, "{f:?}");
        let total = |m: MixerKind, ctx: u64| {
            PolicyConfig::preset("small", m)
                .unwrap()
                .step_flops(35, ctx)
                .total()
        };
        assert!(total(MixerKind::None, 0) < total(MixerKind::TttLinear, 0));
        assert!(total(MixerKind::TttLinear, 0) < total(MixerKind::TttMlp, 0));
        for m in [
            MixerKind::TttMlp,
            MixerKind::TttLinear,
            MixerKind::Gdn,
            MixerKind::None,
        ] {
            assert_eq!(total(m, 0), total(m, 8192));
        }
        let kv = |ctx| total(MixerKind::KvAttention, ctx);
        assert!(kv(8192) > kv(1024));
        assert!(((kv(2048) - kv(1024)) - (kv(1024) - kv(0))).abs() < 1.0);
    }

    #[test]
    fn reads_python_json_and_refuses_unknown_fields() {
        // What python's PolicyConfig.preset("small", mixer="gdn").to_json() writes.
        let json = r#"{"name": "small", "d_model": 256, "n_heads": 4, "vl_layers": 2,
            "dit_blocks": 4, "n_registers": 4, "horizon": 16, "num_inference_steps": 4,
            "n_cams": 3, "image_size": 64, "patch_size": 8, "state_dim": 14, "action_dim": 14,
            "max_lang_tokens": 48, "mlp_ratio": 4, "mixer": "gdn", "hist_frames": 0,
            "gate_init": 0.1, "ttt_base_lr": null, "ttt_qk_l2_norm": false,
            "ttt_use_gate": true, "gdn_a_init": [0.01, 0.11], "ln_eps": 1e-06,
            "state_advance": "last"}"#;
        let c: PolicyConfig = serde_json::from_str(json).unwrap();
        assert_eq!(c, PolicyConfig::preset("small", MixerKind::Gdn).unwrap());
        let first = json.replace(r#""state_advance": "last""#, r#""state_advance": "first""#);
        let c: PolicyConfig = serde_json::from_str(&first).unwrap();
        assert_eq!(c.state_advance, StateAdvance::First);
        let e = serde_json::from_str::<PolicyConfig>(&json.replace(r#""last""#, r#""middle""#));
        assert!(e.unwrap_err().to_string().contains("middle"));
        assert!(c.problems().is_empty());
        assert_eq!(c.n_patches(), 64);
        let e = serde_json::from_str::<PolicyConfig>(r#"{"d_model": 64, "rope": true}"#);
        assert!(e.unwrap_err().to_string().contains("rope"));
        let bad = PolicyConfig {
            d_model: 130,
            image_size: 50,
            gdn_a_init: [0.2, 0.1],
            ..PolicyConfig::default()
        };
        let p = bad.problems().join("; ");
        assert!(
            p.contains("n_heads") && p.contains("patch_size") && p.contains("gdn_a_init"),
            "{p}"
        );
    }
}
