"""``python -m robottt.train``: train a RoboTTT policy (docs/training.md).

Same entry point for one process and for ``torchrun --nproc-per-node N -m robottt.train``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import List, Optional


def parse_args(argv: Optional[List[str]] = None):
    from robottt.train.loop import SYNTHETIC_TASKS, TrainConfig

    d = TrainConfig(out="-", synthetic="cue-memory")  # defaults, for the help text
    p = argparse.ArgumentParser(
        prog="python -m robottt.train", description="Train a RoboTTT policy (docs/design.md §4)."
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--data",
        help="directory of *.mcap episode logs (robottt.episode_log), or lerobot:PATH, a "
        "LeRobot v3.0 dataset (docs/lerobot.md)",
    )
    src.add_argument(
        "--synthetic", choices=SYNTHETIC_TASKS, help="generate a synthetic task instead of --data"
    )
    p.add_argument(
        "--synthetic-episodes",
        type=int,
        default=d.synthetic_episodes,
        help="episodes of the synthetic task (length = --context)",
    )
    p.add_argument(
        "--synthetic-go-steps",
        type=int,
        default=None,
        help="cue-memory: final steps whose action is the cue's target (default T // 4)",
    )
    p.add_argument(
        "--out",
        required=True,
        help="run directory: ckpt.pt, metrics.jsonl/.csv, loss.png, model.safetensors",
    )
    p.add_argument("--config", default=d.config, help="size preset: tiny, small, base")
    p.add_argument("--mixer", default=d.mixer, help="ttt_mlp, ttt_linear, gdn, kv_attention, none")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="override a PolicyConfig field, e.g. --set gate_init=0.2 (repeatable)",
    )
    p.add_argument("--context", type=int, default=d.context, help="window length T (steps)")
    p.add_argument("--segment", type=int, default=d.segment, help="TBPTT segment length S (steps)")
    p.add_argument(
        "--steps", type=int, default=d.steps, help="optimizer steps (one per window batch)"
    )
    p.add_argument(
        "--batch-size", type=int, default=d.batch_size, help="windows per step, over all ranks"
    )
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate")
    p.add_argument(
        "--min-lr-ratio",
        type=float,
        default=d.min_lr_ratio,
        help="final LR / peak LR of the cosine",
    )
    p.add_argument("--warmup", type=int, default=d.warmup, help="linear warmup steps")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument(
        "--grad-clip", type=float, default=d.grad_clip, help="max global grad norm (0: off)"
    )
    p.add_argument(
        "--shared-tau", action="store_true", help="one flow-matching τ per sequence (ablation)"
    )
    p.add_argument(
        "--std-floor", type=float, default=d.std_floor, help="floor of normalization std"
    )
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default=d.device, help="auto, cpu, cuda")
    p.add_argument("--no-amp", action="store_true", help="no bf16 autocast on GPU")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads per process")
    p.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the head's per-step evaluation "
        "(hand inner gradient; ~2x faster TTT steps on CPU)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt if it exists")
    p.add_argument(
        "--samples",
        default="as_recorded",
        choices=("as_recorded", "dagger_distill", "bc_corrections", "bc_all"),
        help="how recorded episodes become samples (DAgger rollouts: docs/training.md)",
    )
    p.add_argument(
        "--val-episodes",
        type=int,
        default=0,
        help="hold out the dataset's last N episodes: held-out loss and open-loop action error",
    )
    p.add_argument("--val-every", type=int, default=100, help="steps between validations")
    p.add_argument(
        "--lerobot-mapping",
        metavar="FILE",
        help="TOML/JSON mapping of a LeRobot dataset's features (--data lerobot:PATH; "
        "docs/lerobot.md)",
    )
    p.add_argument(
        "--init",
        metavar="CKPT",
        help="start from this ckpt.pt's (or model.safetensors') weights, config and normalization "
        "(fresh optimizer)",
    )
    p.add_argument(
        "--ckpt-every",
        type=int,
        default=d.ckpt_every,
        help="checkpoint every N steps (0: end only)",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="stop after N steps of this invocation (resume later)",
    )
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.add_argument("--no-export", action="store_true", help="do not write model.safetensors")
    a = p.parse_args(argv)
    overrides = {}
    for item in a.set:
        if "=" not in item:
            p.error(f"--set expects FIELD=JSON, got {item!r}")
        k, v = item.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    try:
        return TrainConfig(
            out=a.out,
            data=a.data,
            synthetic=a.synthetic,
            synthetic_episodes=a.synthetic_episodes,
            synthetic_go_steps=a.synthetic_go_steps,
            config=a.config,
            mixer=a.mixer,
            config_overrides=overrides,
            context=a.context,
            segment=a.segment,
            steps=a.steps,
            batch_size=a.batch_size,
            lr=a.lr,
            min_lr_ratio=a.min_lr_ratio,
            warmup=a.warmup,
            weight_decay=a.weight_decay,
            grad_clip=a.grad_clip,
            shared_tau=a.shared_tau,
            std_floor=a.std_floor,
            seed=a.seed,
            device=a.device,
            amp=not a.no_amp,
            threads=a.threads,
            compile=a.compile,
            resume=a.resume,
            init=a.init,
            samples=a.samples,
            val_episodes=a.val_episodes,
            val_every=a.val_every,
            lerobot_mapping=a.lerobot_mapping,
            ckpt_every=a.ckpt_every,
            stop_after=a.stop_after,
            progress=not a.no_progress,
            export=not a.no_export,
        )
    except ValueError as e:
        p.error(str(e))


def main(argv: Optional[List[str]] = None) -> int:
    cfg = parse_args(argv)
    from robottt.train.loop import train

    try:
        summary = train(cfg)
    except (ValueError, ImportError) as e:
        print(f"robottt.train: error: {e}", file=sys.stderr)
        return 2
    if summary.get("step") is not None:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
