"""The real ``lerobot`` on the other side of test_lerobot.py, run in its own venv.

``python lerobot_peer.py write ROOT``: a dataset written by ``LeRobotDataset.create`` /
``add_frame`` / ``save_episode`` / ``finalize`` (3 episodes, 32×32 video, two tasks).
``python lerobot_peer.py read ROOT OUT.json``: every frame as ``LeRobotDataset`` gives it.
"""

import json
import sys

import numpy as np

NAMES = [
    f"{side}_{j}.pos"
    for side in ("left", "right")
    for j in [f"joint_{i}" for i in range(6)] + ["gripper"]
]


def frame(e: int, t: int) -> tuple:
    """Episode e's frame t: the image and the 14-D state (the test knows the same rule)."""
    y, x = np.mgrid[0:32, 0:32]
    img = np.stack(
        [128 + 100 * np.sin(x / 4 + t / 2), 128 + 100 * np.cos(y / 5 + e), np.full(x.shape, 128)],
        -1,
    ).round()
    q = (0.1 * np.sin(t / 5 + np.arange(14))).astype(np.float32)
    q[[6, 13]] = 0.5 + 0.4 * np.sin(t / 7)
    return img.astype(np.uint8), q


def write(root: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    cam = {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]}
    features = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": NAMES},
        "action": {"dtype": "float32", "shape": (14,), "names": NAMES},
        "observation.images.top": cam,
    }
    ds = LeRobotDataset.create(
        "local/test", fps=30, features=features, root=root, robot_type="bi_yam", use_videos=True
    )
    for e in range(3):
        for t in range(20 + 5 * e):
            img, q = frame(e, t)
            ds.add_frame(
                {
                    "observation.state": q,
                    "action": q + np.float32(0.01),
                    "observation.images.top": img,
                    "task": f"task {e % 2}",
                }
            )
        ds.save_episode()
    ds.finalize()


def read(root: str, out: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/ours", root=root, video_backend="pyav")
    got = {"len": len(ds), "episodes": ds.meta.total_episodes}
    rows = [ds[i] for i in range(len(ds))]
    got["state"] = [r["observation.state"].numpy().tolist() for r in rows]
    got["action"] = [r["action"].numpy().tolist() for r in rows]
    got["image"] = [
        (r["observation.images.top"].numpy() * 255).round().astype(int).tolist() for r in rows
    ]
    got["task"] = [r["task"] for r in rows]
    with open(out, "w") as f:
        json.dump(got, f)


if __name__ == "__main__":
    {"write": write, "read": read}[sys.argv[1]](*sys.argv[2:])
