"""One training window with truncated backpropagation through time (docs/design.md §4).

The window of T steps is cut into segments of S steps. The policy state runs through the
whole window; at each segment boundary it is detached, so backward of a segment stops
there and the autograd graph alive at any time spans at most S steps: peak memory
depends on S, not on T. The initial state is built from W0 without detaching, so W0 gets
its gradient through the first segment. Gradients of all segments accumulate into
``.grad``; the caller takes one optimizer step per window.

The window loss is the mean per-step flow-matching loss over the supervised steps of the
whole (global) batch: segment k's mean loss is weighted by ``n_k / N`` where N counts the
supervised steps of the window over every data-parallel rank. With gradients summed
across ranks this is exactly the loss and gradient of one process holding the whole batch.
"""

from __future__ import annotations

import contextlib
from typing import Dict, Optional

import torch

from robottt.train.batch import time_slice


def train_window(
    policy,
    batch: Dict[str, torch.Tensor],
    *,
    segment: int,
    n_supervised_total: int,
    shared_tau: bool = False,
    autocast: Optional[contextlib.AbstractContextManager] = None,
) -> Dict[str, float]:
    """Forward and backward over one window, segment by segment; returns this rank's share.

    Args:
        policy: a RoboTTTPolicy (or anything with ``initial_state(B)`` and
            ``forward(batch, state, shared_tau=...) -> (loss, info, state)``, ``loss`` the
            mean over the segment's supervised steps and ``info["n_supervised"]`` their count).
        batch: B × T tensors (robottt.train.batch), with ``tau`` and ``noise`` drawn.
        segment: S, steps per TBPTT segment.
        n_supervised_total: N, supervised steps of the whole window over all ranks.

    Returns:
        ``{"loss": Σ_k loss_k·n_k/N, "n_supervised": Σ_k n_k, "segments": count}`` for this rank.
    """
    if segment < 1:
        raise ValueError(f"segment (TBPTT length S) must be >= 1, got {segment}")
    if n_supervised_total < 0:
        raise ValueError(f"n_supervised_total must be >= 0, got {n_supervised_total}")
    B, T = batch["state"].shape[:2]
    state = policy.initial_state(B)
    loss_sum = 0.0
    n_sum = 0
    n_segments = 0
    for start in range(0, T, segment):
        seg = time_slice(batch, start, min(T, start + segment))
        with autocast if autocast is not None else contextlib.nullcontext():
            loss, info, state = policy(seg, state, shared_tau=shared_tau)
        n = int(info["n_supervised"])
        if n > 0 and n_supervised_total > 0:
            weight = n / n_supervised_total
            (loss.float() * weight).backward()
            loss_sum += float(loss.detach()) * weight
            n_sum += n
        # A segment without supervised steps has no loss; its forward only advances the state.
        state = state.detach()
        n_segments += 1
    return {"loss": loss_sum, "n_supervised": n_sum, "segments": n_segments}
