"""The temporal state of a policy: fast weights, GDN matrices, KV caches, image history.

Mirrors crates/ttt-core/src/state.rs. Every tensor is batched (first axis B) and float32
(the image history uint8). States are values: a mixer evaluation returns a new state and
never mutates its input, so the K denoising evaluations of a step can all start from
the same W_t (docs/design.md §3.4).

Export (docs/model.md, "Temporal state"): ``PolicyState.to_flat_dict(index)`` gives the
state of one sequence as ``{name: tensor}``, e.g. ``head.blocks.0.temporal.W1``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Optional

import torch


def _where(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-sequence select: a[i] where mask[i] else b[i]."""
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


@dataclass
class FastWeights:
    """Base of the per-block states whose tensors are all [B, ...] of fixed shape."""

    def tensors(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def detach(self):
        return replace(self, **{k: v.detach() for k, v in self.tensors().items()})

    def where(self, mask: torch.Tensor, other):
        """Take ``other`` for the sequences where ``mask`` [B] is True, self elsewhere."""
        return replace(
            self, **{k: _where(mask, getattr(other, k), v) for k, v in self.tensors().items()}
        )

    def reset(self, mask: torch.Tensor, init):
        """Back to the initial state ``init`` where ``mask`` [B] (is_first)."""
        return self.where(mask, init)

    def keep(self, mask: torch.Tensor, old):
        """Undo the step where ``mask`` [B] (a padding step): take ``old`` there."""
        return self.where(mask, old)

    def doubled(self):
        """The batch twice over, [2B, ...]: two evaluations from the same W_t in one pass."""
        return replace(self, **{k: torch.cat([v, v]) for k, v in self.tensors().items()})

    def rows(self, start: int, stop: int):
        """Sequences start..stop of the batch."""
        return replace(self, **{k: v[start:stop] for k, v in self.tensors().items()})

    def flat(self, prefix: str, index: int) -> dict:
        return {f"{prefix}.{k}": v[index].detach().clone() for k, v in self.tensors().items()}

    def load_flat(self, flat: dict, prefix: str):
        """Inverse of ``flat`` for batch 1."""
        return replace(
            self,
            **{k: flat[f"{prefix}.{k}"].to(v)[None].clone() for k, v in self.tensors().items()},
        )


@dataclass
class TTTLinearState(FastWeights):
    """TTT-Linear fast weights: W [B, nh, d, d], b [B, nh, d]."""

    W: torch.Tensor
    b: torch.Tensor


@dataclass
class TTTMLPState(FastWeights):
    """TTT-MLP fast weights: W1 [B, nh, d, 4d], b1 [B, nh, 4d], W2 [B, nh, 4d, d], b2 [B, nh, d]."""

    W1: torch.Tensor
    b1: torch.Tensor
    W2: torch.Tensor
    b2: torch.Tensor


@dataclass
class GDNState(FastWeights):
    """Gated DeltaNet matrices, key × value: S [B, nh, d, d]."""

    S: torch.Tensor


@dataclass
class KVState:
    """KV cache: k, v [B, nh, L, d] and mask [B, L] (False: empty slot or before a reset).

    The cache of a batch is padded to the longest; a reset only clears the mask.
    """

    k: torch.Tensor
    v: torch.Tensor
    mask: torch.Tensor

    def tensors(self) -> dict:
        return {"k": self.k, "v": self.v, "mask": self.mask}

    def detach(self) -> "KVState":
        return KVState(self.k.detach(), self.v.detach(), self.mask)

    def reset(self, mask: torch.Tensor, init: "KVState") -> "KVState":
        """Empty the cache where ``mask`` [B] (the slots stay, masked off)."""
        return KVState(self.k, self.v, self.mask & ~mask[:, None])

    def keep(self, mask: torch.Tensor, old: "KVState") -> "KVState":
        """Undo the step where ``mask`` [B]: self extends ``old``, so mask off the new slots."""
        L = old.mask.shape[1]
        head = torch.where(mask[:, None], old.mask, self.mask[:, :L])
        return KVState(self.k, self.v, torch.cat([head, self.mask[:, L:] & ~mask[:, None]], 1))

    def doubled(self) -> "KVState":
        """The batch twice over, [2B, ...] (see FastWeights.doubled)."""
        return KVState(
            torch.cat([self.k, self.k]),
            torch.cat([self.v, self.v]),
            torch.cat([self.mask, self.mask]),
        )

    def rows(self, start: int, stop: int) -> "KVState":
        return KVState(self.k[start:stop], self.v[start:stop], self.mask[start:stop])

    def append(
        self, k: torch.Tensor, v: torch.Tensor, valid: Optional[torch.Tensor] = None
    ) -> "KVState":
        """Append one step's keys/values k, v [B, nh, n, d]; ``valid`` [B] masks the new slots."""
        B, _, n, _ = k.shape
        new = torch.ones(B, n, dtype=torch.bool, device=k.device)
        if valid is not None:
            new = new & valid[:, None]
        return KVState(
            torch.cat([self.k, k], 2), torch.cat([self.v, v], 2), torch.cat([self.mask, new], 1)
        )

    def flat(self, prefix: str, index: int) -> dict:
        m = self.mask[index]
        return {
            f"{prefix}.k_cache": self.k[index][:, m].detach().clone(),
            f"{prefix}.v_cache": self.v[index][:, m].detach().clone(),
        }

    def load_flat(self, flat: dict, prefix: str) -> "KVState":
        k = flat[f"{prefix}.k_cache"].to(self.k)[None].clone()
        v = flat[f"{prefix}.v_cache"].to(self.v)[None].clone()
        return KVState(k, v, torch.ones(1, k.shape[2], dtype=torch.bool, device=k.device))


@dataclass
class PolicyState:
    """The state carried from step to step by a RoboTTTPolicy.

    Attributes:
        blocks: one mixer state per DiT block (None for mixer ``none``).
        history: uint8 [B, hist_frames, n_cams, Hi, Wi, 3], index 0 the latest frame,
            or None when hist_frames = 0.
        history_valid: bool [B]; False until a first frame has filled the history.
        steps: int64 [B], steps since the last reset (the context length).
    """

    blocks: list
    history: Optional[torch.Tensor]
    history_valid: torch.Tensor
    steps: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.steps.shape[0])

    def detach(self) -> "PolicyState":
        """The TBPTT boundary: same values, no graph to earlier segments."""
        return PolicyState(
            [None if s is None else s.detach() for s in self.blocks],
            self.history,
            self.history_valid,
            self.steps,
        )

    def reset(self, mask: torch.Tensor, init: "PolicyState") -> "PolicyState":
        """Reset the sequences where ``mask`` [B] (is_first): mixers to their initial state,
        the history to empty (the next frame fills it), the step count to 0."""
        blocks = [None if s is None else s.reset(mask, o) for s, o in zip(self.blocks, init.blocks)]
        return PolicyState(
            blocks,
            self.history,
            self.history_valid & ~mask,
            torch.where(mask, torch.zeros_like(self.steps), self.steps),
        )

    def keep(self, mask: torch.Tensor, old: "PolicyState") -> "PolicyState":
        """Take ``old`` for the sequences where ``mask`` [B] (padding steps do not advance)."""
        blocks = [None if s is None else s.keep(mask, o) for s, o in zip(self.blocks, old.blocks)]
        hist = None if self.history is None else _where(mask, old.history, self.history)
        return PolicyState(
            blocks,
            hist,
            torch.where(mask, old.history_valid, self.history_valid),
            torch.where(mask, old.steps, self.steps),
        )

    def to_flat_dict(self, index: int = 0) -> dict:
        """The state of sequence ``index`` as {name: tensor} (docs/model.md, "Temporal state")."""
        if not 0 <= index < self.batch_size:
            raise ValueError(f"index {index} out of range for batch_size {self.batch_size}")
        out = {}
        for i, s in enumerate(self.blocks):
            if s is not None:
                out.update(s.flat(f"head.blocks.{i}.temporal", index))
        if self.history is not None:
            out["vl.history"] = self.history[index].clone()
        return out

    def load_flat_dict(self, flat: dict) -> "PolicyState":
        """A batch-1 state with the tensors of ``flat`` (the inverse of ``to_flat_dict``)."""
        if self.batch_size != 1:
            raise ValueError(f"load_flat_dict needs a batch_size 1 template, got {self.batch_size}")
        expected = set(self.to_flat_dict().keys())
        if set(flat) != expected:
            raise ValueError(
                f"state names differ: missing {sorted(expected - set(flat))}, "
                f"unexpected {sorted(set(flat) - expected)}"
            )
        blocks = [
            None if s is None else s.load_flat(flat, f"head.blocks.{i}.temporal")
            for i, s in enumerate(self.blocks)
        ]
        hist = None
        valid = self.history_valid
        if self.history is not None:
            hist = flat["vl.history"].to(self.history)[None].clone()
            valid = torch.ones_like(self.history_valid)
        return PolicyState(blocks, hist, valid, self.steps.clone())
