"""Where a checkpoint's loss lies along a study run's windows: the flow-matching loss at
each step, forward only, on the batches the run's first optimizer steps drew.

    python -m robottt.study.step_loss RUN [--init CKPT] [--batches N] [--edges 5,37,...]
        [--plot PATH] [--json PATH]

``RUN`` is a run directory of a study's cache or store (its ``run.json`` names the data and
the recipe; the data set must be in the cache; paths it recorded on the machine that
trained the run are looked up again by name beside ``RUN`` and in its study's cache, for a
study cloned or moved elsewhere). The checkpoint scored is ``--init`` (default: the run's
own ``init``, its parent, so the figures are what the run's first step saw; a run with no
parent needs ``--init``). The batches are drawn as the run drew them (its seed,
its sampler, its τ and noise): the first batch's mean is the first logged loss (within a
fraction of a percent; tests/python/test_study.py). The steps are cut at ``--edges``
(default, for a memory-horizon run: the cue, the part of the wait its parent's delay
covered, the rest of the wait, the act phase).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np


def relocated(recorded: str, run_dir: Path) -> Path:
    """``recorded`` (a data set, or a file of a run, as ``run.json`` names them) if it exists;
    else the same ``data-*`` or ``run-*`` entry beside ``run_dir`` or in its study's cache."""
    path = Path(recorded)
    if path.exists():
        return path
    parts = path.parts
    at = max((i for i, q in enumerate(parts) if q.startswith(("data-", "run-"))), default=None)
    if at is not None:
        for base in (run_dir.parent, run_dir.parent.parent / "cache"):
            if (base / Path(*parts[at:])).exists() or (base / parts[at]).is_dir():
                return base / Path(*parts[at:])
    raise ValueError(f"{run_dir}/run.json names {recorded}, which is not here nor beside the run")


def _recorded_init(run_dir: Path, init: Optional[str]) -> Optional[Path]:
    """The checkpoint to score: ``init``, or the run's own parent found again here."""
    if init is not None:
        return Path(init)
    rec = json.loads((run_dir / "run.json").read_text())["train_args"].get("init")
    return None if rec is None else relocated(rec, run_dir)


def per_step_loss(run_dir: Path, init: Optional[str] = None, batches: int = 1) -> tuple:
    """``(loss, n)``, each ``[batches, T]``: the mean loss at each step of ``init`` (default:
    the run's ``init``) on ``run_dir``'s first ``batches`` training batches, and how many
    windows it supervises there (0: the loss is NaN)."""
    import torch

    from robottt.data.windows import WindowSampler, build_samples
    from robottt.export import load_safetensors
    from robottt.model import tokenize
    from robottt.train import loop
    from robottt.train.tbptt import time_slice
    from robottt.train.validate import split_episodes

    meta = json.loads((run_dir / "run.json").read_text())
    targs = dict(meta["train_args"])
    ckpt = _recorded_init(run_dir, init)
    if ckpt is None:
        raise ValueError(f"{run_dir} has no parent: name the checkpoint to score with --init")
    targs["data"] = str(relocated(targs["data"], run_dir))
    if not ckpt.exists() and (ckpt.parent / "model.safetensors").exists():
        ckpt = ckpt.parent / "model.safetensors"  # a parent's ckpt.pt is not stored; its export is
    targs["init"] = str(ckpt)
    cfg = loop.TrainConfig(out=tempfile.mkdtemp(), threads=1, progress=False, **targs)
    policy = load_safetensors(ckpt).eval()
    pc = policy.cfg
    episodes = loop.load_episodes(cfg, pc.image_size, pc.n_cams, pc.state_dim, pc.action_dim)
    train_eps, _ = split_episodes(episodes, cfg.val_episodes)
    sampler = WindowSampler(build_samples(train_eps, cfg.samples), cfg.context, pc.horizon)
    # the generators of robottt.train.loop._start_run: the run's own first batches
    data_rng = np.random.default_rng(cfg.seed)
    forcing_gen = torch.Generator().manual_seed(cfg.seed + 1)
    out, counts = [], []
    for _ in range(batches):
        batch = loop.draw_batch(
            sampler, cfg.batch_size, pc, data_rng, forcing_gen, tokenize, shared_tau=cfg.shared_tau
        )
        T = batch["state"].shape[1]
        state = policy.initial_state(batch["state"].shape[0])
        row, n = np.full(T, np.nan), np.zeros(T)
        with torch.no_grad():
            for t in range(T):  # one step per segment: the forward of a whole window, step by step
                loss, info, state = policy(
                    time_slice(batch, t, t + 1), state, shared_tau=cfg.shared_tau
                )
                n[t] = int(info["n_supervised"])
                if n[t]:
                    row[t] = float(loss)
        out.append(row)
        counts.append(n)
    return np.stack(out), np.stack(counts)


def default_edges(run_dir: Path, init: Optional[str], T: int) -> List[int]:
    """A memory-horizon run's phases: the cue, the wait its parent's delay covered, the rest
    of the wait, the act phase; otherwise quarters."""
    from robottt.study.memory_horizon import STATION

    meta = json.loads((run_dir / "run.json").read_text())
    delay = meta.get("setting", {}).get("delay")
    if delay is None:
        return sorted({T * k // 4 for k in range(1, 4)})
    cue = STATION["cue_steps"]
    edges = [cue, cue + int(delay)]
    scored = _recorded_init(run_dir, init)
    parent = (scored.parent if scored is not None else run_dir / "none") / "run.json"
    if parent.is_file():
        parent_delay = json.loads(parent.read_text()).get("setting", {}).get("delay")
        if parent_delay is not None and parent_delay < delay:
            edges.append(cue + int(parent_delay))
    return sorted(e for e in set(edges) if 0 < e < T)


def _mean(losses: np.ndarray, n: np.ndarray) -> float:
    """The loss over supervised steps, as the trainer weighs it (Σ loss·n / Σ n)."""
    total = n.sum()
    return float(np.nansum(losses * n) / total) if total else float("nan")


def summarize(losses: np.ndarray, n: np.ndarray, edges: Sequence[int]) -> List[dict]:
    """The loss over each range of steps between ``edges`` (and the whole window)."""
    T = losses.shape[1]
    cuts = [0, *[e for e in edges if 0 < e < T], T]
    rows = [{"steps": [0, T], "loss": _mean(losses, n)}]
    for a, b in zip(cuts[:-1], cuts[1:]):
        rows.append({"steps": [a, b], "loss": _mean(losses[:, a:b], n[:, a:b])})
    return rows


def plot(losses: np.ndarray, n: np.ndarray, edges: Sequence[int], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.2))
    w = n.sum(axis=0)
    curve = np.where(w > 0, np.nansum(losses * n, axis=0) / np.maximum(w, 1), np.nan)
    ax.plot(curve, lw=1.2)
    for e in edges:
        ax.axvline(e, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("step of the window")
    ax.set_ylabel("flow-matching loss")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _title(run_dir: Path, init: Optional[str]) -> str:
    def name(d: Path) -> str:
        meta = json.loads((d / "run.json").read_text()) if (d / "run.json").is_file() else None
        return f"{meta['arm']} {json.dumps(meta['setting'])}" if meta else str(d)

    scored = _recorded_init(run_dir, init)
    what = name(scored.parent) if scored is not None else "?"
    return f"{what} on the first batch of {name(run_dir)} ({run_dir.name})"


def main(argv: Optional[list] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m robottt.study.step_loss", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("run", help="a study run directory (cache or store)")
    p.add_argument("--init", default=None, help="checkpoint to score (default: the run's init)")
    p.add_argument("--batches", type=int, default=1, help="the run's first N batches")
    p.add_argument("--edges", default=None, help="comma-separated step indices to cut at")
    p.add_argument("--plot", default=None, help="write the per-step curve here (PNG)")
    p.add_argument("--json", default=None, help="write the figures here")
    a = p.parse_args(argv)
    run_dir = Path(a.run)
    if not (run_dir / "run.json").is_file():
        print(f"step_loss: {run_dir} is not a study run (no run.json)", file=sys.stderr)
        return 2
    if a.batches < 1:
        print("step_loss: --batches must be >= 1", file=sys.stderr)
        return 2
    try:
        losses, counts = per_step_loss(run_dir, a.init, a.batches)
        edges = (
            [int(x) for x in a.edges.split(",")]
            if a.edges
            else default_edges(run_dir, a.init, losses.shape[1])
        )
    except (ValueError, FileNotFoundError) as e:
        print(f"step_loss: {e}", file=sys.stderr)
        return 2
    rows = summarize(losses, counts, edges)
    for r in rows:
        print(f"steps [{r['steps'][0]:>4}, {r['steps'][1]:>4}): loss {r['loss']:.4f}")
    if a.plot:
        plot(losses, counts, edges, Path(a.plot), _title(run_dir, a.init))
    if a.json:
        Path(a.json).write_text(
            json.dumps(
                {
                    "run": run_dir.name,
                    "scored": _title(run_dir, a.init),
                    "edges": edges,
                    "ranges": rows,
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
