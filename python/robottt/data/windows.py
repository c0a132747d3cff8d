"""Training samples from episodes: the sample builders of docs/design.md §4 and the window sampler.

Everything here is numpy (no torch), so it can be used and tested without the trainer.

A *sample* is an :class:`Episode` whose per-step flags say what the trainer does with
each step; a *window* is ``T`` consecutive steps of a sample with the action-chunk
targets, padded past the sample's end with ``valid = False``.

Flags, per step (docs/design.md §3.5, §4):

============  ============  =========  =====================================================
context_only  supervise     state      meaning
============  ============  =========  =====================================================
True          False         advances   a human-video frame: no proprioception, no action
False         False         advances   the policy's own action in a DAgger rollout: context
False         True          advances   an expert or correction step: an action target
============  ============  =========  =====================================================
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional, Sequence

import numpy as np

from robottt.data.episode import SOURCES, Episode

_SRC_HUMAN_VIDEO = SOURCES.index("human_video")
_SRC_POLICY = SOURCES.index("policy")
_SRC_CORRECTION = SOURCES.index("correction")


def chunk_targets(episode: Episode, horizon: int) -> np.ndarray:
    """Action-chunk targets ``[T, horizon, action_dim]`` that never cross a run boundary.

    The target of step t is ``action[t : t + horizon]``, except that it stops at the end of
    the contiguous run of steps that share t's ``source`` and lie before the next
    ``is_first``; past that end the run's last action is held (as the robot would hold).
    So a correction's target never contains the policy actions that follow it, and a
    robot step's target never reaches into another episode. For a plain expert episode
    this equals :meth:`Episode.chunk_targets`.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    t = len(episode)
    if t == 0:
        return np.zeros((0, horizon, episode.action_dim), dtype=np.float32)
    # run_end[i]: last index of the run containing i.
    boundary = np.zeros(t, dtype=bool)
    boundary[:-1] = (episode.source[1:] != episode.source[:-1]) | episode.is_first[1:]
    boundary[-1] = True
    ends = np.flatnonzero(boundary)
    run_end = ends[np.searchsorted(ends, np.arange(t))]
    idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None, :], run_end[:, None])
    return episode.action[idx]


def _check_compatible(a: Episode, b: Episode, what: str) -> None:
    problems = []
    if a.images.shape[1:] != b.images.shape[1:]:
        problems.append(f"image shapes differ: {a.images.shape[1:]} vs {b.images.shape[1:]}")
    if a.state_dim != b.state_dim:
        problems.append(f"state_dim differs: {a.state_dim} vs {b.state_dim}")
    if a.action_dim != b.action_dim:
        problems.append(f"action_dim differs: {a.action_dim} vs {b.action_dim}")
    if problems:
        raise ValueError(f"{what}: " + "; ".join(problems))


def video_imitation_sample(video: Episode, robot: Episode) -> Episode:
    """In-context video imitation (docs/design.md §4): a human video prepended to a robot episode.

    Every video step becomes context-only (no state, no action, loss off, source
    ``human_video``); the robot steps keep their own flags. ``is_first`` is set only at the
    very first video step, so the policy state runs from the video into the robot part.
    The instruction and metadata are the robot episode's.
    """
    if len(video) == 0 or len(robot) == 0:
        raise ValueError("video_imitation_sample needs a non-empty video and robot episode")
    _check_compatible(video, robot, "video and robot episode are incompatible")
    if robot.camera_names != video.camera_names:
        raise ValueError(
            f"camera names differ: video {video.camera_names} vs robot {robot.camera_names}"
        )
    nv, nr = len(video), len(robot)
    is_first = np.zeros(nv + nr, dtype=bool)
    is_first[0] = True
    return Episode(
        images=np.concatenate([video.images, robot.images]),
        state=np.concatenate([np.zeros_like(video.state), robot.state]),
        action=np.concatenate([np.zeros_like(video.action), robot.action]),
        is_first=is_first,
        context_only=np.concatenate([np.ones(nv, dtype=bool), robot.context_only]),
        supervise=np.concatenate([np.zeros(nv, dtype=bool), robot.supervise & ~robot.context_only]),
        source=np.concatenate([np.full(nv, _SRC_HUMAN_VIDEO, dtype=np.uint8), robot.source]),
        stage=np.concatenate([video.stage, robot.stage]),
        instruction=robot.instruction,
        camera_names=list(robot.camera_names),
        fps=robot.fps,
        robot=robot.robot,
        task=robot.task,
        seed=robot.seed,
        success=robot.success,
        stages_completed=robot.stages_completed,
    )


def dagger_sample(rollout: Episode, supervise_sources: Sequence[str] = ("correction",)) -> Episode:
    """DAgger distillation (docs/design.md §4): a correction rollout as one sample.

    Steps whose ``source`` is in ``supervise_sources`` (default: the corrector's) are
    targets (``supervise = True``); every other robot step, notably the policy's own
    actions, is context: it keeps its state and action tokens (``context_only = False``)
    but has no loss. Human-video steps stay context-only. Chunk targets of a correction
    stop at the end of the correction run (:func:`chunk_targets`).
    """
    unknown = [s for s in supervise_sources if s not in SOURCES]
    if unknown:
        raise ValueError(f"unknown sources {unknown}; known: {list(SOURCES)}")
    codes = np.array([SOURCES.index(s) for s in supervise_sources], dtype=np.uint8)
    human = rollout.source == _SRC_HUMAN_VIDEO
    context_only = rollout.context_only | human
    supervise = np.isin(rollout.source, codes) & ~context_only
    if not supervise.any():
        raise ValueError(
            f"dagger_sample: no step has a source in {list(supervise_sources)}; "
            "nothing to learn from"
        )
    return Episode(
        images=rollout.images,
        state=rollout.state,
        action=rollout.action,
        is_first=rollout.is_first,
        context_only=context_only,
        supervise=supervise,
        source=rollout.source,
        stage=rollout.stage,
        instruction=rollout.instruction,
        camera_names=list(rollout.camera_names),
        fps=rollout.fps,
        robot=rollout.robot,
        task=rollout.task,
        seed=rollout.seed,
        success=rollout.success,
        stages_completed=rollout.stages_completed,
        action_chunk=rollout.action_chunk,
    )


def correction_segments(rollout: Episode) -> list:
    """BC on corrections: each run of correction steps of a rollout as an episode of its own
    (``is_first`` at its start, every step supervised), so no failure is in its context."""
    corr = rollout.source == _SRC_CORRECTION
    edges = np.flatnonzero(np.diff(np.concatenate([[0], corr.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2]):
        n = b - a
        out.append(
            dataclasses.replace(
                rollout,
                images=rollout.images[a:b],
                state=rollout.state[a:b],
                action=rollout.action[a:b],
                is_first=np.eye(1, n, dtype=bool)[0],
                context_only=np.zeros(n, dtype=bool),
                supervise=np.ones(n, dtype=bool),
                source=rollout.source[a:b],
                stage=rollout.stage[a:b],
                action_chunk=None if rollout.action_chunk is None else rollout.action_chunk[a:b],
            )
        )
    return out


#: How the trainer turns recorded episodes into samples (``TrainConfig.samples``).
SAMPLE_MODES = ("as_recorded", "dagger_distill", "bc_corrections", "bc_all")


def build_samples(episodes: Sequence[Episode], mode: str) -> list:
    """The training samples of ``episodes`` under ``mode``:

    - ``as_recorded``: each episode with its own flags;
    - ``dagger_distill``: :func:`dagger_sample` (the policy's steps context, corrections
      targets, the state carried through both); rollouts without a correction are dropped;
    - ``bc_corrections``: :func:`correction_segments` of every rollout;
    - ``bc_all``: every robot step of every rollout supervised (policy and correction).
    """
    if mode not in SAMPLE_MODES:
        raise ValueError(f"samples must be one of {SAMPLE_MODES}, got {mode!r}")
    if mode == "as_recorded":
        return list(episodes)
    corrected = [ep for ep in episodes if (ep.source == _SRC_CORRECTION).any()]
    if mode == "dagger_distill":
        out = [dagger_sample(ep) for ep in corrected]
    elif mode == "bc_corrections":
        out = [seg for ep in corrected for seg in correction_segments(ep)]
    else:
        out = [dagger_sample(ep, supervise_sources=("policy", "correction")) for ep in episodes]
    if not out:
        raise ValueError(f"samples={mode!r}: no episode has a correction step; nothing to learn")
    return out


#: Keys of a window and of a batch of windows (numpy; the trainer turns them into tensors).
WINDOW_KEYS = ("images", "state", "actions", "is_first", "context_only", "supervise", "valid")


class WindowSampler:
    """Draws ``T``-step windows (with chunk targets) uniformly over all window positions.

    A window of an episode shorter than ``T`` starts at 0 and is padded: padded steps have
    ``valid = False``, ``supervise = False``, zero images, state and actions, and the
    episode's last chunk target is not repeated into them. Each window also carries its
    ``instruction`` (a string; the trainer tokenizes it).

    Args:
        episodes: the samples (plain episodes or outputs of the builders above).
        context: window length T.
        horizon: action-chunk length H.
    """

    def __init__(self, episodes: Sequence[Episode], context: int, horizon: int):
        if not episodes:
            raise ValueError("WindowSampler needs at least one episode")
        if context < 1:
            raise ValueError(f"context (window length T) must be >= 1, got {context}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        first = episodes[0]
        for i, ep in enumerate(episodes[1:], start=1):
            _check_compatible(first, ep, f"episode {i} does not match episode 0")
        empty = [i for i, ep in enumerate(episodes) if len(ep) == 0]
        if empty:
            raise ValueError(f"episodes {empty[:10]} have no steps")
        self.episodes = list(episodes)
        self.context = context
        self.horizon = horizon
        self._targets = [chunk_targets(ep, horizon) for ep in self.episodes]
        self._n_starts = np.array([max(1, len(ep) - context + 1) for ep in self.episodes])
        self._cum = np.cumsum(self._n_starts)

    def __len__(self) -> int:
        """Number of distinct window positions."""
        return int(self._cum[-1])

    def window(self, episode_index: int, start: int) -> Dict[str, np.ndarray]:
        """The window of ``context`` steps of episode ``episode_index`` from ``start``."""
        if not 0 <= episode_index < len(self.episodes):
            raise ValueError(
                f"episode_index {episode_index} out of range [0, {len(self.episodes)})"
            )
        ep = self.episodes[episode_index]
        if not 0 <= start < len(ep):
            raise ValueError(f"start {start} out of range for an episode of {len(ep)} steps")
        t = self.context
        n = min(t, len(ep) - start)
        sl = slice(start, start + n)
        out = {
            "images": np.zeros((t,) + ep.images.shape[1:], dtype=np.uint8),
            "state": np.zeros((t, ep.state_dim), dtype=np.float32),
            "actions": np.zeros((t, self.horizon, ep.action_dim), dtype=np.float32),
            "is_first": np.zeros(t, dtype=bool),
            "context_only": np.zeros(t, dtype=bool),
            "supervise": np.zeros(t, dtype=bool),
            "valid": np.zeros(t, dtype=bool),
        }
        out["images"][:n] = ep.images[sl]
        out["state"][:n] = ep.state[sl]
        out["actions"][:n] = self._targets[episode_index][sl]
        out["is_first"][:n] = ep.is_first[sl]
        # The policy state starts fresh at every window: its first step is an episode start
        # for the model even when the window begins mid-episode.
        out["is_first"][0] = True
        out["context_only"][:n] = ep.context_only[sl]
        out["supervise"][:n] = ep.supervise[sl] & ~ep.context_only[sl]
        out["valid"][:n] = True
        out["instruction"] = ep.instruction
        return out

    def sample(self, batch_size: int, rng: np.random.Generator) -> Dict[str, np.ndarray]:
        """``batch_size`` windows stacked on a leading axis (``instruction`` a list of str)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        flat = rng.integers(0, len(self), size=batch_size)
        windows = []
        for k in flat:
            i = int(np.searchsorted(self._cum, k, side="right"))
            start = int(k - (self._cum[i] - self._n_starts[i]))
            windows.append(self.window(i, start))
        return collate(windows)


def collate(windows: Sequence[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
    """Stack windows of equal length into a batch (``instruction`` becomes a list)."""
    if not windows:
        raise ValueError("collate needs at least one window")
    out = {k: np.stack([w[k] for w in windows]) for k in WINDOW_KEYS}
    out["instruction"] = [w["instruction"] for w in windows]
    return out


def normalization_stats(
    episodes: Sequence[Episode], std_floor: float = 1e-2
) -> Dict[str, Dict[str, list]]:
    """Per-dimension mean/std of state and action over the dataset's robot steps.

    Context-only steps (no proprioception, no action) are left out. The std is floored at
    ``std_floor`` so that a constant dimension (a gripper never used) normalizes to 0
    instead of blowing up. Returns the ``robottt.normalization`` form (docs/model.md).
    """
    if std_floor <= 0:
        raise ValueError(f"std_floor must be > 0, got {std_floor}")
    states = [ep.state[~ep.context_only] for ep in episodes]
    actions = [ep.action[~ep.context_only] for ep in episodes]
    states = np.concatenate(states) if states else np.zeros((0, 0))
    actions = np.concatenate(actions) if actions else np.zeros((0, 0))
    if len(states) == 0:
        raise ValueError("normalization_stats: the dataset has no robot (non-context-only) steps")
    out = {}
    for name, x in (("state", states), ("action", actions)):
        x = x.astype(np.float64)
        out[name] = {
            "mean": [float(v) for v in x.mean(axis=0)],
            "std": [float(v) for v in np.maximum(x.std(axis=0), std_floor)],
        }
    return out


def validate_normalization(norm: Optional[dict], state_dim: int, action_dim: int) -> None:
    """Raise ValueError (naming every problem) unless ``norm`` is a valid normalization dict."""
    if norm is None:
        return
    if not isinstance(norm, dict):
        raise ValueError(f"normalization must be a dict, got {type(norm).__name__}")
    problems = []
    for name, dim in (("state", state_dim), ("action", action_dim)):
        entry = norm.get(name)
        if not isinstance(entry, dict):
            problems.append(f"missing '{name}' entry")
            continue
        for key in ("mean", "std"):
            v = entry.get(key)
            if not isinstance(v, (list, tuple)) or len(v) != dim:
                problems.append(f"{name}.{key} must be a list of {dim} numbers, got {v!r:.80}")
                continue
            arr = np.asarray(v, dtype=np.float64)
            if not np.all(np.isfinite(arr)):
                problems.append(f"{name}.{key} has NaN/Inf")
            elif key == "std" and np.any(arr <= 0):
                problems.append(f"{name}.std must be > 0")
    if problems:
        raise ValueError("invalid normalization: " + "; ".join(problems))
