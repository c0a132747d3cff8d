"""What crash-resume costs per step (docs/serve.md "Crash-resume").

For each preset, a randomly initialised checkpoint (the fast-weight state's size depends
only on the shapes) served by ``robottt-serve`` (release) three ways, interleaved in
rounds so that a drift of the machine hits all of them: no ``--state-dir``, ``--state-dir``
with a write after every observation (the default), and every 10. A Python client sends
the same observations; per run: the round trip p50 / p99 seen by the client, and the
daemon's own summary of the writes (count, bytes, mean and max µs).

    .venv/bin/python benches/resume_cost.py [--presets tiny small] [--steps 300]
        [--rounds 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benches"))

from machine import cpu_model  # noqa: E402


def checkpoint(preset: str, out: Path) -> tuple:
    import torch
    from robottt.export import save_policy
    from robottt.model import PolicyConfig, RoboTTTPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig.preset(preset)
    policy = RoboTTTPolicy(cfg).eval()
    path = out / f"{preset}.safetensors"
    save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
    return path, cfg


def run_once(exe, ckpt, cfg, steps: int, extra: list) -> dict:
    from robottt import client as rc
    from robottt.rollout.serve import SIM_GUARD_ARGS, ServeProcess

    robot = f"bench-resume-{uuid.uuid4().hex[:8]}"
    proc = ServeProcess(exe, ckpt, robot, extra_args=[*SIM_GUARD_ARGS, *extra])
    rng = np.random.default_rng(0)
    s = cfg.image_size
    rtt = []
    try:
        with rc.RobotClient(robot, timeout=30) as client:
            for t in range(steps):
                obs = {
                    "images": rng.integers(0, 256, (cfg.n_cams, s, s, 3), dtype=np.uint8),
                    "state": (0.05 * rng.normal(size=cfg.state_dim)).astype(np.float32),
                    "is_first": t == 0,
                }
                t0 = time.perf_counter_ns()
                client.step(obs)
                rtt.append(time.perf_counter_ns() - t0)
    finally:
        proc.stop()
    us = np.asarray(rtt[10:], dtype=np.float64) / 1e3
    out = {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}
    for line in proc.lines:
        m = re.search(r"(\d+) writes of (\d+) bytes, mean (\d+) µs, max (\d+) µs", line)
        if m:
            out.update(
                writes=int(m[1]), bytes=int(m[2]), write_mean_us=int(m[3]), write_max_us=int(m[4])
            )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from robottt.rollout.serve import serve_binary

    exe = serve_binary()
    results = {"cpu": cpu_model(), "steps": args.steps, "rounds": args.rounds, "presets": {}}
    with tempfile.TemporaryDirectory(prefix="resume-cost-") as tmp:
        tmp = Path(tmp)
        for preset in args.presets:
            ckpt, cfg = checkpoint(preset, tmp)
            modes = {
                "off": [],
                "every 1": ["--state-dir", str(tmp / f"{preset}-s1")],
                "every 10": ["--state-dir", str(tmp / f"{preset}-s10"), "--state-every", "10"],
            }
            rows = {m: [] for m in modes}
            for r in range(args.rounds):
                for mode, extra in modes.items():
                    # A fresh folder each round: a resume file from the last round would be
                    # restored (same checkpoint), which is not what is timed here.
                    extra = [x if not x.startswith(str(tmp)) else f"{x}-r{r}" for x in extra]
                    rows[mode].append(run_once(exe, ckpt, cfg, args.steps, extra))
            results["presets"][preset] = rows
            print(f"{preset} ({cpu_model()}), {args.steps} steps x {args.rounds} rounds:")
            for mode, rs in rows.items():
                p50 = ", ".join(f"{x['p50_us']:.0f}" for x in rs)
                p99 = ", ".join(f"{x['p99_us']:.0f}" for x in rs)
                w = rs[-1]
                extra = (
                    f"; file {w['bytes']:,} B, write mean {w['write_mean_us']} µs, "
                    f"max {w['write_max_us']} µs"
                    if "bytes" in w
                    else ""
                )
                print(f"  {mode:>9}: round trip p50 {p50} µs, p99 {p99} µs{extra}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
