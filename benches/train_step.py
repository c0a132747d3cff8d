"""Seconds per training step (forward + backward of one window batch) of the demo's recipe,
eager against ``--compile``, on one torch thread.

    .venv/bin/python benches/train_step.py [--mixers ttt_mlp none] [--steps 10] [--batch 8]
        [--context 32] [--pad 3]

Variants, each in a fresh policy with the same weights and batch:
  eager, two passes   the trainer before ``--compile``: autograd inner gradient, the loss and
                      τ = 0 evaluations of ``state_advance = "first"`` one after the other;
  eager, one pass     the pair as one pass over a doubled batch (the default now);
  compiled            ``--compile``: hand inner gradient, ``torch.compile`` of the head's
                      per-step evaluation (its first steps, the compile, are timed apart).
Prints the median and min over ``--steps`` steps after the warm-up, and the speed-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from robottt.demo import DemoConfig
from robottt.model import PolicyConfig, RoboTTTPolicy


def make_batch(cfg: PolicyConfig, B: int, T: int, pad: int = 0) -> dict:
    g = torch.Generator().manual_seed(0)
    s = cfg.image_size
    flags = {k: torch.zeros(B, T, dtype=torch.bool) for k in ("is_first", "context_only")}
    flags["is_first"][:, 0] = True
    shape = (B, T, cfg.horizon, cfg.action_dim)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[:, T - pad :] = False
    return {
        "images": torch.randint(
            0, 256, (B, T, cfg.n_cams, s, s, 3), dtype=torch.uint8, generator=g
        ),
        "state": torch.randn(B, T, cfg.state_dim, generator=g),
        "actions": torch.randn(shape, generator=g),
        "lang_tokens": torch.randint(0, 256, (B, 25), generator=g),
        **flags,
        "supervise": torch.ones(B, T, dtype=torch.bool),
        "valid": valid,
        "tau": torch.rand(B, T, generator=g),
        "noise": torch.randn(shape, generator=g),
        "noise0": torch.randn(shape, generator=g),
    }


def time_variant(cfg: PolicyConfig, batch: dict, variant: str, steps: int, warmup: int) -> dict:
    torch.manual_seed(0)
    policy = RoboTTTPolicy(cfg, inner_grad="hand" if variant == "compiled" else "autograd")
    policy.pair_in_one_pass = variant != "eager, two passes"
    if variant == "compiled":
        policy.compile_head()
    times = []
    for _ in range(warmup + steps):
        t0 = time.perf_counter()
        loss, _, _ = policy(batch)
        loss.backward()
        policy.zero_grad(set_to_none=True)
        times.append(time.perf_counter() - t0)
    run = times[warmup:]
    return {
        "variant": variant,
        "median_s": statistics.median(run),
        "min_s": min(run),
        "warmup_s": sum(times[:warmup]),
        "loss": float(loss.detach()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mixers", nargs="+", default=["ttt_mlp", "none"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batch", type=int, default=None, help="default: the demo's batch size")
    ap.add_argument("--context", type=int, default=None, help="default: the demo's window T")
    ap.add_argument(
        "--pad",
        type=int,
        default=3,
        help="padding steps at each window's end (the demo's: T = 32 over 29-step episodes)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    demo = DemoConfig()
    B = args.batch or demo.batch_size
    T = args.context or demo.context
    print(
        f"demo recipe: {demo.config} + {demo.config_overrides}, B = {B}, T = {T} "
        f"({args.pad} of them padding), one torch thread"
    )
    print(
        f"{'mixer':8s}  {'variant':18s}  {'median s':>8s}  {'min s':>6s}  "
        f"{'warm-up s':>9s}  {'speed-up':>8s}  loss"
    )
    for mixer in args.mixers:
        cfg = PolicyConfig.preset(
            demo.config, **{**demo.config_overrides, "mixer": mixer, "n_cams": 1}
        )
        batch = make_batch(cfg, B, T, args.pad)
        base = None
        for variant in ("eager, two passes", "eager, one pass", "compiled"):
            r = time_variant(cfg, batch, variant, args.steps, args.warmup)
            base = base or r["median_s"]
            print(
                f"{mixer:8s}  {variant:18s}  {r['median_s']:8.3f}  {r['min_s']:6.3f}  "
                f"{r['warmup_s']:9.1f}  "
                f"{base / r['median_s']:7.2f}x  {r['loss']:.6f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
