"""Numpy windows (robottt.data.windows) to the policy's batch of tensors, and time slices."""

from __future__ import annotations

from typing import Callable, Dict, Sequence

import numpy as np
import torch

#: Padding token of the language vocabulary (docs/model.md: 256 bytes + pad).
LANG_PAD = 256

_TIME_KEYS = (
    "images",
    "state",
    "actions",
    "is_first",
    "context_only",
    "supervise",
    "valid",
    "tau",
    "noise",
)


def lang_tokens(
    instructions: Sequence[str], max_len: int, tokenize: Callable[[str, int], list]
) -> torch.Tensor:
    """int64 ``[B, L]`` byte tokens, right-padded with :data:`LANG_PAD`; L = longest (≥ 1)."""
    toks = [list(tokenize(s, max_len)) for s in instructions]
    length = max(1, max(len(t) for t in toks))
    out = torch.full((len(toks), length), LANG_PAD, dtype=torch.int64)
    for i, t in enumerate(toks):
        if t:
            out[i, : len(t)] = torch.tensor(t, dtype=torch.int64)
    return out


def to_batch(
    windows: Dict[str, np.ndarray],
    *,
    max_lang_tokens: int,
    tokenize: Callable[[str, int], list],
    rows: slice = slice(None),
) -> Dict[str, torch.Tensor]:
    """The policy batch (B × T tensors, CPU) of the ``rows`` of a collated numpy batch."""
    out = {}
    for key in ("images", "state", "actions", "is_first", "context_only", "supervise", "valid"):
        out[key] = torch.from_numpy(np.ascontiguousarray(windows[key][rows]))
    out["lang_tokens"] = lang_tokens(list(windows["instruction"])[rows], max_lang_tokens, tokenize)
    return out


def time_slice(batch: Dict[str, torch.Tensor], start: int, stop: int) -> Dict[str, torch.Tensor]:
    """Steps ``[start, stop)`` of every per-step tensor (``lang_tokens`` is per sequence)."""
    return {k: (v[:, start:stop] if k in _TIME_KEYS else v) for k, v in batch.items()}


def to_device(batch: Dict[str, torch.Tensor], device: torch.device) -> Dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def n_supervised(batch: Dict[str, torch.Tensor]) -> int:
    """Steps that carry an action loss: supervised, valid, not context-only."""
    return int((batch["supervise"] & batch["valid"] & ~batch["context_only"]).sum())
