"""Load a checkpoint in the Rust engine from Python, run 100 steps, print latency p50/p99.

    .venv/bin/python examples/step_policy.py [model.safetensors]

Without a path it writes a random `small` ttt_mlp checkpoint first (needs torch for that
only; the engine itself needs numpy alone).
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import robottt


def random_checkpoint(path: Path) -> None:
    import torch
    from robottt.export import save_policy
    from robottt.model import PolicyConfig, RoboTTTPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig.preset("small", mixer="ttt_mlp")
    save_policy(RoboTTTPolicy(cfg), path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])


def main() -> None:
    if len(sys.argv) > 1:
        path = Path(sys.argv[1])
    else:
        path = Path(tempfile.gettempdir()) / "robottt-step-policy-small-py.safetensors"
        random_checkpoint(path)
        print(f"wrote a random small ttt_mlp checkpoint to {path}")
    policy = robottt.Policy.load(str(path))
    cfg = policy.config
    print(f"loaded {path} ({cfg['name']} {cfg['mixer']}, cameras {policy.camera_names})")
    rng = np.random.default_rng(0)
    s = cfg["image_size"]
    lat = []
    for t in range(100):
        obs = {
            "images": rng.integers(0, 256, (cfg["n_cams"], s, s, 3), dtype=np.uint8),
            "state": np.zeros(cfg["state_dim"], dtype=np.float32),
            "instruction": "put the red part in the left socket",
            "is_first": t == 0,
        }
        t0 = time.perf_counter()
        chunk = policy.step(obs)
        lat.append((time.perf_counter() - t0) * 1e6)
    lat.sort()
    print(
        f"100 steps, context {policy.context_len}: p50 {lat[49]:.0f} µs, p99 {lat[98]:.0f} µs; "
        f"chunk {chunk.shape}"
    )
    try:
        policy.step(
            {
                "images": np.zeros((1, 2, 2, 3), np.uint8),
                "state": np.zeros(3, np.float32),
                "instruction": "",
            }
        )
    except robottt.ObservationError as e:
        print(f"a malformed observation is an error, not a crash: {e}")


if __name__ == "__main__":
    main()
