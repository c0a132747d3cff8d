"""Sequence action forcing (docs/design.md §3.6, §4): a flow-matching time τ and noise per step.

Convention (as GR00T): τ = 0 is noise, τ = 1 is data; ``x_τ = (1 − τ)·ε + τ·a``. Training τ
is ``0.999·(1 − s)`` with ``s ~ Beta(1.5, 1)``, so τ leans towards the noisy end.

Every step t of a window gets its own τ_t (the state carried to t+1 is the one of that
single evaluation); ``shared=True`` draws one τ per sequence and repeats it over the window
(the ablation of ``--shared-tau``).
"""

from __future__ import annotations

from typing import Tuple

import torch


def sample_tau(
    batch_size: int, steps: int, *, shared: bool, generator: torch.Generator
) -> torch.Tensor:
    """τ ``[batch_size, steps]`` in [0, 0.999], one per step, or one per row when ``shared``.

    The law is the model's (:func:`robottt.model.flow_matching.sample_tau`); this only
    decides how many draws a window gets.
    """
    from robottt.model.flow_matching import sample_tau as draw

    if batch_size < 1 or steps < 1:
        raise ValueError(
            f"sample_tau needs batch_size >= 1 and steps >= 1, got {batch_size}, {steps}"
        )
    if shared:
        return draw((batch_size, 1), generator=generator).float().expand(batch_size, steps).clone()
    return draw((batch_size, steps), generator=generator).float()


def sample_forcing(
    batch_size: int,
    steps: int,
    horizon: int,
    action_dim: int,
    *,
    shared: bool,
    generator: torch.Generator,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """(τ ``[B, T]``, noise ε ``[B, T, H, A]`` ~ N(0, I)) for one window."""
    tau = sample_tau(batch_size, steps, shared=shared, generator=generator)
    noise = torch.randn(
        batch_size, steps, horizon, action_dim, generator=generator, dtype=torch.float32
    )
    return tau, noise
