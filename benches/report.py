"""The latency-vs-context report (issue 8): runs `cargo bench --bench latency_vs_context`,
reads its per-step JSON, steps the same kind of checkpoint in PyTorch (eager and
torch.compile) and ONNX Runtime at 1K and 8K context, and writes a table, a plot and a
summary.

    .venv/bin/python benches/report.py                  # full bench (~15 min) + PyTorch (5-7 min)
    .venv/bin/python benches/report.py --quick          # smoke: contexts 32..256
    .venv/bin/python benches/report.py --no-run --no-torch   # re-read the last bench's files

Inputs (written by benches/latency_vs_context.rs): one file per point,
`<target>/latency_vs_context/<mixer>_<context>.json` with the step times `step_ns` of the
steps measured after really running `context` steps, the state bytes and the FLOPs per
step, plus `machine.json` with the f32 GEMM peak measured in the same run (<target> is
$CARGO_TARGET_DIR or `target`). Outputs under `--out` (default benches/out):
`latency_vs_context.md` (also printed), `latency_vs_context.png`, `latency_vs_context.json`.

Statistics: p50 and p99 are nearest-rank percentiles of the measured steps (the value at
rank ceil(p·n) of the sorted times). GFLOP/s = flops_per_step / p50. The context ratio
is p50 at 8K over p50 at 1K, or largest over smallest context measured when those are
absent (the quick run; the table says which).

PyTorch part: a random `small` checkpoint of the mixer (seed 0, tanh gates opened to
α = 0.5 as in benches/torch_vs_engine.py, so the temporal branch does real work) is
exported and loaded by the engine (`robottt._engine.Policy`). The engine really runs the
context (context-only steps by default, `--torch-build step` for full steps); at each
measured context its temporal state (`state_tensors()`) is loaded into the PyTorch
policies (`PolicyState.load_flat_dict`) and into ONNX Runtime's buffers (the step exported
by `robottt.onnx_step`, `ORT_ENABLE_ALL`, IO binding, the same intra-op thread count; not
for kv_attention, whose cache has no fixed shape), one more step with the same observation
and noise must give the same action from all of them (checked to `--torch-tol`), then eager
PyTorch (inference_mode), torch.compile'd PyTorch (inductor, default mode), ONNX Runtime
and the engine are stepped interleaved,
step by step, on the same observations with the same thread count, and the engine's state
is restored before the context grows further.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parent.parent
MIXERS = ("ttt_mlp", "ttt_linear", "gdn", "kv_attention", "none")
FLAT_MIXERS = ("ttt_mlp", "ttt_linear", "gdn")  # the fixed-size states: latency must stay flat
BENCH_INSTRUCTION = "put the red part in the left socket"
TARGET = dict(flat_ratio=1.03, tail=1.5, eager=5.0, compiled=2.0, onnx=1.5, peak_pct=40.0)


# ---- statistics and units -------------------------------------------------------------------


def percentile(xs, p: float) -> float:
    """Nearest-rank percentile: the value at rank ceil(p·n) (1-based) of the sorted values."""
    if not xs:
        raise ValueError("percentile of no values")
    s = sorted(xs)
    return float(s[min(len(s) - 1, max(0, int(math.ceil(p * len(s))) - 1))])


def human_bytes(n: Optional[float]) -> str:
    """1536 → '1.5 KiB' (binary units); 0 → '0 B'."""
    if n is None:
        return "n/a"
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def context_label(c: int) -> str:
    """1024 → '1K', 8192 → '8K', 32 → '32'."""
    return f"{c // 1024}K" if c >= 1024 and c % 1024 == 0 else str(c)


def fmt(x: Optional[float], spec: str = ".2f", none: str = "n/a") -> str:
    return none if x is None else format(x, spec)


# ---- the bench ------------------------------------------------------------------------------


def default_results_dir() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", "target"))
    if not target.is_absolute():
        target = ROOT / target
    return target / "latency_vs_context"


def run_bench(quick: bool) -> None:
    """`cargo bench --bench latency_vs_context [-- --quick]`, output streamed; raises on failure."""
    cmd = ["cargo", "bench", "--bench", "latency_vs_context"] + (["--", "--quick"] if quick else [])
    env = dict(os.environ, **({"ROBOTTT_BENCH_QUICK": "1"} if quick else {}))
    print("$ " + " ".join(cmd), flush=True)
    rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
    if rc != 0:
        raise SystemExit(f"report.py: {' '.join(cmd)} failed with exit status {rc}")


def load_points(results_dir: Path, quick: bool, since: Optional[float] = None) -> tuple:
    """(points, machine, notes) from the bench's files.

    Keeps the points of the requested kind (quick or full); when --no-run finds none of
    that kind it takes whatever is there and says so. ``since`` (a time.time()) drops files
    older than the run that was just made.
    """
    notes = []
    if not results_dir.is_dir():
        raise SystemExit(
            f"report.py: no results in {results_dir} (run the bench, or pass --results-dir)"
        )
    points = []
    for f in sorted(results_dir.glob("*.json")):
        if f.name == "machine.json" or (since is not None and f.stat().st_mtime < since):
            continue
        d = json.loads(f.read_text())
        if not isinstance(d, dict) or "step_ns" not in d or "mixer" not in d:
            notes.append(f"skipped {f.name}: not a bench point")
            continue
        d["_file"] = f.name
        points.append(d)
    wanted = [p for p in points if bool(p.get("quick", False)) == quick]
    if not wanted and points:
        kinds = sorted({"quick" if p.get("quick") else "full" for p in points})
        notes.append(
            f"no {'quick' if quick else 'full'} points in {results_dir}; "
            f"using the {'/'.join(kinds)} ones found"
        )
        wanted = points
    if not wanted:
        raise SystemExit(f"report.py: no bench points in {results_dir}")
    machine = None
    mf = results_dir / "machine.json"
    if mf.is_file():
        machine = json.loads(mf.read_text())
    else:
        notes.append("machine.json missing: no GEMM peak, % of peak not computed")
    order = {m: i for i, m in enumerate(MIXERS)}
    wanted.sort(key=lambda p: (order.get(p["mixer"], len(order)), p["mixer"], int(p["context"])))
    return wanted, machine, notes


def criterion_median_ms(criterion_dir: Path, mixer: str, context: int) -> Optional[float]:
    f = criterion_dir / mixer / str(context) / "new" / "estimates.json"
    try:
        return json.loads(f.read_text())["median"]["point_estimate"] / 1e6
    except (OSError, KeyError, ValueError, TypeError):
        return None


def summarize(points: list, machine: Optional[dict], criterion_dir: Optional[Path]) -> tuple:
    """Per-point rows and per-mixer summaries (the numbers of the table)."""
    peak = machine.get("gemm_peak_gflops") if machine else None
    rows = []
    for p in points:
        ns = [int(x) for x in p["step_ns"]]
        p50, p99 = percentile(ns, 0.50) / 1e6, percentile(ns, 0.99) / 1e6
        flops = p.get("flops_per_step")
        gflops = flops / (p50 * 1e-3) / 1e9 if flops and p50 > 0 else None
        sb = p.get("state_bytes") or {}
        rows.append(
            {
                "mixer": p["mixer"],
                "preset": p.get("preset"),
                "context": int(p["context"]),
                "context_start": p.get("context_start"),
                "context_end": p.get("context_end"),
                "threads": p.get("threads"),
                "warmup": p.get("warmup"),
                "quick": bool(p.get("quick", False)),
                "n_steps": len(ns),
                "p50_ms": p50,
                "p99_ms": p99,
                "p99_over_p50": p99 / p50 if p50 > 0 else None,
                "mean_ms": sum(ns) / len(ns) / 1e6,
                "max_ms": max(ns) / 1e6,
                "fast_weights_bytes": sb.get("fast_weights"),
                "kv_cache_bytes": sb.get("kv_cache"),
                "state_total_bytes": sb.get("total"),
                "flops_per_step": flops,
                "gflops": gflops,
                "pct_of_peak": 100.0 * gflops / peak if gflops is not None and peak else None,
                "criterion_median_ms": criterion_median_ms(
                    criterion_dir, p["mixer"], int(p["context"])
                )
                if criterion_dir is not None
                else None,
            }
        )
    mixers = {}
    for m in dict.fromkeys(r["mixer"] for r in rows):
        rs = sorted((r for r in rows if r["mixer"] == m), key=lambda r: r["context"])
        by_ctx = {r["context"]: r for r in rs}
        if 1024 in by_ctx and 8192 in by_ctx:
            lo, hi, exact = by_ctx[1024], by_ctx[8192], True
        else:
            lo, hi, exact = rs[0], rs[-1], False
        ratio = hi["p50_ms"] / lo["p50_ms"] if len(rs) > 1 and lo["p50_ms"] > 0 else None
        p50s = [r["p50_ms"] for r in rs]
        mixers[m] = {
            "contexts": [r["context"] for r in rs],
            "ratio": ratio,
            "ratio_label": f"{context_label(hi['context'])}/{context_label(lo['context'])}",
            "ratio_is_8k_1k": exact,
            "monotonic": all(a <= b for a, b in zip(p50s, p50s[1:])),
            "max_p99_over_p50": max(r["p99_over_p50"] for r in rs if r["p99_over_p50"] is not None),
        }
    return rows, mixers


# ---- targets --------------------------------------------------------------------------------


def met_word(ok: Optional[bool]) -> str:
    return "not measured" if ok is None else ("met" if ok else "**missed**")


def evaluate_targets(rows: list, mixers: dict, torch_res: Optional[dict]) -> list:
    """Each target of issue 8 with the measured value and met / missed (None: not measured)."""
    t = []
    for m in FLAT_MIXERS:
        s = mixers.get(m)
        if s is None or s["ratio"] is None:
            t.append(
                dict(
                    target=f"{m}: 8K/1K p50 ≤ {TARGET['flat_ratio']}",
                    measured="not measured",
                    met=None,
                )
            )
            continue
        label = s["ratio_label"] + ("" if s["ratio_is_8k_1k"] else " (8K/1K not measured)")
        t.append(
            dict(
                target=f"{m}: 8K/1K p50 ≤ {TARGET['flat_ratio']}",
                measured=f"{label} = {s['ratio']:.3f}",
                met=s["ratio"] <= TARGET["flat_ratio"],
            )
        )
    s = mixers.get("kv_attention")
    if s is None or s["ratio"] is None:
        t.append(
            dict(target="kv_attention: p50 grows with context", measured="not measured", met=None)
        )
    else:
        t.append(
            dict(
                target=f"kv_attention: p50 grows with context (ratio > {TARGET['flat_ratio']})",
                measured=f"{s['ratio_label']} = {s['ratio']:.3f}"
                + ("" if s["monotonic"] else ", not monotonic"),
                met=s["ratio"] > TARGET["flat_ratio"],
            )
        )
    worst = max(rows, key=lambda r: r["p99_over_p50"] or 0.0)
    n_bad = sum(1 for r in rows if (r["p99_over_p50"] or 0.0) > TARGET["tail"])
    t.append(
        dict(
            target=f"p99/p50 ≤ {TARGET['tail']} at every point",
            measured=f"worst {worst['p99_over_p50']:.2f} "
            f"({worst['mixer']} {context_label(worst['context'])}); "
            f"{n_bad} of {len(rows)} points above",
            met=n_bad == 0,
        )
    )
    for key, name, goal in (
        ("eager", "eager PyTorch", TARGET["eager"]),
        ("compiled", "torch.compile", TARGET["compiled"]),
        ("onnxruntime", "ONNX Runtime", TARGET["onnx"]),
    ):
        ratios = []
        for m, per_ctx in (torch_res or {}).get("results", {}).items():
            for c, r in per_ctx.items():
                if r.get(f"{key}_over_engine") is not None:
                    ratios.append((r[f"{key}_over_engine"], m, int(c)))
        if not ratios:
            why = "PyTorch part not run" if torch_res is None else None
            if torch_res is not None and key == "compiled":
                why = torch_res.get("compile_error") or (
                    None if torch_res.get("compile") else "--no-torch-compile"
                )
            if torch_res is not None and key == "onnxruntime":
                why = torch_res.get("onnx_error") or (
                    None if torch_res.get("onnx") else "--no-onnx"
                )
            t.append(
                dict(
                    target=f"engine ≥ {goal:g}× {name}",
                    measured=f"n/a ({why})" if why else "not measured",
                    met=None,
                )
            )
            continue
        r, m, c = min(ratios)
        each = ", ".join(
            f"{mm} {context_label(cc)} {rr:.2f}×"
            for rr, mm, cc in sorted(ratios, key=lambda x: x[1:])
        )
        t.append(
            dict(
                target=f"engine ≥ {goal:g}× {name}",
                measured=f"worst {r:.2f}× ({m} {context_label(c)}); {each}",
                met=r >= goal,
            )
        )
    pct = [r for r in rows if r["pct_of_peak"] is not None]
    if not pct:
        t.append(
            dict(
                target=f"≥ {TARGET['peak_pct']:g}% of GEMM peak", measured="not measured", met=None
            )
        )
    else:
        lo, hi = min(pct, key=lambda r: r["pct_of_peak"]), max(pct, key=lambda r: r["pct_of_peak"])
        t.append(
            dict(
                target=f"≥ {TARGET['peak_pct']:g}% of GEMM peak at every point",
                measured=f"{lo['pct_of_peak']:.1f}% ({lo['mixer']} {context_label(lo['context'])}) "
                f"to {hi['pct_of_peak']:.1f}% ({hi['mixer']} {context_label(hi['context'])})",
                met=lo["pct_of_peak"] >= TARGET["peak_pct"],
            )
        )
    return t


# ---- the PyTorch comparison -----------------------------------------------------------------


def run_torch(
    mixers: list,
    contexts: list,
    threads: int,
    steps: int,
    build: str,
    tol: float,
    use_compile: bool,
    progress: bool = True,
    use_onnx: bool = True,
) -> dict:
    """Eager and compiled PyTorch, and ONNX Runtime, against the engine at each context (see
    the module doc)."""
    import numpy as np
    import torch
    from robottt import _engine
    from robottt.export import save_policy
    from robottt.model import PolicyConfig, RoboTTTPolicy
    from tqdm import tqdm

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(threads)
    except RuntimeError:  # already set in this process
        pass
    contexts = sorted(set(int(c) for c in contexts))
    how = (
        "full steps"
        if build == "step"
        else "context-only steps: observe_context, one evaluation at τ = 0"
    )
    method = (
        f"the engine really runs the context ({how}), its state_tensors() are loaded into PyTorch "
        f"and checked by one step with the same noise, then {steps} steps are timed interleaved"
    )
    built = time.gmtime(os.path.getmtime(_engine.__file__))
    out = {
        "method": method,
        "build": build,
        "threads": threads,
        "torch_version": torch.__version__,
        "steps": steps,
        "contexts": contexts,
        "compile": use_compile,
        "compile_error": None,
        "onnx": use_onnx,
        "onnx_error": None,
        "load_before": os.getloadavg(),
        "results": {},
        "engine_module": f"{_engine.__file__}, built {time.strftime('%Y-%m-%d %H:%M UTC', built)}",
    }
    warmup = 3
    t_start = time.perf_counter()
    for mixer in mixers:
        torch.manual_seed(0)
        cfg = PolicyConfig.preset("small", mixer=mixer)
        eager = RoboTTTPolicy(cfg).eval()
        with torch.no_grad():  # open the gates so the temporal branch does real work
            for b in eager.head.blocks:
                if b.temporal is not None:
                    b.gate_alpha.fill_(0.5)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "model.safetensors"
            save_policy(eager, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
            eng = _engine.Policy.load(str(path))

        rng = np.random.default_rng(0)
        s = cfg.image_size
        pool = [
            {
                "images": rng.integers(0, 256, (cfg.n_cams, s, s, 3), dtype=np.uint8),
                "state": rng.normal(size=cfg.state_dim).astype(np.float32),
                "noise": rng.normal(size=(cfg.horizon, cfg.action_dim)).astype(np.float32),
                "instruction": "put the red part in the left socket",
            }
            for _ in range(64)
        ]

        def obs(t: int, context_only: bool = False, pool: list = pool) -> dict:
            o = dict(pool[t % len(pool)], is_first=t == 0)
            if context_only:
                del o["state"], o["noise"]
            return o

        impls = {"eager": eager}
        if use_compile and out["compile_error"] is None:
            try:
                compiled = copy.deepcopy(eager)
                compiled.vl = torch.compile(compiled.vl, dynamic=mixer == "kv_attention")
                compiled.head.cross_kv = torch.compile(compiled.head.cross_kv)
                compiled.head.evaluate = torch.compile(
                    compiled.head.evaluate, dynamic=mixer == "kv_attention"
                )
                t0 = time.perf_counter()
                with torch.inference_mode():
                    for t in range(3):  # compile outside the timed steps
                        compiled.step(obs(t))
                out.setdefault("compile_s", {})[mixer] = time.perf_counter() - t0
                impls["compiled"] = compiled
            except Exception as e:  # noqa: BLE001 - any compile failure is reported, not fatal
                out["compile_error"] = compile_failure(e)

        if use_onnx and mixer != "kv_attention":  # its growing cache has no fixed ONNX shape
            try:
                with tempfile.TemporaryDirectory() as d:  # the session holds the graph
                    impls["onnxruntime"] = onnx_stepper(eager, cfg, threads, Path(d))
                out.setdefault("onnx_settings", impls["onnxruntime"].settings)
            except ImportError as e:
                out["onnx_error"] = f"onnxruntime not installed ({e})"

        def step_or_drop(k: str, p, o: dict, impls: dict = impls):
            """A step of implementation k; a compiled policy that fails later is dropped,
            reported."""
            if k != "compiled":
                return p.step(o)
            try:
                return p.step(o)
            except Exception as exc:  # noqa: BLE001
                out["compile_error"] = compile_failure(exc)
                impls.pop("compiled", None)
                return None

        res = out["results"][mixer] = {}
        bar = tqdm(
            total=contexts[-1],
            desc=f"torch vs engine: {mixer} context",
            unit="step",
            disable=not progress,
            dynamic_ncols=True,
        )
        t = 0
        with torch.inference_mode():
            for c in contexts:
                while eng.context_len < c:
                    if build == "step":
                        eng.step(obs(t))
                    else:
                        eng.observe_context(obs(t, context_only=True))
                    t += 1
                    bar.update(1)
                snap = eng.state()
                flat = {k: torch.from_numpy(np.array(v)) for k, v in eng.state_tensors().items()}
                steps_t = torch.full((1,), c, dtype=torch.long)
                for k, p in impls.items():
                    if k == "onnxruntime":
                        p.load_state({**eng.state_tensors(), "steps": np.array(c, np.int64)})
                        continue
                    p.inference_state = dataclasses.replace(
                        p.initial_state(1).load_flat_dict(flat), steps=steps_t
                    )
                check = dict(pool[(t + 7) % len(pool)], is_first=False)
                a_eng = eng.step(check)
                scale = max(float(np.abs(a_eng).max()), 1e-12)
                err = {}
                for k, p in list(impls.items()):
                    a = step_or_drop(k, p, check)
                    if a is not None:
                        err[k] = float(np.abs(a.astype(np.float64) - a_eng).max()) / scale
                # The check is sharp: the eager policy stepped from W0 instead misses by far.
                saved = eager.inference_state
                eager.inference_state = dataclasses.replace(eager.initial_state(1), steps=steps_t)
                err_w0 = float(np.abs(eager.step(check).astype(np.float64) - a_eng).max()) / scale
                eager.inference_state = saved
                times = {k: [] for k in (*impls, "engine")}
                bar.set_postfix_str(f"timing at {context_label(c)}")
                for i in range(warmup + steps):
                    o = dict(pool[(t + 11 + i) % len(pool)], is_first=False)
                    for k, p in (*impls.items(), ("engine", eng)):
                        a0 = time.perf_counter()
                        done = step_or_drop(k, p, o) is not None
                        dt = time.perf_counter() - a0
                        if i >= warmup and done:
                            times[k].append(dt)
                bar.set_postfix_str(f"measured {context_label(c)}")
                eng.restore(snap)  # the context grows on from exactly c steps
                if eng.context_len != c:
                    raise RuntimeError(
                        f"engine context_len {eng.context_len} after restore, expected {c}"
                    )
                times = {k: v for k, v in times.items() if k in impls or k == "engine"}
                r = {f"{k}_p50_ms": percentile(v, 0.5) * 1e3 for k, v in times.items()}
                r.update({f"{k}_p90_ms": percentile(v, 0.9) * 1e3 for k, v in times.items()})
                r["check_rel_err"] = err
                r["check_ok"] = all(e <= tol for e in err.values())
                r["check_rel_err_from_w0"] = err_w0
                for k in impls:
                    r[f"{k}_over_engine"] = (
                        r[f"{k}_p50_ms"] / r["engine_p50_ms"] if r["check_ok"] else None
                    )
                for k in ("compiled", "onnxruntime"):
                    r.setdefault(f"{k}_p50_ms", None)
                    r.setdefault(f"{k}_over_engine", None)
                res[str(c)] = r
        bar.close()
    out["load_after"] = os.getloadavg()
    out["wall_s"] = time.perf_counter() - t_start
    return out


class _OrtImpl:
    """ONNX Runtime's step of a policy, shaped like the others in :func:`run_torch`."""

    def __init__(self, stepper, settings: str):
        self.stepper, self.settings = stepper, settings

    def step(self, obs: dict):
        return self.stepper.step(obs)

    def load_state(self, flat: dict) -> None:
        self.stepper.load_state(flat)


def onnx_stepper(eager, cfg, threads: int, tmp: Path) -> _OrtImpl:
    """The eager policy's step exported to ONNX (robottt.onnx_step) and run by ONNX Runtime
    with its best CPU settings and ``threads`` intra-op threads."""
    import onnxruntime  # noqa: F401 - ImportError here: the part is reported as not run
    from robottt.model import RoboTTTPolicy
    from robottt.onnx_step import OrtStepper, export_step, initial_state

    hand = RoboTTTPolicy(cfg, inner_grad="hand").eval()  # the export traces the hand gradients
    hand.load_state_dict(eager.state_dict())
    path = export_step(hand, tmp / "step.onnx")
    stepper = OrtStepper(path, initial_state(hand), threads=threads)
    settings = (
        f"onnxruntime {onnxruntime.__version__}, ORT_ENABLE_ALL, sequential, "
        f"intra_op_num_threads {threads}, IO binding with the state in ORT's buffers"
    )
    return _OrtImpl(stepper, settings)


def compile_failure(e: Exception) -> str:
    first = str(e).splitlines()[0][:200] if str(e) else ""
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def torch_flop_counts(pairs: list, instruction: str) -> dict:
    """{(mixer, context): FLOPs of one step} counted by torch's FlopCounterMode on the eager
    policy (matmul-type ops: 2·m·n·k each), a check of the bench's count from the config.

    Only kv_attention's count depends on the context (attention over the cache, linear in
    its length): it is counted at contexts 1 and 2 and extended linearly; the others are
    counted once after a few steps.
    """
    import numpy as np
    import torch
    from robottt.model import PolicyConfig, RoboTTTPolicy
    from torch.utils.flop_counter import FlopCounterMode

    out = {}
    for mixer in dict.fromkeys(m for m, _ in pairs):
        cfg = PolicyConfig.preset("small", mixer=mixer)
        policy = RoboTTTPolicy(cfg).eval()
        s = cfg.image_size
        o = {
            "images": np.random.default_rng(0).integers(
                0, 256, (cfg.n_cams, s, s, 3), dtype=np.uint8
            ),
            "state": np.zeros(cfg.state_dim, np.float32),
            "instruction": instruction,
            "is_first": True,
        }
        counts = {}
        with torch.inference_mode():
            for k in (1, 2):
                policy.reset()
                policy.step(o)
                for _ in range(k - 1):
                    policy.step(dict(o, is_first=False))
                with FlopCounterMode(display=False) as fc:
                    policy.step(dict(o, is_first=False))
                counts[k] = float(fc.get_total_flops())
        for m, c in pairs:
            if m == mixer:
                out[(m, c)] = counts[1] + (c - 1) * (counts[2] - counts[1])
    return out


# ---- outputs --------------------------------------------------------------------------------


def ratio_cell(x: Optional[float]) -> str:
    return "n/a" if x is None else f"{x:.2f}×"


def markdown(
    rows: list,
    mixers: dict,
    targets: list,
    machine: Optional[dict],
    torch_res: Optional[dict],
    notes: list,
    quick: bool,
) -> str:
    L = ["# Step latency against context length (`small` preset)", ""]
    if machine:
        L.append(
            f"Machine: {machine.get('cpu', '?')}; engine threads {machine.get('threads', '?')}; "
            f"measured f32 GEMM peak {machine.get('gemm_peak_gflops', float('nan')):.1f} GFLOP/s "
            f"({machine.get('gemm', '?')}, same run"
            + (
                f"; faer {machine['gemm_faer_gflops']:.1f}, "
                f"engine kernel {machine['gemm_engine_gflops']:.1f}"
                if "gemm_faer_gflops" in machine and "gemm_engine_gflops" in machine
                else ""
            )
            + (f"; ISA {machine['isa']}" if machine.get("isa") else "")
            + ")."
        )
    la = os.getloadavg()
    L.append(
        f"Load average when the report was written: {la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f} "
        f"({os.cpu_count()} CPUs){' — quick run (small contexts)' if quick else ''}."
    )
    warm = sorted({r.get("warmup") for r in rows if r.get("warmup")})
    how = {
        "observe_context": "context-only steps (observe_context: VL encoder + one evaluation)",
        "step": "full action steps",
    }
    L += [
        "",
        "The context was built by really running "
        + (" / ".join(how.get(w, w) for w in warm) if warm else "the steps")
        + " from is_first; every "
        "measured step is a full action step (VL encoder, cross k/v, K = 4 evaluations, commit).",
    ]
    L += [
        "",
        "p50, p99: nearest-rank percentiles of the steps measured after really running "
        "`context` steps. "
        "GFLOP/step: the bench's count from the config; GFLOP/s = that / p50"
        + (
            "; torch-counted: torch's FlopCounterMode on the eager step, a check."
            if any(r.get("torch_counted_flops") for r in rows)
            else "."
        ),
        "",
    ]
    has_crit = any(r["criterion_median_ms"] is not None for r in rows)
    has_count = any(r.get("torch_counted_flops") for r in rows)
    head = (
        [
            "mixer",
            "context",
            "steps",
            "p50 ms",
            "p99 ms",
            "p99/p50",
            "fast weights",
            "KV cache",
            "GFLOP/step",
            "GFLOP/s",
            "% peak",
        ]
        + (["torch-counted GFLOP/step"] if has_count else [])
        + (["criterion median ms"] if has_crit else [])
    )
    L += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["mixer"],
            context_label(r["context"]),
            str(r["n_steps"]),
            fmt(r["p50_ms"], ".3f"),
            fmt(r["p99_ms"], ".3f"),
            fmt(r["p99_over_p50"]),
            human_bytes(r["fast_weights_bytes"]),
            human_bytes(r["kv_cache_bytes"]),
            fmt(r["flops_per_step"] / 1e9 if r["flops_per_step"] else None, ".3f"),
            fmt(r["gflops"], ".1f"),
            fmt(r["pct_of_peak"], ".1f"),
        ]
        if has_count:
            c = r.get("torch_counted_flops")
            cells.append(fmt(c / 1e9 if c else None, ".3f"))
        if has_crit:
            cells.append(fmt(r["criterion_median_ms"], ".3f"))
        L.append("| " + " | ".join(cells) + " |")
    L += [
        "",
        "| mixer | context ratio (p50) | value | p50 monotonic in context |",
        "|---|---|---|---|",
    ]
    for m, s in mixers.items():
        label = s["ratio_label"] + (
            "" if s["ratio_is_8k_1k"] else " (largest/smallest measured; 8K/1K absent)"
        )
        L.append(
            f"| {m} | {label} | {fmt(s['ratio'], '.3f')} | {'yes' if s['monotonic'] else 'no'} |"
        )
    L += ["", "## PyTorch and the engine, same checkpoint, same threads", ""]
    if torch_res is None:
        L.append("Not run (`--no-torch`).")
    else:
        L.append(
            f"Method: {torch_res['method']}. torch {torch_res['torch_version']}, "
            f"{torch_res['threads']} thread(s); "
            f"load average {torch_res['load_before'][0]:.2f} before, "
            f"{torch_res['load_after'][0]:.2f} after ({torch_res['wall_s']:.0f} s). "
            "The engine is timed through its Python binding (`robottt._engine.Policy.step`, "
            f"{torch_res.get('engine_module', '?')}: "
            "rebuild it with `maturin develop --release` to time "
            "the same code as the cargo bench)."
        )
        if torch_res.get("onnx_error"):
            L.append(f"ONNX Runtime: n/a ({torch_res['onnx_error']}).")
        elif torch_res.get("onnx_settings"):
            L.append(f"ONNX Runtime: {torch_res['onnx_settings']}; not for kv_attention.")
        if not torch_res.get("compile"):
            L.append("torch.compile: not run (--no-torch-compile).")
        elif torch_res.get("compile_error"):
            L.append(f"torch.compile: n/a ({torch_res['compile_error']}).")
        elif torch_res.get("compile_s"):
            L.append(
                "torch.compile (inductor, vl / cross_kv / head.evaluate compiled; compile time "
                + ", ".join(f"{m} {v:.0f} s" for m, v in torch_res["compile_s"].items())
                + ", not timed)."
            )
        bench = {(r["mixer"], r["context"]): r["p50_ms"] for r in rows}
        L += [
            "",
            "| mixer | context | eager p50 ms | compile p50 ms | ONNX Runtime p50 ms | "
            "engine p50 ms | eager/engine | compile/engine | ORT/engine | "
            "engine p50 in cargo bench | check (max rel err) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m, per in torch_res["results"].items():
            for c, r in per.items():
                b = bench.get((m, int(c)))
                errs = ", ".join(f"{k} {v:.1e}" for k, v in r["check_rel_err"].items())
                errs += f"; from W0 instead: {r['check_rel_err_from_w0']:.1e}"
                L.append(
                    f"| {m} | {context_label(int(c))} | {fmt(r['eager_p50_ms'])} | "
                    f"{fmt(r['compiled_p50_ms'], none='n/a')} | "
                    f"{fmt(r.get('onnxruntime_p50_ms'), none='n/a')} | {fmt(r['engine_p50_ms'])} | "
                    f"{ratio_cell(r['eager_over_engine'])} | "
                    f"{ratio_cell(r['compiled_over_engine'])} | "
                    f"{ratio_cell(r.get('onnxruntime_over_engine'))} | "
                    f"{fmt(b, '.2f', 'not measured')} | "
                    f"{'ok' if r['check_ok'] else '**FAILED**'} ({errs}) |"
                )
    L += ["", "## Targets (issue 8)", "", "| target | measured | |", "|---|---|---|"]
    for t in targets:
        L.append(f"| {t['target']} | {t['measured']} | {met_word(t['met'])} |")
    if notes:
        L += ["", "Notes:"] + [f"- {n}" for n in notes]
    return "\n".join(L) + "\n"


def plot(
    rows: list, mixers: dict, torch_res: Optional[dict], machine: Optional[dict], path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for m in mixers:
        rs = sorted((r for r in rows if r["mixer"] == m), key=lambda r: r["context"])
        x = [r["context"] for r in rs]
        p50 = [r["p50_ms"] for r in rs]
        (line,) = ax.plot(x, p50, marker="o", label=f"{m} (p50; band to p99)")
        ax.fill_between(
            x, p50, [r["p99_ms"] for r in rs], color=line.get_color(), alpha=0.2, linewidth=0
        )
    if torch_res is not None:
        for m, per in torch_res["results"].items():
            cs = sorted(int(c) for c in per)
            for key, mark, name in (
                ("eager", "s", "PyTorch eager"),
                ("compiled", "^", "torch.compile"),
            ):
                ys = [per[str(c)].get(f"{key}_p50_ms") for c in cs]
                if all(y is not None for y in ys):
                    ax.plot(
                        cs, ys, linestyle="--", marker=mark, color="gray", label=f"{name} {m} (p50)"
                    )
    ax.set_xscale("log", base=2)
    xs = sorted({r["context"] for r in rows})
    ax.set_xticks(xs, [context_label(c) for c in xs])
    ys = [r["p50_ms"] for r in rows]
    if min(ys) > 0 and max(r["p99_ms"] for r in rows) / min(ys) > 10:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)  # flatness reads true against zero
    ax.set_xlabel("context (steps run before the measured steps)")
    ax.set_ylabel("step latency (ms)")
    who = f", {machine.get('threads', '?')} thread(s)" if machine else ""
    ax.set_title(f"small policy step latency vs context{who}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_flop_check(rows: list, notes: list) -> None:
    """rows[i]["torch_counted_flops"]: torch's count of the same step (see torch_flop_counts)."""
    instr = {r.get("instruction") for r in rows}
    instruction = instr.pop() if len(instr) == 1 and None not in instr else BENCH_INSTRUCTION
    if None in {r.get("instruction") for r in rows}:
        notes.append(
            f"FLOP check: the bench files name no instruction; counted with {BENCH_INSTRUCTION!r} "
            "(that of benches/policy_step.rs)"
        )
    counts = torch_flop_counts([(r["mixer"], r["context"]) for r in rows], instruction)
    off = []
    for r in rows:
        r["torch_counted_flops"] = counts.get((r["mixer"], r["context"]))
        if r["flops_per_step"] and r["torch_counted_flops"]:
            q = r["flops_per_step"] / r["torch_counted_flops"]
            if abs(q - 1) > 0.10:
                off.append(f"{r['mixer']} {context_label(r['context'])} {q:.2f}")
    if off:
        notes.append("bench FLOPs / torch-counted FLOPs off by more than 10%: " + ", ".join(off))


def main(argv: Optional[list] = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="the bench's smoke run (contexts 32..256)")
    ap.add_argument("--no-run", action="store_true", help="read the bench's files, do not run it")
    ap.add_argument(
        "--results-dir", type=Path, default=None, help="default <target>/latency_vs_context"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "benches" / "out")
    ap.add_argument(
        "--torch",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the PyTorch comparison (default on)",
    )
    ap.add_argument(
        "--torch-contexts",
        type=int,
        nargs="+",
        default=None,
        help="default 1024 8192 (quick: 32 256)",
    )
    ap.add_argument("--torch-mixers", nargs="+", default=["ttt_mlp"], choices=MIXERS)
    ap.add_argument(
        "--torch-steps", type=int, default=30, help="timed steps per implementation and context"
    )
    ap.add_argument(
        "--torch-build",
        choices=("context", "step"),
        default="context",
        help="how the engine builds the context: context-only steps (one evaluation, the "
        "default) or full steps (about twice as long)",
    )
    ap.add_argument("--torch-compile", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument(
        "--onnx",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="time ONNX Runtime too, in the same interleaved rounds (default on)",
    )
    ap.add_argument(
        "--torch-tol", type=float, default=1e-4, help="state-transfer check, max rel err"
    )
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    results_dir = args.results_dir or default_results_dir()
    since = None
    if not args.no_run:
        since = time.time() - 1.0
        run_bench(args.quick)
    points, machine, notes = load_points(results_dir, args.quick, since)
    criterion_dir = results_dir.parent / "criterion" / "latency_vs_context"
    rows, mixers = summarize(points, machine, criterion_dir if criterion_dir.is_dir() else None)

    torch_res = None
    if args.torch:
        threads = int((machine or {}).get("threads") or 1)
        ctxs = args.torch_contexts or ([32, 256] if args.quick else [1024, 8192])
        torch_res = run_torch(
            args.torch_mixers,
            ctxs,
            threads,
            args.torch_steps,
            args.torch_build,
            args.torch_tol,
            args.torch_compile,
            progress=not args.no_progress,
            use_onnx=args.onnx,
        )
        if not all(r["check_ok"] for per in torch_res["results"].values() for r in per.values()):
            notes.append("the state-transfer check failed at some point: its ratios are left out")
        add_flop_check(rows, notes)

    few = [
        f"{r['mixer']} {context_label(r['context'])} ({r['n_steps']})"
        for r in rows
        if r["n_steps"] < 100
    ]
    if few:
        notes.append("fewer than 100 measured steps, so p99 is the slowest step: " + ", ".join(few))
    targets = evaluate_targets(rows, mixers, torch_res)
    args.out.mkdir(parents=True, exist_ok=True)
    md = markdown(rows, mixers, targets, machine, torch_res, notes, args.quick)
    (args.out / "latency_vs_context.md").write_text(md)
    try:
        plot(rows, mixers, torch_res, machine, args.out / "latency_vs_context.png")
    except ImportError as e:
        notes.append(f"no plot: {e}")
        print(f"report.py: no plot ({e})", file=sys.stderr)
    summary = {
        "generated_unix": time.time(),
        "host": platform.node(),
        "results_dir": str(results_dir),
        "machine": machine,
        "points": rows,
        "mixers": mixers,
        "targets": targets,
        "torch": torch_res,
        "notes": notes,
    }
    (args.out / "latency_vs_context.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(md)
    print(f"wrote {args.out / 'latency_vs_context.md'}, .png, .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
