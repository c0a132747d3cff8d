"""YAM bridge bench: the end-to-end control step against the station served as two I2RT
followers, and the 30 Hz target (docs/robots.md "Measured").

The station runs in its own process (``python -m robottt.robots.sim_follower``, free-running
on its own clock, as real arms are); the bridge runs here, reading both followers and the
station's camera over portal on loopback, stepping the policy and commanding both arms.

    .venv/bin/python benches/yam_bridge.py [--minutes 10] [--cameras top] [--image-size 64]
        [--phase-ms 0] [--realtime 0] [--json benches/out/yam_bridge.json]
    .venv/bin/python benches/yam_bridge.py --checkpoint model.safetensors \\
        --task-kwargs '{"n_targets": 4, ...}' --episodes 10 [--execute 8]

Without ``--checkpoint`` the policy is the null policy (the measured state over the chunk:
the arms hold still) for ``--minutes``, and the targets are checked: the period between
successive commands to the arms at 30 Hz with p99 jitter <= 5 ms, no missed deadline (no
tick past its slot, no policy past its deadline), and no command outside I2RT's joint limits
(asserted by the follower: its refusals are counted). Exit status 1 when a target is missed.
With ``--checkpoint`` the bridge drives ``--episodes`` whole episodes (the station reset to
each seed) and reports successes with the same timing figures.

Prints the tick's end-to-end time (start → both commands sent), its sensing part (both
readings and the frames in) and the policy's, the command period and its jitter, events and
the follower's counters, with the machine's CPU model and load average.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))

from machine import cpu_model  # noqa: E402
from robottt.robots import yam  # noqa: E402
from robottt.robots.follower import PortalPeer  # noqa: E402
from robottt.robots.sim_follower import free_port  # noqa: E402

JITTER_TARGET_MS = 5.0


def start_station(a, ports: dict, image_size: int, task_kwargs: dict, once: bool):
    cmd = [
        sys.executable,
        "-m",
        "robottt.robots.sim_follower",
        "--task",
        a.task,
        "--task-kwargs",
        json.dumps(task_kwargs),
        "--cameras",
        a.cameras,
        "--image-size",
        str(image_size),
        "--left-port",
        str(ports["left"]),
        "--right-port",
        str(ports["right"]),
        "--camera-port",
        str(ports["cameras"]),
        "--report",
        str(a.report),
    ] + (["--once"] if once else [])
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python"), MUJOCO_GL="egl")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    if "ready" not in line:
        proc.kill()
        raise SystemExit(f"the station did not start: {line!r}")
    return proc


def config(a, ports: dict, policy: dict) -> yam.BridgeConfig:
    addr = {k: f"127.0.0.1:{p}" for k, p in ports.items()}
    cams = [{"name": c, "source": "sim", "address": addr["cameras"]} for c in a.cameras.split(",")]
    return yam.BridgeConfig.from_dict(
        {
            "followers": {"left": {"address": addr["left"]}, "right": {"address": addr["right"]}},
            "cameras": cams,
            "policy": policy,
            "timing": {
                "command_phase_ms": a.phase_ms,
                "realtime_priority": a.realtime,
                "read_timeout_ms": a.read_timeout_ms,
                "camera_timeout_ms": a.read_timeout_ms + 5.0,
                "policy_deadline_ms": a.policy_deadline_ms,
                "connect_timeout_s": 30.0,
            },
            # a bench runs through faults: they are counted, not ended on
            "faults": {"max_hold_s": 0.0, "on_follower_loss": "hold"},
        }
    )


def run_null(a, bridge) -> list:
    steps = int(a.minutes * 60 * bridge.cfg.rate_hz)
    return [bridge.run_episode(0, steps=steps)]


def run_episodes(a, bridge, control: PortalPeer, max_steps: int) -> list:
    out = []
    for i in range(a.episodes):
        seed = a.seed + i
        control.call("reset_episode", seed, timeout_s=30.0)
        polls = {"n": 0, "done": False}

        def done(polls=polls) -> bool:
            polls["n"] += 1
            if polls["n"] % 5 == 0:  # a round trip per 5 ticks is enough to see the end
                polls["done"] = bool(control.call("episode_status", timeout_s=1.0)["done"])
            return polls["done"]

        out.append(bridge.run_episode(seed, steps=max_steps + 30, stop=done))
    return out


def plain(x):
    """Portal's answers with numpy scalars (0-d arrays) made plain Python, for JSON."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x.tolist() if hasattr(x, "tolist") else x


def fmt(s: dict) -> str:
    if not s.get("n"):
        return "n=0"
    return f"p50 {s['p50']:.2f}  p99 {s['p99']:.2f}  max {s['max']:.2f}  (n={s['n']})"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="null-policy run length")
    p.add_argument("--checkpoint", default=None, help="drive episodes with this policy")
    p.add_argument("--engine", default="engine", choices=["engine", "torch"])
    p.add_argument("--execute", type=int, default=8)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=200000)
    p.add_argument("--task", default="reach-cued")
    p.add_argument("--task-kwargs", default="{}")
    p.add_argument("--cameras", default="top", help="the station's cameras, comma-separated")
    p.add_argument("--image-size", type=int, default=64, help="null policy's image size")
    p.add_argument("--phase-ms", type=float, default=0.0, help="[timing] command_phase_ms")
    p.add_argument("--realtime", type=int, default=0, help="[timing] realtime_priority")
    p.add_argument("--read-timeout-ms", type=float, default=10.0, help="[timing], cameras +5")
    p.add_argument("--policy-deadline-ms", type=float, default=25.0, help="[timing]")
    p.add_argument("--json", default=str(ROOT / "benches" / "out" / "yam_bridge.json"))
    a = p.parse_args()
    a.report = Path(a.json).with_suffix(".follower.json")
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    task_kwargs = json.loads(a.task_kwargs)
    if a.checkpoint:
        from robottt.rollout.drivers import checkpoint_info

        info = checkpoint_info(a.checkpoint)
        image_size = int(info["config"]["image_size"])
        a.cameras = ",".join(info["camera_names"])
        policy = {"kind": a.engine, "checkpoint": a.checkpoint, "execute": a.execute}
    else:
        image_size = a.image_size
        policy = {"kind": "null", "image_size": image_size}
    ports = {k: free_port() for k in ("left", "right", "cameras")}
    proc = start_station(a, ports, image_size, task_kwargs, once=bool(a.checkpoint))
    t0 = time.monotonic()
    try:
        bridge = yam.build(config(a, ports, policy), keep_ticks=False)
        bridge.connect()
        try:
            if a.checkpoint:
                control = PortalPeer("station control", f"127.0.0.1:{ports['cameras']}")
                control.open(10.0)
                from robottt.sim.tasks import TASKS

                max_steps = TASKS[a.task](**task_kwargs).max_steps
                run_episodes(a, bridge, control, max_steps)
                status = plain(control.call("episode_status", timeout_s=5.0))
                control.close()
            else:
                run_null(a, bridge)
                status = None
        finally:
            bridge.close()
    finally:
        proc.terminate()
        rc = proc.wait(30)
    wall = time.monotonic() - t0
    follower = json.loads(a.report.read_text())
    s = bridge.summary()
    jitter_p99 = s["command_jitter_ms"].get("p99", float("inf"))
    targets = {
        "jitter_p99_le_5ms": jitter_p99 <= JITTER_TARGET_MS,
        "no_missed_deadline": s["missed_deadlines"] == 0,
        "no_command_outside_limits": not follower["violations"],
    }
    result = {
        "cpu": cpu_model(),
        "load_average": list(os.getloadavg()),
        "wall_s": wall,
        "policy": policy["kind"],
        "minutes": None if a.checkpoint else a.minutes,
        "realtime_priority": a.realtime,
        "image_size": image_size,
        "command_phase_ms": a.phase_ms,
        "read_timeout_ms": a.read_timeout_ms,
        "policy_deadline_ms": a.policy_deadline_ms,
        "bridge": s,
        "follower": {k: v for k, v in follower.items() if k != "episodes"},
        "station_exit": rc,
        "targets": None if a.checkpoint else targets,
    }
    if status is not None:
        eps = status["episodes"]
        result["episodes"] = eps
        result["successes"] = sum(e["success"] for e in eps)
    Path(a.json).write_text(json.dumps(result, indent=1))
    print(f"cpu: {result['cpu']}; load average {result['load_average']}; wall {wall:.1f} s")
    print(f"policy {policy['kind']}, cameras {a.cameras} at {image_size}px, {s['ticks']} ticks")
    print(f"tick to commands (ms):  {fmt(s['tick_work_ms'])}")
    print(f"  sensing (ms):         {fmt(s['sense_ms'])}")
    print(f"  policy (ms):          {fmt(s['policy_ms'])}")
    print(f"command period (ms):    {fmt(s['command_period_ms'])}")
    print(f"jitter vs 33.33 (ms):   {fmt(s['command_jitter_ms'])}")
    print(f"events: {s['events'] or 'none'}; holds {s['holds']}")
    print(
        f"follower: commands {follower['commands']}, refused {len(follower['violations'])}, "
        f"late station steps {follower['late_steps']}"
    )
    if status is not None:
        print(f"episodes: {result['successes']}/{len(status['episodes'])} successes")
        return 0
    for name, ok in targets.items():
        print(f"target {name}: {'met' if ok else 'MISSED'}")
    print(f"wrote {a.json}")
    return 0 if all(targets.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
