"""Wall time of a studies-like evaluation cell with its episodes one at a time against
stepped together in batches (``evaluate(batch=N)``, ``Policy.step_batch``; docs/benchmarks.md,
"Batched episodes").

    .venv/bin/python benches/eval_batch.py [--arm ttt_mlp] [--delay 32] [--episodes 16]
        [--batch 8] [--rounds 2]

A policy of the studies' preset with random weights (``robottt.study.STUDY_PRESET``), on
memory-horizon's station at delay D, one worker, the Rust engine; each round times both
ways, interleaved. Prints the wall time of each and the policy's p50 per call.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch
from robottt.export import save_policy
from robottt.model import PolicyConfig, RoboTTTPolicy
from robottt.rollout.evaluate import evaluate
from robottt.study.arms import ARMS, STUDY_PRESET, policy_overrides
from robottt.study.memory_horizon import STATION


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arm", default="ttt_mlp", choices=sorted(ARMS))
    ap.add_argument("--delay", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.manual_seed(0)
    cfg = PolicyConfig.preset(STUDY_PRESET["config"], **policy_overrides(a.arm))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "model.safetensors"
        save_policy(RoboTTTPolicy(cfg), path, ["top"], "touch the pad that lit up")
        kw = dict(
            episodes=a.episodes,
            seed=300_000,
            execute=8,
            engine="rust",
            workers=1,
            progress=False,
            task_kwargs={**STATION, "delay_steps": a.delay},
        )
        for r in range(a.rounds):
            for batch in (1, a.batch):
                t0 = time.perf_counter()
                res = evaluate(path, "reach-cued", batch=batch, **kw)
                wall = time.perf_counter() - t0
                steps = sum(e["length"] for e in res["per_episode"])
                print(
                    f"round {r}  {a.arm} D={a.delay} batch {batch}: {wall:6.2f} s for {steps} "
                    f"episode-steps; policy p50 {res['latency_ms']['p50']:.2f} ms a call",
                    flush=True,
                )


if __name__ == "__main__":
    main()
