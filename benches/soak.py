"""A long episode through ``robottt-serve``: do the fast weights stay bounded, and do
memory and the step time stay flat? (docs/reliability.md "Soak")

One episode of ``--steps`` observations per checkpoint, served by the release daemon with
full logging: the station's frames (reach-cued at the demo's station, recorded here at the
checkpoint's cameras and size) replayed in a loop, the first 8 of every 32 steps
context-only and the rest acting. Every ``--every`` steps a record: the Frobenius norm of
every fast-weight tensor per block (from a snapshot the daemon writes, read back by the
in-process engine), non-finite values in that state or in the chunks, the daemon's RSS,
the window's round-trip p50 / p99, the log's size on disk. At the end the step time at
the first record against the last, measured interleaved in process from the two
snapshots (rounds of ``--block`` steps from each, alternating, as benches/report.py does),
so that a drift of the machine hits both alike.

    .venv/bin/python benches/soak.py [--steps 100000] [--mixers ttt_mlp ttt_linear gdn]
        [--preset demo|small] [--trained ttt_mlp=PATH ...] [--no-random]
        [--json out.json] [--plot out.png]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benches"))

from machine import cpu_model  # noqa: E402

CONTEXT_EVERY, CONTEXT_RUN = 32, 8  # the first 8 steps of every 32 are context-only
CAMERAS = ("top", "left_wrist", "right_wrist")


def random_checkpoint(preset: str, mixer: str, out: Path) -> Path:
    """A randomly initialised checkpoint of ``preset`` (``demo``: the demo's narrowed
    tiny preset, its gate open; ``small``) with the station's camera names."""
    import torch
    from robottt.demo import DemoConfig
    from robottt.export import save_policy
    from robottt.model import PolicyConfig, RoboTTTPolicy

    torch.manual_seed(0)
    if preset == "demo":
        cfg = PolicyConfig.preset("tiny", mixer=mixer, **DemoConfig().config_overrides)
    else:
        cfg = PolicyConfig.preset(preset, mixer=mixer)
    path = out / f"random-{preset}-{mixer}.safetensors"
    save_policy(RoboTTTPolicy(cfg).eval(), path, camera_names=list(CAMERAS[: cfg.n_cams]))
    return path


def station_frames(cameras: list, size: int, out: Path, episodes: int = 4) -> list:
    """(images [n_cams, H, W, 3], state) of every step of a few scripted episodes."""
    from robottt import episode_log
    from robottt.demo import DemoConfig
    from robottt.sim.record import record

    cams = [c if c in CAMERAS else "top" for c in cameras]
    folder = out / f"frames-{'-'.join(cams)}-{size}"
    if not folder.exists():  # recorded beside it, then renamed: a killed run leaves no half set
        uniq = list(dict.fromkeys(cams))
        tmp = folder.with_name(folder.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        station = DemoConfig().task_kwargs  # the demo's station
        record(
            "reach-cued", episodes, tmp, seed=0, workers=1, cameras=uniq, image_size=size,
            progress=False, **station,
        )  # fmt: skip
        tmp.rename(folder)
    frames = []
    for f in sorted(folder.glob("*.mcap")):
        ep = episode_log.read_episode(f)
        idx = [ep.camera_names.index(c) for c in cams]
        frames += [(ep.images[t][idx], ep.state[t]) for t in range(len(ep))]
    return frames


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def state_norms(engine, snapshot: bytes) -> tuple:
    """{tensor name: Frobenius norm} of the fast-weight state, and its non-finite count."""
    engine.restore(snapshot)
    norms, bad = {}, 0
    for name, a in engine.state_tensors().items():
        if a.dtype != np.float32 or name.endswith("step") or a.size == 0:
            continue  # the image history and the counters are not fast weights
        bad += int((~np.isfinite(a)).sum())
        norms[name] = float(np.linalg.norm(a[np.isfinite(a)]))
    return norms, bad


def soak_one(exe, ckpt: Path, args, work: Path, label: str) -> dict:
    """One episode of ``args.steps`` steps through the daemon; the records and the
    interleaved step-time check."""
    from robottt import _engine
    from robottt import client as rc
    from robottt.rollout.serve import SIM_GUARD_ARGS, ServeProcess
    from tqdm import tqdm

    engine = _engine.Policy.load(str(ckpt))
    if args.state_decay:  # the interleaved timing steps as the daemon did
        engine.state_decay = args.state_decay
    size = int(engine.config["image_size"])
    frames = station_frames(engine.camera_names, size, work)
    log_dir = work / f"log-{label}"
    snaps = work / f"snap-{label}"
    snaps.mkdir(exist_ok=True)
    robot = f"bench-soak-{uuid.uuid4().hex[:8]}"
    extra = [*SIM_GUARD_ARGS, "--state-decay", repr(args.state_decay)]
    proc = ServeProcess(exe, ckpt, robot, log_dir=log_dir, extra_args=extra)
    records, rtt, chunk_bad = [], [], 0
    t_start = time.monotonic()
    try:
        with rc.RobotClient(robot, timeout=60) as client:
            bar = tqdm(range(args.steps), desc=label, unit="step", disable=args.no_progress)
            for t in bar:
                images, state = frames[t % len(frames)]
                obs = {"images": images, "state": state, "is_first": t == 0}
                t0 = time.perf_counter_ns()
                if t % CONTEXT_EVERY < CONTEXT_RUN and t > 0:
                    client.observe_context(obs)
                else:
                    chunk = client.step(obs)
                    chunk_bad += int((~np.isfinite(chunk)).sum())
                rtt.append(time.perf_counter_ns() - t0)
                if (t + 1) % args.every == 0:
                    snap = snaps / f"{t + 1:07d}.bin"
                    client.snapshot(str(snap))
                    norms, bad = state_norms(engine, snap.read_bytes())
                    ms = np.asarray(rtt[-args.every :], dtype=np.float64) / 1e6
                    records.append(
                        {
                            "step": t + 1,
                            "norms": norms,
                            "non_finite_state": bad,
                            "non_finite_chunks": chunk_bad,
                            "rss_kib": rss_kib(proc.proc.pid),
                            "rtt_p50_ms": float(np.percentile(ms, 50)),
                            "rtt_p99_ms": float(np.percentile(ms, 99)),
                            "log_bytes": sum(f.stat().st_size for f in log_dir.glob("*.mcap")),
                        }
                    )
                    bar.set_postfix(rss=f"{records[-1]['rss_kib'] / 1024:.0f}MiB")
                    if t + 1 not in (args.every, 10 * args.every, args.steps):
                        snap.unlink()
    finally:
        proc.stop()
    wall = time.monotonic() - t_start
    log_files = sorted(log_dir.glob("*.mcap"))
    from robottt import episode_log

    logged = sum(len(episode_log.read_episode(f, allow_truncated=False)) for f in log_files)
    first, last = snaps / f"{args.every:07d}.bin", snaps / f"{args.steps:07d}.bin"
    # --rounds 0: no timing (an RSS-only run beside other work, to retime later or not)
    timing = (
        interleaved(engine, first.read_bytes(), last.read_bytes(), frames, args)
        if args.rounds > 1
        else None
    )
    return {
        "snapshots": [str(first), str(last)],
        "label": label,
        "checkpoint": str(ckpt),
        "mixer": engine.config["mixer"],
        "state_decay": args.state_decay,
        "steps": args.steps,
        "wall_s": wall,
        "records": records,
        "log_files": len(log_files),
        "log_bytes": sum(f.stat().st_size for f in log_files),
        "logged_steps": logged,
        "daemon_stats": [line for line in proc.lines if "steps=" in line][-1:],
        "interleaved": timing,
    }


def interleaved(engine, snap_a: bytes, snap_b: bytes, frames, args) -> dict:
    """Step time (ms) from snapshot A against snapshot B, in alternating rounds of
    ``args.block`` acting steps, each round restoring its snapshot first."""
    times = {"first": [], "last": []}
    text = engine.instruction or ""  # what the daemon used: the checkpoint's, else empty
    for r in range(args.rounds):
        for key, snap in (("first", snap_a), ("last", snap_b)):
            engine.restore(snap)
            for k in range(args.block):
                images, state = frames[(r * args.block + k) % len(frames)]
                obs = {"images": images, "state": state, "is_first": False, "instruction": text}
                t0 = time.perf_counter_ns()
                engine.step(obs)
                times[key].append((time.perf_counter_ns() - t0) / 1e6)
    out = {}
    for key, xs in times.items():
        xs = np.asarray(xs[args.block :])  # the first round warms the caches
        out[key] = {"p50_ms": float(np.percentile(xs, 50)), "p99_ms": float(np.percentile(xs, 99))}
    out["p99_ratio"] = out["last"]["p99_ms"] / out["first"]["p99_ms"]
    out["n_each"] = (args.rounds - 1) * args.block
    return out


def retime(args) -> int:
    """The interleaved check again for every run of ``args.retime``, from its kept files."""
    from robottt import _engine

    data = json.loads(args.retime.read_text())
    for run in data["runs"]:
        engine = _engine.Policy.load(run["checkpoint"])
        if run.get("state_decay"):
            engine.state_decay = run["state_decay"]
        work = Path(run["snapshots"][0]).parents[1]
        frames = station_frames(engine.camera_names, int(engine.config["image_size"]), work)
        a, b = (Path(p).read_bytes() for p in run["snapshots"])
        run["interleaved"] = interleaved(engine, a, b, frames, args)
        run["interleaved"]["retimed"] = time.strftime("%Y-%m-%d %H:%M:%S")
        print(summarize(run), flush=True)
    data["retime_cpu"] = cpu_model()
    args.retime.write_text(json.dumps(data, indent=1))
    print(markdown(data["runs"]))
    return 0


def summarize(run: dict) -> str:
    recs = run["records"]
    by = {r["step"]: r for r in recs}
    r10 = by.get(10 * recs[0]["step"], recs[min(9, len(recs) - 1)])
    end = recs[-1]
    norms0, norms1 = recs[0]["norms"], end["norms"]
    grow = max(norms1[k] / max(norms0[k], 1e-12) for k in norms0) if norms0 else float("nan")
    it = run["interleaved"]
    timing = (
        "no interleaved timing (--rounds 0)"
        if it is None
        else f"interleaved step p99 {it['first']['p99_ms']:.3f}"
        f" ms at {recs[0]['step']:,} vs {it['last']['p99_ms']:.3f} ms at {end['step']:,} "
        f"({it['p99_ratio']:.3f}x; p50 {it['first']['p50_ms']:.3f} vs {it['last']['p50_ms']:.3f})"
    )
    return (
        f"{run['label']}: {run['steps']:,} steps in {run['wall_s'] / 60:.1f} min; "
        f"non-finite state {end['non_finite_state']}, chunks {end['non_finite_chunks']}; "
        f"RSS {r10['rss_kib'] / 1024:.1f} MiB at {r10['step']:,} -> "
        f"{end['rss_kib'] / 1024:.1f} MiB at {end['step']:,} "
        f"({end['rss_kib'] / r10['rss_kib']:.3f}x); largest norm growth first -> last "
        f"record {grow:.3f}x; log {run['log_bytes'] / 2**20:.0f} MiB in {run['log_files']} "
        f"file(s), {run['logged_steps']:,} steps; {timing}"
    )


def markdown(runs: list) -> str:
    """One row per run: what docs/reliability.md "Soak" tabulates."""
    rows = [
        "| run | steps | non-finite | RSS at 10K → end | largest norm, first → last record "
        "(growth) | log | step p99 at 1K → end, interleaved (p50) |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        recs = run["records"]
        r10, end = recs[min(9, len(recs) - 1)], recs[-1]
        name = max(end["norms"], key=lambda k: end["norms"][k] / max(recs[0]["norms"][k], 1e-12))
        n0, n1 = recs[0]["norms"][name], end["norms"][name]
        it = run["interleaved"]
        timing = (
            "not timed"
            if it is None
            else f"{it['first']['p99_ms']:.2f} → {it['last']['p99_ms']:.2f} ms "
            f"({it['p99_ratio']:.3f}×; {it['first']['p50_ms']:.2f} → {it['last']['p50_ms']:.2f})"
        )
        rows.append(
            f"| `{run['label']}` | {run['steps']:,} | {end['non_finite_state']} / "
            f"{end['non_finite_chunks']} | {r10['rss_kib'] / 1024:.1f} → "
            f"{end['rss_kib'] / 1024:.1f} MiB ({end['rss_kib'] / r10['rss_kib']:.3f}×) | "
            f"`{name.removeprefix('head.blocks.')}` {n0:.2f} → {n1:.2f} ({n1 / n0:.2f}×) | "
            f"{run['log_bytes'] / 2**20:.0f} MiB, {run['log_files']} file(s), "
            f"{run['logged_steps']:,} steps ({run['steps'] - run['logged_steps']} dropped) | "
            f"{timing} |"
        )
    return "\n".join(rows)


def plot(runs: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(runs), 2, figsize=(11, 2.8 * len(runs)), squeeze=False)
    for ax, run in zip(axes, runs):
        steps = [r["step"] for r in run["records"]]
        for name in run["records"][0]["norms"]:
            ax[0].plot(steps, [r["norms"][name] for r in run["records"]], label=name, lw=1)
        ax[0].set_title(f"{run['label']}: fast-weight norms", fontsize=9)
        ax[0].set_yscale("log")
        ax[0].legend(fontsize=5, ncol=2)
        ax[1].plot(steps, [r["rss_kib"] / 1024 for r in run["records"]], "k-", label="RSS MiB")
        ax[1].set_title("daemon RSS (MiB, black), round trip p99 (ms, red)", fontsize=9)
        tw = ax[1].twinx()
        tw.plot(steps, [r["rtt_p99_ms"] for r in run["records"]], "r-", lw=0.8)
        ax[0].set_xlabel("step")
        ax[1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--mixers", nargs="+", default=["ttt_mlp", "ttt_linear", "gdn"])
    ap.add_argument("--preset", choices=["demo", "small"], default="demo")
    ap.add_argument("--trained", nargs="*", default=[], help="MIXER=PATH of trained checkpoints")
    ap.add_argument("--no-random", action="store_true", help="only the --trained checkpoints")
    ap.add_argument(
        "--rounds", type=int, default=21, help="interleaved rounds (+1 warm-up); 0: no timing"
    )
    ap.add_argument("--block", type=int, default=50)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--state-decay",
        type=float,
        default=0.0,
        metavar="LAMBDA",
        help="robottt-serve --state-decay (docs/model.md 'State decay'; default 0: off)",
    )
    ap.add_argument(
        "--work", type=Path, help="keep the frames, checkpoints and snapshots here (for --retime)"
    )
    ap.add_argument(
        "--retime",
        type=Path,
        metavar="JSON",
        help="only redo the interleaved step-time check of a --json written with --work "
        "(e.g. on a quiet machine), updating it",
    )
    args = ap.parse_args(argv)
    if args.rounds == 1 or args.rounds < 0:
        ap.error(f"--rounds must be 0 (no timing) or >= 2 (one warm-up round), got {args.rounds}")
    if args.steps < 10 * args.every or args.steps % args.every:
        ap.error("--steps must be a multiple of --every and at least 10 of them")
    trained = {}
    for item in args.trained:
        mixer, _, path = item.partition("=")
        if not Path(path).is_file():
            ap.error(f"--trained {item}: no such file")
        trained[mixer] = Path(path)
    from robottt.rollout.serve import serve_binary

    exe = serve_binary()
    if args.retime:
        return retime(args)
    out = {"cpu": cpu_model(), "args": {k: str(v) for k, v in vars(args).items()}, "runs": []}
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        jobs = [(f"{m} trained", trained[m]) for m in args.mixers if m in trained]
        if not args.no_random:
            jobs += [(f"{m} random", None) for m in args.mixers]
        for label, ckpt in jobs:
            mixer = label.split()[0]
            ckpt = ckpt or random_checkpoint(args.preset, mixer, work)
            if args.state_decay:
                label += f" decay {args.state_decay:g}"
            run = soak_one(exe, ckpt, args, work, label.replace(" ", "-"))
            out["runs"].append(run)
            print(summarize(run), flush=True)
            if args.json:
                args.json.write_text(json.dumps(out, indent=1))
            for f in (work / f"log-{run['label']}").glob("*.mcap"):
                f.unlink()  # a 100K-step log is hundreds of MB: its size is recorded
    if args.plot and out["runs"]:
        plot(out["runs"], args.plot)
    if out["runs"]:
        print(markdown(out["runs"]))
    print(f"CPU: {out['cpu']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
