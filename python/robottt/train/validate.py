"""Validation on held-out episodes, for data without a simulator (docs/training.md, "Validation").

Two numbers per validation point:

- ``val_loss``: the flow-matching loss of the training objective on a fixed set of
  windows of the held-out episodes (the same windows, τ and noise every time);
- ``val_action_err``: open loop, the policy steps through each held-out episode on its
  recorded observations (context-only steps observed, not acted), and the chunk it samples
  at each supervised step is compared with the recorded actions that followed: the mean
  absolute error per step of the horizon (in the action's units: rad, gripper 0…1), and
  its mean over the horizon.

Both draw from their own generators, so a validation never changes the training run's
random streams (a resumed run stays bit-equal to an uninterrupted one).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
import torch

from robottt.data.episode import Episode
from robottt.data.windows import WindowSampler, chunk_targets


def split_episodes(episodes: List[Episode], n_val: int) -> tuple:
    """The last ``n_val`` episodes held out: ``(train, val)``."""
    if n_val < 0:
        raise ValueError(f"val_episodes must be >= 0, got {n_val}")
    if n_val >= len(episodes):
        raise ValueError(
            f"val_episodes = {n_val} leaves no training episode (the dataset has {len(episodes)})"
        )
    if n_val == 0:
        return list(episodes), []
    return list(episodes[:-n_val]), list(episodes[-n_val:])


@torch.no_grad()
def val_loss(
    policy,
    episodes: Sequence[Episode],
    *,
    context: int,
    segment: int,
    windows: int,
    seed: int,
    tokenize,
) -> float:
    """Mean flow-matching loss over the supervised steps of ``windows`` fixed held-out windows."""
    from robottt.train.batch import time_slice, to_device
    from robottt.train.loop import draw_batch  # the training batch, drawn from our own RNGs

    cfg = policy.cfg
    sampler = WindowSampler(
        list(episodes), min(context, max(len(e) for e in episodes)), cfg.horizon
    )
    gen = torch.Generator().manual_seed(seed)
    batch = draw_batch(
        sampler, windows, cfg, np.random.default_rng(seed), gen, tokenize, shared_tau=False
    )
    batch = to_device(batch, policy.device)
    state = policy.initial_state(windows)
    total, n = 0.0, 0
    T = batch["state"].shape[1]
    for start in range(0, T, segment):
        seg = time_slice(batch, start, min(T, start + segment))
        loss, info, state = policy(seg, state, generator=gen)
        k = int(info["n_supervised"])
        total += float(loss) * k
        n += k
    return total / max(n, 1)


@torch.no_grad()
def open_loop_error(policy, episodes: Sequence[Episode], *, max_steps: int, seed: int) -> dict:
    """Per horizon step, the mean |sampled chunk − recorded actions| over supervised steps."""
    cfg = policy.cfg
    gen = torch.Generator().manual_seed(seed)
    err = np.zeros(cfg.horizon)
    count = 0
    for ep in episodes:
        targets = chunk_targets(ep, cfg.horizon)
        policy.reset()
        for t in range(min(len(ep), max_steps)):
            obs = {
                "images": ep.images[t],
                "instruction": ep.instruction,
                "is_first": bool(ep.is_first[t]) or t == 0,
            }
            if ep.context_only[t]:
                policy.observe_context(obs)
                continue
            noise = torch.randn(cfg.horizon, cfg.action_dim, generator=gen).numpy()
            chunk = policy.step({**obs, "state": ep.state[t], "noise": noise})
            if ep.supervise[t]:
                err += np.abs(chunk - targets[t]).mean(axis=1)
                count += 1
    policy.reset()
    per_h = err / max(count, 1)
    return {
        "val_action_err": float(per_h.mean()),
        "val_action_err_h": per_h.tolist(),
        "val_steps": count,
    }


#: Windows of the validation loss, and steps of each held-out episode stepped open loop.
VAL_WINDOWS, VAL_MAX_STEPS, VAL_SEED = 8, 256, 12345


def validate(policy, episodes: Sequence[Episode], *, context: int, segment: int, tokenize) -> dict:
    """Both validation numbers on the held-out episodes (module docstring)."""
    rec = {
        "val_loss": val_loss(
            policy,
            episodes,
            context=context,
            segment=segment,
            windows=VAL_WINDOWS,
            seed=VAL_SEED,
            tokenize=tokenize,
        )
    }
    rec.update(open_loop_error(policy, episodes, max_steps=VAL_MAX_STEPS, seed=VAL_SEED))
    return rec


class ValLog:
    """``<out>/val.jsonl``, one record per validation; a resumed run drops later records."""

    def __init__(self, out: Path, resume_step: Optional[int]):
        from robottt.train.metrics import read_jsonl

        self.path = Path(out) / "val.jsonl"
        kept = [
            r for r in read_jsonl(self.path) if resume_step is not None and r["step"] <= resume_step
        ]
        with open(self.path, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in kept)

    def write(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
