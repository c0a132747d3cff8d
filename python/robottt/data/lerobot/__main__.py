"""``python -m robottt.data.lerobot``: look at, import, and export LeRobot v3.0 datasets.

::

    python -m robottt.data.lerobot info PATH
    python -m robottt.data.lerobot import PATH --image-size 32 [--mapping MAP.toml]
    python -m robottt.data.lerobot export LOG.mcap|DIR ... --out PATH [--codec lossless]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import List, Optional


def _info(a) -> int:
    from robottt.data.lerobot import read_info

    info = read_info(a.path)
    frames = sum(int(e.get("length", 0)) for e in info.episodes)
    print(
        f"{info.root}: LeRobot {info.info['codebase_version']}, robot {info.info.get('robot_type')}"
    )
    print(
        f"  {len(info.episodes)} episodes, {frames} frames at {info.fps:g} fps "
        f"({frames / info.fps / 60:.1f} min), {len(info.tasks)} tasks"
    )
    print("  features:")
    for name, f in info.features.items():
        extra = ""
        if f.get("dtype") == "video":
            v = f.get("info") or {}
            extra = f" {v.get('video.codec', '?')} {v.get('video.pix_fmt', '')}"
        names = f.get("names")
        shown = f" names {names}" if isinstance(names, list) and len(names) <= 16 else ""
        print(f"    {name}: {f['dtype']} {f['shape']}{extra}{shown}")
    for i, t in enumerate(info.tasks[:10]):
        print(f"  task {i}: {t!r}")
    if info.extra is not None:
        print(
            f"  written by robottt (meta/robottt.json): mapping {json.dumps(info.extra['mapping'])}"
        )
    else:
        print("  not written by robottt: importing it needs a mapping (docs/lerobot.md)")
    return 0


def _import(a) -> int:
    from robottt.data.lerobot import Mapping, load_lerobot
    from robottt.data.lerobot.read import default_cache_dir

    mapping = Mapping.load(a.mapping) if a.mapping else None
    cache = None if a.no_cache else (a.cache or default_cache_dir())
    t0 = time.perf_counter()
    eps = load_lerobot(a.path, mapping, image_size=a.image_size, cache_dir=cache, workers=a.workers)
    dt = time.perf_counter() - t0
    frames = sum(len(e) for e in eps)
    print(
        f"{len(eps)} episodes, {frames} timesteps, {eps[0].images.shape[1]} cameras at "
        f"{eps[0].images.shape[2]}², in {dt:.1f} s: {frames / dt:,.0f} timesteps/s "
        f"(cache {cache})"
    )
    return 0


def _export(a) -> int:
    from robottt.data.dataset import episode_files
    from robottt.data.lerobot import export_episodes
    from robottt.episode_log import read_episode

    files: List[Path] = []
    for p in a.logs:
        files += episode_files(p) if Path(p).is_dir() else [Path(p)]
    eps = []
    for f in files:
        try:
            eps.append(read_episode(f))
        except Exception as e:  # the reader's error types: name the file
            raise SystemExit(f"robottt.data.lerobot export: cannot read {f}: {e}") from e
    s = export_episodes(
        eps, a.out, codec=a.codec, robot_type=a.robot_type, sources=[str(f) for f in files]
    )
    mb = {k: f"{v / 1e6:.2f} MB" for k, v in s["bytes"].items()}
    print(f"wrote {s['out']}: {s['episodes']} episodes, {s['frames']} frames, {mb}")
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    from robottt.data.lerobot.video import CODECS

    p = argparse.ArgumentParser(prog="python -m robottt.data.lerobot", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    pi = sub.add_parser("info", help="what a dataset holds")
    pi.add_argument("path", type=Path)
    pm = sub.add_parser("import", help="decode into the training cache; report the speed")
    pm.add_argument("path", type=Path)
    pm.add_argument("--mapping", type=Path, help="TOML/JSON mapping (docs/lerobot.md)")
    pm.add_argument("--image-size", type=int, help="the policy's square input (default: native)")
    pm.add_argument("--cache", type=Path, help="decoded-frame cache (default ~/.cache/robottt)")
    pm.add_argument("--no-cache", action="store_true")
    pm.add_argument("--workers", type=int, default=2, help="video files decoded at once")
    pe = sub.add_parser("export", help="MCAP episode logs → a LeRobot v3.0 dataset")
    pe.add_argument("logs", nargs="+", help="*.mcap files or directories of them")
    pe.add_argument("--out", type=Path, required=True, help="the new dataset (must not exist)")
    pe.add_argument("--codec", choices=sorted(CODECS), default="h264")
    pe.add_argument("--robot-type", help="info.json's robot_type (default: the episodes' robot)")
    a = p.parse_args(argv)
    try:
        return {"info": _info, "import": _import, "export": _export}[a.cmd](a)
    except (ValueError, FileExistsError) as e:  # LeRobotFormatError is a ValueError
        print(f"robottt.data.lerobot {a.cmd}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
