"""Forward kinematics straight from a URDF file (numpy), independent of MuJoCo.

Used to check that the generated MJCF and URDF describe the same robot: a joint's
transform is ``T(origin xyz, rpy) · R(axis, q)`` (revolute) or ``· Trans(axis · q)``
(prismatic), with rpy as R = Rz·Ry·Rx.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robottt.sim.yam import rpy_matrix


@dataclass
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # 4×4
    axis: np.ndarray
    lower: float
    upper: float


def _vec(el, attr: str, default: str) -> np.ndarray:
    return np.array(
        [float(v) for v in (el.get(attr, default) if el is not None else default).split()]
    )


def _axis_rotation(axis: np.ndarray, q: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(q) * k + (1 - np.cos(q)) * (k @ k)


class UrdfModel:
    """The joint tree of a URDF file and FK over it."""

    def __init__(self, path) -> None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no URDF file at {path}")
        root = ET.parse(path).getroot()
        self.links = [link.get("name") for link in root.findall("link")]
        self.joints: dict[str, UrdfJoint] = {}
        self._by_child: dict[str, UrdfJoint] = {}
        for j in root.findall("joint"):
            o = j.find("origin")
            t = np.eye(4)
            t[:3, :3] = rpy_matrix(_vec(o, "rpy", "0 0 0"))
            t[:3, 3] = _vec(o, "xyz", "0 0 0")
            lim = j.find("limit")
            joint = UrdfJoint(
                name=j.get("name"),
                kind=j.get("type"),
                parent=j.find("parent").get("link"),
                child=j.find("child").get("link"),
                origin=t,
                axis=_vec(j.find("axis"), "xyz", "1 0 0"),
                lower=float(lim.get("lower", "0")) if lim is not None else 0.0,
                upper=float(lim.get("upper", "0")) if lim is not None else 0.0,
            )
            self.joints[joint.name] = joint
            self._by_child[joint.child] = joint

    def link_pose(self, link: str, q: dict) -> np.ndarray:
        """World (root-link) pose 4×4 of ``link`` with joint positions ``q`` (name → value;
        missing = 0)."""
        if link not in self.links:
            raise ValueError(f"unknown link {link!r}")
        chain = []
        cur = link
        while cur in self._by_child:
            j = self._by_child[cur]
            chain.append(j)
            cur = j.parent
        t = np.eye(4)
        for j in reversed(chain):
            t = t @ j.origin
            qj = float(q.get(j.name, 0.0))
            m = np.eye(4)
            if j.kind in ("revolute", "continuous"):
                m[:3, :3] = _axis_rotation(j.axis, qj)
            elif j.kind == "prismatic":
                m[:3, 3] = j.axis / np.linalg.norm(j.axis) * qj
            t = t @ m
        return t
