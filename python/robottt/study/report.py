"""A study's report: ``results.json`` (one record per cell), ``results.md`` (the table) and
PNG plots (docs/studies.md, "Outputs")."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

from robottt.study.plan import Cell, wilson

RESULTS_FORMAT = "robottt.study/1"


def _percent(p: float) -> str:
    """A chance level as a percentage, with the digits a small one needs (0.1%, not 0%)."""
    x = 100 * p
    return f"{x:.0f}%" if x >= 1 or x == 0 else f"{x:.2g}%"


def record_of(
    cell: Cell, res: dict, fields: Optional[Callable] = None, train: Optional[dict] = None
) -> dict:
    """One ``results.json`` record: the issue's fields, then the study's own."""
    n = int(res["episodes"])
    k = sum(1 for r in res["per_episode"] if r["success"])
    lo, hi = wilson(k, n)
    rec = {
        "study": cell.study,
        "arm": cell.arm_name,
        "mixer": cell.run.mixer,
        "setting": dict(cell.run.setting),
        "train_seed": cell.run.train_seed,
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": [lo, hi],
        "chance": cell.chance,
        "stages_mean": float(res.get("stages_mean", 0.0)),
        # [first, last] of a contiguous range, or every seed of an explicit list
        "eval_seeds": list(cell.seeds) if cell.seeds else [cell.seed, cell.seed + n - 1],
        "engine": res.get("engine"),
        **cell.fields,
    }
    if fields is not None:
        rec.update(fields(cell, res))
    if train is not None:
        rec["train"] = train
    return rec


def _fmt(rec: dict) -> str:
    lo, hi = rec["ci95"]
    return (
        f"{100 * rec['success_rate']:.0f}% ({rec['successes']}/{rec['episodes']}; "
        f"{100 * lo:.0f}–{100 * hi:.0f})"
    )


def x_of(rec: dict, x: str):
    """The value of the study's x for one record: a field of the cell, else of the setting."""
    return rec[x] if x in rec else rec["setting"][x]


def grid(records: Sequence[dict], x: str, fmt: Callable[[dict], str]) -> List[str]:
    """A markdown table's lines: rows arm (and train seed), columns the setting ``x``, each
    cell ``fmt(record)`` ("—" where a cell has no record)."""
    xs = sorted({x_of(r, x) for r in records})
    rows: Dict[tuple, Dict] = {}
    for r in records:
        rows.setdefault((r["arm"], r["train_seed"]), {})[x_of(r, x)] = r
    head = "| arm | seed | " + " | ".join(f"{x} = {v}" for v in xs) + " |"
    lines = [head, "|" + "---|" * (len(xs) + 2)]
    for (arm, seed), by_x in rows.items():
        cells = [fmt(by_x[v]) if v in by_x else "—" for v in xs]
        lines.append(f"| `{arm}` | {seed} | " + " | ".join(cells) + " |")
    return lines


def markdown_table(records: Sequence[dict], x: str) -> str:
    """Rows: arm (and train seed), columns: the setting ``x``; each cell success (k/n; CI)."""
    lines = grid(records, x, _fmt)
    chance = sorted({r["chance"] for r in records})
    lines.append("")
    lines.append(
        "Success rate (successes/episodes; 95% Wilson interval); chance "
        + ", ".join(_percent(c) for c in chance)
        + "."
    )
    return "\n".join(lines)


def plot(
    records: Sequence[dict], x: str, path: Path, title: str, extra: Sequence[str] = ()
) -> Path:
    """Success against the setting ``x`` per arm (seed-0 runs joined, other seeds as dots),
    Wilson intervals as bars, chance dashed; one more panel per field in ``extra``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = ["success_rate", *extra]
    fig = Figure(figsize=(5.2 * len(panels), 4.0))
    FigureCanvasAgg(fig)
    arms = list(dict.fromkeys(r["arm"] for r in records))
    xs = sorted({x_of(r, x) for r in records})
    for i, field in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for j, arm in enumerate(arms):
            mine = [r for r in records if r["arm"] == arm]
            seeds = sorted({r["train_seed"] for r in mine})
            main = sorted(
                (r for r in mine if r["train_seed"] == seeds[0]), key=lambda r: x_of(r, x)
            )
            pos = [xs.index(x_of(r, x)) + 0.04 * (j - len(arms) / 2) for r in main]
            ys = [r[field] for r in main]
            # a rate's Wilson interval: ci95 for success, <field>_ci95 for the study's own
            ci = "ci95" if field == "success_rate" else f"{field}_ci95"
            if all(ci in r for r in main):
                err = [
                    [r[field] - r[ci][0] for r in main],
                    [r[ci][1] - r[field] for r in main],
                ]
                line = ax.errorbar(pos, ys, yerr=err, marker="o", capsize=3, label=arm)
            else:
                line = ax.errorbar(pos, ys, marker="o", label=arm)
            color = line[0].get_color()
            for r in mine:
                if r["train_seed"] != seeds[0]:
                    ax.plot(
                        xs.index(x_of(r, x)) + 0.04 * (j - len(arms) / 2),
                        r[field],
                        "x",
                        color=color,
                    )
        if field == "success_rate":
            for c in sorted({r["chance"] for r in records}):
                ax.axhline(c, ls="--", color="gray", lw=1)
        ax.set_xticks(range(len(xs)), [str(v) for v in xs])
        ax.set_xlim(-0.5, len(xs) - 0.5)  # the arms' offsets stay small beside one setting
        ax.set_xlabel(x)
        ax.set_ylabel(field.replace("_", " "))
        if all(r.get(field) is None or 0 <= r[field] <= 1 for r in records):
            ax.set_ylim(-0.03, 1.03)  # a rate; other panels (stage counts) scale themselves
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def write_report(
    out: Path,
    study: str,
    size: str,
    split: str,
    records: List[dict],
    x: str,
    question: str,
    extra_plots: Sequence[str] = (),
    missing: int = 0,
    provenance: Optional[dict] = None,
    extra_markdown: Optional[Callable] = None,
) -> dict:
    """``results.json``, ``results.md`` and ``success.png`` in ``out``; returns the paths."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "format": RESULTS_FORMAT,
        "study": study,
        "size": size,
        "split": split,
        "records": records,
        "cells_missing": missing,
        "provenance": provenance or {},
    }
    (out / "results.json").write_text(json.dumps(doc, indent=2) + "\n")
    table = markdown_table(records, x) if records else "(no cell evaluated yet)"
    if records and extra_markdown is not None:
        table += "\n\n" + extra_markdown(records)
    note = f"\n\n{missing} cells not trained or evaluated yet.\n" if missing else "\n"
    (out / "results.md").write_text(
        f"# {study} ({size}, {split} seeds)\n\n{question}\n\n{table}{note}"
    )
    paths = {"json": out / "results.json", "md": out / "results.md"}
    if records:
        paths["png"] = plot(records, x, out / "success.png", f"{study} ({size})", extra_plots)
    return paths
