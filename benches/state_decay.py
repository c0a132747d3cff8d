"""What the state decay costs on the demo task (docs/model.md "State decay").

A trained checkpoint of the demo's task (reach-cued, a pad per corner, an 8-step wait)
evaluated closed loop through ``robottt-serve --state-decay LAMBDA`` for each given λ, on
the same episode seeds (default: the studies' validation seeds from 200000, never the
evaluation seeds), one daemon per worker.

    .venv/bin/python benches/state_decay.py --checkpoint model.safetensors
        [--lambdas 0 1e-3 1e-2] [--episodes 50] [--seed 200000] [--workers 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benches"))

from machine import cpu_model  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--lambdas", type=float, nargs="+", default=[0.0, 1e-3, 1e-2])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=200_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not args.checkpoint.is_file():
        ap.error(f"--checkpoint {args.checkpoint}: no such file")
    from robottt.demo import DemoConfig
    from robottt.rollout.evaluate import evaluate
    from robottt.rollout.serve import SIM_GUARD_ARGS, ServeProcess, serve_binary
    from robottt.study.plan import wilson

    exe = serve_binary(quiet=True)
    rows = []
    for lam in args.lambdas:
        robots = [f"bench-decay-{uuid.uuid4().hex[:8]}" for _ in range(args.workers)]
        extra = [*SIM_GUARD_ARGS, "--state-decay", repr(lam)]
        daemons = [ServeProcess(exe, args.checkpoint, r, extra_args=extra) for r in robots]
        try:
            res = evaluate(
                args.checkpoint,
                task="reach-cued",
                task_kwargs=DemoConfig().task_kwargs,  # the demo's station
                episodes=args.episodes,
                seed=args.seed,
                via_daemon=True,
                robots=robots,
                workers=args.workers,
                desc=f"lambda {lam:g}",
            )
        finally:
            for d in daemons:
                d.stop()
        k, n = res["successes"], res["episodes"]
        lo, hi = wilson(k, n)
        rows.append({"lambda": lam, "successes": k, "episodes": n, "ci95": [lo, hi]})
        print(f"lambda {lam:g}: {k}/{n} ({100 * k / n:.0f}%; 95% {100 * lo:.0f}–{100 * hi:.0f})")
    print(f"CPU: {cpu_model()}; checkpoint {args.checkpoint}; seeds {args.seed}..")
    if args.json:
        args.json.write_text(json.dumps({"checkpoint": str(args.checkpoint), "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
