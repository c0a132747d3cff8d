"""``video-imitation``: does one video of an unseen configuration condition the policy?
(docs/studies.md)

sequence-recall with k = 3 at a fixed station (a pad per corner) in the ``video_preroll``
variant: a floating hand touches k pads in an order, each pad lit while touched (the
pre-roll, context-only: no action loss), then the robot must touch the same pads in the
same order, with no lit cue. A *configuration* is that ordered tuple. The configurations
are split once, seeded, in code, before any training: a quarter (rounded up) is held out,
and the training episodes are drawn only from the others. Each arm is evaluated on
held-out and on seen configurations; the control evaluates ``ttt_mlp`` with the pre-roll
of *another* configuration (``ttt_mlp_other_video``): its success on the episode's own
configuration must fall to chance, and ``video_followed`` says how often it did the
video's instead.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from robottt.sim.tasks import CORNER_SLOTS, TASKS
from robottt.study.plan import Cell, DataSpec, Run

#: The hand's touches lit, each pad with a 12 cm disc (``touch_light``): at 32 × 32 from
#: above the hand is a few pixels, and no pilot learned from it unlit (docs/studies.md).
STATION = {
    "k": 3,
    "n_pads": 4,
    "pad_slots": list(CORNER_SLOTS),
    "touch_light": True,
    "cue_halo": 0.12,
}
#: The seed of the configuration split (fixed before any training) and the held-out share.
SPLIT_SEED, HELD_OUT = 20261217, 0.25
#: The longest expert episode with its pre-roll (measured 130-177 steps) and a margin.
WINDOW = 200

SIZES = {
    "smoke": {
        "arms": ("ttt_mlp", "none"),
        "headline": ("ttt_mlp",),
        "seeds": (0,),  # the headline seeds are exercised by memory-horizon's smoke
        "station": STATION,
        "train_episodes": 2,
        "steps": 1,
        "batch_size": 2,
        "context": 32,
        "segment": 16,
        "compile": False,
        "eval_episodes": 1,
    },
    "full": {
        "arms": ("ttt_mlp", "ttt_linear", "gdn", "none"),
        "headline": ("ttt_mlp", "gdn"),
        "seeds": (0, 1, 2),
        "station": STATION,
        "train_episodes": 128,
        # Twice the optimizer steps at the same compute: the loss falls with optimizer
        # steps, whatever B·T (experiments/2026-12-studies.md, "optimizer steps").
        "steps": 1200,
        "batch_size": 4,
        "context": WINDOW,
        # One segment per window: a cut between the pre-roll and the robot's later stages
        # leaves no gradient between them (docs/studies.md, memory-horizon).
        "segment": WINDOW,
        "compile": True,
        "eval_episodes": 50,
    },
}
LR = 2e-3


def configurations(station: dict) -> list:
    """Every configuration the task draws: ordered k-tuples of pads, no pad twice in a row."""
    k, n = station["k"], station["n_pads"]
    return [
        c for c in itertools.product(range(n), repeat=k) if all(a != b for a, b in zip(c, c[1:]))
    ]


def split(station: dict) -> tuple:
    """(seen, held_out): the seeded split of the configurations, a quarter held out."""
    configs = configurations(station)
    order = np.random.default_rng(SPLIT_SEED).permutation(len(configs))
    n_out = math.ceil(HELD_OUT * len(configs))
    held = {configs[i] for i in order[:n_out]}
    return [c for c in configs if c not in held], sorted(held)


def configuration_of(seed: int, station: dict) -> tuple:
    """The configuration episode seed ``seed`` draws (the environment's streams)."""
    return tuple(int(c) for c in TASKS["sequence-recall"](**station).draw(seed).cue)


def seeds_for(configs, start: int, n: int, station: dict) -> tuple:
    """The first ``n`` seeds from ``start`` whose configuration is in ``configs``."""
    want, out, s = set(map(tuple, configs)), [], start
    while len(out) < n:
        if configuration_of(s, station) in want:
            out.append(s)
        s += 1
    return tuple(out)


def plan(size: dict, eval_seed: int, seeds=None) -> list:
    seeds = tuple(seeds) if seeds else size["seeds"]
    station = size["station"]
    seen, held = split(station)
    n_configs = len(seen) + len(held)
    data = DataSpec(
        "sequence-recall",
        dict(station),
        episodes=size["train_episodes"],
        variant="video_preroll",
        seeds=seeds_for(seen, 0, size["train_episodes"], station),
    )
    recipe = {
        "context": size["context"],
        "segment": min(size["segment"], size["context"]),
        "steps": size["steps"],
        "batch_size": size["batch_size"],
        "lr": LR,
        "warmup": 10,
        "compile": size["compile"],
    }
    n = size["eval_episodes"]
    eval_seeds = {
        "held_out": seeds_for(held, eval_seed, n, station),
        "seen": seeds_for(seen, eval_seed, n, station),
    }
    task_kwargs = {**station, "video_preroll": True}
    cells = []
    for arm in size["arms"]:
        for s in seeds if arm in size["headline"] else seeds[:1]:
            run = Run(arm, {"configurations": "split"}, s, data, recipe)
            for which, ev in eval_seeds.items():
                cells.append(
                    Cell(
                        "video-imitation",
                        run,
                        "sequence-recall",
                        task_kwargs,
                        episodes=n,
                        seed=eval_seed,
                        chance=1.0 / n_configs,
                        seeds=ev,
                        fields={"configurations": which},
                    )
                )
            if arm == "ttt_mlp" and s == seeds[0]:  # the control: its held-out cell, another video
                held_out = next(c for c in cells[-2:] if c.fields["configurations"] == "held_out")
                cells.append(
                    dataclasses.replace(
                        held_out, extra={"preroll": "other"}, arm="ttt_mlp_other_video"
                    )
                )
    return cells


def cell_fields(cell: Cell, res: dict) -> dict:
    """Stages, the per-stage chance, and for the control how often the robot's touches
    followed the video's configuration where they left the episode's own."""
    rows = res["per_episode"]
    k, n_pads = cell.task_kwargs["k"], cell.task_kwargs["n_pads"]
    out = {
        "stages_completed_mean": sum(r["stages_completed"] for r in rows) / max(len(rows), 1),
        "stage_chance": [1.0 / n_pads] + [1.0 / (n_pads - 1)] * (k - 1),
    }
    if cell.extra.get("preroll") == "other":
        followed = 0
        for r in rows:
            video, own, touched = list(r["preroll_cue"] or []), list(r["cue"]), r.get("touched", [])
            left_own = touched != own[: len(touched)]
            if touched and left_own and touched == video[: len(touched)]:
                followed += 1
        out["video_followed"] = followed / max(len(rows), 1)
    return out
