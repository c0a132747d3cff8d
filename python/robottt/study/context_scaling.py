"""``context-scaling``: does closed-loop success rise with the training context T?
(docs/studies.md; the paper's scaling figure at a small fraction of its scale)

sequence-recall with k = 6 at a fixed station (a pad per corner, so each stage is one of
the demo's reaches), the cue and the wait acted through. T is the length over which the state
is carried in training (windows of T steps from anywhere in an episode; at the largest T
every window starts at step 0 and holds a whole episode), TBPTT segments of
``min(segment, T)`` steps: in ``full`` one segment per window, since a cut between the cue
and the act phase kept memory-horizon's policies from learning the cue (docs/studies.md).
Equal compute: B·T is the same for every T and so is the number of optimizer steps, so
every run trains the same sample-steps. Evaluated on whole episodes; the policy's state
is never reset within one.
"""

from __future__ import annotations

from robottt.sim.tasks import CORNER_SLOTS
from robottt.study.plan import Cell, DataSpec, Run

#: The cue and the wait acted through, as in memory-horizon (a watched one did not learn
#: there: docs/experiments/2026-12-studies.md).
STATION = {
    "k": 6,
    "n_pads": 4,
    "pad_slots": list(CORNER_SLOTS),
}

SIZES = {
    "smoke": {
        "contexts": (8, 32),
        "arms": ("ttt_mlp", "gdn"),
        "headline": ("ttt_mlp",),
        "seeds": (0,),  # the headline seeds are exercised by memory-horizon's smoke
        "station": {**STATION, "k": 2},
        "train_episodes": 4,
        "steps": 1,
        "batch_by_context": 64,  # B·T
        "segment": 16,
        "compile": False,
        "eval_episodes": 2,
    },
    "full": {
        "contexts": (32, 128, 256),
        "arms": ("ttt_mlp", "gdn"),
        "headline": ("ttt_mlp", "gdn"),
        "seeds": (0, 1, 2),
        "station": STATION,
        "train_episodes": 128,
        # Four times the optimizer steps at the same compute: the loss falls with optimizer
        # steps, whatever B·T (experiments/2026-12-studies.md, "optimizer steps").
        "steps": 1200,
        "batch_by_context": 512,  # B·T: B = 16, 4, 2
        "segment": 256,  # one segment per window: memory-horizon's "D = 128, the cut"
        "compile": True,
        "eval_episodes": 50,
    },
}
LR = 2e-3


def _chance(k: int, n_pads: int) -> float:
    """A guessed sequence: the first pad of n, each next one of the n - 1 others."""
    return 1.0 / (n_pads * (n_pads - 1) ** (k - 1))


def plan(size: dict, eval_seed: int, seeds=None) -> list:
    seeds = tuple(seeds) if seeds else size["seeds"]
    station = size["station"]
    data = DataSpec("sequence-recall", dict(station), episodes=size["train_episodes"], seed=0)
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
                        "sequence-recall",
                        dict(station),
                        episodes=size["eval_episodes"],
                        seed=eval_seed,
                        chance=_chance(station["k"], station["n_pads"]),
                    )
                )
    return cells


def cell_fields(cell: Cell, res: dict) -> dict:
    """Stages completed (the mean, and the fraction of episodes with at least s stages)."""
    rows = res["per_episode"]
    k = cell.task_kwargs["k"]
    n = max(len(rows), 1)
    return {
        "stages_completed_mean": sum(r["stages_completed"] for r in rows) / n,
        "stage_fraction": sum(r["stages_completed"] for r in rows) / (n * k),
        "at_least": [
            sum(1 for r in rows if r["stages_completed"] >= s) / n for s in range(1, k + 1)
        ],
    }
