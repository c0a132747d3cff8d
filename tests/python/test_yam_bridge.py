"""The YAM bridge (robottt.robots): the safety layer, the config, the loop on stub arms, and
whole episodes against the MuJoCo station served as two I2RT followers over portal.

The station's followers listen on loopback ports chosen free at run time. The policy is a
randomly initialised tiny checkpoint (actions near the ready pose), written once per module:
equality with the in-process rollout needs no training. The lock-step cases run the bridge
on a fake clock; the free-running and fault cases on the real one, the station stepping on
its own thread at 30 Hz.
"""

from __future__ import annotations

import json
import os
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("portal")
pytest.importorskip("robottt.sim.env")  # sets MUJOCO_GL=egl before mujoco loads
engine = pytest.importorskip("robottt._engine")

from robottt.export import save_policy  # noqa: E402
from robottt.model import PolicyConfig, RoboTTTPolicy  # noqa: E402
from robottt.robots import safety, yam  # noqa: E402
from robottt.robots.cameras import FilesCamera, OpenCVCamera, fit  # noqa: E402
from robottt.robots.errors import (  # noqa: E402
    CameraError,
    ConfigError,
    FollowerError,
    FollowerTimeout,
)
from robottt.robots.follower import parse_observations  # noqa: E402
from robottt.robots.sim_follower import SimStation  # noqa: E402
from robottt.sim import yam as station_yam  # noqa: E402

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[2]
SIDES = ("left", "right")
TASK = "reach-cued"
TASK_KW = dict(cue_steps=2, delay_steps=2, act_steps=16)  # 20 steps an episode
IMAGE = 24
# Generous deadlines for a loaded machine; the fault cases freeze a follower for good.
REAL_TIMING = dict(
    read_timeout_ms=150.0,
    command_timeout_ms=150.0,
    camera_timeout_ms=150.0,
    policy_deadline_ms=400.0,
    connect_timeout_s=20.0,
)
# Lock-step on a fake clock: real waits for the station's step, no deadline can pass.
LOCKSTEP_TIMING = dict(
    read_timeout_ms=20_000.0,
    command_timeout_ms=20_000.0,
    camera_timeout_ms=20_000.0,
    policy_deadline_ms=20_000.0,
    connect_timeout_s=20.0,
)
# Wide rate limits: only the joint limits act (the in-process rollout has no rate limits).
WIDE = dict(max_joint_speed=1e6, max_gripper_speed=1e6, max_tracking_error=1e6)


class FakeClock:
    """Seconds that pass only when slept (or advanced)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += max(0.0, float(s))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A random tiny policy: 1 camera (top) of 24x24, 8-step chunks, actions near home."""
    torch.manual_seed(0)
    cfg = PolicyConfig.preset(
        "tiny", d_model=64, n_heads=2, horizon=8, image_size=IMAGE, max_lang_tokens=16, n_cams=1
    )
    home = station_yam.home_action(gripper=0.5)
    norm = {
        "state": {"mean": home.tolist(), "std": [0.5] * cfg.state_dim},
        "action": {"mean": home.tolist(), "std": [0.05] * cfg.action_dim},
    }
    policy = RoboTTTPolicy(cfg, normalization=norm).eval()
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.endswith("gate_alpha"):
                p.fill_(0.5)  # open the temporal branch so the history matters
    path = tmp_path_factory.mktemp("yam") / "tiny.safetensors"
    save_policy(policy, path, camera_names=["top"])
    return path


def station(**kw) -> SimStation:
    return SimStation(TASK, task_kwargs=TASK_KW, cameras=("top",), image_size=IMAGE, **kw)


def config_for(st: SimStation, policy: dict, timing=REAL_TIMING, limits=None, faults=None):
    a = st.addresses
    return yam.BridgeConfig.from_dict(
        {
            "instruction": st.instruction,
            "followers": {"left": {"address": a["left"]}, "right": {"address": a["right"]}},
            "cameras": [{"name": "top", "source": "sim", "address": a["cameras"]}],
            "policy": policy,
            "timing": dict(timing),
            "limits": dict(limits or {}),
            "faults": dict(faults or {}),
        }
    )


# ---- the safety layer -----------------------------------------------------------------


def test_limits_are_i2rts_and_inside_the_stations():
    lo, hi = safety.arm_limits()
    assert lo.tolist() == [-2.61799, 0.0, 0.0, -1.69297, -1.5708, -2.0944, 0.0]
    assert hi.tolist() == [3.14159, 3.66519, 3.14159, 1.5708, 1.5708, 2.0944, 1.0]
    slo, shi = station_yam.joint_limits()
    blo, bhi = safety.bimanual_limits()
    # The station's limits are I2RT's rounded to 1e-4 rad: never narrower, at most 3e-5 wider.
    assert np.all(slo <= blo) and np.all(shi >= bhi)
    assert np.max(np.abs(slo - blo)) <= 3e-5 and np.max(np.abs(shi - bhi)) <= 3e-5


def test_speed_tracking_and_limit_rules():
    prev = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.5])
    far = prev + np.array([1.0, -1.0, 0.05, 0.0, 0.0, 0.0, -0.5])
    out = safety.limit_speed(far, prev, 0.1, 0.2)
    np.testing.assert_allclose(out, prev + [0.1, -0.1, 0.05, 0, 0, 0, -0.2])
    near = prev + 0.07
    assert safety.limit_speed(near, prev, 0.1, 0.1) is not near
    np.testing.assert_array_equal(safety.limit_speed(near, prev, 0.1, 0.1), near)  # bit for bit
    measured = prev + 0.5
    tr = safety.limit_tracking(far, measured, 0.2)
    np.testing.assert_allclose(tr[:6], np.clip(far[:6], measured[:6] - 0.2, measured[:6] + 0.2))
    assert tr[6] == far[6]  # the gripper is not held to its measured position
    wild = np.array([9.0, -9.0, 9.0, -9.0, 9.0, -9.0, 7.0])
    lo, hi = safety.arm_limits()
    np.testing.assert_array_equal(safety.clamp_to_limits(wild), np.clip(wild, lo, hi))
    with pytest.raises(ValueError, match="shape"):
        safety.clamp_to_limits(np.zeros(6))


def test_safe_command_is_always_inside_and_bounded():
    rng = np.random.default_rng(0)
    lim = safety.SafetyLimits(max_joint_speed=3.0, max_gripper_speed=2.0, max_tracking_error=0.3)
    lo, hi = safety.arm_limits()
    dt = 1 / 30
    for _ in range(500):
        prev = rng.uniform(lo, hi)
        target = prev + rng.normal(scale=2.0, size=7)
        target[rng.random(7) < 0.05] = np.nan
        measured = prev + rng.normal(scale=0.1, size=7)
        cmd, changed = safety.safe_command(target, prev, measured, lim, dt)
        assert np.all(cmd >= lo) and np.all(cmd <= hi)
        cmd2, _ = safety.safe_command(target, prev, None, lim, dt)
        assert np.all(np.abs(cmd2[:6] - prev[:6]) <= 3.0 * dt + 1e-12)
        assert abs(cmd2[6] - prev[6]) <= 2.0 * dt + 1e-12
        assert changed or np.array_equal(cmd, target)
    nan = np.full(7, np.nan)
    prev = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.5])
    cmd, changed = safety.safe_command(nan, prev, None, lim, dt)
    np.testing.assert_array_equal(cmd, prev)
    assert changed
    with pytest.raises(ValueError, match="max_joint_speed"):
        safety.SafetyLimits(max_joint_speed=0.0)


def test_reading_checks():
    ok = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.5])
    assert safety.reading_problem(ok, 0.05) is None
    bad = ok.copy()
    bad[1] = 3.66519 + 0.1
    assert "joint2" in safety.reading_problem(bad, 0.05)
    assert safety.reading_problem(bad, 0.2) is None
    bad[6] = np.nan
    assert "gripper = nan" in safety.reading_problem(bad, 0.2)


def test_observation_shapes_of_both_i2rt_servers():
    q7 = np.arange(7.0) / 10
    mcr = {"joint_pos": q7[:6], "joint_vel": np.zeros(6), "gripper_pos": q7[6:]}
    np.testing.assert_array_equal(parse_observations(mcr, "x"), q7)
    np.testing.assert_array_equal(parse_observations({"joint_pos": q7}, "x"), q7)  # minimum_gello
    with pytest.raises(FollowerError, match="joint_pos of 6"):
        parse_observations({"joint_pos": q7, "gripper_pos": [0.1]}, "follower left")
    with pytest.raises(FollowerError, match="no 'joint_pos'"):
        parse_observations({"pos": q7}, "follower left")


# ---- config ---------------------------------------------------------------------------


GOOD_TOML = """
rate_hz = 30
[followers]
left = { address = "127.0.0.1:1235" }
right = { address = "127.0.0.1:1234", read = "get_joint_pos" }
[timing]
read_timeout_ms = 8
[limits]
max_joint_speed = 2.0
[faults]
on_follower_loss = "hold"
[policy]
kind = "null"
horizon = 4
[episode]
steps = 30
[[cameras]]
name = "top"
source = "files"
path = "frames"
"""


def test_config_loads_and_names_bad_keys(tmp_path):
    p = tmp_path / "bridge.toml"
    p.write_text(GOOD_TOML)
    cfg = yam.BridgeConfig.load(p)
    assert cfg.right.read == "get_joint_pos" and cfg.left.address == "127.0.0.1:1235"
    assert cfg.limits.max_joint_speed == 2.0 and cfg.read_timeout_ms == 8
    assert cfg.on_follower_loss == "hold" and cfg.episode_steps == 30
    assert cfg.cameras[0].source == "files" and cfg.policy.horizon == 4
    cases = [
        (GOOD_TOML.replace("read_timeout_ms = 8", "read_timeout = 8"), r"unknown keys \['read_t"),
        (GOOD_TOML.replace("127.0.0.1:1235", "localhost"), "host:port"),
        (GOOD_TOML.replace("127.0.0.1:1235", "127.0.0.1:99999"), "not in 1..65535"),
        (GOOD_TOML.replace("max_joint_speed = 2.0", "max_joint_speed = -2.0"), "positive"),
        (GOOD_TOML.replace("steps = 30", "steps = 2.5"), "integer"),
        (GOOD_TOML.replace('"hold"', '"panic"'), "on_follower_loss must be one of"),
        (GOOD_TOML.replace('kind = "null"', 'kind = "engine"'), "checkpoint is required"),
        (GOOD_TOML.replace('source = "files"', 'source = "webcam"'), "source must be one of"),
        (GOOD_TOML.replace('path = "frames"', ""), r"\(files\) needs path"),
        (GOOD_TOML.replace("1234", "1235"), "same address"),
        (GOOD_TOML.replace("[followers]", "[follower]"), "unknown keys"),
        ("rate_hz = = 3", "not valid TOML"),
    ]
    for text, match in cases:
        p.write_text(text)
        with pytest.raises(ConfigError, match=match):
            yam.BridgeConfig.load(p)
    with pytest.raises(ConfigError, match="does not exist"):
        yam.BridgeConfig.load(tmp_path / "nope.toml")


# ---- cameras --------------------------------------------------------------------------


def test_fit_and_files_camera(tmp_path):
    frame = np.zeros((48, 64, 3), np.uint8)
    frame[:, :8] = 255  # a bright band at the left edge: cropped away, squashed in
    assert fit(frame, 24, "squash").shape == (24, 24, 3)
    assert fit(frame, 24, "crop")[:, :2].max() == 0
    assert fit(frame, 24, "squash")[:, :2].min() > 200
    flat = np.full((30, 50, 3), 77, np.uint8)
    np.testing.assert_array_equal(fit(flat, 16), np.full((16, 16, 3), 77, np.uint8))
    with pytest.raises(ConfigError, match="resize"):
        fit(frame, 24, "stretch")
    for i in range(2):
        np.save(tmp_path / f"f{i}.npy", np.full((8, 8, 3), i, np.uint8))
    cam = FilesCamera("top", tmp_path)
    cam.open()
    assert [int(cam.read(0.1)[0, 0, 0]) for _ in range(3)] == [0, 1, 0]
    (tmp_path / "f2.npy").write_bytes(b"not numpy")
    cam.open()
    cam.read(0.1), cam.read(0.1)
    with pytest.raises(CameraError, match="cannot read"):
        cam.read(0.1)
    with pytest.raises(CameraError, match="does not exist"):
        FilesCamera("top", tmp_path / "missing").open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="no image files"):
        FilesCamera("top", tmp_path / "empty").open()


def test_opencv_missing_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(CameraError, match="pip install opencv-python-headless"):
        OpenCVCamera("top", 0).open()


# ---- the loop on stub arms ------------------------------------------------------------


class StubFollower:
    """An arm that answers at once: its reading is ``q`` (or ``fail`` is raised)."""

    def __init__(self, name, q):
        self.name, self.q, self.fail, self.commands = name, np.array(q, float), None, []

    def connect(self, timeout_s):
        pass

    def close(self):
        pass

    def start_read(self):
        pass

    def finish_read(self, timeout_s):
        if self.fail is not None:
            raise self.fail
        return self.q.copy()

    def start_command(self, q):
        self.commands.append(np.array(q))
        return True

    def command_answered(self, timeout_s):
        return True

    def finish_command(self, timeout_s):
        pass


class StubCamera:
    name = "top"

    def open(self, timeout_s=1.0):
        pass

    def start(self):
        pass

    def read(self, timeout_s):
        return np.zeros((IMAGE, IMAGE, 3), np.uint8)

    def close(self):
        pass


class ScriptedPolicy:
    """Answers from a script: a chunk, a hold kind, ``"slow"`` (a chunk after 40 ms) or
    ``"raise"``; records each observation's state and is_first."""

    horizon = 4

    def __init__(self, clock, script, base):
        self.clock, self.script, self.base, self.seen = clock, list(script), base, []

    def begin_episode(self, seed):
        self.seen.clear()

    def step(self, obs, timeout_s):
        self.seen.append((obs["state"].copy(), obs["is_first"]))
        what = self.script.pop(0) if self.script else "ok"
        # row r of every chunk is base + 0.01 r: which row ran is readable from the command
        chunk = np.stack([self.base + 0.01 * r for r in range(self.horizon)]).astype(np.float32)
        if what == "slow":
            self.clock.sleep(0.040)
            return yam.Answer(chunk)
        if isinstance(what, float):  # a chunk after ``what`` seconds
            self.clock.sleep(what)
            return yam.Answer(chunk)
        if what == "ok":
            return yam.Answer(chunk)
        return yam.Answer(None, what, f"scripted {what}")

    def close(self):
        pass


def stub_bridge(script, **cfg_kw):
    clock = FakeClock()
    home = station_yam.home_action(gripper=0.5)
    followers = {s: StubFollower(s, home[7 * k : 7 * k + 7]) for k, s in enumerate(SIDES)}
    cfg = yam.BridgeConfig(
        left=yam.FollowerConfig("127.0.0.1:1"),
        right=yam.FollowerConfig("127.0.0.1:2"),
        policy=yam.PolicySpec(kind="null", execute=cfg_kw.pop("execute", 3)),
        **cfg_kw,
    )
    policy = ScriptedPolicy(clock, script, home)
    bridge = yam.Bridge(
        cfg,
        followers,
        [StubCamera()],
        policy,
        image_size=IMAGE,
        instruction="x",
        clock=clock,
        sleep=clock.sleep,
    )
    return bridge, followers, policy, clock


def test_holds_deadline_misses_and_chunk_rows_on_stub_arms():
    script = ["ok", "ok", "daemon_hold", "ok", "ok", "slow", "ok", "policy_error", "ok"]
    bridge, followers, policy, clock = stub_bridge(script, policy_deadline_ms=25.0)
    ep = bridge.run_episode(seed=1, steps=len(script))
    assert ep["status"] == "done" and ep["steps"] == len(script)
    holds = [t.hold for t in bridge.ticks]
    assert holds == [
        None,
        None,
        "daemon_hold",
        None,
        None,
        "deadline_miss",
        None,
        "policy_error",
        None,
    ]
    assert ep["events"] == {"daemon_hold": 1, "deadline_miss": 1, "policy_error": 1, "overrun": 1}
    # Rows executed: 0, 1, hold, then a fresh chunk from row 0: 0, 1, hold, 0, hold, 0.
    home = station_yam.home_action(gripper=0.5)
    rows = [
        None if t.action is None else round(float(t.action[0] - home[0]) / 0.01)
        for t in bridge.ticks
    ]
    assert rows == [0, 1, None, 0, 1, None, 0, None, 0]
    left = [c for c in followers["left"].commands]
    for k, t in enumerate(bridge.ticks):  # a hold sends the previous command again
        if t.hold is not None:
            np.testing.assert_array_equal(left[k], left[k - 1])
    assert [first for _, first in policy.seen] == [True] + [False] * (len(script) - 1)
    s = bridge.summary()
    assert s["holds"] == 3 and s["missed_deadlines"] == 2 and s["ticks"] == len(script)
    assert s["commands_sent"] == {"left": len(script), "right": len(script)}


def test_a_command_phase_evens_the_command_period():
    script = [0.0, 0.012, 0.003, 0.015, 0.0, 0.009]
    periods = {}
    for phase in (0.0, 18.0):
        bridge, *_ = stub_bridge(list(script), command_phase_ms=phase)
        bridge.run_episode(seed=0, steps=len(script))
        sent = np.array([t.sent_at["left"] for t in bridge.ticks])
        periods[phase] = np.diff(sent) * 1e3
        assert bridge.summary()["missed_deadlines"] == 0
    assert np.ptp(periods[0.0]) > 10  # sent as soon as ready: the policy's time shows
    np.testing.assert_allclose(periods[18.0], 1e3 / 30)  # at a fixed phase: none of it


class SlowAckFollower(StubFollower):
    """A stub arm whose acknowledgement of each command comes ``ack_s`` after it was sent."""

    def __init__(self, name, q, clock, ack_s):
        super().__init__(name, q)
        self.clock, self.ack_s, self.sent_at, self.timeouts = clock, ack_s, None, 0

    def start_command(self, q):
        self.sent_at = self.clock()
        return super().start_command(q)

    def command_answered(self, timeout_s):
        left = self.sent_at + self.ack_s - self.clock()
        self.clock.sleep(min(max(0.0, left), max(0.0, timeout_s)))
        return self.clock() >= self.sent_at + self.ack_s - 1e-12

    def finish_command(self, timeout_s):
        if self.clock() < self.sent_at + self.ack_s - 1e-12:
            self.timeouts += 1
            raise FollowerTimeout("follower: no answer to command_joint_pos by its deadline")


def test_a_slow_acknowledgement_never_delays_a_tick():
    # Acks come 45 ms after each command, more than the period and less than the timeout:
    # each is taken at a later settle, every tick starts at its own slot.
    bridge, followers, policy, clock = stub_bridge([], command_timeout_ms=60.0)
    home = station_yam.home_action(gripper=0.5)
    for k, side in enumerate(SIDES):
        followers[side] = SlowAckFollower(side, home[7 * k : 7 * k + 7], clock, ack_s=0.045)
    bridge.followers = followers
    t_start = clock()
    ep = bridge.run_episode(seed=0, steps=12)
    assert ep["status"] == "done" and "overrun" not in ep["events"], ep
    starts = np.array([t.t for t in bridge.ticks]) - t_start
    np.testing.assert_allclose(starts, np.arange(12) / 30, atol=1e-9)
    assert followers["left"].timeouts == 0 and "follower_timeout" not in ep["events"]
    # An ack later than the timeout is still a follower timeout.
    bridge, followers, policy, clock = stub_bridge([], command_timeout_ms=30.0)
    for k, side in enumerate(SIDES):
        followers[side] = SlowAckFollower(side, home[7 * k : 7 * k + 7], clock, ack_s=0.045)
    bridge.followers = followers
    ep = bridge.run_episode(seed=0, steps=6)
    assert ep["events"].get("follower_timeout", 0) >= 2 * 5 and "overrun" not in ep["events"]


def test_realtime_priority_holds_for_the_loop_only():
    with pytest.raises(ConfigError, match="realtime_priority"):
        yam.BridgeConfig.from_dict(
            {
                "followers": {"left": {"address": "h:1"}, "right": {"address": "h:2"}},
                "policy": {"kind": "null"},
                "timing": {"realtime_priority": 100},
            }
        )
    with pytest.raises(ConfigError, match="realtime_priority must be >= 0"):
        yam.BridgeConfig.from_dict(
            {
                "followers": {"left": {"address": "h:1"}, "right": {"address": "h:2"}},
                "policy": {"kind": "null"},
                "timing": {"realtime_priority": -1},
            }
        )
    bridge, followers, policy, clock = stub_bridge([], realtime_priority=20)
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        bridge.connect()
    except ConfigError as e:  # a user the OS refuses real time: the reason, before anything moves
        assert "realtime_priority" in str(e) and "SCHED_FIFO" in str(e)
        return
    seen = []
    step = policy.step
    policy.step = lambda obs, t: seen.append(os.sched_getscheduler(0)) or step(obs, t)
    ep = bridge.run_episode(seed=0, steps=3)
    assert ep["status"] == "done" and seen == [os.SCHED_FIFO] * 3
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before


def test_speed_limit_and_a_follower_error_on_stub_arms():
    bridge, followers, policy, clock = stub_bridge([], max_hold_s=0.0)
    policy.base = policy.base + 1.0  # every joint 1 rad away: the speed rule spreads it out
    ep = bridge.run_episode(seed=0, steps=5)
    left = np.stack(followers["left"].commands)
    steps = np.abs(np.diff(np.vstack([followers["left"].q, left]), axis=0))
    assert np.all(steps[:, :6] <= 3.0 / 30 + 1e-12) and np.all(steps[:, 6] <= 3.0 / 30 + 1e-12)
    assert bridge.summary()["clamped_commands"]["left"] == 5 and ep["holds"] == 0
    followers["right"].fail = FollowerError("follower right: get_observations failed (boom)")
    n_left = len(followers["left"].commands)
    ep = bridge.run_episode(seed=0, steps=4)
    assert ep["status"].startswith("stopped: could not start")  # an episode needs both arms
    assert len(followers["left"].commands) == n_left


# ---- against the station --------------------------------------------------------------


class RecordingEnv:
    """The station env, recording the action the rollout offers at each step."""

    def __init__(self, env):
        self.env, self.offered = env, []

    def step(self, action):
        self.offered.append(np.array(action, dtype=np.float32))
        return self.env.step(action)

    def __getattr__(self, name):
        return getattr(self.env, name)


def test_lockstep_actions_equal_the_in_process_rollout(ckpt):
    from robottt import sim
    from robottt.rollout.drivers import make_driver
    from robottt.rollout.runner import run_episode

    seeds, execute = (3, 4), 4
    env = RecordingEnv(sim.make(TASK, cameras=("top",), image_size=IMAGE, **TASK_KW))
    driver = make_driver(ckpt, engine="rust")
    ref = {}
    for seed in seeds:
        env.offered = []
        episode, _ = run_episode(env, driver, seed, execute=execute)
        ref[seed] = (env.offered, episode)
    env.close()

    clock = FakeClock()
    with station(lockstep=True) as st:
        policy = {"kind": "engine", "checkpoint": str(ckpt), "execute": execute}
        cfg = config_for(st, policy, timing=LOCKSTEP_TIMING, limits=WIDE)
        bridge = yam.build(cfg, clock=clock, sleep=clock.sleep)
        bridge.connect()
        try:
            for seed in seeds:
                st.reset(seed)
                n0 = len(bridge.ticks)
                ep = bridge.run_episode(seed, steps=1000, stop=lambda: st.done)
                ticks = bridge.ticks[n0:]
                offered, episode = ref[seed]
                assert ep["status"] == "done" and ep["holds"] == 0 and ep["events"] == {}
                assert len(ticks) == len(offered) == len(episode) > 0
                for t, (tick, want) in enumerate(zip(ticks, offered)):
                    np.testing.assert_array_equal(tick.action, want, err_msg=f"seed {seed} t {t}")
                    np.testing.assert_array_equal(tick.chunk, episode.action_chunk[t])
                    sent = np.concatenate([tick.commands[s] for s in SIDES])
                    np.testing.assert_array_equal(sent, want.astype(np.float64))
                np.testing.assert_array_equal(np.stack(st.applied), episode.action)
        finally:
            bridge.close()
        assert st.violations == []


def test_free_running_episode_completes_inside_the_limits(ckpt):
    with station() as st:
        policy = {"kind": "engine", "checkpoint": str(ckpt), "execute": 4}
        bridge = yam.build(config_for(st, policy, faults={"max_hold_s": 0.0}))
        bridge.connect()
        try:
            st.reset(5)
            ep = bridge.run_episode(5, steps=200, stop=lambda: st.done)
        finally:
            bridge.close()
        assert ep["status"] == "done" and st.done
        assert [r["seed"] for r in st.results] == [5]
        assert st.violations == [] and st.error is None
        assert min(st.commands.values()) >= ep["steps"] / 2 > 0
        lo, hi = safety.arm_limits()
        for tick in bridge.ticks:
            for q in tick.commands.values():
                assert np.all(q >= lo) and np.all(q <= hi)


def run_with_fault(ckpt, inject, steps, faults=None, timing=REAL_TIMING):
    """One free-running episode with ``inject(station, step)`` called at each tick."""
    st = station().start()
    try:
        policy = {"kind": "engine", "checkpoint": str(ckpt), "execute": 2}
        bridge = yam.build(config_for(st, policy, timing=timing, faults=faults))
        bridge.connect()
        try:
            ep = bridge.run_episode(1, steps=steps, on_tick=lambda k: inject(st, k))
        finally:
            bridge.close()
    finally:
        st.stop()
    assert st.violations == [] and st.error is None
    return ep, bridge, st


def test_a_follower_that_stops_answering_is_held_then_lost(ckpt):
    def freeze(st, k):
        if k == 3:
            st.freeze("right")

    ep, bridge, st = run_with_fault(ckpt, freeze, 60, faults={"follower_lost_ms": 250.0})
    assert ep["status"] == "stopped: follower right lost", ep
    assert ep["events"]["follower_timeout"] >= 1 and ep["events"]["follower_lost"] == 1
    assert ep["holds"] >= 1 and ep["steps"] < 60
    held = bridge.ticks[3:]  # from the freeze on, every tick holds
    assert held and all(t.hold == "follower" for t in held)
    last = bridge.ticks[2].commands["left"]
    for t in held:  # the live arm holds its last command
        np.testing.assert_array_equal(t.commands["left"], last)


def test_a_lost_follower_is_not_commanded_and_comes_back(ckpt):
    def freeze(st, k):
        if k == 3:
            st.freeze("right")
        if k == 14:
            st.freeze("right", False)

    # lost after 300 ms: 11 frozen ticks take at least 367 ms
    faults = {"follower_lost_ms": 300.0, "on_follower_loss": "hold", "max_hold_s": 0.0}
    ep, bridge, st = run_with_fault(ckpt, freeze, 26, faults=faults)
    assert ep["status"] == "done" and ep["steps"] == 26, ep
    kinds = [e.kind for e in bridge.events if e.where == "right"]
    assert "follower_lost" in kinds and "follower_back" in kinds[kinds.index("follower_lost") :]
    lost = [t.step for t in bridge.ticks if "right" not in t.commands]
    assert lost and lost[-1] < 26 - 1  # commanded again once it answered
    assert any(t.hold is None for t in bridge.ticks[lost[-1] + 1 :])  # acting again


def test_an_out_of_limits_reading_holds_and_an_i2rt_error_too(ckpt):
    def offset(st, k):
        j2 = st.measured()[1]
        if k == 3:  # 0.12 rad past joint 2's upper limit: beyond our tolerance, within i2rt's
            st.offset_reading("left", [0, safety.I2RT_UPPER[1] + 0.12 - j2, 0, 0, 0, 0, 0])
        if k == 6:  # 0.5 rad past: i2rt raises instead of answering
            st.offset_reading("left", [0, safety.I2RT_UPPER[1] + 0.5 - j2, 0, 0, 0, 0, 0])
        if k == 9:
            st.offset_reading("left", None)

    # bad readings for 6 ticks must not count as a lost follower, however slow the ticks
    faults = {"max_hold_s": 0.0, "follower_lost_ms": 60_000.0}
    ep, bridge, st = run_with_fault(ckpt, offset, 16, faults=faults)
    assert ep["status"] == "done", ep
    assert ep["events"]["reading_out_of_limits"] >= 1
    assert ep["events"]["follower_error"] >= 1  # the i2rt-style refusal
    assert any("joint limit violation" in e.detail for e in bridge.events)
    assert all(bridge.ticks[k].hold is not None for k in range(3, 9))
    assert any(t.hold is None for t in bridge.ticks[10:])  # acting again


def test_a_failing_camera_holds_then_stops_after_max_hold(ckpt):
    def fail(st, k):
        if k == 2:
            st.fail_camera("top")

    ep, bridge, st = run_with_fault(ckpt, fail, 100, faults={"max_hold_s": 0.3})
    assert ep["status"].startswith("stopped: held for"), ep
    assert ep["events"]["camera_failure"] >= 2
    assert any("camera top failed (injected)" in e.detail for e in bridge.events)
    assert all(t.hold is not None for t in bridge.ticks[2:])


def test_main_runs_a_config_file(tmp_path, capsys):
    with station() as st:
        a = st.addresses
        p = tmp_path / "bridge.toml"
        p.write_text(
            f'[followers]\nleft = {{ address = "{a["left"]}" }}\n'
            f'right = {{ address = "{a["right"]}" }}\n'
            f"[timing]\n"
            + "".join(f"{k} = {v}\n" for k, v in REAL_TIMING.items())
            + '[policy]\nkind = "null"\nimage_size = 24\n'
            f'[[cameras]]\nname = "top"\nsource = "sim"\naddress = "{a["cameras"]}"\n'
        )
        out = tmp_path / "summary.json"
        assert yam.main(["--config", str(p), "--steps", "6", "--summary", str(out)]) == 0
        s = json.loads(out.read_text())
        assert s["ticks"] == 6 and s["episodes"][0]["status"] == "done"
        assert st.violations == []
    p.write_text("[followers]\nleft = 3\n")
    assert yam.main(["--config", str(p)]) == 2
    assert "[followers] left is missing" in capsys.readouterr().err


# ---- through the daemon ---------------------------------------------------------------


def test_an_episode_through_the_daemon(ckpt):
    pytest.importorskip("iceoryx2")
    from robottt.rollout.serve import ServeProcess, serve_binary

    robot = f"pytest-yam-{uuid.uuid4().hex[:8]}"
    guard = ("--max-velocity", "10", "--max-gripper-step", "1", "--stale-ms", "0")
    daemon = ServeProcess(serve_binary(quiet=True), ckpt, robot, extra_args=guard)
    try:
        clock = FakeClock()
        with station(lockstep=True) as st:
            policy = {"kind": "daemon", "checkpoint": str(ckpt), "robot": robot, "execute": 4}
            bridge = yam.build(
                config_for(st, policy, timing=LOCKSTEP_TIMING), clock=clock, sleep=clock.sleep
            )
            bridge.connect()
            try:
                st.reset(2)
                ep = bridge.run_episode(2, steps=1000, stop=lambda: st.done)
            finally:
                bridge.close()
            assert ep["status"] == "done" and ep["holds"] == 0 and ep["events"] == {}, ep
            assert ep["steps"] == st.step_count > 0 and st.violations == []
            assert all(t.chunk is not None and t.chunk.shape == (8, 14) for t in bridge.ticks)
    finally:
        daemon.stop()


def test_the_documented_config_is_a_valid_config():
    import re

    try:
        import tomllib
    except ImportError:  # Python < 3.11
        import tomli as tomllib
    text = (Path(__file__).resolve().parents[2] / "docs" / "robots.md").read_text()
    block = re.search(r"```toml\n# bridge.toml\n(.*?)```", text, re.S)
    assert block, "docs/robots.md lost its bridge.toml example"
    cfg = yam.BridgeConfig.from_dict(tomllib.loads(block.group(1)))
    assert cfg.realtime_priority == 50 and cfg.command_phase_ms == 30
    assert cfg.left.address == "192.168.1.20:1235" and [c.name for c in cfg.cameras] == [
        "top",
        "left_wrist",
    ]
