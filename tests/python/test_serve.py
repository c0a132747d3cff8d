"""End to end: ``robottt-serve`` as a subprocess, driven by ``robottt.client.RobotClient``.

The daemon serves a randomly initialised tiny checkpoint with ``--seed``; the in-process
``robottt._engine.Policy`` loaded from the same file, seeded the same, sees the same
observations. The daemon draws the flow-matching noise from the policy's seeded
generator (reseeded at every reset, with the reset's seed or else ``--seed``), so both
produce the same chunks. Each test uses its own robot name (service names), log folder
and daemon.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
engine = pytest.importorskip("robottt._engine")
pytest.importorskip("iceoryx2")

from robottt import client as rc  # noqa: E402
from robottt import episode_log  # noqa: E402
from robottt.export import save_policy  # noqa: E402
from robottt.model import PolicyConfig, RoboTTTPolicy  # noqa: E402

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "assets" / "yam_bimanual.urdf"
INSTRUCTION = "put the red cube in the box"
SEED = 7
RESTART_AT = 250  # an is_first observation in the middle of the 500
# Small and quick: 2 cameras of 24x24, d_model 64, 8-step chunks, 14-D state and action.
SHRINK = dict(d_model=64, n_heads=2, horizon=8, image_size=24, max_lang_tokens=16, n_cams=2)


def yam_limits() -> tuple[np.ndarray, np.ndarray]:
    """Lower/upper limits of the 14-D action: URDF joints, grippers in [0, 1]."""
    joints = {j.get("name"): j.find("limit") for j in ET.parse(URDF).getroot().iter("joint")}
    lo, hi = [], []
    for side in ("left", "right"):
        for k in range(1, 7):
            lim = joints[f"{side}_joint{k}"]
            lo.append(float(lim.get("lower")))
            hi.append(float(lim.get("upper")))
        lo.append(0.0)
        hi.append(1.0)
    return np.array(lo), np.array(hi)


def write_checkpoint(path: Path, action_std: float, seed: int = 0) -> PolicyConfig:
    """A random tiny policy whose actions are (mid-range + action_std x net output)."""
    torch.manual_seed(seed)
    cfg = PolicyConfig.preset("tiny", **SHRINK)
    lo, hi = yam_limits()
    rng = np.random.default_rng(seed)
    norm = {
        "state": {"mean": [0.0] * cfg.state_dim, "std": (0.5 + rng.random(cfg.state_dim)).tolist()},
        "action": {"mean": ((lo + hi) / 2).tolist(), "std": [action_std] * cfg.action_dim},
    }
    policy = RoboTTTPolicy(cfg, normalization=norm).eval()
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.endswith("gate_alpha"):
                p.fill_(0.5)  # open the temporal branch so the state matters
    save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
    return cfg


LOWER, UPPER = yam_limits()
MID = ((LOWER + UPPER) / 2).astype(np.float32)


def observation(cfg: PolicyConfig, rng: np.random.Generator, t: int) -> dict:
    """Random images; a state near mid-range (the guard's velocity limit counts from the
    observed state at an episode's first step)."""
    s = cfg.image_size
    return {
        "images": rng.integers(0, 256, size=(cfg.n_cams, s, s, 3), dtype=np.uint8),
        "state": (MID + 0.1 * rng.normal(size=cfg.state_dim)).astype(np.float32),
        "instruction": INSTRUCTION,
        "is_first": t == 0,
    }


@pytest.fixture(scope="module")
def serve_bin() -> Path:
    """The robottt-serve binary, built (debug profile) if needed."""
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.skip("cargo is not installed: cannot build robottt-serve")
    subprocess.run(
        [cargo, "build", "-q", "-p", "robottt-serve", "--bin", "robottt-serve"],
        cwd=ROOT,
        check=True,
    )
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    exe = target / "debug" / "robottt-serve"
    assert exe.is_file(), f"cargo build did not produce {exe}"
    return exe


class Daemon:
    """A robottt-serve subprocess; its stderr collected line by line."""

    def __init__(self, exe: Path, robot: str, *args: str):
        self.robot = robot
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [str(exe), "--robot", robot, "--stats-every-s", "0", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.wait_for("ready", 60)

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in self.lines:
                if text in line:
                    return line
            if self.proc.poll() is not None:
                self._reader.join(5)
                raise AssertionError(
                    f"robottt-serve exited with {self.proc.returncode}:\n" + "\n".join(self.lines)
                )
            time.sleep(0.02)
        raise AssertionError(
            f"no {text!r} from robottt-serve within {timeout} s:\n" + "\n".join(self.lines)
        )

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        rc_ = self.proc.wait(30)
        self._reader.join(5)
        self.proc.stderr.close()
        return rc_

    def kill9(self) -> None:
        self.proc.kill()
        self.proc.wait(30)
        self._reader.join(5)
        self.proc.stderr.close()


def robot_name(tag: str) -> str:
    return f"pytest-{tag}-{uuid.uuid4().hex[:8]}"


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("serve") / "in_limits.safetensors"
    cfg = write_checkpoint(path, action_std=0.01)
    return path, cfg


def in_process(path: Path) -> "engine.Policy":
    eng = engine.Policy.load(str(path))
    eng.set_seed(SEED)
    return eng


def serve_args(path: Path, log_dir: Path, *extra: str) -> list:
    return [
        "--checkpoint",
        str(path),
        "--log-dir",
        str(log_dir),
        "--seed",
        str(SEED),
        "--instruction",
        INSTRUCTION,
        "--max-velocity",
        "1.0",
        "--max-gripper-step",
        "1.0",
        *extra,
    ]


def start(serve_bin, path, tmp_path, tag, *extra):
    log_dir = tmp_path / "logs"
    return Daemon(serve_bin, robot_name(tag), *serve_args(path, log_dir, *extra)), log_dir


def test_500_steps_match_the_engine_and_are_logged(serve_bin, ckpt, tmp_path):
    path, cfg = ckpt
    d, log_dir = start(serve_bin, path, tmp_path, "e2e")
    eng = in_process(path)
    rng = np.random.default_rng(1)
    sent, chunks = [], []
    try:
        with rc.RobotClient(d.robot, timeout=10) as client:
            for t in range(500):
                obs = observation(cfg, rng, t)
                obs["is_first"] = t in (0, RESTART_AT)
                reply = client.send(obs)
                assert reply.ok, (t, reply.reason_name)
                assert reply.observation_seq > (chunks[-1][0] if chunks else 0)
                if obs["is_first"]:
                    eng.set_seed(SEED)  # the daemon reseeds at every episode start
                want = eng.step(obs)
                # Same code, same inputs, same noise stream: the same floats.
                np.testing.assert_array_equal(reply.chunk, want, err_msg=f"step {t}")
                sent.append(obs)
                chunks.append((reply.observation_seq, want))
            stats = client.stats()
        assert stats["steps"] == 500 and stats["holds"] == 0 and stats["ok"] == 500
        assert stats["clamped"] == 0, "the in-limits checkpoint must pass the guard untouched"
        assert stats["context_len"] == 500 - RESTART_AT
        assert 0 < stats["p50_ns"] <= stats["p99_ns"] <= stats["max_latency_ns"]
    finally:
        assert d.stop() == 0, "\n".join(d.lines)
    assert any("episode log finished" in line for line in d.lines)

    # An is_first observation starts a new episode: two files of 250 steps.
    files = sorted(log_dir.glob("*.mcap"))
    assert len(files) == 2, files
    from mcap.reader import make_reader

    for k, f in enumerate(files):
        # The official reader: a finished file with a summary, one message per step per channel.
        counts: dict[str, int] = {}
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_summary() is not None
            for _schema, channel, _message in reader.iter_messages():
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
        for topic in (
            "/observation/state",
            "/camera/cam0",
            "/camera/cam1",
            "/action/chunk",
            "/action/applied",
            "/step",
            "/policy/latency",
        ):
            assert counts.get(topic) == 250, (f, topic, counts)

        ep = episode_log.read_episode(f)
        part = slice(k * RESTART_AT, (k + 1) * RESTART_AT)
        assert len(ep) == 250 and ep.truncation is None
        assert ep.success is None  # SIGTERM: outcome unknown
        np.testing.assert_array_equal(ep.state, np.stack([o["state"] for o in sent[part]]))
        np.testing.assert_array_equal(ep.images, np.stack([o["images"] for o in sent[part]]))
        np.testing.assert_array_equal(ep.action_chunk, np.stack([c for _, c in chunks[part]]))
        np.testing.assert_array_equal(ep.action, ep.action_chunk[:, 0, :])
        assert bool(ep.is_first[0]) and not ep.is_first[1:].any()
        assert ep.latency_ns is not None and (ep.latency_ns > 0).all()
        assert ep.instruction == INSTRUCTION and ep.robot == d.robot


@pytest.mark.parametrize("spin_us", [0, 300], ids=["no-spin", "spin-300us"])
def test_bad_input_gets_a_hold_with_its_reason_and_the_daemon_keeps_serving(
    serve_bin, ckpt, tmp_path, spin_us
):
    # The same answers whether the daemon and the client spin before they sleep or not.
    path, cfg = ckpt
    d, _ = start(serve_bin, path, tmp_path, "bad", "--spin-us", str(spin_us))
    assert f"spin {spin_us} us" in d.wait_for("ready", 1)
    rng = np.random.default_rng(2)
    try:
        with rc.RobotClient(d.robot, timeout=10, spin_us=spin_us) as client:
            first = client.step(observation(cfg, rng, 0))
            assert first.shape == (cfg.horizon, cfg.action_dim)
            s = cfg.image_size

            def bad(change=None, **obs_change) -> rc.Reply:
                """Sends an observation spoiled by ``obs_change`` (dict fields) or by
                ``change(header, images)`` (which may return a replacement payload)."""
                h, images = client.header({**observation(cfg, rng, 1), **obs_change})
                payload = change(h, images) if change else None
                r = client.send_raw(h, images if payload is None else payload)
                assert not r.ok
                return r

            wrong_size = rng.integers(0, 255, (cfg.n_cams, s + 1, s, 3), dtype=np.uint8)
            cases = {
                "image_shape_mismatch": bad(images=wrong_size),
                "state_dim_mismatch": bad(state=np.zeros(cfg.state_dim - 1, np.float32)),
                "non_finite_state": bad(state=np.full(cfg.state_dim, np.nan, np.float32)),
                "unknown_flags": bad(lambda h, im: setattr(h, "flags", 0x80)),
                "payload_length_mismatch": bad(lambda h, im: im.reshape(-1)[:-1]),
                "image_shape_out_of_bounds": bad(lambda h, im: setattr(h, "n_cams", 0)),
                "state_dim_over_capacity": bad(lambda h, im: setattr(h, "state_dim", 40)),
                "stale": bad(
                    lambda h, im: setattr(h, "stamp_ns", time.monotonic_ns() - 5_000_000_000)
                ),
            }
            for name, r in cases.items():
                assert r.reason_name == name, (name, r.reason_name)
                # The hold target is the last applied command, repeated over the chunk.
                assert r.chunk is not None and np.array_equal(
                    r.chunk, np.repeat(first[:1], cfg.horizon, 0)
                )
            # A sequence number that goes back.
            client._seq -= 10
            r = client.send(observation(cfg, rng, 1))
            assert not r.ok and r.reason_name == "out_of_order"
            client._seq += 20
            with pytest.raises(rc.HoldError, match="non_finite_state"):
                client.step(
                    {
                        **observation(cfg, rng, 1),
                        "state": np.array([np.inf] * cfg.state_dim, np.float32),
                    }
                )
            # Still serving.
            ok = client.step(observation(cfg, rng, 1))
            assert ok.shape == (cfg.horizon, cfg.action_dim) and np.isfinite(ok).all()
            stats = client.stats()
            assert stats["holds"] == len(cases) + 2 and stats["ok"] == 2
            # Context-only steps advance the state without an action.
            assert (
                client.step({"images": observation(cfg, rng, 1)["images"], "context_only": True})
                is None
            )
            assert client.stats()["context_len"] == 3
            # An unknown control command is refused with a message, not a crash.
            with pytest.raises(rc.ControlError, match="unknown command"):
                client._control(99)
            with pytest.raises(rc.ControlError, match="cannot read"):
                client.restore(str(tmp_path / "missing.bin"))
    finally:
        assert d.stop() == 0, "\n".join(d.lines)


def test_guard_clamps_out_of_limit_actions_and_reports_it(serve_bin, tmp_path):
    path = tmp_path / "wild.safetensors"
    cfg = write_checkpoint(path, action_std=3.0, seed=3)
    robot = robot_name("guard")
    max_step = 0.05
    d = Daemon(
        serve_bin,
        robot,
        "--checkpoint",
        str(path),
        "--log-dir",
        str(tmp_path / "logs"),
        "--seed",
        str(SEED),
        "--instruction",
        INSTRUCTION,
        "--max-velocity",
        str(max_step),
        "--max-gripper-step",
        "0.1",
    )
    eng = in_process(path)
    lo, hi = yam_limits()
    rng = np.random.default_rng(4)
    raw_out_of_limits = 0
    try:
        with rc.RobotClient(robot, timeout=10) as client:
            prev = None
            for t in range(20):
                obs = observation(cfg, rng, t)
                obs["state"] = ((lo + hi) / 2).astype(np.float32)
                chunk = client.step(obs)
                raw = eng.step(obs)
                raw_out_of_limits += int(((raw < lo) | (raw > hi)).any())
                assert ((chunk >= lo - 1e-6) & (chunk <= hi + 1e-6)).all()
                start_row = obs["state"] if prev is None else prev
                steps = np.abs(np.diff(np.vstack([start_row[None], chunk]), axis=0))
                limit = np.array([max_step] * 6 + [0.1] + [max_step] * 6 + [0.1])
                assert (steps <= limit + 1e-6).all(), steps.max(axis=0)
                prev = chunk[0]
            stats = client.stats()
        assert raw_out_of_limits > 0
        assert stats["clamped"] == 20 and stats["clamped_values"] > 0
    finally:
        assert d.stop() == 0
    ep = episode_log.read_episode(next((tmp_path / "logs").glob("*.mcap")))
    # The log keeps what the policy asked for (/action/chunk) and what was sent (/action/applied).
    assert ((ep.action_chunk < lo) | (ep.action_chunk > hi)).any()
    assert ((ep.action >= lo - 1e-6) & (ep.action <= hi + 1e-6)).all()


def test_control_reset_context_snapshot_restore(serve_bin, ckpt, tmp_path):
    path, cfg = ckpt
    d, log_dir = start(serve_bin, path, tmp_path, "ctl")
    eng = in_process(path)
    rng = np.random.default_rng(5)
    try:
        with rc.RobotClient(d.robot, timeout=20) as client:
            for t in range(5):
                obs = observation(cfg, rng, t)
                np.testing.assert_array_equal(client.step(obs), eng.step(obs))
            snap = tmp_path / "state.bin"
            r = client.snapshot(snap)
            assert r["context_len"] == 5
            assert snap.read_bytes() == eng.state()
            saved = eng.state()
            for t in range(3):
                obs = observation(cfg, rng, 5 + t)
                np.testing.assert_array_equal(client.step(obs), eng.step(obs))
            assert client.restore(snap)["context_len"] == 5
            eng.restore(saved)
            obs = observation(cfg, rng, 8)
            np.testing.assert_array_equal(client.step(obs), eng.step(obs))

            # Context from an MCAP episode log: its frames through observe_context.
            ctx = tmp_path / "context.mcap"
            meta = {
                "robot": "yam-bimanual",
                "task": "demo",
                "instruction": INSTRUCTION,
                "seed": 0,
                "fps": 30.0,
                "camera_names": ["cam0", "cam1"],
                "image_height": cfg.image_size,
                "image_width": cfg.image_size,
                "state_dim": cfg.state_dim,
                "action_dim": cfg.action_dim,
                "action_horizon": 0,
            }
            frames = [observation(cfg, rng, t) for t in range(4)]
            with episode_log.EpisodeLogWriter(ctx, meta) as w:
                for t, f in enumerate(frames):
                    w.write_step(
                        t,
                        state=np.zeros(cfg.state_dim, np.float32),
                        images=f["images"],
                        is_first=t == 0,
                        context_only=True,
                        supervise=False,
                        source=3,
                    )
            r = client.load_context(ctx)
            assert "fed 4 context steps" in r["message"] and r["context_len"] == 10
            for f in frames:
                eng.observe_context({"images": f["images"], "instruction": INSTRUCTION})
            obs = observation(cfg, rng, 9)
            np.testing.assert_array_equal(client.step(obs), eng.step(obs))
            with pytest.raises(rc.ControlError, match="camera"):
                bad_meta = dict(meta, camera_names=["cam0"])
                bad = tmp_path / "one_cam.mcap"
                with episode_log.EpisodeLogWriter(bad, bad_meta) as w:
                    w.write_step(
                        0,
                        state=np.zeros(cfg.state_dim, np.float32),
                        images=frames[0]["images"][:1],
                        is_first=True,
                        context_only=True,
                        supervise=False,
                    )
                client.load_context(bad)

            # Reset: W0 and the seed again, a new episode file.
            r = client.reset()
            assert r["context_len"] == 0
            eng.reset()
            eng.set_seed(SEED)
            for t in range(3):
                obs = observation(cfg, rng, t)
                obs["is_first"] = False
                np.testing.assert_array_equal(client.step(obs), eng.step(obs))
    finally:
        assert d.stop() == 0
    files = sorted(log_dir.glob("*.mcap"))
    assert [len(episode_log.read_episode(f)) for f in files] == [10, 3]


def test_a_reset_seed_is_the_episodes_noise_and_the_daemon_driver_sends_it(
    serve_bin, ckpt, tmp_path
):
    from robottt.rollout.drivers import DaemonDriver

    path, cfg = ckpt
    d, log_dir = start(serve_bin, path, tmp_path, "seed")
    rng = np.random.default_rng(9)
    frames = [observation(cfg, rng, t) for t in range(4)]  # frames[0] is_first: it reseeds too
    eng = engine.Policy.load(str(path))
    try:
        with rc.RobotClient(d.robot, timeout=20) as client:

            def episode(seed):
                assert client.reset(seed=seed)["context_len"] == 0
                return np.stack([client.step(f) for f in frames])

            a, b, other, default = episode(11), episode(11), episode(12), episode(None)
            np.testing.assert_array_equal(a, b)
            assert not np.array_equal(a[0], other[0]), "another seed, other noise"
            assert not np.array_equal(a[0], default[0])
            # Each episode is the in-process engine's, seeded with the episode's seed.
            for seed, got in ((11, a), (12, other), (SEED, default)):
                eng.reset()
                eng.set_seed(seed)
                np.testing.assert_array_equal(
                    got, np.stack([eng.step(f) for f in frames]), err_msg=f"seed {seed}"
                )
            for bad in (-1, 2**64, 1.5, "11"):
                with pytest.raises(ValueError, match="seed"):
                    client.reset(seed=bad)
            assert client.stats()["context_len"] == 4, "a refused seed sends no reset"
        # The rollout's order: driver.seed(episode seed), then driver.reset().
        driver = DaemonDriver(path, robot=d.robot)
        try:
            driver.seed(11)
            driver.reset()
            np.testing.assert_array_equal(np.stack([driver.step(f) for f in frames]), a)
            driver.reset()  # no seed() since: the daemon's --seed
            np.testing.assert_array_equal(np.stack([driver.step(f) for f in frames]), default)
        finally:
            driver.close()
    finally:
        assert d.stop() == 0, "\n".join(d.lines)
    # Each episode's log records the seed its noise came from.
    seeds = [episode_log.read_episode(f).seed for f in sorted(log_dir.glob("*.mcap"))]
    assert seeds == [11, 11, 12, SEED, 11, SEED], seeds


def test_kill_9_leaves_a_readable_log_and_a_restart_serves_at_once(serve_bin, ckpt, tmp_path):
    path, cfg = ckpt
    d, log_dir = start(serve_bin, path, tmp_path, "kill")
    robot = d.robot
    rng = np.random.default_rng(6)
    sent = []
    with rc.RobotClient(robot, timeout=10) as client:
        for t in range(200):
            obs = observation(cfg, rng, t)
            client.step(obs)
            sent.append(obs)
        d.kill9()
        with pytest.raises(rc.DaemonTimeout, match="is robottt-serve running"):
            client.timeout = 0.3
            client.step(observation(cfg, rng, 1))

    (cut,) = list(log_dir.glob("*.mcap"))
    ep = episode_log.read_episode(cut)
    # Flushed once a second of episode time (30 steps): at most the open chunk is lost.
    assert 200 - 30 <= len(ep) <= 200 and ep.truncation is not None
    np.testing.assert_array_equal(ep.state, np.stack([o["state"] for o in sent[: len(ep)]]))
    np.testing.assert_array_equal(ep.images, np.stack([o["images"] for o in sent[: len(ep)]]))

    fixed = tmp_path / "recovered.mcap"
    episode_log.recover(cut, fixed)
    from mcap.reader import make_reader

    with open(fixed, "rb") as f:
        steps = sum(1 for _s, ch, _m in make_reader(f).iter_messages() if ch.topic == "/step")
    assert steps == len(ep)

    # Same robot name: the dead daemon's iceoryx2 resources are cleaned (at the latest by
    # the new daemon's node creation) and serving resumes at once.
    t0 = time.monotonic()
    d2 = Daemon(
        serve_bin,
        robot,
        "--checkpoint",
        str(path),
        "--seed",
        str(SEED),
        "--instruction",
        INSTRUCTION,
        "--max-velocity",
        "1.0",
        "--max-gripper-step",
        "1.0",
    )
    try:
        with rc.RobotClient(robot, timeout=10) as client:
            chunk = client.step(observation(cfg, rng, 0))
        assert chunk.shape == (cfg.horizon, cfg.action_dim) and np.isfinite(chunk).all()
        assert time.monotonic() - t0 < 30, "\n".join(d2.lines)
    finally:
        assert d2.stop() == 0


def test_crash_resume_continues_the_episode_bit_identically(serve_bin, ckpt, tmp_path):
    """kill -9 mid-episode, restart with the same --state-dir, no reset: from the restored
    step on every chunk equals the uninterrupted run's, bit for bit; the killed run's log
    is recovered in place and the continuation's file names it (docs/serve.md)."""
    path, cfg = ckpt
    rng = np.random.default_rng(21)
    obs = [observation(cfg, rng, t) for t in range(60)]
    ref_daemon = Daemon(serve_bin, robot_name("ref"), *serve_args(path, tmp_path / "ref"))
    with rc.RobotClient(ref_daemon.robot, timeout=10) as client:
        ref = [client.step(o) for o in obs]
    assert ref_daemon.stop() == 0

    state_dir, log_dir = tmp_path / "state", tmp_path / "logs"
    robot = robot_name("resume")
    args = serve_args(path, log_dir, "--state-dir", str(state_dir))
    d = Daemon(serve_bin, robot, *args)
    assert "crash-resume on" in d.wait_for("crash-resume", 5)
    with rc.RobotClient(robot, timeout=10) as client:
        before = [client.step(o) for o in obs[:35]]
        # Served after the 35th answer's resume file is written (one loop, in order).
        client.stats()
        d.kill9()
    for a, b in zip(before, ref[:35]):
        np.testing.assert_array_equal(a, b)
    (crashed,) = log_dir.glob("*.mcap")
    assert episode_log.read_episode(crashed).truncation is not None, "killed: no footer"

    d2 = Daemon(serve_bin, robot, *args)
    line = d2.wait_for("resumed from", 5)
    # The file is written by a thread after each answer: it holds step 35, or one a
    # little older if the kill came first; the client resends from the step it names.
    n = int(re.search(r"episode 0 at step (\d+)", line)[1])
    assert 25 <= n <= 35, line
    with rc.RobotClient(robot, timeout=10) as client:
        after = [client.step(o) for o in obs[n:]]
    assert d2.stop() == 0, "\n".join(d2.lines)
    for t, (a, b) in enumerate(zip(after, ref[n:]), start=n):
        np.testing.assert_array_equal(a, b, err_msg=f"step {t}")
    summary = next(x for x in d2.lines if "writes of" in x)
    assert "0 failed" in summary, summary

    first = episode_log.read_episode(crashed, allow_truncated=False)
    # Flushed once a second of steps (30): the unflushed rest of the killed run is lost.
    assert 35 - 30 <= len(first) <= 35 and first.continues is None
    (cont,) = [f for f in log_dir.glob("*.mcap") if f != crashed]
    second = episode_log.read_episode(cont, allow_truncated=False)
    assert second.continues == {"file": crashed.name, "from_step": n}
    assert len(second) == 60 - n
    np.testing.assert_array_equal(second.state, np.stack([o["state"] for o in obs[n:]]))


def test_crash_resume_refuses_another_checkpoint_naming_both(serve_bin, ckpt, tmp_path):
    path, cfg = ckpt
    state_dir = tmp_path / "state"
    d = Daemon(
        serve_bin,
        robot_name("own"),
        *serve_args(path, tmp_path / "l1"),
        "--state-dir",
        str(state_dir),
    )
    with rc.RobotClient(d.robot, timeout=10) as client:
        client.step(observation(cfg, np.random.default_rng(0), 0))
    assert d.stop() == 0
    other = tmp_path / "other.safetensors"
    write_checkpoint(other, action_std=0.01, seed=1)

    def refused(ckpt_path, tag):
        """The daemon's run on ``state_dir`` with ``ckpt_path``: it must exit non-zero."""
        args = [*serve_args(ckpt_path, tmp_path / tag), "--state-dir", str(state_dir)]
        run = subprocess.run(
            [str(serve_bin), "--robot", robot_name(tag), *args],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode != 0, run.stderr
        return run

    run = refused(other, "other")
    assert path.name in run.stderr and other.name in run.stderr, run.stderr
    assert "another --state-dir" in run.stderr, run.stderr
    # A damaged file is refused too, and left where it is.
    f = state_dir / "resume.bin"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 1
    f.write_bytes(bytes(data))
    run = refused(path, "bad")
    assert "sha256 does not match" in run.stderr, run.stderr
    assert f.read_bytes() == bytes(data)


def test_a_full_log_disk_drops_and_counts_and_logging_resumes(serve_bin, ckpt, tmp_path):
    """The log folder on a 4 MiB tmpfs, filled up mid-episode: every observation is still
    answered, the lost records are counted, and once space returns the episode goes on
    in a `-part1` file linked to the first (docs/serve.md "Logging")."""
    path, cfg = ckpt
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, f"cannot mount a tmpfs (this test needs root): {r.stderr}"
    try:
        log_dir = mnt / "logs"
        d = Daemon(serve_bin, robot_name("full"), *serve_args(path, log_dir))
        rng = np.random.default_rng(31)
        answered = 0
        with rc.RobotClient(d.robot, timeout=10) as client:
            for t in range(45):
                assert client.step(observation(cfg, rng, t)) is not None
                answered += 1
            filler = mnt / "filler"
            with open(filler, "wb") as f:
                with pytest.raises(OSError):
                    while True:
                        f.write(b"\0" * (1 << 16))
                        f.flush()
            for t in range(45, 150):
                assert client.step(observation(cfg, rng, t)) is not None
                answered += 1
            full = client.stats()
            filler.unlink()
            for t in range(150, 260):
                assert client.step(observation(cfg, rng, t)) is not None
                answered += 1
            after = client.stats()
        assert d.stop() == 0, "\n".join(d.lines)
        assert answered == 260
        assert full["log_dropped"] > 0, full
        assert after["log_written"] > full["log_written"], (full, after)
        assert any("episode log:" in x and "dropped" in x for x in d.lines), "\n".join(d.lines)
        first, part = sorted(log_dir.glob("*.mcap"), key=lambda p: "-part" in p.name)
        assert "-part1" in part.name, [p.name for p in log_dir.iterdir()]
        a = episode_log.read_episode(first)
        b = episode_log.read_episode(part, allow_truncated=False)
        assert b.continues["file"] == first.name
        assert 45 <= b.continues["from_step"] <= 150 + 30, b.continues
        assert len(b) == 260 - b.continues["from_step"]
        assert 30 <= len(a) <= b.continues["from_step"]
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_client_that_dies_mid_episode_gets_its_log_closed_and_the_next_is_served(
    serve_bin, ckpt, tmp_path
):
    """A client process killed mid-episode (its iceoryx2 node dead): after --idle-end-s
    of silence the daemon finishes that episode's log (outcome unknown), and a new
    client's episode goes to the next file."""
    path, cfg = ckpt
    log_dir = tmp_path / "logs"
    d = Daemon(serve_bin, robot_name("dead"), *serve_args(path, log_dir, "--idle-end-s", "1"))
    code = f"""
import sys, numpy as np
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_serve import observation, PolicyConfig, SHRINK
from robottt import client as rc
cfg = PolicyConfig.preset("tiny", **SHRINK)
rng = np.random.default_rng(5)
with rc.RobotClient({d.robot!r}, timeout=10) as c:
    for t in range(12):
        c.step(observation(cfg, rng, t))
    print("stepped", flush=True)
    import time; time.sleep(60)
"""
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert child.stdout.readline().strip() == "stepped"
    finally:
        child.kill()
        child.wait(10)
        child.stdout.close()
    d.wait_for("episode 0 ended after 12 steps", 10)
    (first,) = log_dir.glob("*.mcap")
    ep = episode_log.read_episode(first, allow_truncated=False)
    assert len(ep) == 12 and ep.success is None
    rng = np.random.default_rng(6)
    with rc.RobotClient(d.robot, timeout=10) as client:
        for t in range(5):
            assert client.step(observation(cfg, rng, t)) is not None
    assert d.stop() == 0, "\n".join(d.lines)
    files = sorted(log_dir.glob("*.mcap"))
    assert len(files) == 2 and "ep00001" in files[1].name, files
    assert len(episode_log.read_episode(files[1], allow_truncated=False)) == 5


def test_sigterm_during_a_step_finishes_the_step_and_the_log(serve_bin, tmp_path):
    """SIGTERM while the policy is stepping (the `small` preset: tens of ms a step): the
    step's answer still reaches the client, the log is finished whole with that step, and
    the daemon exits 0."""
    torch.manual_seed(0)
    cfg = PolicyConfig.preset("small")
    path = tmp_path / "small.safetensors"
    save_policy(RoboTTTPolicy(cfg).eval(), path, camera_names=[f"cam{i}" for i in range(3)])
    log_dir = tmp_path / "logs"
    d = Daemon(serve_bin, robot_name("term"), *serve_args(path, log_dir))
    rng = np.random.default_rng(2)
    obs = [observation(cfg, rng, t) for t in range(4)]
    with rc.RobotClient(d.robot, timeout=30) as client:
        for o in obs[:3]:
            client.step(o)
        t0 = time.perf_counter()
        client.step(obs[2] | {"is_first": False})  # one more, timed: how long a step is
        step_s = time.perf_counter() - t0
        assert step_s > 0.02, f"a step of {step_s * 1e3:.1f} ms is too short to signal within"
        got = []
        worker = threading.Thread(target=lambda: got.append(client.send(obs[3])))
        worker.start()
        time.sleep(step_s / 4)
        d.proc.send_signal(signal.SIGTERM)
        worker.join(30)
    assert got and got[0].ok, got
    assert d.stop() == 0, "\n".join(d.lines)
    ep = episode_log.read_episode(next(log_dir.glob("*.mcap")), allow_truncated=False)
    assert len(ep) == 5
    np.testing.assert_array_equal(ep.state[-1], obs[3]["state"])


def test_sigint_finishes_the_log(serve_bin, ckpt, tmp_path):
    path, cfg = ckpt
    d, log_dir = start(serve_bin, path, tmp_path, "int")
    rng = np.random.default_rng(8)
    with rc.RobotClient(d.robot, timeout=10) as client:
        for t in range(7):
            client.step(observation(cfg, rng, t))
    assert d.stop(signal.SIGINT) == 0
    ep = episode_log.read_episode(next(log_dir.glob("*.mcap")), allow_truncated=False)
    assert len(ep) == 7


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


def test_a_flood_at_ten_times_the_policy_rate_gets_every_observation_answered(tmp_path):
    """A minute of observations at 10x the rate the `small` preset steps (serve.md
    "Flooding"): the client's count of answers equals its count of sends, one answer per
    observation; the ones superseded are answered `skipped` and counted by the daemon;
    every context-only one is stepped; the log holds exactly the stepped ones; the
    daemon's memory stays flat. The release daemon (the suite builds it for the pipeline
    tests): the debug build's step is seconds, not tens of ms. One in 50 is context-only
    (stepped whatever comes behind it: at one in 10 those steps alone would use the whole
    policy rate)."""
    from robottt.rollout.serve import serve_binary

    serve_bin = serve_binary(quiet=True)
    torch.manual_seed(0)
    cfg = PolicyConfig.preset("small")
    path = tmp_path / "small.safetensors"
    save_policy(RoboTTTPolicy(cfg).eval(), path, camera_names=[f"cam{i}" for i in range(3)])
    log_dir = tmp_path / "logs"
    d = Daemon(serve_bin, robot_name("flood"), *serve_args(path, log_dir, "--stale-ms", "0"))
    rng = np.random.default_rng(3)
    pool = [observation(cfg, rng, t) | {"is_first": False} for t in range(16)]
    skipped_code = next(c for c, n in rc.REASONS.items() if n == "skipped")
    sent, context, answers = {}, set(), {}
    with rc.RobotClient(d.robot, timeout=30) as client:
        client.step(pool[0] | {"is_first": True})
        t0 = time.perf_counter()
        for o in pool[1:4]:
            client.step(o)
        step_s = (time.perf_counter() - t0) / 3
        period = step_s / 10
        rss = {}
        start = time.perf_counter()
        i = 0
        while (now := time.perf_counter() - start) < 60.0:
            obs = pool[i % len(pool)] | {"context_only": i % 50 == 25}
            seq = client.publish(obs)
            sent[seq] = i
            if obs["context_only"]:
                context.add(seq)
            i += 1
            for r in client.poll():
                assert r.observation_seq not in answers, f"two answers to {r.observation_seq}"
                answers[r.observation_seq] = r
            if "10s" not in rss and now > 10:
                rss["10s"] = _rss_kib(d.proc.pid)
            time.sleep(max(0.0, start + i * period - time.perf_counter()))
        rss["60s"] = _rss_kib(d.proc.pid)
        deadline = time.monotonic() + 120
        while len(answers) < len(sent) and time.monotonic() < deadline:
            for r in client.poll():
                answers[r.observation_seq] = r
            time.sleep(0.005)
    assert d.stop() == 0, "\n".join(d.lines)
    missing = sorted(set(sent) - set(answers))
    assert not missing, f"{len(missing)} of {len(sent)} observations never answered"
    assert set(answers) == set(sent), "an answer to an observation never sent"
    by = {"ok": 0, "skipped": 0, "context": 0}
    for seq, r in answers.items():
        if seq in context:
            assert r.reason == 0 and not r.ok, f"context-only {seq} not stepped: {r}"
            by["context"] += 1
        elif r.ok:
            by["ok"] += 1
        else:
            assert r.reason == skipped_code, f"observation {seq}: reason {r.reason_name}"
            by["skipped"] += 1
    # About 10 per step were sent: most acting ones are superseded.
    assert by["skipped"] > 4 * by["ok"] > 0, (by, step_s)
    summary = next(line for line in reversed(d.lines) if "steps=" in line)
    assert f"skipped={by['skipped']}" in summary, summary
    ep = episode_log.read_episode(next(log_dir.glob("*.mcap")), allow_truncated=False)
    assert len(ep) == 4 + by["ok"] + by["context"]
    assert rss["60s"] <= rss["10s"] + 4096, f"daemon RSS grew: {rss} KiB"
    print(
        f"flood: step {step_s * 1e3:.0f} ms, {len(sent)} sent in 60 s, {len(answers)} answered"
        f" ({by}), daemon RSS {rss} KiB"
    )
