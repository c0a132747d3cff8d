"""The wheel installs into a clean venv and runs without torch: `maturin build --release`,
`python -m venv`, `pip install --no-deps` the wheel (+ numpy), then load and step a
checkpoint written with the safetensors package. It reuses the release build of
`make setup`, so it runs in the default suite."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_wheel_in_clean_venv(tmp_path):
    wheels = tmp_path / "wheels"
    env = dict(os.environ, VIRTUAL_ENV=str(Path(sys.executable).parent.parent))
    subprocess.run(
        [sys.executable, "-m", "maturin", "build", "--release", "-q", "-o", str(wheels)],
        cwd=ROOT,
        check=True,
        env=env,
    )
    (wheel,) = wheels.glob("py_robottt-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    subprocess.run([py, "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True)
    # numpy (and safetensors, only to write the test checkpoint) from the pip cache/index.
    subprocess.run([py, "-m", "pip", "install", "-q", "numpy", "safetensors"], check=True)
    sys.path.insert(0, str(Path(__file__).parent))
    from test_engine import write_checkpoint  # the torch-free checkpoint writer

    ckpt = write_checkpoint(tmp_path / "m.safetensors")
    code = f"""
import sys, numpy as np
sys.modules["torch"] = None
import robottt
p = robottt.Policy.load({str(ckpt)!r})
a = p.step({{"images": np.zeros((1, 16, 16, 3), np.uint8), "state": np.zeros(3, np.float32),
            "instruction": "pick", "is_first": True}})
assert a.shape == (4, 2) and np.isfinite(a).all(), a
print("ok", robottt.__file__)
"""
    out = subprocess.run([py, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path)
    assert out.stdout.startswith("ok") and str(venv) in out.stdout
