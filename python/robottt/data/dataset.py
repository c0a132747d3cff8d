"""A dataset directory of MCAP episode logs, read through the Rust reader (docs/design.md §6)."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import List, Union

from robottt.data.episode import Episode


def _read_episode_fn():
    try:
        module = importlib.import_module("robottt.episode_log")
    except (
        ImportError,
        AttributeError,
    ) as e:  # AttributeError: a native module older than the wrapper
        raise ImportError(
            "reading MCAP episodes needs robottt.episode_log (the Rust MCAP reader in the "
            "native module robottt._engine); build or rebuild it with `make setup` (maturin "
            f"develop) first. Import failed: {type(e).__name__}: {e}"
        ) from e
    fn = getattr(module, "read_episode", None)
    if fn is None:
        raise ImportError("robottt.episode_log has no read_episode(path) -> Episode")
    return fn


def episode_files(directory: Union[str, Path]) -> List[Path]:
    """The ``*.mcap`` files directly in ``directory``, sorted by name."""
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"dataset directory {str(d)!r} does not exist or is not a directory")
    files = sorted(p for p in d.glob("*.mcap") if p.is_file())
    if not files:
        raise ValueError(f"dataset directory {str(d)!r} has no *.mcap episode files")
    return files


def load_episode_dir(directory: Union[str, Path]) -> List[Episode]:
    """Every episode of a dataset directory, one ``robottt.episode_log.read_episode`` per file."""
    files = episode_files(directory)
    read_episode = _read_episode_fn()
    episodes = []
    for path in files:
        try:
            ep = read_episode(str(path))
        except Exception as e:  # the reader's own error types; name the file
            raise ValueError(f"could not read episode {str(path)!r}: {e}") from e
        if not isinstance(ep, Episode):
            raise ValueError(
                f"read_episode({str(path)!r}) returned {type(ep).__name__}, not an Episode"
            )
        if len(ep) == 0:
            continue
        episodes.append(ep)
    if not episodes:
        raise ValueError(f"dataset directory {str(directory)!r}: every episode file is empty")
    return episodes
