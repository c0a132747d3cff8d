"""Generate the station's model files from :mod:`robottt.sim.yam`.

``python -m robottt.sim.assets`` writes ``assets/yam/yam_bimanual.xml`` (MJCF, the bare
station: table, two arms, cameras) and ``assets/yam_bimanual.urdf`` (the two arms for the
Rust engine). The environment builds its MJCF in memory with :func:`station_mjcf`, adding
the task's pads, parts and sockets, so the arms are the same everywhere.

Geometry is our own and primitive: each link is a capsule from its joint origin to the
next joint's origin, the gripper a box palm with two box fingers. Arm geoms do not
collide (contype 0): touches and grasps are decided geometrically by the task, which
keeps the physics cheap and deterministic. Arm bodies are gravity compensated
(``gravcomp``), as the real arm's controller is, so position targets are tracked without
sag.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Optional

import numpy as np

from robottt.sim import yam

LINK_RADIUS = {
    "base": 0.045,
    "link1": 0.035,
    "link2": 0.032,
    "link3": 0.028,
    "link4": 0.025,
    "link5": 0.024,
}
PALM_HALF = (0.035, 0.056, 0.022)
PALM_CENTER = (0.0, 0.0, -0.024)
FINGER_HALF = (0.010, 0.006, yam.FINGER_LENGTH / 2)

REPO_ROOT = Path(__file__).resolve().parents[3]
MJCF_PATH = REPO_ROOT / "assets" / "yam" / "yam_bimanual.xml"
URDF_PATH = REPO_ROOT / "assets" / "yam_bimanual.urdf"

ARM_COLORS = {"left": "0.25 0.35 0.75 1", "right": "0.75 0.35 0.25 1"}


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.ravel(v))


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix → unit quaternion (w, x, y, z), w ≥ 0."""
    tr = np.trace(r)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def mat_to_rpy(r: np.ndarray) -> tuple:
    """Rotation matrix → URDF rpy (R = Rz·Ry·Rx)."""
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    if abs(r[2, 0]) < 1 - 1e-9:
        roll = math.atan2(r[2, 1], r[2, 2])
        yaw = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = math.atan2(-r[0, 1], r[1, 1])
    return roll, pitch, yaw


def _z_to(d: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector ``d``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, d)
    c = float(np.dot(z, d))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * (1.0 / (1.0 + c))


def _child_offset(link: str) -> np.ndarray:
    """Origin of the joint whose parent is ``link`` (the end of that link's bone)."""
    for j in yam.ARM_JOINTS:
        if j.parent == link:
            return np.array(j.xyz, dtype=float)
    raise KeyError(link)


# --- mass properties, shared by both files ---------------------------------------------


def link_inertial(link: str) -> tuple[np.ndarray, np.ndarray]:
    """(center of mass in the link frame, 3×3 inertia about it) of a link's primitive."""
    m = yam.MASSES[link]
    if link in ("tip_left", "tip_right"):
        hx, hy, hz = FINGER_HALF
        com = np.array([0.0, 0.0, -hz])
        inertia = np.diag(
            [m * (hy**2 + hz**2) / 3, m * (hx**2 + hz**2) / 3, m * (hx**2 + hy**2) / 3]
        )
        return com, inertia
    if link == "gripper":
        hx, hy, hz = PALM_HALF
        com = np.array(PALM_CENTER)
        inertia = np.diag(
            [m * (hy**2 + hz**2) / 3, m * (hx**2 + hz**2) / 3, m * (hx**2 + hy**2) / 3]
        )
        return com, inertia
    if link == "base":
        r, h = LINK_RADIUS["base"], _child_offset("base")[2]
        com = np.array([0.0, 0.0, h / 2])
        inertia = np.diag(
            [m * (3 * r * r + h * h) / 12, m * (3 * r * r + h * h) / 12, m * r * r / 2]
        )
        return com, inertia
    end = _child_offset(link)
    length = float(np.linalg.norm(end))
    d = end / length
    r = LINK_RADIUS[link]
    i_perp = m * (3 * r * r + length * length) / 12
    i_axial = m * r * r / 2
    inertia = i_perp * np.eye(3) + (i_axial - i_perp) * np.outer(d, d)
    return end / 2, inertia


# --- MJCF ----------------------------------------------------------------------------


def _mj_inertial(link: str, indent: str) -> str:
    com, inertia = link_inertial(link)
    full = [
        inertia[0, 0],
        inertia[1, 1],
        inertia[2, 2],
        inertia[0, 1],
        inertia[0, 2],
        inertia[1, 2],
    ]
    return (
        f'{indent}<inertial pos="{_f(com)}" mass="{yam.MASSES[link]}" fullinertia="{_f(full)}"/>\n'
    )


def _mj_arm(side: str) -> str:
    p = f"{side}_"
    color = ARM_COLORS[side]
    base = yam.ARMS[side]
    out = [f'    <body name="{p}base" pos="{_f(base["xyz"])}" euler="0 0 {base["yaw"]:.9g}">\n']
    out.append(_mj_inertial("base", "      "))
    h = _child_offset("base")[2]
    out.append(
        f'      <geom class="arm" type="cylinder" size="{LINK_RADIUS["base"]} {h / 2:.6g}" '
        f'pos="0 0 {h / 2:.6g}" rgba="0.2 0.2 0.2 1"/>\n'
    )
    depth = 3
    closers = []
    for j in yam.ARM_JOINTS:
        ind = "  " * depth
        quat = mat_to_quat(yam.rpy_matrix(j.rpy))
        motor = yam.MOTORS[j.motor]
        out.append(
            f'{ind}<body name="{p}{j.child}" pos="{_f(j.xyz)}" quat="{_f(quat)}" gravcomp="1">\n'
        )
        out.append(
            f'{ind}  <joint name="{p}{j.name}" axis="{_f(j.axis)}" range="{j.lower} {j.upper}" '
            f'armature="{motor.armature}"/>\n'
        )
        out.append(_mj_inertial(j.child, ind + "  "))
        if j.child == "gripper":
            out.append(
                f'{ind}  <geom class="arm" type="box" size="{_f(PALM_HALF)}" '
                f'pos="{_f(PALM_CENTER)}" rgba="0.15 0.15 0.15 1"/>\n'
            )
            out.append(
                f'{ind}  <site name="{p}ee" pos="{_f(yam.EE_XYZ)}" size="0.006" '
                'rgba="1 1 0 0.5" group="4"/>\n'
            )
            # Wrist camera on the palm's side, looking along the fingers (-z of the gripper
            # frame), tilted toward the tip.
            tilt = 0.6
            xy = f"1 0 0 0 {math.cos(tilt):.6g} {-math.sin(tilt):.6g}"
            out.append(
                f'{ind}  <camera name="{p}wrist" pos="0 0.095 0.01" xyaxes="{xy}" fovy="60"/>\n'
            )
            for fj in yam.FINGER_JOINTS:
                fm = yam.MOTORS[fj.motor]
                out.append(f'{ind}  <body name="{p}{fj.child}" pos="{_f(fj.xyz)}" gravcomp="1">\n')
                out.append(
                    f'{ind}    <joint name="{p}{fj.name}" type="slide" axis="{_f(fj.axis)}" '
                    f'range="{fj.lower} {fj.upper}" armature="{fm.armature}"/>\n'
                )
                out.append(_mj_inertial(fj.child, ind + "    "))
                out.append(
                    f'{ind}    <geom class="arm" type="box" size="{_f(FINGER_HALF)}" '
                    f'pos="0 0 {-FINGER_HALF[2]:.6g}" rgba="0.3 0.3 0.3 1"/>\n'
                )
                out.append(f"{ind}  </body>\n")
        else:
            end = _child_offset(j.child)
            out.append(
                f'{ind}  <geom class="arm" type="capsule" size="{LINK_RADIUS[j.child]}" '
                f'fromto="0 0 0 {_f(end)}" rgba="{color}"/>\n'
            )
        closers.append(f"{ind}</body>\n")
        depth += 1
    out.extend(reversed(closers))
    out.append("    </body>\n")
    return "".join(out)


def _mj_actuators(side: str) -> str:
    p = f"{side}_"
    out = []
    for j in yam.ARM_JOINTS + yam.FINGER_JOINTS:
        m = yam.MOTORS[j.motor]
        out.append(
            f'    <position name="{p}{j.name}" joint="{p}{j.name}" kp="{m.kp}" kv="{m.kv}" '
            f'ctrlrange="{j.lower} {j.upper}" '
            f'forcerange="{-m.force} {m.force}"/>\n'
        )
    return "".join(out)


def station_mjcf(offscreen: int = 128, world_extra: str = "", name: str = "yam_bimanual") -> str:
    """The MJCF of the station as a string.

    Args:
        offscreen: offscreen buffer size in pixels (square), at least the largest image
            rendered; kept small because rendering dominates the cost of data generation.
        world_extra: MJCF elements appended to ``<worldbody>`` (the task's objects).
    """
    if offscreen < 16 or offscreen > 4096:
        raise ValueError(f"offscreen must be in [16, 4096] pixels, got {offscreen}")
    tx, ty, tz = yam.TABLE_HALF
    arms = "".join(_mj_arm(s) for s in yam.SIDES)
    acts = "".join(_mj_actuators(s) for s in yam.SIDES)
    home = " ".join([" ".join(str(v) for v in yam.HOME) + " 0 0"] * 2)
    return (
        "<!-- Generated by `python -m robottt.sim.assets` from robottt/sim/yam.py: "
        f"""do not edit. -->
<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{yam.PHYSICS_DT:.9g}" integrator="implicitfast"/>
  <visual>
    <global offwidth="{offscreen}" offheight="{offscreen}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <default class="arm">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
    <default class="prop">
      <geom contype="0" conaffinity="0" group="2"/>
    </default>
  </default>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 2" dir="0 0 -1" castshadow="false" """
        """diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="2 2 0.1" pos="0 0 -0.75" rgba="0.35 0.35 0.38 1" """
        f"""contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="{tx} {ty} {tz}" pos="0 0 {-tz}" """
        f"""rgba="0.62 0.55 0.45 1" friction="0.8 0.01 0.001"/>
    <camera name="top" pos="0 0 0.95" fovy="42"/>
{arms}{world_extra}  </worldbody>
  <actuator>
{acts}  </actuator>
  <keyframe>
    <key name="ready" qpos="{home}" ctrl="{home}"/>
  </keyframe>
</mujoco>
"""
    )


# --- URDF ----------------------------------------------------------------------------


def _urdf_inertial(link: str) -> str:
    com, i = link_inertial(link)
    return (
        f'    <inertial>\n      <origin xyz="{_f(com)}" rpy="0 0 0"/>\n'
        f'      <mass value="{yam.MASSES[link]}"/>\n'
        f'      <inertia ixx="{i[0, 0]:.6g}" ixy="{i[0, 1]:.6g}" ixz="{i[0, 2]:.6g}" '
        f'iyy="{i[1, 1]:.6g}" iyz="{i[1, 2]:.6g}" izz="{i[2, 2]:.6g}"/>\n'
        "    </inertial>\n"
    )


def _urdf_visual(link: str) -> str:
    if link in ("tip_left", "tip_right"):
        return (
            f'    <visual>\n      <origin xyz="0 0 {-FINGER_HALF[2]:.6g}" rpy="0 0 0"/>\n'
            f'      <geometry><box size="{_f(2 * np.array(FINGER_HALF))}"/></geometry>\n'
            "    </visual>\n"
        )
    if link == "gripper":
        return (
            f'    <visual>\n      <origin xyz="{_f(PALM_CENTER)}" rpy="0 0 0"/>\n'
            f'      <geometry><box size="{_f(2 * np.array(PALM_HALF))}"/></geometry>\n'
            "    </visual>\n"
        )
    end = _child_offset(link)
    if link == "base":
        return (
            f'    <visual>\n      <origin xyz="0 0 {end[2] / 2:.6g}" rpy="0 0 0"/>\n'
            f'      <geometry><cylinder radius="{LINK_RADIUS[link]}" '
            f'length="{end[2]:.6g}"/></geometry>\n    </visual>\n'
        )
    length = float(np.linalg.norm(end))
    rpy = mat_to_rpy(_z_to(end / length))
    return (
        f'    <visual>\n      <origin xyz="{_f(end / 2)}" rpy="{_f(rpy)}"/>\n'
        f'      <geometry><cylinder radius="{LINK_RADIUS[link]}" '
        f'length="{length:.6g}"/></geometry>\n    </visual>\n'
    )


#: Nominal URDF velocity limits (rad/s, m/s); the daemon applies its own per-step limit.
URDF_VELOCITY = {"revolute": 3.14, "prismatic": 0.2}


def station_urdf() -> str:
    """The URDF of the two arms: ``world`` → ``<side>_base`` (fixed) → the YAM chain.

    Link and joint names are prefixed ``left_`` / ``right_``; ``<side>_ee`` is a fixed
    link at the gripper tip center (the MJCF site of the same name).
    """
    out = [
        '<?xml version="1.0"?>\n',
        (
            "<!-- Generated by `python -m robottt.sim.assets` from robottt/sim/yam.py: "
            "do not edit. -->\n"
        ),
        '<robot name="yam_bimanual">\n',
        '  <link name="world"/>\n',
    ]
    links = ["base"] + [j.child for j in yam.ARM_JOINTS + yam.FINGER_JOINTS]
    for side in yam.SIDES:
        p = f"{side}_"
        base = yam.ARMS[side]
        for link in links:
            out.append(
                f'  <link name="{p}{link}">\n{_urdf_inertial(link)}{_urdf_visual(link)}  </link>\n'
            )
        out.append(f'  <link name="{p}ee"/>\n')
        out.append(
            f'  <joint name="{p}base_joint" type="fixed">\n    <parent link="world"/>\n'
            f'    <child link="{p}base"/>\n'
            f'    <origin xyz="{_f(base["xyz"])}" rpy="0 0 {base["yaw"]:.9g}"/>\n  </joint>\n'
        )
        for j in yam.ARM_JOINTS + yam.FINGER_JOINTS:
            m = yam.MOTORS[j.motor]
            out.append(
                f'  <joint name="{p}{j.name}" type="{j.kind}">\n'
                f'    <parent link="{p}{j.parent}"/>\n    <child link="{p}{j.child}"/>\n'
                f'    <origin xyz="{_f(j.xyz)}" rpy="{_f(j.rpy)}"/>\n'
                f'    <axis xyz="{_f(j.axis)}"/>\n'
                f'    <limit lower="{j.lower}" upper="{j.upper}" effort="{m.force}" '
                f'velocity="{URDF_VELOCITY[j.kind]}"/>\n'
                "  </joint>\n"
            )
        out.append(
            f'  <joint name="{p}ee_joint" type="fixed">\n'
            f'    <parent link="{p}gripper"/>\n    <child link="{p}ee"/>\n'
            f'    <origin xyz="{_f(yam.EE_XYZ)}" rpy="0 0 0"/>\n  </joint>\n'
        )
    out.append("</robot>\n")
    return "".join(out)


def write_assets(
    mjcf_path: Optional[Path] = None, urdf_path: Optional[Path] = None
) -> tuple[Path, Path]:
    """Write the bare-station MJCF and the URDF; returns their paths."""
    mjcf_path = Path(mjcf_path or MJCF_PATH)
    urdf_path = Path(urdf_path or URDF_PATH)
    mjcf_path.parent.mkdir(parents=True, exist_ok=True)
    urdf_path.parent.mkdir(parents=True, exist_ok=True)
    mjcf_path.write_text(station_mjcf())
    urdf_path.write_text(station_urdf())
    return mjcf_path, urdf_path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(
        description="Write the YAM station's MJCF and URDF from robottt/sim/yam.py."
    )
    ap.add_argument("--mjcf", type=Path, default=MJCF_PATH)
    ap.add_argument("--urdf", type=Path, default=URDF_PATH)
    a = ap.parse_args(argv)
    for p in write_assets(a.mjcf, a.urdf):
        print(f"wrote {p}")


if __name__ == "__main__":
    main()

__all__ = ["station_mjcf", "station_urdf", "write_assets", "mat_to_quat", "mat_to_rpy"]
