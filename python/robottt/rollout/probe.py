"""A memory probe for ``reach-cued``: does the policy know the cue when nothing shows it?

``python -m robottt.rollout.probe model.safetensors [--t 12] [--reps 5] [--pad-slots 3,0,11,8]
[--observe-until-go]``

The scripted expert's episode (with the hold interlock the arms wait at home until the go
lamp) is fed to the policy step by step up to step ``t``, in the delay or at the go step,
where neither the frames nor the pose depend on the cue. The chunk planned there is
compared, over its rows that fall in the act phase, with the expert's actions of each of
the ``n_targets`` cues (mean absolute difference); the nearest cue is the guess. ``reps``
noise draws per cue; chance is ``1 / n_targets``. Closed-loop success mixes this with
reaching; the probe isolates the memory (docs/experiments/2026-12-demo-recipe.md).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def _expert_run(env, seed: int, cue: int, n: int):
    obs, _ = env.reset(seed=seed, options={"cue": cue})
    out_obs, acts = [obs], []
    for _ in range(n):
        a = env.expert_action()
        acts.append(a)
        obs, *_ = env.step(a)
        out_obs.append(obs)
    return out_obs, np.array(acts)


def memory_probe(
    checkpoint,
    task_kwargs: dict,
    t=None,
    reps: int = 5,
    engine: str = "auto",
    seed: int = 200_000,
    driver_factory=None,
    during_cue: bool = False,
) -> dict:
    """``{"hits", "n", "accuracy", "chance", "confusion" (true × guess), "rows"}``.

    ``driver_factory(env)``: a driver to probe instead of the checkpoint's (tests).
    ``during_cue``: allow ``t`` in the cue phase, where the lit pad is in the frame: a
    control that tells "does not see the cue" from "does not remember it"."""
    from robottt.rollout.drivers import checkpoint_info, make_driver
    from robottt.sim import make

    if driver_factory is None:
        info = checkpoint_info(checkpoint)
        cameras, size = tuple(info["camera_names"]), int(info["config"]["image_size"])
    else:
        cameras, size = ("top",), 32
    env = make("reach-cued", seed=0, cameras=cameras, image_size=size, **task_kwargs)
    try:
        go = env.task.cue_steps + env.task.delay_steps
        if (
            t is None
        ):  # the last step before the go lamp, or the go step when the wait is context-only
            t = go if getattr(env.task, "observe_until_go", False) else go - 1
        lo = 0 if during_cue else env.task.cue_steps
        if not lo <= t <= go:
            raise ValueError(f"t must be in the delay or at the go step [{lo}, {go}], got {t}")
        drv = (
            make_driver(checkpoint, engine=engine)
            if driver_factory is None
            else driver_factory(env)
        )
        horizon = int(drv.horizon)
        rows = [k for k in range(horizon) if t + k >= go]
        if not rows:
            raise ValueError(
                f"no row of a chunk planned at t={t} (H={horizon}) reaches the act phase at {go}"
            )
        n_cues = env.task.n_pads
        refs = {
            c: _expert_run(env, seed - 1, c, t + horizon)[1][[t + k for k in rows]]
            for c in range(n_cues)
        }
        conf = np.zeros((n_cues, n_cues), dtype=int)
        for cue in range(n_cues):
            for rep in range(reps):
                s = seed + 100 * cue + rep
                obs_list, _ = _expert_run(env, s, cue, t)
                drv.seed(s)
                drv.reset()
                for step in range(t + 1):
                    if obs_list[step].get("context_only") and step < t:
                        drv.observe_context(obs_list[step])  # a watched frame (observe_until_go)
                    else:
                        chunk = drv.step(obs_list[step])
                guess = int(
                    np.argmin([np.abs(chunk[rows] - refs[c]).mean() for c in range(n_cues)])
                )
                conf[cue, guess] += 1
        drv.close()
    finally:
        env.close()
    hits = int(np.trace(conf))
    return {
        "hits": hits,
        "n": int(conf.sum()),
        "accuracy": hits / conf.sum(),
        "chance": 1.0 / n_cues,
        "confusion": conf.tolist(),
        "rows": rows,
        "t": t,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m robottt.rollout.probe", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("checkpoint")
    p.add_argument(
        "--t",
        type=int,
        default=None,
        help="the step whose chunk is probed: in the delay, or the go step (default: the go step "
        "with --observe-until-go, else the last delay step)",
    )
    p.add_argument(
        "--cue-halo", type=float, default=0.0, help="radius (m) of the lit disc around the cued pad"
    )
    p.add_argument(
        "--during-cue",
        action="store_true",
        help="allow --t in the cue phase (the lit pad visible): is the cue read at all?",
    )
    p.add_argument(
        "--observe-until-go",
        action="store_true",
        help="the cue and delay frames are context-only (as the demo trains and evaluates)",
    )
    p.add_argument("--reps", type=int, default=5, help="noise draws per cue")
    p.add_argument("--n-targets", type=int, default=4)
    p.add_argument("--cue-steps", type=int, default=5)
    p.add_argument("--delay-steps", type=int, default=8)
    p.add_argument(
        "--layout-seed", type=int, default=None, help="a fixed station: the pad layout of this seed"
    )
    p.add_argument(
        "--pad-slots",
        type=lambda v: [int(x) for x in v.split(",")],
        default=None,
        help="a fixed station with the pads at these slots (default 3,0,11,8: the demo's corners)",
    )
    p.add_argument("--engine", default="auto", choices=["auto", "rust", "torch"])
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    kw = {
        "n_targets": a.n_targets,
        "cue_steps": a.cue_steps,
        "delay_steps": a.delay_steps,
        "observe_until_go": a.observe_until_go,
        "cue_halo": a.cue_halo,
    }
    if a.layout_seed is not None:
        kw["layout_seed"] = a.layout_seed
    else:
        kw["pad_slots"] = a.pad_slots or [3, 0, 11, 8]
    try:
        r = memory_probe(
            a.checkpoint, kw, t=a.t, reps=a.reps, engine=a.engine, during_cue=a.during_cue
        )
    except ValueError as e:
        print(f"robottt.rollout.probe: error: {e}", file=sys.stderr)
        return 2
    print(
        f"memory probe at t={r['t']} (rows {r['rows']}): "
        f"{r['hits']}/{r['n']} = {100 * r['accuracy']:.0f}% "
        f"(chance {100 * r['chance']:.0f}%); confusion (true x guess) {r['confusion']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
