"""``context-scaling``: does closed-loop success rise with the training context T?
(docs/studies.md; the paper's scaling figure at a small fraction of its scale)

assemble with k = 3 at a fixed station (perturbation's: the parts and sockets of
``layout_seed`` 2 on each arm's own side, no handover; only the order follows the
episode seed), the cue and the wait acted through, each lit pair with a 12 cm disc of its
color under the part and the socket (``cue_halo``). The scene shows which parts are in,
not which comes next: that is in the cue, 33 steps long at the start, so a policy that
has lost it guesses among the parts left (1/6 for the whole order). T is the length over
which the state is carried in training (windows of T steps from anywhere in an episode;
at the largest T every window starts at step 0 and holds a whole episode), TBPTT
segments of ``min(segment, T)`` steps: in ``full`` one segment per window, since a cut
between the cue and the act phase kept memory-horizon's policies from learning the cue
(docs/studies.md). Equal compute: B·T is the same for every T and so is the number of
optimizer steps, so every run trains the same sample-steps. Evaluated on whole episodes;
the policy's state is never reset within one.
"""

from __future__ import annotations

import math

from robottt.study import perturbation
from robottt.study.plan import Cell, DataSpec, Run
from robottt.study.report import grid

#: perturbation's station with a third part, the cue and the wait acted through (a
#: watched one did not learn in memory-horizon: docs/experiments/2026-12-studies.md), and
#: the cue's pairs lit with a 12 cm disc each (without one, or with 7 cm, no pilot followed it).
STATION = {**perturbation.STATION, "k": 3, "cue_halo": 0.12}
#: The longest expert episode of the station (the 128 recorded: 261–288 steps, 273 on
#: average): at the largest T every window holds a whole episode.
WINDOW = 288

SIZES = {
    "smoke": {
        "contexts": (8, 32),
        "arms": ("ttt_mlp", "gdn"),
        "headline": ("ttt_mlp",),
        "seeds": (0,),  # the headline seeds are exercised by memory-horizon's smoke
        "station": {**STATION, "k": 2, "on_steps": 2, "off_steps": 1, "delay_steps": 2},
        "train_episodes": 2,
        "steps": 1,
        "batch_by_context": 64,  # B·T
        "segment": 16,
        "compile": False,
        "eval_episodes": 1,
    },
    "full": {
        "contexts": (32, 96, WINDOW),
        "arms": ("ttt_mlp", "gdn"),
        "headline": ("ttt_mlp", "gdn"),
        "seeds": (0, 1, 2),
        "station": STATION,
        "train_episodes": 128,
        # perturbation's 1200 steps at its B·T: the loss falls with optimizer steps,
        # whatever B·T (experiments/2026-12-studies.md, "optimizer steps").
        "steps": 1200,
        "batch_by_context": 576,  # B·T: B = 18, 6, 2
        "segment": WINDOW,  # one segment per window: memory-horizon's "D = 128, the cut"
        "compile": True,
        "eval_episodes": 50,
    },
}
LR = 2e-3


def _chance(k: int) -> float:
    """A guessed order: each next part one of those left."""
    return 1.0 / math.factorial(k)


def plan(size: dict, eval_seed: int, seeds=None) -> list:
    seeds = tuple(seeds) if seeds else size["seeds"]
    station = size["station"]
    data = DataSpec("assemble", dict(station), episodes=size["train_episodes"], seed=0)
    cells = []
    for arm in size["arms"]:
        for T in size["contexts"]:
            recipe = {
                "context": int(T),
                "segment": min(size["segment"], int(T)),
                "steps": size["steps"],
                "batch_size": size["batch_by_context"] // int(T),
                "lr": LR,
                "warmup": 10,
                "compile": size["compile"],
            }
            run_seeds = (
                seeds if (arm in size["headline"] and T == size["contexts"][-1]) else seeds[:1]
            )
            for s in run_seeds:
                run = Run(arm, {"context": int(T)}, s, data, recipe)
                cells.append(
                    Cell(
                        "context-scaling",
                        run,
                        "assemble",
                        dict(station),
                        episodes=size["eval_episodes"],
                        seed=eval_seed,
                        chance=_chance(station["k"]),
                    )
                )
    return cells


def cell_fields(cell: Cell, res: dict) -> dict:
    """Stages completed (the mean, and the fraction of episodes with at least s stages), and
    the first stage by the cue's first part: a policy that prefers a part without the cue
    is right whenever the cue happens to start with it (docs/studies.md, context-scaling)."""
    rows = res["per_episode"]
    k = cell.task_kwargs["k"]
    n = max(len(rows), 1)
    first: dict = {}
    for r in rows:
        f = first.setdefault(int(r["cue"][0]), {"right": 0, "episodes": 0})
        f["episodes"] += 1
        f["right"] += int(r["stages_completed"] >= 1)
    return {
        "stages_completed_mean": sum(r["stages_completed"] for r in rows) / n,
        "stage_fraction": sum(r["stages_completed"] for r in rows) / (n * k),
        "at_least": [
            sum(1 for r in rows if r["stages_completed"] >= s) / n for s in range(1, k + 1)
        ],
        "first_right_by_part": {str(p): first[p] for p in sorted(first)},
    }


def extra_markdown(records: list) -> str:
    """Stages per cell: the mean, the share of episodes with at least 1, 2, ... stages, and
    the first part right by which part the cue starts with."""

    def fmt(r: dict) -> str:
        at_least = "/".join(f"{100 * a:.0f}" for a in r["at_least"])
        first = ", ".join(
            f"{p}: {v['right']}/{v['episodes']}" for p, v in r["first_right_by_part"].items()
        )
        return f"{r['stages_completed_mean']:.2f}; ≥ s stages {at_least}%; first {first}"

    return "\n".join(
        [
            "Stages completed (the mean; the share of episodes with at least 1, 2, ... stages; "
            "the first part placed right, by the cue's first part: right/episodes):",
            "",
            *grid(records, "context", fmt),
        ]
    )
