"""The YAM arm and the bimanual station: the one source of truth for the kinematics.

Both model files are generated from these numbers by :mod:`robottt.sim.assets`: the MJCF
the simulator loads and ``assets/yam_bimanual.urdf`` the Rust engine reads (limits, FK,
action safety). Joint origins, axes, limits, masses and actuator gains follow the public
I2RT YAM description v1.2.4 (rounded to 0.1 mm / 1e-4 rad); the geometry
is our own (primitive capsules and boxes, no meshes).

Conventions: joint origins are parent-frame ``xyz`` (m) and URDF ``rpy`` (rad, R = Rz·Ry·Rx);
axes are in the joint frame. The 14-D state/action is left joints 1–6 (rad), left gripper
in [0, 1], right joints 1–6, right gripper. Gripper 1 is open, 0 closed: each finger
travels ``GRIPPER_TRAVEL`` m from closed (g = 0) to open (g = 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Joint:
    """One joint of the chain: parent-frame origin, axis in the joint frame, limits."""

    name: str
    parent: str
    child: str
    xyz: tuple
    rpy: tuple
    axis: tuple
    lower: float
    upper: float
    kind: str = "revolute"  # or "prismatic"
    motor: str = "DM4340"  # actuator class, see MOTORS


@dataclass(frozen=True)
class Motor:
    """Position-actuator class: gains of the public MuJoCo model, torque limit (N·m or N)."""

    kp: float
    kv: float
    force: float
    armature: float


MOTORS = {
    "DM4340": Motor(kp=40.0, kv=2.5, force=28.0, armature=0.02),
    "DM4310": Motor(kp=10.0, kv=1.0, force=10.0, armature=0.01),
    # The gripper fingers are prismatic (N); the DM4310 drives them through a linkage.
    "finger": Motor(kp=400.0, kv=20.0, force=40.0, armature=0.01),
}

ARM_JOINTS = (
    Joint(
        "joint1",
        "base",
        "link1",
        (0, 0, 0.0680),
        (0, 1.5708, 3.1416),
        (-1, 0, 0),
        -2.6180,
        3.1416,
        motor="DM4340",
    ),
    Joint(
        "joint2",
        "link1",
        "link2",
        (-0.0455, -0.0339, -0.0200),
        (0, 0, -3.1416),
        (0, 1, 0),
        0.0,
        3.6652,
        motor="DM4340",
    ),
    Joint(
        "joint3",
        "link2",
        "link3",
        (0, -0.0688, 0.2640),
        (0, 0, -3.1416),
        (0, 1, 0),
        0.0,
        3.1416,
        motor="DM4340",
    ),
    Joint(
        "joint4",
        "link3",
        "link4",
        (-0.0600, -0.0688, -0.2450),
        (0, 0, 0),
        (0, 1, 0),
        -1.6930,
        1.5708,
        motor="DM4310",
    ),
    Joint(
        "joint5",
        "link4",
        "link5",
        (-0.0405, 0.0339, -0.0740),
        (0, 0, 0),
        (1, 0, 0),
        -1.5708,
        1.5708,
        motor="DM4310",
    ),
    Joint(
        "joint6",
        "link5",
        "gripper",
        (0.0405, 0, -0.0356),
        (0, 0, 0),
        (0, 0, -1),
        -2.0944,
        2.0944,
        motor="DM4310",
    ),
)

FINGER_JOINTS = (
    Joint(
        "finger_left",
        "gripper",
        "tip_left",
        (-0.0240, 0.0445, -0.0567),
        (0, 0, 0),
        (0, 1, 0),
        -0.0470,
        0.0,
        "prismatic",
        "finger",
    ),
    Joint(
        "finger_right",
        "gripper",
        "tip_right",
        (0.0240, -0.0445, -0.0567),
        (0, 0, 0),
        (0, -1, 0),
        -0.0470,
        0.0,
        "prismatic",
        "finger",
    ),
)

#: Link masses (kg), I2RT YAM description v1.2.4.
MASSES = {
    "base": 0.874,
    "link1": 0.101,
    "link2": 1.469,
    "link3": 0.983,
    "link4": 0.462,
    "link5": 0.403,
    "gripper": 0.553,
    "tip_left": 0.070,
    "tip_right": 0.070,
}

#: Per-finger travel (m) from closed (gripper 0) to open (gripper 1).
GRIPPER_TRAVEL = 0.041
#: Finger joint position at gripper 1 (open): the URDF's upper limit.
FINGER_OPEN = 0.0
#: Finger pad length below the finger joint origin (m); our own geometry.
FINGER_LENGTH = 0.045
#: End-effector frame (gripper tip center) in the gripper frame: between the finger pads,
#: 5 mm above their lower ends.
EE_XYZ = (0.0, 0.0, -0.0567 - FINGER_LENGTH + 0.005)

#: Ready pose (rad) of joints 1–6, docs/design.md §7.
HOME = (0.0, 1.047, 1.047, 0.0, 0.0, 0.0)

#: The station: base placement (xyz in the world, yaw about z) of each arm. The arms
#: face each other across the table along the world x axis; the table top is z = 0.
ARMS = {
    "left": {"xyz": (-0.42, 0.0, 0.0), "yaw": 0.0},
    "right": {"xyz": (0.42, 0.0, 0.0), "yaw": math.pi},
}
TABLE_HALF = (0.62, 0.40, 0.02)  # half extents of the table slab (top at z = 0)

CONTROL_HZ = 30.0
SUBSTEPS = 16
PHYSICS_DT = 1.0 / (CONTROL_HZ * SUBSTEPS)  # 16 substeps of about 2.08 ms per control step

SIDES = ("left", "right")
STATE_DIM = 14
ACTION_DIM = 14


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits of the 14-D action (rad for joints, [0, 1] for grippers)."""
    arm_lo = [j.lower for j in ARM_JOINTS]
    arm_hi = [j.upper for j in ARM_JOINTS]
    lo = np.array(arm_lo + [0.0] + arm_lo + [0.0], dtype=np.float64)
    hi = np.array(arm_hi + [1.0] + arm_hi + [1.0], dtype=np.float64)
    return lo, hi


def home_action(gripper: float = 1.0) -> np.ndarray:
    """The 14-D ready pose with both grippers at ``gripper``."""
    arm = list(HOME)
    return np.array(arm + [gripper] + arm + [gripper], dtype=np.float64)


def gripper_to_finger(g: float) -> float:
    """Gripper command in [0, 1] → finger joint position (m), 0 = open."""
    return FINGER_OPEN - GRIPPER_TRAVEL * (1.0 - float(g))


def finger_to_gripper(q: float) -> float:
    """Finger joint position (m) → gripper value in [0, 1] (clipped)."""
    return float(np.clip(1.0 - (FINGER_OPEN - q) / GRIPPER_TRAVEL, 0.0, 1.0))


def rpy_matrix(rpy) -> np.ndarray:
    """URDF rpy → rotation matrix, R = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx
