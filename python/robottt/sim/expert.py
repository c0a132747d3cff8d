"""Scripted experts: a reactive Cartesian controller over the task's subgoals.

The expert reads the simulator's privileged state (where the pads and parts are, which
subgoal is next) and returns the 14-D joint target for the next control step. It keeps
no memory of its own: everything it needs is in the environment (the last applied
action is its warm start), so the same object can take over mid-episode (the DAgger
corrector) or recover after a push.

One goal rule serves the robot arms and the floating hand of the video pre-roll: lift
straight up when low and far from the goal, travel at hover height, descend onto the
goal; at a part close the gripper, at its socket open it.
"""

from __future__ import annotations

import numpy as np

from robottt.sim import tasks as T
from robottt.sim import yam

#: Heights of the end effector (m, world z; table top 0).
HOVER_Z = 0.10
TOUCH_Z = 2 * T.PAD_HALF_H + 0.012
GRASP_Z = T.PART_HALF
#: Cartesian speed of the commanded end effector (m per control step) and joint step cap.
EE_STEP = 0.025
JOINT_STEP = 0.12
#: Horizontal tolerance to start the descent (m).
ALIGN_TOL = 0.008


def goal_rule(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Where to head next from ``pos`` to reach ``target`` from above."""
    d_h = float(np.linalg.norm(pos[:2] - target[:2]))
    descending = d_h < 0.025 and pos[2] < HOVER_Z - 0.01
    if d_h > ALIGN_TOL and not descending:
        if d_h > 0.03 and pos[2] < HOVER_Z - 0.02:
            return np.array([pos[0], pos[1], HOVER_Z])  # lift first
        return np.array([target[0], target[1], max(HOVER_Z, target[2])])
    return target.copy()


def _at(pos: np.ndarray, target: np.ndarray) -> bool:
    """At a grasp or place point: aligned within 1 cm, height within 1.5 cm."""
    return bool(np.linalg.norm(pos[:2] - target[:2]) < 0.01 and abs(pos[2] - target[2]) < 0.015)


def subgoal_target(
    env, sub, pos: np.ndarray, attached: int, gripper: float
) -> tuple[np.ndarray, float, bool]:
    """(goal position, gripper command, at_goal) of an effector working on ``sub``."""
    if sub.kind == "touch":
        xy = env.layout.pads[sub.pad]
        target = np.array([xy[0], xy[1], TOUCH_Z])
        goal = goal_rule(pos, target)
        return goal, 1.0, False
    if attached >= 0 and attached != sub.part:
        # Holding a part that is not next (a placed part was taken out meanwhile): put it
        # back where it started, away from every socket.
        xy = env.layout.parts[attached]
        target = np.array([xy[0], xy[1], GRASP_Z + 0.004])
        goal = goal_rule(pos, target)
        at = _at(pos, target)
        return goal, (1.0 if at else 0.0), at
    if attached != sub.part:
        target = np.array([*env.part_pos(sub.part)[:2], GRASP_Z])
        goal = goal_rule(pos, target)
        at = _at(pos, target)
        return goal, (0.0 if at else 1.0), at
    xy = env.layout.sockets[sub.socket]
    target = np.array([xy[0], xy[1], GRASP_Z + 0.004])
    goal = goal_rule(pos, target)
    at = _at(pos, target)
    return goal, (1.0 if at else 0.0), at


class Expert:
    """The scripted expert of every task; ``act(env)`` → 14-D joint target."""

    def __init__(self, wrong: bool = False) -> None:
        # `wrong`: aim at a wrong pad / socket (the DAgger recorder's failing policy).
        self.wrong = wrong
        self.last_goal = None  # (side, goal position) of the active arm, for the corrector
        self._travel = {}  # IK solutions of travel goals: a pure function of the goal

    def _travel_pose(self, ik, side: str, goal: np.ndarray) -> np.ndarray:
        key = (side, *np.round(goal, 4))
        if key not in self._travel:
            base = yam.ARMS[side]
            c, s = np.cos(base["yaw"]), np.sin(base["yaw"])
            rel = goal[:2] - np.array(base["xyz"][:2])
            x, y = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]
            seed = np.array([np.arctan2(y, x), 1.7, 1.1, -1.0, 0.0, 0.0])
            q = seed
            for _ in range(8):
                q = ik.solve(q, goal, iters=8)
            self._travel[key] = q
        return self._travel[key]

    def _subgoal(self, env):
        sub = env.current_subgoal()
        if sub is None or not self.wrong:
            return sub
        if sub.kind == "touch":
            n = len(env.layout.pads)
            same = [i for i in range(n) if i != sub.pad and env.side_of_pad(i) == sub.side]
            others = same or [i for i in range(n) if i != sub.pad]
            return T.Subgoal("touch", sub.side, pad=others[(sub.pad * 7 + 3) % len(others)])
        # A wrong real socket on the arm's own half (never the handover spot, where a part
        # may already lie).
        n = len(env.layout.sockets) - (1 if env.task.handover else 0)
        own = [
            i
            for i in range(n)
            if i != sub.socket and (env.layout.sockets[i, 0] < 0) == (sub.side == "left")
        ]
        if not own:
            return sub
        return T.Subgoal(
            "place", sub.side, part=sub.part, socket=own[(sub.socket * 7 + 3) % len(own)]
        )

    def act(self, env) -> np.ndarray:
        base = env.last_action.copy()
        out = base.copy()
        sub = self._subgoal(env) if env.phase == "act" else None
        self.last_goal = None
        for k, side in enumerate(yam.SIDES):
            sl = slice(7 * k, 7 * k + 6)
            ik = env.ik[side]
            pos = env.ee_pos(side)
            if sub is not None and sub.side == side:
                goal, grip, _ = subgoal_target(env, sub, pos, env.attached[side], env.gripper(side))
                self.last_goal = (side, goal)
                if np.linalg.norm(goal[:2] - pos[:2]) > 0.03:
                    # Travel at hover height: a straight line in joint space toward the IK
                    # solution above the goal, slowing down on arrival (the servo overshoots).
                    dq = self._travel_pose(ik, side, goal) - base[sl]
                    big = float(np.abs(dq).max())
                    cap = min(JOINT_STEP, max(0.02, 0.35 * big))
                    out[sl] = base[sl] + (dq * (cap / big) if big > cap else dq)
                else:
                    p_cmd, _ = ik.fk(base[sl])
                    step = goal - p_cmd
                    dist = float(np.linalg.norm(step))
                    cap = min(EE_STEP, max(0.004, 0.5 * dist))
                    p_des = goal if dist <= cap else p_cmd + step * (cap / dist)
                    q = ik.solve(base[sl], p_des, iters=6)
                    out[sl] = base[sl] + np.clip(q - base[sl], -JOINT_STEP, JOINT_STEP)
                out[7 * k + 6] = grip
            else:
                if pos[2] < HOVER_Z - 0.02 and env.phase == "act":
                    # Lift straight up before heading home, clear of the other pads.
                    p_cmd, _ = ik.fk(base[sl])
                    q = ik.solve(
                        base[sl],
                        np.array([p_cmd[0], p_cmd[1], min(p_cmd[2] + EE_STEP, HOVER_Z)]),
                        iters=6,
                    )
                    out[sl] = base[sl] + np.clip(q - base[sl], -JOINT_STEP, JOINT_STEP)
                else:
                    home = np.array(yam.HOME)
                    out[sl] = base[sl] + np.clip(home - base[sl], -JOINT_STEP / 2, JOINT_STEP / 2)
                out[7 * k + 6] = 1.0 if env.attached[side] < 0 else 0.0
        return out


def hand_step(env, pos: np.ndarray, attached: int) -> tuple[np.ndarray, float]:
    """Next (position, gripper) of the floating hand of the video pre-roll."""
    sub = env.current_subgoal()
    if sub is None:
        goal, grip = np.array([0.0, 0.0, 0.35]), 1.0
    else:
        goal, grip, _ = subgoal_target(env, sub, pos, attached, 1.0)
    step = goal - pos
    dist = float(np.linalg.norm(step))
    return (goal if dist <= EE_STEP else pos + step * (EE_STEP / dist)), grip
