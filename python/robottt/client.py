"""A Python client of ``robottt-serve`` over iceoryx2 shared memory (docs/serve.md).

``RobotClient("yam-bimanual")`` publishes observations on ``robottt/<robot>/observation``
(zero-copy: the images are written once, into shared memory), waits on
``robottt/<robot>/action`` until the daemon's answer to *that* observation arrives, and
talks to ``robottt/<robot>/control`` for reset, context loading, snapshots and stats.

Waiting for an answer first busy-polls the action subscriber for up to ``spin_us``
(default :data:`DEFAULT_SPIN_US`), then sleeps on the action event: on a VM a vCPU that
halted in that sleep takes on the order of 100 µs to wake, more than the transport
itself, so an answer that comes within the spin is taken without a wake-up. The spin
keeps the calling core busy (yielding it) for up to ``spin_us`` per step when the
answer is slower (a real policy); ``spin_us=0`` sleeps at once.

The headers are ``ctypes`` structures with the same fields, layout and iceoryx2 type
names as the ``#[repr(C)]`` payloads of ``robot-io`` (docs/wire-format.md).

Holds: :meth:`RobotClient.step` returns the action chunk ``[H, A]`` and raises
:class:`HoldError` (with the reason code and name, and the hold target when the daemon
sent one) when the daemon answers with a hold; :meth:`RobotClient.send` returns the
:class:`Reply` whatever its status, for callers that want to act on holds themselves.
A context-only observation is answered with status hold, reason 0 (nothing wrong, no
action): ``step`` returns ``None`` for it.

The instruction is the daemon's (``--instruction`` or the checkpoint's): the wire carries
no text, so an ``"instruction"`` key in the observation is ignored.
"""

from __future__ import annotations

import ctypes
import json
import numbers
import os
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

try:
    import iceoryx2 as iox2
except ImportError as exc:  # pragma: no cover - only without the package
    raise ImportError(
        "robottt.client needs the iceoryx2 Python package (0.10.0): pip install iceoryx2==0.10.0"
    ) from exc

__all__ = [
    "ActionHeader",
    "ControlError",
    "ControlRequest",
    "ControlResponse",
    "DaemonError",
    "DaemonTimeout",
    "DEFAULT_SPIN_US",
    "HoldError",
    "ObservationHeader",
    "REASONS",
    "Reply",
    "RobotClient",
]

# The wire format's constants, reason names and command codes come from the Rust side
# (robot_io::payload through robottt._engine.wire_format), so they cannot drift.
try:
    from robottt import _engine
except ImportError as exc:  # pragma: no cover - only without the native module
    raise ImportError(
        "robottt.client needs the native module robottt._engine for the wire format: "
        "build it with `make setup` (maturin develop) or `pip install py-robottt`"
    ) from exc

_WIRE = _engine.wire_format()
_C = _WIRE["constants"]

STATE_CAPACITY = _C["STATE_CAPACITY"]
TEXT_CAPACITY = _C["TEXT_CAPACITY"]
MAX_CAMERAS = _C["MAX_CAMERAS"]
MAX_IMAGE_SIDE = _C["MAX_IMAGE_SIDE"]
MAX_HORIZON = _C["MAX_HORIZON"]
MAX_ACTION_DIM = _C["MAX_ACTION_DIM"]

FLAG_IS_FIRST = _C["FLAG_IS_FIRST"]
FLAG_CONTEXT_ONLY = _C["FLAG_CONTEXT_ONLY"]

CONTROL_FLAG_SEED = _C["CONTROL_FLAG_SEED"]

STATUS_OK = _C["STATUS_OK"]
STATUS_HOLD = _C["STATUS_HOLD"]

DEFAULT_SPIN_US = 200
#: Samples each subscriber holds (robot-io's `service::SUBSCRIBER_BUFFER`; both sides of a
#: service must ask for the same).
SUBSCRIBER_BUFFER = 64

_CMD = _WIRE["commands"]
CMD_RESET, CMD_LOAD_CONTEXT, CMD_SNAPSHOT, CMD_RESTORE, CMD_STATS = (
    _CMD[k] for k in ("Reset", "LoadContext", "Snapshot", "Restore", "Stats")
)

#: Reason code -> name (``state_dim_mismatch``), as robot_io::payload::Reason::name.
REASONS = dict(sorted(_WIRE["reasons"].items()))


class ObservationHeader(ctypes.Structure):
    """User header of ``robottt/<robot>/observation`` (176 bytes)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("stamp_ns", ctypes.c_uint64),
        ("episode_id", ctypes.c_uint64),
        ("flags", ctypes.c_uint32),
        ("state_dim", ctypes.c_uint32),
        ("state", ctypes.c_float * STATE_CAPACITY),
        ("n_cams", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "robottt::ObservationHeader"


class ActionHeader(ctypes.Structure):
    """User header of ``robottt/<robot>/action`` (40 bytes)."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("observation_seq", ctypes.c_uint64),
        ("latency_ns", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("reason", ctypes.c_uint32),
        ("horizon", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "robottt::ActionHeader"


class ControlRequest(ctypes.Structure):
    """Request of ``robottt/<robot>/control`` (280 bytes)."""

    _fields_ = [
        ("command", ctypes.c_uint32),
        ("path_len", ctypes.c_uint32),
        ("path", ctypes.c_uint8 * TEXT_CAPACITY),
        ("flags", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("seed", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "robottt::ControlRequest"


class ControlResponse(ctypes.Structure):
    """Response of ``robottt/<robot>/control`` (312 bytes)."""

    _fields_ = [
        ("command", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("context_len", ctypes.c_uint64),
        ("steps", ctypes.c_uint64),
        ("holds", ctypes.c_uint64),
        ("last_latency_ns", ctypes.c_uint64),
        ("max_latency_ns", ctypes.c_uint64),
        ("message_len", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("message", ctypes.c_uint8 * TEXT_CAPACITY),
    ]

    @staticmethod
    def type_name() -> str:
        return "robottt::ControlResponse"


def _check_layouts(classes: tuple) -> None:
    """The ctypes structures against the Rust types' sizes and field offsets: a struct
    that drifted from the wire format fails at import, not on the wire."""
    for cls in classes:
        want = _WIRE["layouts"][cls.__name__]
        got = {name: getattr(cls, name).offset for name, _ in cls._fields_}
        if ctypes.sizeof(cls) != want["size"] or got != want["offsets"]:
            raise ImportError(
                f"robottt.client.{cls.__name__} does not match the engine's wire format: "
                f"size {ctypes.sizeof(cls)} offsets {got}, Rust has size {want['size']} "
                f"offsets {want['offsets']} (rebuild the native module?)"
            )


_check_layouts((ObservationHeader, ActionHeader, ControlRequest, ControlResponse))


class DaemonError(RuntimeError):
    """Base class of the client's errors."""


class DaemonTimeout(DaemonError):
    """No answer from ``robottt-serve`` within the timeout (is it running for this robot?)."""


class ControlError(DaemonError):
    """A control command failed in the daemon; the message says why."""


class HoldError(DaemonError):
    """The daemon answered an observation with a hold.

    ``reason`` is the code, ``reason_name`` its name (see :data:`REASONS`), ``hold`` the
    hold target chunk ``[H, A]`` (the last applied command) or ``None``.
    """

    def __init__(self, reason: int, hold: Optional[np.ndarray], observation_seq: int):
        self.reason = int(reason)
        self.reason_name = REASONS.get(self.reason, "unknown")
        self.hold = hold
        self.observation_seq = int(observation_seq)
        super().__init__(
            f"robottt-serve held observation {observation_seq}: "
            f"{self.reason_name} (reason {self.reason})"
        )


@dataclass
class Reply:
    """The daemon's answer to one observation."""

    seq: int
    observation_seq: int
    status: int
    reason: int
    latency_ns: int
    chunk: Optional[np.ndarray]  # float32 [H, A]; None for a hold without a target

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK

    @property
    def reason_name(self) -> str:
        return REASONS.get(self.reason, "unknown")


def _check_seed(seed) -> Optional[int]:
    """``seed`` as an ``int`` in [0, 2**64) (numpy integers accepted), ``None`` kept;
    ``ValueError`` otherwise."""
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ValueError(
            f"seed must be an int in [0, 2**64) or None, got {type(seed).__name__} {seed!r}"
        )
    seed = int(seed)
    if not 0 <= seed < 1 << 64:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return seed


def _service_name(name: str):
    return iox2.ServiceName.new(name)


_yield = getattr(os, "sched_yield", lambda: None)


def spin_poll(poll, budget_ns: int, clock=time.monotonic_ns):
    """Calls ``poll()`` in a busy loop until it returns something other than ``None``
    (returned) or ``budget_ns`` have passed on ``clock`` since the call (``None``).

    A budget of 0 (or less) returns ``None`` at once without polling; any other budget
    polls at least once, and once more after the budget is spent. Exceptions of ``poll``
    propagate. Keeps the calling core busy for up to the budget; between polls it yields
    (``os.sched_yield``) so a loaded machine's other tasks (the daemon among them) get
    the core, as robot-io's ``spin_poll`` does.
    """
    if budget_ns <= 0:
        return None
    start = clock()
    while True:
        spent = clock() - start >= budget_ns
        value = poll()
        if value is not None:
            return value
        if spent:
            return None
        _yield()


class RobotClient:
    """Client of a ``robottt-serve`` serving ``robot`` (see the module docstring).

    ``timeout`` (s) bounds every wait for the daemon. ``spin_us`` (µs, default
    :data:`DEFAULT_SPIN_US`, 0 = none) is the busy-poll for an answer before sleeping on
    the action event. Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self, robot: str = "yam-bimanual", *, timeout: float = 5.0, spin_us: float = DEFAULT_SPIN_US
    ):
        if timeout <= 0:
            raise ValueError(f"timeout must be positive, got {timeout}")
        if not 0 <= spin_us <= 100_000:
            raise ValueError(f"spin_us must be in [0, 100000] (µs), got {spin_us}")
        self.robot = robot
        self.timeout = float(timeout)
        self.spin_us = float(spin_us)
        self.episode_id = 0
        # Increasing across client restarts, as the daemon requires within an episode.
        self._seq = time.monotonic_ns()
        self._obs_pub = None
        self._obs_pub_len = 0
        self._closed = False
        base = f"robottt/{robot}"
        self._names = {k: f"{base}/{k}" for k in ("observation", "action", "control")}
        self._node = (
            iox2.NodeBuilder.new()
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        obs_name = _service_name(self._names["observation"])
        self._obs_service = (
            self._node.service_builder(obs_name)
            .publish_subscribe(iox2.Slice[ctypes.c_uint8])
            .user_header(ObservationHeader)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .open_or_create()
        )
        self._obs_notifier = (
            self._node.service_builder(obs_name)
            .event()
            .open_or_create()
            .notifier_builder()
            .create()
        )
        act_name = _service_name(self._names["action"])
        self._act_sub = (
            self._node.service_builder(act_name)
            .publish_subscribe(iox2.Slice[ctypes.c_float])
            .user_header(ActionHeader)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .open_or_create()
            .subscriber_builder()
            .buffer_size(SUBSCRIBER_BUFFER)
            .create()
        )
        self._act_listener = (
            self._node.service_builder(act_name)
            .event()
            .open_or_create()
            .listener_builder()
            .create()
        )
        ctl_name = _service_name(self._names["control"])
        self._ctl_client = (
            self._node.service_builder(ctl_name)
            .request_response(ControlRequest, ControlResponse)
            .open_or_create()
            .client_builder()
            .create()
        )
        ctl_event = self._node.service_builder(ctl_name).event().open_or_create()
        self._ctl_notifier = ctl_event.notifier_builder().create()
        self._ctl_listener = ctl_event.listener_builder().create()

    # ---- observations ---------------------------------------------------------------

    def _publisher(self, n: int):
        if self._obs_pub is None or n > self._obs_pub_len:
            if self._obs_pub is not None:
                self._obs_pub.delete()
            size = max(n, 1)
            self._obs_pub = (
                self._obs_service.publisher_builder().initial_max_slice_len(size).create()
            )
            self._obs_pub_len = size
        return self._obs_pub

    def header(self, obs: dict) -> tuple:
        """The header and image bytes of an observation dict (``images`` uint8
        ``[n_cams, H, W, 3]``, ``state`` float32 ``[S]``, optional ``is_first``,
        ``context_only``, ``stamp_ns`` (CLOCK_MONOTONIC ns, default now))."""
        images = np.ascontiguousarray(obs["images"], dtype=np.uint8)
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [n_cams, H, W, 3], got shape {images.shape}")
        context_only = bool(obs.get("context_only", False))
        state = obs.get("state")
        if state is None:
            if not context_only:
                raise ValueError(
                    "observation has no 'state' (only a context-only observation may omit it)"
                )
            state = np.zeros(0, dtype=np.float32)
        state = np.ascontiguousarray(state, dtype=np.float32).reshape(-1)
        if state.size > STATE_CAPACITY:
            raise ValueError(
                f"state has {state.size} values, the header holds at most {STATE_CAPACITY}"
            )
        h = ObservationHeader()
        h.stamp_ns = int(obs.get("stamp_ns", time.monotonic_ns()))
        if obs.get("is_first", False):
            self.episode_id += 1
        h.episode_id = self.episode_id
        h.flags = (FLAG_IS_FIRST if obs.get("is_first", False) else 0) | (
            FLAG_CONTEXT_ONLY if context_only else 0
        )
        h.state_dim = state.size
        ctypes.memmove(h.state, state.ctypes.data, state.nbytes)
        h.n_cams, h.height, h.width = (int(v) for v in images.shape[:3])
        return h, images

    def send_raw(self, header: ObservationHeader, payload) -> Reply:
        """Publishes ``header`` (its ``seq`` is set here) with ``payload`` (bytes-like or
        uint8 array, sent as is: no checks) and waits for the daemon's answer to it."""
        return self._wait_action(self._publish_raw(header, payload))

    def publish(self, obs: dict) -> int:
        """Publishes one observation dict (see :meth:`header`) without waiting for its
        answer, and returns its ``seq``; :meth:`poll` collects the answers. A client that
        publishes faster than the policy steps gets every observation answered, the ones a
        newer observation superseded with reason ``skipped`` (docs/serve.md "Flooding")."""
        h, images = self.header(obs)
        return self._publish_raw(h, images)

    def poll(self) -> list:
        """Every :class:`Reply` waiting, oldest first, without waiting. The action service
        holds at most :data:`SUBSCRIBER_BUFFER` answers: poll at least that often."""
        self._check_open()
        out = []
        while (got := self._next_reply()) is not None:
            if got[0] is not None:
                out.append(got[0])
        return out

    def _next_reply(self) -> Optional[tuple]:
        """``(reply,)`` for the next waiting action sample (``(None,)`` if it is not an
        answer), or None when nothing waits. The sample is released either way."""
        sample = self._act_sub.receive()
        if sample is None:
            return None
        try:
            return (self._reply(sample),)
        finally:
            sample.delete()

    def _publish_raw(self, header: ObservationHeader, payload) -> int:
        self._check_open()
        data = np.ascontiguousarray(np.frombuffer(memoryview(payload).cast("B"), dtype=np.uint8))
        self._seq += 1
        seq = header.seq = self._seq
        publisher = self._publisher(data.size)
        sample = publisher.loan_slice_uninit(data.size)
        ctypes.memmove(
            sample.user_header_ptr, ctypes.byref(header), ctypes.sizeof(ObservationHeader)
        )
        if data.size:
            ctypes.memmove(sample.payload_ptr, data.ctypes.data, data.size)
        sample.assume_init().send()
        self._obs_notifier.notify()
        return seq

    def send(self, obs: dict) -> Reply:
        """Publishes one observation dict (see :meth:`header`) and returns the daemon's
        :class:`Reply` whatever its status."""
        h, images = self.header(obs)
        return self.send_raw(h, images)

    def step(self, obs: dict) -> Optional[np.ndarray]:
        """One control step: the guarded action chunk float32 ``[H, A]``; ``None`` for a
        context-only observation. Raises :class:`HoldError` on a hold, with its reason."""
        r = self.send(obs)
        if r.ok:
            return r.chunk
        if r.reason == 0:
            return None
        raise HoldError(r.reason, r.chunk, r.observation_seq)

    def observe_context(self, obs: dict) -> None:
        """A context-only step (the policy's state advances, no action)."""
        obs = dict(obs)
        obs["context_only"] = True
        r = self.send(obs)
        if r.reason != 0:
            raise HoldError(r.reason, r.chunk, r.observation_seq)

    def _take_reply(self, seq: int) -> Optional[Reply]:
        """The answer to observation ``seq`` if it is waiting; older answers are dropped."""
        while (got := self._next_reply()) is not None:
            if got[0] is not None and got[0].observation_seq == seq:
                return got[0]
        return None

    def _wait_action(self, seq: int) -> Reply:
        deadline = time.monotonic() + self.timeout
        reply = spin_poll(lambda: self._take_reply(seq), int(self.spin_us * 1000))
        if reply is not None:
            return reply
        while True:
            reply = self._take_reply(seq)
            if reply is not None:
                return reply
            left = deadline - time.monotonic()
            if left <= 0:
                raise DaemonTimeout(
                    f"no answer to observation {seq} on {self._names['action']} "
                    f"within {self.timeout:g} s: "
                    f"is robottt-serve running with --robot {self.robot}?"
                )
            self._act_listener.timed_wait(iox2.Duration.from_secs_f64(min(left, 1.0)))

    @staticmethod
    def _reply(sample) -> Optional[Reply]:
        h = sample.user_header().contents
        # Elements of the f32 slice (the package's Slice.len() counts bytes here).
        n = int(sample.header.number_of_elements)
        if h.status not in (STATUS_OK, STATUS_HOLD) or h.reason not in REASONS:
            raise DaemonError(f"malformed action header: status {h.status}, reason {h.reason}")
        if h.horizon > MAX_HORIZON or h.action_dim > MAX_ACTION_DIM:
            raise DaemonError(f"malformed action header: chunk {h.horizon}x{h.action_dim}")
        chunk = None
        if n:
            if n != h.horizon * h.action_dim:
                raise DaemonError(
                    f"action payload has {n} values, header says {h.horizon}x{h.action_dim}"
                )
            values = (ctypes.c_float * n).from_address(sample.payload_ptr)
            chunk = np.ctypeslib.as_array(values).reshape(h.horizon, h.action_dim).copy()
        elif h.status == STATUS_OK:
            raise DaemonError("an ok action without a chunk")
        return Reply(
            int(h.seq),
            int(h.observation_seq),
            int(h.status),
            int(h.reason),
            int(h.latency_ns),
            chunk,
        )

    # ---- control ----------------------------------------------------------------------

    def _control(self, command: int, path: str = "", seed: Optional[int] = None) -> dict:
        self._check_open()
        raw = path.encode("utf-8")
        if len(raw) > TEXT_CAPACITY:
            raise ValueError(
                f"path is {len(raw)} bytes in UTF-8, the request holds at most {TEXT_CAPACITY}"
            )
        req = ControlRequest()
        req.command = command
        req.path_len = len(raw)
        ctypes.memmove(req.path, raw, len(raw))
        if seed is not None:
            req.flags = CONTROL_FLAG_SEED
            req.seed = seed
        pending = self._ctl_client.send_copy(req)
        self._ctl_notifier.notify()
        deadline = time.monotonic() + self.timeout
        while True:
            response = pending.receive()
            if response is not None:
                r = response.payload().contents
                msg = bytes(r.message[: min(r.message_len, TEXT_CAPACITY)]).decode(
                    "utf-8", "replace"
                )
                out = {
                    "command": int(r.command),
                    "status": int(r.status),
                    "context_len": int(r.context_len),
                    "steps": int(r.steps),
                    "holds": int(r.holds),
                    "last_latency_ns": int(r.last_latency_ns),
                    "max_latency_ns": int(r.max_latency_ns),
                    "message": msg,
                }
                response.delete()
                pending.delete()
                if out["status"] != 0:
                    raise ControlError(f"robottt-serve refused command {command}: {msg}")
                return out
            left = deadline - time.monotonic()
            if left <= 0:
                pending.delete()
                raise DaemonTimeout(
                    f"no answer on {self._names['control']} within {self.timeout:g} s: "
                    f"is robottt-serve running with --robot {self.robot}?"
                )
            # Our own notification also wakes this listener: loop until the answer.
            self._ctl_listener.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.2)))

    def reset(self, seed: Optional[int] = None) -> dict:
        """A new episode: the policy back to its initial state, a new log file.

        The episode's flow-matching noise is drawn from ``seed`` (an int in [0, 2**64)),
        and its ``is_first`` observations reseed with it too; ``None`` uses the daemon's
        ``--seed``. Raises ``ValueError`` for any other seed, before anything is sent.
        """
        seed = _check_seed(seed)
        self._check_open()
        self.episode_id += 1
        return self._control(CMD_RESET, seed=seed)

    def load_context(self, path) -> dict:
        """Feeds every complete step of an MCAP episode log through the policy's
        ``observe_context`` (appended to the current episode)."""
        return self._control(CMD_LOAD_CONTEXT, str(path))

    def snapshot(self, path) -> dict:
        """Writes the policy's temporal state to ``path`` (on the daemon's file system)."""
        return self._control(CMD_SNAPSHOT, str(path))

    def restore(self, path) -> dict:
        """Restores a :meth:`snapshot` file."""
        return self._control(CMD_RESTORE, str(path))

    def stats(self) -> dict:
        """Counters: ``context_len``, ``steps`` (observations answered), ``holds``,
        ``last_latency_ns``, ``max_latency_ns`` and the daemon's JSON (``ok`` chunks, ``ctx``
        steps, ``clamped`` steps, ``log_written``, ``log_dropped``, ``p50_ns``, ``p99_ns``, ...)."""
        out = self._control(CMD_STATS)
        try:
            out.update(json.loads(out["message"]))
        except ValueError:
            pass
        return out

    # ---- lifetime ---------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise DaemonError("the client is closed")

    def close(self) -> None:
        """Releases the ports and the node."""
        if self._closed:
            return
        self._closed = True
        for port in (
            self._ctl_listener,
            self._ctl_notifier,
            self._ctl_client,
            self._act_listener,
            self._act_sub,
            self._obs_notifier,
            self._obs_pub,
        ):
            if port is not None:
                port.delete()
        self._obs_pub = None
        self._node.delete() if hasattr(self._node, "delete") else None

    def __enter__(self) -> "RobotClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass
