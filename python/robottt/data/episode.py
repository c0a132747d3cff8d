"""The in-memory episode: what one MCAP episode log holds (docs/episode-log.md).

Every array is indexed by control step ``t`` first. Units: joint positions in radians,
grippers in [0, 1] (YAM), images uint8 RGB, ``fps`` in Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

#: ``source`` codes of a step (the ``/step`` channel), index = code.
SOURCES = ("expert", "policy", "correction", "human_video")


@dataclass
class Episode:
    """One episode of ``T`` control steps.

    Attributes:
        images: uint8 ``[T, n_cams, H, W, 3]`` camera frames, in ``camera_names`` order.
        state: float32 ``[T, state_dim]`` proprioception q_t (zeros on context-only steps).
        action: float32 ``[T, action_dim]`` joint target applied at step t, after limits
            (zeros on context-only steps).
        is_first: bool ``[T]``, episode start (the policy state resets there).
        context_only: bool ``[T]``, a step that only conditions (no state, no action).
        supervise: bool ``[T]``, whether the step's action chunk is a training target.
        source: uint8 ``[T]``, index into :data:`SOURCES`.
        stage: int32 ``[T]``, task stage at step t.
        instruction: language instruction, constant for the episode.
        camera_names: one name per camera.
        action_chunk: optional float32 ``[T, H, action_dim]``, the chunk a policy produced at t.
        truncation, stamp_ns, latency_ns, continues: filled in by
            :func:`robottt.episode_log.read_episode`.
    """

    images: np.ndarray
    state: np.ndarray
    action: np.ndarray
    is_first: np.ndarray
    context_only: np.ndarray
    supervise: np.ndarray
    source: np.ndarray
    stage: np.ndarray
    instruction: str = ""
    camera_names: list = field(default_factory=lambda: ["top"])
    fps: float = 30.0
    robot: str = "yam-bimanual"
    task: str = ""
    seed: int = 0
    success: Optional[bool] = None
    stages_completed: int = 0
    action_chunk: Optional[np.ndarray] = None
    #: Set when read from a log cut off by a crash: where and why it stopped.
    truncation: Optional[str] = None
    #: Optional uint64 ``[T]`` log time of each step in ns (from a log).
    stamp_ns: Optional[np.ndarray] = None
    #: Optional uint64 ``[T]`` policy latency per step in ns (daemon logs).
    latency_ns: Optional[np.ndarray] = None
    #: A daemon log that continues an earlier file after a crash-resume (docs/serve.md):
    #: ``{"file": name in the same folder, "from_step": the episode step it starts at}``.
    continues: Optional[dict] = None

    def __post_init__(self) -> None:
        t = len(self.state)
        self.images = np.ascontiguousarray(self.images, dtype=np.uint8)
        self.state = np.ascontiguousarray(self.state, dtype=np.float32)
        self.action = np.ascontiguousarray(self.action, dtype=np.float32)
        self.is_first = np.asarray(self.is_first, dtype=bool)
        self.context_only = np.asarray(self.context_only, dtype=bool)
        self.supervise = np.asarray(self.supervise, dtype=bool)
        self.source = np.asarray(self.source, dtype=np.uint8)
        self.stage = np.asarray(self.stage, dtype=np.int32)
        problems = []
        if self.images.ndim != 5 or self.images.shape[-1] != 3:
            problems.append(f"images must be [T, n_cams, H, W, 3], got {self.images.shape}")
        elif self.images.shape[1] != len(self.camera_names):
            problems.append(
                f"images have {self.images.shape[1]} cameras "
                f"but camera_names has {len(self.camera_names)}"
            )
        if self.state.ndim != 2:
            problems.append(f"state must be [T, state_dim], got {self.state.shape}")
        if self.action.ndim != 2:
            problems.append(f"action must be [T, action_dim], got {self.action.shape}")
        for name in (
            "images",
            "action",
            "is_first",
            "context_only",
            "supervise",
            "source",
            "stage",
        ):
            n = len(getattr(self, name))
            if n != t:
                problems.append(f"{name} has {n} steps, state has {t}")
        if self.action_chunk is not None:
            self.action_chunk = np.ascontiguousarray(self.action_chunk, dtype=np.float32)
            if self.action_chunk.ndim != 3 or len(self.action_chunk) != t:
                problems.append(
                    f"action_chunk must be [T, H, action_dim], got {self.action_chunk.shape}"
                )
        if self.source.size and int(self.source.max()) >= len(SOURCES):
            problems.append(f"source codes must be < {len(SOURCES)}")
        if not np.all(np.isfinite(self.state)) or not np.all(np.isfinite(self.action)):
            problems.append("state/action contain NaN or Inf")
        if problems:
            raise ValueError("invalid Episode: " + "; ".join(problems))

    def __len__(self) -> int:
        return len(self.state)

    @property
    def state_dim(self) -> int:
        return self.state.shape[1]

    @property
    def action_dim(self) -> int:
        return self.action.shape[1]

    def chunk_targets(self, horizon: int) -> np.ndarray:
        """Action chunk targets ``[T, horizon, action_dim]``: ``action[t : t + horizon]``.

        Past the episode's end the last applied action is repeated (the robot holds).
        """
        t = len(self)
        idx = np.minimum(np.arange(t)[:, None] + np.arange(horizon)[None, :], t - 1)
        return self.action[idx]
