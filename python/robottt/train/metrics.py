"""Metrics to ``metrics.jsonl`` (one JSON object per optimizer step), ``metrics.csv`` and a
loss plot."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Dict, List, Optional, Union

#: Columns of metrics.csv, in order (every JSONL record has these keys).
COLUMNS = ("step", "loss", "lr", "grad_norm", "n_supervised", "steps_per_s", "elapsed_s")


class MetricsLog:
    """Appends records to ``<out>/metrics.jsonl`` and ``<out>/metrics.csv``.

    ``resume_step``: on a resumed run, records after that step (written by the interrupted
    run after its last checkpoint) are dropped first, so the files hold one record per step.
    """

    def __init__(self, out_dir: Union[str, Path], resume_step: Optional[int] = None):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.jsonl = self.out / "metrics.jsonl"
        self.csv = self.out / "metrics.csv"
        kept = (
            [r for r in read_jsonl(self.jsonl) if r["step"] <= resume_step]
            if resume_step is not None
            else []
        )
        with open(self.jsonl, "w") as f:
            for r in kept:
                f.write(json.dumps(r) + "\n")
        with open(self.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            for r in kept:
                w.writerow([r.get(c) for c in COLUMNS])

    def write(self, record: Dict) -> None:
        missing = [c for c in COLUMNS if c not in record]
        if missing:
            raise ValueError(f"metrics record lacks {missing}")
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(record) + "\n")
        with open(self.csv, "a", newline="") as f:
            csv.writer(f).writerow([record[c] for c in COLUMNS])


def read_jsonl(path: Union[str, Path]) -> List[Dict]:
    """Records of a metrics.jsonl (empty if the file does not exist)."""
    path = Path(path)
    if not path.exists():
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_loss(
    records: List[Dict], path: Union[str, Path], title: str = "", val: Optional[List[Dict]] = None
) -> None:
    """Loss (log scale) and learning rate against step, as a PNG (matplotlib Agg, no pyplot);
    with ``val`` records (robottt.train.validate), the held-out loss beside the training
    loss and, below, the open-loop action error."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 6.5 if val else 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(2 if val else 1, 1, 1)
    steps = [r["step"] for r in records]
    losses = [r["loss"] for r in records]
    ax.plot(steps, losses, lw=1, color="tab:blue", label="train loss")
    if len(losses) >= 10:
        k = max(1, len(losses) // 20)
        smooth = [
            sum(losses[max(0, i - k + 1) : i + 1]) / len(losses[max(0, i - k + 1) : i + 1])
            for i in range(len(losses))
        ]
        ax.plot(steps, smooth, lw=2, color="tab:orange", label=f"mean of {k}")
    if val:
        vs = [r["step"] for r in val]
        ax.plot(vs, [r["val_loss"] for r in val], "o-", color="tab:red", label="held-out loss")
        bx = fig.add_subplot(2, 1, 2, sharex=ax)
        bx.plot(vs, [r["val_action_err"] for r in val], "o-", color="tab:green")
        bx.set_xlabel("optimizer step")
        bx.set_ylabel("open-loop |chunk − recorded|")
        bx.grid(True, alpha=0.3)
    if losses and min(losses) > 0:
        ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("flow-matching loss")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    ax2 = ax.twinx()
    ax2.plot(steps, [r["lr"] for r in records], lw=1, color="gray", alpha=0.6)
    ax2.set_ylabel("learning rate", color="gray")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(str(path))
