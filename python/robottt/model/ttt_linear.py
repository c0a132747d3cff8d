"""TTT-Linear temporal mixer (docs/design.md §3.4; Sun et al. 2024, "Learning to (Learn at Test
Time): RNNs with Expressive Hidden States"), one mini-batch = the n tokens of one step.

Per head h, with x_K, x_V, x_Q the head's columns of the projections:
    f(x; W, b) = x + LN_h(x W + b)
    ℓ_i = ½‖LN_h(x_K,i W + b) − (x_V,i − x_K,i)‖²
    W' = W − (1/n) Σ_i η_i ∇_W ℓ_i,   η_i = base_lr · sigmoid(lr_proj(x_i))_h / d
    z_i = f(x_Q,i; W')
    out = o_proj(post_norm(z) ⊙ silu(g_proj(x)))

The gradient of ℓ is taken by autograd with ``create_graph=True`` (so W0 and the
projections are meta-learned through gradients of gradients) or by the hand formula of
docs/design.md §3.4 (``ttt_linear_hand_grad``), which the Rust engine implements and which the
tests check against autograd. Without grad mode (inference) the hand formula is used.
The inner computation runs in float32, also under bf16 autocast.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import PolicyConfig
from .layers import LayerNorm, l2norm, layer_norm, merge_heads, split_heads
from .state import TTTLinearState

INNER_GRADS = ("autograd", "hand")


def ln_output_grad(
    Z: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, target: torch.Tensor, eps: float
) -> torch.Tensor:
    """∂ℓ/∂Z for ℓ = ½‖γ⊙LN₀(Z) + β − target‖², LN over the last axis (docs/design.md §3.4).

    # Shapes: Z, target [..., d]; gamma, beta broadcastable → [..., d].
    """
    d = Z.shape[-1]
    mu = Z.mean(-1, keepdim=True)
    sigma = torch.sqrt((Z - mu).pow(2).mean(-1, keepdim=True) + eps)
    xhat = (Z - mu) / sigma
    g_xhat = (gamma * xhat + beta - target) * gamma
    return (
        d * g_xhat - g_xhat.sum(-1, keepdim=True) - xhat * (g_xhat * xhat).sum(-1, keepdim=True)
    ) / (d * sigma)


def ttt_linear_hand_grad(
    W: torch.Tensor,
    b: torch.Tensor,
    k: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    gamma: torch.Tensor,
    beta: torch.Tensor,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Σ_i weight_i ∇ℓ_i with respect to (W, b), by the hand formula.

    # Shapes: W [B, nh, d, d], b [B, nh, d], k/target [B, nh, n, d], weight [B, nh, n],
    gamma/beta [nh, d] → (∇W [B, nh, d, d], ∇b [B, nh, d]).
    """
    Z = k @ W + b[:, :, None, :]
    g_Z = ln_output_grad(Z, gamma[None, :, None, :], beta[None, :, None, :], target, eps)
    g_Z = g_Z * weight[..., None]
    return k.transpose(-1, -2) @ g_Z, g_Z.sum(-2)


def inner_loss(y: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Σ_i weight_i · ½‖y_i − target_i‖², summed over batch and heads (their gradients are
    independent)."""
    return (0.5 * (y - target).pow(2).sum(-1) * weight).sum()


def autograd_grads(loss: torch.Tensor, params: list) -> list:
    """Gradients of the inner loss, keeping the graph (gradients of gradients reach W0)."""
    return list(torch.autograd.grad(loss, params, create_graph=True))


def as_grad_leaves(tensors: list) -> list:
    """Tensors that autograd can differentiate: a detached state becomes a fresh leaf."""
    return [t if t.requires_grad else t.detach().requires_grad_(True) for t in tensors]


class TTTBase(nn.Module):
    """Projections, inner learning rate and output shared by TTT-Linear and TTT-MLP."""

    def __init__(self, cfg: PolicyConfig, inner_grad: str = "autograd"):
        super().__init__()
        if inner_grad not in INNER_GRADS:
            raise ValueError(f"inner_grad must be one of {INNER_GRADS}, got {inner_grad!r}")
        D, nh = cfg.d_model, cfg.n_heads
        self.n_heads, self.head_dim = nh, cfg.head_dim
        self.base_lr = cfg.base_lr
        self.qk_l2_norm = cfg.ttt_qk_l2_norm
        self.eps = cfg.ln_eps
        self.inner_grad = inner_grad
        self.q_proj = nn.Linear(D, D, bias=False)
        self.k_proj = nn.Linear(D, D, bias=False)
        self.v_proj = nn.Linear(D, D, bias=False)
        self.lr_proj = nn.Linear(D, nh)
        nn.init.normal_(self.lr_proj.weight, std=0.02)
        nn.init.zeros_(self.lr_proj.bias)
        self.ttt_norm = nn.Module()
        self.ttt_norm.weight = nn.Parameter(torch.ones(nh, cfg.head_dim))
        self.ttt_norm.bias = nn.Parameter(torch.zeros(nh, cfg.head_dim))
        self.post_norm = LayerNorm(D, cfg.ln_eps)
        self.g_proj = nn.Linear(D, D, bias=False) if cfg.ttt_use_gate else None
        self.o_proj = nn.Linear(D, D, bias=False)

    def inner_ln(self, Z: torch.Tensor) -> torch.Tensor:
        """LN_h over [B, nh, n, d] with the per-head ttt_norm."""
        return layer_norm(
            Z,
            self.ttt_norm.weight[None, :, None, :].float(),
            self.ttt_norm.bias[None, :, None, :].float(),
            self.eps,
        )

    def use_autograd(self) -> bool:
        return self.inner_grad == "autograd" and torch.is_grad_enabled()

    # Subclasses: update(state, k, target, weight) -> new state; readout(state, q) -> [B, nh, n, d].

    def forward(self, x: torch.Tensor, state):
        """One evaluation: update the fast weights with the step's tokens, read out with W'.

        # Shapes: x [B, n, D] → (out [B, n, D], new state).
        """
        n = x.shape[1]
        q = split_heads(self.q_proj(x), self.n_heads)
        k = split_heads(self.k_proj(x), self.n_heads)
        v = split_heads(self.v_proj(x), self.n_heads)
        lr = self.lr_proj(x)
        with torch.autocast(device_type=x.device.type, enabled=False):
            q, k, v, lr = q.float(), k.float(), v.float(), lr.float()
            if self.qk_l2_norm:
                q, k = l2norm(q, self.eps), l2norm(k, self.eps)
            eta = self.base_lr * torch.sigmoid(lr) / self.head_dim  # [B, n, nh]
            weight = eta.transpose(1, 2) / n  # [B, nh, n]
            new_state = self.update(state, k, v - k, weight)
            z = merge_heads(self.readout(new_state, q))
        out = self.post_norm(z.to(x.dtype))
        if self.g_proj is not None:
            out = out * F.silu(self.g_proj(x))
        return self.o_proj(out), new_state


class TTTLinear(TTTBase):
    """TTT-Linear; state_dict names in docs/model.md ("TTT")."""

    def __init__(self, cfg: PolicyConfig, inner_grad: str = "autograd"):
        super().__init__(cfg, inner_grad)
        d = cfg.head_dim
        self.W0 = nn.Parameter(torch.randn(cfg.n_heads, d, d) * 0.02)
        self.b0 = nn.Parameter(torch.zeros(cfg.n_heads, d))

    def initial_state(self, batch_size: int) -> TTTLinearState:
        """W0, b0 broadcast to the batch, float32, not detached (W0 gets gradients)."""
        return TTTLinearState(
            self.W0.float().expand(batch_size, -1, -1, -1),
            self.b0.float().expand(batch_size, -1, -1),
        )

    def grads(self, state: TTTLinearState, k, target, weight) -> tuple:
        """Σ_i weight_i ∇ℓ_i for (W, b), by autograd or by hand."""
        gamma, beta = self.ttt_norm.weight.float(), self.ttt_norm.bias.float()
        if not self.use_autograd():
            return ttt_linear_hand_grad(state.W, state.b, k, target, weight, gamma, beta, self.eps)
        W, b = as_grad_leaves([state.W, state.b])
        y = self.inner_ln(k @ W + b[:, :, None, :])
        return tuple(autograd_grads(inner_loss(y, target, weight), [W, b]))

    def update(self, state: TTTLinearState, k, target, weight) -> TTTLinearState:
        gW, gb = self.grads(state, k, target, weight)
        return TTTLinearState(state.W - gW, state.b - gb)

    def readout(self, state: TTTLinearState, q: torch.Tensor) -> torch.Tensor:
        return q + self.inner_ln(q @ state.W + state.b[:, :, None, :])
