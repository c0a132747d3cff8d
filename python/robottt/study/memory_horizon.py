"""``memory-horizon``: how long does each arm keep a cue? (docs/studies.md)

reach-cued at the demo's station (a pad per corner, a 5-step cue with its halo lamp, the
hold interlock), the cue and the wait acted through (the arms held), then the act phase.
The delay D between the cue and the go lamp is the setting; chance is 1/4.

Recipe: each arm is trained at the shortest delay from scratch (the demo's recipe), and
each longer delay starts from the same arm's run at the delay before it (a curriculum),
with the whole episode in one TBPTT segment. The issue's recipe, segments of at most 64
steps, was tried first: from D = 128 on the cue and the act phase are then in different
segments with no gradient between them, and on the validation seeds ``ttt_mlp`` fell to
3/50 at D = 128 (the one-segment run of the same fine-tune: 43/50; docs/studies.md,
docs/experiments/2026-12-studies.md). So the chain trains in one segment, and the cut is
kept as a diagnostic: ``<arm>_seg64``, the same fine-tune in segments of ``segment``
steps, for ``cut_arms`` at ``cut_delays``. The headline arms get more training seeds at
the longest delay, on top of the same parent run.
"""

from __future__ import annotations

import dataclasses

from robottt.study.plan import Cell, DataSpec, Run
from robottt.study.report import grid

#: The cue and the wait are acted through (the interlock holds the arms; the expert's "hold"
#: is the target): with them watched, the D = 8 stage did not learn the cue
#: (docs/experiments/2026-12-studies.md).
STATION = {
    "n_targets": 4,
    "cue_steps": 5,
    "pad_slots": [3, 0, 11, 8],
    "cue_halo": 0.15,
}
#: Steps after the go lamp that a window reserves (the expert touches in about 16).
ACT_ALLOWANCE = 24

#: The study, per size: which delays and arms, and what each run and cell costs.
SIZES = {
    "smoke": {
        "delays": (8, 16),
        "arms": ("ttt_mlp", "none"),
        "kv_delays": (),
        "cut_arms": ("ttt_mlp",),
        "cut_delays": (16,),
        "headline": ("ttt_mlp",),
        "seeds": (0, 1),
        "train_episodes": 4,
        "base_steps": 1,
        "tune_steps": 1,
        "batch_size": 2,
        "segment": 16,
        "compile": False,
        "eval_episodes": 2,
    },
    "full": {
        "delays": (8, 32, 128, 256),
        "arms": ("ttt_mlp", "gdn", "none", "hist1", "ttt_linear"),
        "kv_delays": (8, 32),
        "cut_arms": ("ttt_mlp", "gdn"),
        "cut_delays": (128,),
        "headline": ("ttt_mlp", "gdn"),
        "seeds": (0, 1, 2),
        "train_episodes": 64,
        "base_steps": 1000,
        "tune_steps": 200,
        "batch_size": 8,
        "segment": 64,
        "compile": True,
        "eval_episodes": 50,
    },
}
BASE_LR, TUNE_LR = 2e-3, 1e-3


def _data(size: dict, delay: int) -> DataSpec:
    return DataSpec(
        "reach-cued",
        {**STATION, "delay_steps": int(delay)},
        episodes=size["train_episodes"],
        seed=0,
    )


def _recipe(size: dict, delay: int, base: bool) -> dict:
    context = STATION["cue_steps"] + int(delay) + ACT_ALLOWANCE
    return {
        "context": context,
        "segment": context,  # one segment: a cut between cue and act defeats it (docstring)
        "steps": size["base_steps"] if base else size["tune_steps"],
        "batch_size": size["batch_size"],
        "lr": BASE_LR if base else TUNE_LR,
        "warmup": 10 if base else 5,
        "compile": size["compile"],
    }


def plan(size: dict, eval_seed: int, seeds=None) -> list:
    """Every cell: each arm's curriculum chain over the delays, and the headline seeds."""
    seeds = tuple(seeds) if seeds else size["seeds"]
    cells = []

    def cell(run: Run, delay: int) -> Cell:
        return Cell(
            "memory-horizon",
            run,
            "reach-cued",
            {**STATION, "delay_steps": int(delay)},
            episodes=size["eval_episodes"],
            seed=eval_seed,
            chance=0.25,
        )

    arms = list(size["arms"]) + (["kv_attention"] if size["kv_delays"] else [])
    for arm in arms:
        delays = size["kv_delays"] if arm == "kv_attention" else size["delays"]
        parent = None
        for i, d in enumerate(delays):
            # The headline arms' runs train first (the issue's comparison at the longest delay).
            prio = 0 if arm in size["headline"] else 1
            recipe = _recipe(size, d, i == 0)
            run = Run(arm, {"delay": d}, seeds[0], _data(size, d), recipe, parent, prio)
            cells.append(cell(run, d))
            if arm in size["headline"] and d == delays[-1]:
                for s in seeds[1:]:
                    extra = Run(arm, {"delay": d}, s, run.data, run.recipe, parent, prio)
                    cells.append(cell(extra, d))
            if arm in size["cut_arms"] and d in size["cut_delays"]:
                # The diagnostic of a cut gradient: the same fine-tune in short segments.
                cut = dict(run.recipe, segment=size["segment"])
                diag = Run(arm, {"delay": d}, seeds[0], run.data, cut, parent, prio)
                name = f"{arm}_seg{size['segment']}"
                cells.append(dataclasses.replace(cell(diag, d), arm=name))
            parent = run
    return cells


def cell_fields(cell: Cell, res: dict) -> dict:
    """Per-cue success and the rate of episodes that touch any pad at all."""
    rows = res["per_episode"]
    per_cue = {}
    for r in rows:
        k, n = per_cue.get(str(r["cue"]), (0, 0))
        per_cue[str(r["cue"])] = (k + int(r["success"]), n + 1)
    touched = sum(1 for r in rows if r["success"] or " touched pad " in f" {r['failure']}")
    return {
        "per_cue": {c: {"successes": k, "episodes": n} for c, (k, n) in sorted(per_cue.items())},
        "touched_any": touched / max(len(rows), 1),
    }


def extra_markdown(records: list) -> str:
    """Success per cue (cues 0-3) and the rate of episodes that touch any pad, per cell."""

    def fmt(r: dict) -> str:
        cues = ", ".join(f"{c}: {v['successes']}/{v['episodes']}" for c, v in r["per_cue"].items())
        return f"{cues}; touched {100 * r['touched_any']:.0f}%"

    return "\n".join(
        [
            "Per cue (cue: successes/episodes) and the share of episodes that touch any pad:",
            "",
            *grid(records, "delay", fmt),
        ]
    )
