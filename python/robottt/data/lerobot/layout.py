"""LeRobot's dataset layout v3.0, as its writer lays it out (docs/lerobot.md, "The layout").

::

    meta/info.json  meta/stats.json  meta/tasks.parquet
    meta/episodes/chunk-XXX/file-YYY.parquet   one row per episode, in episode order
    data/chunk-XXX/file-YYY.parquet            the frames of many episodes, no video columns
    videos/<key>/chunk-XXX/file-YYY.mp4        many episodes a file, one after the other

Only pyarrow is needed to read and write the tables (no pandas, no ``lerobot``). Every
file is read with its sizes checked against ``info.json`` before anything is trusted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
#: The per-frame columns every v3.0 dataset has, after its own features.
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: ``timestamp`` against ``frame_index / fps``, and a video frame against its query (LeRobot's).
TOLERANCE_S = 1e-4
#: A bound on what a table may claim, so that a corrupt count allocates nothing.
MAX_FRAMES = 1 << 31


class LeRobotFormatError(ValueError):
    """A LeRobot dataset that is not v3.0, or whose files disagree with its metadata."""


@dataclass
class DatasetInfo:
    """What ``meta/`` says: the features, the episodes' rows and the tasks."""

    root: Path
    info: dict
    episodes: List[dict]
    tasks: List[str]
    extra: Optional[dict] = None  # meta/robottt.json, in datasets this project wrote
    stats: Optional[dict] = field(default=None, repr=False)

    @property
    def fps(self) -> float:
        return float(self.info["fps"])

    @property
    def features(self) -> Dict[str, dict]:
        return self.info["features"]

    @property
    def video_keys(self) -> List[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    @property
    def image_keys(self) -> List[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "image"]

    def data_path(self, chunk: int, file: int) -> Path:
        return self.root / self.info["data_path"].format(chunk_index=chunk, file_index=file)

    def video_path(self, key: str, chunk: int, file: int) -> Path:
        return self.root / self.info["video_path"].format(
            video_key=key, chunk_index=chunk, file_index=file
        )


def read_info(root) -> DatasetInfo:
    """``meta/`` of a dataset, checked: the version, the features and the episode rows."""
    import pyarrow.parquet as pq

    root = Path(root)
    path = root / "meta" / "info.json"
    if not root.is_dir():
        raise LeRobotFormatError(f"{root} is not a directory")
    if not path.is_file():
        raise LeRobotFormatError(f"{root} is not a LeRobot dataset: it has no meta/info.json")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LeRobotFormatError(f"{path}: not JSON ({e})") from e
    _check_info(info, path)
    episodes = []
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files and info["total_episodes"] > 0:
        raise LeRobotFormatError(f"{root}: no meta/episodes/chunk-*/file-*.parquet")
    for f in files:
        table = _read_table(pq, f)
        cols = [c for c in table.column_names if not c.startswith("stats/")]
        episodes += table.select(cols).to_pylist()
    held = [e.get("episode_index") for e in episodes]
    if held != list(range(info["total_episodes"])):
        raise LeRobotFormatError(
            f"{root}: meta/episodes holds episodes {held[:8]}…, "
            f"info.json says total_episodes = {info['total_episodes']} (rows must be 0..N-1)"
        )
    stats_path = root / "meta" / "stats.json"
    extra_path = root / "meta" / "robottt.json"
    return DatasetInfo(
        root=root,
        info=info,
        episodes=episodes,
        tasks=read_tasks(root),
        extra=json.loads(extra_path.read_text()) if extra_path.is_file() else None,
        stats=json.loads(stats_path.read_text()) if stats_path.is_file() else None,
    )


def _check_info(info: dict, path: Path) -> None:
    if not isinstance(info, dict):
        raise LeRobotFormatError(f"{path}: not a JSON object")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise LeRobotFormatError(
            f"{path}: codebase_version {version!r}; this reader takes LeRobot's "
            f"{CODEBASE_VERSION!r} layout only (convert older datasets with LeRobot's "
            "convert_dataset_v21_to_v30 first)"
        )
    problems = []
    for key in ("fps", "features", "total_episodes", "total_frames", "data_path"):
        if key not in info:
            problems.append(f"no {key!r}")
    if problems:
        raise LeRobotFormatError(f"{path}: " + "; ".join(problems))
    fps = info["fps"]
    if not isinstance(fps, (int, float)) or not 0 < fps < 10_000:
        problems.append(f"fps must be a number in (0, 10000), got {fps!r}")
    for key in ("total_episodes", "total_frames"):
        v = info[key]
        if not isinstance(v, int) or not 0 <= v < MAX_FRAMES:
            problems.append(f"{key} must be an integer in [0, 2^31), got {v!r}")
    feats = info["features"]
    if not isinstance(feats, dict):
        problems.append("features must be an object")
    else:
        for name, f in feats.items():
            if not isinstance(f, dict) or "dtype" not in f or not isinstance(f.get("shape"), list):
                problems.append(f"feature {name!r} needs a dtype and a shape list")
            elif not all(isinstance(n, int) and 0 < n < 1 << 16 for n in f["shape"]):
                problems.append(f"feature {name!r} has shape {f['shape']}")
    if any(f.get("dtype") == "video" for f in feats.values()) and not info.get("video_path"):
        problems.append("video features but no video_path")
    if problems:
        raise LeRobotFormatError(f"{path}: " + "; ".join(problems))


def _read_table(pq, path: Path):
    try:
        return pq.read_table(path)
    except Exception as e:  # pyarrow's ArrowInvalid, OSError: name the file
        raise LeRobotFormatError(f"{path}: not a readable parquet file ({e})") from e


def read_tasks(root: Path) -> List[str]:
    """``meta/tasks.parquet``: the task strings by ``task_index`` (the pandas index column)."""
    import pyarrow.parquet as pq

    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        raise LeRobotFormatError(f"{root}: no meta/tasks.parquet")
    table = _read_table(pq, path)
    meta = table.schema.metadata or {}
    name = None
    if b"pandas" in meta:
        cols = json.loads(meta[b"pandas"]).get("index_columns") or []
        name = cols[0] if cols and isinstance(cols[0], str) else None
    for candidate in (name, "task", "__index_level_0__"):
        if candidate and candidate in table.column_names:
            name = candidate
            break
    else:
        raise LeRobotFormatError(f"{path}: no task string column ({table.column_names})")
    if "task_index" not in table.column_names:
        raise LeRobotFormatError(f"{path}: no task_index column")
    rows = sorted(zip(table.column("task_index").to_pylist(), table.column(name).to_pylist()))
    if [i for i, _ in rows] != list(range(len(rows))):
        raise LeRobotFormatError(f"{path}: task_index must be 0..N-1, got {[i for i, _ in rows]}")
    return [str(t) for _, t in rows]


def write_tasks(root: Path, tasks: List[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes it: the task string as the (named) index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "task": pa.array(tasks, pa.string()),
        }
    )
    # pandas' schema metadata, so that pandas (LeRobot's reader) makes "task" the index.
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(table, root / "meta" / "tasks.parquet")


def column_array(table, name: str, shape: list, where: str) -> np.ndarray:
    """A feature's column as ``[rows, *shape]`` (scalars ``[rows]``), its lengths checked."""
    if name not in table.column_names:
        raise LeRobotFormatError(f"{where}: no column {name!r}")
    col = table.column(name).combine_chunks()
    n = len(col)
    if shape == [1]:
        return np.asarray(col.to_numpy(zero_copy_only=False))
    import pyarrow as pa

    values = col
    for _ in shape:
        if not (pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type)):
            break
        if values.null_count:
            raise LeRobotFormatError(f"{where}: column {name!r} has null rows")
        values = values.flatten()
    flat = np.asarray(values.to_numpy(zero_copy_only=False))
    want = n * int(np.prod(shape))
    if flat.size != want:
        raise LeRobotFormatError(
            f"{where}: column {name!r} holds {flat.size} values, {n} rows of shape {shape} "
            f"need {want}"
        )
    return flat.reshape(n, *shape)
