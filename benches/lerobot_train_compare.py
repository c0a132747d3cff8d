"""Does a LeRobot round trip lose anything that matters? (docs/lerobot.md, "Training on it")

    .venv/bin/python benches/lerobot_train_compare.py --mcap-run RUN_DIR [--episodes 50]

``RUN_DIR`` is a finished training run on MCAP logs (its ``run.json`` or ``ckpt.pt`` holds
the arguments: data, preset, recipe), e.g. the memory-horizon study's ``ttt_mlp`` run at
D = 8, the demo's station and recipe. The script exports that run's data to LeRobot v3.0
with the default codec, trains the same recipe, same seed, on ``lerobot:`` data
(resumable: rerun after an interruption), and evaluates both checkpoints closed loop on
the same held-out episodes (validation seeds from 200000, never the studies' evaluation
seeds) and with the memory probe. Writes ``benches/out/lerobot_train_compare.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out"


def main() -> None:
    from robottt.data.dataset import load_episode_dir
    from robottt.data.lerobot import export_episodes
    from robottt.rollout.evaluate import evaluate
    from robottt.rollout.probe import memory_probe
    from robottt.study import VALIDATION_SEED
    from robottt.study.plan import wilson
    from robottt.train.loop import TrainConfig, train

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mcap-run", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    run = json.loads((args.mcap_run / "run.json").read_text())
    targs = dict(run["train_args"])
    station = json.loads((Path(targs["data"]) / "complete.json").read_text())["spec"]["task_kwargs"]
    dataset = OUT / f"lerobot-{args.mcap_run.name}"
    if not (dataset / "meta" / "info.json").is_file():
        export_episodes(load_episode_dir(targs["data"]), dataset)
    out = OUT / f"lerobot-{args.mcap_run.name}-run"
    if not (out / "model.safetensors").is_file():
        cfg = {**targs, "data": f"lerobot:{dataset}", "out": str(out), "resume": True}
        cfg.update(ckpt_every=50, threads=1)
        train(TrainConfig(**cfg))
    seeds = list(range(VALIDATION_SEED, VALIDATION_SEED + args.episodes))
    rows = {}
    for name, ckpt in (
        ("mcap", args.mcap_run / "model.safetensors"),
        ("lerobot", out / "model.safetensors"),
    ):
        res = evaluate(
            ckpt,
            "reach-cued",
            episodes=len(seeds),
            seeds=seeds,
            workers=args.workers,
            task_kwargs=station,
            out_dir=None,
        )
        probe = memory_probe(ckpt, station)
        k, n = int(res["successes"]), int(res["episodes"])
        rows[name] = {
            "successes": k,
            "episodes": n,
            "ci95": list(wilson(k, n)),
            "probe_hits": probe["hits"],
            "probe_n": probe["n"],
            "final_loss": json.loads((ckpt.parent / "summary.json").read_text())["final_loss"],
        }
        print(name, rows[name])
    (OUT / "lerobot_train_compare.json").write_text(
        json.dumps({"mcap_run": str(args.mcap_run), "station": station, "rows": rows}, indent=2)
    )


if __name__ == "__main__":
    main()
