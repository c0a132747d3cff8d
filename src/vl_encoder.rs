//! The vision-language encoder `vl.*` (docs/design.md §3.2, docs/model.md "Vision-language
//! encoder"): pixels `u8/127.5 − 1` cut into P×P patches (row-major per camera, each
//! flattened in (row, column, channel) order) and embedded linearly, plus camera, patch
//! and history position embeddings; the instruction's UTF-8 bytes embedded with learned
//! token and position embeddings; `vl_layers` pre-norm transformer layers over
//! `[language; frame t; frame t−1; …]`, then `norm_out`.

use ttt_core::kernels::gelu_tanh_inplace;
use ttt_core::{Attention, AttentionScratch, LayerNorm, Linear, Matrix, Weights};

use crate::config::PolicyConfig;
use crate::error::Result;

/// Vocabulary of the byte tokens: 256 bytes + pad (pad never occurs at inference).
pub const LANG_VOCAB: usize = 257;

/// One pre-norm layer: `x += attn(norm1(x)); x += fc2(gelu_tanh(fc1(norm2(x))))`.
#[derive(Debug, Clone)]
struct VlLayer {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl VlLayer {
    fn load(cfg: &PolicyConfig, w: &Weights) -> Result<Self> {
        let dm = cfg.d_model;
        Ok(Self {
            norm1: LayerNorm::load(&w.pp("norm1"), dm, cfg.ln_eps)?,
            attn: Attention::load(&w.pp("attn"), dm, dm, cfg.n_heads, true)?,
            norm2: LayerNorm::load(&w.pp("norm2"), dm, cfg.ln_eps)?,
            fc1: Linear::load(&w.pp("mlp.fc1"), dm, cfg.mlp_ratio * dm, true)?,
            fc2: Linear::load(&w.pp("mlp.fc2"), cfg.mlp_ratio * dm, dm, true)?,
        })
    }

    /// # Shapes: x [m, D] → x [m, D]
    fn forward(&self, x: &mut Matrix, s: &mut VlScratch) -> Result<()> {
        s.a.clone_from(x);
        self.norm1.forward_inplace(&mut s.a)?;
        self.attn.forward_self_into(&s.a, &mut s.out, &mut s.attn)?;
        add(x, &s.out);
        s.a.clone_from(x);
        self.norm2.forward_inplace(&mut s.a)?;
        self.fc1.forward_into(&s.a, &mut s.hidden)?;
        gelu_tanh_inplace(s.hidden.data_mut());
        self.fc2.forward_into(&s.hidden, &mut s.out)?;
        add(x, &s.out);
        Ok(())
    }
}

fn add(x: &mut Matrix, y: &Matrix) {
    for (a, b) in x.data_mut().iter_mut().zip(y.data()) {
        *a += b;
    }
}

/// Reusable buffers of [`VlEncoder::forward`].
#[derive(Debug, Clone, Default)]
pub struct VlScratch {
    patches: Matrix,
    emb: Matrix,
    a: Matrix,
    hidden: Matrix,
    out: Matrix,
    attn: AttentionScratch,
}

/// The VL encoder.
#[derive(Debug, Clone)]
pub struct VlEncoder {
    d_model: usize,
    n_cams: usize,
    image_size: usize,
    patch: usize,
    n_patches: usize,
    max_lang: usize,
    patch_embed: Linear,
    cam_pos: Matrix,
    patch_pos: Matrix,
    hist_pos: Option<Matrix>,
    lang_embed: Matrix,
    lang_pos: Matrix,
    layers: Vec<VlLayer>,
    norm_out: LayerNorm,
}

impl VlEncoder {
    /// Every tensor the encoder loads, `(name under vl., shape)`.
    pub fn tensor_specs(cfg: &PolicyConfig) -> Vec<(String, Vec<usize>)> {
        let (dm, p) = (cfg.d_model, cfg.patch_size);
        let hid = cfg.mlp_ratio * dm;
        let mut v: Vec<(String, Vec<usize>)> = vec![
            ("patch_embed.weight".into(), vec![dm, 3 * p * p]),
            ("patch_embed.bias".into(), vec![dm]),
            ("cam_pos".into(), vec![cfg.n_cams, dm]),
            ("patch_pos".into(), vec![cfg.n_patches(), dm]),
        ];
        if cfg.hist_frames > 0 {
            v.push(("hist_pos".into(), vec![cfg.hist_frames + 1, dm]));
        }
        v.push(("lang_embed.weight".into(), vec![LANG_VOCAB, dm]));
        v.push(("lang_pos".into(), vec![cfg.max_lang_tokens, dm]));
        for i in 0..cfg.vl_layers {
            let l = format!("layers.{i}");
            for (name, shape) in [
                ("norm1.weight", vec![dm]),
                ("norm1.bias", vec![dm]),
                ("attn.q_proj.weight", vec![dm, dm]),
                ("attn.q_proj.bias", vec![dm]),
                ("attn.k_proj.weight", vec![dm, dm]),
                ("attn.k_proj.bias", vec![dm]),
                ("attn.v_proj.weight", vec![dm, dm]),
                ("attn.v_proj.bias", vec![dm]),
                ("attn.o_proj.weight", vec![dm, dm]),
                ("attn.o_proj.bias", vec![dm]),
                ("norm2.weight", vec![dm]),
                ("norm2.bias", vec![dm]),
                ("mlp.fc1.weight", vec![hid, dm]),
                ("mlp.fc1.bias", vec![hid]),
                ("mlp.fc2.weight", vec![dm, hid]),
                ("mlp.fc2.bias", vec![dm]),
            ] {
                v.push((format!("{l}.{name}"), shape));
            }
        }
        v.push(("norm_out.weight".into(), vec![dm]));
        v.push(("norm_out.bias".into(), vec![dm]));
        v
    }

    /// Loads every `vl.*` tensor under `w` (the `vl` prefix).
    pub fn load(cfg: &PolicyConfig, w: &Weights) -> Result<Self> {
        let (dm, p) = (cfg.d_model, cfg.patch_size);
        Ok(Self {
            d_model: dm,
            n_cams: cfg.n_cams,
            image_size: cfg.image_size,
            patch: p,
            n_patches: cfg.n_patches(),
            max_lang: cfg.max_lang_tokens,
            patch_embed: Linear::load(&w.pp("patch_embed"), 3 * p * p, dm, true)?,
            cam_pos: w.matrix("cam_pos", cfg.n_cams, dm),
            patch_pos: w.matrix("patch_pos", cfg.n_patches(), dm),
            hist_pos: (cfg.hist_frames > 0).then(|| w.matrix("hist_pos", cfg.hist_frames + 1, dm)),
            lang_embed: w.matrix("lang_embed.weight", LANG_VOCAB, dm),
            lang_pos: w.matrix("lang_pos", cfg.max_lang_tokens, dm),
            layers: (0..cfg.vl_layers)
                .map(|i| VlLayer::load(cfg, &w.pp(format!("layers.{i}"))))
                .collect::<Result<Vec<_>>>()?,
            norm_out: LayerNorm::load(&w.pp("norm_out"), dm, cfg.ln_eps)?,
        })
    }

    /// Writes the patches of `frames` (frame j = j steps back) as rows of `s.patches`.
    fn patchify(&self, frames: &[&[u8]], s: &mut VlScratch) {
        let (p, side, c) = (self.patch, self.image_size, self.n_cams);
        let per_side = side / p;
        let rows = frames.len() * c * self.n_patches;
        s.patches.reset_zeros(rows, 3 * p * p);
        let cam_len = side * side * 3;
        let mut r = 0;
        for frame in frames {
            for cam in 0..c {
                let img = &frame[cam * cam_len..(cam + 1) * cam_len];
                for pr in 0..per_side {
                    for pc in 0..per_side {
                        let dst = s.patches.row_mut(r);
                        for y in 0..p {
                            let src = ((pr * p + y) * side + pc * p) * 3;
                            for (o, &v) in dst[y * p * 3..(y + 1) * p * 3]
                                .iter_mut()
                                .zip(&img[src..src + p * 3])
                            {
                                *o = v as f32 / 127.5 - 1.0;
                            }
                        }
                        r += 1;
                    }
                }
            }
        }
    }

    /// Encodes the frames (each `n_cams · image_size² · 3` bytes, frame j the one j steps
    /// back; `hist_frames + 1` of them) and the instruction bytes (truncated to
    /// `max_lang_tokens`). Frame sizes are checked by the policy.
    ///
    /// # Shapes: frames F × [n_cams, Hi, Wi, 3] u8, lang [L] bytes → [L + F·n_cams·Np, D]
    pub fn forward(&self, frames: &[&[u8]], lang: &[u8], s: &mut VlScratch) -> Result<Matrix> {
        let mut x = Matrix::default();
        self.forward_into(frames, lang, &mut x, s)?;
        Ok(x)
    }

    /// [`VlEncoder::forward`] into `x`, reusing its buffer and `s`'s.
    pub fn forward_into(
        &self,
        frames: &[&[u8]],
        lang: &[u8],
        x: &mut Matrix,
        s: &mut VlScratch,
    ) -> Result<()> {
        let lang = &lang[..lang.len().min(self.max_lang)];
        self.patchify(frames, s);
        self.patch_embed.forward_into(&s.patches, &mut s.emb)?;
        let (dm, l) = (self.d_model, lang.len());
        if x.shape() != [l + s.emb.rows(), dm] {
            x.reset_zeros(l + s.emb.rows(), dm);
        }
        for (i, &b) in lang.iter().enumerate() {
            let row = x.row_mut(i);
            for ((o, e), p) in row
                .iter_mut()
                .zip(self.lang_embed.row(b as usize))
                .zip(self.lang_pos.row(i))
            {
                *o = e + p;
            }
        }
        let mut r = 0;
        for j in 0..frames.len() {
            for cam in 0..self.n_cams {
                for p in 0..self.n_patches {
                    let row = x.row_mut(l + r);
                    let emb = s.emb.row(r);
                    let (cp, pp) = (self.cam_pos.row(cam), self.patch_pos.row(p));
                    for k in 0..dm {
                        row[k] = emb[k] + cp[k] + pp[k];
                    }
                    if let Some(h) = &self.hist_pos {
                        for (o, v) in row.iter_mut().zip(h.row(j)) {
                            *o += v;
                        }
                    }
                    r += 1;
                }
            }
        }
        for layer in &self.layers {
            layer.forward(x, s)?;
        }
        self.norm_out.forward_inplace(x)?;
        Ok(())
    }
}
