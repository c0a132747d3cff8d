"""portal's wire protocol, client side, with no thread of its own.

I2RT's followers are served by the ``portal`` package (3.x). Its client keeps a socket thread
per connection, and that thread spins without sleeping whenever a wake-up byte outlives the
message it announced (two requests queued before the thread runs: measured at about a quarter
of a core per connection in docs/experiments/2026-12-robots.md, "portal's client threads"),
taking the interpreter lock from the control loop. A 30 Hz loop wants its sockets for itself:
here the caller's own thread writes each request at once and reads the answers while it
waits for them, so nothing runs between ticks. The servers stay portal's, unchanged.

The format (read from portal 3.8's sources, checked against its server in
tests/python/test_yam_bridge.py): a connection opens with the client's handshake, the 16 bytes
``portal_handshake``; then every message is ``u64 length`` + payload (integers
little-endian). A request's payload is ``u64 request number``, ``u64 name length``, the
method's name (UTF-8), then the arguments tuple packed; an answer's is the request number,
``u64 status`` (0: the value, packed, follows; otherwise the server's message, UTF-8). A packed
value is ``u64 n``, ``n × u64`` part sizes, then the parts: msgpack of the value's structure
(lists and maps with ``None`` where the leaves are), msgpack of one spec per leaf (``["none"]``,
``["utf8"]``, ``["bytes"]``, ``["array", shape, dtype]``), and one part per leaf (``b"\\x00"`` for
``None`` and empty arrays).
"""

from __future__ import annotations

import errno
import math
import select
import socket
import struct
import time
from typing import Dict, List, Optional, Tuple

import numpy as np

#: What a client sends first on every connection.
HANDSHAKE = b"portal_handshake"
#: Largest answer accepted (bytes); a larger length prefix is a corrupt stream.
MAX_MESSAGE = 1 << 30
_U64 = struct.Struct("<Q")


class WireError(Exception):
    """A message that does not follow the format, or a value it cannot carry."""


class Disconnected(ConnectionError):
    """The connection is closed (or was never made)."""


class RemoteError(Exception):
    """The server answered the call with an error status and this message."""


# ---- values ------------------------------------------------------------------------------


def _flatten(value, leaves: list):
    if isinstance(value, (list, tuple)):
        return [_flatten(v, leaves) for v in value]
    if isinstance(value, dict):
        return {k: _flatten(v, leaves) for k, v in value.items()}
    leaves.append(value)
    return None


def _leaf(value) -> Tuple[list, object]:
    if value is None:
        return ["none"], b"\x00"
    if isinstance(value, str):
        return ["utf8"], value.encode("utf-8")
    if isinstance(value, (bytes, bytearray)):
        return ["bytes"], bytes(value)
    if isinstance(value, (np.ndarray, np.generic, bool, int, float)):
        arr = np.asarray(value)  # not ascontiguousarray: it makes a scalar 1-d
        if not arr.flags.c_contiguous:
            arr = np.ascontiguousarray(arr)
        if arr.dtype == object:
            raise WireError(f"cannot send an object array ({arr.shape})")
        return ["array", list(arr.shape), arr.dtype.str], arr.tobytes() if arr.size else b"\x00"
    raise WireError(f"cannot send a {type(value).__name__}")


def pack(value) -> List[bytes]:
    """``value`` (nested lists, tuples and dicts of None, str, bytes, numbers and arrays) as
    the parts of one packed value."""
    import msgpack

    leaves: list = []
    structure = _flatten(value, leaves)
    specs, parts = [], []
    for leaf in leaves:
        spec, part = _leaf(leaf)
        specs.append(spec)
        parts.append(part)
    parts = [msgpack.packb(structure), msgpack.packb(specs), *parts]
    return [_U64.pack(len(parts)), struct.pack(f"<{len(parts)}Q", *map(len, parts)), *parts]


def _fill(structure, leaves):
    if isinstance(structure, list):
        return [_fill(s, leaves) for s in structure]
    if isinstance(structure, dict):
        return {k: _fill(s, leaves) for k, s in structure.items()}
    if structure is not None:
        raise WireError(f"a structure holds {structure!r} where a leaf goes")
    return next(leaves)


def unpack(buf: memoryview):
    """A packed value back (arrays are views of ``buf``)."""
    import msgpack

    try:
        (n,) = _U64.unpack_from(buf, 0)
        if n < 2 or 8 + 8 * n > len(buf):
            raise WireError(f"a packed value of {n} parts in {len(buf)} bytes")
        sizes = struct.unpack_from(f"<{n}Q", buf, 8)
        ends = np.cumsum((8 + 8 * n, *sizes))
        if ends[-1] != len(buf):
            raise WireError(f"parts of {int(ends[-1])} bytes in a value of {len(buf)}")
        parts = [buf[int(a) : int(b)] for a, b in zip(ends[:-1], ends[1:])]
        structure, specs = msgpack.unpackb(parts[0]), msgpack.unpackb(parts[1])
    except (struct.error, ValueError, msgpack.UnpackException) as e:
        raise WireError(f"a packed value that cannot be read ({e})") from None
    if not isinstance(specs, list) or len(specs) != n - 2:
        raise WireError(f"{len(parts) - 2} leaves but specs {specs!r}")
    leaves = []
    for spec, part in zip(specs, parts[2:]):
        kind = spec[0] if isinstance(spec, list) and spec else None
        if kind == "none":
            leaves.append(None)
        elif kind == "utf8":
            leaves.append(bytes(part).decode("utf-8", errors="replace"))
        elif kind == "bytes":
            leaves.append(bytes(part))
        elif kind == "array" and len(spec) == 3:
            shape, dtype = tuple(spec[1]), np.dtype(spec[2])
            if math.prod(shape) == 0:
                leaves.append(np.empty(shape, dtype))
                continue
            if len(part) != math.prod(shape) * dtype.itemsize:
                raise WireError(f"an array {shape} {dtype} in {len(part)} bytes")
            leaves.append(np.frombuffer(part, dtype).reshape(shape))
        else:
            raise WireError(f"a leaf of unknown kind {spec!r}")
    it = iter(leaves)
    value = _fill(structure, it)
    if next(it, it) is not it:
        raise WireError("more leaves than the structure holds")
    return value


# ---- the connection ----------------------------------------------------------------------


class Call:
    """One request's answer, filled in while the caller waits on its connection."""

    __slots__ = ("conn", "reqnum", "status", "value")

    def __init__(self, conn: "Connection", reqnum: int):
        self.conn, self.reqnum = conn, reqnum
        self.status: Optional[int] = None
        self.value = None

    def done(self) -> bool:
        return self.status is not None

    def wait(self, timeout_s: float) -> bool:
        """Reads the connection until this call is answered (or the connection fails) or
        ``timeout_s`` has passed; whether it is done."""
        return self.conn.pump_until(self, timeout_s)

    def result(self):
        """The answer (:class:`RemoteError`, :class:`Disconnected`); the call must be done."""
        if self.status is None:
            raise RuntimeError("the call is not answered yet")
        if self.status == 0:
            return self.value
        if isinstance(self.value, BaseException):
            raise self.value
        raise RemoteError(self.value)


class Connection:
    """A TCP connection to a portal server at ``(host, port)``, read and written only by the
    thread that calls it. Requests are written at once (what the socket does not take is
    written by later calls); answers are read by :meth:`Call.wait` and :meth:`pump`."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self._sock: Optional[socket.socket] = None
        self._connecting = False
        self._out = bytearray()
        self._in = bytearray()
        self._calls: Dict[int, Call] = {}
        self._next = 0

    @property
    def connected(self) -> bool:
        return self._sock is not None and not self._connecting

    def open(self, timeout_s: float) -> bool:
        """Connects, waiting up to ``timeout_s``; whether it is connected."""
        if self.connected:
            return True
        try:
            sock = socket.create_connection((self.host, self.port), timeout=max(timeout_s, 1e-3))
        except OSError:
            return False
        self._adopt(sock)
        return True

    def start_reconnect(self) -> None:
        """Starts a connection without waiting (a lost server coming back): the next
        :meth:`poll_connect` finishes it."""
        if self._sock is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        err = sock.connect_ex((self.host, self.port))
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            sock.close()
            return
        self._sock, self._connecting = sock, err != 0
        if not self._connecting:
            self._adopt(sock)

    def poll_connect(self) -> bool:
        """Whether a connection :meth:`start_reconnect` began is made (never blocks)."""
        if self._sock is None or not self._connecting:
            return self.connected
        p = select.poll()
        p.register(self._sock, select.POLLOUT)
        if not p.poll(0):
            return False
        if self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0:
            self._sock.close()
            self._sock, self._connecting = None, False
            return False
        self._adopt(self._sock)
        return True

    def _adopt(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._connecting = sock, False
        self._out[:] = HANDSHAKE
        self._in.clear()
        self._flush()

    def close(self, reason: str = "closed") -> None:
        """Closes the socket; every unanswered call fails with :class:`Disconnected`."""
        if self._sock is not None:
            self._sock.close()
        self._sock, self._connecting = None, False
        self._out.clear()
        self._in.clear()
        calls, self._calls = self._calls, {}
        for call in calls.values():
            call.status, call.value = -1, Disconnected(reason)

    def call(self, method: str, *args) -> Call:
        """Sends ``method(*args)``; its :class:`Call` (:class:`Disconnected` if not connected,
        :class:`WireError` for arguments the format cannot carry)."""
        if not self.connected:
            raise Disconnected("not connected")
        name = method.encode("utf-8")
        parts = [_U64.pack(self._next), _U64.pack(len(name)), name, *pack(args)]
        size = sum(len(p) for p in parts)
        self._out += _U64.pack(size)
        for p in parts:
            self._out += p
        call = Call(self, self._next)
        self._calls[self._next] = call
        self._next += 1
        self._flush()
        return call

    def _flush(self) -> None:
        while self._out and self._sock is not None:
            try:
                sent = self._sock.send(self._out)
            except BlockingIOError:
                return
            except OSError as e:
                self.close(f"connection lost ({e.strerror or type(e).__name__})")
                return
            del self._out[:sent]

    def pump(self, timeout_s: float = 0.0) -> None:
        """Writes what is pending and reads what has arrived, waiting up to ``timeout_s`` for
        something to read."""
        if not self.connected:
            return
        self._flush()
        if self._sock is None:
            return
        p = select.poll()
        p.register(self._sock, select.POLLIN | (select.POLLOUT if self._out else 0))
        if not p.poll(max(0, math.floor(timeout_s * 1e3))):
            return
        self._flush()
        while self._sock is not None:
            try:
                chunk = self._sock.recv(1 << 20)
            except BlockingIOError:
                break
            except OSError as e:
                self.close(f"connection lost ({e.strerror or type(e).__name__})")
                return
            if not chunk:
                self.close("connection closed by the server")
                return
            self._in += chunk
            if len(chunk) < 1 << 20:
                break
        self._take_answers()

    def pump_until(self, call: Call, timeout_s: float) -> bool:
        """Pumps until ``call`` is answered or ``timeout_s`` has passed; whether it is. The
        poll counts whole milliseconds, rounded down, so the wait never runs past its end (a
        loop waits up to the next tick's slot)."""
        end = time.monotonic() + max(0.0, timeout_s)
        while not call.done() and self._sock is not None:
            left = end - time.monotonic()
            self.pump(left if left >= 1e-3 else 0.0)
            if left < 1e-3:
                break
        return call.done()

    def _take_answers(self) -> None:
        buf = self._in
        at = 0
        while len(buf) - at >= 8:
            (size,) = _U64.unpack_from(buf, at)
            if not 16 <= size <= MAX_MESSAGE:
                del buf[:at]
                self.close(f"a corrupt answer (length {size})")
                return
            if len(buf) - at - 8 < size:
                break
            body = memoryview(buf[at + 8 : at + 8 + size])  # one copy, out of the stream
            at += 8 + size
            reqnum, status = _U64.unpack_from(body, 0)[0], _U64.unpack_from(body, 8)[0]
            call = self._calls.pop(reqnum, None)
            if call is None:
                continue  # an answer to a call already given up (closed and reconnected)
            if status == 0:
                try:
                    call.value = unpack(body[16:])
                except WireError as e:
                    call.status, call.value = -1, e
                    continue
            else:
                call.value = bytes(body[16:]).decode("utf-8", errors="replace")
            call.status = status
        del buf[:at]
