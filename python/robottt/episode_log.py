"""The MCAP episode log from Python, through the Rust reader and writer (robot-io).

One file per episode (docs/episode-log.md). ``write_episode`` / ``read_episode`` convert
between a file and a :class:`robottt.data.Episode`; :class:`EpisodeLogWriter` streams
steps as they happen (the sim recorder, rollouts), so a crash loses at most the open
chunk. There is no second episode format: the trainer reads these files too.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Union

import numpy as np

from robottt.data.episode import Episode

try:
    from robottt import _engine
except ImportError as exc:  # pragma: no cover - only without the native module
    raise ImportError(
        "robottt.episode_log needs the native module robottt._engine: "
        "build it with `make setup` (maturin develop) or `pip install py-robottt`"
    ) from exc

# The engine's exception tree (robottt.EngineError ⊃ EpisodeLogError ⊃ ...), for callers
# that import them from here.
EpisodeLogError = _engine.EpisodeLogError
NotAnEpisodeLogError = _engine.NotAnEpisodeLogError
UnsupportedLogVersionError = _engine.UnsupportedLogVersionError
CorruptLogError = _engine.CorruptLogError
LogLimitError = _engine.LogLimitError
LogInputError = _engine.LogInputError
LogIoError = _engine.LogIoError
WriterClosedError = _engine.WriterClosedError

PathLike = Union[str, Path]


def episode_meta(ep: Episode) -> dict:
    """The ``robottt.episode`` metadata record of an episode (without the outcome)."""
    _, n_cams, h, w, _ = ep.images.shape
    horizon = 0 if ep.action_chunk is None else int(ep.action_chunk.shape[1])
    return {
        "robot": ep.robot,
        "task": ep.task,
        "instruction": ep.instruction,
        "seed": int(ep.seed),
        "fps": float(ep.fps),
        "camera_names": list(ep.camera_names),
        "image_height": int(h),
        "image_width": int(w),
        "state_dim": int(ep.state_dim),
        "action_dim": int(ep.action_dim),
        "action_horizon": horizon,
        **({"continues": dict(ep.continues)} if ep.continues else {}),
    }


class EpisodeLogWriter:
    """Streams one episode to an MCAP file, a step at a time.

    ``meta`` is the dict of :func:`episode_meta`. Use as a context manager, or call
    :meth:`finish` with the outcome; leaving without it still closes a readable file
    (outcome unknown).
    """

    def __init__(self, path: PathLike, meta: dict, *, chunk_size: Optional[int] = None):
        self.path = Path(path)
        self.meta = dict(meta)
        self._fps = float(meta["fps"])
        self._w = _engine.EpisodeLogWriter(str(self.path), json.dumps(self.meta), chunk_size)

    def write_step(
        self,
        t: int,
        *,
        state: np.ndarray,
        images: np.ndarray,
        is_first: bool,
        context_only: bool = False,
        supervise: bool = True,
        source: int = 0,
        stage: int = 0,
        action_chunk: Optional[np.ndarray] = None,
        action_applied: Optional[np.ndarray] = None,
        latency_ns: Optional[int] = None,
        stamp_ns: Optional[int] = None,
    ) -> None:
        """Writes step ``t``; its log time is ``stamp_ns`` or ``t / fps`` seconds."""
        if stamp_ns is None:
            stamp_ns = int(round(t * 1e9 / self._fps))
        self._w.write_step(
            int(stamp_ns),
            np.ascontiguousarray(state, dtype=np.float32),
            np.ascontiguousarray(images, dtype=np.uint8),
            bool(is_first),
            bool(context_only),
            bool(supervise),
            int(source),
            int(stage),
            None if action_chunk is None else np.ascontiguousarray(action_chunk, dtype=np.float32),
            None
            if action_applied is None
            else np.ascontiguousarray(action_applied, dtype=np.float32),
            None if latency_ns is None else int(latency_ns),
        )

    @property
    def steps_written(self) -> int:
        return self._w.steps_written

    def finish(self, success: Optional[bool] = None, stages_completed: int = 0) -> int:
        """Writes the outcome and closes the file; returns the steps written."""
        return self._w.finish(success, int(stages_completed))

    def __enter__(self) -> "EpisodeLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.finish()
        except _engine.WriterClosedError:
            pass


def write_episode(
    path: PathLike,
    ep: Episode,
    *,
    latency_ns: Optional[np.ndarray] = None,
    chunk_size: Optional[int] = None,
) -> int:
    """Writes a whole in-memory episode to ``path``; returns the steps written."""
    w = EpisodeLogWriter(path, episode_meta(ep), chunk_size=chunk_size)
    for t in range(len(ep)):
        ctx = bool(ep.context_only[t])
        w.write_step(
            t,
            state=ep.state[t],
            images=ep.images[t],
            is_first=bool(ep.is_first[t]),
            context_only=ctx,
            supervise=bool(ep.supervise[t]),
            source=int(ep.source[t]),
            stage=int(ep.stage[t]),
            action_chunk=None if (ep.action_chunk is None or ctx) else ep.action_chunk[t],
            action_applied=None if ctx else ep.action[t],
            latency_ns=None if latency_ns is None else int(latency_ns[t]),
        )
    return w.finish(ep.success, ep.stages_completed)


def read_episode(path: PathLike, *, allow_truncated: bool = True) -> Episode:
    """Reads an episode log into an :class:`Episode`.

    A file cut off by a crash yields every complete chunk; ``episode.truncation`` then
    says where it stopped (``None`` for a whole file). With ``allow_truncated=False`` a
    cut-off file raises :class:`CorruptLogError` instead.
    """
    raw = _engine.read_episode_raw(str(path))
    meta = json.loads(raw["meta_json"])
    if raw["truncation"] is not None and not allow_truncated:
        raise CorruptLogError(f"{path}: {raw['truncation']}")
    t = int(raw["len"])
    n_cams = len(meta["camera_names"])
    h, w = meta["image_height"], meta["image_width"]
    s_dim, a_dim, horizon = meta["state_dim"], meta["action_dim"], meta["action_horizon"]
    chunk = None
    if horizon > 0:
        chunk = raw["action_chunk"].reshape(t, horizon, a_dim)
    outcome = raw["outcome"] or {}
    ep = Episode(
        images=raw["images"].reshape(t, n_cams, h, w, 3),
        state=raw["state"].reshape(t, s_dim),
        action=raw["action"].reshape(t, a_dim),
        is_first=raw["is_first"],
        context_only=raw["context_only"],
        supervise=raw["supervise"],
        source=raw["source"],
        stage=raw["stage"],
        instruction=meta["instruction"],
        camera_names=list(meta["camera_names"]),
        fps=meta["fps"],
        robot=meta["robot"],
        task=meta["task"],
        seed=meta["seed"],
        success=outcome.get("success"),
        stages_completed=int(outcome.get("stages_completed", 0)),
        action_chunk=chunk,
        truncation=raw["truncation"],
        stamp_ns=raw["stamp_ns"],
        latency_ns=np.where(raw["has_latency"], raw["latency_ns"], 0)
        if raw["has_latency"].any()
        else None,
        continues=meta.get("continues"),
    )
    return ep


def recover(src: PathLike, dst: PathLike) -> dict:
    """Rewrites a cut-off or damaged log whole (``dst`` must not exist)."""
    return _engine.recover_episode(str(src), str(dst))
