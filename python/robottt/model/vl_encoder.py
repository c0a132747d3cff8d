"""Vision-language encoder (docs/design.md §3.2, docs/model.md "Vision-language encoder").

Pixels x = u8/127.5 − 1 cut into P×P patches (row-major per camera, each flattened in
(row, column, channel) order), a linear patch embedding plus camera, patch and history
position embeddings; the instruction as UTF-8 bytes (pad 256) with learned embeddings;
``vl_layers`` pre-norm transformer layers over [language; frame t; frame t−1; …].
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .config import PolicyConfig
from .layers import MLP, LayerNorm, MultiHeadAttention

PAD_TOKEN = 256


def tokenize(instruction: str, max_len: int) -> list:
    """UTF-8 bytes of ``instruction``, at most ``max_len`` (longer ones are truncated)."""
    if not isinstance(instruction, str):
        raise ValueError(f"instruction must be a str, got {type(instruction).__name__}")
    return list(instruction.encode("utf-8")[:max_len])


def tokenize_batch(instructions: Sequence[str], max_len: int) -> torch.Tensor:
    """int64 [B, L] of right-padded byte tokens (pad 256), L the longest (at most max_len)."""
    toks = [tokenize(s, max_len) for s in instructions]
    L = max((len(t) for t in toks), default=0)
    out = torch.full((len(toks), L), PAD_TOKEN, dtype=torch.long)
    for i, t in enumerate(toks):
        out[i, : len(t)] = torch.tensor(t, dtype=torch.long)
    return out


def patchify(frames: torch.Tensor, patch: int) -> torch.Tensor:
    """uint8 [..., Hi, Wi, 3] → float [..., (Hi/P)·(Wi/P), 3P²] in [−1, 1]."""
    *lead, Hi, Wi, C = frames.shape
    x = frames.float() / 127.5 - 1.0
    x = x.reshape(*lead, Hi // patch, patch, Wi // patch, patch, C)
    x = x.transpose(-4, -3)  # [..., Hi/P, Wi/P, P, P, C]
    return x.reshape(*lead, (Hi // patch) * (Wi // patch), patch * patch * C)


class VLLayer(nn.Module):
    """Pre-norm transformer layer: x += attn(norm1(x)); x += mlp(norm2(x))."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        D = cfg.d_model
        self.norm1 = LayerNorm(D, cfg.ln_eps)
        self.attn = MultiHeadAttention(D, cfg.n_heads, bias=True)
        self.norm2 = LayerNorm(D, cfg.ln_eps)
        self.mlp = MLP(D, cfg.mlp_ratio * D, D)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), key_mask=key_mask)
        return x + self.mlp(self.norm2(x))


class VLEncoder(nn.Module):
    """The VL encoder, ``vl.*`` in the state_dict."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        D, P = cfg.d_model, cfg.patch_size
        self.cfg = cfg
        self.patch_embed = nn.Linear(3 * P * P, D)
        self.cam_pos = nn.Parameter(torch.randn(cfg.n_cams, D) * 0.02)
        self.patch_pos = nn.Parameter(torch.randn(cfg.n_patches, D) * 0.02)
        self.hist_pos = (
            nn.Parameter(torch.randn(cfg.hist_frames + 1, D) * 0.02)
            if cfg.hist_frames > 0
            else None
        )
        self.lang_embed = nn.Embedding(PAD_TOKEN + 1, D)
        nn.init.normal_(self.lang_embed.weight, std=0.02)
        self.lang_pos = nn.Parameter(torch.randn(cfg.max_lang_tokens, D) * 0.02)
        self.layers = nn.ModuleList([VLLayer(cfg) for _ in range(cfg.vl_layers)])
        self.norm_out = LayerNorm(D, cfg.ln_eps)

    def forward(self, frames: torch.Tensor, lang_tokens: torch.Tensor):
        """Encode frames and instruction into VL tokens.

        # Shapes: frames uint8 [N, F, n_cams, Hi, Wi, 3] (F = hist_frames + 1, index 0 the
        current frame), lang_tokens int64 [N, L] (L ≤ max_lang_tokens, pad 256 on the right)
        → (tokens [N, L + F·n_cams·n_patches, D], key_mask bool [N, L + F·n_cams·n_patches]).
        """
        N, F = frames.shape[:2]
        L = lang_tokens.shape[1]
        p = self.patch_embed(patchify(frames, self.cfg.patch_size))  # [N, F, C, Np, D]
        p = p + self.cam_pos[None, None, :, None, :] + self.patch_pos[None, None, None, :, :]
        if self.hist_pos is not None:
            p = p + self.hist_pos[None, :F, None, None, :]
        p = p.reshape(N, -1, p.shape[-1])
        lang = self.lang_embed(lang_tokens) + self.lang_pos[None, :L]
        x = torch.cat([lang, p], 1)
        key_mask = torch.cat(
            [
                lang_tokens != PAD_TOKEN,
                torch.ones(N, p.shape[1], dtype=torch.bool, device=x.device),
            ],
            1,
        )
        for layer in self.layers:
            x = layer(x, key_mask)
        return self.norm_out(x), key_mask
