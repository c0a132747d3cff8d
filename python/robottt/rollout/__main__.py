"""``python -m robottt.rollout``: closed-loop episodes of a checkpoint in the station."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m robottt.rollout",
        description="Closed-loop evaluation of a RoboTTT checkpoint in the MuJoCo station.",
    )
    p.add_argument("--checkpoint", required=True, type=Path, help="model.safetensors")
    p.add_argument(
        "--task", default="reach-cued", choices=["reach-cued", "sequence-recall", "assemble"]
    )
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument(
        "--seed",
        type=int,
        default=100_000,
        help="seed of the first episode (keep it apart from the training seeds)",
    )
    p.add_argument(
        "--execute", type=int, default=8, help="actions of each chunk executed before re-planning"
    )
    p.add_argument(
        "--engine",
        default="auto",
        choices=["auto", "rust", "torch"],
        help="auto: the Rust engine where built, else torch",
    )
    p.add_argument(
        "--via-daemon", action="store_true", help="through robottt-serve (robottt.client)"
    )
    p.add_argument(
        "--robot",
        action="append",
        default=None,
        help="--via-daemon: the robot name a running robottt-serve serves (repeat it for one "
        "daemon per worker; default yam-bimanual)",
    )
    p.add_argument("--workers", type=int, default=2, help="worker processes, one policy each")
    p.add_argument(
        "--batch",
        type=int,
        default=1,
        help="episodes a worker steps together (Rust engine, Policy.step_batch)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("rollout_out"), help="results.json and episodes/ go here"
    )
    p.add_argument("--n-targets", type=int, help="reach-cued: number of pads")
    p.add_argument("--cue-steps", type=int, help="reach-cued: cue phase length")
    p.add_argument(
        "--delay-steps", type=int, help="reach-cued / sequence-recall / assemble: delay length"
    )
    p.add_argument("--k", type=int, help="sequence-recall: sequence length; assemble: parts")
    p.add_argument(
        "--layout-seed", type=int, help="reach-cued: a fixed station (the pad layout of this seed)"
    )
    p.add_argument(
        "--pad-slots",
        type=lambda v: [int(x) for x in v.split(",")],
        help="reach-cued: a fixed station with the pads at these slots, e.g. 3,0,11,8 (the demo's "
        "corners; docs/sim.md)",
    )
    p.add_argument(
        "--cue-halo",
        type=float,
        help="reach-cued, assemble: radius (m) of the lit disc around each object the cue lights",
    )
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    from robottt.rollout.drivers import DriverUnavailable
    from robottt.rollout.evaluate import evaluate, format_table, write_results

    kw = {
        k: v
        for k, v in (
            ("n_targets", a.n_targets),
            ("cue_steps", a.cue_steps),
            ("delay_steps", a.delay_steps),
            ("k", a.k),
            ("layout_seed", a.layout_seed),
            ("pad_slots", a.pad_slots),
            ("cue_halo", a.cue_halo),
        )
        if v is not None
    }
    try:
        res = evaluate(
            a.checkpoint,
            task=a.task,
            episodes=a.episodes,
            seed=a.seed,
            execute=a.execute,
            engine=a.engine,
            via_daemon=a.via_daemon,
            workers=a.workers,
            out_dir=a.out,
            task_kwargs=kw,
            progress=not a.no_progress,
            robots=a.robot,
            batch=a.batch,
        )
    except (ValueError, DriverUnavailable) as e:
        print(f"robottt.rollout: error: {e}", file=sys.stderr)
        return 2
    path = write_results(res, a.out / "results.json")
    print(format_table([res]))
    if res.get("episode_log_note"):
        print(f"note: {res['episode_log_note']}")
    if res.get("warning"):
        print(f"warning: {res['warning']}")
    print(f"results: {path}")
    print(json.dumps({k: res[k] for k in ("success_rate", "stages_mean", "episodes")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
