"""From a LeRobot dataset's features to the policy's state, cameras and actions.

A mapping names which features are the state and the action (optionally which of their
named entries, in which order), which video keys are the cameras, and, because a parquet
column does not say it, the units: joints in radians or degrees, and the raw gripper
values that mean closed and open. The policy's convention is radians and a gripper in
[0, 1], 0 closed (docs/lerobot.md, "The mapping"). Nothing is guessed: a missing unit is
an error that shows the values it would have had to guess from.

A mapping is a TOML (or JSON) file::

    state = "observation.state"        # or a list of features, concatenated
    action = "action"
    joint_units = "deg"                # "rad" or "deg"
    gripper = { closed = 0.0, open = 100.0 }   # raw values of the gripper entries
    gripper_names = ["left_gripper.pos", "right_gripper.pos"]   # default: names with "gripper"
    resize = "squash"                  # or "crop" (the centred square)
    [cameras]                          # policy camera name = the dataset's video key
    top = "observation.images.cam_high"

The datasets this project exports carry their own mapping (``meta/robottt.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from robottt.data.lerobot.layout import LeRobotFormatError
from robottt.data.lerobot.video import RESIZE_MODES

JOINT_UNITS = ("rad", "deg")
#: Joint readings beyond this many radians are not a robot arm's angles (wrong units?).
MAX_JOINT_RAD = 2 * np.pi + 0.5
#: How far outside [0, 1] a converted gripper value may be before the mapping is wrong.
GRIPPER_SLACK = 0.05

_KEYS = {
    "state",
    "action",
    "state_names",
    "action_names",
    "joint_units",
    "gripper",
    "gripper_names",
    "cameras",
    "resize",
    "instruction",
}


@dataclass
class Mapping:
    """Which features become the policy's inputs and targets, and in which units."""

    cameras: Dict[str, str]
    state: List[str] = field(default_factory=lambda: ["observation.state"])
    action: List[str] = field(default_factory=lambda: ["action"])
    state_names: Optional[List[str]] = None
    action_names: Optional[List[str]] = None
    joint_units: Optional[str] = None
    gripper: Optional[Dict[str, float]] = None
    gripper_names: Optional[List[str]] = None
    resize: str = "squash"
    #: None: each episode's task string; a string: this instruction for every episode.
    instruction: Optional[str] = None

    def __post_init__(self) -> None:
        self.state = [self.state] if isinstance(self.state, str) else list(self.state)
        self.action = [self.action] if isinstance(self.action, str) else list(self.action)
        problems = []
        if not isinstance(self.cameras, dict) or not self.cameras:
            problems.append("cameras must map at least one policy camera name to a video key")
        if self.joint_units is not None and self.joint_units not in JOINT_UNITS:
            problems.append(f"joint_units must be one of {JOINT_UNITS}, got {self.joint_units!r}")
        if self.gripper is not None:
            g = self.gripper
            if not isinstance(g, dict) or set(g) != {"closed", "open"}:
                problems.append(f"gripper must be {{closed = x, open = y}}, got {g!r}")
            elif float(g["closed"]) == float(g["open"]):
                problems.append(f"gripper closed and open are the same value {g['closed']}")
        if self.resize not in RESIZE_MODES:
            problems.append(f"resize must be one of {RESIZE_MODES}, got {self.resize!r}")
        if problems:
            raise ValueError("invalid LeRobot mapping: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, d: dict, where: str = "mapping") -> "Mapping":
        unknown = set(d) - _KEYS
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(_KEYS)})")
        if "cameras" not in d:
            raise ValueError(f"{where}: no [cameras] table (policy camera name = video key)")
        return cls(**d)

    @classmethod
    def load(cls, path: Union[str, Path]) -> "Mapping":
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"mapping file {p} does not exist")
        text = p.read_text()
        if p.suffix == ".json":
            d = json.loads(text)
        else:
            try:
                import tomllib
            except ImportError:  # Python < 3.11
                import tomli as tomllib
            try:
                d = tomllib.loads(text)
            except tomllib.TOMLDecodeError as e:
                raise ValueError(f"mapping file {p}: {e}") from e
        return cls.from_dict(d, where=f"mapping file {p}")

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


def select(features: dict, keys: Sequence[str], names: Optional[Sequence[str]], what: str) -> tuple:
    """Which columns make ``what`` (state or action): ``[(feature, index)]`` and their names."""
    cols, col_names = [], []
    for key in keys:
        if key not in features:
            raise LeRobotFormatError(
                f"the {what} feature {key!r} is not in the dataset (features: {sorted(features)})"
            )
        f = features[key]
        shape = list(f.get("shape") or [])
        if len(shape) != 1:
            raise LeRobotFormatError(f"the {what} feature {key!r} has shape {shape}, not [n]")
        fnames = _flat_names(f.get("names"), shape[0]) or [f"{key}[{i}]" for i in range(shape[0])]
        cols += [(key, i) for i in range(shape[0])]
        col_names += fnames
    if names is None:
        return cols, col_names
    missing = [n for n in names if n not in col_names]
    if missing:
        raise LeRobotFormatError(
            f"{what}_names {missing} are not among the {what} features' names {col_names}"
        )
    picked = [col_names.index(n) for n in names]
    return [cols[i] for i in picked], list(names)


def _flat_names(names, n: int) -> Optional[List[str]]:
    # LeRobot writes names as a list, or as {"motors": [...]} in older converters.
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == n and all(isinstance(x, str) for x in names):
        return list(names)
    return None


def gripper_mask(mapping: Mapping, names: List[str]) -> np.ndarray:
    """Which entries are grippers: the mapping's ``gripper_names``, else names with "gripper"."""
    if mapping.gripper_names is not None:
        missing = [n for n in mapping.gripper_names if n not in names]
        if missing:
            raise LeRobotFormatError(f"gripper_names {missing} are not among {names}")
        return np.array([n in mapping.gripper_names for n in names])
    return np.array(["gripper" in n.lower() for n in names])


def to_policy_units(
    values: np.ndarray, names: List[str], mapping: Mapping, what: str, where: str
) -> np.ndarray:
    """``values [T, n]`` in the dataset's units → radians and the gripper in [0, 1]."""
    grip = gripper_mask(mapping, names)
    out = np.asarray(values, dtype=np.float64).copy()
    joints = ~grip
    if joints.any():
        if mapping.joint_units is None:
            hi = float(np.abs(out[:, joints]).max()) if len(out) else 0.0
            raise LeRobotFormatError(
                f"{where}: the mapping does not say the joint units of the {what} "
                f"(joint_units = 'rad' or 'deg'); its joint values reach |{hi:.3g}|"
            )
        if mapping.joint_units == "deg":
            out[:, joints] = np.deg2rad(out[:, joints])
        hi = float(np.abs(out[:, joints]).max()) if len(out) else 0.0
        if hi > MAX_JOINT_RAD:
            raise LeRobotFormatError(
                f"{where}: {what} joint values reach {hi:.3g} rad after the declared "
                f"{mapping.joint_units!r}: not joint angles in those units"
            )
    if grip.any():
        if mapping.gripper is None:
            lo, hi = (float(out[:, grip].min()), float(out[:, grip].max())) if len(out) else (0, 0)
            raise LeRobotFormatError(
                f"{where}: the mapping does not say the gripper convention of the {what} "
                f"(gripper = {{closed = x, open = y}}); its gripper values span "
                f"[{lo:.3g}, {hi:.3g}]"
            )
        c, o = float(mapping.gripper["closed"]), float(mapping.gripper["open"])
        out[:, grip] = (out[:, grip] - c) / (o - c)
        g = out[:, grip]
        if len(g) and (g.min() < -GRIPPER_SLACK or g.max() > 1 + GRIPPER_SLACK):
            raise LeRobotFormatError(
                f"{where}: {what} gripper values span [{g.min():.3g}, {g.max():.3g}] after "
                f"closed = {c}, open = {o}: outside [0, 1], so the declared range is wrong"
            )
    return out.astype(np.float32)
