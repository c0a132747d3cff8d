"""End to end: ``robottt-serve --openpi-listen`` driven by the real ``openpi-client`` 0.1.2.

The daemon serves a randomly initialised tiny checkpoint (2 cameras of 24 x 24) through its
openpi endpoint on a free loopback port; ``openpi_client.websocket_client_policy``'s
``WebsocketClientPolicy.infer`` sends ALOHA-style observations (``state``, ``images`` by
camera name, CHW or HWC, ``prompt``). The replies are compared bit for bit with the
in-process ``robottt._engine.Policy`` (same seed) put through a numpy twin of the daemon's
guard, and the daemon's MCAP logs are read back (docs/robots.md "openpi clients").

Install the client with ``pip install --no-deps openpi-client==0.1.2 dm-tree``: its
``numpy<2`` pin is stale, and installing its dependencies would downgrade numpy.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
engine = pytest.importorskip("robottt._engine")

import websockets.exceptions  # noqa: E402
import websockets.sync.client  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402
from openpi_client import websocket_client_policy as wcp  # noqa: E402
from robottt import episode_log  # noqa: E402
from robottt.export import save_policy  # noqa: E402
from robottt.model import PolicyConfig, RoboTTTPolicy  # noqa: E402

torch.set_num_threads(1)

# openpi-client 0.1.2 calls websockets' connect() outside a `with`, deprecated in websockets 17.1.
pytestmark = pytest.mark.filterwarnings(
    "ignore:connect\\(\\) must be used as a context manager:DeprecationWarning"
)

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "assets" / "yam_bimanual.urdf"
PROMPT = "put the red cube in the box"
SEED = 7
# Small enough that 200 steps of the daemon's debug build take seconds on a loaded machine.
SHRINK = dict(d_model=32, n_heads=2, horizon=8, image_size=24, max_lang_tokens=8, n_cams=2)
SIDE = 24
MAX_STEP = 0.02  # --max-velocity and --max-gripper-step: small enough that the guard acts
# The ALOHA camera names onto the checkpoint's cam0 and cam1; the other two are sent and unused.
CAMERA_TOML = """
openpi_ignore_cameras = ["cam_low", "cam_right_wrist"]

[openpi_cameras]
cam_high = "cam1"
cam_left_wrist = "cam0"
"""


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


LOWER, UPPER = yam_limits()
MID = ((LOWER + UPPER) / 2).astype(np.float32)


def guard(chunk: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """robot-io's ActionGuard.apply_chunk in numpy, in its f64 arithmetic: each row moves
    at most MAX_STEP from the row before (row 0 from ``previous``: for an openpi client the
    observed state), then the limits."""
    out = np.empty_like(chunk)
    prev = previous.astype(np.float64)
    for h in range(chunk.shape[0]):
        x = chunk[h].astype(np.float64)
        x = np.where(np.isfinite(x), x, prev)
        d = x - prev
        x = np.where(np.abs(d) > MAX_STEP, prev + np.copysign(MAX_STEP, d), x)
        out[h] = np.clip(x, LOWER, UPPER).astype(np.float32)
        prev = out[h].astype(np.float64)
    return out


def taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """The daemon's resize weights (crates/robottt-serve/src/openpi/image.rs ``taps``),
    the same f64 operations in the same order; padded with zero weights."""
    scale = n_in / n_out
    support = max(scale, 1.0)
    rows = []
    for i in range(n_out):
        center = (i + 0.5) * scale
        lo = int(max(np.floor(center - support), 0.0))
        hi = min(int(np.ceil(center + support)), n_in)
        w = [max(1.0 - abs((j + 0.5 - center) / support), 0.0) for j in range(lo, hi)]
        total = 0.0
        for v in w:
            total += v
        rows.append((lo, [v / total for v in w]))
    k = max(len(w) for _, w in rows)
    idx = np.array([[lo + min(j, len(w) - 1) for j in range(k)] for lo, w in rows])
    wts = np.array([w + [0.0] * (k - len(w)) for _, w in rows])
    return idx, wts


def resize_hwc(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """The daemon's resize of an HWC uint8 image: columns, then rows, round half up."""
    xi, xw = taps(img.shape[1], w)
    yi, yw = taps(img.shape[0], h)
    src = img.astype(np.float64)
    tmp = np.zeros((img.shape[0], w, 3))
    for k in range(xi.shape[1]):
        tmp += xw[:, k][None, :, None] * src[:, xi[:, k], :]
    out = np.zeros((h, w, 3))
    for k in range(yi.shape[1]):
        out += yw[:, k][:, None, None] * tmp[yi[:, k], :, :]
    return np.clip(np.floor(out + 0.5), 0, 255).astype(np.uint8)


def write_checkpoint(path: Path, action_std: float = 0.01, seed: int = 0) -> PolicyConfig:
    """A random tiny policy whose actions are (mid-range + action_std x net output)."""
    torch.manual_seed(seed)
    cfg = PolicyConfig.preset("tiny", **SHRINK)
    rng = np.random.default_rng(seed)
    norm = {
        "state": {"mean": [0.0] * cfg.state_dim, "std": (0.5 + rng.random(cfg.state_dim)).tolist()},
        "action": {"mean": MID.tolist(), "std": [action_std] * cfg.action_dim},
    }
    policy = RoboTTTPolicy(cfg, normalization=norm).eval()
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.endswith("gate_alpha"):
                p.fill_(0.5)  # open the temporal branch so the state matters
    save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
    return cfg


def aloha_obs(rng: np.random.Generator, **extra) -> dict:
    """An ALOHA-style observation: cam_high CHW, cam_left_wrist HWC (both at the
    checkpoint's size), the two unused cameras at another size, a float64 state."""
    obs = {
        "state": (MID + 0.1 * rng.normal(size=14)).astype(np.float64),
        "images": {
            "cam_high": rng.integers(0, 256, (3, SIDE, SIDE), dtype=np.uint8),
            "cam_left_wrist": rng.integers(0, 256, (SIDE, SIDE, 3), dtype=np.uint8),
            "cam_low": rng.integers(0, 256, (3, 48, 64), dtype=np.uint8),
            "cam_right_wrist": rng.integers(0, 256, (3, 48, 64), dtype=np.uint8),
        },
        "prompt": PROMPT,
    }
    obs.update(extra)
    return obs


def policy_images(obs: dict) -> np.ndarray:
    """The checkpoint's [cam0, cam1] HWC images of an ALOHA observation."""
    high = obs["images"]["cam_high"]
    high = high.transpose(1, 2, 0) if high.shape[0] == 3 else high
    return np.stack([obs["images"]["cam_left_wrist"], high])


class Reference:
    """The in-process engine with the daemon's seed and guard (row 0 from the observed
    state, as the openpi endpoint guards it), one episode at a time."""

    def __init__(self, path: Path):
        self.eng = engine.Policy.load(str(path))
        self.start()

    def start(self) -> None:
        self.eng.set_seed(SEED)
        self.first = True

    def step(self, obs: dict, images=None) -> tuple[np.ndarray, np.ndarray]:
        state = obs["state"].astype(np.float32)
        raw = self.eng.step(
            {
                "images": policy_images(obs) if images is None else images,
                "state": state,
                "instruction": PROMPT,
                "is_first": self.first,
            }
        )
        self.first = False
        return raw, guard(raw, state)

    def observe(self, obs: dict) -> None:
        self.eng.observe_context(
            {"images": policy_images(obs), "instruction": PROMPT, "is_first": self.first}
        )
        self.first = False


@pytest.fixture(scope="module")
def serve_bin() -> Path:
    """The robottt-serve binary: ``$ROBOTTT_SERVE`` (as benches/transport.py takes it), else
    built (debug profile) if needed."""
    if os.environ.get("ROBOTTT_SERVE"):
        return Path(os.environ["ROBOTTT_SERVE"])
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


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("openpi") / "tiny.safetensors"
    write_checkpoint(path)
    return path


class Daemon:
    """robottt-serve with the openpi endpoint on a free loopback port (``:0``)."""

    def __init__(self, exe: Path, tmp: Path, *args: str):
        tmp.mkdir(parents=True, exist_ok=True)
        (tmp / "serve.toml").write_text(CAMERA_TOML)
        self.log_dir = tmp / "logs"
        self.lines: list[str] = []
        robot = f"pytest-openpi-{os.getpid()}-{time.monotonic_ns() % 10**9}"
        self.proc = subprocess.Popen(
            [
                str(exe),
                "--robot",
                robot,
                "--stats-every-s",
                "0",
                "--config",
                str(tmp / "serve.toml"),
            ]
            + ["--openpi-listen", "127.0.0.1:0", "--log-dir", str(self.log_dir), "--seed"]
            + [str(SEED), "--max-velocity", str(MAX_STEP), "--max-gripper-step", str(MAX_STEP)]
            + list(args),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        line = self.wait_for("openpi: listening on", 60)
        self.port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", line)[1])
        self.wait_for("ready", 30)

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float = 10) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            if self.proc.poll() is not None:
                self._reader.join(5)
                raise AssertionError("robottt-serve exited:\n" + "\n".join(self.lines))
            time.sleep(0.02)
        raise AssertionError(f"no {text!r} within {timeout} s:\n" + "\n".join(self.lines))

    def wait_count(self, text: str, n: int, timeout: float = 10) -> None:
        deadline = time.monotonic() + timeout
        while sum(text in line for line in list(self.lines)) < n:
            if time.monotonic() > deadline:
                raise AssertionError(f"fewer than {n} {text!r}:\n" + "\n".join(self.lines))
            time.sleep(0.02)

    def client(self, timeout: float = 10) -> wcp.WebsocketClientPolicy:
        """An openpi client; retried while the daemon still holds a just-closed slot."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return wcp.WebsocketClientPolicy(host="127.0.0.1", port=self.port)
            except websockets.exceptions.InvalidStatus as e:
                if e.response.status_code != 503 or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def episode_files(self, connection: int) -> list:
        return sorted(self.log_dir.glob(f"*-openpi{connection:04d}-ep*.mcap"))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(30)
        self._reader.join(5)
        self.proc.stderr.close()
        return code


@pytest.fixture
def daemon(serve_bin, ckpt, tmp_path):
    started = []

    def start(*args: str) -> Daemon:
        d = Daemon(serve_bin, tmp_path / f"d{len(started)}", "--checkpoint", str(ckpt), *args)
        started.append(d)
        return d

    yield start
    for d in started:
        assert d.stop() == 0, "\n".join(d.lines)


def close(client: wcp.WebsocketClientPolicy) -> None:
    client._ws.close()  # openpi-client 0.1.2 has no close of its own


def test_200_steps_are_the_engines_guarded_chunks_and_are_logged(daemon, ckpt):
    d = daemon()
    ref = Reference(ckpt)
    rng = np.random.default_rng(1)
    client = d.client()
    meta = client.get_server_metadata()
    assert meta["camera_names"] == ["cam_left_wrist", "cam_high"]
    assert meta["checkpoint_camera_names"] == ["cam0", "cam1"]
    assert (meta["action_horizon"], meta["action_dim"], meta["state_dim"]) == (8, 14, 14)
    assert meta["format_version"] == 1 and meta["image_size"] == [SIDE, SIDE]
    assert len(meta["reset_pose"]) == 14 and meta["fps"] == 30.0
    sent, raws, guarded = [], [], []
    for t in range(200):
        obs = aloha_obs(rng)
        reply = client.infer(obs)
        raw, want = ref.step(obs)
        assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (8, 14)
        np.testing.assert_array_equal(reply["actions"], want, err_msg=f"step {t}")
        assert reply["policy_timing"]["infer_ms"] > 0 and reply["server_timing"]["infer_ms"] > 0
        if t > 0:
            assert reply["server_timing"]["prev_total_ms"] > 0
        sent.append(obs)
        raws.append(raw)
        guarded.append(want)
    close(client)
    assert not np.array_equal(np.stack(raws), np.stack(guarded)), "the guard must have acted"
    d.wait_for("closed by the client")
    assert d.stop() == 0
    (f,) = d.episode_files(1)
    ep = episode_log.read_episode(f)
    assert len(ep) == 200 and ep.truncation is None
    assert ep.camera_names == ["cam0", "cam1"] and ep.instruction == PROMPT
    np.testing.assert_array_equal(ep.images, np.stack([policy_images(o) for o in sent]))
    np.testing.assert_array_equal(ep.state, np.stack([o["state"] for o in sent]).astype(np.float32))
    np.testing.assert_array_equal(ep.action_chunk, np.stack(raws))
    np.testing.assert_array_equal(ep.action, np.stack(guarded)[:, 0])
    assert bool(ep.is_first[0]) and not ep.is_first[1:].any()


def test_images_of_another_size_are_resized(daemon, ckpt):
    d = daemon()
    ref = Reference(ckpt)
    rng = np.random.default_rng(2)
    client = d.client()
    want_images = []
    for _ in range(3):
        high = rng.integers(0, 256, (3, 30, 40), dtype=np.uint8)  # CHW, wider
        wrist = rng.integers(0, 256, (48, 18, 3), dtype=np.uint8)  # HWC, taller, narrower
        obs = aloha_obs(rng)
        obs["images"].update(cam_high=high, cam_left_wrist=wrist)
        images = np.stack(
            [resize_hwc(wrist, SIDE, SIDE), resize_hwc(high.transpose(1, 2, 0), SIDE, SIDE)]
        )
        reply = client.infer(obs)
        _, want = ref.step(obs, images=images)
        np.testing.assert_array_equal(reply["actions"], want)
        want_images.append(images)
    close(client)
    d.wait_for("closed by the client")
    assert d.stop() == 0
    ep = episode_log.read_episode(d.episode_files(1)[0])
    np.testing.assert_array_equal(ep.images, np.stack(want_images))


def test_episodes_per_connection_the_reset_and_observe_only_keys(daemon, ckpt):
    d = daemon("--openpi-max-connections", "2")
    rng = np.random.default_rng(3)
    a, b = d.client(), d.client()
    ref_a, ref_b = Reference(ckpt), Reference(ckpt)
    # Two connections at once, interleaved: each is its own episode.
    for _ in range(4):
        for client, ref in ((a, ref_a), (b, ref_b)):
            obs = aloha_obs(rng)
            np.testing.assert_array_equal(client.infer(obs)["actions"], ref.step(obs)[1])
    # A third is refused while two are served.
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        wcp.WebsocketClientPolicy(host="127.0.0.1", port=d.port)
    assert refused.value.response.status_code == 503
    assert b"openpi_max_connections" in refused.value.response.body
    # "reset": true starts a new episode within the connection.
    ref_b.start()
    obs = aloha_obs(rng, reset=True)
    np.testing.assert_array_equal(b.infer(obs)["actions"], ref_b.step(obs)[1])
    # "observe_only": true advances the state without an action.
    obs = aloha_obs(rng, observe_only=True)
    reply = b.infer(obs)
    assert "actions" not in reply and "server_timing" in reply
    ref_b.observe(obs)
    for _ in range(2):
        obs = aloha_obs(rng)
        np.testing.assert_array_equal(b.infer(obs)["actions"], ref_b.step(obs)[1])
    # A new connection is a new episode, whatever the others did.
    close(a)
    c = d.client()
    ref_c = Reference(ckpt)
    for _ in range(3):
        obs = aloha_obs(rng)
        np.testing.assert_array_equal(c.infer(obs)["actions"], ref_c.step(obs)[1])
    close(b)
    close(c)
    d.wait_count("closed by the client", 3)
    assert d.stop() == 0
    lengths = {n: [len(episode_log.read_episode(f)) for f in d.episode_files(n)] for n in (1, 2, 3)}
    assert lengths == {1: [4], 2: [4, 4], 3: [3]}, lengths
    ep = episode_log.read_episode(d.episode_files(2)[1])
    assert ep.context_only.tolist() == [False, True, False, False]


def raw_upgrade(port: int) -> socket.socket:
    """A hand-made websocket upgrade: the socket after the 101 response."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(
        b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


def test_bad_input_gets_its_reason_and_close_1011_and_the_next_client_is_served(daemon, ckpt):
    d = daemon("--openpi-max-message-mib", "1")
    rng = np.random.default_rng(4)
    nan = aloha_obs(rng)
    nan["state"][5] = np.nan
    wrong = aloha_obs(rng)
    wrong["images"]["cam_high"] = np.zeros((3, SIDE), np.uint8)
    unknown = aloha_obs(rng)
    unknown["images"]["cam_front"] = unknown["images"].pop("cam_low")
    cases = [
        (aloha_obs(rng, state=np.zeros(13)), "state has 13 values, the policy takes 14"),
        (nan, "state[5] is NaN"),
        (wrong, "images.cam_high: shape [3, 24] is not an RGB image"),
        (unknown, 'unknown camera "cam_front"'),
        ({"state": np.zeros(14), "noise": 1.0}, 'unknown key "noise"'),
        (aloha_obs(rng, reset="yes"), "reset must be a bool"),
        (
            {"images": {"cam_high": np.zeros((3, 1000, 1000), np.uint8)}},
            "message too large",
        ),
    ]
    for obs, why in cases:
        client = d.client()
        with pytest.raises(RuntimeError, match=re.escape(why)):
            client.infer(obs)
        close(client)
    # Not msgpack, and a text frame: the reason as text, then close 1011.
    for frame in (b"\xc1 not msgpack", "a text frame"):
        with websockets.sync.client.connect(f"ws://127.0.0.1:{d.port}", compression=None) as ws:
            msgpack_numpy.unpackb(ws.recv())  # the metadata frame
            ws.send(frame)
            reason = ws.recv()
            assert isinstance(reason, str) and "robottt-serve" in reason, reason
            with pytest.raises(websockets.exceptions.ConnectionClosedError) as closed:
                ws.recv()
            assert closed.value.rcvd.code == 1011
    # A client that vanishes mid-request: half a 100 kB frame, then gone.
    s = raw_upgrade(d.port)
    header = bytes([0x82, 0xFF]) + (100_000).to_bytes(8, "big") + b"mask"
    s.sendall(header + b"\x00" * 40_000)
    s.close()
    d.wait_for("lost", 10)
    # The daemon is alive and serves the next client as a new episode.
    ref = Reference(ckpt)
    client = d.client()
    obs = aloha_obs(rng)
    np.testing.assert_array_equal(client.infer(obs)["actions"], ref.step(obs)[1])
    close(client)
    with urllib.request.urlopen(f"http://127.0.0.1:{d.port}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError) as plain:
        urllib.request.urlopen(f"http://127.0.0.1:{d.port}/", timeout=10)
    assert plain.value.code == 426
    plain.value.close()
    assert d.proc.poll() is None
    errors = [line for line in d.lines if "closed with 1011" in line]
    assert len(errors) == len(cases) + 2, "\n".join(d.lines)
