"""Closed-loop evaluation over many episodes: workers, accounting, the results JSON.

:func:`evaluate` runs ``episodes`` episodes (seeds ``seed .. seed + episodes - 1``) of a
task with one policy per worker process (spawned; each opens its own EGL context and
loads its own driver, torch with one thread), logs every episode through
``robottt.episode_log.write_episode`` when that module exists, and returns the results
dict that :func:`write_results` stores as JSON (schema: :data:`RESULTS_FORMAT`, see
docs/demo.md).
"""

from __future__ import annotations

import importlib
import json
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from robottt.rollout.drivers import (
    BatchEngineDriver,
    checkpoint_info,
    make_driver,
    resolve_engine,
)
from robottt.rollout.runner import EpisodeResult, run_batch, run_episode

RESULTS_FORMAT = "robottt.rollout/1"
#: Keys every results dict has (tests check them).
RESULT_KEYS = (
    "format",
    "checkpoint",
    "mixer",
    "config",
    "engine",
    "via_daemon",
    "task",
    "task_kwargs",
    "execute",
    "seed",
    "episodes",
    "successes",
    "success_rate",
    "stages_mean",
    "length_mean",
    "latency_ms",
    "episode_logs",
    "episode_log_note",
    "wall_s",
    "per_episode",
)


def episode_writer() -> tuple:
    """(``robottt.episode_log.write_episode`` or None, a note saying why not)."""
    try:
        module = importlib.import_module("robottt.episode_log")
    except Exception as e:  # ImportError, or a module that does not match the built engine
        return None, (
            f"robottt.episode_log is not usable in this build ({type(e).__name__}: {e}); "
            "episodes were kept in memory "
            "and not written"
        )
    fn = getattr(module, "write_episode", None)
    if fn is None:
        return None, "robottt.episode_log has no write_episode; episodes were not written"
    return fn, None


def leak_warning(task: str, task_kwargs: dict, execute: int) -> Optional[str]:
    """Why an ``execute`` would let a memoryless policy pass ``reach-cued``, or None.

    A chunk planned while the cue is visible runs open loop for ``execute`` steps; if
    that reaches past the delay into the act phase, the chunk itself carries the cue.
    """
    if task != "reach-cued":
        return None
    from robottt.sim.tasks import ReachCued

    t = ReachCued(
        **{
            k: v
            for k, v in task_kwargs.items()
            if k in ("n_targets", "cue_steps", "delay_steps", "act_steps")
        }
    )
    if execute > t.delay_steps:
        return (
            f"execute={execute} > delay_steps={t.delay_steps}: "
            "an open-loop chunk planned during the cue "
            "reaches the act phase, so it can carry the cue without memory"
        )
    return None


# ---- workers ---------------------------------------------------------------------------

_W: dict = {}


def _worker_init(spec: dict, robots=None) -> None:
    """``robots``: a queue of daemon robot names (via the daemon); each worker takes its own."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from robottt.sim import make

    _W["envs"] = [
        make(
            spec["task"],
            seed=0,
            cameras=tuple(spec["cameras"]),
            image_size=spec["image_size"],
            **spec["task_kwargs"],
        )
        for _ in range(spec["batch"])
    ]
    robot = robots.get(timeout=60) if spec["via_daemon"] else None
    if spec["batch"] > 1:
        _W["driver"] = BatchEngineDriver(spec["checkpoint"], spec["batch"])
    else:
        _W["driver"] = make_driver(
            spec["checkpoint"], engine=spec["engine"], via_daemon=spec["via_daemon"], robot=robot
        )
    _W["writer"] = episode_writer()[0] if spec["log_dir"] else None
    _W["spec"] = spec


def _worker_job(seeds: Sequence[int]) -> list:
    """The episodes ``seeds`` (one, or a batch stepped together): ``[(result, episode)]``."""
    spec = _W["spec"]
    options = dict(execute=spec["execute"], handover=spec["handover"], preroll=spec["preroll"])
    if spec["batch"] > 1:
        done = run_batch(_W["envs"], _W["driver"], list(seeds), **options)
    else:
        done = [run_episode(_W["envs"][0], _W["driver"], s, **options) for s in seeds]
    out = []
    for seed, (episode, result) in zip(seeds, done):
        if _W["writer"] is not None:
            path = Path(spec["log_dir"]) / f"{spec['task']}_{seed:06d}.mcap"
            _W["writer"](str(path), episode)
            result.log_path = str(path)
        out.append((result, episode if spec["keep_episodes"] else None))
    return out


def _run_jobs(spec: dict, seeds: Sequence[int], workers: int, progress: bool, desc: str):
    import queue

    from tqdm import tqdm

    out = []
    bar = tqdm(total=len(seeds), desc=desc, unit="ep", disable=not progress, dynamic_ncols=True)
    ok = 0
    b = spec["batch"]
    jobs = [seeds[i : i + b] for i in range(0, len(seeds), b)]
    if workers == 1:
        robots = queue.Queue()
        robots.put(spec["robots"][0])
        _worker_init(spec, robots)
        try:
            for job in jobs:
                done = _worker_job(job)
                out += done
                ok += sum(r.success for r, _ in done)
                bar.update(len(done))
                bar.set_postfix(success=f"{ok}/{len(out)}")
        finally:
            if "driver" in _W:
                _W["driver"].close()
            _W.clear()
    else:
        ctx = mp.get_context("spawn")
        robots = ctx.Queue()
        for r in spec["robots"][:workers]:
            robots.put(r)
        with ctx.Pool(workers, initializer=_worker_init, initargs=(spec, robots)) as pool:
            for done in pool.imap_unordered(_worker_job, jobs):
                out += done
                ok += sum(r.success for r, _ in done)
                bar.update(len(done))
                bar.set_postfix(success=f"{ok}/{len(out)}")
    bar.close()
    out.sort(key=lambda r: r[0].seed)
    return out


# ---- accounting --------------------------------------------------------------------------


def latency_stats(latencies_ms: Sequence[float]) -> dict:
    lat = np.asarray(list(latencies_ms), dtype=float)
    if lat.size == 0:
        return {"p50": None, "p99": None, "mean": None, "max": None, "n": 0}
    return {
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "mean": float(lat.mean()),
        "max": float(lat.max()),
        "n": int(lat.size),
    }


def summarize(results: Sequence[EpisodeResult]) -> dict:
    """Success, stages and length over episodes, and latency over every policy step."""
    n = len(results)
    if n == 0:
        raise ValueError("summarize needs at least one episode result")
    succ = sum(bool(r.success) for r in results)
    return {
        "episodes": n,
        "successes": int(succ),
        "success_rate": succ / n,
        "stages_mean": float(np.mean([r.stages_completed for r in results])),
        "length_mean": float(np.mean([r.length for r in results])),
        "latency_ms": latency_stats([x for r in results for x in r.latency_ms]),
    }


def evaluate(
    checkpoint,
    task: str = "reach-cued",
    episodes: int = 50,
    seed: int = 100_000,
    execute: int = 8,
    engine: str = "auto",
    via_daemon: bool = False,
    workers: int = 2,
    out_dir=None,
    task_kwargs: Optional[dict] = None,
    keep_episodes: bool = False,
    progress: bool = True,
    desc: Optional[str] = None,
    robots: Optional[Sequence[str]] = None,
    handover: Optional[str] = None,
    preroll: Optional[str] = None,
    seeds: Optional[Sequence[int]] = None,
    batch: int = 1,
) -> dict:
    """Evaluate ``checkpoint`` closed loop; returns the results dict (and, with
    ``keep_episodes``, the in-memory episodes under ``"_episodes"``, not written to JSON).

    ``out_dir``: where the episode logs go (``<out_dir>/episodes/``); None: no logs.
    ``via_daemon``: through running ``robottt-serve`` daemons serving ``checkpoint``, one
    per worker, under the robot names ``robots`` (default ``["yam-bimanual"]``): a daemon
    holds one policy state, so there are at most ``len(robots)`` workers. The daemons'
    counters (``stats``) go into the results as ``daemon_stats``.
    ``handover`` (``robottt.rollout.runner.HANDOVERS``): the scripted expert acts until
    then, the policy after (each episode row says where, and for ``"removal"`` whether
    the removed part was reinstalled). ``preroll`` (``robottt.rollout.runner.PREROLLS``):
    what the video pre-roll shows instead of the episode's own configuration. ``seeds``:
    the episode seeds (default ``seed .. seed + episodes - 1``). ``batch``: episodes a worker
    steps together through the Rust engine's ``step_batch`` (each as it would run alone:
    the same results; the policy's latency is then the batch's).
    """
    from robottt.rollout.runner import check_episode_options
    from robottt.sim import TASK_NAMES

    check_episode_options(handover, preroll)  # here, not in every worker

    if task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; known: {list(TASK_NAMES)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    task_kwargs = dict(task_kwargs or {})
    info = checkpoint_info(checkpoint)
    cfg = info["config"]
    if not 1 <= execute <= cfg["horizon"]:
        raise ValueError(f"execute must be in [1, horizon={cfg['horizon']}], got {execute}")
    engine_name = "daemon" if via_daemon else resolve_engine(engine)
    if batch > 1 and engine_name != "rust":
        raise ValueError(f"batch > 1 steps episodes on the Rust engine, not {engine_name!r}")
    robots = list(robots) if robots else ["yam-bimanual"]
    if via_daemon:
        workers = min(workers, len(robots))
    # Fail here, not in every worker: build one driver per daemon (and drop it) to check it answers.
    for robot in robots[:workers] if via_daemon else [None]:
        make_driver(
            checkpoint,
            engine=engine_name if not via_daemon else "auto",
            via_daemon=via_daemon,
            robot=robot,
        ).close()
    writer, note = episode_writer()
    log_dir = None
    if out_dir is not None and writer is not None:
        log_dir = Path(out_dir) / "episodes"
        log_dir.mkdir(parents=True, exist_ok=True)
    if out_dir is None:
        note = "no output directory given; episodes were not written"
    spec = {
        "checkpoint": str(checkpoint),
        "task": task,
        "task_kwargs": task_kwargs,
        "cameras": list(info["camera_names"]),
        "image_size": int(cfg["image_size"]),
        "engine": engine_name if not via_daemon else "auto",
        "via_daemon": via_daemon,
        "execute": int(execute),
        "log_dir": None if log_dir is None else str(log_dir),
        "keep_episodes": keep_episodes,
        "robots": robots,
        "handover": handover,
        "preroll": preroll,
        "batch": int(batch),
    }
    seeds = list(seeds) if seeds is not None else list(range(seed, seed + episodes))
    if not seeds:
        raise ValueError("seeds must hold at least one episode seed")
    episodes = len(seeds)
    spec["batch"] = min(spec["batch"], episodes)  # no more environments than episodes
    t0 = time.perf_counter()
    runs = _run_jobs(
        spec, seeds, min(workers, episodes), progress, desc or f"rollout {cfg['mixer']}"
    )
    wall = time.perf_counter() - t0
    results = [r for r, _ in runs]
    out = {
        "format": RESULTS_FORMAT,
        "checkpoint": str(checkpoint),
        "mixer": cfg["mixer"],
        "config": cfg["name"],
        "engine": engine_name,
        "via_daemon": bool(via_daemon),
        "task": task,
        "task_kwargs": task_kwargs,
        "execute": int(execute),
        "handover": handover,
        "preroll": preroll,
        "seed": int(seed),
        **summarize(results),
        "episode_logs": None if log_dir is None else str(log_dir),
        "episode_log_note": note,
        "wall_s": wall,
        "per_episode": [r.to_dict() for r in results],
    }
    if via_daemon:
        out["daemon_stats"] = {
            r: _daemon_stats(checkpoint, r) for r in robots[: min(workers, episodes)]
        }
    warn = leak_warning(task, task_kwargs, execute)
    if warn:
        out["warning"] = warn
    if keep_episodes:
        out["_episodes"] = [e for _, e in runs]
    return out


def _daemon_stats(checkpoint, robot: str) -> dict:
    """The daemon's counters after the run (policy steps, holds, clamped steps, latency)."""
    drv = make_driver(checkpoint, via_daemon=True, robot=robot)
    try:
        return {
            k: v
            for k, v in drv.client.stats().items()
            if isinstance(v, (int, float, str, bool)) and k != "message"
        }
    finally:
        drv.close()


def write_results(results: dict, path) -> Path:
    """Write a results dict (without in-memory episodes) as JSON."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean = {k: v for k, v in results.items() if not k.startswith("_")}
    with open(path, "w") as f:
        json.dump(clean, f, indent=2)
    return path


def format_table(rows: Sequence[dict], label: Callable[[dict], str] = lambda r: r["mixer"]) -> str:
    """A plain-text table: one row per results dict."""
    head = ("policy", "engine", "episodes", "success", "stages", "length", "p50 ms", "p99 ms")
    lines = [head]
    for r in rows:
        lat = r["latency_ms"]
        lines.append(
            (
                label(r),
                r["engine"],
                str(r["episodes"]),
                f"{100 * r['success_rate']:.0f}% ({r['successes']}/{r['episodes']})",
                f"{r['stages_mean']:.2f}",
                f"{r['length_mean']:.1f}",
                "-" if lat["p50"] is None else f"{lat['p50']:.1f}",
                "-" if lat["p99"] is None else f"{lat['p99']:.1f}",
            )
        )
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    fmt = lambda row: "  ".join(c.ljust(w) for c, w in zip(row, widths))  # noqa: E731
    return "\n".join([fmt(lines[0]), "  ".join("-" * w for w in widths), *map(fmt, lines[1:])])
