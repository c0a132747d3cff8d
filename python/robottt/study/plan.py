"""What a study is made of: data sets, training runs and evaluated cells, each keyed by
its content so that a rerun finds what an earlier one made (docs/studies.md, "Machinery").

A :class:`DataSpec` is a set of recorded expert episodes; a :class:`Run` trains one arm on
one data set with one recipe (optionally starting from another run's weights: the delay
curriculum); a :class:`Cell` evaluates one run's checkpoint closed loop. A study's plan is
the list of its cells; the runs and data sets are what those cells reach.

Keys hash the arguments and :data:`CACHE_VERSION`, not the source: a study takes hours,
and a refactor that leaves the math alone must not throw it away. Each run records the
source hash and the git commit it was trained with, and the report lists them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Optional

from robottt.study.arms import ARMS, STUDY_PRESET, mixer_of, policy_overrides

#: Bumped by hand when a change alters what a cached data set, run or evaluation holds.
CACHE_VERSION = 1


def content_key(obj) -> str:
    """16 hex digits of sha256 over ``obj`` as canonical JSON."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def wilson(k: int, n: int, z: float = 1.96) -> tuple:
    """The 95% Wilson score interval of k successes in n trials (``(0, 1)`` for n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / den
    return max(0.0, c - h), min(1.0, c + h)


@dataclass(frozen=True)
class DataSpec:
    """``episodes`` scripted-expert episodes of ``task`` from seeds ``seed ..`` (or exactly
    the seeds ``seeds``: a split by configuration)."""

    task: str
    task_kwargs: dict
    episodes: int
    seed: int = 0
    variant: str = "plain"
    cameras: tuple = ("top",)
    image_size: int = STUDY_PRESET["overrides"]["image_size"]
    seeds: tuple = ()

    def key(self) -> str:
        return content_key({"v": CACHE_VERSION, "data": _plain(self)})

    def __hash__(self) -> int:
        return hash(self.key())


@dataclass(frozen=True)
class RolloutSpec:
    """A data set of closed-loop rollouts: ``run``'s checkpoint on ``episodes`` seeds from
    ``seed`` (``task_kwargs`` with ``dagger``: the corrector takes over and its steps are
    the targets), written as episode logs like a recording."""

    run: "Run"
    task: str
    task_kwargs: dict
    episodes: int
    seed: int
    execute: int = 8

    def key(self) -> str:
        return content_key(
            {
                "v": CACHE_VERSION,
                "rollout": self.run.key(),
                "task": self.task,
                "task_kwargs": self.task_kwargs,
                "episodes": self.episodes,
                "seed": self.seed,
                "execute": self.execute,
            }
        )

    def __hash__(self) -> int:
        return hash(self.key())


@dataclass(frozen=True)
class Run:
    """One training run: ``arm`` on ``data`` with ``recipe`` (``TrainConfig`` arguments:
    context, segment, steps, batch_size, lr, warmup, compile), seed ``train_seed``;
    ``parent``: the run whose final weights it starts from (``TrainConfig.init``);
    ``priority``: runs of a lower value train first (scheduling only, not in the key)."""

    arm: str
    setting: dict
    train_seed: int
    data: object  # DataSpec or RolloutSpec
    recipe: dict
    parent: Optional["Run"] = None
    priority: int = field(default=1, compare=False)

    def __post_init__(self) -> None:
        mixer_of(self.arm)  # an unknown arm fails here, naming the known ones

    @property
    def mixer(self) -> str:
        return ARMS[self.arm][0]

    def train_args(self) -> dict:
        """The ``TrainConfig`` arguments (without ``out``, ``data`` and ``init``)."""
        return {
            "config": STUDY_PRESET["config"],
            "mixer": self.mixer,
            "config_overrides": {
                k: v for k, v in policy_overrides(self.arm).items() if k != "mixer"
            },
            "seed": self.train_seed,
            **self.recipe,
        }

    def key(self) -> str:
        return content_key(
            {
                "v": CACHE_VERSION,
                "data": self.data.key(),
                "train": self.train_args(),
                "parent": None if self.parent is None else self.parent.key(),
            }
        )

    def sample_steps(self, episode_length: int) -> int:
        """B · min(T, episode) · steps: the sample-steps this run trains (its cost unit)."""
        r = self.recipe
        return int(r["batch_size"]) * min(int(r["context"]), episode_length) * int(r["steps"])

    def __hash__(self) -> int:
        return hash(self.key())


@dataclass(frozen=True)
class Cell:
    """One evaluated cell: ``run``'s checkpoint on ``episodes`` held-out seeds from
    ``seed`` (or exactly the seeds ``seeds``); ``chance``: the success rate of a policy that
    guesses the cue; ``extra``: more ``evaluate`` arguments (handover, preroll); ``fields``:
    constant fields of the cell's record (e.g. which configurations it evaluates)."""

    study: str
    run: Run
    task: str
    task_kwargs: dict
    episodes: int
    seed: int
    chance: float
    execute: int = 8
    extra: dict = field(default_factory=dict)
    seeds: tuple = ()
    arm: str = ""
    fields: dict = field(default_factory=dict)

    def eval_args(self) -> dict:
        args = {
            "task": self.task,
            "task_kwargs": self.task_kwargs,
            "episodes": self.episodes,
            "seed": self.seed,
            "execute": self.execute,
            **self.extra,
        }
        if self.seeds:
            args["seeds"] = list(self.seeds)
        return args

    @property
    def arm_name(self) -> str:
        """The record's arm: the run's, unless the cell names its own (a control)."""
        return self.arm or self.run.arm

    def key(self) -> str:
        return content_key({"v": CACHE_VERSION, "run": self.run.key(), "eval": self.eval_args()})


def _plain(obj) -> dict:
    d = asdict(obj)
    d["cameras"] = list(d.get("cameras", ()))
    if not d.get("seeds"):
        d.pop("seeds", None)  # keys of data sets recorded before explicit seeds stay the same
    else:
        d["seeds"] = list(d["seeds"])
    return d
