"""``python -m robottt.study.memory_span [--out studies/memory-horizon] [--delays ...]``

A diagnostic of ``memory-horizon``'s trained runs: for each run of ``--arms`` in the
study's store, the memory probe (:func:`robottt.rollout.probe.memory_probe`: the expert's
episode up to the go step, then which cue the chunk planned there points at) at each
wait of ``--delays``, longer and shorter than the one it was trained at. Closed-loop
success mixes memory with reaching; this asks only whether the cue is still known after
D steps, and so tells a memory that fades with the wait from a run that never learned the
cue. Probe episodes are drawn from ``--seed`` (300 000 on: neither the evaluation nor the
validation seeds), so nothing here is tuned on the held-out episodes.

Writes ``span.json`` (one record per run and wait, with the confusion matrix), ``span.md``
and ``span.png`` into ``--out``; each probe is cached in ``<out>/cache/span/``, so an
interrupted run continues where it stopped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

from robottt.study.memory_horizon import STATION

DELAYS = (8, 32, 64, 128, 192, 256, 384)
ARMS = ("ttt_mlp", "gdn", "ttt_linear")
SEED = 300_000


def store_runs(store: Path, arms) -> list:
    """``[(arm, trained delay, train seed, model path)]`` of the one-segment runs in
    ``store`` (the ``_seg64`` diagnostics train in short segments and are left out)."""
    out = []
    for d in sorted(store.glob("run-*")):
        meta, model = d / "run.json", d / "model.safetensors"
        if not (meta.is_file() and model.is_file()):
            continue
        r = json.loads(meta.read_text())
        args = r.get("train_args", {})
        if r.get("arm") not in arms or args.get("segment") != args.get("context"):
            continue
        out.append((r["arm"], int(r["setting"]["delay"]), int(r["train_seed"]), model))
    return sorted(out, key=lambda x: (arms.index(x[0]), x[1], x[2]))


def probe_cached(cache: Path, model: Path, delay: int, reps: int, seed: int) -> dict:
    """The memory probe of ``model`` at wait ``delay``, from ``cache`` when it is there."""
    from robottt.rollout.probe import memory_probe

    digest = hashlib.sha256(model.read_bytes()).hexdigest()[:16]
    path = cache / f"probe-{digest}-d{delay}-go-r{reps}-s{seed}.json"
    if path.is_file():
        return json.loads(path.read_text())
    # At the go step: the lamp says "now" whatever the wait, so a run trained at another
    # delay is not probed before it expects to act (at the last wait step it would be).
    go = STATION["cue_steps"] + int(delay)
    r = memory_probe(
        model, {**STATION, "delay_steps": int(delay)}, t=go, reps=reps, engine="rust", seed=seed
    )
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(r))
    tmp.replace(path)
    return r


def plot(records: list, path: Path) -> Path:
    """Probe accuracy against the wait, one line per run, one panel per arm."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    arms = list(dict.fromkeys(r["arm"] for r in records))
    fig = Figure(figsize=(4.2 * len(arms), 3.4))
    FigureCanvasAgg(fig)
    for i, arm in enumerate(arms):
        ax = fig.add_subplot(1, len(arms), i + 1)
        runs = sorted({(r["trained_delay"], r["train_seed"]) for r in records if r["arm"] == arm})
        for td, s in runs:
            rs = sorted(
                (
                    r
                    for r in records
                    if (r["arm"], r["trained_delay"], r["train_seed"]) == (arm, td, s)
                ),
                key=lambda r: r["delay"],
            )
            line = ax.plot(
                [r["delay"] for r in rs],
                [100 * r["accuracy"] for r in rs],
                marker="o",
                label=f"trained at D = {td}, seed {s}",
            )
            ax.axvline(td, color=line[0].get_color(), lw=0.6, ls=":")
        ax.axhline(25, color="grey", lw=0.8, ls="--", label="chance")
        ax.set_xscale("log", base=2)
        waits = sorted({r["delay"] for r in records})
        ax.set_xticks(waits, [str(w) for w in waits])
        ax.minorticks_off()
        ax.set_ylim(0, 105)
        ax.set_xlabel("wait D at the probe (steps)")
        ax.set_ylabel("cue recalled at the go lamp (%)")
        ax.set_title(arm)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def markdown(records: list, delays) -> str:
    head = "| arm | trained at D | seed | " + " | ".join(f"D = {d}" for d in delays) + " |"
    lines = [head, "|" + "---|" * (len(delays) + 3)]
    by_run: dict = {}
    for r in records:
        by_run.setdefault((r["arm"], r["trained_delay"], r["train_seed"]), {})[r["delay"]] = r
    for (arm, td, s), row in by_run.items():
        cells = [f"{row[d]['hits']}/{row[d]['n']}" if d in row else "—" for d in delays]
        lines.append(f"| `{arm}` | {td} | {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m robottt.study.memory_span", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--out", default="studies/memory-horizon", help="the study's directory")
    ap.add_argument("--store", help="its store (default <out>/store)")
    ap.add_argument("--arms", nargs="+", default=list(ARMS))
    ap.add_argument("--delays", type=int, nargs="+", default=list(DELAYS))
    ap.add_argument("--trained", type=int, nargs="+", help="only the runs trained at these delays")
    ap.add_argument("--reps", type=int, default=5, help="probe episodes per cue and wait")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = Path(a.out)
    store = Path(a.store) if a.store else out / "store"
    runs = store_runs(store, tuple(a.arms))
    if a.trained:
        runs = [r for r in runs if r[1] in a.trained]
    if not runs:
        print(f"robottt.study.memory_span: error: no run of {a.arms} in {store}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    jobs = [(run, d) for run in runs for d in a.delays]
    records = []
    for (arm, td, s, model), d in tqdm(jobs, desc="memory span", disable=a.no_progress):
        r = probe_cached(out / "cache" / "span", model, d, a.reps, a.seed)
        records.append(
            {
                "arm": arm,
                "trained_delay": td,
                "train_seed": s,
                "delay": d,
                "hits": r["hits"],
                "n": r["n"],
                "accuracy": r["accuracy"],
                "chance": r["chance"],
                "confusion": r["confusion"],
                "probe_seed": a.seed,
                "model": os.path.relpath(model, out),  # relative to the study directory
            }
        )
        if a.no_progress:
            print(f"{arm} trained at {td} seed {s}, wait {d}: {r['hits']}/{r['n']}", flush=True)
    (out / "span.json").write_text(json.dumps(records, indent=1) + "\n")
    md = (
        "# memory-horizon: memory span of the trained runs\n\n"
        "Memory probe (`python -m robottt.study.memory_span`): cue recalled at the go lamp "
        f"(hits/probes; chance 25%), probe seeds from {a.seed}.\n\n" + markdown(records, a.delays)
    )
    (out / "span.md").write_text(md + "\n")
    plot(records, out / "span.png")
    print(f"wrote {out / 'span.json'}, {out / 'span.md'}, {out / 'span.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
