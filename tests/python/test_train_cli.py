"""The training entry point: CLI outputs, checkpoint/resume, torchrun data parallelism,
export CLI."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from robottt.export import load_safetensors
from robottt.train.checkpoint import load_checkpoint
from robottt.train.cue_memory import CPU_OVERRIDES
from robottt.train.loop import TrainConfig, train
from robottt.train.metrics import COLUMNS, read_jsonl
from safetensors.torch import load_file

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[2]
SETS = [arg for k, v in CPU_OVERRIDES.items() for arg in ("--set", f"{k}={json.dumps(v)}")]
ARGS = [
    "--synthetic",
    "cue-memory",
    "--synthetic-episodes",
    "16",
    "--config",
    "tiny",
    "--mixer",
    "ttt_mlp",
    "--context",
    "8",
    "--segment",
    "4",
    "--steps",
    "3",
    "--batch-size",
    "4",
    "--warmup",
    "1",
    "--lr",
    "1e-3",
    "--threads",
    "1",
    "--no-progress",
    *SETS,
]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "python") + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("WORLD_SIZE", None)
    return env


def _run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=600, **kw)
    return r


@pytest.fixture(scope="module")
def single_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("single")
    r = _run([sys.executable, "-m", "robottt.train", *ARGS, "--out", str(out)])
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_cli_writes_every_output(single_run, tmp_path):
    out = single_run
    for name in (
        "ckpt.pt",
        "metrics.jsonl",
        "metrics.csv",
        "loss.png",
        "model.safetensors",
        "summary.json",
    ):
        assert (out / name).is_file(), name
    records = read_jsonl(out / "metrics.jsonl")
    assert [r["step"] for r in records] == [1, 2, 3]
    assert all(set(COLUMNS) <= set(r) for r in records)
    assert all(r["loss"] > 0 and r["steps_per_s"] > 0 for r in records)
    assert records[0]["lr"] == pytest.approx(1e-3)  # warmup 1: the first step is at the peak
    assert (out / "metrics.csv").read_text().splitlines()[0] == ",".join(COLUMNS)
    assert (out / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ckpt = load_checkpoint(out / "ckpt.pt")  # weights_only=True inside
    assert (
        ckpt["step"] == 3
        and ckpt["config"]["mixer"] == "ttt_mlp"
        and ckpt["config"]["d_model"] == 32
    )
    assert set(ckpt["normalization"]) == {"state", "action"}
    assert ckpt["optimizer"]["state"], "optimizer moments are saved"
    policy = load_safetensors(out / "model.safetensors")
    for k, v in ckpt["model"].items():
        torch.testing.assert_close(policy.state_dict()[k], v, rtol=0, atol=0)
    # the export CLI writes the same file from the checkpoint
    r = _run(
        [
            sys.executable,
            "-m",
            "robottt.export",
            str(out / "ckpt.pt"),
            str(tmp_path / "again.safetensors"),
        ]
    )
    assert r.returncode == 0, r.stderr
    a, b = load_file(str(out / "model.safetensors")), load_file(str(tmp_path / "again.safetensors"))
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_cli_errors_are_clear(tmp_path):
    r = _run(
        [
            sys.executable,
            "-m",
            "robottt.train",
            "--data",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = _run(
        [
            sys.executable,
            "-m",
            "robottt.train",
            *ARGS,
            "--segment",
            "0",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert r.returncode == 2 and "segment must be >= 1" in r.stderr
    r = _run(
        [
            sys.executable,
            "-m",
            "robottt.export",
            str(tmp_path / "missing.pt"),
            str(tmp_path / "x.safetensors"),
        ]
    )
    assert r.returncode == 2 and "does not exist" in r.stderr


def _cfg(out, **kw):
    base = dict(
        out=str(out),
        synthetic="cue-memory",
        synthetic_episodes=16,
        config="tiny",
        mixer="ttt_mlp",
        config_overrides=dict(CPU_OVERRIDES),
        context=8,
        segment=4,
        steps=4,
        batch_size=4,
        warmup=1,
        lr=1e-3,
        threads=1,
        ckpt_every=0,
        progress=False,
        export=False,
        device="cpu",
    )
    base.update(kw)
    return TrainConfig(**base)


def test_resume_continues_identically(tmp_path):
    train(_cfg(tmp_path / "full"))
    first = train(_cfg(tmp_path / "cut", stop_after=2))
    assert first["step"] == 2
    ck = load_checkpoint(tmp_path / "cut" / "ckpt.pt")
    assert ck["step"] == 2 and 0 < ck["elapsed_s"] <= first["seconds"]
    with pytest.raises(ValueError, match="segment: checkpoint 4, now 2"):
        train(_cfg(tmp_path / "cut", resume=True, segment=2))
    second = train(_cfg(tmp_path / "cut", resume=True))
    assert second["step"] == 4
    full = load_checkpoint(tmp_path / "full" / "ckpt.pt")
    cut = load_checkpoint(tmp_path / "cut" / "ckpt.pt")
    for k, v in full["model"].items():
        assert torch.equal(cut["model"][k], v), k
    la = [r["loss"] for r in read_jsonl(tmp_path / "full" / "metrics.jsonl")]
    lb = [r["loss"] for r in read_jsonl(tmp_path / "cut" / "metrics.jsonl")]
    assert len(la) == 4 and la == lb
    # the training time counts on across the resume
    elapsed = [r["elapsed_s"] for r in read_jsonl(tmp_path / "cut" / "metrics.jsonl")]
    assert elapsed == sorted(elapsed) and elapsed[2] > ck["elapsed_s"]
    assert second["seconds"] >= elapsed[-1]


@pytest.mark.slow
def test_torchrun_two_gloo_ranks_match_one_process(single_run, tmp_path):
    out = tmp_path / "ddp"
    r = _run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            "-m",
            "robottt.train",
            *ARGS,
            "--out",
            str(out),
        ]
    )
    assert r.returncode == 0, r.stderr[-3000:]
    one = read_jsonl(single_run / "metrics.jsonl")
    two = read_jsonl(out / "metrics.jsonl")
    assert [x["n_supervised"] for x in one] == [x["n_supervised"] for x in two]
    for a, b in zip(one, two):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5)
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-4)
    wa, wb = (
        load_file(str(single_run / "model.safetensors")),
        load_file(str(out / "model.safetensors")),
    )
    for k in wa:
        torch.testing.assert_close(wb[k], wa[k], rtol=1e-4, atol=1e-5)


def test_init_starts_from_a_checkpoints_weights_with_a_fresh_optimizer(tmp_path):
    """``init``: a fresh run whose weights, config and normalization are another run's
    (fine-tuning, the studies' delay curriculum); a checkpoint of another mixer is refused."""
    train(_cfg(tmp_path / "base", export=True))
    base = load_checkpoint(tmp_path / "base" / "ckpt.pt")
    tuned = train(_cfg(tmp_path / "tuned", init=str(tmp_path / "base" / "ckpt.pt"), stop_after=1))
    assert tuned["step"] == 1
    after = load_checkpoint(tmp_path / "tuned" / "ckpt.pt")
    assert after["normalization"] == base["normalization"]
    # One AdamW step from the base weights: close to them, not equal, and a fresh step count.
    moved = [k for k, v in base["model"].items() if not torch.equal(after["model"][k], v)]
    assert moved
    fresh = load_checkpoint(tmp_path / "base" / "ckpt.pt")["optimizer"]["state"]
    assert all(int(s["step"]) == 1 for s in after["optimizer"]["state"].values())
    assert any(int(s["step"]) > 1 for s in fresh.values())
    # The exported model.safetensors seeds the same run exactly (the studies' store keeps it only).
    exported = train(
        _cfg(tmp_path / "tuned-st", init=str(tmp_path / "base" / "model.safetensors"), stop_after=1)
    )
    assert exported["final_loss"] == tuned["final_loss"]
    again = load_checkpoint(tmp_path / "tuned-st" / "ckpt.pt")
    # the export holds the statistics as the policy does, in float32: the same after the cast
    for part in ("state", "action"):
        for stat in ("mean", "std"):
            a32, b32 = (
                np.asarray(c["normalization"][part][stat], np.float32) for c in (again, after)
            )
            assert np.array_equal(a32, b32), (part, stat)
    assert again["config"] == after["config"]
    for k, v in after["model"].items():
        assert torch.equal(again["model"][k], v), k
    with pytest.raises(ValueError, match="is a 'ttt_mlp' policy, this run trains 'none'"):
        train(_cfg(tmp_path / "other", init=str(tmp_path / "base" / "ckpt.pt"), mixer="none"))
    with pytest.raises(ValueError, match="does not exist"):
        train(_cfg(tmp_path / "missing", init=str(tmp_path / "nope.pt")))


def test_resume_of_a_checkpoint_older_than_an_argument_takes_its_default(tmp_path):
    """A checkpoint whose train_args lack a recipe argument (written before it existed)
    resumes when the run asks for that argument's default, and is refused otherwise."""
    train(_cfg(tmp_path / "old", stop_after=1))
    path = tmp_path / "old" / "ckpt.pt"
    ckpt = torch.load(path, weights_only=True)
    del ckpt["train_args"]["samples"]
    torch.save(ckpt, path)
    assert train(_cfg(tmp_path / "old", resume=True))["step"] == 4
    with pytest.raises(ValueError, match="samples: checkpoint 'as_recorded', now 'bc_all'"):
        train(_cfg(tmp_path / "old", resume=True, samples="bc_all", steps=8))
