"""KV-attention temporal mixer (docs/design.md §3.5), the growing-cost baseline: the step's n
tokens attend (no mask inside the step, no positional encoding) to the cached keys and
values of all earlier steps since the last reset and to their own. The state after an
evaluation is the cache with this evaluation's keys/values appended, so taking the
last evaluation's state appends once per step.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .config import PolicyConfig
from .layers import attention, merge_heads, split_heads
from .state import KVState


class KVAttention(nn.Module):
    """KV attention; state_dict names in docs/model.md ("KV attention")."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        D = cfg.d_model
        self.n_heads, self.head_dim = cfg.n_heads, cfg.head_dim
        self.q_proj = nn.Linear(D, D, bias=False)
        self.k_proj = nn.Linear(D, D, bias=False)
        self.v_proj = nn.Linear(D, D, bias=False)
        self.o_proj = nn.Linear(D, D, bias=False)

    def initial_state(self, batch_size: int) -> KVState:
        dev = self.q_proj.weight.device
        empty = torch.zeros(batch_size, self.n_heads, 0, self.head_dim, device=dev)
        return KVState(
            empty, empty.clone(), torch.zeros(batch_size, 0, dtype=torch.bool, device=dev)
        )

    def forward(self, x: torch.Tensor, state: KVState):
        """# Shapes: x [B, n, D] → (out [B, n, D], cache with this evaluation's n entries
        appended)."""
        q = split_heads(self.q_proj(x), self.n_heads)
        k = split_heads(self.k_proj(x), self.n_heads).float()
        v = split_heads(self.v_proj(x), self.n_heads).float()
        new_state = state.append(k, v)
        o = attention(q.float(), new_state.k, new_state.v, new_state.mask)
        return self.o_proj(merge_heads(o).to(x.dtype)), new_state
