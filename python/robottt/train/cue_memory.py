"""The cue-memory learning check: train on the synthetic task, evaluate on held-out episodes.

    python -m robottt.train.cue_memory --mixer ttt_mlp --steps 150 --out runs/cue-ttt_mlp

Trains with the ordinary recipe (robottt.train.loop) on ``--synthetic cue-memory``, reloads
the exported ``model.safetensors`` (so the check also covers the export), then runs the
policy step by step (``reset``, ``step``) through held-out episodes with balanced cues and
counts how often the action sampled at the final step is nearest to the episode's cue
target. A policy with memory reaches ~100%; ``mixer none`` cannot beat chance (25%).

The default size is the ``tiny`` preset narrowed (:data:`CPU_OVERRIDES`) so that a run
fits a few minutes of a shared 2-core CPU; ``--full-tiny`` uses the preset unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from robottt.data.synthetic import N_CUES, classify_cue, cue_memory_episode

#: Narrower ``tiny`` for CPU checks: same architecture, fewer and smaller everything.
CPU_OVERRIDES = dict(
    d_model=32,
    n_heads=2,
    vl_layers=1,
    dit_blocks=1,
    n_registers=1,
    horizon=2,
    image_size=16,
    patch_size=8,
    mlp_ratio=2,
    max_lang_tokens=8,
)


def evaluate(
    policy, n_episodes: int, length: int, *, go_steps: Optional[int] = None, seed: int = 12345
) -> dict:
    """Held-out accuracy: cue ``i % N_CUES`` for episode i (balanced), sampled final action."""
    cfg = policy.cfg
    rng = np.random.default_rng(seed)
    correct = 0
    per_cue = np.zeros(N_CUES, dtype=int)
    for i in range(n_episodes):
        cue = i % N_CUES
        ep = cue_memory_episode(
            cue,
            length,
            image_size=cfg.image_size,
            n_cams=cfg.n_cams,
            state_dim=cfg.state_dim,
            action_dim=cfg.action_dim,
            go_steps=go_steps,
            rng=rng,
            seed=seed + i,
        )
        policy.reset()
        chunk = None
        for t in range(length):
            chunk = policy.step(
                {
                    "images": ep.images[t],
                    "state": ep.state[t],
                    "instruction": ep.instruction,
                    "is_first": t == 0,
                    "noise": rng.standard_normal((cfg.horizon, cfg.action_dim)).astype(np.float32),
                }
            )
        hit = classify_cue(chunk[0]) == cue
        correct += hit
        per_cue[cue] += hit
    return {
        "accuracy": correct / n_episodes,
        "correct_per_cue": per_cue.tolist(),
        "n_episodes": n_episodes,
    }


def run(
    mixer: str,
    steps: int,
    out: str,
    *,
    context: int = 32,
    segment: int = 32,
    batch_size: int = 16,
    lr: float = 2e-3,
    warmup: int = 10,
    episodes: int = 256,
    eval_episodes: int = 24,
    seed: int = 0,
    full_tiny: bool = False,
    progress: bool = True,
    threads: int = 2,
    go_steps: Optional[int] = None,
    gate_init: Optional[float] = None,
    shared_tau: bool = False,
) -> dict:
    """Train ``mixer`` on cue-memory and evaluate; returns losses, accuracy and timings."""
    import torch

    from robottt.export import load_safetensors
    from robottt.train.loop import TrainConfig, train
    from robottt.train.metrics import read_jsonl

    overrides = {} if full_tiny else dict(CPU_OVERRIDES)
    if gate_init is not None:
        overrides["gate_init"] = gate_init
    cfg = TrainConfig(
        out=out,
        synthetic="cue-memory",
        synthetic_episodes=episodes,
        synthetic_go_steps=go_steps,
        config="tiny",
        mixer=mixer,
        config_overrides=overrides,
        context=context,
        segment=segment,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        warmup=warmup,
        seed=seed,
        device="cpu",
        shared_tau=shared_tau,
        threads=threads,
        ckpt_every=0,
        progress=progress,
    )
    t0 = time.perf_counter()
    summary = train(cfg)
    t_train = time.perf_counter() - t0
    torch.manual_seed(seed)
    policy = load_safetensors(Path(out) / "model.safetensors")
    t1 = time.perf_counter()
    ev = evaluate(policy, eval_episodes, context, go_steps=go_steps)
    losses = [r["loss"] for r in read_jsonl(Path(out) / "metrics.jsonl")]
    tail = losses[-10:]
    result = {
        "mixer": mixer,
        "steps": steps,
        "context": context,
        "segment": segment,
        "batch_size": batch_size,
        "final_loss": summary["final_loss"],
        "mean_loss_last10": float(np.mean(tail)),
        "first_loss": losses[0],
        "go_steps": go_steps,
        "gate_init": gate_init,
        "lr": lr,
        "shared_tau": shared_tau,
        **ev,
        "train_s": t_train,
        "eval_s": time.perf_counter() - t1,
        "config": {"tiny": overrides},
    }
    with open(Path(out) / "cue_memory.json", "w") as f:
        json.dump(result, f, indent=2)
    return result


def main(argv: Optional[list] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m robottt.train.cue_memory", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--mixer", default="ttt_mlp")
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--out", required=True)
    p.add_argument("--context", type=int, default=32)
    p.add_argument("--segment", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--eval-episodes", type=int, default=24)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--full-tiny", action="store_true", help="the tiny preset without CPU_OVERRIDES")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--go-steps", type=int, default=None, help="go-phase length (default T // 4)")
    p.add_argument("--gate-init", type=float, default=None, help="override gate_init")
    p.add_argument("--shared-tau", action="store_true", help="one τ per sequence (ablation)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    res = run(
        a.mixer,
        a.steps,
        a.out,
        context=a.context,
        segment=a.segment,
        batch_size=a.batch_size,
        lr=a.lr,
        eval_episodes=a.eval_episodes,
        seed=a.seed,
        full_tiny=a.full_tiny,
        progress=not a.no_progress,
        threads=a.threads,
        go_steps=a.go_steps,
        gate_init=a.gate_init,
        shared_tau=a.shared_tau,
    )
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
