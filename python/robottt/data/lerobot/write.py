"""Export: episodes of this project (MCAP logs of the station or the daemon) → LeRobot v3.0.

What LeRobot has a column for goes there (``observation.state``, ``action`` = the applied
action ``/action/applied``, ``observation.images.<cam>`` as video, ``timestamp`` =
``frame_index / fps``); what it has not is kept as extra features, so that an import gives
back the same episode (docs/lerobot.md, "What is kept"):

- ``robottt.action_chunk`` (the policy's chunk, ``[H·A]`` row-major), ``robottt.source``,
  ``robottt.supervise``, ``robottt.context_only``, ``robottt.is_first``, ``robottt.stage``,
  ``robottt.stamp_ns`` (the log's real stamps), ``robottt.latency_ns``;
- ``meta/robottt.json``: the mapping back (units, cameras, the chunk horizon) and each
  episode's seed, task, outcome and truncation.

The dataset is written into a temporary directory beside ``out`` and renamed at the end:
an export that fails leaves nothing behind, and an existing ``out`` is never touched.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from robottt.data.episode import Episode
from robottt.data.lerobot.layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    VIDEO_PATH,
    write_tasks,
)
from robottt.data.lerobot.stats import aggregate_stats, feature_stats
from robottt.data.lerobot.video import CODECS, VideoWriter

#: Format of meta/robottt.json.
EXTRA_FORMAT = "robottt.lerobot/1"
#: The YAM station's 14 entries under the names LeRobot's bimanual YAM follower uses.
YAM_NAMES = [
    f"{side}_{j}.pos"
    for side in ("left", "right")
    for j in [f"joint_{i}" for i in range(6)] + ["gripper"]
]
#: Per-frame columns of ours: name → (dtype, Episode attribute).
EXTRA_SCALARS = {
    "robottt.source": ("int64", "source"),
    "robottt.supervise": ("bool", "supervise"),
    "robottt.context_only": ("bool", "context_only"),
    "robottt.is_first": ("bool", "is_first"),
    "robottt.stage": ("int64", "stage"),
    "robottt.stamp_ns": ("int64", "stamp_ns"),
    "robottt.latency_ns": ("int64", "latency_ns"),
}


def _names(dim: int) -> List[str]:
    return list(YAM_NAMES) if dim == len(YAM_NAMES) else [f"joint_{i}.pos" for i in range(dim)]


def _check_fits(i: int, ep: Episode, first: Episode) -> None:
    """One dataset has one set of cameras, image size, dims, fps and chunk horizon."""
    h0 = None if first.action_chunk is None else first.action_chunk.shape[1]
    h = None if ep.action_chunk is None else ep.action_chunk.shape[1]
    if (
        ep.images.shape[1:] != first.images.shape[1:]
        or list(ep.camera_names) != list(first.camera_names)
        or ep.state_dim != first.state_dim
        or ep.action_dim != first.action_dim
        or float(ep.fps) != float(first.fps)
        or h != h0
        or (ep.stamp_ns is None) != (first.stamp_ns is None)
        or (ep.latency_ns is None) != (first.latency_ns is None)
    ):
        raise ValueError(
            f"episode {i} does not fit episode 0 (one dataset has one set of cameras, "
            f"image size, dims, fps, chunk horizon and stamp columns): {ep.camera_names} "
            f"{ep.images.shape[1:]} s{ep.state_dim} a{ep.action_dim} {ep.fps} Hz H={h} vs "
            f"{first.camera_names} {first.images.shape[1:]} s{first.state_dim} "
            f"a{first.action_dim} {first.fps} Hz H={h0}"
        )
    if len(ep) == 0:
        raise ValueError(f"episode {i} has no steps")


def features_of(ep: Episode, codec: str) -> dict:
    """``info.json``'s features for episodes like ``ep`` (ours first, LeRobot's defaults last)."""
    _, _, h, w, _ = ep.images.shape
    feats = {
        "observation.state": {
            "dtype": "float32",
            "shape": [ep.state_dim],
            "names": _names(ep.state_dim),
        },
        "action": {"dtype": "float32", "shape": [ep.action_dim], "names": _names(ep.action_dim)},
    }
    for cam in ep.camera_names:
        feats[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": [int(h), int(w), 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": int(h),
                "video.width": int(w),
                "video.codec": CODECS[codec][3],
                "video.pix_fmt": CODECS[codec][1],
                "video.is_depth_map": False,
                "video.fps": int(round(ep.fps)),
                "video.channels": 3,
                "has_audio": False,
            },
        }
    if ep.action_chunk is not None:
        n = int(ep.action_chunk.shape[1] * ep.action_dim)
        feats["robottt.action_chunk"] = {"dtype": "float32", "shape": [n], "names": None}
    for name, (dtype, attr) in EXTRA_SCALARS.items():
        if attr in ("stamp_ns", "latency_ns") and getattr(ep, attr) is None:
            continue
        feats[name] = {"dtype": dtype, "shape": [1], "names": None}
    return {**feats, **DEFAULT_FEATURES}


def _frame_columns(ep: Episode, feats: dict, ep_index: int, start: int, task_index: int) -> dict:
    t = len(ep)
    frame = np.arange(t, dtype=np.int64)
    cols = {
        "observation.state": ep.state,
        "action": ep.action,
        "timestamp": (frame / ep.fps).astype(np.float32),
        "frame_index": frame,
        "episode_index": np.full(t, ep_index, np.int64),
        "index": start + frame,
        "task_index": np.full(t, task_index, np.int64),
    }
    if "robottt.action_chunk" in feats:
        cols["robottt.action_chunk"] = ep.action_chunk.reshape(t, -1)
    for name, (dtype, attr) in EXTRA_SCALARS.items():
        if name in feats:
            cols[name] = np.asarray(getattr(ep, attr)).astype(dtype)
    return cols


def _arrow_table(cols: dict, feats: dict):
    import pyarrow as pa

    arrays, names = [], []
    for name, f in feats.items():
        if f["dtype"] == "video":
            continue
        v = cols[name]
        if f["shape"] == [1]:
            arrays.append(pa.array(v, type=pa.from_numpy_dtype(np.dtype(f["dtype"]))))
        else:
            flat = pa.array(np.ascontiguousarray(v).reshape(-1))
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, int(f["shape"][0])))
        names.append(name)
    return pa.Table.from_arrays(arrays, names=names)


def _size(path: Path) -> int:
    # An encoder with look-ahead may not have written a byte yet (the file appears later).
    return path.stat().st_size if path.exists() else 0


class _Rolling:
    """A sequence of files of one kind that starts a new file once ``limit_mb`` is reached."""

    def __init__(self, limit_mb: float):
        self.limit = limit_mb * 1e6
        self.chunk, self.file = 0, 0
        self.open = None

    def roll(self, chunks_size: int) -> None:
        self.file += 1
        if self.file == chunks_size:
            self.chunk, self.file = self.chunk + 1, 0


def export_episodes(  # noqa: PLR0915 - one pass over episodes writing four kinds of file
    episodes: Sequence[Episode],
    out,
    *,
    codec: str = "h264",
    robot_type: Optional[str] = None,
    data_files_size_in_mb: float = 100,
    video_files_size_in_mb: float = 200,
    chunks_size: int = 1000,
    sources: Optional[Sequence[str]] = None,
    progress: bool = True,
) -> dict:
    """Write ``episodes`` as a LeRobot v3.0 dataset at ``out`` (which must not exist).

    Returns a summary: episodes, frames, the output path and bytes per kind of file.
    """
    import pyarrow.parquet as pq
    from tqdm import tqdm

    if codec not in CODECS:
        raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} exists; export writes a new dataset and overwrites nothing")
    if len(episodes) == 0:
        raise ValueError("nothing to export: no episodes")
    first = episodes[0]
    feats = features_of(first, codec)
    tasks: List[str] = []
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        data, videos = _Rolling(data_files_size_in_mb), {}
        for cam in first.camera_names:
            videos[cam] = _Rolling(video_files_size_in_mb)
            videos[cam].frames = 0
        rows, per_episode_stats, ep_meta, start = [], [], [], 0
        for i in tqdm(range(len(episodes)), desc="export", unit="ep", disable=not progress):
            ep = first if i == 0 else episodes[i]
            _check_fits(i, ep, first)
            task = ep.instruction or ep.task
            if task not in tasks:
                tasks.append(task)
            cols = _frame_columns(ep, feats, i, start, tasks.index(task))
            table = _arrow_table(cols, feats)
            if data.open is None:
                path = tmp / DATA_PATH.format(chunk_index=data.chunk, file_index=data.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                data.open = (pq.ParquetWriter(path, table.schema, compression="snappy"), path)
            data.open[0].write_table(table)
            row = {
                "episode_index": i,
                "tasks": [task],
                "length": len(ep),
                "data/chunk_index": data.chunk,
                "data/file_index": data.file,
                "dataset_from_index": start,
                "dataset_to_index": start + len(ep),
            }
            for c, cam in enumerate(first.camera_names):
                v, key = videos[cam], f"observation.images.{cam}"
                if v.open is None:
                    path = tmp / VIDEO_PATH.format(
                        video_key=key, chunk_index=v.chunk, file_index=v.file
                    )
                    h, w = ep.images.shape[2:4]
                    v.open = VideoWriter(path, w, h, ep.fps, codec)
                    v.frames = 0
                row[f"videos/{key}/chunk_index"] = v.chunk
                row[f"videos/{key}/file_index"] = v.file
                row[f"videos/{key}/from_timestamp"] = v.frames / ep.fps
                v.open.write(ep.images[:, c])
                v.frames = v.open.frames
                row[f"videos/{key}/to_timestamp"] = v.frames / ep.fps
            stats = feature_stats(
                cols,
                feats,
                {
                    f"observation.images.{c}": ep.images[:, j]
                    for j, c in enumerate(first.camera_names)
                },
            )
            per_episode_stats.append(stats)
            for name, s in stats.items():
                for k, val in s.items():
                    row[f"stats/{name}/{k}"] = val.tolist()
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
            rows.append(row)
            ep_meta.append(
                {
                    "seed": int(ep.seed),
                    "task": ep.task,
                    "instruction": ep.instruction,
                    "robot": ep.robot,
                    "success": ep.success,
                    "stages_completed": int(ep.stages_completed),
                    "truncation": ep.truncation,
                    **({"source_file": str(sources[i])} if sources else {}),
                }
            )
            start += len(ep)
            # A file is closed once it reached its size; the next episode starts the next one.
            if _size(data.open[1]) >= data.limit:
                data.open[0].close()
                data.open = None
                data.roll(chunks_size)
            for v in videos.values():
                if _size(v.open.path) >= v.limit:
                    v.open.close()
                    v.open = None
                    v.roll(chunks_size)
        if data.open is not None:
            data.open[0].close()
        for v in videos.values():
            if v.open is not None:
                v.open.close()
        _write_meta(
            tmp,
            rows,
            tasks,
            feats,
            first,
            ep_meta,
            per_episode_stats,
            {
                "codec": codec,
                "robot_type": robot_type or first.robot,
                "chunks_size": chunks_size,
                "data_files_size_in_mb": data_files_size_in_mb,
                "video_files_size_in_mb": video_files_size_in_mb,
            },
        )
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    sizes = {}
    for kind in ("data", "videos", "meta"):
        sizes[kind] = sum(p.stat().st_size for p in (out / kind).rglob("*") if p.is_file())
    return {"out": str(out), "episodes": len(episodes), "frames": start, "bytes": sizes}


def _write_meta(tmp, rows, tasks, feats, first, ep_meta, per_episode_stats, opts) -> None:
    """meta/: the episodes' rows, the tasks, info.json, stats.json and robottt.json."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy")
    write_tasks(tmp, tasks)
    n = len(rows)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": opts["robot_type"],
        "total_episodes": n,
        "total_frames": sum(r["length"] for r in rows),
        "total_tasks": len(tasks),
        "chunks_size": opts["chunks_size"],
        "data_files_size_in_mb": opts["data_files_size_in_mb"],
        "video_files_size_in_mb": opts["video_files_size_in_mb"],
        "fps": int(first.fps) if float(first.fps).is_integer() else float(first.fps),
        "splits": {"train": f"0:{n}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": feats,
    }
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (tmp / "meta" / "stats.json").write_text(
        json.dumps(
            {
                k: {s: v.tolist() for s, v in d.items()}
                for k, d in aggregate_stats(per_episode_stats).items()
            },
            indent=4,
        )
    )
    names = feats["observation.state"]["names"]
    extra = {
        "format": EXTRA_FORMAT,
        "mapping": {
            "cameras": {cam: f"observation.images.{cam}" for cam in first.camera_names},
            "joint_units": "rad",
            "gripper": {"closed": 0.0, "open": 1.0},
            "gripper_names": [n for n in names if "gripper" in n],
            "resize": "squash",
        },
        "action_horizon": None if first.action_chunk is None else int(first.action_chunk.shape[1]),
        "codec": opts["codec"],
        "episodes": ep_meta,
    }
    (tmp / "meta" / "robottt.json").write_text(json.dumps(extra, indent=2))
