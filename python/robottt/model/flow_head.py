"""Flow-matching action head (docs/design.md §3.3): a DiT over [state, registers, actions] with
a gated temporal branch in every block; mirrors crates/flow-head.

One evaluation at noise level τ, with c = time_mlp(sinus(τ)) and, per block,
    h += SelfAttn(AdaLN_sa(h))
    h += CrossAttn(AdaLN_ca(h), VL tokens)
    h += tanh(α) ⊙ Temporal(temporal_norm(h); state)
    h += FFN(AdaLN_ffn(h)),          AdaLN(h) = LN₀(h)·(1 + scale) + shift,
then v = action_out(AdaLN_final(h)) on the H action tokens.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import PolicyConfig
from .gate import gate_alpha, gated
from .gdn import GatedDeltaNet
from .kv_attention import KVAttention
from .layers import MLP, LayerNorm, MultiHeadAttention, layer_norm, sinusoidal_embedding
from .ttt_linear import TTTLinear
from .ttt_mlp import TTTMLP


def make_mixer(cfg: PolicyConfig, inner_grad: str) -> Optional[nn.Module]:
    """The temporal mixer named by ``cfg.mixer`` (None for ``none``)."""
    if cfg.mixer == "ttt_mlp":
        return TTTMLP(cfg, inner_grad)
    if cfg.mixer == "ttt_linear":
        return TTTLinear(cfg, inner_grad)
    if cfg.mixer == "gdn":
        return GatedDeltaNet(cfg)
    if cfg.mixer == "kv_attention":
        return KVAttention(cfg)
    return None


def modulate(h: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor, eps: float) -> torch.Tensor:
    """AdaLN: LN₀(h)·(1 + scale) + shift, shift/scale [B, D] per evaluation."""
    return layer_norm(h, eps=eps) * (1.0 + scale[:, None, :]) + shift[:, None, :]


class TimeMLP(nn.Module):
    """c = fc2(silu(fc1(sinus(τ))))."""

    def __init__(self, D: int):
        super().__init__()
        self.fc1 = nn.Linear(D, D)
        self.fc2 = nn.Linear(D, D)

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(sinusoidal_embedding(tau, self.fc1.in_features))))


class StateMLP(nn.Module):
    """State token fc2(silu(fc1(q̂)))."""

    def __init__(self, S: int, D: int):
        super().__init__()
        self.fc1 = nn.Linear(S, D)
        self.fc2 = nn.Linear(D, D)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(q)))


class ActionIn(nn.Module):
    """Action tokens fc3(silu(fc2([fc1(x_τ,h); sinus(τ)])))."""

    def __init__(self, A: int, D: int):
        super().__init__()
        self.fc1 = nn.Linear(A, D)
        self.fc2 = nn.Linear(2 * D, D)
        self.fc3 = nn.Linear(D, D)

    def forward(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """# Shapes: x [..., H, A], tau [...] → [..., H, D]."""
        D = self.fc3.out_features
        t = sinusoidal_embedding(tau, D)[..., None, :].expand(*x.shape[:-1], D)
        return self.fc3(F.silu(self.fc2(torch.cat([self.fc1(x), t], -1))))


class DiTBlock(nn.Module):
    """``head.blocks.{i}``."""

    def __init__(self, cfg: PolicyConfig, inner_grad: str):
        super().__init__()
        D = cfg.d_model
        self.eps = cfg.ln_eps
        self.adaln = nn.Linear(D, 6 * D)
        self.self_attn = MultiHeadAttention(D, cfg.n_heads, bias=True)
        self.cross_attn = MultiHeadAttention(D, cfg.n_heads, bias=True)
        self.temporal = make_mixer(cfg, inner_grad)
        if self.temporal is not None:
            self.temporal_norm = LayerNorm(D, cfg.ln_eps)
            self.gate_alpha = gate_alpha(D, cfg.gate_init)
        self.ffn = MLP(D, cfg.mlp_ratio * D, D)

    def initial_state(self, batch_size: int):
        return None if self.temporal is None else self.temporal.initial_state(batch_size)

    def forward(self, h, c_act, cross_kv, key_mask, state):
        """# Shapes: h [B, n, D], c_act = silu(c) [B, D], cross_kv (k, v) [B, nh, m, d],
        key_mask [B, m] → (h [B, n, D], new mixer state)."""
        s_sa, g_sa, s_ca, g_ca, s_ff, g_ff = self.adaln(c_act).chunk(6, dim=-1)
        h = h + self.self_attn(modulate(h, s_sa, g_sa, self.eps))
        h = h + self.cross_attn(modulate(h, s_ca, g_ca, self.eps), kv=cross_kv, key_mask=key_mask)
        if self.temporal is not None:
            out, state = self.temporal(self.temporal_norm(h), state)
            h = h + gated(self.gate_alpha, out)
        return h + self.ffn(modulate(h, s_ff, g_ff, self.eps)), state


class FlowHead(nn.Module):
    """The action head, ``head.*`` in the state_dict."""

    def __init__(self, cfg: PolicyConfig, inner_grad: str = "autograd"):
        super().__init__()
        D, H = cfg.d_model, cfg.horizon
        self.cfg = cfg
        self.time_mlp = TimeMLP(D)
        self.state_mlp = StateMLP(cfg.state_dim, D)
        self.no_state = nn.Parameter(torch.randn(D) * 0.02)
        self.registers = nn.Parameter(torch.randn(cfg.n_registers, D) * 0.02)
        self.action_in = ActionIn(cfg.action_dim, D)
        self.action_pos = nn.Parameter(torch.randn(H, D) * 0.02)
        self.no_action = nn.Parameter(torch.randn(D) * 0.02)
        self.blocks = nn.ModuleList([DiTBlock(cfg, inner_grad) for _ in range(cfg.dit_blocks)])
        self.final_adaln = nn.Linear(D, 2 * D)
        self.action_out = nn.Linear(D, cfg.action_dim)

    def initial_states(self, batch_size: int) -> list:
        return [b.initial_state(batch_size) for b in self.blocks]

    def cross_kv(self, vl_tokens: torch.Tensor) -> list:
        """Per block, the cross-attention keys/values of the VL tokens (once per step)."""
        return [b.cross_attn.project_kv(vl_tokens) for b in self.blocks]

    def embed_time(self, tau: torch.Tensor) -> torch.Tensor:
        """# Shapes: tau [...] → c [..., D]."""
        return self.time_mlp(tau)

    def embed_tokens(
        self,
        state: torch.Tensor,
        x_tau: torch.Tensor,
        tau: torch.Tensor,
        context_only: torch.Tensor,
    ) -> torch.Tensor:
        """The n = 1 + R + H input tokens of an evaluation.

        # Shapes: state [..., S] (normalized), x_tau [..., H, A], tau [...], context_only
        bool [...] → [..., n, D]. On context-only steps the state token is ``no_state`` and
        the action tokens are ``no_action + action_pos``.
        """
        ctx = context_only[..., None]
        s = torch.where(ctx, self.no_state, self.state_mlp(state))[..., None, :]
        a = (
            torch.where(ctx[..., None], self.no_action, self.action_in(x_tau, tau))
            + self.action_pos
        )
        r = self.registers.expand(*s.shape[:-2], *self.registers.shape)
        return torch.cat([s, r, a], -2)

    def evaluate(
        self,
        tokens: torch.Tensor,
        c: torch.Tensor,
        cross_kv: list,
        key_mask: torch.Tensor,
        states: list,
    ) -> tuple:
        """One DiT pass.

        # Shapes: tokens [B, n, D], c [B, D], cross_kv per block, key_mask [B, m],
        states per block → (velocity [B, H, A], new states per block).
        """
        c_act = F.silu(c)
        h = tokens
        new_states = []
        for block, kv, s in zip(self.blocks, cross_kv, states):
            h, s = block(h, c_act, kv, key_mask, s)
            new_states.append(s)
        shift, scale = self.final_adaln(c_act).chunk(2, dim=-1)
        h = modulate(h[:, -self.cfg.horizon :], shift, scale, self.cfg.ln_eps)
        return self.action_out(h), new_states
