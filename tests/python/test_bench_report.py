"""benches/report.py: the table it computes from the bench's per-step JSON files.

The files are written here, in the format benches/latency_vs_context.rs writes, with
step times chosen so every number of the table is known: 98 steps at the base time, one
at 1.2× and one at 2×, so the nearest-rank p50 is the base, the p99 is 1.2 × base and
p99/p50 is 1.2 exactly.
"""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("bench_report", ROOT / "benches" / "report.py")
report = importlib.util.module_from_spec(spec)
spec.loader.exec_module(report)

PEAK = 100.0  # GFLOP/s
FLOPS = 4e8  # per step: 40 GFLOP/s (40% of peak) at a 10 ms p50
BASE_MS = {  # (mixer, context) -> p50 in ms
    ("ttt_mlp", 1024): 10.0,
    ("ttt_mlp", 2048): 10.1,
    ("ttt_mlp", 4096): 10.1,
    ("ttt_mlp", 8192): 10.2,
    ("gdn", 1024): 8.0,
    ("gdn", 8192): 8.8,
    ("kv_attention", 1024): 10.0,
    ("kv_attention", 2048): 20.0,  # the bench may stop kv_attention early
}


def step_ns(base_ms: float) -> list:
    b = int(base_ms * 1e6)
    return [b] * 98 + [int(b * 1.2), 2 * b]


def write_point(
    d: Path, mixer: str, context: int, base_ms: float, quick: bool = False, kv: int = 0
) -> None:
    fw = 0 if mixer == "kv_attention" else 4 * 4 * 2 * 64 * 256 * 4
    (d / f"{mixer}_{context}.json").write_text(
        json.dumps(
            {
                "mixer": mixer,
                "preset": "small",
                "context": context,
                "context_start": context,
                "context_end": context + 100,
                "threads": 1,
                "quick": quick,
                "step_ns": step_ns(base_ms),
                "state_bytes": {"fast_weights": fw, "kv_cache": kv, "total": fw + kv},
                "flops_per_step": FLOPS,
            }
        )
    )


def write_machine(d: Path) -> None:
    (d / "machine.json").write_text(
        json.dumps(
            {
                "gemm_peak_gflops": PEAK,
                "gemm": "512x512x512 f32, 1 thread",
                "cpu": "Test CPU",
                "threads": 1,
            }
        )
    )


def test_percentile_is_nearest_rank():
    xs = list(range(1, 101))
    assert report.percentile(xs, 0.5) == 50
    assert report.percentile(xs, 0.99) == 99
    assert report.percentile([3.0], 0.99) == 3.0
    assert report.percentile([5, 1, 3], 0.5) == 3
    assert report.human_bytes(1536) == "1.5 KiB"
    assert report.human_bytes(0) == "0 B"
    assert report.context_label(8192) == "8K" and report.context_label(256) == "256"


def test_report_table_from_bench_files(tmp_path):
    res, out = tmp_path / "latency_vs_context", tmp_path / "out"
    res.mkdir()
    for (m, c), ms in BASE_MS.items():
        write_point(res, m, c, ms, kv=c * 21 * 256 * 2 * 4 * 4 if m == "kv_attention" else 0)
    write_machine(res)
    assert (
        report.main(
            [
                "--no-run",
                "--no-torch",
                "--no-progress",
                "--results-dir",
                str(res),
                "--out",
                str(out),
            ]
        )
        == 0
    )

    summary = json.loads((out / "latency_vs_context.json").read_text())
    rows = {(r["mixer"], r["context"]): r for r in summary["points"]}
    assert set(rows) == set(BASE_MS)
    for key, ms in BASE_MS.items():
        r = rows[key]
        assert r["n_steps"] == 100
        assert r["p50_ms"] == pytest.approx(ms)
        assert r["p99_ms"] == pytest.approx(1.2 * ms)
        assert r["p99_over_p50"] == pytest.approx(1.2, rel=1e-6)
        assert r["max_ms"] == pytest.approx(2 * ms)
        assert r["gflops"] == pytest.approx(FLOPS / (ms * 1e-3) / 1e9)
        assert r["pct_of_peak"] == pytest.approx(100 * FLOPS / (ms * 1e-3) / 1e9 / PEAK)
    assert rows[("ttt_mlp", 1024)]["pct_of_peak"] == pytest.approx(40.0)
    assert rows[("kv_attention", 2048)]["kv_cache_bytes"] == 2048 * 21 * 256 * 2 * 4 * 4

    mixers = summary["mixers"]
    assert mixers["ttt_mlp"]["ratio"] == pytest.approx(1.02)
    assert mixers["ttt_mlp"]["ratio_label"] == "8K/1K" and mixers["ttt_mlp"]["ratio_is_8k_1k"]
    assert mixers["gdn"]["ratio"] == pytest.approx(1.1)
    assert mixers["kv_attention"]["ratio"] == pytest.approx(2.0)
    assert (
        mixers["kv_attention"]["ratio_label"] == "2K/1K"
        and not mixers["kv_attention"]["ratio_is_8k_1k"]
    )

    met = {t["target"]: t["met"] for t in summary["targets"]}
    assert met["ttt_mlp: 8K/1K p50 ≤ 1.03"] is True
    assert met["gdn: 8K/1K p50 ≤ 1.03"] is False
    assert met["ttt_linear: 8K/1K p50 ≤ 1.03"] is None  # not in the files
    assert [v for k, v in met.items() if k.startswith("kv_attention")] == [True]
    assert met["p99/p50 ≤ 1.5 at every point"] is True
    assert met["engine ≥ 5× eager PyTorch"] is None and met["engine ≥ 2× torch.compile"] is None
    # 4e8 FLOPs at p50 > 10 ms is below 40 GFLOP/s: the 40% target is missed.
    assert met["≥ 40% of GEMM peak at every point"] is False

    md = (out / "latency_vs_context.md").read_text()
    assert (
        "| ttt_mlp | 8K | 100 | 10.200 | 12.240 | 1.20 | 2.0 MiB | 0 B | 0.400 | 39.2 | 39.2 |"
        in md
    )
    assert "| gdn | 8K/1K | 1.100 | yes |" in md
    assert "2K/1K (largest/smallest measured; 8K/1K absent)" in md
    assert "**missed**" in md and "Not run (`--no-torch`)" in md
    pytest.importorskip("matplotlib")
    assert (out / "latency_vs_context.png").stat().st_size > 1000


def test_quick_files_and_a_missing_machine_file(tmp_path):
    res, out = tmp_path / "res", tmp_path / "out"
    res.mkdir()
    for c in (32, 64, 128, 256):
        write_point(res, "ttt_linear", c, 5.0 + c / 1000, quick=True)
    write_point(res, "ttt_linear", 1024, 99.0, quick=False)  # a full-run file is not mixed in
    assert (
        report.main(
            [
                "--quick",
                "--no-run",
                "--no-torch",
                "--no-progress",
                "--results-dir",
                str(res),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    summary = json.loads((out / "latency_vs_context.json").read_text())
    assert [r["context"] for r in summary["points"]] == [32, 64, 128, 256]
    s = summary["mixers"]["ttt_linear"]
    assert s["ratio_label"] == "256/32" and s["ratio"] == pytest.approx(5.256 / 5.032)
    assert all(r["pct_of_peak"] is None for r in summary["points"])
    assert any("machine.json missing" in n for n in summary["notes"])


def test_torch_part_transfers_the_engine_state():
    """The PyTorch comparison at tiny contexts: the engine's state after 2 and 5 real steps,
    loaded into the PyTorch policy, gives the engine's action (and W0 would not)."""
    pytest.importorskip("torch")
    pytest.importorskip("robottt._engine")
    res = report.run_torch(
        ["ttt_mlp"],
        [2, 5],
        threads=1,
        steps=2,
        build="context",
        tol=1e-4,
        use_compile=False,
        progress=False,
    )
    assert res["contexts"] == [2, 5] and res["compile_error"] is None
    for c in ("2", "5"):
        r = res["results"]["ttt_mlp"][c]
        assert r["check_ok"], r["check_rel_err"]
        assert r["check_rel_err"]["eager"] <= 1e-4
        assert r["check_rel_err_from_w0"] > 1e-2
        assert r["eager_p50_ms"] > 0 and r["engine_p50_ms"] > 0
        assert r["eager_over_engine"] == pytest.approx(r["eager_p50_ms"] / r["engine_p50_ms"])
        assert r["compiled_p50_ms"] is None
        if res["onnx_error"] is None:  # ONNX Runtime from the same state, same action
            assert r["check_rel_err"]["onnxruntime"] <= 1e-4
            assert r["onnxruntime_p50_ms"] > 0
