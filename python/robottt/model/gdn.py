"""Gated DeltaNet temporal mixer (docs/design.md §3.5; Yang et al. 2024, "Gated Delta Networks"),
the tokens of one step applied in order to a per-head matrix S [d, d] (key × value):

    α_i = exp(−exp(A_log) · softplus(a_proj x_i + dt_bias)),   β_i = sigmoid(b_proj x_i)
    S ← α_i (S − β_i k_i (k_iᵀ S)) + β_i k_i v_iᵀ,              o_i = Sᵀ q_i
    out = o_proj(RMSNorm_h(o) ⊙ silu(g_proj(x)))

with q, k L2-normalized per head. The decay init ``gdn_a_init`` is slow by default
(A ~ U(0.01, 0.11)): with Mamba's fast init (A ~ U(1, 16)) a cue held over 32+ steps
was not learned (docs/experiments/early-findings.md). S runs in float32. The step's tokens are
applied in closed form (``gated_delta_chunk``), equal to the token loop up to rounding.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import PolicyConfig
from .layers import RMSNorm, l2norm, merge_heads, split_heads
from .state import GDNState


def gated_delta_sequential(q, k, v, alpha, beta, S):
    """The recurrence token by token, as written above (the reference; O(n) small ops).

    # Shapes: q, k, v [B, nh, n, d], alpha, beta [B, nh, n], S [B, nh, d, d]
    → (o [B, nh, n, d], S after the n tokens).
    """
    outs = []
    for i in range(q.shape[2]):
        ki, vi, qi = k[:, :, i], v[:, :, i], q[:, :, i]
        ai, bi = alpha[:, :, i, None, None], beta[:, :, i, None, None]
        kS = torch.einsum("bhd,bhde->bhe", ki, S)
        S = (
            ai * (S - bi * ki[..., :, None] * kS[..., None, :])
            + bi * ki[..., :, None] * vi[..., None, :]
        )
        outs.append(torch.einsum("bhde,bhd->bhe", S, qi))
    return torch.stack(outs, 2), S


def gated_delta_chunk(q, k, v, alpha, beta, S):
    """The same recurrence over the step's n tokens in closed form (one chunk, WY form).

    With γ_i = Π_{j≤i} α_j and S_i = α_i S_{i−1} + k_i δ_iᵀ,
        δ_i = β_i (v_i − γ_i S_0ᵀ k_i − Σ_{j<i} (γ_i/γ_j)(k_iᵀ k_j) δ_j)
              (a unit-triangular solve),
        o_i = γ_i S_0ᵀ q_i + Σ_{j≤i} (γ_i/γ_j)(q_iᵀ k_j) δ_j,
        S_n = γ_n S_0 + Σ_j (γ_n/γ_j) k_j δ_jᵀ.
    Equal to ``gated_delta_sequential`` up to float rounding (tested). Same shapes.
    """
    n = q.shape[2]
    g = torch.cumsum(torch.log(alpha), -1)  # log γ, [B, nh, n]
    diff = g[..., :, None] - g[..., None, :]  # log(γ_i/γ_j)
    causal = torch.ones(n, n, dtype=torch.bool, device=q.device).tril()
    decay = torch.where(
        causal, torch.exp(torch.where(causal, diff, torch.zeros_like(diff))), torch.zeros_like(diff)
    )
    gamma = torch.exp(g)[..., None]
    L = (beta[..., None] * decay * (k @ k.transpose(-1, -2))).tril(-1)
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    rhs = beta[..., None] * (v - gamma * (k @ S))
    delta = torch.linalg.solve_triangular(eye + L, rhs, upper=False, unitriangular=True)
    o = gamma * (q @ S) + (decay * (q @ k.transpose(-1, -2))) @ delta
    last = torch.exp(g[..., -1:, None] - g[..., None])  # γ_n/γ_j, [B, nh, n, 1]
    S_new = torch.exp(g[..., -1])[..., None, None] * S + k.transpose(-1, -2) @ (last * delta)
    return o, S_new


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
            alpha = torch.exp(
                -torch.exp(self.A_log.float()) * F.softplus(a.float() + self.dt_bias.float())
            )
            beta = torch.sigmoid(b.float())  # alpha, beta: [B, n, nh]
            o, S = gated_delta_chunk(q, k, v, alpha.transpose(1, 2), beta.transpose(1, 2), state.S)
        o = merge_heads(self.o_norm(o).to(x.dtype))
        return self.o_proj(o * F.silu(self.g_proj(x))), GDNState(S)
