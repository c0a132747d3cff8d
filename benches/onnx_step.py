"""Step latency of one checkpoint in the Rust engine, in ONNX Runtime (robottt.onnx_step, CPU,
IO binding) and in PyTorch eager (inference_mode), interleaved step by step so all three see
the same machine load. ORT and torch run ``--threads``, the engine ``--engine-threads``
(default 1: its own helper threads, docs/benchmarks.md "Two threads").

    .venv/bin/python benches/onnx_step.py [--preset small] [--mixer ttt_mlp] [--threads 1]
        [--engine-threads 1] [--steps 200] [--opset 17]

Prints p50/p99 per runtime, the ratios to the engine, the ORT session settings, and how far
the ORT and torch actions are from the engine's. Figures from a loaded machine mean nothing.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_model  # noqa: E402
from robottt import _engine
from robottt.export import save_policy
from robottt.model import PolicyConfig, RoboTTTPolicy
from robottt.onnx_step import OrtStepper, export_step, initial_state

WARMUP = 3


def pct(xs: list, p: float) -> float:
    """The p-quantile (nearest rank) of xs, in ms."""
    return sorted(xs)[min(len(xs) - 1, max(0, int(math.ceil(p * len(xs))) - 1))] * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--mixer", default="ttt_mlp")
    ap.add_argument("--threads", type=int, default=1, help="ORT's and torch's threads")
    ap.add_argument("--engine-threads", type=int, default=1, help="the engine's threads")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--opset", type=int, default=17)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cfg = PolicyConfig.preset(args.preset, mixer=args.mixer)
    policy = RoboTTTPolicy(cfg, inner_grad="hand").eval()
    with torch.no_grad():  # open the gates so the temporal branch does real work
        for b in policy.head.blocks:
            if b.temporal is not None:
                b.gate_alpha.fill_(0.5)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "model.safetensors"
        save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
        eng = _engine.Policy.load(str(path))
        eng.threads = args.engine_threads
        t0 = time.perf_counter()
        onnx_path = export_step(policy, Path(d) / "step.onnx", opset=args.opset)
        export_s = time.perf_counter() - t0
        ort_step = OrtStepper(onnx_path, initial_state(policy), threads=args.threads)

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
        for t in range(args.steps + WARMUP)
    ]
    runs = {"rust engine": eng.step, "onnxruntime": ort_step.step, "pytorch eager": policy.step}
    times = {k: [] for k in runs}
    worst = {k: 0.0 for k in runs}
    with torch.inference_mode():
        for t, o in enumerate(obs):
            ref = None
            for name, step in runs.items():
                a0 = time.perf_counter()
                a = step(o)
                dt = time.perf_counter() - a0
                if t >= WARMUP:
                    times[name].append(dt)
                ref = a if ref is None else ref
                worst[name] = max(worst[name], float(np.abs(a - ref).max()))

    so = ort_step.options
    print(
        f"{args.preset} {args.mixer}, {args.steps} steps (+{WARMUP} warm-up), interleaved; "
        f"engine {args.engine_threads} thread(s), ORT and torch {args.threads} thread(s)"
    )
    print(
        f"ORT {ort_step.session.get_providers()[0]}, opset {args.opset}, "
        f"graph_optimization_level {so.graph_optimization_level.name}, intra_op "
        f"{so.intra_op_num_threads}, inter_op {so.inter_op_num_threads}, "
        f"{so.execution_mode.name}, IO binding; export {export_s:.1f} s"
    )
    base = pct(times["rust engine"], 0.5)
    for name, ts in times.items():
        p50 = pct(ts, 0.5)
        print(
            f"{name:14s}: p50 {p50:8.2f} ms  p99 {pct(ts, 0.99):8.2f} ms  "
            f"x{p50 / base:5.2f} engine p50   max |a - a_engine| {worst[name]:.1e}"
        )
    print(f"CPU: {cpu_model()} (on a loaded machine these figures mean nothing)")


if __name__ == "__main__":
    main()
