"""Feature statistics as LeRobot keeps them (``meta/stats.json``, the episodes' ``stats/*``).

Per feature: ``min max mean std`` over frames (axis 0), ``count``, and the quantiles
``q01 q10 q50 q90 q99``; camera features per channel as ``(3, 1, 1)`` in [0, 1] over a
sample of frames (LeRobot's sample size: ``max(min(100, n), min(n**0.75, 10000))``).
The dataset's statistics aggregate the episodes': count-weighted means, the pooled
variance, the extreme min and max, count-weighted quantiles (as LeRobot aggregates them).
"""

from __future__ import annotations

from typing import Dict, List

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


def _qkey(q: float) -> str:
    return f"q{int(round(q * 100)):02d}"


def _numeric(x: np.ndarray) -> Dict[str, np.ndarray]:
    x = np.asarray(x)
    x = x.reshape(len(x), -1)
    xf = x.astype(np.float64)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": xf.mean(axis=0),
        "std": xf.std(axis=0),
        "count": np.array([len(x)], np.int64),
    }
    qs = np.quantile(xf, QUANTILES, axis=0)
    for q, v in zip(QUANTILES, qs):
        out[_qkey(q)] = v
    return out


def _sample_count(n: int) -> int:
    return max(min(100, n), min(int(n**0.75), 10000))


def _image(frames: np.ndarray) -> Dict[str, np.ndarray]:
    """``frames [T, H, W, 3]`` uint8 → per-channel statistics shaped ``(3, 1, 1)`` in [0, 1]."""
    n = len(frames)
    idx = np.unique(np.round(np.linspace(0, n - 1, min(n, _sample_count(n)))).astype(int))
    x = frames[idx].astype(np.float64) / 255.0
    px = x.reshape(-1, 3)
    out = {
        "min": px.min(axis=0),
        "max": px.max(axis=0),
        "mean": px.mean(axis=0),
        "std": px.std(axis=0),
    }
    qs = np.quantile(px, QUANTILES, axis=0)
    for q, v in zip(QUANTILES, qs):
        out[_qkey(q)] = v
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(idx)], np.int64)
    return out


def feature_stats(columns: dict, features: dict, images: dict) -> Dict[str, Dict[str, np.ndarray]]:
    """One episode's statistics: ``columns`` name → ``[T, ...]``, ``images`` key → frames."""
    stats = {}
    for name, f in features.items():
        if f["dtype"] == "string":
            continue
        if f["dtype"] in ("video", "image"):
            stats[name] = _image(images[name])
        else:
            stats[name] = _numeric(columns[name])
    return stats


def aggregate_stats(per_episode: List[Dict[str, Dict[str, np.ndarray]]]) -> dict:
    """The dataset's statistics from its episodes' (LeRobot's aggregation)."""
    out = {}
    for name in per_episode[0]:
        eps = [s[name] for s in per_episode]
        counts = np.array([float(s["count"][0]) for s in eps])
        w = counts / counts.sum()
        shape = np.asarray(eps[0]["mean"]).shape
        wb = w.reshape((-1,) + (1,) * len(shape))
        means = np.stack([np.asarray(s["mean"], np.float64) for s in eps])
        mean = (wb * means).sum(axis=0)
        var = (
            wb
            * (np.stack([np.asarray(s["std"], np.float64) for s in eps]) ** 2 + (means - mean) ** 2)
        ).sum(axis=0)
        agg = {
            "min": np.min(np.stack([s["min"] for s in eps]), axis=0),
            "max": np.max(np.stack([s["max"] for s in eps]), axis=0),
            "mean": mean,
            "std": np.sqrt(var),
            "count": np.array([int(counts.sum())], np.int64),
        }
        for q in QUANTILES:
            k = _qkey(q)
            agg[k] = (wb * np.stack([np.asarray(s[k], np.float64) for s in eps])).sum(axis=0)
        out[name] = agg
    return out
