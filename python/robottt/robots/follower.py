"""A client of one I2RT follower arm over portal, each call bounded by a deadline.

The follower is i2rt's follower server (``examples/minimum_gello/minimum_gello.py``, or
:mod:`robottt.robots.sim_follower`): portal methods ``num_dofs``, ``get_joint_pos`` (7 floats:
6 joints in rad, then the gripper, 0 closed … 1 open), ``get_observations`` (a dict: either
``joint_pos`` 6 + ``gripper_pos`` 1, as ``MotorChainRobot`` gives, or ``joint_pos`` with all 7,
as the minimum_gello server gives) and ``command_joint_pos(q7)``.

At most one call per method is in flight: while an earlier call has not been answered, a new
one is not sent but fails at once with :class:`FollowerTimeout`, so a follower that stops
answering never gets a backlog of stale commands to play back when it wakes up. The client is
:mod:`robottt.robots.portal_wire` (portal's protocol in the caller's thread, no socket thread);
it never resends: after a lost connection each call starts a reconnection without waiting and
fails with :class:`FollowerDown` until the connection is back.
"""

from __future__ import annotations

import multiprocessing
from typing import Dict, Optional

import numpy as np

from robottt.robots.errors import ConfigError, FollowerDown, FollowerError, FollowerTimeout
from robottt.robots.portal_wire import Call, Connection, Disconnected, RemoteError, WireError
from robottt.robots.safety import ARM_DOF, N_JOINTS

READ_METHODS = ("get_observations", "get_joint_pos")


def import_portal():
    """The ``portal`` package, or a :class:`ConfigError` saying how to install it.

    Importing portal sets the process-wide multiprocessing start method to ``spawn``; it is put
    back to the default here (portal's own processes ask for ``spawn`` explicitly).
    """
    before = multiprocessing.get_start_method(allow_none=True)
    try:
        import portal
    except ImportError as e:
        raise ConfigError(
            f"the simulated station's servers need the portal package ({e}): "
            "pip install portal==3.8.3 "
            "(or the robots extra: pip install 'py-robottt[robots]')"
        ) from None
    if before is None and multiprocessing.get_start_method(allow_none=True) is not None:
        multiprocessing.set_start_method(None, force=True)
    return portal


def parse_address(address: str, where: str = "address") -> tuple:
    """``"host:port"`` → ``(host, port)``; :class:`ConfigError` naming ``where`` otherwise."""
    if not isinstance(address, str) or address.count(":") != 1:
        raise ConfigError(f"{where} must be 'host:port', got {address!r}")
    host, port = address.split(":")
    if not host:
        raise ConfigError(f"{where} must name a host ('127.0.0.1:{port}'), got {address!r}")
    try:
        port_n = int(port)
    except ValueError:
        raise ConfigError(f"{where}: port {port!r} is not a number") from None
    if not 1 <= port_n <= 65535:
        raise ConfigError(f"{where}: port {port_n} is not in 1..65535")
    return host, port_n


def parse_joint_pos(value, where: str) -> np.ndarray:
    """A ``get_joint_pos`` answer as a float64 7-vector; :class:`FollowerError` if malformed."""
    try:
        q = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise FollowerError(f"{where}: joint positions are not numbers ({e})") from None
    if q.shape != (ARM_DOF,):
        raise FollowerError(
            f"{where}: expected {ARM_DOF} joint positions (6 joints + gripper), got {q.size}"
        )
    return q


def parse_observations(value, where: str) -> np.ndarray:
    """A ``get_observations`` answer as a float64 7-vector (6 joints, gripper)."""
    if not isinstance(value, dict) or "joint_pos" not in value:
        keys = sorted(value) if isinstance(value, dict) else type(value).__name__
        raise FollowerError(f"{where}: observations have no 'joint_pos' (got {keys})")
    joints = np.asarray(value["joint_pos"], dtype=np.float64).reshape(-1)
    if "gripper_pos" in value:
        gripper = np.asarray(value["gripper_pos"], dtype=np.float64).reshape(-1)
        if joints.size != N_JOINTS or gripper.size != 1:
            raise FollowerError(
                f"{where}: expected joint_pos of {N_JOINTS} and gripper_pos of 1, "
                f"got {joints.size} and {gripper.size}"
            )
        return np.concatenate([joints, gripper])
    return parse_joint_pos(joints, where)


class PortalPeer:
    """A client of the portal server at ``address`` (``host:port``) whose calls each have a
    deadline and of which at most one per method is in flight (see the module docstring).
    It speaks portal's protocol itself (:mod:`robottt.robots.portal_wire`), in the caller's
    thread: nothing runs between calls."""

    def __init__(self, label: str, address: str):
        self.host, self.port = parse_address(address, f"{label} address")
        self.name = self.label = label
        self.address = address
        self._conn: Optional[Connection] = None
        self._pending: Dict[str, Call] = {}
        self._started: Dict[str, Optional[Call]] = {}
        self._start_error: Dict[str, Optional[FollowerError]] = {}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.label} at {self.address})"

    def open(self, timeout_s: float) -> bool:
        """Connects; whether it connected within ``timeout_s``."""
        if self._conn is None:
            self._conn = Connection(self.host, self.port)
        return self._conn.open(timeout_s)

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._pending.clear()

    # ---- calls ------------------------------------------------------------------------

    def _send(self, method: str, *args) -> Call:
        conn = self._conn
        if conn is None:
            raise FollowerDown(f"{self.label} at {self.address} is not connected")
        fut = self._pending.get(method)
        if fut is not None and not fut.done() and not fut.wait(0.0):
            raise FollowerTimeout(
                f"{self.label} at {self.address}: the previous {method} is still unanswered"
            )
        self._pending.pop(method, None)
        if not conn.connected and not conn.poll_connect():
            conn.start_reconnect()  # a lost server may be back: asked again by every call
            if not conn.poll_connect():
                raise FollowerDown(f"{self.label} at {self.address}: connection lost")
        try:
            fut = conn.call(method, *args)
        except (Disconnected, WireError) as e:
            raise FollowerDown(
                f"{self.label} at {self.address}: {method} not sent ({type(e).__name__}: {e})"
            ) from None
        self._pending[method] = fut
        return fut

    def _wait(self, method: str, fut: Call, timeout_s: float):
        if not fut.wait(max(0.0, timeout_s)):
            raise FollowerTimeout(
                f"{self.label} at {self.address}: no answer to {method} by its deadline "
                f"(waited {max(0.0, timeout_s) * 1e3:.1f} ms more)"
            )
        try:
            return fut.result()
        except (RemoteError, Disconnected, WireError) as e:  # the server's message, or the link
            self._pending.pop(method, None)
            raise FollowerError(
                f"{self.label} at {self.address}: {method} failed ({type(e).__name__}: {e})"
            ) from None

    def call(self, method: str, *args, timeout_s: float):
        """One blocking call with a deadline (``timeout_s``)."""
        return self._wait(method, self._send(method, *args), timeout_s)

    def start_call(self, method: str, *args) -> bool:
        """Sends ``method(*args)``; whether it went out (if not, the error is kept for
        :meth:`finish_call`)."""
        self._started[method], self._start_error[method] = None, None
        try:
            self._started[method] = self._send(method, *args)
        except FollowerError as e:
            self._start_error[method] = e
            return False
        return True

    def call_answered(self, method: str, timeout_s: float) -> bool:
        """Whether the call :meth:`start_call` sent is answered (or failed) within
        ``timeout_s``; the answer stays for :meth:`finish_call`."""
        if self._start_error.get(method) is not None:
            return True
        fut = self._started.get(method)
        return fut is None or fut.wait(max(0.0, timeout_s))

    def finish_call(self, method: str, timeout_s: float):
        """The answer to the call :meth:`start_call` sent, awaited up to ``timeout_s``."""
        err = self._start_error.pop(method, None)
        if err is not None:
            raise err
        fut = self._started.pop(method, None)
        if fut is None:
            raise FollowerError(f"{self.label}: {method} was not started")
        return self._wait(method, fut, timeout_s)


class Follower(PortalPeer):
    """One follower arm (``name`` is ``left`` or ``right``) at ``address`` (``host:port``).

    ``read_method``: ``get_observations`` (default) or ``get_joint_pos``. Calls are split in
    two halves so that both arms are asked before either answer is awaited:
    ``start_read()`` / ``finish_read(timeout_s)`` and ``start_command(q)`` /
    ``finish_command(timeout_s)``.
    """

    def __init__(self, name: str, address: str, read_method: str = "get_observations"):
        if read_method not in READ_METHODS:
            raise ConfigError(f"follower {name}: read must be one of {READ_METHODS}")
        super().__init__(f"follower {name}", address)
        self.name, self.read_method = name, read_method

    def connect(self, timeout_s: float) -> None:
        """Connects within ``timeout_s`` and checks that the follower has 7 degrees of freedom."""
        if not self.open(timeout_s):
            raise FollowerDown(
                f"follower {self.name} at {self.address} did not accept a connection within "
                f"{timeout_s:g} s: is its server running (i2rt minimum_gello.py --mode follower "
                "--server_port PORT, or python -m robottt.robots.sim_follower)?"
            )
        dofs = self.call("num_dofs", timeout_s=timeout_s)
        if int(dofs) != ARM_DOF:
            raise FollowerError(
                f"follower {self.name} at {self.address} has {dofs} degrees of freedom, "
                f"expected {ARM_DOF} (6 joints + gripper)"
            )

    def start_read(self) -> None:
        """Sends the read request (an error is kept for :meth:`finish_read`)."""
        self.start_call(self.read_method)

    def finish_read(self, timeout_s: float) -> np.ndarray:
        """The measured 7-vector (float64), or a :class:`FollowerError`."""
        value = self.finish_call(self.read_method, timeout_s)
        where = f"{self.label} at {self.address}"
        if self.read_method == "get_joint_pos":
            return parse_joint_pos(value, where)
        return parse_observations(value, where)

    def start_command(self, q) -> bool:
        """Sends ``command_joint_pos(q)`` (q: 7 floats, rad and gripper units); whether it
        went out."""
        return self.start_call("command_joint_pos", np.asarray(q, dtype=np.float64))

    def command_answered(self, timeout_s: float) -> bool:
        """Whether the last command is acknowledged (or failed) within ``timeout_s``."""
        return self.call_answered("command_joint_pos", timeout_s)

    def finish_command(self, timeout_s: float) -> None:
        """Waits for the follower's acknowledgement of the last command."""
        self.finish_call("command_joint_pos", timeout_s)
