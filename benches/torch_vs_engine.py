"""Step latency of the same checkpoint in PyTorch (eager, inference_mode) and in the Rust
engine, on the same machine and threads (torch.set_num_threads(2); the engine runs one
thread, faer Par::Seq), interleaved step by step so both see the same machine load.

    .venv/bin/python benches/torch_vs_engine.py [--preset small] [--mixer ttt_mlp] [--steps 60]

Prints the median and p90 of each and the ratio torch / engine (docs/design.md §3.5b: `small`).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from robottt import _engine
from robottt.export import save_policy
from robottt.model import PolicyConfig, RoboTTTPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--mixer", default="ttt_mlp")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cfg = PolicyConfig.preset(args.preset, mixer=args.mixer)
    policy = RoboTTTPolicy(cfg).eval()
    with torch.no_grad():  # open the gates so the temporal branch does real work
        for b in policy.head.blocks:
            if b.temporal is not None:
                b.gate_alpha.fill_(0.5)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "model.safetensors"
        save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
        eng = _engine.Policy.load(str(path))

    rng = np.random.default_rng(0)
    s = cfg.image_size
    obs = [
        {
            "images": rng.integers(0, 256, (cfg.n_cams, s, s, 3), dtype=np.uint8),
            "state": rng.normal(size=cfg.state_dim).astype(np.float32),
            "noise": rng.normal(size=(cfg.horizon, cfg.action_dim)).astype(np.float32),
            "instruction": "put the red part in the left socket",
            "is_first": t == 0,
        }
        for t in range(args.steps)
    ]
    t_torch, t_eng, worst = [], [], 0.0
    with torch.inference_mode():
        for t, o in enumerate(obs):
            a0 = time.perf_counter()
            at = policy.step(o)
            a1 = time.perf_counter()
            ae = eng.step(o)
            a2 = time.perf_counter()
            if t >= 3:  # warm-up
                t_torch.append(a1 - a0)
                t_eng.append(a2 - a1)
            worst = max(worst, float(np.abs(ae - at).max() / max(np.abs(at).max(), 1e-12)))
    q = lambda xs, p: sorted(xs)[min(len(xs) - 1, int(math.ceil(p * len(xs))) - 1)] * 1e3  # noqa: E731
    tm, em = q(t_torch, 0.5), q(t_eng, 0.5)
    print(
        f"{args.preset} {args.mixer}, {args.steps} steps, torch threads {torch.get_num_threads()}, "
        f"engine 1 thread"
    )
    print(f"pytorch eager : p50 {tm:7.2f} ms  p90 {q(t_torch, 0.9):7.2f} ms")
    print(f"rust engine   : p50 {em:7.2f} ms  p90 {q(t_eng, 0.9):7.2f} ms")
    print(f"ratio torch/engine (p50): {tm / em:.2f}x   (actions agree to {worst:.1e} relative)")


if __name__ == "__main__":
    main()
