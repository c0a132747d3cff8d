"""Flow matching for action chunks (docs/design.md §3.6), as pure functions.

Convention (as GR00T): τ = 0 is noise, τ = 1 is data.
    x_τ = (1 − τ)·ε + τ·a,   ε ~ N(0, I),   target velocity u = a − ε
Training τ = 0.999·(1 − s), s ~ Beta(1.5, 1) (more weight near the noise end).
Inference: x_0 = ε, then K Euler steps x ← x + v(x, τ)/K at τ = k/K, k = 0 … K−1.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch


def sample_tau(shape, generator: Optional[torch.Generator] = None, device=None) -> torch.Tensor:
    """τ = 0.999·(1 − s), s ~ Beta(1.5, 1); τ ∈ [0, 0.999], τ = 0 noise, τ = 1 data.

    Beta(1.5, 1) has CDF s^1.5, so s = U^(2/3) by inversion (seedable via ``generator``).
    """
    u = torch.rand(shape, generator=generator, device=device)
    return 0.999 * (1.0 - u.pow(2.0 / 3.0))


def interpolate(actions: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """x_τ = (1 − τ)·ε + τ·a; tau broadcasts over the trailing [H, A] axes of actions."""
    t = tau[..., None, None]
    return (1.0 - t) * noise + t * actions


def target_velocity(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """u = a − ε, the velocity that carries x_τ from noise (τ = 0) to data (τ = 1)."""
    return actions - noise


def euler_taus(num_steps: int) -> list:
    """The evaluation times τ = k/K, k = 0 … K−1, from noise towards data."""
    return [k / num_steps for k in range(num_steps)]


def euler_integrate(
    velocity: Callable[[torch.Tensor, float], torch.Tensor], noise: torch.Tensor, num_steps: int
) -> torch.Tensor:
    """x_0 = ε; x ← x + v(x, τ)/K for τ = k/K; returns x_1, the sampled action chunk."""
    x = noise
    for tau in euler_taus(num_steps):
        x = x + velocity(x, tau) / num_steps
    return x
