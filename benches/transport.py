"""Transport bench: observation -> action round trip, iceoryx2 vs an openpi-style websocket
server, in one run (docs/serve.md "Measured").

Both peers run the null policy (the state repeated over a 16 x 14 chunk), so what is
measured is the transport: 3 cameras of 224 x 224 rgb8 (451,584 bytes) plus a 14-D state
out, a 16 x 14 float32 chunk back, one request at a time, from a Python client.

- ``iceoryx2``: ``robottt-serve --policy null`` (release build), driven by
  ``robottt.client.RobotClient`` (images copied once into shared memory; event wake-ups).
- ``websocket``: ``benches/ws_peer.py`` (websockets + msgpack with numpy arrays, as the
  openpi policy server) on 127.0.0.1, driven by its synchronous websockets client.
- ``openpi``: the real ``openpi_client`` (``WebsocketClientPolicy.infer``, ALOHA-style
  observations: the same 3 cameras, keyed by name, 14-D state, prompt) against
  ``robottt-serve --policy null --openpi-listen`` (HWC images, and CHW as the ALOHA
  convention sends them) and against ``benches/ws_peer.py``; each server's own time per
  request (its message in -> its reply written, measured inside it and sent back as
  ``server_timing.prev_total_ms``) and the client's floor (``msgpack_numpy`` pack of the
  observation + unpack of a reply, no network). ``--no-openpi`` skips it.

    .venv/bin/python benches/transport.py [--n 5000] [--warmup 500] [--spin-us 0,200]
        [--rust-n 20000] [--no-rust-client] [--openpi-n N] [--no-openpi] [--json out.json]

The same command also runs ``cargo bench -p robottt-serve --bench transport`` (the Rust client,
robot-io's ``Sender``/``Receiver``) with the same spin budgets, right after the Python
client's and the websocket peer's runs, and puts its figures in the same table.

Each ``--spin-us`` value is one iceoryx2 run: the daemon's ``--spin-us`` and the client's
``spin_us`` (busy-poll before sleeping on the event; 0 = sleep at once); ``200:0`` gives
the daemon 200 us and the client none. Prints p50 / p99
/ max per transport, the daemon's own latency (receive -> publish, from the action
headers), the CPU both processes used per round trip, and the ratios to the websocket.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benches"))

N_CAMS, SIDE, STATE_DIM, HORIZON, ACTION_DIM = 3, 224, 14, 16, 14


#: CPUs of every server process (``--pin``); None: the scheduler places them.
SERVER_CPUS = None


def server_popen(cmd, **kw):
    """A server process, on ``SERVER_CPUS`` when ``--pin`` gave them."""
    if SERVER_CPUS is not None:
        kw["preexec_fn"] = lambda: os.sched_setaffinity(0, SERVER_CPUS)
    return subprocess.Popen(cmd, **kw)


def percentiles(ns: np.ndarray) -> dict:
    us = np.asarray(ns, dtype=np.float64) / 1e3
    return {
        "n": int(us.size),
        "p50_us": float(np.percentile(us, 50)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
    }


def observations(n: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    # A few distinct frames, cycled: the copy cost is real, the generation is not timed.
    frames = [rng.integers(0, 256, (N_CAMS, SIDE, SIDE, 3), dtype=np.uint8) for _ in range(4)]
    state = np.linspace(0.1, 0.5, STATE_DIM, dtype=np.float32)
    return [
        {"images": frames[i % len(frames)], "state": state, "instruction": "bench"}
        for i in range(n)
    ]


def serve_binary() -> Path:
    exe = os.environ.get("ROBOTTT_SERVE")
    if exe:
        return Path(exe)
    cargo = shutil.which("cargo")
    if cargo is None:
        raise SystemExit("cargo not found: build robottt-serve or set ROBOTTT_SERVE")
    subprocess.run(
        [cargo, "build", "-q", "--release", "-p", "robottt-serve", "--bin", "robottt-serve"],
        cwd=ROOT,
        check=True,
    )
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "release" / "robottt-serve"


RUST_LINE = re.compile(
    r"iceoryx2 round trip, Rust client, spin daemon (\d+) us client (\d+) us, n=(\d+): "
    r"p50 ([\d.]+) us, p90 ([\d.]+) us, p99 ([\d.]+) us, "
    r"max ([\d.]+) us \(([\d.]+) s, ([\d.]+) s CPU\)"
)


def parse_rust_lines(text: str) -> dict:
    """``{"DAEMON:CLIENT": percentiles}`` from crates/robottt-serve/benches/transport.rs's
    result lines."""
    out = {}
    for m in RUST_LINE.finditer(text):
        d, c, n = int(m[1]), int(m[2]), int(m[3])
        p50, p90, p99, mx, _wall, cpu = (float(m[i]) for i in range(4, 10))
        out[str(d) if d == c else f"{d}:{c}"] = {
            "n": n,
            "p50_us": p50,
            "p90_us": p90,
            "p99_us": p99,
            "max_us": mx,
            "cpu_us_per_rtt": cpu / max(n, 1) * 1e6,
        }
    return out


def bench_rust_client(n: int, spins: list) -> dict:
    """crates/robottt-serve/benches/transport.rs (the Rust client) for each spin budget, run
    from here so that the three clients are measured in one command on the same machine
    state."""
    cargo = shutil.which("cargo")
    if cargo is None:
        raise SystemExit("cargo not found: run with --no-rust-client, or install Rust")
    cmd = [
        cargo,
        "bench",
        "-q",
        "-p",
        "robottt-serve",
        "--bench",
        "transport",
        "--",
        str(n),
        "--spin-us",
        ",".join(spins),
    ]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    runs = parse_rust_lines(r.stdout)
    if len(runs) != len(spins):
        raise SystemExit(
            f"expected {len(spins)} result lines from crates/robottt-serve/benches/transport.rs, "
            f"got:\n{r.stdout}"
        )
    return runs


def cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (``/proc/<pid>/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_iceoryx2(n: int, warmup: int, spin_us: int, client_spin_us: int) -> tuple[dict, dict]:
    from robottt.client import RobotClient

    robot = f"bench-{uuid.uuid4().hex[:8]}"
    proc = server_popen(
        [
            str(serve_binary()),
            "--policy",
            "null",
            "--robot",
            robot,
            "--null-cameras",
            str(N_CAMS),
            "--null-image-size",
            str(SIDE),
            "--null-state-dim",
            str(STATE_DIM),
            "--null-horizon",
            str(HORIZON),
            "--stats-every-s",
            "0",
            "--max-velocity",
            "10",
            "--max-gripper-step",
            "1",
            "--spin-us",
            str(spin_us),
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines: list[str] = []
    reader = threading.Thread(
        target=lambda: lines.extend(line.rstrip() for line in proc.stderr), daemon=True
    )
    reader.start()
    deadline = time.monotonic() + 60
    while not any("ready" in line for line in lines):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit("robottt-serve did not start:\n" + "\n".join(lines))
        time.sleep(0.01)
    obs = observations(n + warmup)
    rtt, daemon_ns = [], []
    try:
        with RobotClient(robot, timeout=5, spin_us=client_spin_us) as client:
            for i, o in enumerate(obs):
                if i == warmup:
                    cpu0 = cpu_s(os.getpid()) + cpu_s(proc.pid)
                t0 = time.perf_counter_ns()
                r = client.send(o)
                t1 = time.perf_counter_ns()
                if not r.ok or r.chunk.shape != (HORIZON, ACTION_DIM):
                    raise SystemExit(f"bad answer from robottt-serve: {r}")
                if i >= warmup:
                    rtt.append(t1 - t0)
                    daemon_ns.append(r.latency_ns)
            cpu = cpu_s(os.getpid()) + cpu_s(proc.pid) - cpu0
    finally:
        proc.terminate()
        proc.wait(30)
        reader.join(5)
        proc.stderr.close()
    ice = percentiles(np.array(rtt))
    ice["cpu_us_per_rtt"] = cpu / n * 1e6
    return ice, percentiles(np.array(daemon_ns))


def bench_websocket(n: int, warmup: int) -> dict:
    from ws_peer import WsClient

    proc = server_popen(
        [
            sys.executable,
            str(ROOT / "benches" / "ws_peer.py"),
            "--port",
            "0",
            "--horizon",
            str(HORIZON),
            "--action-dim",
            str(ACTION_DIM),
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    line = proc.stdout.readline()
    m = re.match(r"listening 127\.0\.0\.1:(\d+)", line)
    if not m:
        proc.kill()
        raise SystemExit(f"ws_peer did not start: {line!r}")
    client = WsClient(int(m.group(1)))
    obs = observations(n + warmup)
    rtt = []
    try:
        for i, o in enumerate(obs):
            if i == warmup:
                cpu0 = cpu_s(os.getpid()) + cpu_s(proc.pid)
            t0 = time.perf_counter_ns()
            chunk = client.infer(
                {"images": o["images"], "state": o["state"], "prompt": o["instruction"]}
            )
            t1 = time.perf_counter_ns()
            if chunk.shape != (HORIZON, ACTION_DIM):
                raise SystemExit(f"bad answer from ws_peer: {chunk.shape}")
            if i >= warmup:
                rtt.append(t1 - t0)
        cpu = cpu_s(os.getpid()) + cpu_s(proc.pid) - cpu0
    finally:
        client.close()
        proc.terminate()
        proc.wait(30)
        proc.stdout.close()
    ws = percentiles(np.array(rtt))
    ws["cpu_us_per_rtt"] = cpu / n * 1e6
    return ws


OPENPI_CAMERAS = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def openpi_observations(n: int, chw: bool, seed: int = 0) -> list:
    """ALOHA-style observations of the transport bench's sizes (3 x 224 x 224 rgb8, 14-D)."""
    rng = np.random.default_rng(seed)
    shape = (3, SIDE, SIDE) if chw else (SIDE, SIDE, 3)
    frames = [
        {c: rng.integers(0, 256, shape, dtype=np.uint8) for c in OPENPI_CAMERAS} for _ in range(4)
    ]
    state = np.linspace(0.1, 0.5, STATE_DIM, dtype=np.float32)
    return [{"state": state, "images": frames[i % 4], "prompt": "bench"} for i in range(n)]


def start_serve_openpi(tmp: Path) -> tuple:
    """``robottt-serve --policy null --openpi-listen 127.0.0.1:0``; (process, port)."""
    cfg = tmp / "openpi.toml"
    cfg.write_text(
        "[openpi_cameras]\n" + "".join(f'{c} = "cam{i}"\n' for i, c in enumerate(OPENPI_CAMERAS))
    )
    args = ["--policy", "null", "--robot", f"bench-openpi-{uuid.uuid4().hex[:8]}"]
    args += ["--null-cameras", str(N_CAMS), "--null-image-size", str(SIDE)]
    args += ["--null-state-dim", str(STATE_DIM), "--null-horizon", str(HORIZON)]
    args += ["--stats-every-s", "0", "--max-velocity", "10", "--max-gripper-step", "1"]
    args += ["--openpi-listen", "127.0.0.1:0", "--config", str(cfg)]
    proc = server_popen(
        [str(serve_binary()), *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    lines: list[str] = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        lines.append(line)
        m = re.search(r"openpi: listening on ws://127\.0\.0\.1:(\d+)", line)
        if m:
            # Keep reading stderr so the daemon never blocks on a full pipe.
            threading.Thread(target=lambda: proc.stderr.read(), daemon=True).start()
            return proc, int(m[1])
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise SystemExit("robottt-serve --openpi-listen did not start:\n" + "".join(lines))


def start_ws_peer() -> tuple:
    proc = server_popen(
        [sys.executable, str(ROOT / "benches" / "ws_peer.py"), "--port", "0"]
        + ["--horizon", str(HORIZON), "--action-dim", str(ACTION_DIM)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    line = proc.stdout.readline()
    m = re.match(r"listening 127\.0\.0\.1:(\d+)", line)
    if not m:
        proc.kill()
        raise SystemExit(f"ws_peer did not start: {line!r}")
    return proc, int(m.group(1))


def drive_openpi(proc, port: int, obs: list, warmup: int) -> tuple[dict, dict]:
    """The real openpi client's round trips; (round trip, the server's own time)."""
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(host="127.0.0.1", port=port)
    rtt, server, server_cpu_ns = [], [], []
    try:
        for i, o in enumerate(obs):
            if i == warmup:
                own0, server0 = cpu_s(os.getpid()), cpu_s(proc.pid)
            t0 = time.perf_counter_ns()
            r = client.infer(o)
            t1 = time.perf_counter_ns()
            if r["actions"].shape != (HORIZON, ACTION_DIM):
                raise SystemExit(f"bad answer: {r['actions'].shape}")
            if i >= warmup:
                rtt.append(t1 - t0)
            if i > warmup:  # prev_total_ms: the request before this one
                server.append(r["server_timing"]["prev_total_ms"] * 1e6)
                server_cpu_ns.append(r["server_timing"]["prev_cpu_ms"] * 1e6)
        own, server_cpu = cpu_s(os.getpid()) - own0, cpu_s(proc.pid) - server0
    finally:
        client._ws.close()  # openpi-client 0.1.2 has no close of its own
    out = percentiles(np.array(rtt))
    out["cpu_us_per_rtt"] = (own + server_cpu) / len(rtt) * 1e6
    # The server process's CPU per request (its receive path too): what load does not inflate.
    srv = percentiles(np.array(server))
    srv["cpu_us_per_rtt"] = server_cpu / len(rtt) * 1e6
    srv["thread_cpu"] = percentiles(np.array(server_cpu_ns))
    return out, srv


def openpi_client_floor(obs: list) -> dict:
    """The openpi client's own work per request without a network: msgpack_numpy's pack of
    the observation and unpack of a reply of the endpoint's shape."""
    from openpi_client import msgpack_numpy

    packer = msgpack_numpy.Packer()
    reply = msgpack_numpy.packb(
        {
            "actions": np.zeros((HORIZON, ACTION_DIM), np.float32),
            "policy_timing": {"infer_ms": 0.01},
            "server_timing": {"infer_ms": 0.01, "prev_total_ms": 0.01},
        }
    )
    ns = []
    for o in obs:
        t0 = time.perf_counter_ns()
        packer.pack(o)
        msgpack_numpy.unpackb(reply)
        ns.append(time.perf_counter_ns() - t0)
    return percentiles(np.array(ns))


def bench_openpi(n: int, warmup: int) -> dict:
    """The openpi endpoint (HWC, CHW) and the openpi-style Python server, one after the
    other, with the real openpi client; then the client's floor."""
    import tempfile

    out = {}
    runs = (("robottt_hwc", False, True), ("robottt_chw", True, True), ("python", False, False))
    for name, chw, ours in runs:
        obs = openpi_observations(n + warmup, chw)
        with tempfile.TemporaryDirectory() as tmp:
            proc, port = start_serve_openpi(Path(tmp)) if ours else start_ws_peer()
            try:
                rtt, server = drive_openpi(proc, port, obs, warmup)
            finally:
                proc.terminate()
                proc.wait(30)
        out[name] = {"round_trip": rtt, "server": server}
    out["client_floor"] = openpi_client_floor(openpi_observations(n, False)[:n])
    py, rs = out["python"], out["robottt_hwc"]
    out["ratio"] = {
        f"{what}_{q}": py[what][f"{q}_us"] / rs[what][f"{q}_us"]
        for what in ("server", "round_trip")
        for q in ("p50", "p99")
    }
    out["ratio"]["server_cpu"] = py["server"]["cpu_us_per_rtt"] / rs["server"]["cpu_us_per_rtt"]
    out["ratio"]["server_thread_cpu_p50"] = (
        py["server"]["thread_cpu"]["p50_us"] / rs["server"]["thread_cpu"]["p50_us"]
    )
    return out


def openpi_rows(op: dict) -> list:
    rows = []
    for key, name in (
        ("robottt_hwc", "openpi endpoint (robottt-serve), HWC images"),
        ("robottt_chw", "openpi endpoint (robottt-serve), CHW images"),
        ("python", "openpi-style Python server (ws_peer)"),
    ):
        rows += [
            (name, op[key]["round_trip"]),
            ("  server: message in -> reply written", op[key]["server"]),
            ("    the same, the server thread's CPU time", op[key]["server"]["thread_cpu"]),
        ]
    rows.append(("openpi client floor (pack obs + unpack reply)", op["client_floor"]))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=5000, help="timed round trips per transport")
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument(
        "--spin-us",
        default="0,200",
        help="comma-separated spin budgets (us), DAEMON[:CLIENT] (the client's defaults to the "
        "daemon's), one iceoryx2 run each",
    )
    p.add_argument(
        "--rust-n", type=int, default=20000, help="timed round trips of the Rust client per spin"
    )
    p.add_argument(
        "--no-rust-client",
        action="store_true",
        help="skip the Rust client (crates/robottt-serve/benches/transport.rs, "
        "built with cargo bench)",
    )
    p.add_argument("--openpi-n", type=int, help="timed requests per openpi server (default: --n)")
    p.add_argument("--no-openpi", action="store_true", help="skip the openpi endpoint's rows")
    p.add_argument("--json", type=Path, help="also write the figures here")
    p.add_argument(
        "--pin",
        metavar="CLIENT:SERVER",
        help="pin the clients (this process) to CPU CLIENT and every server to CPU SERVER, "
        "e.g. 0:1, so that placement does not vary between runs",
    )
    a = p.parse_args(argv)
    if a.pin:
        global SERVER_CPUS
        allowed = sorted(os.sched_getaffinity(0))
        try:
            client, server = (int(v) for v in a.pin.split(":"))
        except ValueError:
            p.error(f"--pin {a.pin!r}: CLIENT:SERVER, two CPU numbers of {allowed}")
        if not {client, server} <= set(allowed):
            p.error(f"--pin {a.pin!r}: this process may run on CPUs {allowed} only")
        os.sched_setaffinity(0, {client})
        SERVER_CPUS = {server}
    spins = [v.strip() for v in a.spin_us.split(",")]
    load = os.getloadavg()
    runs = {}
    for s in spins:
        d, _, c = s.partition(":")
        runs[s] = bench_iceoryx2(a.n, a.warmup, int(d), int(c or d))
    ws = bench_websocket(a.n, a.warmup)
    rust = {} if a.no_rust_client else bench_rust_client(a.rust_n, spins)
    op = None if a.no_openpi else bench_openpi(a.openpi_n or a.n, a.warmup)
    rows = []
    for s, r in rust.items():
        rows.append((f"iceoryx2 (Rust client), spin {s} us", r))
    for s, (ice, daemon) in runs.items():
        rows += [
            (f"iceoryx2 (Python client), spin {s} us", ice),
            ("  daemon receive->publish", daemon),
        ]
    rows.append(("websocket+msgpack (openpi-style, loopback)", ws))
    if op:
        rows += openpi_rows(op)
    print(
        f"transport round trip, 3 x {SIDE}x{SIDE} rgb8 + {STATE_DIM}-D state -> "
        f"{HORIZON}x{ACTION_DIM} f32, "
        f"null policy, n={a.n}, load average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
        + (f", pinned client:server CPUs {a.pin}" if a.pin else "")
    )
    print(f"{'':46s} {'p50':>9s} {'p90':>9s} {'p99':>9s} {'max':>9s} {'cpu/rtt':>9s}  (us)")
    # (cpu/rtt: both processes; on a "server:" row, the server process alone)
    for name, r in rows:
        cpu = f"{r['cpu_us_per_rtt']:9.1f}" if "cpu_us_per_rtt" in r else f"{'':9s}"
        print(
            f"{name:46s} {r['p50_us']:9.1f} {r['p90_us']:9.1f} {r['p99_us']:9.1f} "
            f"{r['max_us']:9.1f} {cpu}"
        )
    ratio = {}
    for s, (ice, _) in runs.items():
        ratio[s] = {"p50": ws["p50_us"] / ice["p50_us"], "p99": ws["p99_us"] / ice["p99_us"]}
        print(
            f"websocket / iceoryx2 Python client (spin {s} us): p50 {ratio[s]['p50']:.1f}x, "
            f"p99 {ratio[s]['p99']:.1f}x"
        )
    rust_ratio = {}
    for s, r in rust.items():
        rust_ratio[s] = {"p50": ws["p50_us"] / r["p50_us"], "p99": ws["p99_us"] / r["p99_us"]}
        print(
            f"websocket / iceoryx2 Rust client (spin {s} us): p50 {rust_ratio[s]['p50']:.1f}x, "
            f"p99 {rust_ratio[s]['p99']:.1f}x; p99 {r['p99_us']:.1f} us "
            f"({'meets' if r['p99_us'] <= 100 else 'misses'} the 100 us target)"
        )
    if op:
        r = op["ratio"]
        print(
            f"openpi-style Python server / openpi endpoint: own time per request p50 "
            f"{r['server_p50']:.1f}x, p99 {r['server_p99']:.1f}x (target >= 5x); round trip "
            f"p50 {r['round_trip_p50']:.1f}x, p99 {r['round_trip_p99']:.1f}x (target >= 2x); "
            f"own thread CPU per request p50 {r['server_thread_cpu_p50']:.1f}x, server "
            f"process CPU per request {r['server_cpu']:.1f}x; "
            f"the client's own floor p50 {op['client_floor']['p50_us']:.1f} us"
        )
    if a.json:
        out = {
            "load_average": load,
            "pin": a.pin,
            "websocket": ws,
            "iceoryx2": {
                s: {"round_trip": ice, "daemon": d, "ratio": ratio[s]}
                for s, (ice, d) in runs.items()
            },
            "iceoryx2_rust_client": {
                s: {"round_trip": r, "ratio": rust_ratio[s]} for s, r in rust.items()
            },
            "openpi": op,
        }
        a.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
