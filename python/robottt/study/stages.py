"""The stages of a study: record the data, train the runs, evaluate the cells. Each
stage skips what its cache already holds and continues what an interruption left
(docs/studies.md, "Machinery").

Layout under the cache directory (``<out>/cache`` unless given):

    data-<key>/     *.mcap and complete.json (the recording's summary)
    run-<arm>-<key>/ ckpt.pt (resumable), metrics.jsonl, model.safetensors, summary.json,
                    run.json (the run's arguments, its source hash and git commit), train.log
    eval-<key>.json  one cell's closed-loop results (robottt.rollout/1 with per-episode rows)

The **store** (``<out>/store`` unless given) keeps what a study cannot cheaply redo, finished
runs (``STORE_FILES``) and evaluations, in the same layout: committed with the results, it
carries a study's training from one machine to the next (a rerun copies it into the cache
and trains only what it lacks). A run still training is **parked** there too, every
``PARK_EVERY_S`` and on ``--park`` (``partial/run-<arm>-<key>/``: its checkpoint and
metrics, ``PARK_FILES``), so that a rerun on another machine resumes it from that
checkpoint; a finished run's parked copy is removed. Data sets are not stored: they are
recorded again in minutes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from robottt.study.plan import Cell, DataSpec, RolloutSpec, Run


def source_hash() -> str:
    """sha256 (16 hex) over the sources a run or an evaluation depends on."""
    import hashlib

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in ("sim", "data", "model", "train", "rollout"):
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def git_commit() -> str:
    """The checkout's HEAD (with ``+dirty`` if it has changes), or ``"unknown"``."""
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if head.returncode != 0:
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


# ---- record ----------------------------------------------------------------------------------


def data_dir(cache: Path, spec: DataSpec) -> Path:
    return cache / f"data-{spec.key()}"


def record_data(cache: Path, specs: Sequence[DataSpec], workers: int, progress: bool) -> Dict:
    """Every data set the plan needs, recorded once (``complete.json`` marks a finished one;
    an unfinished directory is recorded anew). Returns ``{key: summary}``."""
    from robottt.sim.record import record

    out = {}
    for spec in specs:
        d = data_dir(cache, spec)
        marker = d / "complete.json"
        if marker.exists():
            out[spec.key()] = json.loads(marker.read_text())
            continue
        if d.exists():
            shutil.rmtree(d)
        t0 = time.perf_counter()
        res = record(
            spec.task,
            spec.episodes,
            d,
            seed=spec.seed,
            variant=spec.variant,
            workers=workers,
            cameras=spec.cameras,
            image_size=spec.image_size,
            progress=progress,
            seeds=list(spec.seeds) or None,
            **spec.task_kwargs,
        )
        summary = {
            "spec": json.loads(json.dumps(spec.__dict__, default=list)),
            "expert_success": sum(r[1] for r in res),
            "episodes": len(res),
            "steps": sum(r[2] for r in res),
            "max_length": max(r[2] for r in res),
            "seconds": time.perf_counter() - t0,
        }
        marker.write_text(json.dumps(summary, indent=2))
        out[spec.key()] = summary
    return out


def record_rollouts(cache: Path, spec: RolloutSpec, workers: int, progress: bool) -> dict:
    """``spec``'s rollouts as episode logs in ``data-<key>/`` (its run must be trained)."""
    from robottt.rollout.evaluate import evaluate

    d = data_dir(cache, spec)
    marker = d / "complete.json"
    if marker.exists():
        return json.loads(marker.read_text())
    tmp = d.with_name(d.name + ".part")
    if tmp.exists():
        shutil.rmtree(tmp)
    res = evaluate(
        run_dir(cache, spec.run) / "model.safetensors",
        spec.task,
        episodes=spec.episodes,
        seed=spec.seed,
        execute=spec.execute,
        workers=max(1, min(workers, spec.episodes // 8)),
        out_dir=tmp,
        task_kwargs=spec.task_kwargs,
        progress=progress,
        desc=f"rollouts of {spec.run.arm} {_setting_str(spec.run.setting)}",
    )
    if res.get("episode_logs") is None:
        raise RuntimeError(f"rollouts need the episode log: {res.get('episode_log_note')}")
    if d.exists():
        shutil.rmtree(d)
    (tmp / "episodes").rename(d)
    shutil.rmtree(tmp)
    rows = res["per_episode"]
    summary = {
        "rollout_of": run_dir(cache, spec.run).name,
        "episodes": len(rows),
        "successes": sum(r["success"] for r in rows),
        "with_correction": sum(1 for r in rows if r["corrected_steps"] > 0),
        "corrected_steps": sum(r["corrected_steps"] for r in rows),
        "steps": sum(r["length"] for r in rows),
    }
    marker.write_text(json.dumps(summary, indent=2))
    return summary


# ---- store -----------------------------------------------------------------------------------

# What a finished run leaves for its evaluation and its children (model.safetensors: `init`
# reads its weights, config and normalization) and its report (summary, run.json, metrics);
# model.safetensors last, as it marks a run whole.
STORE_FILES = ("summary.json", "run.json", "metrics.jsonl", "model.safetensors")


#: What an unfinished run resumes from on another machine: ckpt.pt holds the model, the
#: optimizer, the step and every RNG (docs/checkpoint.md); the rest is its record so far.
PARK_FILES = ("run.json", "metrics.jsonl", "metrics.csv", "ckpt.pt")
#: Seconds between parkings of the runs in training (at most this much training is lost
#: with a machine that goes away).
PARK_EVERY_S = 600.0


def park_dir(store: Path, name: str) -> Path:
    return store / "partial" / name


def _parked_step(d: Path) -> int:
    """The step of the checkpoint parked in ``d`` (-1: none)."""
    f = d / "parked.json"
    return int(json.loads(f.read_text())["step"]) if f.exists() else -1


def _ckpt_step(path: Path) -> int:
    from robottt.train.checkpoint import load_checkpoint

    return int(load_checkpoint(path)["step"]) if path.exists() else -1


def park(cache: Path, store: Optional[Path], runs: Sequence[Run]) -> List[tuple]:
    """Copies every unfinished run's checkpoint that is newer than its parked one into the
    store (``partial/``); returns (run directory name, step) of those parked."""
    if store is None:
        return []
    parked = []
    for run in runs:
        src = run_dir(cache, run)
        if run_done(cache, run) or not (src / "ckpt.pt").exists():
            continue
        dst = park_dir(store, src.name)
        dst.mkdir(parents=True, exist_ok=True)
        # The checkpoint first, its step read from the copy: the trainer replaces ckpt.pt
        # atomically, so the copy is one whole checkpoint, whichever.
        tmp = dst / "ckpt.pt.tmp"
        shutil.copy2(src / "ckpt.pt", tmp)
        step = _ckpt_step(tmp)
        if step <= _parked_step(dst):
            tmp.unlink()
            continue
        for f in PARK_FILES[:-1]:
            if (src / f).exists():
                shutil.copy2(src / f, dst / f)
        os.replace(tmp, dst / "ckpt.pt")
        (dst / "parked.json").write_text(json.dumps({"step": step, "at": time.time()}) + "\n")
        parked.append((src.name, step))
    return parked


def _unpark(store: Path, cache: Path) -> int:
    """Parked runs into ``cache`` where the cache holds no later checkpoint; returns how many."""
    n = 0
    for src in sorted((store / "partial").glob("run-*")):
        dst = cache / src.name
        if _dir_done(store / src.name):  # finished since it was parked
            shutil.rmtree(src, ignore_errors=True)
            continue
        step = _parked_step(src)
        if step < 0 or step <= max(_ckpt_step(dst / "ckpt.pt"), _summary_step(dst)):
            continue
        dst.mkdir(parents=True, exist_ok=True)
        for f in PARK_FILES:
            if (src / f).exists():
                shutil.copy2(src / f, dst / f)
        n += 1
    return n


def hydrate(store: Optional[Path], cache: Path) -> int:
    """Copies into ``cache`` the stored runs and evaluations it lacks, and the parked runs
    whose checkpoint is later than the cache's; returns how many."""
    if store is None or not store.is_dir():
        return 0
    n = 0
    for src in sorted(store.glob("run-*")):
        dst = cache / src.name
        if _dir_done(dst):
            continue
        missing = [f for f in STORE_FILES if not (src / f).exists()]
        if missing:
            raise ValueError(f"stored run {src} lacks {missing}")
        dst.mkdir(parents=True, exist_ok=True)
        for f in STORE_FILES:
            shutil.copy2(src / f, dst / f)
        n += 1
    for src in sorted(store.glob("eval-*.json")):
        if not (cache / src.name).exists():
            shutil.copy2(src, cache / src.name)
            n += 1
    return n + _unpark(store, cache)


def _publish_run(cache: Path, store: Optional[Path], run: Run) -> None:
    """A finished run's ``STORE_FILES`` into the store, its parked copy removed."""
    if store is None:
        return
    src, dst = run_dir(cache, run), store / run_dir(cache, run).name
    dst.mkdir(parents=True, exist_ok=True)
    for f in STORE_FILES:
        shutil.copy2(src / f, dst / f)
    shutil.rmtree(park_dir(store, src.name), ignore_errors=True)


def sync_store(cache: Path, store: Optional[Path], runs: Sequence[Run]) -> int:
    """Every finished run of ``runs`` that the store lacks, copied into it; returns how many
    (a run trained by an older version of the study, or before the store was given)."""
    n = 0
    for run in runs:
        stored = store / run_dir(cache, run).name / "model.safetensors" if store else None
        if stored is not None and run_done(cache, run) and not stored.exists():
            _publish_run(cache, store, run)
            n += 1
    return n


def _publish_eval(store: Optional[Path], path: Path) -> None:
    if store is not None:
        store.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, store / path.name)


# ---- train -----------------------------------------------------------------------------------


def run_dir(cache: Path, run: Run) -> Path:
    return cache / f"run-{run.arm}-{run.key()}"


def _ready(cache: Path, run: Run) -> bool:
    """A run can start: its parent and the run its rollouts come from are trained."""
    deps = [run.parent] + ([run.data.run] if isinstance(run.data, RolloutSpec) else [])
    return all(d is None or run_done(cache, d) for d in deps)


def run_done(cache: Path, run: Run) -> bool:
    """Trained to its last step (a trainer stopped short, ``stop_after``, exports too)."""
    d = run_dir(cache, run)
    return _dir_done(d) and _summary_step(d) >= run.recipe["steps"]


def _summary_step(d: Path) -> float:
    """The step of the export in ``d`` (-1: none; inf: a summary that does not say)."""
    f = d / "summary.json"
    if not f.exists():
        return -1
    step = json.loads(f.read_text()).get("step")
    return float("inf") if step is None else step


def _dir_done(d: Path) -> bool:
    return (d / "model.safetensors").exists() and (d / "summary.json").exists()


def _train_worker(out: str, targs: dict) -> None:
    """One run in its own process, one torch thread, output to ``out/train.log``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    log = open(Path(out) / "train.log", "a", buffering=1)
    sys.stdout = sys.stderr = log
    import torch
    import torch._dynamo  # noqa: F401  (before any EGL context: docs/demo.md)

    torch.set_num_threads(1)
    from robottt.train import loop

    summary = loop.train(loop.TrainConfig(out=out, threads=1, progress=False, resume=True, **targs))
    print(json.dumps(summary))


def _write_run_json(cache: Path, run: Run) -> Path:
    d = run_dir(cache, run)
    d.mkdir(parents=True, exist_ok=True)
    old = json.loads((d / "run.json").read_text()) if (d / "run.json").exists() else {}
    # every (re)start of the run, in order: a resumed run may span several commits
    starts = old.get("starts", []) + [{"source": source_hash(), "commit": git_commit()}]
    meta = {
        "arm": run.arm,
        "setting": run.setting,
        "train_seed": run.train_seed,
        "train_args": _targs(cache, run, 0),
        "source": starts[0]["source"],
        "commit": starts[0]["commit"],
        "starts": starts,
    }
    (d / "run.json").write_text(json.dumps(meta, indent=2))
    return d


def _park_quietly(cache: Path, store: Optional[Path], runs: Sequence[Run]) -> None:
    """``park``, a failure only reported: training goes on without it."""
    try:
        for name, step in park(cache, store, runs):
            print(f"robottt.study: parked {name} at step {step}", flush=True)
    except (OSError, ValueError) as e:
        print(f"robottt.study: warning: could not park runs: {e}", flush=True)


def _train_here(cache: Path, run: Run, store: Optional[Path], progress: bool) -> None:
    """One run in this process (its output to ``train.log``), resumable like the others,
    parked every ``PARK_EVERY_S`` by a helper thread and copied into ``store`` when done."""
    import contextlib
    import threading

    import torch

    from robottt.train import loop

    if isinstance(run.data, RolloutSpec):
        record_rollouts(cache, run.data, 1, progress)
    d = _write_run_json(cache, run)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    stop = threading.Event()

    def parker() -> None:
        while not stop.wait(PARK_EVERY_S):
            _park_quietly(cache, store, [run])

    helper = threading.Thread(target=parker, name="robottt-park", daemon=True)
    helper.start()
    try:
        with open(d / "train.log", "a", buffering=1) as log, contextlib.redirect_stdout(log):
            with contextlib.redirect_stderr(log):
                loop.train(
                    loop.TrainConfig(
                        out=str(d), threads=1, progress=False, resume=True, **_targs(cache, run, 25)
                    )
                )
    finally:
        stop.set()
        helper.join()
        torch.set_num_threads(threads)
    _publish_run(cache, store, run)


def _targs(cache: Path, run: Run, ckpt_every: int) -> dict:
    targs = dict(run.train_args(), data=str(data_dir(cache, run.data)), ckpt_every=ckpt_every)
    if run.parent is not None:
        targs["init"] = str(run_dir(cache, run.parent) / "model.safetensors")
    return targs


def train_runs(
    cache: Path, runs: Sequence[Run], workers: int, progress: bool, store: Optional[Path] = None
) -> None:
    """Train every run not yet done, ``workers`` at a time (a run waits for its parent),
    each resumable from its last checkpoint and copied into ``store`` once finished; a
    failure stops the others and raises with the end of its log."""
    from tqdm import tqdm

    from robottt.train.metrics import read_jsonl

    todo = [r for r in _ordered(runs) if not run_done(cache, r)]
    if not todo:
        return
    if workers == 1:  # one at a time, in this process (no process start per run)
        for run in tqdm(todo, desc="runs", unit="run", disable=not progress):
            _train_here(cache, run, store, progress)
        return
    ctx = mp.get_context("spawn")
    active: Dict[Run, tuple] = {}
    total = tqdm(total=len(todo), desc="runs done", unit="run", disable=not progress, position=0)
    slots = list(range(1, workers + 1))
    parked_at = time.monotonic()
    while todo or active:
        for run in [r for r in todo if _ready(cache, r)]:
            if len(active) >= workers:
                break
            if isinstance(run.data, RolloutSpec):  # its data: the rollouts of a trained run
                try:
                    record_rollouts(cache, run.data, max(1, workers - len(active)), progress)
                except BaseException:
                    for other, _, _ in active.values():
                        other.terminate()
                    raise
            d = _write_run_json(cache, run)
            proc = ctx.Process(target=_train_worker, args=(str(d), _targs(cache, run, 25)))
            proc.start()
            pos = slots.pop(0)
            bar = tqdm(
                total=run.recipe["steps"],
                desc=f"{run.arm} {_setting_str(run.setting)} s{run.train_seed}",
                unit="step",
                position=pos,
                leave=False,
                disable=not progress,
                dynamic_ncols=True,
            )
            active[run] = (proc, bar, pos)
            todo.remove(run)
        if not active:
            raise RuntimeError("runs wait for parents that are not in the plan")
        time.sleep(2.0)
        if time.monotonic() - parked_at >= PARK_EVERY_S:
            _park_quietly(cache, store, list(active))
            parked_at = time.monotonic()
        for run, (proc, bar, pos) in list(active.items()):
            recs = read_jsonl(run_dir(cache, run) / "metrics.jsonl")
            if recs and recs[-1]["step"] != bar.n:
                bar.n = recs[-1]["step"]
                bar.set_postfix(loss=f"{recs[-1]['loss']:.3f}")
                bar.refresh()
            if proc.is_alive():
                continue
            proc.join()
            bar.close()
            slots.append(pos)
            del active[run]
            _finished(cache, store, run, proc.exitcode, [p for p, _, _ in active.values()])
            total.update(1)
    total.close()


def _finished(cache: Path, store: Optional[Path], run: Run, exitcode, others: list) -> None:
    """A trainer process has ended: its run into the store, or the others stopped and its
    failure raised with the end of its log."""
    if exitcode != 0 or not run_done(cache, run):
        for other in others:
            other.terminate()
        tail = (run_dir(cache, run) / "train.log").read_text()[-3000:]
        raise RuntimeError(
            f"training {run.arm} {run.setting} failed (exit {exitcode}); "
            f"end of {run_dir(cache, run) / 'train.log'}:\n{tail}"
        )
    _publish_run(cache, store, run)


def _ordered(runs: Sequence[Run]) -> List[Run]:
    """Every run and its ancestors, each once: by ``priority``, then shallowest first
    (parents before children; among runs as deep, the plan's order): every arm's curve
    advances a setting at a time, so a recipe that fails at a setting shows before the
    longer runs built on it."""
    seen, out = {}, []

    def visit(r: Run) -> int:
        deps = ([r.parent] if r.parent is not None else []) + (
            [r.data.run] if isinstance(r.data, RolloutSpec) else []
        )
        depth = 1 + max((visit(d) for d in deps), default=-1)
        if r.key() not in seen:
            seen[r.key()] = depth
            out.append((r.priority, depth, len(out), r))
        return seen[r.key()]

    for r in runs:
        visit(r)
    return [r for *_, r in sorted(out, key=lambda x: x[:3])]


def _setting_str(setting: dict) -> str:
    return " ".join(f"{k}={v}" for k, v in setting.items())


# ---- evaluate --------------------------------------------------------------------------------


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


#: Evaluation episodes a worker steps together (``Policy.step_batch``).
EVAL_BATCH = 8


def eval_path(cache: Path, cell: Cell) -> Path:
    return cache / f"eval-{cell.key()}.json"


def evaluate_cells(
    cache: Path, cells: Sequence[Cell], workers: int, progress: bool, store: Optional[Path] = None
) -> Dict:
    """Closed-loop results of every cell whose run is trained, in process on the Rust
    engine (the PyTorch policy where the engine is not built); cached per cell and copied
    into ``store``."""
    from robottt.rollout.drivers import resolve_engine
    from robottt.rollout.evaluate import evaluate, write_results

    out = {}
    for cell in cells:
        p = eval_path(cache, cell)
        if not run_done(cache, cell.run):
            continue
        ckpt = run_dir(cache, cell.run) / "model.safetensors"
        sha = _sha256(ckpt)
        if p.exists():
            cached = json.loads(p.read_text())
            if cached.get("checkpoint_sha256") == sha:
                if store is not None and not (store / p.name).exists():
                    _publish_eval(store, p)
                out[cell.key()] = cached
                continue  # else the run was trained anew since: evaluate again
        res = evaluate(
            ckpt,
            cell.task,
            episodes=cell.episodes,
            seed=cell.seed,
            seeds=list(cell.seeds) or None,
            execute=cell.execute,
            # a rollout worker process pays for itself from about 8 episodes on; each steps
            # 8 at once (the same results: 1.15-1.29x faster, docs/studies.md "Budget")
            workers=max(1, min(workers, cell.episodes // 8)),
            batch=EVAL_BATCH if resolve_engine("auto") == "rust" else 1,
            out_dir=None,
            task_kwargs=cell.task_kwargs,
            progress=progress,
            desc=f"eval {cell.arm_name} {_setting_str(cell.run.setting)} s{cell.run.train_seed}",
            **cell.extra,
        )
        res["checkpoint_sha256"] = sha
        tmp = p.with_suffix(".part")
        write_results(res, tmp)
        tmp.replace(p)  # a cell's result appears whole or not at all
        _publish_eval(store, p)
        out[cell.key()] = res
    return out
