"""Import speed of a LeRobot v3.0 dataset into a cold training cache (docs/lerobot.md, "Speed").

    .venv/bin/python benches/lerobot_import.py [--episodes 100] [--steps 300] [--cams 2]
        [--size 224] [--codec av1] [--image-size 64 128] [--workers 2]

Builds (once, under benches/out/) a dataset of ``episodes × steps`` timesteps with ``cams``
cameras at ``size × size`` in LeRobot's own codec (AV1, 4:2:0, a key frame every 2), from
procedural frames (moving discs on a gradient, ``--noise σ`` adds sensor noise: decoding
cost grows with what is left to code, and clean drawings compress far better than camera
frames). Then, per training resolution, loads it with an
empty cache: the videos decoded once each and scaled, the tables read, the episodes built.
Prints timesteps per second; nothing else may run on the machine meanwhile.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import cpu_model

OUT = Path(__file__).resolve().parent / "out"


class _Procedural:
    """A lazy sequence of episodes: each built when asked, so the set never sits in memory."""

    def __init__(self, episodes: int, steps: int, cams: int, size: int, noise: float = 0.0):
        self.n, self.steps, self.cams, self.size, self.noise = episodes, steps, cams, size, noise
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
        self.base = np.stack([xx, yy, 0.5 * (xx + yy)], -1)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, e: int):
        from robottt.data import Episode

        if not 0 <= e < self.n:
            raise IndexError(e)
        rng = np.random.default_rng(e)
        t = np.arange(self.steps)[:, None]
        centers = rng.uniform(0.2, 0.8, (self.cams, 3, 2))
        images = np.empty((self.steps, self.cams, self.size, self.size, 3), np.uint8)
        grid = np.stack(np.mgrid[0 : self.size, 0 : self.size], -1) / self.size
        for c in range(self.cams):
            img = np.repeat(self.base[None], self.steps, axis=0).copy()
            for k in range(3):
                path = centers[c, k] + 0.15 * np.hstack([np.sin(t / 20 + k), np.cos(t / 25 + k)])
                d = np.linalg.norm(grid[None] - path[:, None, None], axis=-1)
                img[..., k] = np.where(d < 0.08, 1.0, img[..., k])
            if self.noise:  # sensor noise: real frames do not compress like clean drawings
                img += rng.normal(0, self.noise / 255, img.shape).astype(np.float32)
            images[:, c] = (np.clip(img, 0, 1) * 255).astype(np.uint8)
        q = np.sin(t / 30 + np.arange(14)).astype(np.float32) * 0.5
        q[:, [6, 13]] = 0.5
        return Episode(
            images=images,
            state=q,
            action=q,
            is_first=np.arange(self.steps) == 0,
            context_only=np.zeros(self.steps, bool),
            supervise=np.ones(self.steps, bool),
            source=np.zeros(self.steps, np.uint8),
            stage=np.zeros(self.steps, np.int32),
            instruction="bench",
            camera_names=[f"cam{c}" for c in range(self.cams)],
            seed=e,
        )


def build(args) -> Path:
    from robottt.data.lerobot import export_episodes

    name = f"lerobot-bench-{args.episodes}x{args.steps}x{args.cams}-{args.size}-{args.codec}"
    name += f"-noise{args.noise:g}" if args.noise else ""
    root = OUT / name
    if (root / "meta" / "info.json").is_file():
        return root
    t0 = time.perf_counter()
    frames = _Procedural(args.episodes, args.steps, args.cams, args.size, args.noise)
    export_episodes(frames, root, codec=args.codec)
    print(f"built {root} in {time.perf_counter() - t0:.0f} s")
    return root


def main() -> None:
    from robottt.data.lerobot import load_lerobot

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--cams", type=int, default=2)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--codec", default="av1")
    ap.add_argument("--image-size", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.0, help="sensor noise σ (0–255 scale)")
    ap.add_argument("--build-only", action="store_true", help="make the dataset, time nothing")
    args = ap.parse_args()
    root = build(args)
    if args.build_only:
        return
    cpu = cpu_model()
    rows = []
    for size in args.image_size:
        cache = Path(tempfile.mkdtemp(prefix="lerobot-cache-"))
        try:
            t0 = time.perf_counter()
            eps = load_lerobot(
                root, image_size=size, cache_dir=cache, workers=args.workers, progress=False
            )
            dt = time.perf_counter() - t0
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        n = sum(len(e) for e in eps)
        del eps
        rows.append({"image_size": size, "timesteps": n, "seconds": dt, "timesteps_per_s": n / dt})
        print(
            f"{args.episodes}×{args.steps} ts × {args.cams} cams {args.size}² {args.codec} → "
            f"{size}²: {n / dt:,.0f} timesteps/s ({dt:.1f} s, cold cache; {cpu})"
        )
    (OUT / "lerobot_import.json").write_text(
        json.dumps({"cpu": cpu, "args": vars(args), "rows": rows}, indent=2)
    )


if __name__ == "__main__":
    main()
