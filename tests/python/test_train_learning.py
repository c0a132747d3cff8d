r"""Learning check on the cue-memory task (T = 32): memory learns it, no memory cannot.

Slow (minutes on a shared 2-core CPU). The same run from the command line:

    python -m robottt.train.cue_memory --mixer ttt_mlp --steps 300 --go-steps 16 \
        --gate-init 0.5 --out runs/cue-ttt
    python -m robottt.train.cue_memory --mixer none    --steps 300 --go-steps 16 \
        --gate-init 0.5 --out runs/cue-none
"""

import pytest
import torch
from robottt.train.cue_memory import run

torch.set_num_threads(1)

BUDGET = dict(
    steps=300,
    context=32,
    segment=32,
    batch_size=16,
    lr=2e-3,
    go_steps=16,
    gate_init=0.5,
    eval_episodes=24,
    progress=False,
    threads=1,
)


@pytest.mark.slow
def test_cue_memory_ttt_mlp_remembers_none_cannot(tmp_path):
    ttt = run("ttt_mlp", out=str(tmp_path / "ttt_mlp"), **BUDGET)
    none = run("none", out=str(tmp_path / "none"), **BUDGET)
    for r in (ttt, none):
        print(
            f"{r['mixer']}: final loss {r['final_loss']:.4f} "
            f"(mean of last 10 {r['mean_loss_last10']:.4f}), "
            f"held-out accuracy {r['accuracy']:.3f} {r['correct_per_cue']}, "
            f"train {r['train_s']:.0f} s, "
            f"eval {r['eval_s']:.0f} s"
        )
    assert ttt["accuracy"] >= 0.9
    assert none["accuracy"] <= 0.4
    assert ttt["mean_loss_last10"] < none["mean_loss_last10"]
