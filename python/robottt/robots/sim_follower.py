"""The MuJoCo station served as two I2RT followers over portal, for testing the YAM bridge.

Each arm of the station is one follower server with i2rt's method names, shapes and units
(``num_dofs`` → 7; ``get_joint_pos`` → 7 floats, 6 joints in rad then the gripper, 0 closed …
1 open; ``get_observations`` → ``joint_pos``/``joint_vel``/``joint_eff`` (6 each),
``gripper_pos``/``gripper_vel``/``gripper_eff`` (1 each); ``command_joint_pos(q7)`` sets the
arm's target, held until replaced; ``command_joint_state({"pos": q7, ...})``), and a third
server gives the rendered camera frames (``get_frame(name)`` → uint8 ``[H, W, 3]``,
``camera_names()``).

The camera server also has the station's own controls, ``reset_episode(seed)`` and
``episode_status()``, for a test or benchmark in another process.

The simulation runs on its own thread and its own clock, as real arms do:

- free-running (default): one control step (1/30 s of physics) every 1/``rate_hz`` seconds
  with the latest command of each arm (held until replaced, as i2rt's PD setpoint), whether
  the bridge is on time or not; a follower frozen for longer than ``damping_after_s`` (0.4 s,
  the motors' firmware watchdog) has its arm stop where it is (counted in ``damped``; the
  real arm goes to damping);
- lock-step (``lockstep=True``, a test mode): one control step each time both arms have been
  commanded, done before their ``command_joint_pos`` calls return, so a bridge that reads,
  decides and commands sees exactly the in-process rollout's sequence.

The follower itself checks every command it receives: one outside I2RT's joint limits
(:data:`robottt.robots.safety.I2RT_LOWER` / ``I2RT_UPPER``, the gripper in [0, 1]) or not a
finite 7-vector is recorded in ``violations`` and refused with an error to the caller. As i2rt
does, a reading beyond the limits by more than 0.25 rad raises an error instead of answering.
Faults for tests: :meth:`SimStation.freeze` (a follower stops answering),
:meth:`SimStation.offset_reading` (wrong joint readings), :meth:`SimStation.fail_camera`.

Run it on its own: ``python -m robottt.robots.sim_follower --task reach-cued`` (left on port
1235, right on 1234, cameras on 1236, all on 127.0.0.1) until SIGINT/SIGTERM; see
docs/robots.md.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import signal
import socket
import sys
import threading
import time
from typing import Dict, Optional, Sequence

import numpy as np

from robottt.robots.errors import BridgeError
from robottt.robots.follower import import_portal
from robottt.robots.safety import ARM_DOF, I2RT_READING_MARGIN, N_JOINTS, limit_violations
from robottt.sim import yam

SIDES = ("left", "right")
#: i2rt's bimanual example: the right follower on 1234, the left on 1235.
DEFAULT_PORTS = {"left": 1235, "right": 1234, "cameras": 1236}


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (another process may still take it before it is bound)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class SimStation:
    """The station behind two follower servers and a camera server (module docstring).

    ``task``, ``task_kwargs``, ``seed``, ``cameras``, ``image_size``: as
    :func:`robottt.sim.make`. ``ports``: ``{"left", "right", "cameras"}`` → port (a missing
    one is chosen free); ``host`` is the address the servers listen on (loopback by default:
    portal listens on every interface unless told). ``continuous``: after an episode ends the
    arms are held for ``reset_pause_s`` and the next seed starts (free-running only).
    ``clock``/``sleep``: the simulation thread's own time (s).
    """

    def __init__(
        self,
        task: str = "reach-cued",
        *,
        task_kwargs: Optional[dict] = None,
        seed: int = 0,
        cameras: Sequence[str] = ("top",),
        image_size: int = 64,
        lockstep: bool = False,
        rate_hz: float = 30.0,
        host: str = "127.0.0.1",
        ports: Optional[Dict[str, int]] = None,
        damping_after_s: float = 0.4,
        continuous: bool = False,
        reset_pause_s: float = 1.0,
        lockstep_timeout_s: float = 30.0,
        clock=time.monotonic,
        sleep=time.sleep,
    ):
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.task, self.task_kwargs = task, dict(task_kwargs or {})
        self.seed, self.cameras, self.image_size = int(seed), tuple(cameras), int(image_size)
        self.lockstep, self.rate_hz, self.host = bool(lockstep), float(rate_hz), host
        self.ports = {k: int((ports or {}).get(k) or free_port(host)) for k in DEFAULT_PORTS}
        self.damping_after_s, self.continuous = float(damping_after_s), bool(continuous)
        self.reset_pause_s, self.lockstep_timeout_s = float(reset_pause_s), lockstep_timeout_s
        self.clock, self.sleep = clock, sleep
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: Optional[threading.Thread] = None
        self._servers: list = []
        self._requests: list = []
        self._env = None
        self.error: Optional[BaseException] = None
        #: Every refused command: ``{"side", "step", "q", "why"}``.
        self.violations: list = []
        self.commands = {s: 0 for s in SIDES}
        self.damped = {s: 0 for s in SIDES}
        self.late_steps = 0
        #: One dict per finished episode: seed, success, stages_completed, length, failure
        #: (None when it did not fail).
        self.results: list = []
        self._frozen = {s: False for s in SIDES}
        self._frozen_since: Dict[str, Optional[float]] = {s: None for s in SIDES}
        self._offset = {s: np.zeros(ARM_DOF) for s in SIDES}
        self._failed_cameras: set = set()
        self._snap: dict = {"done": False, "t": 0, "instruction": "", "arms": {}, "frames": {}}
        self._applied: list = []

    # ---- lifetime ---------------------------------------------------------------------

    @property
    def addresses(self) -> Dict[str, str]:
        """``host:port`` of the left and right followers and of the camera server."""
        host = "127.0.0.1" if self.host in ("", "0.0.0.0") else self.host
        return {k: f"{host}:{p}" for k, p in self.ports.items()}

    def start(self, timeout_s: float = 60.0) -> "SimStation":
        """Builds the station on its thread, resets it to ``seed`` and starts the servers."""
        self._thread = threading.Thread(target=self._run, name="sim-station", daemon=True)
        self._thread.start()
        self._wait(lambda: self._env is not None or self.error is not None, timeout_s, "start")
        if self.error is not None:
            raise BridgeError(f"the station failed to start: {self.error!r}") from self.error
        portal = import_portal()
        for side in SIDES:
            server = portal.Server(
                self.ports[side], name=f"sim-{side}", host=self.host, errors=False, logging=False
            )
            for name in ("num_dofs", "get_joint_pos", "get_observations"):
                server.bind(name, functools.partial(getattr(self, f"_{name}"), side))
            server.bind("command_joint_pos", functools.partial(self._command_joint_pos, side))
            server.bind("command_joint_state", functools.partial(self._command_joint_state, side))
            self._servers.append(server)
        cams = portal.Server(
            self.ports["cameras"], name="sim-cameras", host=self.host, errors=False, logging=False
        )
        cams.bind("get_frame", self._get_frame)
        cams.bind("camera_names", lambda: list(self.cameras))
        # the station's own controls, for a test or bench in another process
        cams.bind("reset_episode", self.reset)
        cams.bind("episode_status", self.status)
        self._servers.append(cams)
        for server in self._servers:
            server.start(block=False)
        return self

    def stop(self) -> None:
        """Stops the servers and the simulation thread (frozen handlers return)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for server in self._servers:
            try:
                server.close(timeout=2.0)
            except Exception:  # a server already closed by its own error
                pass
        self._servers = []
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None

    def __enter__(self) -> "SimStation":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _wait(self, pred, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        with self._cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    raise BridgeError(f"the station did not {what} within {timeout_s:g} s")
                self._cond.wait(min(left, 0.1))

    # ---- the episode, as the test sees it ---------------------------------------------

    def reset(self, seed: int, timeout_s: float = 30.0) -> None:
        """Starts episode ``seed`` (done on the simulation thread; returns when it is)."""
        token = object()
        with self._cond:
            self._requests.append(("reset", int(seed), token))
            self._cond.notify_all()
        self._wait(lambda: token not in [r[2] for r in self._requests], timeout_s, "reset")

    @property
    def done(self) -> bool:
        """Whether the current episode has ended (success, failure or its step limit)."""
        return self._snap["done"]

    @property
    def instruction(self) -> str:
        return self._snap["instruction"]

    @property
    def applied(self) -> list:
        """The 14-D target the station applied at each step of the current episode."""
        with self._cond:
            return list(self._applied)

    @property
    def step_count(self) -> int:
        return self._snap["t"]

    def measured(self) -> np.ndarray:
        """The 14-D measured state now (float64; no reading offset)."""
        with self._cond:
            arms = self._snap["arms"]
            return np.concatenate(
                [np.append(arms[s]["joint_pos"], arms[s]["gripper_pos"]) for s in SIDES]
            )

    def status(self) -> dict:
        """``{"done", "step", "seed", "episodes": [results]}`` of the current episode."""
        with self._cond:
            return {
                "done": self._snap["done"],
                "step": self._snap["t"],
                "seed": self.seed,
                "episodes": list(self.results),
            }

    # ---- faults -----------------------------------------------------------------------

    def freeze(self, side: str, on: bool = True) -> None:
        """Follower ``side`` stops answering (its calls block) until ``freeze(side, False)``;
        after ``damping_after_s`` frozen its arm stops where it is (the motors' watchdog)."""
        with self._cond:
            self._frozen[side] = bool(on)
            self._frozen_since[side] = self.clock() if on else None

    def offset_reading(self, side: str, offset=None) -> None:
        """Adds ``offset`` (7 values; None: none) to what follower ``side`` reports."""
        self._offset[side] = np.zeros(ARM_DOF) if offset is None else np.asarray(offset, float)

    def fail_camera(self, name: str, on: bool = True) -> None:
        """Camera ``name`` answers with an error until ``fail_camera(name, False)``."""
        (self._failed_cameras.add if on else self._failed_cameras.discard)(name)

    # ---- the simulation thread --------------------------------------------------------

    def _run(self) -> None:
        try:
            from robottt.sim import make  # the EGL context is made and used on this thread

            self._env = None
            env = make(
                self.task,
                seed=self.seed,
                cameras=self.cameras,
                image_size=self.image_size,
                **self.task_kwargs,
            )
            self._reset(env, self.seed)
            with self._cond:
                self._env = env
                self._cond.notify_all()
            self._loop(env)
        except BaseException as e:  # reported by start() or the test; the thread must not die loud
            self.error = e
            with self._cond:
                self._cond.notify_all()
        finally:
            if self._env is not None:
                self._env.close()

    def _reset(self, env, seed: int) -> None:
        obs, _ = env.reset(seed=seed)
        home = np.asarray(env.last_action, dtype=np.float64)
        with self._cond:
            self.seed = int(seed)
            self._target = {s: home[7 * k : 7 * k + 7].copy() for k, s in enumerate(SIDES)}
            self._pending = {s: False for s in SIDES}
            self._applied = []
            self._tick = 0
            self._done_at = None
            self._snapshot(env, obs, done=False)

    def _snapshot(self, env, obs: dict, done: bool) -> None:
        d, m = env.data, env.model
        arms = {}
        for side in SIDES:
            qadr, dadr = env._qadr[side], env._dadr[side]
            act = [env._act[f"{side}_joint{i + 1}"] for i in range(N_JOINTS)]
            finger = env._act[f"{side}_finger_left"]
            fdof = m.jnt_dofadr[m.joint(f"{side}_finger_left").id]
            arms[side] = {
                "joint_pos": d.qpos[qadr].astype(np.float64),
                "joint_vel": d.qvel[dadr].astype(np.float64),
                "joint_eff": d.actuator_force[act].astype(np.float64),
                "gripper_pos": np.array([env.gripper(side)], dtype=np.float64),
                "gripper_vel": np.array([d.qvel[fdof] / yam.GRIPPER_TRAVEL], dtype=np.float64),
                "gripper_eff": np.array([d.actuator_force[finger]], dtype=np.float64),
            }
        frames = {c: obs["images"][i].copy() for i, c in enumerate(self.cameras)}
        self._snap = {
            "arms": arms,
            "frames": frames,
            "done": done,
            "t": env.t,
            "instruction": env.instruction,
        }

    def _step(self, env) -> None:
        with self._cond:
            if self._snap["done"]:
                self._pending = {s: False for s in SIDES}
                return
            now = self.clock()
            for side in SIDES:
                since = self._frozen_since[side]
                if since is not None and now - since > self.damping_after_s:
                    # a stalled follower sends the motors nothing: past the firmware's watchdog
                    # they go to damping; here the arm stops where it is
                    self._target[side] = np.append(
                        self._snap["arms"][side]["joint_pos"],
                        self._snap["arms"][side]["gripper_pos"],
                    )
                    self._frozen_since[side] = None
                    self.damped[side] += 1
            action = np.concatenate([self._target[s] for s in SIDES])
            self._pending = {s: False for s in SIDES}
        obs, _, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        with self._cond:
            self._applied.append(np.asarray(info["applied_action"], dtype=np.float32))
            self._snapshot(env, obs, done)
            self._tick += 1
            if done:
                self._done_at = self.clock()
                self.results.append(
                    {
                        "seed": self.seed,
                        "success": bool(info["success"]),
                        "stages_completed": int(info["stages_completed"]),
                        "length": int(env.t),
                        # portal 3.8.3 cannot send an empty string: no failure is None
                        "failure": str(info.get("failure", "")) or None,
                    }
                )
            self._cond.notify_all()

    def _serve_requests(self, env) -> None:
        while True:
            with self._cond:
                if not self._requests:
                    return
                kind, arg, _ = self._requests[0]
            if kind == "reset":
                self._reset(env, arg)
            with self._cond:
                self._requests.pop(0)
                self._cond.notify_all()

    def _loop(self, env) -> None:
        period = 1.0 / self.rate_hz
        next_t = self.clock()
        while not self._stopping:
            self._serve_requests(env)
            if self.lockstep:
                with self._cond:
                    ready = all(self._pending.values()) or self._requests or self._stopping
                    if not ready:
                        self._cond.wait(0.05)
                        continue
                if all(self._pending.values()):
                    self._step(env)
                continue
            now = self.clock()
            if now < next_t:
                self.sleep(min(next_t - now, 0.05))
                continue
            if now - next_t > period:
                self.late_steps += 1  # this machine could not keep the station's clock
                next_t = now
            next_t += period
            if self.continuous and self._done_at is not None:
                if now - self._done_at >= self.reset_pause_s:
                    self._reset(env, self.seed + 1)
                continue
            self._step(env)

    # ---- the follower servers' methods (run on portal's worker threads) ---------------

    def _gate(self, side: str) -> None:
        """A frozen follower does not answer: the call waits until it is unfrozen."""
        while self._frozen[side] and not self._stopping:
            time.sleep(0.005)

    def _reading(self, side: str) -> dict:
        self._gate(side)
        with self._cond:
            arm = {k: v.copy() for k, v in self._snap["arms"][side].items()}
        arm["joint_pos"] = arm["joint_pos"] + self._offset[side][:N_JOINTS]
        arm["gripper_pos"] = arm["gripper_pos"] + self._offset[side][N_JOINTS:]
        q = np.append(arm["joint_pos"], arm["gripper_pos"])
        bad = limit_violations(np.append(q[:N_JOINTS], 0.5), I2RT_READING_MARGIN)
        if bad:  # as i2rt's MotorChainRobot: an error, not an answer
            raise RuntimeError(f"{side}: joint limit violation detected: {', '.join(bad)}")
        return arm

    def _num_dofs(self, side: str) -> int:
        self._gate(side)
        return ARM_DOF

    def _get_joint_pos(self, side: str) -> np.ndarray:
        arm = self._reading(side)
        return np.append(arm["joint_pos"], arm["gripper_pos"])

    def _get_observations(self, side: str) -> dict:
        return self._reading(side)

    def _command_joint_state(self, side: str, state: dict) -> None:
        key = "pos" if "pos" in state else "position"
        return self._command_joint_pos(side, state[key])

    def _command_joint_pos(self, side: str, q) -> None:
        self._gate(side)
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        with self._cond:
            step = self._snap["t"]
        if q.shape != (ARM_DOF,) or not np.all(np.isfinite(q)):
            why = f"not a finite 7-vector: {q.tolist()}"
        else:
            bad = limit_violations(q)
            why = "outside I2RT's joint limits: " + ", ".join(bad) if bad else ""
        if why:
            with self._cond:
                self.violations.append({"side": side, "step": step, "q": q.tolist(), "why": why})
            raise AssertionError(f"follower {side}: command {why}")
        with self._cond:
            self._target[side] = q.copy()
            self.commands[side] += 1
            if not self.lockstep:
                return None
            tick = self._tick
            self._pending[side] = True
            self._cond.notify_all()
            end = time.monotonic() + self.lockstep_timeout_s
            while self._tick == tick and not self._snap["done"] and not self._stopping:
                if time.monotonic() > end:
                    raise TimeoutError(f"follower {side}: lock-step: the other arm never came")
                self._cond.wait(0.1)
        return None

    def _get_frame(self, name: str) -> np.ndarray:
        if name in self._failed_cameras:
            raise RuntimeError(f"camera {name} failed (injected)")
        with self._cond:
            frames = self._snap["frames"]
        if name not in frames:
            raise KeyError(f"no camera {name!r}; the station renders {list(frames)}")
        return frames[name]

    def report(self) -> dict:
        """Counters for a summary: commands, refused commands, damping, late steps, episodes."""
        with self._cond:
            return {
                "commands": dict(self.commands),
                "violations": list(self.violations),
                "damped": dict(self.damped),
                "late_steps": self.late_steps,
                "episodes": list(self.results),
            }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m robottt.robots.sim_follower",
        description="Serve the MuJoCo station's arms as two I2RT followers over portal.",
    )
    p.add_argument("--task", default="reach-cued")
    p.add_argument("--task-kwargs", default="{}", help="JSON object of task arguments")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cameras", default="top", help="comma-separated station cameras")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--host", default="127.0.0.1", help="listen address (0.0.0.0: every one)")
    for k, v in DEFAULT_PORTS.items():
        p.add_argument(f"--{k}-port" if k != "cameras" else "--camera-port", type=int, default=v)
    p.add_argument("--rate", type=float, default=30.0, help="control steps per second")
    p.add_argument("--lockstep", action="store_true", help="step when both arms commanded")
    p.add_argument("--once", action="store_true", help="one episode, no automatic next seed")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: never)")
    p.add_argument("--report", default=None, help="write the counters as JSON here at exit")
    a = p.parse_args(argv)
    try:
        task_kwargs = json.loads(a.task_kwargs)
    except ValueError as e:
        p.error(f"--task-kwargs is not JSON: {e}")
    station = SimStation(
        a.task,
        task_kwargs=task_kwargs,
        seed=a.seed,
        cameras=[c for c in a.cameras.split(",") if c],
        image_size=a.image_size,
        lockstep=a.lockstep,
        rate_hz=a.rate,
        host=a.host,
        ports={"left": a.left_port, "right": a.right_port, "cameras": a.camera_port},
        continuous=not a.once and not a.lockstep,
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    station.start()
    print(f"sim_follower: ready {json.dumps(station.addresses)}", flush=True)
    end = time.monotonic() + a.seconds if a.seconds > 0 else float("inf")
    while not stop.wait(0.2) and time.monotonic() < end and station.error is None:
        pass
    station.stop()
    rep = station.report()
    if a.report:
        with open(a.report, "w") as f:
            json.dump(rep, f, indent=1)
    print(
        f"sim_follower: commands={rep['commands']} violations={len(rep['violations'])} "
        f"damped={rep['damped']} late_steps={rep['late_steps']} episodes={len(rep['episodes'])}",
        file=sys.stderr,
    )
    if station.error is not None:
        print(f"sim_follower: the simulation failed: {station.error!r}", file=sys.stderr)
        return 1
    return 3 if rep["violations"] else 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
