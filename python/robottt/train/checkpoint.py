"""The training checkpoint ``ckpt.pt`` (docs/checkpoint.md, "Training checkpoint").

A ``torch.save`` of plain dicts, lists, numbers, strings and tensors only, so that it loads
with ``torch.load(weights_only=True)`` (no arbitrary pickle). It holds everything needed
to continue the run bit for bit: model, optimizer, step, config, normalization, the
recipe's arguments and every RNG the loop draws from.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Union

import torch

#: Identifies the file kind; bump CKPT_VERSION when the layout changes.
CKPT_FORMAT = "robottt.train.ckpt"
CKPT_VERSION = 1

_REQUIRED = (
    "model",
    "optimizer",
    "step",
    "config",
    "normalization",
    "camera_names",
    "train_args",
    "rng",
)


def save_checkpoint(path: Union[str, Path], payload: Dict[str, Any]) -> None:
    """Write atomically (temp file + rename): a crash mid-write keeps the previous checkpoint."""
    missing = [k for k in _REQUIRED if k not in payload]
    if missing:
        raise ValueError(f"checkpoint payload lacks {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": CKPT_FORMAT, "version": CKPT_VERSION, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(
    path: Union[str, Path], map_location: Union[str, torch.device] = "cpu"
) -> Dict[str, Any]:
    """Load with ``weights_only=True`` and check the format and required keys."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise ValueError(f"checkpoint {str(path)!r} could not be loaded (weights_only): {e}") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(
            f"{str(path)!r} is not a RoboTTT training checkpoint (format {CKPT_FORMAT!r})"
        )
    if ckpt.get("version") != CKPT_VERSION:
        raise ValueError(
            f"checkpoint {str(path)!r} has layout version {ckpt.get('version')!r}; "
            f"this trainer reads {CKPT_VERSION}"
        )
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint {str(path)!r} lacks {missing}")
    return ckpt
