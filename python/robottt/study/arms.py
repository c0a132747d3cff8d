"""The studies' arms and their shared policy preset (docs/studies.md).

An *arm* is a policy architecture a study compares: a temporal mixer in the action head,
or the memoryless head with one extra history frame (the paper's "+1 history frame"
baseline). Every arm of a study is trained with the same preset, data and recipe; only
the entries of :data:`ARMS` differ.
"""

from __future__ import annotations

#: The studies' policy: the demo's narrowed ``tiny`` (docs/demo.md, "Task and recipe") with
#: one 32×32 top camera, the size whose cost per sample-step the budgets were estimated from
#: (docs/studies.md, "Budget").
STUDY_PRESET = {
    "config": "tiny",
    "overrides": {
        "d_model": 64,
        "n_heads": 2,
        "vl_layers": 1,
        "n_registers": 2,
        "horizon": 16,
        "image_size": 32,
        "gate_init": 0.5,
        "state_advance": "first",
    },
}

#: arm → (mixer, overrides of the preset that make the arm).
ARMS = {
    "ttt_mlp": ("ttt_mlp", {}),
    "ttt_linear": ("ttt_linear", {}),
    "gdn": ("gdn", {}),
    "kv_attention": ("kv_attention", {}),
    "hist1": ("none", {"hist_frames": 1}),
    "none": ("none", {}),
}


def mixer_of(arm: str) -> str:
    """The temporal mixer of ``arm`` (``hist1``'s is ``none``)."""
    if arm not in ARMS:
        raise ValueError(f"unknown arm {arm!r}; known: {sorted(ARMS)}")
    return ARMS[arm][0]


def policy_overrides(arm: str, preset: dict = STUDY_PRESET) -> dict:
    """The PolicyConfig overrides of ``arm`` on top of the studies' preset."""
    mixer = mixer_of(arm)
    return {**preset["overrides"], **ARMS[arm][1], "mixer": mixer}
