"""Damped-least-squares IK for one YAM arm on MuJoCo site Jacobians (``mj_jacSite``).

The task is the end-effector position plus a pointing direction of the gripper (the
finger axis), five constraints on six joints; the spare freedom is pulled toward a
rest posture in the null space. Solved on a scratch ``MjData`` so the simulation's own
state is never touched.
"""

from __future__ import annotations

import mujoco
import numpy as np

from robottt.sim import yam


class ArmIK:
    """IK for the arm ``side`` of a station model."""

    def __init__(
        self, model: mujoco.MjModel, side: str, damping: float = 0.03, rest=yam.HOME
    ) -> None:
        if side not in yam.SIDES:
            raise ValueError(f"side must be one of {yam.SIDES}, got {side!r}")
        self.model = model
        self.data = mujoco.MjData(model)
        self.site = model.site(f"{side}_ee").id
        self.qadr = np.array(
            [model.jnt_qposadr[model.joint(f"{side}_{j.name}").id] for j in yam.ARM_JOINTS]
        )
        self.dadr = np.array(
            [model.jnt_dofadr[model.joint(f"{side}_{j.name}").id] for j in yam.ARM_JOINTS]
        )
        self.lo = np.array([j.lower for j in yam.ARM_JOINTS])
        self.hi = np.array([j.upper for j in yam.ARM_JOINTS])
        self.damping = damping
        self.rest = np.asarray(rest, dtype=float)
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ee position, ee rotation matrix) at arm joints ``q``."""
        self.data.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(
            3, 3
        ).copy()

    def solve(
        self,
        q0: np.ndarray,
        target: np.ndarray,
        point=(0.0, 0.0, -1.0),
        iters: int = 8,
        w_rot: float = 0.3,
        null_gain: float = 0.05,
    ) -> np.ndarray:
        """Joints near ``q0`` putting the ee at ``target`` with the fingers pointing along
        ``point``.

        ``point`` is a world direction for the gripper's finger axis (the ee frame's -z);
        ``None`` leaves the orientation free.
        """
        q = np.clip(np.asarray(q0, dtype=float).copy(), self.lo, self.hi)
        want = None if point is None else np.asarray(point, dtype=float) / np.linalg.norm(point)
        for _ in range(iters):
            self.data.qpos[self.qadr] = q
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jp, self._jr, self.site)
            jp = self._jp[:, self.dadr]
            err = [target - self.data.site_xpos[self.site]]
            rows = [jp]
            if want is not None:
                cur = -self.data.site_xmat[self.site].reshape(3, 3)[:, 2]
                # Angular velocity that turns `cur` toward `want`; the spin about `cur` is free.
                proj = np.eye(3) - np.outer(cur, cur)
                err.append(w_rot * np.cross(cur, want))
                rows.append(w_rot * proj @ self._jr[:, self.dadr])
            j = np.vstack(rows)
            e = np.concatenate(err)
            jjt = j @ j.T + self.damping**2 * np.eye(len(e))
            dq = j.T @ np.linalg.solve(jjt, e)
            jpinv = j.T @ np.linalg.inv(jjt)
            dq += (np.eye(6) - jpinv @ j) @ (null_gain * (self.rest - q))
            q = np.clip(q + dq, self.lo, self.hi)
        return q
