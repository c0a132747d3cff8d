"""``dagger``: does DAgger distillation teach the policy to correct itself? (docs/studies.md)

reach-cued at the demo's station (memory-horizon's, delay 8) with ``ttt_mlp``:

1. ``pi0``: a base policy trained on a small expert set with a recipe fixed before any
   evaluation, so that it fails often;
2. its rollouts in the ``dagger`` variant (the scripted corrector takes over when it heads
   wrong; those steps are the targets), written as episode logs;
3. fine-tunes of ``pi0``, all with the same number of steps: ``dagger_distill`` (the
   policy's steps context, the corrections targets, the state carried through both),
   ``bc_corrections`` (each correction alone), ``bc_all`` (every rollout step a target),
   and ``pi0_more`` (``pi0`` trained on for as many steps on its expert data);
4. all evaluated closed loop without the corrector on held-out seeds, with the
   corrector's takeover rule as a detector only (``dagger="detect"``): ``recovered`` is
   the share of the episodes where it fired that still succeed.
"""

from __future__ import annotations

from robottt.study.memory_horizon import STATION as REACH
from robottt.study.plan import Cell, DataSpec, RolloutSpec, Run

STATION = {**REACH, "delay_steps": 8}
#: Seeds of the correction rollouts: apart from the recorder's, evaluation and validation ones.
ROLLOUT_SEED = 300_000

SIZES = {
    "smoke": {
        "headline": ("dagger_distill",),
        "seeds": (0,),  # the headline seeds are exercised by memory-horizon's smoke
        "expert_episodes": 2,
        "base_steps": 1,
        "rollouts": 2,
        "tune_steps": 1,
        "batch_size": 2,
        "compile": False,
        "eval_episodes": 2,
    },
    "full": {
        "headline": ("dagger_distill", "pi0_more"),
        "seeds": (0, 1, 2),
        "expert_episodes": 16,
        "base_steps": 400,
        "rollouts": 96,
        "tune_steps": 300,
        "batch_size": 8,
        "compile": True,
        "eval_episodes": 50,
    },
}
#: The window holds a whole episode, so every window starts at step 0 with the cue: the
#: longest rollout is cue 5 + wait 8 + act 45 + the corrector's extra 30 = 88 steps.
CONTEXT = 88
FINE_TUNES = {
    "pi0_more": "as_recorded",
    "dagger_distill": "dagger_distill",
    "bc_corrections": "bc_corrections",
    "bc_all": "bc_all",
}


def plan(size: dict, eval_seed: int, seeds=None) -> list:
    seeds = tuple(seeds) if seeds else size["seeds"]
    expert = DataSpec("reach-cued", dict(STATION), episodes=size["expert_episodes"], seed=0)

    def recipe(steps: int, lr: float, samples: str = "as_recorded") -> dict:
        return {
            "context": CONTEXT,
            "segment": CONTEXT,
            "steps": steps,
            "batch_size": size["batch_size"],
            "lr": lr,
            "warmup": 10,
            "compile": size["compile"],
            "samples": samples,
        }

    pi0 = Run("ttt_mlp", {"stage": "pi0"}, seeds[0], expert, recipe(size["base_steps"], 2e-3))
    rollouts = RolloutSpec(
        pi0, "reach-cued", {**STATION, "dagger": True}, size["rollouts"], ROLLOUT_SEED
    )
    runs = {"pi0": [pi0]}
    for name, samples in FINE_TUNES.items():
        data = expert if name == "pi0_more" else rollouts
        runs[name] = [
            Run("ttt_mlp", {"stage": name}, s, data, recipe(size["tune_steps"], 1e-3, samples), pi0)
            for s in (seeds if name in size["headline"] else seeds[:1])
        ]
    return [
        Cell(
            "dagger",
            run,
            "reach-cued",
            {**STATION, "dagger": "detect"},
            episodes=size["eval_episodes"],
            seed=eval_seed,
            chance=0.25,
            arm=name,
            fields={"protocol": "no corrector"},
        )
        for name, rs in runs.items()
        for run in rs
    ]


def cell_fields(cell: Cell, res: dict) -> dict:
    """How often the detector fired, and how many of those episodes still succeeded."""
    rows = res["per_episode"]
    wrong = [r for r in rows if r.get("detections", 0) > 0]
    return {
        "headed_wrong": len(wrong),
        "recovered": sum(r["success"] for r in wrong) / len(wrong) if wrong else None,
    }
