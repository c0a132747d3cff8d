"""Export a training checkpoint to the engine's ``model.safetensors`` (docs/design.md §5,
docs/checkpoint.md).

    python -m robottt.export runs/NAME/ckpt.pt runs/NAME/model.safetensors

The file holds every tensor of the policy's ``state_dict`` under its own name, in float32,
and ``__metadata__`` (all values strings, as safetensors requires):

- ``robottt.format_version``: ``"1"``;
- ``robottt.config``: JSON of the full PolicyConfig;
- ``robottt.normalization``: JSON ``{"state": {"mean", "std"}, "action": {"mean", "std"}}``;
- ``robottt.camera_names``: JSON list of camera names, in image order;
- ``robottt.instruction``: optional, the instruction the policy was trained with.

:func:`load_safetensors` is the Python side of the engine's checks: format version,
config, every tensor name, dtype and shape against a freshly built model (all mismatches
reported in one ``ValueError``), and no NaN/Inf.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Union

#: The format this code writes and reads.
FORMAT_VERSION = 1

KEY_VERSION = "robottt.format_version"
KEY_CONFIG = "robottt.config"
KEY_NORMALIZATION = "robottt.normalization"
KEY_CAMERAS = "robottt.camera_names"
KEY_INSTRUCTION = "robottt.instruction"


def build_metadata(
    config,
    normalization: Optional[dict],
    camera_names: List[str],
    instruction: Optional[str] = None,
) -> Dict[str, str]:
    """The ``__metadata__`` dict for a policy config (a PolicyConfig) and its data facts."""
    from robottt.data.windows import validate_normalization

    if normalization is None:
        raise ValueError("export needs the normalization statistics (the checkpoint has none)")
    validate_normalization(normalization, config.state_dim, config.action_dim)
    if not isinstance(camera_names, (list, tuple)) or not all(
        isinstance(c, str) for c in camera_names
    ):
        raise ValueError(f"camera_names must be a list of strings, got {camera_names!r}")
    if len(camera_names) != config.n_cams:
        raise ValueError(
            f"{len(camera_names)} camera names for a config with n_cams = {config.n_cams}"
        )
    meta = {
        KEY_VERSION: str(FORMAT_VERSION),
        KEY_CONFIG: config.to_json(),
        KEY_NORMALIZATION: json.dumps(normalization),
        KEY_CAMERAS: json.dumps(list(camera_names)),
    }
    if instruction:
        meta[KEY_INSTRUCTION] = instruction
    return meta


def save_policy(
    policy, path: Union[str, Path], camera_names: List[str], instruction: Optional[str] = None
) -> None:
    """Write a RoboTTTPolicy (its ``state_dict``, config and normalization) as safetensors."""
    import torch
    from safetensors.torch import save_file

    tensors = {}
    for name, t in policy.state_dict().items():
        t = t.detach().to("cpu", torch.float32).contiguous().clone()
        if not torch.isfinite(t).all():
            raise ValueError(f"tensor {name!r} has NaN/Inf; refusing to export")
        tensors[name] = t
    meta = build_metadata(policy.cfg, policy.normalization, camera_names, instruction)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=meta)


def export_checkpoint(ckpt_path: Union[str, Path], out_path: Union[str, Path]) -> None:
    """``ckpt.pt`` (robottt.train.checkpoint) → ``model.safetensors``, then reload to check it."""
    from robottt.model import PolicyConfig, RoboTTTPolicy
    from robottt.train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(ckpt_path)
    config = PolicyConfig.from_dict(ckpt["config"])
    policy = RoboTTTPolicy(config, normalization=ckpt["normalization"])
    policy.load_state_dict(ckpt["model"])
    save_policy(policy, out_path, ckpt["camera_names"], ckpt.get("instruction"))
    load_safetensors(out_path)


def read_metadata(path: Union[str, Path]) -> Dict[str, str]:
    """The ``__metadata__`` of a safetensors file (without loading its tensors)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def load_safetensors(path: Union[str, Path], device: str = "cpu"):
    """Load and validate a ``model.safetensors`` into a fresh RoboTTTPolicy (eval mode).

    Raises ValueError on an unknown format version or bad metadata (before building the
    model), and otherwise on every missing, unexpected, wrongly typed or shaped tensor and
    every tensor with NaN/Inf, all listed in one message.
    """
    from safetensors import SafetensorError, safe_open

    from robottt.model import RoboTTTPolicy

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{str(path)!r} does not exist")
    try:
        handle = safe_open(str(path), framework="pt", device="cpu")
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{str(path)!r} is not a readable safetensors file: {e}") from e
    with handle as f:
        meta = dict(f.metadata() or {})
        version = meta.get(KEY_VERSION)
        if version is None:
            raise ValueError(
                f"{str(path)!r}: metadata lacks {KEY_VERSION!r}; not a RoboTTT checkpoint"
            )
        if version != str(FORMAT_VERSION):
            raise ValueError(
                f"{str(path)!r}: unknown {KEY_VERSION} {version!r}; "
                f"this version of robottt reads {FORMAT_VERSION}"
            )
        problems = []
        config, normalization = _read_config_metadata(meta, problems)
        if problems:
            raise ValueError(f"{str(path)!r}: invalid metadata: " + "; ".join(problems))

        policy = RoboTTTPolicy(config, normalization=normalization)
        expected = policy.state_dict()
        present = set(f.keys())
        missing = sorted(set(expected) - present)
        unexpected = sorted(present - set(expected))
        loaded = _read_tensors(f, expected, sorted(present & set(expected)), problems)
    if missing:
        problems.append(f"missing tensors: {missing}")
    if unexpected:
        problems.append(f"unexpected tensors: {unexpected}")
    if problems:
        raise ValueError(
            f"{str(path)!r} does not match its config ({config.name}, mixer {config.mixer}); "
            f"{len(problems)} problem(s): " + "; ".join(problems)
        )
    policy.load_state_dict(loaded, strict=True)
    return policy.to(device).eval()


def _read_config_metadata(meta: dict, problems: list) -> tuple:
    """The config and normalization of a checkpoint's metadata, and its camera names
    checked; every problem appended to ``problems`` (docs/checkpoint.md)."""
    from robottt.data.windows import validate_normalization
    from robottt.model import PolicyConfig

    config = normalization = None
    try:
        config = PolicyConfig.from_json(meta[KEY_CONFIG])
    except KeyError:
        problems.append(f"metadata lacks {KEY_CONFIG!r}")
    except (ValueError, TypeError) as e:
        problems.append(f"{KEY_CONFIG} is invalid: {e}")
    try:
        normalization = json.loads(meta[KEY_NORMALIZATION])
        if config is not None:
            validate_normalization(normalization, config.state_dim, config.action_dim)
    except KeyError:
        problems.append(f"metadata lacks {KEY_NORMALIZATION!r}")
    except ValueError as e:
        problems.append(f"{KEY_NORMALIZATION} is invalid: {e}")
    try:
        cams = json.loads(meta[KEY_CAMERAS])
        if not isinstance(cams, list) or not all(isinstance(c, str) for c in cams):
            problems.append(f"{KEY_CAMERAS} must be a JSON list of strings")
        elif config is not None and len(cams) != config.n_cams:
            problems.append(
                f"{KEY_CAMERAS} names {len(cams)} cameras, config has n_cams = {config.n_cams}"
            )
    except KeyError:
        problems.append(f"metadata lacks {KEY_CAMERAS!r}")
    except ValueError as e:
        problems.append(f"{KEY_CAMERAS} is not JSON: {e}")
    return config, normalization


def _read_tensors(f, expected: dict, names: list, problems: list) -> dict:
    """The tensors ``names`` of an open safetensors file, each checked against the model's
    (dtype float32, shape, finite); every problem appended to ``problems``."""
    import torch

    loaded = {}
    for name in names:
        t = f.get_tensor(name)
        want = tuple(expected[name].shape)
        if t.dtype != torch.float32:
            problems.append(f"{name}: dtype {str(t.dtype).replace('torch.', '')}, expected float32")
        if tuple(t.shape) != want:
            problems.append(f"{name}: shape {list(t.shape)}, expected {list(want)}")
        elif t.is_floating_point() and not torch.isfinite(t).all():
            problems.append(f"{name}: has NaN/Inf")
        loaded[name] = t
    return loaded


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m robottt.export", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("ckpt", help="training checkpoint (ckpt.pt)")
    parser.add_argument("out", help="output .safetensors path")
    args = parser.parse_args(argv)
    try:
        export_checkpoint(args.ckpt, args.out)
    except ValueError as e:
        print(f"robottt.export: error: {e}", file=sys.stderr)
        return 2
    meta = read_metadata(args.out)
    cfg = json.loads(meta[KEY_CONFIG])
    print(f"wrote {args.out} (format {meta[KEY_VERSION]}, {cfg['name']} {cfg['mixer']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
