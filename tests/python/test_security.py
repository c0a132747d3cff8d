"""Security posture: nothing from outside is ever unpickled, and no network socket is
opened unless asked.

Checkpoints are safetensors, logs MCAP, network and shared-memory payloads fixed layouts
or msgpack; the trainer's own resume file is the one ``torch.load``, with
``weights_only=True``. This scans every Python source of the package, the benches and
the tests for the ways a pickle gets loaded."""

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SOURCES = sorted(
    p
    for d in ("python", "benches", "tests")
    for p in (ROOT / d).rglob("*.py")
    if "__pycache__" not in p.parts
)
# Loading that runs pickle: the module itself, its relatives, and numpy's opt-in.
FORBIDDEN = re.compile(
    r"\bimport (c?pickle|dill|joblib|marshal|shelve)\b"
    r"|\bfrom (c?pickle|dill|joblib|marshal|shelve) import"
    r"|allow_pickle\s*=\s*True|\.load_pickle\(|pd\.read_pickle"
)
TORCH_LOAD = re.compile(r"torch\.load\(([^)]*)\)")


def test_no_module_loads_a_pickle():
    assert len(SOURCES) > 50, "the scan found too few files: is the layout still right?"
    bad = []
    for p in SOURCES:
        if p.name == Path(__file__).name:
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if FORBIDDEN.search(line):
                bad.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, "pickle loading in the sources:\n" + "\n".join(bad)


def test_torch_load_only_with_weights_only_on_the_trainers_resume_file():
    calls = []
    for p in SOURCES:
        if p.name == Path(__file__).name:
            continue
        for m in TORCH_LOAD.finditer(p.read_text()):
            calls.append((p.relative_to(ROOT).as_posix(), m.group(1)))
    assert calls, "no torch.load found at all: is the pattern still right?"
    for where, args in calls:
        assert "weights_only=True" in args, f"{where}: torch.load({args}) without weights_only=True"
    # The trainer's checkpoint module, and tests that read the checkpoints the trainer wrote.
    others = {w for w, _ in calls} - {"python/robottt/train/checkpoint.py"}
    assert all(w.startswith("tests/") for w in others), calls


def test_numpy_loads_refuse_pickles_explicitly():
    for p in SOURCES:
        if p.name == Path(__file__).name:
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if re.search(r"\bnp\.load\(", line):
                assert "allow_pickle=False" in line, f"{p.relative_to(ROOT)}:{i}: {line.strip()}"


def inet_sockets(pid: int) -> list:
    """The AF_INET/AF_INET6 sockets (tcp and udp) a process holds: its socket fds' inodes
    looked up in /proc/<pid>/net/{tcp,tcp6,udp,udp6}; ``[(proto, local address, state)]``."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        table = Path(f"/proc/{pid}/net/{proto}")
        for line in table.read_text().splitlines()[1:]:
            cols = line.split()
            if cols[9] in inodes:
                out.append((proto, cols[1], cols[3]))
    return out


def test_the_daemon_opens_no_network_socket_unless_asked(tmp_path):
    """robottt-serve talks to its robot over shared memory: no AF_INET socket at all."""
    pytest.importorskip("torch")
    pytest.importorskip("iceoryx2")
    from robottt.rollout.serve import ServeProcess, serve_binary
    from test_serve import write_checkpoint

    ckpt = tmp_path / "policy.safetensors"
    write_checkpoint(ckpt, action_std=0.1)
    daemon = ServeProcess(serve_binary(quiet=True), ckpt, f"pytest-sec-{os.getpid()}", tmp_path)
    try:
        assert inet_sockets(daemon.proc.pid) == []
    finally:
        daemon.stop()


CHILD = """
import sys, numpy as np
from robottt import _engine
policy = _engine.Policy.load(sys.argv[1])
rng = np.random.default_rng(0)
n, s, d = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
for t in range(3):
    policy.step({"images": rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8),
                 "state": np.zeros(d, np.float32), "instruction": "x", "is_first": t == 0})
print("ready", flush=True)
sys.stdin.readline()
"""


def test_the_python_policy_opens_no_network_socket(tmp_path):
    """The wheel's Policy, in a fresh interpreter (this one holds other tests' sockets)."""
    import subprocess
    import sys

    pytest.importorskip("robottt._engine")
    pytest.importorskip("torch")
    from test_serve import write_checkpoint

    ckpt = tmp_path / "policy.safetensors"
    cfg = write_checkpoint(ckpt, action_std=0.1)
    args = [str(ckpt), str(cfg.n_cams), str(cfg.image_size), str(cfg.state_dim)]
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        assert inet_sockets(child.pid) == []
    finally:
        child.communicate("\n", timeout=30)
    assert child.returncode == 0


def test_the_socket_listing_sees_a_listener():
    """The check above can fail: a child listening on loopback is seen."""
    import subprocess
    import sys

    code = (
        "import socket, sys; s = socket.socket(); s.bind(('127.0.0.1', 0)); s.listen();"
        "print('ready', flush=True); sys.stdin.readline()"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        found = inet_sockets(child.pid)
        assert len(found) == 1 and found[0][0] == "tcp" and found[0][1].startswith("0100007F:")
    finally:
        child.communicate("\n", timeout=30)
