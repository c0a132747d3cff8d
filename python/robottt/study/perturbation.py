"""``perturbation``: does the policy put back a part that was taken out? (docs/studies.md)

assemble with k = 2 at a fixed station (parts and sockets of ``layout_seed`` on each arm's
own side, no handover), ``perturb``: a few steps after the first part lands in its socket
it is taken out and put back at its start. The whole episode is the training window (the
state carried from step 0, TBPTT segments of ``segment`` steps). Each evaluation episode
runs the scripted expert up to the removal and hands over to the policy there (its state
has seen the prefix), so every cell has a removal to recover from; ``reinstalled`` is the
fraction of those episodes where the removed part is back in its socket at the end.
"""

from __future__ import annotations

from robottt.study.plan import Cell, DataSpec, Run, wilson
from robottt.study.report import grid

#: The cue and the wait acted through, as in memory-horizon.
STATION = {
    "k": 2,
    "far_prob": 0.0,
    "layout_seed": 2,
}
#: The longest perturbed expert episode of the station (measured: 232–253 steps) and a margin.
WINDOW = 288

SIZES = {
    "smoke": {
        "arms": ("ttt_mlp", "none"),
        "headline": ("ttt_mlp",),
        "seeds": (0,),  # the headline seeds are exercised by memory-horizon's smoke
        "station": {**STATION, "on_steps": 2, "off_steps": 1, "delay_steps": 2},
        "train_episodes": 2,
        "steps": 1,
        "batch_size": 2,
        "context": 32,
        "segment": 16,
        "compile": False,
        "eval_episodes": 1,
    },
    "full": {
        "arms": ("ttt_mlp", "gdn", "hist1", "none"),
        "headline": ("ttt_mlp", "gdn"),
        "seeds": (0, 1, 2),
        "station": STATION,
        "train_episodes": 96,
        # Four times the optimizer steps at the same compute: the loss falls with optimizer
        # steps, whatever B·T (experiments/2026-12-studies.md, "optimizer steps").
        "steps": 1200,
        "batch_size": 2,
        "context": WINDOW,
        # One segment per window: which part goes first again is in the cue, 200 steps
        # before the reinstall (docs/studies.md, memory-horizon: cuts defeat such memory).
        "segment": WINDOW,
        "compile": True,
        "eval_episodes": 50,
    },
}
LR = 2e-3


def plan(size: dict, eval_seed: int, seeds=None) -> list:
    seeds = tuple(seeds) if seeds else size["seeds"]
    station = size["station"]
    data = DataSpec(
        "assemble", dict(station), episodes=size["train_episodes"], seed=0, variant="perturb"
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
    cells = []
    for arm in size["arms"]:
        for s in seeds if arm in size["headline"] else seeds[:1]:
            run = Run(arm, {"perturb": "removal"}, s, data, recipe)
            cells.append(
                Cell(
                    "perturbation",
                    run,
                    "assemble",
                    {**station, "perturb": True},
                    episodes=size["eval_episodes"],
                    seed=eval_seed,
                    chance=0.5,  # which of the two parts comes next, guessed
                    extra={"handover": "removal"},
                )
            )
    return cells


def cell_fields(cell: Cell, res: dict) -> dict:
    rows = [r for r in res["per_episode"] if r.get("handover_step") is not None]
    k = sum(1 for r in rows if r.get("reinstalled"))
    lo, hi = wilson(k, len(rows))
    return {
        "removals": len(rows),
        "reinstalled": k / len(rows) if rows else 0.0,
        "reinstalled_count": k,
        "reinstalled_ci95": [lo, hi],
    }


def extra_markdown(records: list) -> str:
    """``reinstalled`` per cell: the removed part back in its socket at the end, of the
    episodes with a removal (the study's measure; the table above is the whole task)."""

    def fmt(r: dict) -> str:
        lo, hi = r["reinstalled_ci95"]
        return (
            f"{100 * r['reinstalled']:.0f}% ({r['reinstalled_count']}/{r['removals']}; "
            f"{100 * lo:.0f}–{100 * hi:.0f})"
        )

    return "\n".join(
        [
            "Reinstalled (episodes whose removed part is back in its socket at the end / "
            "episodes with a removal; 95% Wilson interval):",
            "",
            *grid(records, "perturb", fmt),
        ]
    )
