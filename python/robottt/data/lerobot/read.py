"""Import: a LeRobot v3.0 dataset → episodes for the trainer (docs/lerobot.md, "Import").

The tables are read with pyarrow and the videos decoded with PyAV, each video file once,
in order, straight to the training resolution; the decoded frames are cached on disk
(``cache_dir``, keyed by the file's path, size, mtime and the resolution), so a second
run reads arrays instead of decoding. A video frame is found by LeRobot's rule: the
episode's ``from_timestamp`` plus the frame's ``timestamp``, within ``TOLERANCE_S``.
"""

from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from robottt.data.episode import SOURCES, Episode
from robottt.data.lerobot.layout import (
    TOLERANCE_S,
    DatasetInfo,
    LeRobotFormatError,
    column_array,
    read_info,
)
from robottt.data.lerobot.mapping import Mapping, select, to_policy_units
from robottt.data.lerobot.video import decode_video


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "robottt" / "lerobot"


def mapping_of(info: DatasetInfo, mapping: Optional[Mapping]) -> Mapping:
    """The mapping given, else the one a dataset of ours carries; else a clear error."""
    if mapping is not None:
        return mapping
    if info.extra is not None and "mapping" in info.extra:
        return Mapping.from_dict(info.extra["mapping"], where=f"{info.root}/meta/robottt.json")
    cams = {k.rsplit(".", 1)[-1]: k for k in info.video_keys + info.image_keys}
    raise LeRobotFormatError(
        f"{info.root} was not written by robottt, so its units are unknown: give a mapping "
        f"(--lerobot-mapping FILE, docs/lerobot.md). Its features: "
        + ", ".join(f"{k} {f['dtype']}{f['shape']}" for k, f in info.features.items())
        + f"; a start: cameras = {cams}, joint_units = 'rad' or 'deg', "
        "gripper = {closed = ..., open = ...}"
    )


def _video_cache(path: Path, size: int, mode: str, cache_dir: Optional[Path]):
    """The decoded frames of one video file at ``size``, from the cache or decoded now."""
    if cache_dir is None:
        return decode_video(path, size, mode)
    st = path.stat()
    key = hashlib.sha256(
        f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{size}|{mode}".encode()
    ).hexdigest()[:24]
    frames_p, stamps_p = cache_dir / f"{key}.frames.npy", cache_dir / f"{key}.stamps.npy"
    if frames_p.is_file() and stamps_p.is_file():
        return np.load(frames_p, mmap_mode="r", allow_pickle=False), np.load(
            stamps_p, allow_pickle=False
        )
    frames, stamps = decode_video(path, size, mode)
    cache_dir.mkdir(parents=True, exist_ok=True)
    for p, a in ((frames_p, frames), (stamps_p, stamps)):
        tmp = p.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.save(f, a)
        os.replace(tmp, p)  # a cache entry is whole or absent
    return frames, stamps


def _frames_at(frames, stamps, query: np.ndarray, fps: float, where: str) -> np.ndarray:
    """The decoded frames at the query times (s), each within TOLERANCE_S (LeRobot's rule)."""
    idx = np.clip(np.round(query * fps).astype(np.int64), 0, max(len(stamps) - 1, 0))
    if len(stamps) == 0:
        raise LeRobotFormatError(f"{where}: the video has no frames")
    off = np.abs(stamps[idx] - query)
    bad = off >= TOLERANCE_S
    if bad.any():
        # Timestamps may not sit on the fps grid: search the nearest decoded frame.
        j = np.searchsorted(stamps, query[bad])
        lo, hi = np.clip(j - 1, 0, len(stamps) - 1), np.clip(j, 0, len(stamps) - 1)
        pick = np.where(np.abs(stamps[lo] - query[bad]) <= np.abs(stamps[hi] - query[bad]), lo, hi)
        idx[bad] = pick
        off = np.abs(stamps[idx] - query)
        if (off >= TOLERANCE_S).any():
            i = int(np.argmax(off))
            raise LeRobotFormatError(
                f"{where}: no video frame at {query[i]:.6f} s (nearest {stamps[idx[i]]:.6f} s, "
                f"{len(stamps)} frames decoded): the episode's timestamps and the video disagree"
            )
    return np.asarray(frames[idx])


def _data_tables(info: DatasetInfo, rows: List[dict]):
    import pyarrow.parquet as pq

    files = sorted({(int(r["data/chunk_index"]), int(r["data/file_index"])) for r in rows})
    tables = {}
    for chunk, file in files:
        p = info.data_path(chunk, file)
        if not p.is_file():
            raise LeRobotFormatError(f"{p} is missing (named by meta/episodes)")
        try:
            tables[(chunk, file)] = pq.read_table(p)
        except Exception as e:  # pyarrow's errors: name the file
            raise LeRobotFormatError(f"{p}: not a readable parquet file ({e})") from e
    return tables


def load_lerobot(
    root,
    mapping: Optional[Mapping] = None,
    *,
    image_size: Optional[int] = None,
    episodes: Optional[Sequence[int]] = None,
    cache_dir: Optional[Path] = None,
    workers: int = 2,
    progress: bool = True,
) -> List[Episode]:
    """The dataset at ``root`` as :class:`Episode` s in the policy's units and resolution.

    ``image_size``: the square the frames are brought to (default: the videos' size,
    which must then be square); ``mapping``: see :mod:`robottt.data.lerobot.mapping`
    (default: the dataset's own ``meta/robottt.json``); ``cache_dir``: where decoded
    frames are kept (``None`` → no cache).
    """
    from tqdm import tqdm

    info = read_info(root)
    m = mapping_of(info, mapping)
    rows = info.episodes if episodes is None else [info.episodes[i] for i in episodes]
    if not rows:
        raise LeRobotFormatError(f"{info.root}: no episodes to read")
    cams = _camera_keys(info, m)
    size = int(image_size) if image_size else _native_size(info, cams)
    # Every video file the episodes need, decoded once (two at a time: PyAV decodes outside
    # the GIL).
    needed = sorted(
        {
            (key, int(r[f"videos/{key}/chunk_index"]), int(r[f"videos/{key}/file_index"]))
            for r in rows
            for key in cams.values()
            if info.features[key]["dtype"] == "video"
        }
    )
    decoded: Dict[tuple, tuple] = {}
    with ThreadPoolExecutor(max(1, workers)) as pool:
        jobs = {
            k: pool.submit(_video_cache, info.video_path(*k), size, m.resize, cache_dir)
            for k in needed
        }
        for k in tqdm(needed, desc="decode videos", unit="file", disable=not progress):
            decoded[k] = jobs[k].result()
    tables = _data_tables(info, rows)
    state_cols, state_names = select(info.features, m.state, m.state_names, "state")
    action_cols, action_names = select(info.features, m.action, m.action_names, "action")
    out = []
    for r in tqdm(rows, desc="episodes", unit="ep", disable=not progress):
        out.append(
            _episode(
                info,
                m,
                r,
                tables,
                decoded,
                cams,
                size,
                (state_cols, state_names),
                (action_cols, action_names),
            )
        )
    return out


def _camera_keys(info: DatasetInfo, m: Mapping) -> Dict[str, str]:
    for cam, key in m.cameras.items():
        f = info.features.get(key)
        if f is None or f.get("dtype") not in ("video", "image"):
            raise LeRobotFormatError(
                f"camera {cam!r} maps to {key!r}, which is not a video or image feature of "
                f"{info.root} (cameras there: {info.video_keys + info.image_keys})"
            )
        if f["dtype"] == "image":
            raise LeRobotFormatError(
                f"camera {cam!r} ({key!r}) is stored as PNG images in the data files; this "
                "importer reads video features (LeRobot's default, use_videos=True)"
            )
    return dict(m.cameras)


def _native_size(info: DatasetInfo, cams: Dict[str, str]) -> int:
    sizes = {tuple(info.features[k]["shape"][:2]) for k in cams.values()}
    if len(sizes) != 1 or next(iter(sizes))[0] != next(iter(sizes))[1]:
        raise LeRobotFormatError(
            f"the cameras' frames are {sorted(sizes)} (H, W): give image_size, the square the "
            "policy takes (the mapping's resize says squash or crop)"
        )
    return int(next(iter(sizes))[0])


def _columns(table, names_cols, where: str, features: dict) -> np.ndarray:
    cols, _ = names_cols
    arrays = {}
    for key, _ in cols:
        if key not in arrays:
            arrays[key] = column_array(table, key, features[key]["shape"], where)
    return np.stack([arrays[k][:, i] for k, i in cols], axis=1) if cols else None


def _episode(info, m, r, tables, decoded, cams, size, state_sel, action_sel) -> Episode:
    i = int(r["episode_index"])
    where = f"{info.root} episode {i}"
    table = tables[(int(r["data/chunk_index"]), int(r["data/file_index"]))]
    import pyarrow.compute as pc

    ep_rows = table.filter(pc.equal(table.column("episode_index"), i))
    t = ep_rows.num_rows
    if t != int(r.get("length", t)) or t == 0:
        raise LeRobotFormatError(
            f"{where}: {t} frames in the data, meta/episodes says {r.get('length')}"
        )
    frame = column_array(ep_rows, "frame_index", [1], where).astype(np.int64)
    order = np.argsort(frame, kind="stable")
    ep_rows = ep_rows.take(order)
    if not np.array_equal(frame[order], np.arange(t)):
        raise LeRobotFormatError(f"{where}: frame_index is not 0..{t - 1}")
    ts = column_array(ep_rows, "timestamp", [1], where).astype(np.float64)
    feats = info.features
    state = to_policy_units(
        _columns(ep_rows, state_sel, where, feats), state_sel[1], m, "state", where
    )
    action = to_policy_units(
        _columns(ep_rows, action_sel, where, feats), action_sel[1], m, "action", where
    )
    images = np.zeros((t, len(cams), size, size, 3), np.uint8)
    for c, key in enumerate(cams.values()):
        k = (key, int(r[f"videos/{key}/chunk_index"]), int(r[f"videos/{key}/file_index"]))
        frames, stamps = decoded[k]
        query = float(r[f"videos/{key}/from_timestamp"]) + ts
        images[:, c] = _frames_at(frames, stamps, query, info.fps, f"{where} {key}")
    names = set(ep_rows.column_names)

    def col(name, default):
        return column_array(ep_rows, name, [1], where) if name in names else default

    is_first = col("robottt.is_first", np.arange(t) == 0).astype(bool)
    context_only = col("robottt.context_only", np.zeros(t, bool)).astype(bool)
    supervise = col("robottt.supervise", np.ones(t, bool)).astype(bool)
    source = col("robottt.source", np.zeros(t, np.int64))
    if source.min() < 0 or source.max() >= len(SOURCES):
        raise LeRobotFormatError(f"{where}: robottt.source outside 0..{len(SOURCES) - 1}")
    chunk = None
    horizon = (info.extra or {}).get("action_horizon")
    if horizon and "robottt.action_chunk" in names:
        flat = column_array(
            ep_rows, "robottt.action_chunk", feats["robottt.action_chunk"]["shape"], where
        )
        chunk = flat.reshape(t, int(horizon), -1).astype(np.float32)
    ours = (info.extra or {}).get("episodes") or []  # meta/robottt.json's, per episode
    meta = ours[i] if i < len(ours) else {}
    task_index = int(column_array(ep_rows, "task_index", [1], where)[0])
    if not 0 <= task_index < len(info.tasks):
        raise LeRobotFormatError(f"{where}: task_index {task_index} not in meta/tasks.parquet")
    return Episode(
        images=images,
        state=state,
        action=action,
        is_first=is_first,
        context_only=context_only,
        supervise=supervise,
        source=source.astype(np.uint8),
        stage=col("robottt.stage", np.zeros(t, np.int64)).astype(np.int32),
        instruction=m.instruction if m.instruction is not None else info.tasks[task_index],
        camera_names=list(cams),
        fps=info.fps,
        robot=str(meta.get("robot") or info.info.get("robot_type") or ""),
        task=str(meta.get("task", "")),
        seed=int(meta.get("seed", i)),
        success=meta.get("success"),
        stages_completed=int(meta.get("stages_completed", 0)),
        action_chunk=chunk,
        truncation=meta.get("truncation"),
        stamp_ns=_u64(col("robottt.stamp_ns", None)),
        latency_ns=_u64(col("robottt.latency_ns", None)),
    )


def _u64(a: Optional[np.ndarray]) -> Optional[np.ndarray]:
    # Parquet has no unsigned 64-bit type LeRobot reads; the log's stamps are uint64.
    return None if a is None else np.asarray(a, np.int64).astype(np.uint64)
