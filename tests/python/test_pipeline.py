"""The demo pipeline, fast: record → train (both mixers, in parallel) → export → evaluate → report,
with a narrowed tiny config, a few episodes and a few steps; then a second run reuses it all."""

import json
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from robottt.demo import MIXERS, DemoConfig, _key, data_spec, run, train_args  # noqa: E402


def fast_config(out) -> DemoConfig:
    return DemoConfig(
        out=str(out),
        task_kwargs={"n_targets": 4, "cue_steps": 3, "delay_steps": 3, "act_steps": 6, "layout_seed": 3},
        train_episodes=3,
        config_overrides={"d_model": 32, "n_heads": 2, "vl_layers": 1, "dit_blocks": 1, "n_registers": 1,
                          "horizon": 4},
        context=12, segment=6, steps=3, batch_size=2, warmup=1,
        eval_episodes=2, execute=2, workers=1, progress=False,
    )


def test_demo_pipeline_end_to_end_and_cached(tmp_path, capsys):
    cfg = fast_config(tmp_path / "demo_out")
    res = run(cfg)
    out = tmp_path / "demo_out"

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
        assert roll["checkpoint"] == p["checkpoint"] and p["checkpoint"].endswith("model.safetensors")
        steps = [json.loads(line)["step"] for line in (out / f"metrics_{m}.jsonl").read_text().splitlines()]
        assert steps == [1, 2, 3]
    assert saved["latency_ms"]["p50"] > 0 and saved["latency_ms"]["p99"] >= saved["latency_ms"]["p50"]
    assert isinstance(saved["via_daemon"], bool) and saved["train_minutes"] > 0
    assert saved == {k: v for k, v in res.items()}
    for name in ("training_curves.png", "success.png", "sample_ttt_mlp.gif"):
        assert (out / name).stat().st_size > 0, name

    # Both checkpoints differ (two mixers), and the second run reuses data, checkpoints, evaluations.
    ckpts = [saved["policies"][m]["checkpoint"] for m in MIXERS]
    assert ckpts[0] != ckpts[1]
    mtimes = [os.stat(c).st_mtime_ns for c in ckpts]
    capsys.readouterr()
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
