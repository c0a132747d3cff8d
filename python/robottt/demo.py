"""``python -m robottt.demo`` (``make demo``): record → train → export → evaluate, end to end.

On the CPU, with no arguments, from a fresh clone (docs/demo.md):

1. **setup**: what this build has (the Rust engine, the MCAP episode log, the daemon client);
2. **record** ``train_episodes`` scripted-expert episodes of ``reach-cued`` (4 pads; the
   lit pad goes dark before the go signal, so only a policy with memory can beat 25%);
3. **train** a ``ttt_mlp`` policy and the single-step baseline ``none`` on the same data
   with the same recipe and number of steps, in parallel, one process (one torch thread)
   per core;
4. **export** both to ``model.safetensors`` (the trainer does; checked by the validating loader);
5. **evaluate** both closed loop on held-out seeds: the TTT policy through ``robottt-serve``
   (built with cargo if needed, started with the TTT checkpoint, one daemon per rollout
   worker, stopped at the end; if it cannot be built or started the demo says why and
   evaluates in process), the baseline in process;
6. **report**: one table, ``demo_out/results.json``, plots (training curves, success per
   policy) and a GIF of a TTT episode.

Everything expensive is cached under ``demo_out/cache/`` by content: the key of a data set
hashes its recording arguments and the simulator's source; the key of a checkpoint hashes
the data key, the recipe and the model and trainer source. A second run reuses them.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib
import json
import multiprocessing as mp
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

MIXERS = ("ttt_mlp", "none")


@dataclass
class DemoConfig:
    """Everything the demo does; the defaults are what ``make demo`` runs."""

    out: str = "demo_out"
    task: str = "reach-cued"
    # The station that asks for memory: a fixed pad per corner, a short cue, an 8-step wait
    # held by the interlock (docs/demo.md, "Task and recipe").
    task_kwargs: dict = field(
        default_factory=lambda: {
            "n_targets": 4,
            "cue_steps": 5,
            "delay_steps": 8,
            "pad_slots": [3, 0, 11, 8],
            "cue_halo": 0.15,
        }
    )
    train_episodes: int = 64
    data_seed: int = 0
    config: str = "tiny"
    # The tiny preset narrowed for the CPU budget, a gate that starts open and the state
    # carried by the τ = 0 evaluation (docs/demo.md, "Task and recipe"; docs/model.md).
    config_overrides: dict = field(
        default_factory=lambda: {
            "d_model": 64,
            "n_heads": 2,
            "vl_layers": 1,
            "n_registers": 2,
            "horizon": 16,
            "gate_init": 0.5,
            "state_advance": "first",
        }
    )
    context: int = 32
    segment: int = 32
    steps: int = 1000
    batch_size: int = 8
    lr: float = 2e-3
    warmup: int = 10
    train_seed: int = 0
    # torch.compile of the head's per-step evaluation: the same math, half a TTT step's time
    # (docs/training.md, "Speed").
    compile: bool = True
    eval_episodes: int = 20
    eval_seed: int = 100_000
    execute: int = 8
    workers: int = 2
    serve_seed: int = 0
    progress: bool = True

    def __post_init__(self) -> None:
        problems = []
        for name in (
            "train_episodes",
            "context",
            "segment",
            "steps",
            "batch_size",
            "eval_episodes",
            "execute",
            "workers",
        ):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if problems:
            raise ValueError("invalid demo config: " + "; ".join(problems))


# ---- content keys ------------------------------------------------------------------------


def _source_hash(*packages: str) -> str:
    """sha256 over the .py files of the named robottt subpackages/modules (sorted by path)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for pkg in packages:
        p = root / pkg
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p.with_suffix(".py")]
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _key(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def data_spec(cfg: DemoConfig) -> dict:
    return {
        "task": cfg.task,
        "task_kwargs": cfg.task_kwargs,
        "episodes": cfg.train_episodes,
        "seed": cfg.data_seed,
        "cameras": ["top"],
        "image_size": _preset_image_size(cfg),
        "variant": "plain",
        "sim_source": _source_hash("sim", "data"),
    }


def _preset_image_size(cfg: DemoConfig) -> int:
    from robottt.model.config import PRESETS

    return int(cfg.config_overrides.get("image_size", PRESETS[cfg.config]["image_size"]))


def train_args(cfg: DemoConfig, mixer: str) -> dict:
    return {
        "config": cfg.config,
        "mixer": mixer,
        "config_overrides": cfg.config_overrides,
        "context": cfg.context,
        "segment": cfg.segment,
        "steps": cfg.steps,
        "batch_size": cfg.batch_size,
        "lr": cfg.lr,
        "warmup": cfg.warmup,
        "seed": cfg.train_seed,
        "compile": cfg.compile,
    }


# ---- stages --------------------------------------------------------------------------------


def _banner(msg: str) -> None:
    print(f"\n== {msg}", flush=True)


def capabilities() -> dict:
    """What this build has: the engine's Policy, the episode log, the daemon client."""
    from robottt.rollout.drivers import DriverUnavailable, daemon_client_class, engine_policy_class

    caps = {}
    try:
        engine_policy_class()
        caps["engine"] = None
    except DriverUnavailable as e:
        caps["engine"] = str(e)
    try:
        mod = importlib.import_module("robottt.episode_log")
        caps["episode_log"] = (
            None
            if all(hasattr(mod, f) for f in ("write_episode", "read_episode"))
            else "robottt.episode_log lacks write_episode/read_episode"
        )
    except Exception as e:  # ImportError, or a module that does not match the built engine
        caps["episode_log"] = (
            f"robottt.episode_log is not usable in this build ({type(e).__name__}: {e})"
        )
    try:
        # the client only; whether robottt-serve answers is checked at stage 5
        daemon_client_class()
        caps["daemon client"] = None
    except DriverUnavailable as e:
        caps["daemon client"] = str(e)
    return caps


def stage_record(cfg: DemoConfig, cache: Path, caps: dict) -> dict:
    """The training data: MCAP files in a content-keyed directory, or (until the episode
    log lands) a recipe each trainer process records from in memory."""
    spec = data_spec(cfg)
    key = _key(spec)
    if caps["episode_log"] is not None:
        print(
            f"episode log unavailable ({caps['episode_log']}): each trainer records the same "
            f"{cfg.train_episodes} seeded episodes in memory; nothing is written or cached",
            flush=True,
        )
        return {"mode": "memory", "spec": spec, "key": key, "dir": None}
    d = cache / f"data-{key}"
    marker = d / "complete.json"
    if marker.exists():
        print(f"reusing {cfg.train_episodes} episodes in {d}", flush=True)
        return {"mode": "mcap", "spec": spec, "key": key, "dir": str(d)}
    from robottt.sim.record import record

    if d.exists():
        shutil.rmtree(d)
    res = record(
        cfg.task,
        cfg.train_episodes,
        d,
        seed=cfg.data_seed,
        workers=cfg.workers,
        cameras=tuple(spec["cameras"]),
        image_size=spec["image_size"],
        progress=cfg.progress,
        **cfg.task_kwargs,
    )
    ok = sum(r[1] for r in res)
    if ok < len(res):
        print(
            f"note: the expert failed {len(res) - ok} of {len(res)} episodes; "
            "they stay in the data",
            flush=True,
        )
    marker.write_text(
        json.dumps({"spec": spec, "expert_success": ok, "steps": sum(r[2] for r in res)}, indent=2)
    )
    return {"mode": "mcap", "spec": spec, "key": key, "dir": str(d)}


def _memory_episodes(spec: dict):
    from robottt.sim import make
    from robottt.sim.record import record_episode

    env = make(
        spec["task"],
        seed=0,
        cameras=tuple(spec["cameras"]),
        image_size=spec["image_size"],
        **spec["task_kwargs"],
    )
    try:
        return [
            record_episode(spec["task"], spec["seed"] + i, env=env) for i in range(spec["episodes"])
        ]
    finally:
        env.close()


def _train_worker(run_dir: str, targs: dict, data: dict) -> None:
    """One training run in its own process (one torch thread); output to run_dir/train.log."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    log = open(Path(run_dir) / "train.log", "a", buffering=1)
    sys.stdout = sys.stderr = log
    import torch
    import torch._dynamo  # noqa: F401  (before any EGL context: see below)

    torch.set_num_threads(1)
    from robottt.train import loop

    common = dict(out=run_dir, threads=1, progress=False, ckpt_every=50, resume=True, **targs)
    if data["mode"] == "mcap":
        cfg = loop.TrainConfig(data=data["dir"], **common)
    else:
        # Until robottt.episode_log lands there is no file to hand the trainer: record the
        # (seeded, deterministic) episodes here and give them to the recipe's loader.
        # torch._dynamo (imported by the optimizer) loads triton's LLVM; loaded after
        # MuJoCo's EGL context (Mesa llvmpipe, its own LLVM) it segfaults, so it is imported first.
        episodes = _memory_episodes(data["spec"])
        loop.load_episodes = lambda *_a, **_k: episodes
        cfg = loop.TrainConfig(data=f"<in-memory {data['key']}>", **common)
    summary = loop.train(cfg)
    print(json.dumps(summary))


def stage_train(cfg: DemoConfig, cache: Path, data: dict, on_core_free=None) -> dict:
    """Both policies, in parallel, one process each; cached by content. Returns per mixer
    ``{"dir", "checkpoint", "seconds", "cached"}``."""
    from tqdm import tqdm

    from robottt.train.metrics import read_jsonl

    src = _source_hash("model", "train", "data", "export")
    runs = {}
    for mixer in MIXERS:
        targs = train_args(cfg, mixer)
        d = cache / f"train-{mixer}-{_key({'data': data['key'], 'train': targs, 'src': src})}"
        done = (d / "model.safetensors").exists() and (d / "summary.json").exists()
        runs[mixer] = {
            "dir": str(d),
            "checkpoint": str(d / "model.safetensors"),
            "cached": done,
            "targs": targs,
        }
    todo = [m for m in MIXERS if not runs[m]["cached"]]
    for m in MIXERS:
        if runs[m]["cached"]:
            print(f"reusing {m} checkpoint {runs[m]['checkpoint']}", flush=True)
    procs = {}
    ctx = mp.get_context("spawn")
    for m in todo:
        Path(runs[m]["dir"]).mkdir(parents=True, exist_ok=True)
        p = ctx.Process(
            target=_train_worker, args=(runs[m]["dir"], runs[m]["targs"], data), name=f"train-{m}"
        )
        p.start()
        procs[m] = p
    if procs:
        print(
            f"training {', '.join(procs)} in parallel "
            f"({cfg.steps} steps, batch {cfg.batch_size}, T={cfg.context}); "
            f"logs: <run>/train.log",
            flush=True,
        )
    bars = {
        m: tqdm(
            total=cfg.steps,
            desc=f"train {m:8s}",
            position=i,
            unit="step",
            dynamic_ncols=True,
            disable=not cfg.progress,
        )
        for i, m in enumerate(procs)
    }
    while procs:
        time.sleep(2.0)
        for m in list(procs):
            recs = read_jsonl(Path(runs[m]["dir"]) / "metrics.jsonl")
            if recs and recs[-1]["step"] != bars[m].n:
                bars[m].n = recs[-1]["step"]
                bars[m].set_postfix(loss=f"{recs[-1]['loss']:.3f}")
                bars[m].refresh()
            if not procs[m].is_alive():
                procs[m].join()
                code = procs[m].exitcode
                bars[m].close()
                del procs[m]
                if code != 0:
                    for other in procs.values():
                        other.terminate()
                    tail = (Path(runs[m]["dir"]) / "train.log").read_text()[-3000:]
                    raise RuntimeError(
                        f"training {m} failed (exit {code}); end of its log:\n{tail}"
                    )
                if procs and on_core_free is not None:
                    on_core_free()  # one trainer left: a core is idle until it ends
                    on_core_free = None
    for m in MIXERS:
        summary = json.loads((Path(runs[m]["dir"]) / "summary.json").read_text())
        if not Path(runs[m]["checkpoint"]).exists():
            raise RuntimeError(f"training {m} ended without {runs[m]['checkpoint']}")
        recs = read_jsonl(Path(runs[m]["dir"]) / "metrics.jsonl")
        runs[m]["seconds"] = (
            float(recs[-1]["elapsed_s"]) if recs else float(summary.get("seconds", 0.0))
        )
        runs[m]["final_loss"] = summary.get("final_loss")
    return runs


def stage_export_check(runs: dict) -> None:
    """Reload every exported checkpoint with the validating loader (the engine's checks)."""
    from robottt.export import load_safetensors

    for m, r in runs.items():
        load_safetensors(r["checkpoint"])
        print(f"{m}: {r['checkpoint']} loads and validates", flush=True)


def _eval_key(cfg: DemoConfig, ckpt: Path, via_daemon: bool) -> str:
    eargs = {
        "task": cfg.task,
        "task_kwargs": cfg.task_kwargs,
        "episodes": cfg.eval_episodes,
        "seed": cfg.eval_seed,
        "execute": cfg.execute,
        "via_daemon": via_daemon,
    }
    if via_daemon:
        from robottt.rollout.serve import SIM_GUARD_ARGS

        eargs["serve_args"] = list(SIM_GUARD_ARGS) + ["--seed", str(cfg.serve_seed)]
    return _key(
        {
            "ckpt": hashlib.sha256(ckpt.read_bytes()).hexdigest(),
            "eval": eargs,
            "src": _source_hash("rollout", "sim", "model"),
        }
    )


def _evaluate_one(
    cfg: DemoConfig, ckpt: Path, d: Path, m: str, via_daemon: bool, robots=None
) -> dict:
    from robottt.rollout.evaluate import evaluate, write_results
    from robottt.sim import viewer

    kw = dict(
        episodes=cfg.eval_episodes,
        seed=cfg.eval_seed,
        execute=cfg.execute,
        workers=cfg.workers,
        out_dir=d,
        task_kwargs=cfg.task_kwargs,
        keep_episodes=True,
        progress=cfg.progress,
        desc=f"eval {m}{' (daemon)' if via_daemon else ''}",
    )
    res = evaluate(ckpt, cfg.task, via_daemon=via_daemon, robots=robots, **kw)
    episodes = res.pop("_episodes")
    write_results(res, d / "results.json")
    pick = next((e for e in episodes if e.success), episodes[0])
    viewer.to_gif(pick, d / "sample.gif", scale=3)
    return res


def _cached_eval(d: Path) -> Optional[dict]:
    if (d / "results.json").exists() and (d / "sample.gif").exists():
        res = json.loads((d / "results.json").read_text())
        res["eval_dir"] = str(d)
        return res
    return None


def stage_evaluate(cfg: DemoConfig, cache: Path, runs: dict, caps: dict, prebuild=None) -> dict:
    """Closed-loop evaluation of both checkpoints, cached by checkpoint content and evaluation
    arguments. The TTT policy goes through ``robottt-serve``: the daemon is built if needed
    (cargo, idempotent), started with the TTT checkpoint (one daemon per worker), the
    episodes run through ``robottt.client``, and the daemons are stopped whatever happens.
    If the daemon cannot be had (no client, no cargo, a failed build or start), the reason
    is printed and the TTT policy is evaluated in process (``"via_daemon": false``)."""
    from robottt.rollout.drivers import DriverUnavailable

    out = {}
    for m in MIXERS:
        ckpt = Path(runs[m]["checkpoint"])
        want_daemon = m == "ttt_mlp"
        if want_daemon and caps["daemon client"] is not None:
            print(
                f"daemon client unavailable ({caps['daemon client']}); evaluating {m} in process",
                flush=True,
            )
            want_daemon = False
        if want_daemon:
            d = cache / f"eval-{m}-daemon-{_eval_key(cfg, ckpt, True)}"
            cached = _cached_eval(d)
            if cached is not None:
                print(
                    f"reusing {m} evaluation {d / 'results.json'} (through robottt-serve)",
                    flush=True,
                )
                out[m] = cached
                continue
            try:
                out[m] = _evaluate_via_daemon(cfg, ckpt, d, m, prebuild)
                out[m]["eval_dir"] = str(d)
                continue
            except (DriverUnavailable, _daemon_errors()) as e:
                print(
                    f"robottt-serve unavailable: {type(e).__name__}: {e}\n"
                    f"-> evaluating {m} in process instead "
                    f'(results.json says "via_daemon": false)',
                    flush=True,
                )
        d = cache / f"eval-{m}-{_eval_key(cfg, ckpt, False)}"
        cached = _cached_eval(d)
        if cached is not None:
            print(f"reusing {m} evaluation {d / 'results.json'}", flush=True)
            out[m] = cached
            continue
        out[m] = _evaluate_one(cfg, ckpt, d, m, via_daemon=False)
        out[m]["eval_dir"] = str(d)
    return out


def _daemon_errors() -> type:
    """The client's error base class (a daemon that stops answering mid-run), if importable."""
    try:
        from robottt.client import DaemonError

        return DaemonError
    except Exception:  # the client is not usable in this build: nothing of it can be raised
        from robottt.rollout.drivers import DriverUnavailable

        return DriverUnavailable


def _evaluate_via_daemon(cfg: DemoConfig, ckpt: Path, d: Path, m: str, prebuild=None) -> dict:
    from robottt.rollout.evaluate import write_results
    from robottt.rollout.serve import serve_binary, serve_many

    if prebuild is not None and prebuild.poll() is None:
        t = time.perf_counter()
        print("waiting for the background build of robottt-serve", flush=True)
        prebuild.wait()
        print(
            f"  done in {time.perf_counter() - t:.0f} s (exit status {prebuild.returncode})",
            flush=True,
        )
    exe = serve_binary(quiet=not cfg.progress)
    n = min(cfg.workers, cfg.eval_episodes)
    t = time.perf_counter()
    print(
        f"starting {n} robottt-serve daemon(s) with {ckpt} "
        f"(one per rollout worker; logs in {d / 'daemon_logs'})",
        flush=True,
    )
    with serve_many(
        exe, ckpt, n, log_dir=d / "daemon_logs", seed=cfg.serve_seed, prefix="demo"
    ) as daemons:
        print(
            f"  ready in {time.perf_counter() - t:.1f} s: "
            f"robots {', '.join(x.robot for x in daemons)}",
            flush=True,
        )
        res = _evaluate_one(cfg, ckpt, d, m, via_daemon=True, robots=[x.robot for x in daemons])
    codes = [x.returncode for x in daemons]
    print(f"  robottt-serve stopped (exit status {', '.join(map(str, codes))})", flush=True)
    res["daemon"] = {
        "binary": str(exe),
        "robots": [x.robot for x in daemons],
        "args": daemons[0].args[1:],
        "exit_codes": codes,
        "log_dir": str(d / "daemon_logs"),
    }
    write_results(res, d / "results.json")
    return res


def _wilson(k: int, n: int, z: float = 1.96) -> tuple:
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / den
    return max(0.0, c - h), min(1.0, c + h)


def stage_report(
    cfg: DemoConfig, out: Path, cache: Path, runs: dict, evals: dict, t_train: float
) -> dict:
    """The table, results.json, the plots and the sample GIF."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from robottt.rollout.evaluate import format_table
    from robottt.train.metrics import read_jsonl

    ttt = evals["ttt_mlp"]
    lat = ttt["latency_ms"]
    results = {
        "task": cfg.task,
        "task_kwargs": cfg.task_kwargs,
        "policies": {
            m: {
                "success_rate": e["success_rate"],
                "episodes": e["episodes"],
                "stages_mean": e["stages_mean"],
                "successes": e["successes"],
                "success_ci95": list(_wilson(e["successes"], e["episodes"])),
                "engine": e["engine"],
                "checkpoint": runs[m]["checkpoint"],
                "train_seconds": runs[m]["seconds"],
                "final_loss": runs[m]["final_loss"],
                "latency_ms": e["latency_ms"],
            }
            for m, e in evals.items()
        },
        "latency_ms": {"p50": lat["p50"], "p99": lat["p99"]},
        "via_daemon": bool(ttt["via_daemon"]),
        "daemon": ttt.get("daemon"),
        "daemon_stats": ttt.get("daemon_stats"),
        "train_minutes": t_train / 60.0,
        "chance": 1.0 / int(cfg.task_kwargs.get("n_targets", 4))
        if cfg.task == "reach-cued"
        else None,
        "train": {
            "episodes": cfg.train_episodes,
            "steps": cfg.steps,
            "batch_size": cfg.batch_size,
            "context": cfg.context,
            "segment": cfg.segment,
            "lr": cfg.lr,
            "config": cfg.config,
            "config_overrides": cfg.config_overrides,
        },
        "eval": {"seed": cfg.eval_seed, "execute": cfg.execute},
    }
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.json", "w") as f:
        json.dump(results, f, indent=2)

    # Training curves.
    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for m, color in zip(MIXERS, ("tab:blue", "tab:gray")):
        recs = read_jsonl(Path(runs[m]["dir"]) / "metrics.jsonl")
        steps, loss = [r["step"] for r in recs], [r["loss"] for r in recs]
        k = max(1, len(loss) // 20)
        smooth = [
            sum(loss[max(0, i - k + 1) : i + 1]) / len(loss[max(0, i - k + 1) : i + 1])
            for i in range(len(loss))
        ]
        ax.plot(steps, loss, lw=0.6, alpha=0.35, color=color)
        ax.plot(steps, smooth, lw=2, color=color, label=f"{m} ({runs[m]['seconds'] / 60:.1f} min)")
    ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("flow-matching loss")
    ax.set_title(f"{cfg.task}: training on {cfg.train_episodes} expert episodes")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(str(out / "training_curves.png"))

    # Success per policy, with 95% Wilson intervals and the chance level.
    fig = Figure(figsize=(4.5, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    names = list(evals)
    rates = [evals[m]["success_rate"] for m in names]
    ci = [_wilson(evals[m]["successes"], evals[m]["episodes"]) for m in names]
    err = [[r - lo for r, (lo, _) in zip(rates, ci)], [hi - r for r, (_, hi) in zip(rates, ci)]]
    ax.bar(names, rates, yerr=err, capsize=6, color=["tab:blue", "tab:gray"][: len(names)])
    if results["chance"] is not None:
        ax.axhline(
            results["chance"], ls="--", color="tab:red", label=f"chance {results['chance']:.0%}"
        )
        ax.legend()
    ax.set_ylim(0, 1)
    ax.set_ylabel(f"success over {evals[names[0]]['episodes']} episodes")
    ax.set_title(cfg.task)
    fig.tight_layout()
    fig.savefig(str(out / "success.png"))

    shutil.copyfile(Path(evals["ttt_mlp"]["eval_dir"]) / "sample.gif", out / "sample_ttt_mlp.gif")
    for m in MIXERS:
        shutil.copyfile(Path(runs[m]["dir"]) / "metrics.jsonl", out / f"metrics_{m}.jsonl")
        shutil.copyfile(Path(evals[m]["eval_dir"]) / "results.json", out / f"rollout_{m}.json")

    print(format_table([evals[m] for m in MIXERS]))
    return results


def run(cfg: DemoConfig) -> dict:
    """The whole demo; returns the results dict also written to ``<out>/results.json``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    t0 = time.perf_counter()
    out = Path(cfg.out)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    timings = {}

    _banner("1/6 setup")
    caps = capabilities()
    for what, why in caps.items():
        print(f"  {what:13s} {'yes' if why is None else 'no: ' + why}", flush=True)

    _banner(f"2/6 record {cfg.train_episodes} expert episodes of {cfg.task} {cfg.task_kwargs}")
    t = time.perf_counter()
    data = stage_record(cfg, cache, caps)
    timings["record_s"] = time.perf_counter() - t

    _banner(f"3/6 train {' and '.join(MIXERS)} on the same data, same recipe")
    t = time.perf_counter()
    prebuilds = []
    try:
        runs = stage_train(
            cfg, cache, data, on_core_free=lambda: prebuilds.append(_start_serve_build(cache, caps))
        )
        prebuild = prebuilds[0] if prebuilds else None
        timings["train_s"] = time.perf_counter() - t
        t_train = max(r["seconds"] for r in runs.values())

        _banner("4/6 export (model.safetensors, validated)")
        stage_export_check(runs)

        _banner(
            f"5/6 evaluate closed loop: {cfg.eval_episodes} held-out episodes each, "
            f"execute {cfg.execute} of each chunk"
        )
        t = time.perf_counter()
        evals = stage_evaluate(cfg, cache, runs, caps, prebuild)
        timings["eval_s"] = time.perf_counter() - t
    finally:
        for proc in prebuilds:
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait()

    _banner("6/6 report")
    results = stage_report(cfg, out, cache, runs, evals, t_train)
    timings["total_s"] = time.perf_counter() - t0
    results["timings_s"] = timings
    with open(out / "results.json", "w") as f:
        json.dump(results, f, indent=2)
    print(
        f"\ntotal {timings['total_s'] / 60:.1f} min (record {timings['record_s']:.0f} s, train "
        f"{timings['train_s'] / 60:.1f} min, eval {timings['eval_s']:.0f} s); "
        f"results, plots and a GIF in {out}/"
    )
    return results


def _start_serve_build(cache: Path, caps: dict):
    """Build robottt-serve at nice 19 on the core the baseline's trainer leaves idle, while
    the TTT trainer runs on, so stage 5 finds it built. None if nothing is to be built.
    (Started with both trainers, even at nice 19, it slowed them by 20–30%.)"""
    if caps["daemon client"] is not None:
        return None
    from robottt.rollout.serve import build_in_background

    log = cache / "serve-build.log"
    proc = build_in_background(log)
    if proc is not None:
        print(f"building robottt-serve in the background at nice 19 (log: {log})", flush=True)
    return proc


def main(argv=None) -> int:
    d = DemoConfig()
    p = argparse.ArgumentParser(prog="python -m robottt.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=d.out)
    p.add_argument("--train-episodes", type=int, default=d.train_episodes)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        cfg = dataclasses.replace(
            d,
            out=a.out,
            train_episodes=a.train_episodes,
            steps=a.steps,
            eval_episodes=a.eval_episodes,
            progress=not a.no_progress,
        )
        run(cfg)
    except (ValueError, RuntimeError) as e:
        print(f"robottt.demo: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
