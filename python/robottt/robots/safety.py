"""The bridge's safety layer: pure functions on one arm's 7-vector (6 joints in rad, then the
gripper, 0 closed … 1 open), as I2RT's ``command_joint_pos`` takes it.

Every command the bridge sends goes through :func:`safe_command`, in this order:

1. a non-finite value becomes the previous command's;
2. **speed**: each joint moves at most ``max_joint_speed · dt`` (rad) from the previous
   command, the gripper at most ``max_gripper_speed · dt``;
3. **tracking error**: each joint stays within ``max_tracking_error`` (rad) of the measured
   position (not the gripper: a closed grasp on an object must keep squeezing);
4. **limits**: joints clamped to I2RT's joint limits (:data:`I2RT_LOWER`, :data:`I2RT_UPPER`),
   the gripper to [0, 1].

The limits are last, so whatever the first three do, the result is inside them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

#: Values per arm: joints 1–6, then the gripper.
ARM_DOF = 7
N_JOINTS = 6
#: I2RT YAM joint limits (rad), joints 1–6: the ``range`` of each joint in i2rt v1.2.4's
#: ``yam.xml`` (joint 2's lower bound there, -8.9e-16, is taken as 0). The station's
#: ``robottt.sim.yam.joint_limits()`` are these rounded to 1e-4 rad, at most 3e-5 rad wider.
I2RT_LOWER = np.array([-2.61799, 0.0, 0.0, -1.69297, -1.5708, -2.0944])
I2RT_UPPER = np.array([3.14159, 3.66519, 3.14159, 1.5708, 1.5708, 2.0944])
#: The normalized gripper: 0 closed, 1 open (i2rt and the station alike).
GRIPPER_CLOSED, GRIPPER_OPEN = 0.0, 1.0
#: i2rt's own guards, for reference: it clips a command to the limits widened by this (rad)
#: and raises RuntimeError on a measured position beyond that plus 0.1 rad.
I2RT_COMMAND_MARGIN = 0.15
I2RT_READING_MARGIN = 0.25


def arm_limits() -> Tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of one arm's 7-vector (rad; the gripper in [0, 1])."""
    lo = np.append(I2RT_LOWER, GRIPPER_CLOSED)
    hi = np.append(I2RT_UPPER, GRIPPER_OPEN)
    return lo, hi


def bimanual_limits() -> Tuple[np.ndarray, np.ndarray]:
    """The 14-D bounds (left arm's 7, then the right's), the station's action layout."""
    lo, hi = arm_limits()
    return np.concatenate([lo, lo]), np.concatenate([hi, hi])


@dataclass(frozen=True)
class SafetyLimits:
    """The rate and tracking limits of :func:`safe_command`."""

    max_joint_speed: float = 3.0  # rad/s, each joint
    max_gripper_speed: float = 3.0  # gripper units (0 … 1) per second
    max_tracking_error: float = 0.3  # rad between a joint's command and its measured position
    reading_tolerance: float = 0.05  # rad a measured joint may lie outside the limits

    def __post_init__(self) -> None:
        for name in ("max_joint_speed", "max_gripper_speed", "max_tracking_error"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (np.isfinite(self.reading_tolerance) and self.reading_tolerance >= 0):
            raise ValueError(f"reading_tolerance must be >= 0, got {self.reading_tolerance!r}")


def _arm(q, what: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (ARM_DOF,):
        raise ValueError(f"{what} must have shape ({ARM_DOF},) (6 joints + gripper), got {q.shape}")
    return q


def clamp_to_limits(q) -> np.ndarray:
    """``q`` (7) with the joints clamped to I2RT's limits and the gripper to [0, 1]."""
    lo, hi = arm_limits()
    return np.clip(_arm(q, "q"), lo, hi)


def limit_speed(target, previous, max_joint_step: float, max_gripper_step: float) -> np.ndarray:
    """``target`` moved at most ``max_joint_step`` (rad) per joint and ``max_gripper_step``
    for the gripper away from ``previous`` (the last command sent)."""
    target, previous = _arm(target, "target"), _arm(previous, "previous")
    step = np.full(ARM_DOF, float(max_joint_step))
    step[N_JOINTS] = float(max_gripper_step)
    delta = target - previous
    # a target within reach is kept bit for bit (previous + delta may round)
    return np.where(np.abs(delta) <= step, target, previous + np.clip(delta, -step, step))


def limit_tracking(target, measured, max_error: float) -> np.ndarray:
    """``target`` with each joint within ``max_error`` (rad) of ``measured``; the gripper as is."""
    target, measured = _arm(target, "target"), _arm(measured, "measured")
    out = target.copy()
    j = slice(0, N_JOINTS)
    out[j] = np.clip(target[j], measured[j] - max_error, measured[j] + max_error)
    return out


def safe_command(
    target, previous, measured, limits: SafetyLimits, dt: float
) -> Tuple[np.ndarray, bool]:
    """The command to send for ``target`` (see the module docstring), and whether any of the
    four rules changed it. ``previous``: the last command sent (at an episode's start, the
    measured position); ``measured``: the latest reading, or None to skip the tracking rule;
    ``dt``: the control period (s)."""
    target = np.array(_arm(target, "target"))
    previous = _arm(previous, "previous")
    bad = ~np.isfinite(target)
    target[bad] = previous[bad]
    out = limit_speed(target, previous, limits.max_joint_speed * dt, limits.max_gripper_speed * dt)
    if measured is not None:
        out = limit_tracking(out, measured, limits.max_tracking_error)
    out = clamp_to_limits(out)
    return out, bool(bad.any() or not np.array_equal(out, target))


def limit_violations(q, tolerance: float = 0.0) -> List[str]:
    """Each value of ``q`` (7) outside the limits by more than ``tolerance`` (rad for joints,
    gripper units for the gripper), described: ``["joint2 = 3.9000 > 3.6652"]``; empty if none."""
    q = _arm(q, "q")
    lo, hi = arm_limits()
    names = [f"joint{i + 1}" for i in range(N_JOINTS)] + ["gripper"]
    out = []
    for name, v, a, b in zip(names, q, lo, hi):
        if not np.isfinite(v):
            out.append(f"{name} = {v}")
        elif v < a - tolerance:
            out.append(f"{name} = {v:.4f} < {a:.4f}")
        elif v > b + tolerance:
            out.append(f"{name} = {v:.4f} > {b:.4f}")
    return out


def reading_problem(q, tolerance: float) -> Optional[str]:
    """Why a measured 7-vector must not be acted on (not finite, or outside the limits by more
    than ``tolerance``), or None."""
    bad = limit_violations(q, tolerance)
    return ", ".join(bad) if bad else None
