"""The bimanual YAM bridge: two I2RT follower arms over portal, cameras, a policy, 30 Hz.

``python -m robottt.robots.yam --config bridge.toml`` (docs/robots.md has the config
reference). Each control tick (every 1/``rate_hz`` s on the clock passed in):

1. **read** both followers (``get_observations`` or ``get_joint_pos``; asked together, each
   answer awaited until ``read_timeout_ms`` after the tick's start) and check each reading
   against I2RT's joint limits (``reading_tolerance``);
2. **grab** every camera (``camera_timeout_ms`` each), fitted to the policy's image size;
3. **step** the policy with ``{images, state, instruction, is_first}`` — the station's
   observation: ``state`` is left joints 1–6 (rad), left gripper, right joints, right gripper
   — in process (the Rust engine or PyTorch) or through ``robottt-serve``; its answer must be
   in by ``policy_deadline_ms`` after the tick's start;
4. **execute** the chunk as the in-process rollout does (:class:`ChunkExecutor`: row ``k`` of
   the chunk adopted at the last re-plan, a new chunk adopted every ``execute`` steps, the
   policy stepped at every tick);
5. **command** each arm through :func:`~robottt.robots.safety.safe_command` (speed,
   tracking error, I2RT's joint limits, gripper in [0, 1]) with ``command_joint_pos``.

A tick that cannot act — a follower that did not answer or answered wrongly, a reading out
of the limits, a camera that failed, a daemon hold, a policy past its deadline or failing —
is a **hold**: no policy step, each answering arm commanded its last safe command again, the
chunk dropped (the next answer is adopted from its row 0), and an event counted, logged and
listed in the summary. A follower failing for ``follower_lost_ms`` is *lost*: it is no longer
commanded, and the episode stops (``on_follower_loss = "stop"``) or holds the other arm and
waits for it (``"hold"``). ``max_hold_s`` of holds in a row stop the episode. Nothing the arms,
the cameras or the policy send makes the bridge raise.

Library code reads time only through the ``clock`` (s) and ``sleep`` passed in.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from robottt.robots.cameras import (
    RESIZE_MODES,
    Camera,
    FilesCamera,
    OpenCVCamera,
    SimCamera,
    fit,
)
from robottt.robots.errors import (
    BridgeError,
    CameraError,
    ConfigError,
    FollowerError,
    FollowerTimeout,
    PolicyError,
)
from robottt.robots.follower import READ_METHODS, Follower, parse_address
from robottt.robots.safety import ARM_DOF, SafetyLimits, reading_problem, safe_command
from robottt.rollout.runner import ChunkExecutor
from robottt.sched import MAX_PRIORITY, RealtimeError, realtime

log = logging.getLogger("robottt.robots.yam")

SIDES = ("left", "right")
POLICY_KINDS = ("engine", "torch", "daemon", "null")
CAMERA_SOURCES = ("opencv", "files", "sim")
LOSS_ACTIONS = ("stop", "hold")
#: How long before the next tick's slot the wait for acknowledgements ends (s).
SETTLE_MARGIN_S = 1e-3
#: Event kinds (each counted in the summary).
EVENT_KINDS = (
    "daemon_hold",
    "deadline_miss",
    "policy_error",
    "follower_timeout",
    "follower_error",
    "follower_lost",
    "follower_back",
    "reading_out_of_limits",
    "camera_failure",
    "overrun",
)


# ---- configuration ------------------------------------------------------------------------


@dataclass(frozen=True)
class FollowerConfig:
    """One follower arm: ``address`` (``host:port``) and the read method."""

    address: str
    read: str = "get_observations"


@dataclass(frozen=True)
class CameraConfig:
    """One camera, named as in the checkpoint. ``source``: ``opencv`` (``device``, optional
    ``width``/``height``/``fps``), ``files`` (``path``, ``loop``) or ``sim`` (``address`` of the
    station's camera server, ``camera``: the station's camera name, default ``name``)."""

    name: str
    source: str
    device: object = None
    path: Optional[str] = None
    address: Optional[str] = None
    camera: Optional[str] = None
    width: Optional[int] = None
    height: Optional[int] = None
    fps: Optional[float] = None
    loop: bool = True
    resize: str = "squash"


@dataclass(frozen=True)
class PolicySpec:
    """Where the actions come from. ``kind``: ``engine`` (Rust, in process), ``torch`` (in
    process), ``daemon`` (``robottt-serve`` serving ``robot``) or ``null`` (the measured state
    over the whole chunk: a transport and timing check, the arms stay where they are)."""

    kind: str = "engine"
    checkpoint: Optional[str] = None
    execute: int = 1
    seed: int = 0
    robot: str = "yam-bimanual"
    spin_us: float = 200.0
    horizon: int = 16  # null policy only
    image_size: int = 64  # null policy only


@dataclass(frozen=True)
class BridgeConfig:
    """The whole bridge configuration (times in ms unless the name says s)."""

    left: FollowerConfig
    right: FollowerConfig
    cameras: Tuple[CameraConfig, ...] = ()
    policy: PolicySpec = field(default_factory=PolicySpec)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    rate_hz: float = 30.0
    instruction: Optional[str] = None
    read_timeout_ms: float = 10.0
    command_timeout_ms: float = 25.0
    command_phase_ms: float = 0.0
    realtime_priority: int = 0
    camera_timeout_ms: float = 15.0
    policy_deadline_ms: float = 25.0
    connect_timeout_s: float = 10.0
    follower_lost_ms: float = 300.0
    on_follower_loss: str = "stop"
    max_hold_s: float = 2.0
    episode_steps: int = 900
    episodes: int = 1
    pause_s: float = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @classmethod
    def load(cls, path) -> "BridgeConfig":
        """Reads a TOML file (see docs/robots.md); :class:`ConfigError` naming the problem."""
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"bridge config {p} does not exist")
        try:
            import tomllib
        except ImportError:  # Python < 3.11
            import tomli as tomllib
        try:
            d = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"bridge config {p}: not valid TOML: {e}") from None
        return cls.from_dict(d, where=f"bridge config {p}")

    @classmethod
    def from_dict(cls, d: dict, where: str = "bridge config") -> "BridgeConfig":
        """The config from a TOML-shaped dict (tables ``followers``, ``timing``, ``limits``,
        ``faults``, ``policy``, ``episode``, array ``cameras``)."""
        _known(d, _TOP | set(_TABLES), where)
        kw: dict = {}
        for key, (kind, lo) in _TOP_SPEC.items():
            if key in d:
                kw[key] = _value(d[key], kind, lo, f"{where}: {key}")
        for table, spec in _TABLES.items():
            sub = d.get(table, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"{where}: [{table}] must be a table")
            _known(sub, set(spec), f"{where}: [{table}]")
            for key, (attr, kind, lo) in spec.items():
                if key in sub:
                    kw[attr] = _value(sub[key], kind, lo, f"{where}: [{table}] {key}")
        kw.update(_followers(d.get("followers"), where))
        kw["cameras"] = tuple(_camera(c, i, where) for i, c in enumerate(d.get("cameras", [])))
        kw["policy"] = _policy(d.get("policy", {}), where)
        lim = {k: kw.pop(k) for k in [f.name for f in fields(SafetyLimits)] if k in kw}
        try:
            kw["limits"] = SafetyLimits(**lim)
        except ValueError as e:
            raise ConfigError(f"{where}: [limits] {e}") from None
        cfg = cls(**kw)
        cfg.check(where)
        return cfg

    def check(self, where: str = "bridge config") -> None:
        """Cross-field checks: distinct camera names, a loss action, a checkpoint when needed."""
        if self.on_follower_loss not in LOSS_ACTIONS:
            raise ConfigError(
                f"{where}: [faults] on_follower_loss must be one of {LOSS_ACTIONS}, "
                f"got {self.on_follower_loss!r}"
            )
        if self.realtime_priority > MAX_PRIORITY:
            raise ConfigError(
                f"{where}: [timing] realtime_priority must be 0 (off) or 1..{MAX_PRIORITY}, "
                f"got {self.realtime_priority}"
            )
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"{where}: camera names repeat: {names}")
        if self.policy.kind != "null" and not self.policy.checkpoint:
            raise ConfigError(
                f"{where}: [policy] checkpoint is required for kind {self.policy.kind!r}"
            )
        if self.policy.kind != "null" and not self.cameras:
            raise ConfigError(f"{where}: no [[cameras]]; the policy needs its cameras")


_NUM, _INT, _STR, _BOOL = "number", "integer", "string", "boolean"
_TOP_SPEC = {"rate_hz": (_NUM, 0.0), "instruction": (_STR, None)}
_TOP = set(_TOP_SPEC) | {"followers", "cameras", "policy"}
# table -> key -> (BridgeConfig field, kind, lower bound: > for 0.0, >= otherwise)
_TABLES = {
    "timing": {
        "read_timeout_ms": ("read_timeout_ms", _NUM, 0.0),
        "command_timeout_ms": ("command_timeout_ms", _NUM, 0.0),
        "command_phase_ms": ("command_phase_ms", _NUM, -1.0),
        "realtime_priority": ("realtime_priority", _INT, -1.0),
        "camera_timeout_ms": ("camera_timeout_ms", _NUM, 0.0),
        "policy_deadline_ms": ("policy_deadline_ms", _NUM, 0.0),
        "connect_timeout_s": ("connect_timeout_s", _NUM, 0.0),
    },
    "limits": {
        "max_joint_speed": ("max_joint_speed", _NUM, 0.0),
        "max_gripper_speed": ("max_gripper_speed", _NUM, 0.0),
        "max_tracking_error": ("max_tracking_error", _NUM, 0.0),
        "reading_tolerance": ("reading_tolerance", _NUM, -1.0),
    },
    "faults": {
        "follower_lost_ms": ("follower_lost_ms", _NUM, 0.0),
        "on_follower_loss": ("on_follower_loss", _STR, None),
        "max_hold_s": ("max_hold_s", _NUM, -1.0),
    },
    "episode": {
        "steps": ("episode_steps", _INT, 1),
        "count": ("episodes", _INT, 1),
        "pause_s": ("pause_s", _NUM, -1.0),
    },
}
_POLICY_SPEC = {
    "kind": (_STR, None),
    "checkpoint": (_STR, None),
    "execute": (_INT, 1),
    "seed": (_INT, 0),
    "robot": (_STR, None),
    "spin_us": (_NUM, -1.0),
    "horizon": (_INT, 1),
    "image_size": (_INT, 16),
}
_CAMERA_SPEC = {
    "name": (_STR, None),
    "source": (_STR, None),
    "device": (None, None),
    "path": (_STR, None),
    "address": (_STR, None),
    "camera": (_STR, None),
    "width": (_INT, 1),
    "height": (_INT, 1),
    "fps": (_NUM, 0.0),
    "loop": (_BOOL, None),
    "resize": (_STR, None),
}


def _known(d: dict, known: set, where: str) -> None:
    unknown = set(d) - known
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(known)})")


def _value(v, kind, lo, where: str):
    """``v`` checked against ``kind`` and a lower bound (0.0: > 0; other numbers: >= lo, with
    -1.0 meaning >= 0)."""
    if kind is None:
        return v
    if kind == _BOOL:
        if not isinstance(v, bool):
            raise ConfigError(f"{where} must be true or false, got {v!r}")
        return v
    if kind == _STR:
        if not isinstance(v, str):
            raise ConfigError(f"{where} must be a string, got {v!r}")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where} must be a finite {kind}, got {v!r}")
    if kind == _INT and not isinstance(v, int):
        raise ConfigError(f"{where} must be an integer, got {v!r}")
    if lo == 0.0 and not v > 0:
        raise ConfigError(f"{where} must be positive, got {v!r}")
    if lo == -1.0 and v < 0:
        raise ConfigError(f"{where} must be >= 0, got {v!r}")
    if kind == _INT and lo is not None and v < lo:
        raise ConfigError(f"{where} must be >= {lo}, got {v!r}")
    return v


def _followers(d, where: str) -> dict:
    if not isinstance(d, dict):
        raise ConfigError(
            f"{where}: no [followers] table (left and right, e.g. "
            'left = {{ address = "127.0.0.1:1235" }})'
        )
    _known(d, set(SIDES), f"{where}: [followers]")
    out = {}
    for side in SIDES:
        f = d.get(side)
        if not isinstance(f, dict):
            raise ConfigError(f"{where}: [followers] {side} is missing (a table with address)")
        _known(f, {"address", "read"}, f"{where}: [followers.{side}]")
        if "address" not in f:
            raise ConfigError(f"{where}: [followers.{side}] has no address ('host:port')")
        parse_address(f["address"], f"{where}: [followers.{side}] address")
        read = f.get("read", "get_observations")
        if read not in READ_METHODS:
            raise ConfigError(
                f"{where}: [followers.{side}] read must be one of {READ_METHODS}, got {read!r}"
            )
        out[side] = FollowerConfig(f["address"], read)
    if out["left"].address == out["right"].address:
        raise ConfigError(f"{where}: left and right followers have the same address")
    return out


def _camera(c, i: int, where: str) -> CameraConfig:
    here = f"{where}: [[cameras]] #{i + 1}"
    if not isinstance(c, dict):
        raise ConfigError(f"{here} must be a table")
    _known(c, set(_CAMERA_SPEC), here)
    kw = {k: _value(c[k], *_CAMERA_SPEC[k], f"{here} {k}") for k in c}
    for key in ("name", "source"):
        if key not in kw:
            raise ConfigError(f"{here} has no {key}")
    need = {"opencv": "device", "files": "path", "sim": "address"}
    if kw["source"] not in CAMERA_SOURCES:
        raise ConfigError(f"{here} source must be one of {CAMERA_SOURCES}, got {kw['source']!r}")
    if need[kw["source"]] not in kw:
        raise ConfigError(f"{here} ({kw['source']}) needs {need[kw['source']]}")
    if kw["source"] == "sim":
        parse_address(kw["address"], f"{here} address")
    if kw.get("resize", "squash") not in RESIZE_MODES:
        raise ConfigError(f"{here} resize must be one of {RESIZE_MODES}, got {kw['resize']!r}")
    return CameraConfig(**kw)


def _policy(d, where: str) -> PolicySpec:
    here = f"{where}: [policy]"
    if not isinstance(d, dict):
        raise ConfigError(f"{here} must be a table")
    _known(d, set(_POLICY_SPEC), here)
    kw = {k: _value(d[k], *_POLICY_SPEC[k], f"{here} {k}") for k in d}
    if kw.get("kind", "engine") not in POLICY_KINDS:
        raise ConfigError(f"{here} kind must be one of {POLICY_KINDS}, got {kw['kind']!r}")
    return PolicySpec(**kw)


# ---- policies -----------------------------------------------------------------------------


@dataclass
class Answer:
    """A policy's answer to one observation: a chunk ``[H, 14]`` or why it holds."""

    chunk: Optional[np.ndarray] = None
    hold: Optional[str] = None  # an event kind
    detail: str = ""


class DriverPolicy:
    """A :mod:`robottt.rollout.drivers` driver (``rust`` engine or ``torch``) in process,
    seeded and reset per episode exactly as :func:`robottt.rollout.runner.run_episode` does."""

    def __init__(self, driver):
        self.driver = driver
        self.horizon = int(driver.horizon)

    def begin_episode(self, seed: int) -> None:
        if hasattr(self.driver, "seed"):
            self.driver.seed(seed)
        self.driver.reset()

    def step(self, obs: dict, timeout_s: float) -> Answer:
        try:
            return Answer(np.asarray(self.driver.step(obs), dtype=np.float32))
        except Exception as e:  # the engine's ObservationError, a torch error: hold, not crash
            return Answer(None, "policy_error", f"{type(e).__name__}: {e}")

    def close(self) -> None:
        self.driver.close()


class DaemonPolicy:
    """``robottt-serve`` through :class:`robottt.client.RobotClient`: its guarded chunk, or a
    hold with the daemon's reason; no answer within the deadline is a deadline miss."""

    def __init__(self, robot: str, horizon: int, spin_us: float = 200.0):
        from robottt.client import RobotClient

        self.client = RobotClient(robot, timeout=5.0, spin_us=spin_us)
        self.horizon = int(horizon)
        try:
            self.client.stats()
        except Exception as e:  # DaemonTimeout: no daemon serving this robot
            self.client.close()
            raise PolicyError(
                f"robottt-serve is not answering for robot {robot!r} ({e}); start it with "
                "the checkpoint first (docs/serve.md)"
            ) from None

    def begin_episode(self, seed: int) -> None:
        self.client.timeout = 5.0
        self.client.reset(seed=seed)

    def step(self, obs: dict, timeout_s: float) -> Answer:
        from robottt.client import DaemonTimeout

        self.client.timeout = max(timeout_s, 1e-4)
        try:
            reply = self.client.send(obs)
        except DaemonTimeout as e:
            return Answer(None, "deadline_miss", str(e))
        except Exception as e:  # a malformed answer, an observation the client refuses
            return Answer(None, "policy_error", f"{type(e).__name__}: {e}")
        if reply.ok:
            return Answer(np.asarray(reply.chunk, dtype=np.float32))
        return Answer(None, "daemon_hold", reply.reason_name)

    def close(self) -> None:
        self.client.close()


class NullPolicy:
    """The measured state over the whole chunk (the daemon's ``--policy null``): no model."""

    def __init__(self, horizon: int = 16):
        self.horizon = int(horizon)

    def begin_episode(self, seed: int) -> None:
        pass

    def step(self, obs: dict, timeout_s: float) -> Answer:
        state = np.asarray(obs["state"], dtype=np.float32)
        return Answer(np.repeat(state[None], self.horizon, axis=0))

    def close(self) -> None:
        pass


def make_policy(spec: PolicySpec):
    """The policy of ``spec`` and the checkpoint's facts (``camera_names``, ``image_size``,
    ``instruction``); :class:`PolicyError` if it cannot be had."""
    if spec.kind == "null":
        return NullPolicy(spec.horizon), {
            "camera_names": None,
            "image_size": spec.image_size,
            "instruction": "",
        }
    from robottt.rollout.drivers import DriverUnavailable, checkpoint_info, make_driver

    try:
        info = checkpoint_info(spec.checkpoint)
    except ValueError as e:
        raise PolicyError(str(e)) from None
    facts = {
        "camera_names": list(info["camera_names"]),
        "image_size": int(info["config"]["image_size"]),
        "instruction": info["instruction"] or "",
    }
    if int(info["config"]["action_dim"]) != 2 * ARM_DOF:
        raise PolicyError(
            f"checkpoint {spec.checkpoint}: action_dim {info['config']['action_dim']}, the "
            f"bimanual YAM needs {2 * ARM_DOF}"
        )
    if spec.kind == "daemon":
        return DaemonPolicy(spec.robot, info["config"]["horizon"], spec.spin_us), facts
    try:
        engine = "rust" if spec.kind == "engine" else "torch"
        return DriverPolicy(make_driver(spec.checkpoint, engine=engine, seed=spec.seed)), facts
    except DriverUnavailable as e:
        raise PolicyError(str(e)) from None


def make_camera(c: CameraConfig) -> Camera:
    if c.source == "opencv":
        return OpenCVCamera(c.name, c.device, c.width, c.height, c.fps)
    if c.source == "files":
        return FilesCamera(c.name, c.path, loop=c.loop)
    return SimCamera(c.name, c.address, c.camera)


# ---- the control loop ---------------------------------------------------------------------


@dataclass
class Event:
    """A fault: the tick it happened at, its kind (:data:`EVENT_KINDS`), the arm or camera."""

    step: int
    t: float
    kind: str
    detail: str
    where: Optional[str] = None


@dataclass
class Tick:
    """What one control tick did (kept in :attr:`Bridge.ticks` when ``keep_ticks``)."""

    step: int
    t: float
    hold: Optional[str] = None
    action: Optional[np.ndarray] = None  # the chunk row executed (float32 [14])
    chunk: Optional[np.ndarray] = None
    commands: Dict[str, Optional[np.ndarray]] = field(default_factory=dict)
    sent_at: Dict[str, float] = field(default_factory=dict)
    sense_s: float = 0.0  # tick start → both readings and every frame in
    policy_s: float = 0.0  # the policy's step
    work_s: float = 0.0  # tick start → both commands sent


class Bridge:
    """The control loop (module docstring). ``followers``: ``{"left", "right"}`` →
    :class:`Follower`; ``cameras`` in the policy's order; ``policy`` with ``begin_episode``,
    ``step``, ``horizon``; ``image_size`` and ``instruction`` of the observations; ``clock``
    (s) and ``sleep`` are the only time the loop reads."""

    def __init__(
        self,
        config: BridgeConfig,
        followers: Dict[str, Follower],
        cameras: Sequence[Camera],
        policy,
        *,
        image_size: int,
        instruction: str,
        camera_resize: Optional[Sequence[str]] = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        keep_ticks: bool = True,
    ):
        self.cfg, self.followers, self.cameras, self.policy = config, followers, cameras, policy
        self.image_size, self.instruction = int(image_size), instruction
        self.camera_resize = list(camera_resize or ["squash"] * len(cameras))
        self.clock, self.sleep, self.keep_ticks = clock, sleep, keep_ticks
        self.events: List[Event] = []
        self.counts: Dict[str, int] = {k: 0 for k in EVENT_KINDS}
        self.ticks: List[Tick] = []
        self.episodes: List[dict] = []
        self._period_log: Dict[str, List[float]] = {s: [] for s in SIDES}
        self._work: List[float] = []
        self._phases: Dict[str, List[float]] = {"sense": [], "policy": []}
        self._clamped = {s: 0 for s in SIDES}
        self._sent = {s: 0 for s in SIDES}
        self._policy_steps = 0
        self._holds = 0
        self._last_log: Dict[tuple, float] = {}
        self._suppressed: Dict[tuple, int] = {}

    # ---- lifetime -------------------------------------------------------------------

    def connect(self) -> None:
        """Connects to both followers and opens every camera (:class:`BridgeError` if not);
        checks that the OS grants ``realtime_priority``, before anything moves."""
        try:
            with realtime(self.cfg.realtime_priority):
                pass
        except RealtimeError as e:
            raise ConfigError(f"[timing] realtime_priority: {e}") from None
        for side in SIDES:
            self.followers[side].connect(self.cfg.connect_timeout_s)
        for cam in self.cameras:
            cam.open(self.cfg.connect_timeout_s)

    def close(self) -> None:
        for cam in self.cameras:
            cam.close()
        for f in self.followers.values():
            f.close()
        self.policy.close()

    # ---- events ---------------------------------------------------------------------

    def _event(self, step: int, kind: str, detail: str, where: Optional[str] = None) -> None:
        now = self.clock()
        self.counts[kind] += 1
        if len(self.events) < 10_000:  # counts stay exact; the list is bounded
            self.events.append(Event(step, now, kind, detail, where))
        key = (kind, where)
        if now - self._last_log.get(key, -math.inf) >= 1.0:  # at most one line per second each
            more = self._suppressed.pop(key, 0)
            tail = f" (+{more} more like it since the last line)" if more else ""
            log.warning(
                "step %d: %s%s: %s%s", step, kind, f" [{where}]" if where else "", detail, tail
            )
            self._last_log[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1

    # ---- one tick -------------------------------------------------------------------

    def _read(
        self, step: int, t0: float, live: Dict[str, bool], cameras: bool = True
    ) -> Dict[str, Optional[np.ndarray]]:
        """Both followers' readings (None where the follower failed or the reading is bad),
        the cameras asked at the same time (``cameras``; their frames are :meth:`_grab`'s)."""
        for side in SIDES:
            self.followers[side].start_read()
        for cam in self.cameras if cameras else ():
            try:
                cam.start()
            except CameraError:  # reported by the read that follows
                pass
        timeout = self.cfg.read_timeout_ms * 1e-3
        out: Dict[str, Optional[np.ndarray]] = {}
        for side in SIDES:
            out[side] = None
            try:
                q = self.followers[side].finish_read(timeout - (self.clock() - t0))
            except FollowerError as e:
                kind = "follower_timeout" if isinstance(e, FollowerTimeout) else "follower_error"
                if live[side]:  # a lost follower's silence was reported when it was lost
                    self._event(step, kind, str(e), side)
                continue
            problem = reading_problem(q, self.cfg.limits.reading_tolerance)
            if problem is not None:
                self._event(step, "reading_out_of_limits", problem, side)
                continue
            out[side] = q
        return out

    def _grab(self, step: int, t0: float) -> Optional[np.ndarray]:
        """The cameras' frames ``[n, S, S, 3]``, or None after a camera failure."""
        frames, failed = [], False
        timeout = self.cfg.camera_timeout_ms * 1e-3
        for cam, mode in zip(self.cameras, self.camera_resize):
            try:
                frame = cam.read(timeout - (self.clock() - t0))
                frames.append(fit(frame, self.image_size, mode))
            except CameraError as e:
                self._event(step, "camera_failure", str(e), cam.name)
                failed = True
        if failed:
            return None
        if not frames:
            return np.zeros((0, self.image_size, self.image_size, 3), np.uint8)
        return np.stack(frames)

    def _decide(self, step: int, t0: float, readings: dict, ep: dict) -> Tick:
        """Reads are in: the cameras, the policy, the chunk row; or a hold and why."""
        tick = Tick(step, t0)
        images = self._grab(step, t0)
        tick.sense_s = self.clock() - t0
        if any(q is None for q in readings.values()):
            tick.hold = "follower"
            return tick
        if images is None:
            tick.hold = "camera_failure"
            return tick
        obs = {
            "images": images,
            "state": np.concatenate([readings[s] for s in SIDES]).astype(np.float32),
            "instruction": self.instruction,
            "is_first": ep["first"],
            "context_only": False,
        }
        deadline = self.cfg.policy_deadline_ms * 1e-3
        t_policy = self.clock()
        answer = self.policy.step(obs, deadline - (t_policy - t0))
        tick.policy_s = self.clock() - t_policy
        late = self.clock() - t0 > deadline
        self._phases["sense"].append(tick.sense_s)
        self._phases["policy"].append(tick.policy_s)
        self._policy_steps += 1
        ep["first"] = False
        if answer.chunk is not None and late:
            answer = Answer(None, "deadline_miss", f"answer after {deadline * 1e3:.1f} ms")
        if answer.chunk is None:
            self._event(step, answer.hold or "policy_error", answer.detail)
            tick.hold = answer.hold or "policy_error"
            return tick
        tick.chunk = answer.chunk
        tick.action = ep["executor"].offer(answer.chunk)
        return tick

    def _settle(self, step: int, ep: dict, until: Optional[float] = None) -> None:
        """Takes the acknowledgements of the last commands, each awaited until
        ``command_timeout_ms`` after it was sent but not past ``until`` (the next tick's
        slot): one still within its timeout then is taken by a later settle, so that a slow
        acknowledgement never delays a tick (while it is out, that arm's next command is not
        sent: at most one call per method in flight, robottt.robots.follower)."""
        timeout = self.cfg.command_timeout_ms * 1e-3
        for side in SIDES:
            sent_at = ep["unacked"].get(side)
            if sent_at is None:
                continue
            end = sent_at + timeout
            limit = end if until is None else min(end, until)
            follower = self.followers[side]
            if not follower.command_answered(limit - self.clock()) and limit < end:
                continue
            del ep["unacked"][side]
            try:
                follower.finish_command(end - self.clock())
            except FollowerTimeout as e:
                self._event(step, "follower_timeout", str(e), side)
            except FollowerError as e:
                self._event(step, "follower_error", str(e), side)

    def _command(self, tick: Tick, readings: dict, ep: dict, due: float) -> None:
        """Sends each live arm its safe command (the last one again on a hold), at
        ``command_phase_ms`` after the tick's slot (``due``) when the tick is done before."""
        dt = self.cfg.period_s
        wait = due + self.cfg.command_phase_ms * 1e-3 - self.clock()
        if wait > 0:
            self.sleep(wait)
        for k, side in enumerate(SIDES):
            if not ep["live"][side]:
                continue
            prev = ep["last_cmd"][side]
            target = prev if tick.action is None else tick.action[7 * k : 7 * k + 7]
            cmd, changed = safe_command(target, prev, readings.get(side), self.cfg.limits, dt)
            self._clamped[side] += int(changed and tick.action is not None)
            ep["last_cmd"][side] = cmd
            tick.commands[side] = cmd
            sent = self.followers[side].start_command(cmd)
            now = self.clock()
            ep["unacked"][side] = now  # settled next tick: an ack, or the error of not sending
            if sent:
                tick.sent_at[side] = now
                self._sent[side] += 1
                self._period_log[side].append(now)

    def _liveness(self, step: int, now: float, readings: dict, ep: dict) -> Optional[str]:
        """Updates which followers are lost or back; why the episode must stop, or None."""
        lost_after = self.cfg.follower_lost_ms * 1e-3
        for side in SIDES:
            if readings[side] is not None:
                if not ep["live"][side]:
                    self._event(step, "follower_back", "answering again", side)
                    ep["live"][side] = True
                    ep["last_cmd"][side] = readings[side]  # it may have moved while lost
                ep["failing_since"][side] = None
                continue
            since = ep["failing_since"][side]
            if since is None:
                ep["failing_since"][side] = now
            elif ep["live"][side] and now - since >= lost_after:
                ep["live"][side] = False
                self._event(
                    step, "follower_lost", f"no good reading for {(now - since) * 1e3:.0f} ms", side
                )
                if self.cfg.on_follower_loss == "stop":
                    return f"follower {side} lost"
        return None

    # ---- episodes -------------------------------------------------------------------

    def _begin(self, seed: int) -> Optional[dict]:
        """The episode's start: both arms read (within ``connect_timeout_s``), the policy
        reset and seeded; None (and events) when an arm gives no good reading or the
        policy cannot start an episode."""
        end = self.clock() + self.cfg.connect_timeout_s
        readings: Dict[str, Optional[np.ndarray]] = {s: None for s in SIDES}
        while True:
            t0 = self.clock()
            got = self._read(-1, t0, {s: readings[s] is None for s in SIDES}, cameras=False)
            readings = {s: readings[s] if readings[s] is not None else got[s] for s in SIDES}
            if all(q is not None for q in readings.values()):
                break
            if self.clock() >= end:
                return None
            self.sleep(self.cfg.period_s)
        try:
            self.policy.begin_episode(seed)
        except Exception as e:  # the daemon not answering a reset: no episode, no crash
            self._event(-1, "policy_error", f"episode start: {type(e).__name__}: {e}")
            return None
        return {
            "first": True,
            "executor": ChunkExecutor(self.cfg.policy.execute, self.policy.horizon),
            "last_cmd": {s: readings[s] for s in SIDES},
            "live": {s: True for s in SIDES},
            "failing_since": {s: None for s in SIDES},
            "hold_since": None,
            "unacked": {},
        }

    def run_episode(
        self,
        seed: Optional[int] = None,
        steps: Optional[int] = None,
        stop: Optional[Callable[[], bool]] = None,
        on_tick: Optional[Callable[[int], None]] = None,
    ) -> dict:
        """One episode of at most ``steps`` ticks (default ``episode_steps``), ended early by
        ``stop()`` (checked before each tick), a lost follower or too long a hold; Ctrl-C ends
        it too. ``on_tick(step)`` runs at each tick's start (tests inject faults there).
        Returns the episode's summary (also appended to :attr:`episodes`)."""
        seed = self.cfg.policy.seed if seed is None else int(seed)
        steps = self.cfg.episode_steps if steps is None else int(steps)
        counts0, holds0 = dict(self.counts), self._holds
        ep = self._begin(seed)
        status, n = "done", 0
        if ep is None:
            status = "stopped: could not start (no good reading from both arms, or the policy)"
        period, t_start = self.cfg.period_s, self.clock()
        slot, due = 0, t_start
        try:
            with realtime(self.cfg.realtime_priority if ep is not None else 0):
                while ep is not None and n < steps:
                    if stop is not None and stop():
                        break
                    if on_tick is not None:
                        on_tick(n)
                    why = self._tick(n, ep, due)
                    n += 1
                    if why is not None:
                        status = f"stopped: {why}"
                        break
                    slot, due = self._wait_next(n, slot, t_start, period, ep)
        except KeyboardInterrupt:
            status = "interrupted"
        except RealtimeError as e:  # connect() checks it; a bridge run without connect() may not
            status = f"stopped: could not start ({e})"
        if ep is not None:
            self._settle(n, ep)  # the last commands' acknowledgements
        result = {
            "seed": seed,
            "steps": n,
            "status": status,
            "holds": self._holds - holds0,
            "events": {
                k: self.counts[k] - counts0[k] for k in EVENT_KINDS if self.counts[k] > counts0[k]
            },
        }
        self.episodes.append(result)
        log.info("episode seed %d: %s after %d steps, %d holds", seed, status, n, result["holds"])
        return result

    def _tick(self, n: int, ep: dict, due: float) -> Optional[str]:
        t0 = self.clock()
        readings = self._read(n, t0, ep["live"])
        why = self._liveness(n, t0, readings, ep)
        if why is not None:
            return why
        tick = self._decide(n, t0, readings, ep)
        if tick.hold is not None:
            self._holds += 1
            ep["executor"].reset()  # the next answer starts from its row 0
            ep["hold_since"] = t0 if ep["hold_since"] is None else ep["hold_since"]
        else:
            ep["hold_since"] = None
        self._command(tick, readings, ep, due)
        tick.work_s = self.clock() - t0
        self._work.append(tick.work_s)
        if self.keep_ticks:
            self.ticks.append(tick)
        held = ep["hold_since"]
        if self.cfg.max_hold_s > 0 and held is not None and t0 - held >= self.cfg.max_hold_s:
            return f"held for {t0 - held:.2f} s ({tick.hold})"
        return None

    def _wait_next(
        self, n: int, slot: int, t_start: float, period: float, ep: dict
    ) -> Tuple[int, float]:
        """Takes the commands' acknowledgements that come before the next tick's slot, then
        sleeps until it; an overrun skips the slots it missed. Returns the slot and its time."""
        slot += 1
        due = t_start + slot * period
        # the last tick's commands are in before stop() is asked; the wait ends SETTLE_MARGIN_S
        # before the slot, the most a wake-up was seen to take (docs/robots.md, "Timing")
        self._settle(n, ep, until=due - SETTLE_MARGIN_S)
        now = self.clock()
        if now > due:
            missed = int((now - due) // period) + 1
            self._event(n, "overrun", f"tick work ran {((now - due) * 1e3):.1f} ms past its slot")
            slot += missed
            due = t_start + slot * period
        self.sleep(max(0.0, due - now))
        return slot, due

    # ---- the summary ----------------------------------------------------------------

    def summary(self) -> dict:
        """Everything counted so far: ticks, holds, events by kind, clamped commands, the
        period between successive commands (ms) and its jitter against 1/``rate_hz``, and
        the time (ms) each tick took to its commands (``tick_work_ms``: the end-to-end step),
        to sense (readings and frames in) and in the policy (ticks that reached it)."""
        period_ms = self.cfg.period_s * 1e3
        jitter, periods = [], []
        for side in SIDES:
            d = np.diff(np.asarray(self._period_log[side])) * 1e3
            periods.append(d)
            jitter.append(np.abs(d - period_ms))
        periods_all, jitter_all = np.concatenate(periods), np.concatenate(jitter)
        return {
            "episodes": list(self.episodes),
            "ticks": len(self._work),
            "policy_steps": self._policy_steps,
            "holds": self._holds,
            "events": {k: v for k, v in self.counts.items() if v},
            "commands_sent": dict(self._sent),
            "clamped_commands": dict(self._clamped),
            "command_period_ms": _stats(periods_all),
            "command_jitter_ms": _stats(jitter_all),
            "tick_work_ms": _stats(np.asarray(self._work) * 1e3),
            "sense_ms": _stats(np.asarray(self._phases["sense"]) * 1e3),
            "policy_ms": _stats(np.asarray(self._phases["policy"]) * 1e3),
            "missed_deadlines": self.counts["overrun"] + self.counts["deadline_miss"],
        }


def _stats(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }


def build(config: BridgeConfig, clock=time.monotonic, sleep=time.sleep, **kw) -> Bridge:
    """The bridge of ``config``: the policy (and its checkpoint's cameras, image size and
    instruction), the followers and the cameras in the checkpoint's order; not connected."""
    policy, facts = make_policy(config.policy)
    by_name = {c.name: c for c in config.cameras}
    names = facts["camera_names"] or [c.name for c in config.cameras]
    missing = [n for n in names if n not in by_name]
    extra = [n for n in by_name if n not in names]
    if missing or extra:
        policy.close()
        raise ConfigError(
            f"the checkpoint's cameras are {names}; the config has {list(by_name)} "
            f"(missing {missing}, not the checkpoint's {extra})"
        )
    cams = [by_name[n] for n in names]
    followers = {s: Follower(s, getattr(config, s).address, getattr(config, s).read) for s in SIDES}
    return Bridge(
        config,
        followers,
        [make_camera(c) for c in cams],
        policy,
        image_size=facts["image_size"],
        instruction=config.instruction if config.instruction is not None else facts["instruction"],
        camera_resize=[c.resize for c in cams],
        clock=clock,
        sleep=sleep,
        **kw,
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m robottt.robots.yam",
        description="Drive a bimanual I2RT YAM (two followers over portal) with a RoboTTT policy.",
    )
    p.add_argument("--config", required=True, help="the bridge's TOML file (docs/robots.md)")
    p.add_argument("--episodes", type=int, default=None, help="override [episode] count")
    p.add_argument("--steps", type=int, default=None, help="override [episode] steps")
    p.add_argument("--seed", type=int, default=None, help="first episode's seed ([policy] seed)")
    p.add_argument("--summary", default=None, help="write the summary JSON here")
    p.add_argument("--log-level", default="INFO")
    a = p.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(name)s: %(message)s")
    try:
        cfg = BridgeConfig.load(a.config)
        bridge = build(cfg, keep_ticks=False)  # hours of ticks need not stay in memory
    except BridgeError as e:
        print(f"robottt.robots.yam: {e}", file=sys.stderr)
        return 2
    try:
        bridge.connect()
    except BridgeError as e:
        print(f"robottt.robots.yam: {e}", file=sys.stderr)
        bridge.close()
        return 1
    seed = cfg.policy.seed if a.seed is None else a.seed
    try:
        for i in range(cfg.episodes if a.episodes is None else a.episodes):
            if i and cfg.pause_s > 0:
                bridge.sleep(cfg.pause_s)  # the operator resets the scene; the arms hold
            ep = bridge.run_episode(seed + i, steps=a.steps)
            if ep["status"] == "interrupted" or ep["status"].startswith("stopped: follower"):
                break
    finally:
        bridge.close()
    summary = bridge.summary()
    text = json.dumps(summary, indent=1)
    if a.summary:
        Path(a.summary).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
