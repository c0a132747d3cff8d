"""``python -m robottt.study NAME``: the studies of docs/studies.md, each end to end.

A study records its data, trains every arm (cached and resumable), evaluates every
checkpoint closed loop on held-out seeds and writes ``results.json``, ``results.md`` and
plots. The studies are registered in :data:`STUDIES`; each module holds its own table of
sizes, its plan and its study-specific fields.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Callable, Tuple

from robottt.study import context_scaling, dagger, memory_horizon, perturbation, video_imitation

#: Evaluation seeds, drawn once here and never used to choose anything; recipes are chosen
#: on the validation seeds (``--validation``). Both far from the recorder's training seeds.
EVAL_SEED = 100_000
VALIDATION_SEED = 200_000

#: Training cost, ms per sample-step (B·T·steps), one torch thread, ``--compile``, the
#: studies' preset at B = 8, T = 64: ``benches/study_cost.py`` on AMD EPYC (Zen 3, AVX2),
#: 2026-12-17 (docs/studies.md, "Budget").
COST_MS = {
    "ttt_mlp": 4.62,
    "ttt_linear": 3.42,
    "gdn": 4.16,
    "kv_attention": 10.80,
    "hist1": 2.29,
    "none": 1.93,
}


#: A watched (context-only) step of a mixer with a state costs this fraction of an acted one
#: (one evaluation instead of the pair of state_advance = "first"): 22% less per step with
#: 48 of 64 steps watched, ttt_mlp and gdn alike (docs/studies.md, "Budget").
WATCHED_FACTOR = {"ttt_mlp": 0.71, "ttt_linear": 0.71, "gdn": 0.71, "kv_attention": 0.71}


@dataclass(frozen=True)
class Study:
    """A registered study: its module (``SIZES``, ``plan``, ``cell_fields``), the setting
    plotted on x, the extra panels of its plot, and the expected episode length and watched
    steps (cue and wait) of a setting (for the budget)."""

    name: str
    question: str
    module: ModuleType
    x: str
    extra_plots: Tuple[str, ...]
    episode_length: Callable[[dict], int]
    watched: Callable[[dict], int]


STUDIES = {
    "memory-horizon": Study(
        "memory-horizon",
        "How long does each arm keep a cue? reach-cued, 4 corner pads, success against "
        "the delay D between the cue and the go lamp (chance 25%).",
        memory_horizon,
        "delay",
        ("touched_any",),
        lambda s: memory_horizon.STATION["cue_steps"] + int(s["delay"]) + 17,
        lambda s: 0,  # the cue and the wait are acted through
    ),
    "context-scaling": Study(
        "context-scaling",
        "Does success rise with the training context T at equal compute? assemble, k = 3 "
        "at a fixed station (chance 1/6); ttt_mlp and gdn at every T (success, stages "
        "completed).",
        context_scaling,
        "context",
        ("stage_fraction",),
        # the expert's episodes: 261-288 steps (docs/studies.md)
        lambda s: min(int(s["context"]), 270),
        lambda s: 0,  # acted through
    ),
    "perturbation": Study(
        "perturbation",
        "Does the policy put back a part that was taken out? assemble, k = 2, perturb; "
        "the expert acts up to the removal, the policy from there (whole-task success, and "
        "the reinstalled fraction).",
        perturbation,
        "perturb",
        ("reinstalled",),
        lambda s: 240,  # the perturbed expert's episodes: 232-253 steps
        lambda s: 0,  # acted through
    ),
    "video-imitation": Study(
        "video-imitation",
        "Does one video of an unseen configuration condition the policy? sequence-recall, "
        "k = 3 at 4 corner pads after a hand's pre-roll; held-out and seen configurations, "
        "and the other-video control.",
        video_imitation,
        "configurations",
        ("stages_completed_mean",),
        lambda s: 155,  # the expert's episodes with the pre-roll: 130-177 steps
        lambda s: 77,  # the pre-roll, watched
    ),
    "dagger": Study(
        "dagger",
        "Does DAgger distillation teach the policy to correct itself? reach-cued, ttt_mlp: "
        "pi0, its corrected rollouts, four fine-tunes of the same steps, no corrector at "
        "evaluation.",
        dagger,
        "protocol",
        (),
        lambda s: 40,  # expert 29 steps; a corrected rollout longer
        lambda s: 0,  # acted through, as memory-horizon's
    ),
}

__all__ = ["WATCHED_FACTOR", "COST_MS", "EVAL_SEED", "STUDIES", "Study", "VALIDATION_SEED"]
