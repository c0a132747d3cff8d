"""The threadless portal client (robottt.robots.portal_wire) against portal itself: its
values packed as portal packs them, its calls answered by a real ``portal.Server``, the
server's errors, a lost server and its return."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

portal = pytest.importorskip("portal")

from robottt.robots import portal_wire  # noqa: E402
from robottt.robots.errors import FollowerDown, FollowerError, FollowerTimeout  # noqa: E402
from robottt.robots.follower import PortalPeer  # noqa: E402
from robottt.robots.sim_follower import free_port  # noqa: E402

VALUES = [
    None,
    "joint",
    b"\x00\x01raw",
    7,
    2.5,
    np.float32(1.5),
    np.arange(7, dtype=np.float64) / 7,
    np.zeros((0, 3), np.float32),
    np.arange(24, dtype=np.uint8).reshape(2, 3, 4),
    {"joint_pos": np.ones(6), "gripper_pos": np.array([0.5]), "ok": True},
    [1, ("a", None), {"deep": [np.int16(-3)]}],
]


def same(a, b) -> bool:
    """Equal as portal round-trips values: tuples come back as lists, numbers as arrays."""
    if isinstance(a, (list, tuple)):
        return isinstance(b, list) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (np.ndarray, np.generic, bool, int, float)):
        a = np.asarray(a)
        return b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("value", VALUES, ids=lambda v: type(v).__name__)
def test_values_pack_as_portal_packs_them(value):
    ours = b"".join(bytes(p) for p in portal_wire.pack(value))
    theirs = b"".join(bytes(memoryview(p).cast("B")) for p in portal.packlib.pack(value))
    assert same(value, portal.packlib.unpack(memoryview(ours)))
    assert same(value, portal_wire.unpack(memoryview(theirs)))
    assert same(value, portal_wire.unpack(memoryview(ours)))


def test_unreadable_values_are_wire_errors():
    good = b"".join(bytes(p) for p in portal_wire.pack({"a": np.ones(3)}))
    for bad in (b"", good[:20], good[:-1], b"\x09" + good[1:]):
        with pytest.raises(portal_wire.WireError):
            portal_wire.unpack(memoryview(bad))
    with pytest.raises(portal_wire.WireError, match="object"):
        portal_wire.pack(np.array([object()]))
    with pytest.raises(portal_wire.WireError, match="set"):
        portal_wire.pack({1, 2})


class Server:
    """A portal server on a free port in this process, with a few methods."""

    def __init__(self, port=None):
        self.port = port or free_port()
        self.server = portal.Server(
            self.port, name="wire-test", host="127.0.0.1", errors=False, logging=False
        )
        self.release = threading.Event()
        self.server.bind("echo", lambda *a: a)
        self.server.bind("add", lambda a, b: a + b)
        self.server.bind("boom", self._boom)
        self.server.bind("stall", lambda: self.release.wait(5.0))
        self.server.start(block=False)

    @staticmethod
    def _boom():
        raise ValueError("no such joint")

    def close(self):
        self.release.set()
        self.server.close()


@pytest.fixture
def server():
    s = Server()
    yield s
    s.close()


def test_calls_answered_by_a_portal_server(server):
    conn = portal_wire.Connection("127.0.0.1", server.port)
    assert conn.open(5.0)
    calls = [conn.call("echo", v) for v in VALUES]  # all in flight at once
    for v, call in zip(VALUES, calls):
        assert call.wait(5.0)
        assert same([v], call.result())
    add = conn.call("add", np.arange(3), 10)
    assert add.wait(5.0) and np.array_equal(add.result(), np.arange(3) + 10)
    boom = conn.call("boom")
    assert boom.wait(5.0)
    with pytest.raises(portal_wire.RemoteError, match="no such joint"):
        boom.result()
    conn.close()
    assert not conn.connected


def test_the_peer_keeps_one_call_per_method_and_says_what_went_wrong(server):
    peer = PortalPeer("follower test", f"127.0.0.1:{server.port}")
    assert peer.open(5.0)
    assert peer.start_call("stall")
    with pytest.raises(FollowerTimeout, match="by its deadline"):
        peer.finish_call("stall", 0.05)
    with pytest.raises(FollowerTimeout, match="still unanswered"):
        peer.call("stall", timeout_s=0.05)  # never a second one while the first is out
    server.release.set()
    t0 = time.monotonic()
    assert same(["x"], peer.call("echo", "x", timeout_s=5.0))  # the stalled answer drained
    assert time.monotonic() - t0 < 5.0
    with pytest.raises(FollowerError, match="boom failed .*no such joint"):
        peer.call("boom", timeout_s=5.0)
    peer.close()


def test_a_lost_server_fails_calls_until_it_is_back():
    s = Server()
    port = s.port
    peer = PortalPeer("follower test", f"127.0.0.1:{port}")
    assert peer.open(5.0)
    assert same([1], peer.call("echo", 1, timeout_s=5.0))
    s.close()
    errors = []
    for _ in range(20):  # the loss shows within a few calls: refused, reset or closed
        try:
            peer.call("echo", 2, timeout_s=0.2)
        except FollowerError as e:
            errors.append(e)
            if isinstance(e, FollowerDown):
                break
    assert errors and isinstance(errors[-1], FollowerDown), errors
    s = Server(port)
    try:
        deadline = time.monotonic() + 10.0
        while True:  # each call starts a reconnection without waiting
            try:
                assert same([3], peer.call("echo", 3, timeout_s=1.0))
                break
            except FollowerDown:
                assert time.monotonic() < deadline, "the peer did not reconnect"
                time.sleep(0.05)
    finally:
        peer.close()
        s.close()
