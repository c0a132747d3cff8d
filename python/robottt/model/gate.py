"""The tanh gate of the temporal branch (docs/design.md §3.3): h ← h + tanh(α) ⊙ Temporal(LN(h)).

α ∈ R^d_model per block, initialized to ``gate_init`` (0.1 → tanh(α) ≈ 0.1; 0 starts the
branch silent, for fine-tuning a pretrained head).
"""

from __future__ import annotations

import torch
import torch.nn as nn


def gate_alpha(d_model: int, gate_init: float) -> nn.Parameter:
    """The block's ``gate_alpha`` parameter [D], filled with ``gate_init``."""
    return nn.Parameter(torch.full((d_model,), float(gate_init)))


def gated(alpha: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """tanh(α) ⊙ out; out [..., D]."""
    return torch.tanh(alpha) * out
