"""The demo pipeline, fast: record → train (both mixers, in parallel) → export → evaluate (the
TTT policy through a robottt-serve the demo starts and stops, the baseline in process) →
report, with a narrowed tiny config, a few episodes and a few steps; then a second run
reuses it all, and a run whose daemon cannot start falls back to evaluating in process."""

import json
import os
import shutil
import uuid
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
torch = pytest.importorskip("torch")
torch.set_num_threads(1)

# robottt is imported only after MUJOCO_GL is set (MuJoCo reads it on import) and torch
# was found (the whole module is skipped without it), hence the noqa: E402 below.
from robottt.demo import MIXERS, DemoConfig, _key, data_spec, run, train_args  # noqa: E402
from robottt.rollout.serve import (  # noqa: E402
    DaemonUnavailable,
    ServeProcess,
    build_in_background,
    repo_root,
    serve_binary,
)


@pytest.fixture(scope="module")
def serve_exe():
    """The daemon the demo will use (built with cargo, release, if needed), or None where this
    machine cannot have one (no cargo, not a checkout): then the demo's fallback is tested."""
    try:
        return serve_binary(quiet=True)
    except DaemonUnavailable as e:
        if shutil.which("cargo") is None and "ROBOTTT_SERVE" not in os.environ:
            pytest.skip(f"no robottt-serve on this machine: {e}")
        raise  # cargo (or ROBOTTT_SERVE) is here: the daemon path must work


def fast_config(out) -> DemoConfig:
    return DemoConfig(
        out=str(out),
        task_kwargs={
            "n_targets": 4,
            "cue_steps": 3,
            "delay_steps": 3,
            "act_steps": 6,
            "pad_slots": [3, 0, 11, 8],
            "cue_halo": 0.15,
        },
        train_episodes=3,
        config_overrides={
            "d_model": 32,
            "n_heads": 2,
            "vl_layers": 1,
            "dit_blocks": 1,
            "n_registers": 1,
            "horizon": 4,
            "state_advance": "first",
        },
        context=12,
        segment=6,
        steps=3,
        batch_size=2,
        warmup=1,
        eval_episodes=2,
        execute=2,
        workers=1,
        progress=False,
    )


def test_background_build_is_the_build_serve_binary_runs(serve_exe, tmp_path, monkeypatch):
    """The demo's nice-19 build while the trainers run: the same cargo build as serve_binary
    (a no-op here, where the fixture built it), and nothing to do where $ROBOTTT_SERVE is set."""
    monkeypatch.setenv("ROBOTTT_SERVE", str(serve_exe))
    assert build_in_background(tmp_path / "build.log") is None
    monkeypatch.delenv("ROBOTTT_SERVE")
    if repo_root() is None or shutil.which("cargo") is None:
        assert build_in_background(tmp_path / "build.log") is None
        return
    proc = build_in_background(tmp_path / "build.log")
    assert proc is not None and proc.wait(timeout=900) == 0, (tmp_path / "build.log").read_text()[
        -2000:
    ]
    assert os.getpriority(os.PRIO_PROCESS, os.getpid()) == 0  # only the child was niced
    assert serve_binary(quiet=True).is_file()


def test_serve_process_reports_a_failed_start(serve_exe, tmp_path):
    bad = tmp_path / "not-a-checkpoint.safetensors"
    bad.write_bytes(b"nonsense")
    with pytest.raises(DaemonUnavailable, match="exited with status 1 before it was ready"):
        ServeProcess(serve_exe, bad, f"pytest-pipeline-{uuid.uuid4().hex[:8]}")


def test_demo_pipeline_end_to_end_and_cached(serve_exe, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ROBOTTT_SERVE", str(serve_exe))  # what the fixture found (or built)
    cfg = fast_config(tmp_path / "demo_out")
    res = run(cfg)
    out = tmp_path / "demo_out"
    log = capsys.readouterr().out
    assert "robottt-serve stopped (exit status 0)" in log, log

    # results.json: the documented schema, consistent with the per-policy rollouts.
    saved = json.loads((out / "results.json").read_text())
    assert saved["task"] == "reach-cued" and set(saved["policies"]) == set(MIXERS)
    for m in MIXERS:
        p = saved["policies"][m]
        assert p["episodes"] == 2 and 0.0 <= p["success_rate"] <= 1.0 and p["stages_mean"] >= 0.0
        roll = json.loads((out / f"rollout_{m}.json").read_text())
        assert roll["mixer"] == m and roll["success_rate"] == p["success_rate"]
        assert [e["seed"] for e in roll["per_episode"]] == [cfg.eval_seed, cfg.eval_seed + 1]
        # Training handed its export to evaluation: the evaluated file is the run's checkpoint.
        assert roll["checkpoint"] == p["checkpoint"] and p["checkpoint"].endswith(
            "model.safetensors"
        )
        steps = [
            json.loads(line)["step"]
            for line in (out / f"metrics_{m}.jsonl").read_text().splitlines()
        ]
        assert steps == [1, 2, 3]
    assert (
        saved["latency_ms"]["p50"] > 0 and saved["latency_ms"]["p99"] >= saved["latency_ms"]["p50"]
    )
    assert saved["train_minutes"] > 0

    # The TTT policy went through the daemon the demo started, and the daemon was stopped
    # cleanly; it answered every step with a policy chunk and logged every episode to MCAP.
    assert saved["via_daemon"] is True
    ttt = json.loads((out / "rollout_ttt_mlp.json").read_text())
    assert ttt["engine"] == "daemon" and ttt["via_daemon"] is True
    assert json.loads((out / "rollout_none.json").read_text())["via_daemon"] is False
    assert saved["daemon"]["exit_codes"] == [0] and saved["daemon"]["binary"] == str(serve_exe)
    lengths = [e["length"] for e in ttt["per_episode"]]
    (stats,) = saved["daemon_stats"].values()
    # With observe_until_go the wait (cue and delay) is watched as context-only steps;
    # the demo's default acts through it (the interlock holds the arms), so every step is
    # a policy chunk.
    watched = cfg.task_kwargs.get("observe_until_go", False)
    wait = cfg.task_kwargs["cue_steps"] + cfg.task_kwargs["delay_steps"] if watched else 0
    assert stats["ctx"] == wait * cfg.eval_episodes and stats["ok"] == sum(lengths) - stats["ctx"]
    assert stats["holds"] == 0
    logs = sorted((Path(saved["daemon"]["log_dir"]) / "daemon0").glob("*.mcap"))
    assert len(logs) == cfg.eval_episodes, logs
    from robottt.episode_log import read_episode

    assert sorted(len(read_episode(str(p))) for p in logs) == sorted(lengths)
    assert saved == {k: v for k, v in res.items()}
    for name in ("training_curves.png", "success.png", "sample_ttt_mlp.gif"):
        assert (out / name).stat().st_size > 0, name

    # Both checkpoints differ (two mixers), and the second run reuses data, checkpoints,
    # evaluations.
    ckpts = [saved["policies"][m]["checkpoint"] for m in MIXERS]
    assert ckpts[0] != ckpts[1]
    mtimes = [os.stat(c).st_mtime_ns for c in ckpts]
    again = run(cfg)
    log = capsys.readouterr().out
    for m in MIXERS:
        assert f"reusing {m} checkpoint" in log and f"reusing {m} evaluation" in log
    assert [os.stat(c).st_mtime_ns for c in ckpts] == mtimes
    assert again["policies"] == saved["policies"]

    # A changed recipe or data set is a different cache entry (content key), not a stale reuse.
    changed = fast_config(tmp_path / "demo_out")
    changed.steps = 2
    assert _key(train_args(changed, "ttt_mlp")) != _key(train_args(cfg, "ttt_mlp"))
    changed = fast_config(tmp_path / "demo_out")
    changed.train_episodes = 4
    assert _key(data_spec(changed)) != _key(data_spec(cfg))

    # A daemon that cannot be had (here: a binary that does not exist) is said, and the TTT
    # policy is evaluated in process instead; the run still completes.
    monkeypatch.setenv("ROBOTTT_SERVE", str(tmp_path / "no-such-robottt-serve"))
    other = fast_config(tmp_path / "demo_out")
    other.eval_seed = cfg.eval_seed + 10
    fallback = run(other)
    log = capsys.readouterr().out
    assert "robottt-serve unavailable" in log and "evaluating ttt_mlp in process instead" in log
    assert fallback["via_daemon"] is False and fallback["policies"]["ttt_mlp"]["episodes"] == 2
