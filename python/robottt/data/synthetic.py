"""Synthetic episodes in the :class:`~robottt.data.episode.Episode` form, for tests and demos.

The cue-memory task needs memory to solve and nothing else:

- step 0 shows one of ``N_CUES`` cues: a colored square in the middle of a gray frame;
- every later frame is the same gray frame for every cue (a white bar along the top marks
  the last ``go_steps`` steps, also the same for every cue);
- the robot holds its home pose until the go phase, then its action is the cue's target
  joint configuration (:func:`cue_targets`), held to the end;
- the proprioception stays at home (plus small noise of the same law for every cue), so
  nothing after step 0 tells the cues apart.

A policy that remembers step 0 reaches the right target; one without memory cannot do
better than chance (1 / ``N_CUES``) on the final steps.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from robottt.data.episode import SOURCES, Episode

#: Number of cues of the cue-memory task.
N_CUES = 4

#: RGB color of each cue's square.
CUE_COLORS = np.array([[220, 40, 40], [40, 200, 60], [40, 80, 230], [230, 200, 40]], dtype=np.uint8)

#: The YAM ready pose for one arm (radians) and an open gripper, repeated for two arms.
_ARM_HOME = np.array([0.0, 1.047, 1.047, 0.0, 0.0, 0.0, 0.5], dtype=np.float32)

CUE_MEMORY_INSTRUCTION = "reach the target shown at the start"


def home_pose(state_dim: int) -> np.ndarray:
    """Home joint configuration ``[state_dim]``: the YAM ready pose per arm, tiled."""
    if state_dim < 1:
        raise ValueError(f"state_dim must be >= 1, got {state_dim}")
    reps = -(-state_dim // len(_ARM_HOME))
    return np.tile(_ARM_HOME, reps)[:state_dim].copy()


def cue_targets(action_dim: int, offset: float = 0.6) -> np.ndarray:
    """Target joint configuration per cue ``[N_CUES, action_dim]`` (radians).

    Cue ``c`` moves the first two joints of each arm by ``±offset`` with the sign pattern
    of the two bits of ``c``; every pair of cues differs by at least ``2·offset`` on some joint.
    """
    if action_dim < 2:
        raise ValueError(f"cue targets need action_dim >= 2, got {action_dim}")
    home = home_pose(action_dim)
    targets = np.repeat(home[None], N_CUES, axis=0)
    for c in range(N_CUES):
        signs = (1.0 if c & 1 == 0 else -1.0, 1.0 if c & 2 == 0 else -1.0)
        for arm_start in range(0, action_dim, len(_ARM_HOME)):
            for j, s in enumerate(signs):
                if arm_start + j < action_dim:
                    targets[c, arm_start + j] += s * offset
    return targets


def cue_memory_episode(
    cue: int,
    length: int,
    *,
    image_size: int = 48,
    n_cams: int = 1,
    state_dim: int = 14,
    action_dim: int = 14,
    go_steps: Optional[int] = None,
    state_noise: float = 0.01,
    rng: Optional[np.random.Generator] = None,
    seed: int = 0,
) -> Episode:
    """One cue-memory episode of ``length`` steps (see the module docstring).

    Args:
        cue: which cue, in ``[0, N_CUES)``.
        length: number of control steps (at least ``go_steps + 2``: the cue step, one
            plain step, the go phase).
        go_steps: length of the go phase (the final steps whose action is the cue's
            target); None: ``max(1, length // 4)``.
        rng: source of the proprioception noise; ``np.random.default_rng(seed)`` if None.
    """
    if go_steps is None:
        go_steps = max(1, length // 4)
    if not 0 <= cue < N_CUES:
        raise ValueError(f"cue must be in [0, {N_CUES}), got {cue}")
    if go_steps < 1:
        raise ValueError(f"go_steps must be >= 1, got {go_steps}")
    if length < go_steps + 2:
        raise ValueError(f"length must be >= go_steps + 2 = {go_steps + 2}, got {length}")
    if image_size < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}")
    if n_cams < 1:
        raise ValueError(f"n_cams must be >= 1, got {n_cams}")
    rng = np.random.default_rng(seed) if rng is None else rng

    images = np.full((length, n_cams, image_size, image_size, 3), 128, dtype=np.uint8)
    lo, hi = image_size // 4, image_size - image_size // 4
    images[0, :, lo:hi, lo:hi] = CUE_COLORS[cue]
    bar = max(1, image_size // 8)
    images[length - go_steps :, :, :bar, :] = 255

    home_s = home_pose(state_dim)
    state = home_s[None] + state_noise * rng.standard_normal((length, state_dim)).astype(np.float32)
    action = np.repeat(home_pose(action_dim)[None], length, axis=0)
    action[length - go_steps :] = cue_targets(action_dim)[cue]

    is_first = np.zeros(length, dtype=bool)
    is_first[0] = True
    return Episode(
        images=images,
        state=state,
        action=action,
        is_first=is_first,
        context_only=np.zeros(length, dtype=bool),
        supervise=np.ones(length, dtype=bool),
        source=np.full(length, SOURCES.index("expert"), dtype=np.uint8),
        stage=(np.arange(length) >= length - go_steps).astype(np.int32),
        instruction=CUE_MEMORY_INSTRUCTION,
        camera_names=[f"cam{i}" for i in range(n_cams)] if n_cams > 1 else ["top"],
        task="cue-memory",
        seed=seed,
        success=True,
        stages_completed=2,
    )


def cue_memory_dataset(
    n_episodes: int, length: int, *, seed: int = 0, **kwargs
) -> Tuple[List[Episode], np.ndarray]:
    """``n_episodes`` cue-memory episodes with cues drawn uniformly; returns (episodes, cues)."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    rng = np.random.default_rng(seed)
    cues = rng.integers(0, N_CUES, size=n_episodes)
    episodes = [
        cue_memory_episode(int(c), length, rng=rng, seed=seed * 1_000_003 + i, **kwargs)
        for i, c in enumerate(cues)
    ]
    return episodes, cues


def classify_cue(actions: np.ndarray, action_dim: Optional[int] = None) -> int:
    """The cue whose target is nearest (L2) to ``actions`` (``[A]`` or a chunk ``[H, A]``,
    averaged)."""
    a = np.asarray(actions, dtype=np.float32)
    if a.ndim == 2:
        a = a.mean(axis=0)
    if a.ndim != 1:
        raise ValueError(f"actions must be [A] or [H, A], got shape {np.shape(actions)}")
    targets = cue_targets(action_dim or a.shape[0])
    return int(np.argmin(((targets - a[None]) ** 2).sum(axis=1)))
