"""Seconds per sample-step of training (forward + backward, ``--compile``) for the studies'
arms, the figure the study budgets are estimated from (docs/studies.md, "Budget").

    .venv/bin/python benches/study_cost.py [--mixers ttt_mlp gdn none] [--batch 8]
        [--context 64] [--image-size 32] [--steps 6] [--set key=value ...]

A sample-step is one step of one sequence of a window batch: a training step of batch B
over T steps is B·T sample-steps. One torch thread, as the studies train (one process per
core). The preset is the studies' (``robottt.study.STUDY_PRESET``) unless ``--set`` changes
it. Prints the median seconds per optimizer step and per sample-step.
"""

from __future__ import annotations

import argparse

import torch
from robottt.model import PolicyConfig
from robottt.study.arms import ARMS, STUDY_PRESET, policy_overrides
from train_step import make_batch, time_variant


def time_arm(arm: str, B: int, T: int, steps: int, warmup: int, extra: dict) -> dict:
    cfg = PolicyConfig.preset(STUDY_PRESET["config"], **{**policy_overrides(arm), **extra})
    med = time_variant(cfg, make_batch(cfg, B, T, pad=0), "compiled", steps, warmup)["median_s"]
    return {"arm": arm, "step_s": med, "sample_step_ms": 1000.0 * med / (B * T)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mixers", nargs="+", default=["ttt_mlp", "ttt_linear", "gdn", "none"])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--context", type=int, default=64)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    torch.set_num_threads(1)
    extra = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        extra[k] = type(STUDY_PRESET["overrides"].get(k, 0))(v) if v.isdigit() else v
    for arm in args.mixers:
        if arm not in ARMS:
            raise SystemExit(f"unknown arm {arm!r}; known: {sorted(ARMS)}")
    print(
        f"study preset {STUDY_PRESET} {extra}, B = {args.batch}, T = {args.context}, "
        "compiled, one torch thread"
    )
    print(f"{'arm':12s}  {'s / step':>8s}  {'ms / sample-step':>16s}")
    for arm in args.mixers:
        r = time_arm(arm, args.batch, args.context, args.steps, args.warmup, extra)
        print(f"{arm:12s}  {r['step_s']:8.3f}  {r['sample_step_ms']:16.2f}", flush=True)


if __name__ == "__main__":
    main()
