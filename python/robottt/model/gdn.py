"""Gated DeltaNet temporal mixer (DESIGN §3.5; Yang et al. 2024, "Gated Delta Networks"),
the tokens of one step applied in order to a per-head matrix S [d, d] (key × value):

    α_i = exp(−exp(A_log) · softplus(a_proj x_i + dt_bias)),   β_i = sigmoid(b_proj x_i)
    S ← α_i (S − β_i k_i (k_iᵀ S)) + β_i k_i v_iᵀ,              o_i = Sᵀ q_i
    out = o_proj(RMSNorm_h(o) ⊙ silu(g_proj(x)))

with q, k L2-normalized per head. The decay init ``gdn_a_init`` is slow by default
(A ~ U(0.01, 0.11)); see FACTS.md for why. S runs in float32.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import PolicyConfig
from .layers import RMSNorm, l2norm, merge_heads, split_heads
from .state import GDNState


class GatedDeltaNet(nn.Module):
    """GDN; state_dict names in docs/model.md ("GDN")."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        D, nh = cfg.d_model, cfg.n_heads
        self.n_heads, self.head_dim, self.eps = nh, cfg.head_dim, cfg.ln_eps
        self.q_proj = nn.Linear(D, D, bias=False)
        self.k_proj = nn.Linear(D, D, bias=False)
        self.v_proj = nn.Linear(D, D, bias=False)
        self.a_proj = nn.Linear(D, nh, bias=False)
        self.b_proj = nn.Linear(D, nh, bias=False)
        lo, hi = cfg.gdn_a_init
        self.A_log = nn.Parameter(torch.log(torch.empty(nh).uniform_(lo, hi)))
        # dt = softplus(dt_bias) log-uniform in [0.01, 0.1] at init.
        dt = torch.exp(torch.empty(nh).uniform_(math.log(0.01), math.log(0.1)))
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))
        self.g_proj = nn.Linear(D, D, bias=False)
        self.o_norm = RMSNorm(cfg.head_dim, cfg.ln_eps)
        self.o_proj = nn.Linear(D, D, bias=False)

    def initial_state(self, batch_size: int) -> GDNState:
        d = self.head_dim
        return GDNState(torch.zeros(batch_size, self.n_heads, d, d, device=self.A_log.device))

    def forward(self, x: torch.Tensor, state: GDNState):
        """# Shapes: x [B, n, D] → (out [B, n, D], state after the n tokens)."""
        q = split_heads(self.q_proj(x), self.n_heads)
        k = split_heads(self.k_proj(x), self.n_heads)
        v = split_heads(self.v_proj(x), self.n_heads)
        a, b = self.a_proj(x), self.b_proj(x)
        with torch.autocast(device_type=x.device.type, enabled=False):
            q, k, v = l2norm(q.float(), self.eps), l2norm(k.float(), self.eps), v.float()
            alpha = torch.exp(-torch.exp(self.A_log.float()) * F.softplus(a.float() + self.dt_bias.float()))
            beta = torch.sigmoid(b.float())  # alpha, beta: [B, n, nh]
            S = state.S
            outs = []
            for i in range(x.shape[1]):
                ki, vi, qi = k[:, :, i], v[:, :, i], q[:, :, i]  # [B, nh, d]
                ai = alpha[:, i, :, None, None]
                bi = beta[:, i, :, None, None]
                kS = torch.einsum("bhd,bhde->bhe", ki, S)
                S = ai * (S - bi * ki[..., :, None] * kS[..., None, :]) + bi * ki[..., :, None] * vi[..., None, :]
                outs.append(torch.einsum("bhde,bhd->bhe", S, qi))
            o = torch.stack(outs, 2)  # [B, nh, n, d]
        o = merge_heads(self.o_norm(o).to(x.dtype))
        return self.o_proj(o * F.silu(self.g_proj(x))), GDNState(S)
