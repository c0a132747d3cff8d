"""Learning-rate schedule: linear warmup then cosine decay, a pure function of the step."""

from __future__ import annotations

import math


def lr_at(
    step: int, *, base_lr: float, warmup_steps: int, total_steps: int, min_lr_ratio: float = 0.1
) -> float:
    """Learning rate for optimizer step ``step`` (0-based).

    Warmup: ``base_lr · (step + 1) / warmup_steps`` for ``step < warmup_steps`` (so the first
    step already moves). Then cosine from ``base_lr`` down to ``min_lr_ratio · base_lr`` at
    ``step = total_steps - 1``; constant at that floor afterwards (a resumed run that goes
    past its planned length keeps the floor).
    """
    if base_lr < 0:
        raise ValueError(f"base_lr must be >= 0, got {base_lr}")
    if warmup_steps < 0:
        raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(f"min_lr_ratio must be in [0, 1], got {min_lr_ratio}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    min_lr = min_lr_ratio * base_lr
    decay_steps = total_steps - 1 - warmup_steps
    if decay_steps <= 0:
        return base_lr if step == warmup_steps else min_lr
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return min_lr + 0.5 * (base_lr - min_lr) * (1.0 + math.cos(math.pi * progress))
