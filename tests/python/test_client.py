"""robottt.client without a daemon: the ctypes headers match robot-io's #[repr(C)] layout
(docs/wire-format.md), observation dicts are checked before anything is sent, and a
missing daemon is a clear timeout, not a hang."""

from __future__ import annotations

import ctypes
import time
import uuid

import numpy as np
import pytest

pytest.importorskip("iceoryx2")

from robottt import client as rc  # noqa: E402


def test_header_layouts_match_the_wire_format():
    sizes = {
        rc.ObservationHeader: 176,
        rc.ActionHeader: 40,
        rc.ControlRequest: 280,
        rc.ControlResponse: 312,
    }
    for t, size in sizes.items():
        assert ctypes.sizeof(t) == size, t
    assert ctypes.alignment(rc.ObservationHeader) == 8 and ctypes.alignment(rc.ControlRequest) == 8
    offsets = {
        "seq": 0,
        "stamp_ns": 8,
        "episode_id": 16,
        "flags": 24,
        "state_dim": 28,
        "state": 32,
        "n_cams": 160,
        "height": 164,
        "width": 168,
        "reserved": 172,
    }
    for name, off in offsets.items():
        assert getattr(rc.ObservationHeader, name).offset == off, name
    for name, off in {
        "latency_ns": 16,
        "status": 24,
        "reason": 28,
        "horizon": 32,
        "action_dim": 36,
    }.items():
        assert getattr(rc.ActionHeader, name).offset == off, name
    for name, off in {"path_len": 4, "path": 8, "flags": 264, "reserved": 268, "seed": 272}.items():
        assert getattr(rc.ControlRequest, name).offset == off, name
    assert rc.ControlResponse.message.offset == 56
    assert rc.ObservationHeader.type_name() == "robottt::ObservationHeader"
    assert rc.ActionHeader.type_name() == "robottt::ActionHeader"
    assert rc.ControlRequest.type_name() == "robottt::ControlRequest"
    assert rc.ControlResponse.type_name() == "robottt::ControlResponse"
    assert rc.REASONS[7] == "non_finite_state" and len(rc.REASONS) == 15
    assert rc.REASONS[14] == "skipped"


def test_observation_dicts_are_checked_and_encoded():
    with rc.RobotClient(f"pytest-client-{uuid.uuid4().hex[:8]}", timeout=0.2) as c:
        img = np.zeros((2, 4, 6, 3), np.uint8)
        state = np.arange(14, dtype=np.float64)  # converted to float32
        h, images = c.header({"images": img, "state": state, "is_first": True})
        assert (h.n_cams, h.height, h.width, h.state_dim, h.flags) == (
            2,
            4,
            6,
            14,
            rc.FLAG_IS_FIRST,
        )
        assert list(h.state)[:14] == list(range(14)) and h.state[14] == 0.0
        assert abs(h.stamp_ns - time.monotonic_ns()) < 1e9
        assert images.flags["C_CONTIGUOUS"] and images.nbytes == 2 * 4 * 6 * 3
        h, _ = c.header({"images": img, "context_only": True})
        assert h.flags == rc.FLAG_CONTEXT_ONLY and h.state_dim == 0
        with pytest.raises(ValueError, match="no 'state'"):
            c.header({"images": img})
        with pytest.raises(ValueError, match="at most 32"):
            c.header({"images": img, "state": np.zeros(33)})
        with pytest.raises(ValueError, match=r"\[n_cams, H, W, 3\]"):
            c.header({"images": np.zeros((4, 6, 3), np.uint8), "state": state})
        with pytest.raises(ValueError, match="at most 256"):
            c.snapshot("x" * 300)


def test_a_bad_reset_seed_is_refused_before_anything_is_sent():
    # No daemon: a request that went out would end in DaemonTimeout, not ValueError.
    with rc.RobotClient(f"pytest-seed-{uuid.uuid4().hex[:8]}", timeout=0.2) as c:
        for bad in (-1, 2**64, 1.5, "7", True, [3]):
            with pytest.raises(ValueError, match="seed"):
                c.reset(seed=bad)
        assert c.episode_id == 0
        with pytest.raises(rc.DaemonTimeout):
            c.reset(seed=np.uint64(2**64 - 1))  # valid: sent, and no one answers


def test_no_daemon_is_a_clear_timeout():
    robot = f"pytest-nobody-{uuid.uuid4().hex[:8]}"
    with rc.RobotClient(robot, timeout=0.3) as c:
        t0 = time.monotonic()
        with pytest.raises(rc.DaemonTimeout, match=f"--robot {robot}"):
            c.step({"images": np.zeros((1, 2, 2, 3), np.uint8), "state": np.zeros(14, np.float32)})
        with pytest.raises(rc.DaemonTimeout, match="control"):
            c.stats()
        assert time.monotonic() - t0 < 3
    with pytest.raises(rc.DaemonError, match="closed"):
        c.reset()


class FakeClock:
    """A clock that moves ``step`` ns at every reading."""

    def __init__(self, step: int):
        self.now, self.step, self.reads = 0, step, 0

    def __call__(self) -> int:
        self.reads += 1
        self.now += self.step
        return self.now


def test_spin_poll_returns_early_and_gives_up_after_its_budget():
    clock = FakeClock(1_000)  # 1 us a reading
    polls = []

    def ready_at_fifth():
        polls.append(clock.now)
        return "reply" if len(polls) == 5 else None

    assert rc.spin_poll(ready_at_fifth, 1_000_000, clock) == "reply"
    assert len(polls) == 5
    # Never ready: polls until 10 us have passed on the clock, once more, then None.
    clock, n = FakeClock(1_000), []
    assert rc.spin_poll(lambda: n.append(1), 10_000, clock) is None
    assert len(n) == 10
    # A zero budget does not poll at all (the plain blocking wait).
    assert rc.spin_poll(lambda: pytest.fail("polled with a zero budget"), 0, clock) is None
    # On the real clock it ends at or after its budget, and not long after (generous bound).
    t0 = time.monotonic_ns()
    assert rc.spin_poll(lambda: None, 2_000_000) is None
    assert 2_000_000 <= time.monotonic_ns() - t0 < 2_000_000_000


def test_spin_us_is_checked_and_a_spinning_client_still_times_out():
    robot = f"pytest-spin-{uuid.uuid4().hex[:8]}"
    with pytest.raises(ValueError, match="spin_us"):
        rc.RobotClient(robot, spin_us=-1)
    with pytest.raises(ValueError, match="spin_us"):
        rc.RobotClient(robot, spin_us=200_000)
    with rc.RobotClient(robot, timeout=0.2, spin_us=50_000) as c:
        assert c.spin_us == 50_000
        with pytest.raises(rc.DaemonTimeout):
            c.step({"images": np.zeros((1, 2, 2, 3), np.uint8), "state": np.zeros(14, np.float32)})


def test_wire_format_comes_from_the_rust_side():
    from robottt import _engine

    wire = _engine.wire_format()
    assert rc.STATE_CAPACITY == wire["constants"]["STATE_CAPACITY"] == 32
    assert rc.REASONS == wire["reasons"] and rc.REASONS[0] == "ok"
    assert wire["layouts"]["ObservationHeader"]["size"] == ctypes.sizeof(rc.ObservationHeader)
    assert wire["layouts"]["ControlResponse"]["offsets"]["message"] == 56
    assert (rc.CMD_RESET, rc.CMD_STATS) == (1, 5)


def test_a_struct_that_drifted_from_the_wire_format_is_refused():
    class ActionHeader(ctypes.Structure):
        _fields_ = [("seq", ctypes.c_uint64), ("observation_seq", ctypes.c_uint32)]

    with pytest.raises(ImportError, match="ActionHeader does not match"):
        rc._check_layouts((ActionHeader,))
    rc._check_layouts((rc.ActionHeader, rc.ControlRequest))


def test_the_package_reexports_the_whole_exception_tree():
    import robottt
    from robottt import _engine

    errors = [n for n in _engine.__all__ if n.endswith("Error")]
    assert set(errors) <= set(robottt._ENGINE_NAMES), "robottt does not re-export every error"
    for name in errors:
        assert issubclass(getattr(robottt, name), robottt.EngineError), name
    assert not issubclass(robottt.EpisodeLogError, RuntimeError)
