"""Look at an episode: an animated GIF (imageio) or a PNG strip of frames (matplotlib).

Works on an in-memory :class:`robottt.data.Episode` or, through
``robottt.episode_log.read_episode``, an MCAP file:
``python -m robottt.sim.viewer data/reach-cued_plain_000000.mcap --gif ep.gif --png ep.png``.
The cameras of a step are tiled left to right; frames of context-only steps (the
video pre-roll) get a thin orange border, correction steps a red one.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from robottt.data import SOURCES, Episode

_BORDER = {"human_video": (255, 150, 0), "correction": (230, 30, 30)}


def load_episode(path) -> Episode:
    """Read an MCAP episode with ``robottt.episode_log.read_episode``."""
    try:
        module = importlib.import_module("robottt.episode_log")
    except (
        ImportError,
        AttributeError,
    ) as e:  # AttributeError: a native module older than the wrapper
        raise RuntimeError(
            f"reading MCAP episodes needs robottt.episode_log (the Rust reader): {e}"
        ) from None
    return module.read_episode(str(path))


def frames(episode: Episode, scale: int = 1) -> np.ndarray:
    """uint8 ``[T, H·scale, n_cams·W·scale, 3]``: each step's cameras side by side."""
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    imgs = episode.images  # [T, C, H, W, 3]
    t, c, h, w, _ = imgs.shape
    tiled = imgs.transpose(0, 2, 1, 3, 4).reshape(t, h, c * w, 3).copy()
    for i in range(t):
        color = _BORDER.get(SOURCES[int(episode.source[i])])
        if color is not None:
            tiled[i, :1], tiled[i, -1:], tiled[i, :, :1], tiled[i, :, -1:] = (
                color,
                color,
                color,
                color,
            )
    if scale > 1:
        tiled = tiled.repeat(scale, axis=1).repeat(scale, axis=2)
    return tiled


def to_gif(episode: Episode, path, fps: Optional[float] = None, scale: int = 2) -> Path:
    """Write the episode as an animated GIF (one frame per control step)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    duration = 1.0 / float(fps or episode.fps)
    imageio.mimsave(path, list(frames(episode, scale)), duration=duration, loop=0)
    return path


def to_png_strip(episode: Episode, path, n: int = 8) -> Path:
    """Write ``n`` evenly spaced frames in a row, titled with step, stage and source."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tiled = frames(episode)
    idx = np.unique(np.linspace(0, len(tiled) - 1, min(n, len(tiled))).round().astype(int))
    aspect = tiled.shape[2] / tiled.shape[1]
    fig, axes = plt.subplots(1, len(idx), figsize=(1.8 * aspect * len(idx), 2.2), squeeze=False)
    for ax, i in zip(axes[0], idx):
        ax.imshow(tiled[i], interpolation="nearest")
        ax.set_title(f"t={i} s={episode.stage[i]}\n{SOURCES[int(episode.source[i])]}", fontsize=7)
        ax.axis("off")
    outcome = "success" if episode.success else "failure" if episode.success is not None else "?"
    fig.suptitle(
        f"{episode.task} seed {episode.seed}: {outcome} — {episode.instruction}", fontsize=8
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Episode (MCAP) → GIF and/or PNG strip.")
    ap.add_argument("episode", type=Path)
    ap.add_argument("--gif", type=Path)
    ap.add_argument("--png", type=Path)
    ap.add_argument("--frames", type=int, default=8)
    a = ap.parse_args(argv)
    if not a.gif and not a.png:
        print("error: give --gif and/or --png", file=sys.stderr)
        return 2
    from robottt import EngineError

    try:
        ep = load_episode(a.episode)
    except (EngineError, OSError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.gif:
        print(f"wrote {to_gif(ep, a.gif)}")
    if a.png:
        print(f"wrote {to_png_strip(ep, a.png, a.frames)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
