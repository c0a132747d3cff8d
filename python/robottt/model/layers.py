"""Shared layers: norms, activations, multi-head attention (docs/model.md, "Conventions")."""

from __future__ import annotations

import math
from typing import Optional

import torch
import torch.nn as nn


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """0.5·x·(1 + tanh(√(2/π)(x + 0.044715x³))).

    torch's fused kernel of this formula (with double backward for the TTT inner
    gradient): the seven elementwise ops written out cost ~5× the time on the CPU.
    """
    return torch.nn.functional.gelu(x, approximate="tanh")


def gelu_tanh_grad(x: torch.Tensor) -> torch.Tensor:
    """d gelu_tanh(x) / dx (used by the TTT-MLP hand gradient)."""
    c = math.sqrt(2.0 / math.pi)
    inner = c * (x + 0.044715 * x**3)
    t = torch.tanh(inner)
    return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3 * 0.044715 * x * x)


def layer_norm(
    x: torch.Tensor,
    weight: Optional[torch.Tensor] = None,
    bias: Optional[torch.Tensor] = None,
    eps: float = 1e-6,
) -> torch.Tensor:
    """LayerNorm over the last axis, biased variance; weight/bias broadcast against x."""
    mu = x.mean(-1, keepdim=True)
    var = (x - mu).pow(2).mean(-1, keepdim=True)
    y = (x - mu) / torch.sqrt(var + eps)
    if weight is not None:
        y = y * weight
    if bias is not None:
        y = y + bias
    return y


def rms_norm(x: torch.Tensor, weight: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """x / sqrt(mean(x²) + ε) · weight."""
    return x / torch.sqrt(x.pow(2).mean(-1, keepdim=True) + eps) * weight


def l2norm(x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """x / sqrt(Σx² + ε) over the last axis."""
    return x / torch.sqrt(x.pow(2).sum(-1, keepdim=True) + eps)


def split_heads(x: torch.Tensor, n_heads: int) -> torch.Tensor:
    """[..., n, D] → [..., nh, n, d]; head h owns columns h·d .. (h+1)·d."""
    *lead, n, dm = x.shape
    return x.reshape(*lead, n, n_heads, dm // n_heads).transpose(-3, -2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[..., nh, n, d] → [..., n, nh·d]."""
    *lead, nh, n, d = x.shape
    return x.transpose(-3, -2).reshape(*lead, n, nh * d)


def attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: Optional[torch.Tensor] = None
) -> torch.Tensor:
    """Scaled dot-product attention, scale 1/√d, softmax over keys.

    # Shapes: q [B, nh, n, d], k/v [B, nh, m, d], key_mask bool [B, m] (True = attend)
    → [B, nh, n, d].
    """
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if key_mask is not None:
        scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    return torch.softmax(scores, dim=-1) @ v


class LayerNorm(nn.Module):
    """LayerNorm with affine weight/bias (state_dict: ``weight``, ``bias``)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return layer_norm(x, self.weight, self.bias, self.eps)


class RMSNorm(nn.Module):
    """RMSNorm with a ``weight`` (no bias)."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return rms_norm(x, self.weight, self.eps)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with ``q_proj, k_proj, v_proj, o_proj`` (biases optional).

    ``project_kv`` lets a caller compute keys/values once and reuse them (the
    cross-attention over VL tokens is reused by every denoising evaluation of a step).
    """

    def __init__(self, d_model: int, n_heads: int, bias: bool = True):
        super().__init__()
        self.n_heads = n_heads
        self.q_proj = nn.Linear(d_model, d_model, bias=bias)
        self.k_proj = nn.Linear(d_model, d_model, bias=bias)
        self.v_proj = nn.Linear(d_model, d_model, bias=bias)
        self.o_proj = nn.Linear(d_model, d_model, bias=bias)

    def project_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """# Shapes: ctx [B, m, D] → (k, v) each [B, nh, m, d]."""
        return split_heads(self.k_proj(ctx), self.n_heads), split_heads(
            self.v_proj(ctx), self.n_heads
        )

    def forward(
        self,
        x: torch.Tensor,
        ctx: Optional[torch.Tensor] = None,
        key_mask: Optional[torch.Tensor] = None,
        kv: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
    ) -> torch.Tensor:
        """# Shapes: x [B, n, D], ctx [B, m, D] (default x) or precomputed kv → [B, n, D]."""
        if kv is None:
            kv = self.project_kv(x if ctx is None else ctx)
        q = split_heads(self.q_proj(x), self.n_heads)
        return self.o_proj(merge_heads(attention(q, kv[0], kv[1], key_mask)))


class MLP(nn.Module):
    """``fc2(gelu_tanh(fc1(x)))``."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(gelu_tanh(self.fc1(x)))


def sinusoidal_embedding(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of τ ∈ [0, 1]: [cos(1000·τ·f), sin(1000·τ·f)], f_j = 10000^(−j/half).

    # Shapes: tau [...] → [..., dim].
    """
    half = dim // 2
    j = torch.arange(half, device=tau.device, dtype=torch.float32)
    f = torch.exp(-math.log(10000.0) * j / half)
    arg = 1000.0 * tau.float()[..., None] * f
    return torch.cat([torch.cos(arg), torch.sin(arg)], dim=-1)
