"""``python -m robottt.study NAME [--out DIR] [--size smoke|full] [--workers N] [--seeds ...]``

Runs one study end to end (docs/studies.md): record → train → evaluate → report, each
stage reusing what the cache holds. ``--list`` names the studies; ``--estimate`` prints
the plan's runs and their estimated machine time without running anything;
``--validation`` evaluates on the validation seeds (for choosing a recipe) instead of the
held-out evaluation seeds. ``--only SELECTOR ...`` trains only the runs of the cells it
selects (and their parents): ``ARM``, ``ARM/KEY=VALUE`` (a setting) or ``ARM/KEY=VALUE/sSEED``
(a training seed), e.g. ``--only gdn/delay=256/s1``; every cell already trained is
evaluated and reported as usual. Finished runs and evaluations are copied into the store
(``--store``, default ``<out>/store``), and a rerun on a fresh checkout starts from it;
runs still training are parked there every ten minutes, and ``--park`` (from another
shell, e.g. before the machine goes away) parks them now: a rerun elsewhere resumes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from robottt.study import COST_MS, EVAL_SEED, STUDIES, VALIDATION_SEED, WATCHED_FACTOR
from robottt.study.plan import DataSpec
from robottt.study.report import record_of, write_report
from robottt.study.stages import (
    _ordered,
    evaluate_cells,
    git_commit,
    hydrate,
    park,
    park_dir,
    record_data,
    run_dir,
    run_done,
    source_hash,
    sync_store,
    train_runs,
)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m robottt.study", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("name", nargs="?", help="the study (--list names them)")
    ap.add_argument("--list", action="store_true", help="name the studies and exit")
    ap.add_argument("--out", help="output directory (default studies/<name>, or <name>-<size>)")
    ap.add_argument("--cache", help="cache directory (default <out>/cache)")
    ap.add_argument(
        "--store",
        help="finished runs and evaluations to commit with the results (default <out>/store)",
    )
    ap.add_argument("--no-store", action="store_true", help="neither read nor write the store")
    ap.add_argument("--size", choices=("smoke", "full"), default="full")
    ap.add_argument("--workers", type=int, default=2, help="trainers (and rollout workers) at once")
    ap.add_argument(
        "--seeds", type=int, nargs="+", help="training seeds (the first is every arm's)"
    )
    ap.add_argument("--validation", action="store_true", help="evaluate on the validation seeds")
    ap.add_argument(
        "--estimate", action="store_true", help="print the plan and its cost, run nothing"
    )
    ap.add_argument(
        "--no-train", action="store_true", help="evaluate and report only what is trained"
    )
    ap.add_argument(
        "--only",
        nargs="+",
        metavar="SELECTOR",
        help="train only these cells' runs: ARM, ARM/KEY=VALUE or ARM/KEY=VALUE/sSEED",
    )
    ap.add_argument(
        "--park",
        action="store_true",
        help="copy the checkpoints of the runs in training into the store and exit "
        "(a rerun on another machine resumes them)",
    )
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if not a.list and not a.name:
        ap.error("give a study name (--list names them)")
    if a.name and a.name not in STUDIES:
        ap.error(f"unknown study {a.name!r}; known: {', '.join(STUDIES)}")
    if a.workers < 1:
        ap.error(f"--workers must be >= 1, got {a.workers}")
    try:
        a.only = [parse_selector(x) for x in a.only or []]
    except ValueError as e:
        ap.error(str(e))
    return a


def parse_selector(text: str) -> tuple:
    """``ARM[/KEY=VALUE][/sSEED]`` → (arm, setting or None, seed or None)."""
    parts = text.split("/")
    if not parts[0] or len(parts) > 3:
        raise ValueError(f"--only {text!r}: expected ARM, ARM/KEY=VALUE or ARM/KEY=VALUE/sSEED")
    setting, seed = None, None
    for p in parts[1:]:
        if p.startswith("s") and p[1:].isdigit():
            seed = int(p[1:])
        elif "=" in p and p.index("=") > 0:
            k, v = p.split("=", 1)
            setting = (k, v)
        else:
            raise ValueError(f"--only {text!r}: {p!r} is neither KEY=VALUE nor sSEED")
    return parts[0], setting, seed


def selected(cell, selectors: list) -> bool:
    """Whether ``cell`` matches any selector (by its reported arm, a setting, the seed)."""
    for arm, setting, seed in selectors:
        if cell.arm_name != arm or (seed is not None and cell.run.train_seed != seed):
            continue
        if setting is None or str(cell.run.setting.get(setting[0])) == setting[1]:
            return True
    return False


def estimate(study, cells) -> list:
    """Rows (arm, setting, seed, sample-steps, estimated hours on one core) of the plan's runs."""
    rows = []
    for run in _ordered([c.run for c in cells]):
        length = study.episode_length(run.setting)
        n = run.sample_steps(length)
        share = min(study.watched(run.setting), length) / length
        per = COST_MS[run.arm] * (1 - share + share * WATCHED_FACTOR.get(run.arm, 1.0))
        rows.append((run.arm, run.setting, run.train_seed, n, n * per / 3.6e6))
    return rows


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.list:
        for s in STUDIES.values():
            print(f"{s.name:16s} {s.question}")
        return 0
    study = STUDIES[a.name]
    size = study.module.SIZES[a.size]
    split = "validation" if a.validation else "evaluation"
    seed0 = VALIDATION_SEED if a.validation else EVAL_SEED
    cells = study.module.plan(size, seed0, a.seeds)
    default_out = f"studies/{a.name}" + ("" if a.size == "full" else f"-{a.size}")
    out = Path(a.out or default_out) / ("validation" if a.validation else "")
    cache = (Path(a.cache) if a.cache else Path(a.out or default_out) / "cache").resolve()
    store = (
        None if a.no_store else (Path(a.store or Path(a.out or default_out) / "store")).resolve()
    )
    rows = estimate(study, cells)
    core_h = sum(r[4] for r in rows)
    print(
        f"{a.name} ({a.size}): {len(cells)} cells, {len(rows)} runs, "
        f"{sum(r[3] for r in rows) / 1e6:.2f} M sample-steps, about {core_h:.1f} core-hours of "
        f"training ({core_h / a.workers:.1f} h on {a.workers} cores); cache {cache}",
        flush=True,
    )
    if a.park:
        return park_now(cache, store, cells)
    if a.estimate:
        for arm, setting, seed, n, h in rows:
            print(
                f"  {arm:12s} {json.dumps(setting):16s} seed {seed}  {n / 1e3:8.0f} k  {h:5.2f} h"
            )
        return 0
    t0 = time.perf_counter()
    progress = not a.no_progress
    # torch._dynamo (the trainer's optimizer loads it) loads triton's LLVM, which segfaults if
    # MuJoCo's EGL context (Mesa, its own LLVM) came first: import it before recording.
    import torch._dynamo  # noqa: F401

    chosen = [c for c in cells if not a.only or selected(c, a.only)]
    if not chosen:
        print(
            f"robottt.study: error: --only selects none of the {len(cells)} cells", file=sys.stderr
        )
        return 2
    runs = _ordered([c.run for c in chosen])
    try:
        cache.mkdir(parents=True, exist_ok=True)
        if n := hydrate(store, cache):
            print(f"== {n} stored or parked runs and evaluations copied from {store}", flush=True)
        if not a.no_train:
            print("== record", flush=True)
            recorded = [r.data for r in runs if isinstance(r.data, DataSpec)]
            record_data(cache, list({d.key(): d for d in recorded}.values()), a.workers, progress)
            print("== train", flush=True)
            train_runs(cache, runs, a.workers, progress, store)
        sync_store(cache, store, runs)
        print(f"== evaluate ({split} seeds from {seed0})", flush=True)
        results = evaluate_cells(cache, cells, a.workers, progress, store)
    except (ValueError, RuntimeError) as e:
        print(f"robottt.study: error: {e}", file=sys.stderr)
        return 2
    records = []
    for c in cells:
        if c.key() in results:
            records.append(
                record_of(c, results[c.key()], study.module.cell_fields, _train_info(cache, c.run))
            )
    paths = write_report(
        out,
        a.name,
        a.size,
        split,
        records,
        study.x,
        study.question,
        study.extra_plots,
        missing=len(cells) - len(records),
        provenance={"source": source_hash(), "commit": git_commit(), "cache": str(cache)},
        extra_markdown=getattr(study.module, "extra_markdown", None),
    )
    print((out / "results.md").read_text())
    print(
        f"{len(records)}/{len(cells)} cells in {time.perf_counter() - t0:.0f} s; "
        + ", ".join(str(p) for p in paths.values())
    )
    return 0


def park_now(cache: Path, store, cells) -> int:
    """``--park``: the runs in training into the store, from any shell; the exit status."""
    if store is None:
        print("robottt.study: error: --park needs the store (not --no-store)", file=sys.stderr)
        return 2
    parked = park(cache, store, _ordered([c.run for c in cells]))
    for name, step in parked:
        print(f"parked {name} at step {step} in {park_dir(store, name)}")
    if not parked:
        print("nothing to park: no unfinished run with a checkpoint newer than its parked one")
    return 0


def _train_info(cache: Path, run) -> dict:
    d = run_dir(cache, run)
    if not run_done(cache, run):
        return {}
    from robottt.train.metrics import read_jsonl

    summary = json.loads((d / "summary.json").read_text())
    meta = json.loads((d / "run.json").read_text()) if (d / "run.json").exists() else {}
    metrics = read_jsonl(d / "metrics.jsonl") if (d / "metrics.jsonl").exists() else []
    return {
        "steps": summary.get("step"),
        "seconds": summary.get("seconds"),
        "final_loss": summary.get("final_loss"),
        # the steps that carried a loss, over all optimizer steps (padding and context excluded)
        "supervised_steps": sum(int(m.get("n_supervised", 0)) for m in metrics),
        "parent_setting": None if run.parent is None else run.parent.setting,
        "commit": meta.get("commit"),
        "dir": d.name,
    }


if __name__ == "__main__":
    sys.exit(main())
