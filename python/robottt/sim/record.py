"""Record scripted-expert episodes: in memory (:func:`record_episode`) or to MCAP (the CLI).

``python -m robottt.sim.record --task reach-cued --episodes 200 --out data/ --workers 2``
writes one episode log per file (``<task>_<seed>.mcap``) through
``robottt.episode_log.write_episode(path, episode)`` (the Rust MCAP writer, docs/design.md §6),
with a progress bar; episode ``i`` uses seed ``--seed + i``, so runs are reproducible
and can be split across machines.

Each recorded step ``t`` holds the observation at ``t`` and the joint target applied at
``t``. Sources: ``expert`` (the scripted expert), ``human_video`` (the pre-roll's
context-only frames: state and action zeros, not supervised), and in the DAgger variant
``policy`` (a scripted policy that aims at the wrong pad or socket; not supervised) and
``correction`` (the corrector's takeover; supervised).
"""

from __future__ import annotations

import argparse
import importlib
import multiprocessing as mp
import os
import sys
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from robottt.data import SOURCES, Episode

VARIANTS = ("plain", "video_preroll", "perturb", "dagger")


def default_writer() -> Callable:
    """``robottt.episode_log.write_episode``, or a clear error if the module is missing."""
    try:
        module = importlib.import_module("robottt.episode_log")
    except (
        ImportError,
        AttributeError,
    ) as e:  # AttributeError: a native module older than the wrapper
        raise RuntimeError(
            "writing MCAP episodes needs robottt.episode_log.write_episode "
            "(the Rust MCAP writer in robot-io, exposed through robottt._engine); "
            "it is not available in this build "
            f"({e}). Build the engine (`make setup`) or pass writer= to record()."
        ) from None
    fn = getattr(module, "write_episode", None)
    if fn is None:
        raise RuntimeError("robottt.episode_log has no write_episode(path, episode)")
    return fn


def _variant_flags(variant: str) -> dict:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    return {k: variant == k for k in ("video_preroll", "perturb", "dagger")}


def record_episode(
    task: str,
    seed: int,
    variant: str = "plain",
    cameras: Sequence[str] = ("top",),
    image_size: int = 48,
    env=None,
    **task_kwargs,
) -> Episode:
    """Run the scripted expert (or, for ``dagger``, the wrong policy under the corrector)
    for one episode and return it in memory."""
    from robottt.sim import make
    from robottt.sim.expert import Expert

    flags = _variant_flags(variant)
    if env is None:
        env = make(task, seed=seed, cameras=cameras, image_size=image_size, **flags, **task_kwargs)
    obs, info = env.reset(seed=seed)
    wrong = Expert(wrong=True) if flags["dagger"] else None
    rows = {
        k: []
        for k in (
            "images",
            "state",
            "action",
            "is_first",
            "context_only",
            "supervise",
            "source",
            "stage",
        )
    }
    while True:
        action = wrong.act(env) if wrong is not None else env.expert_action()
        stage = info["stage"]
        nobs, _, terminated, truncated, info = env.step(action)
        source = info["source"]
        if source == "policy" and wrong is None:
            source = "expert"
        context_only = bool(obs["context_only"])
        rows["images"].append(obs["images"])
        rows["state"].append(obs["state"])
        rows["action"].append(
            np.zeros_like(info["applied_action"]) if context_only else info["applied_action"]
        )
        rows["is_first"].append(bool(obs["is_first"]))
        rows["context_only"].append(context_only)
        rows["supervise"].append(source in ("expert", "correction") and not context_only)
        rows["source"].append(SOURCES.index(source))
        rows["stage"].append(stage)
        obs = nobs
        if terminated or truncated:
            break
    return Episode(
        images=np.stack(rows["images"]),
        state=np.stack(rows["state"]),
        action=np.stack(rows["action"]),
        is_first=np.array(rows["is_first"]),
        context_only=np.array(rows["context_only"]),
        supervise=np.array(rows["supervise"]),
        source=np.array(rows["source"]),
        stage=np.array(rows["stage"]),
        instruction=env.instruction,
        camera_names=list(env.cameras),
        fps=30.0,
        robot="yam-bimanual",
        task=task,
        seed=int(seed),
        success=bool(info["success"]),
        stages_completed=int(info["stages_completed"]),
    )


#: One environment per configuration and process: building the model and its renderer
#: costs about as much as a short episode, and ``reset(seed)`` sets everything anew.
_ENVS: dict = {}


def _job(args) -> tuple[int, bool, int, str]:
    task, seed, variant, cameras, image_size, task_kwargs, out, writer = args
    from robottt.sim import make

    key = (
        task,
        variant,
        cameras,
        image_size,
        tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in task_kwargs.items())),
    )
    if key not in _ENVS:
        _ENVS[key] = make(
            task,
            seed=seed,
            cameras=cameras,
            image_size=image_size,
            **_variant_flags(variant),
            **task_kwargs,
        )
    ep = record_episode(task, seed, variant, env=_ENVS[key])
    path = Path(out) / f"{task}_{variant}_{seed:06d}.mcap"
    writer(str(path), ep)
    return seed, bool(ep.success), len(ep), str(path)


def record(
    task: str,
    episodes: int,
    out,
    seed: int = 0,
    variant: str = "plain",
    workers: int = 2,
    cameras: Sequence[str] = ("top",),
    image_size: int = 48,
    writer: Optional[Callable] = None,
    progress: bool = True,
    seeds: Optional[Sequence[int]] = None,
    **task_kwargs,
) -> list[tuple[int, bool, int, str]]:
    """Record ``episodes`` episodes (seeds ``seed .. seed + episodes - 1``, or the given
    ``seeds``, whose number must then be ``episodes``) into ``out``.

    ``writer(path, episode)`` writes one file; default ``robottt.episode_log.write_episode``.
    It must be a module-level function when ``workers > 1`` (it is sent to the workers).
    Returns ``(seed, success, steps, path)`` per episode, in seed order.
    """
    from tqdm import tqdm

    from robottt.sim import TASK_NAMES

    if task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; known: {list(TASK_NAMES)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    _variant_flags(variant)
    from robottt.sim.tasks import TASKS

    try:
        TASKS[task](**task_kwargs)  # bad task arguments fail here, not in a worker
    except TypeError as e:
        raise ValueError(f"bad arguments for task {task!r}: {e}") from None
    writer = writer or default_writer()
    Path(out).mkdir(parents=True, exist_ok=True)
    seeds = list(seeds) if seeds is not None else [seed + i for i in range(episodes)]
    if len(seeds) != episodes or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be {episodes} distinct seeds, got {len(seeds)}")
    jobs = [
        (task, s, variant, tuple(cameras), image_size, task_kwargs, str(out), writer) for s in seeds
    ]
    results = []
    bar = tqdm(total=episodes, desc=f"record {task} ({variant})", unit="ep", disable=not progress)
    if workers == 1:
        for j in jobs:
            results.append(_job(j))
            bar.update(1)
    else:
        os.environ.setdefault("MUJOCO_GL", "egl")
        # spawn: each worker opens its own EGL context, none inherited through fork.
        with mp.get_context("spawn").Pool(workers) as pool:
            for r in pool.imap_unordered(_job, jobs):
                results.append(r)
                bar.update(1)
    bar.close()
    return sorted(results)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description="Record scripted-expert episodes of the YAM station to MCAP."
    )
    ap.add_argument("--task", required=True, choices=["reach-cued", "sequence-recall", "assemble"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    ap.add_argument("--variant", default="plain", choices=VARIANTS)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--cameras", default="top", help="comma-separated from top,left_wrist,right_wrist"
    )
    ap.add_argument("--image-size", type=int, default=48)
    ap.add_argument("--n-targets", type=int, help="reach-cued: number of pads")
    ap.add_argument("--k", type=int, help="sequence-recall: sequence length; assemble: parts")
    ap.add_argument(
        "--far-prob",
        type=float,
        help="assemble: probability that a part's socket is on the far half",
    )
    a = ap.parse_args(argv)
    kw = {}
    if a.n_targets is not None:
        kw["n_targets"] = a.n_targets
    if a.k is not None:
        kw["k"] = a.k
    if a.far_prob is not None:
        kw["far_prob"] = a.far_prob
    try:
        results = record(
            a.task,
            a.episodes,
            a.out,
            seed=a.seed,
            variant=a.variant,
            workers=a.workers,
            cameras=tuple(c for c in a.cameras.split(",") if c),
            image_size=a.image_size,
            **kw,
        )
    except (ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ok = sum(r[1] for r in results)
    steps = sum(r[2] for r in results)
    print(f"{len(results)} episodes, {steps} steps, expert success {ok}/{len(results)} -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
