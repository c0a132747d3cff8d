"""TTT-MLP temporal mixer (docs/design.md §3.4): the inner model is a two-layer MLP per head,
    g(x) = gelu_tanh(x W1 + b1) W2 + b2,   f(x) = x + LN_h(g(x)),   hidden 4d,
updated once per step exactly as TTT-Linear (ttt_linear.py): the hand gradient
backpropagates ∂ℓ/∂Z2 through W2 and gelu_tanh'(Z1).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import PolicyConfig
from .layers import gelu_tanh, gelu_tanh_grad
from .state import TTTMLPState
from .ttt_linear import TTTBase, as_grad_leaves, autograd_grads, inner_loss, ln_output_grad


def ttt_mlp_hand_grad(W1, b1, W2, b2, k, target, weight, gamma, beta, eps: float) -> tuple:
    """Σ_i weight_i ∇ℓ_i with respect to (W1, b1, W2, b2), by hand.

    # Shapes: W1 [B, nh, d, 4d], b1 [B, nh, 4d], W2 [B, nh, 4d, d], b2 [B, nh, d],
    k/target [B, nh, n, d], weight [B, nh, n], gamma/beta [nh, d] → the four gradients.
    """
    Z1 = k @ W1 + b1[:, :, None, :]
    A = gelu_tanh(Z1)
    Z2 = A @ W2 + b2[:, :, None, :]
    g_Z2 = ln_output_grad(Z2, gamma[None, :, None, :], beta[None, :, None, :], target, eps)
    g_Z2 = g_Z2 * weight[..., None]
    g_Z1 = (g_Z2 @ W2.transpose(-1, -2)) * gelu_tanh_grad(Z1)
    return (k.transpose(-1, -2) @ g_Z1, g_Z1.sum(-2), A.transpose(-1, -2) @ g_Z2, g_Z2.sum(-2))


class TTTMLP(TTTBase):
    """TTT-MLP; state_dict names in docs/model.md ("TTT")."""

    def __init__(self, cfg: PolicyConfig, inner_grad: str = "autograd"):
        super().__init__(cfg, inner_grad)
        nh, d = cfg.n_heads, cfg.head_dim
        self.W1_0 = nn.Parameter(torch.randn(nh, d, 4 * d) * 0.02)
        self.b1_0 = nn.Parameter(torch.zeros(nh, 4 * d))
        self.W2_0 = nn.Parameter(torch.randn(nh, 4 * d, d) * 0.02)
        self.b2_0 = nn.Parameter(torch.zeros(nh, d))

    def initial_state(self, batch_size: int) -> TTTMLPState:
        """The initial fast weights broadcast to the batch, float32, not detached."""
        B = batch_size
        return TTTMLPState(
            self.W1_0.float().expand(B, -1, -1, -1),
            self.b1_0.float().expand(B, -1, -1),
            self.W2_0.float().expand(B, -1, -1, -1),
            self.b2_0.float().expand(B, -1, -1),
        )

    def inner_g(self, state: TTTMLPState, x: torch.Tensor) -> torch.Tensor:
        return (
            gelu_tanh(x @ state.W1 + state.b1[:, :, None, :]) @ state.W2 + state.b2[:, :, None, :]
        )

    def grads(self, state: TTTMLPState, k, target, weight) -> tuple:
        gamma, beta = self.ttt_norm.weight.float(), self.ttt_norm.bias.float()
        if not self.use_autograd():
            return ttt_mlp_hand_grad(
                state.W1, state.b1, state.W2, state.b2, k, target, weight, gamma, beta, self.eps
            )
        leaves = as_grad_leaves([state.W1, state.b1, state.W2, state.b2])
        y = self.inner_ln(self.inner_g(TTTMLPState(*leaves), k))
        return tuple(autograd_grads(inner_loss(y, target, weight), leaves))

    def update(self, state: TTTMLPState, k, target, weight) -> TTTMLPState:
        g = self.grads(state, k, target, weight)
        return TTTMLPState(state.W1 - g[0], state.b1 - g[1], state.W2 - g[2], state.b2 - g[3])

    def readout(self, state: TTTMLPState, q: torch.Tensor) -> torch.Tensor:
        return q + self.inner_ln(self.inner_g(state, q))
