"""robottt._engine.Policy: the Python API of the Rust engine (docs/design.md §6), its error
classes, and that ``import robottt`` needs neither torch nor the trainer."""

import json
import subprocess
import sys

import numpy as np
import pytest

engine = pytest.importorskip("robottt._engine")
import robottt  # noqa: E402

CFG = dict(
    name="tiny",
    d_model=32,
    n_heads=2,
    vl_layers=1,
    dit_blocks=2,
    n_registers=2,
    horizon=4,
    num_inference_steps=2,
    n_cams=1,
    image_size=16,
    patch_size=8,
    state_dim=3,
    action_dim=2,
    max_lang_tokens=8,
    mlp_ratio=2,
    mixer="ttt_linear",
    hist_frames=0,
)


def write_checkpoint(path, cfg=CFG, drop=None, nan=None):
    """A random checkpoint written with the safetensors package only (no torch)."""
    st = pytest.importorskip("safetensors.numpy")
    D, P, S, A, H, R = (
        cfg[k]
        for k in ("d_model", "patch_size", "state_dim", "action_dim", "horizon", "n_registers")
    )
    nh, d, hid = cfg["n_heads"], cfg["d_model"] // cfg["n_heads"], cfg["mlp_ratio"] * cfg["d_model"]
    np_ = (cfg["image_size"] // P) ** 2
    t = {
        "vl.patch_embed.weight": (D, 3 * P * P),
        "vl.patch_embed.bias": (D,),
        "vl.cam_pos": (cfg["n_cams"], D),
        "vl.patch_pos": (np_, D),
        "vl.lang_embed.weight": (257, D),
        "vl.lang_pos": (cfg["max_lang_tokens"], D),
        "vl.norm_out.weight": (D,),
        "vl.norm_out.bias": (D,),
    }
    for i in range(cfg["vl_layers"]):
        p = f"vl.layers.{i}"
        for n in ("norm1", "norm2"):
            t[f"{p}.{n}.weight"] = t[f"{p}.{n}.bias"] = (D,)
        for n in ("q", "k", "v", "o"):
            t[f"{p}.attn.{n}_proj.weight"], t[f"{p}.attn.{n}_proj.bias"] = (D, D), (D,)
        t[f"{p}.mlp.fc1.weight"], t[f"{p}.mlp.fc1.bias"] = (hid, D), (hid,)
        t[f"{p}.mlp.fc2.weight"], t[f"{p}.mlp.fc2.bias"] = (D, hid), (D,)
    lin = {
        "time_mlp.fc1": (D, D),
        "time_mlp.fc2": (D, D),
        "state_mlp.fc1": (D, S),
        "state_mlp.fc2": (D, D),
        "action_in.fc1": (D, A),
        "action_in.fc2": (D, 2 * D),
        "action_in.fc3": (D, D),
        "final_adaln": (2 * D, D),
        "action_out": (A, D),
    }
    for i in range(cfg["dit_blocks"]):
        b = f"blocks.{i}"
        lin[f"{b}.adaln"] = (6 * D, D)
        for a in ("self_attn", "cross_attn"):
            for n in ("q", "k", "v", "o"):
                lin[f"{b}.{a}.{n}_proj"] = (D, D)
        lin[f"{b}.ffn.fc1"], lin[f"{b}.ffn.fc2"] = (hid, D), (D, hid)
        tm = f"head.{b}.temporal"
        t.update(
            {
                f"head.{b}.temporal_norm.weight": (D,),
                f"head.{b}.temporal_norm.bias": (D,),
                f"head.{b}.gate_alpha": (D,),
                f"{tm}.lr_proj.weight": (nh, D),
                f"{tm}.lr_proj.bias": (nh,),
                f"{tm}.ttt_norm.weight": (nh, d),
                f"{tm}.ttt_norm.bias": (nh, d),
                f"{tm}.W0": (nh, d, d),
                f"{tm}.b0": (nh, d),
                f"{tm}.post_norm.weight": (D,),
                f"{tm}.post_norm.bias": (D,),
            }
        )
        for n in ("q", "k", "v", "g", "o"):
            t[f"{tm}.{n}_proj.weight"] = (D, D)
    for n, s in lin.items():
        t[f"head.{n}.weight"], t[f"head.{n}.bias"] = s, s[:1]
    t.update(
        {
            "head.no_state": (D,),
            "head.registers": (R, D),
            "head.action_pos": (H, D),
            "head.no_action": (D,),
        }
    )
    rng = np.random.default_rng(0)
    arrays = {
        k: (rng.normal(size=s) / np.sqrt(s[-1] if len(s) > 1 else 10)).astype(np.float32)
        for k, s in t.items()
        if k != drop
    }
    if nan:
        arrays[nan].flat[0] = np.nan
    norm = {
        "state": {"mean": [0.0] * S, "std": [1.0] * S},
        "action": {"mean": [1.0] * A, "std": [2.0] * A},
    }
    st.save_file(
        arrays,
        str(path),
        metadata={
            "robottt.format_version": "1",
            "robottt.config": json.dumps(cfg),
            "robottt.normalization": json.dumps(norm),
            "robottt.camera_names": json.dumps(["top"]),
        },
    )
    return path


def obs(rng, first=False, **kw):
    o = {
        "images": rng.integers(0, 256, size=(1, 16, 16, 3), dtype=np.uint8),
        "state": rng.normal(size=3).astype(np.float32),
        "instruction": "pick",
        "is_first": first,
    }
    o.update(kw)
    return o


def test_step_context_state_restore(tmp_path):
    pol = robottt.Policy.load(str(write_checkpoint(tmp_path / "m.safetensors")))
    assert isinstance(pol, engine.Policy)
    assert pol.config["mixer"] == "ttt_linear" and pol.camera_names == ["top"]
    assert pol.normalization["action"]["std"] == [2.0, 2.0]
    rng = np.random.default_rng(0)
    a = pol.step(obs(rng, first=True))
    assert a.shape == (4, 2) and a.dtype == np.float32 and np.isfinite(a).all()
    pol.observe_context({"images": obs(rng)["images"], "instruction": "pick"})
    assert pol.context_len == 2
    snap = pol.state()
    assert isinstance(snap, bytes)
    seq = [obs(rng, noise=rng.normal(size=(4, 2)).astype(np.float32)) for _ in range(3)]
    first = [pol.step(o) for o in seq]
    pol.restore(snap)
    assert pol.context_len == 2
    again = [pol.step(o) for o in seq]
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    # float64 and list inputs are converted like the PyTorch policy does.
    o = dict(seq[0], state=seq[0]["state"].astype(np.float64).tolist())
    pol.restore(snap)
    np.testing.assert_array_equal(pol.step(o), first[0])
    # A non-contiguous image array is read correctly too.
    big = np.zeros((1, 16, 32, 3), dtype=np.uint8)
    big[:, :, ::2] = seq[0]["images"]
    pol.restore(snap)
    np.testing.assert_array_equal(pol.step(dict(seq[0], images=big[:, :, ::2])), first[0])
    pol.reset()
    assert pol.context_len == 0
    names = pol.state_tensors()
    assert sorted(names) == sorted(
        f"head.blocks.{i}.temporal.{n}" for i in range(2) for n in ("W", "b")
    )
    assert names["head.blocks.0.temporal.W"].shape == (2, 16, 16)


def test_state_decay_pulls_the_fast_weights_toward_w0_and_is_off_by_default(tmp_path):
    """docs/model.md "State decay": 0 by default (the trained recipe, bit for bit), λ
    pulls W back toward W0 after every step, and a λ outside [0, 1) is a ValueError."""
    path = str(write_checkpoint(tmp_path / "m.safetensors"))
    plain, decayed, again = (robottt.Policy.load(path) for _ in range(3))
    assert plain.state_decay == 0.0
    w0 = plain.state_tensors()["head.blocks.0.temporal.W"].copy()
    decayed.state_decay = 0.5
    assert decayed.state_decay == 0.5
    rng = np.random.default_rng(4)
    seq = [
        obs(rng, first=t == 0, noise=rng.normal(size=(4, 2)).astype(np.float32)) for t in range(20)
    ]
    a = [plain.step(o) for o in seq]
    again.state_decay = 0.0
    np.testing.assert_array_equal(np.stack(a), np.stack([again.step(o) for o in seq]))
    for o in seq:
        decayed.step(o)
    drift = {
        name: np.linalg.norm(p.state_tensors()["head.blocks.0.temporal.W"] - w0)
        for name, p in (("plain", plain), ("decayed", decayed))
    }
    assert 0 < drift["decayed"] < 0.5 * drift["plain"], drift
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="state decay"):
            decayed.state_decay = bad
    assert decayed.state_decay == 0.5, "a refused value leaves the setting as it was"


def test_errors_have_their_classes(tmp_path):
    assert issubclass(robottt.CheckpointError, robottt.EngineError)
    assert issubclass(robottt.ObservationError, robottt.EngineError)
    assert issubclass(robottt.StateError, robottt.EngineError)
    pol = robottt.Policy.load(str(write_checkpoint(tmp_path / "m.safetensors")))
    rng = np.random.default_rng(1)
    with pytest.raises(robottt.ObservationError, match=r"images.*\[1, 16, 16, 3\].*\[16, 16, 3\]"):
        pol.step(obs(rng, images=np.zeros((16, 16, 3), dtype=np.uint8)))
    with pytest.raises(robottt.ObservationError, match="images.*uint8"):
        pol.step(obs(rng, images=np.zeros((1, 16, 16, 3), dtype=np.float32)))
    with pytest.raises(robottt.ObservationError, match=r"state.*NaN"):
        pol.step(obs(rng, state=np.array([0.0, np.nan, 1.0], dtype=np.float32)))
    with pytest.raises(robottt.ObservationError, match=r"noise.*\[4, 2\].*\[8\]"):
        pol.step(obs(rng, noise=np.zeros(8, dtype=np.float32)))
    with pytest.raises(robottt.ObservationError, match="instruction"):
        pol.step(obs(rng, instruction=3))
    with pytest.raises(robottt.ObservationError, match="state"):
        pol.step({"images": obs(rng)["images"], "instruction": "x"})
    assert pol.context_len == 0
    with pytest.raises(robottt.StateError):
        pol.restore(b"not a snapshot")
    with pytest.raises(robottt.CheckpointError, match="missing tensor `head.registers`"):
        robottt.Policy.load(
            str(write_checkpoint(tmp_path / "d.safetensors", drop="head.registers"))
        )
    with pytest.raises(robottt.CheckpointError, match="vl.cam_pos.*NaN"):
        robottt.Policy.load(str(write_checkpoint(tmp_path / "n.safetensors", nan="vl.cam_pos")))
    with pytest.raises(robottt.CheckpointError, match="format_version"):
        st = pytest.importorskip("safetensors.numpy")
        st.save_file(
            {"x": np.zeros(1, np.float32)},
            str(tmp_path / "v.safetensors"),
            metadata={"robottt.format_version": "7"},
        )
        robottt.Policy.load(str(tmp_path / "v.safetensors"))
    with pytest.raises(robottt.CheckpointError):
        robottt.Policy.load(str(tmp_path / "nothing.safetensors"))


def test_step_batch_steps_each_episode_as_step_does(tmp_path):
    """Policy.step_batch: episode b's chunks are what a policy stepping it alone gives,
    with the same seed; a bad observation names its index and advances no episode."""
    path = str(write_checkpoint(tmp_path / "m.safetensors"))
    batched = robottt.Policy.load(path)
    alone = [robottt.Policy.load(path) for _ in range(3)]
    for i, p in enumerate(alone):
        p.set_seed(10 + i)
    eps = [batched.new_episode(seed=10 + i) for i in range(3)]
    assert isinstance(eps[0], robottt.Episode) and eps[0].context_len == 0
    rng = np.random.default_rng(5)
    for t in range(4):
        batch = [obs(rng, first=t == 0 or (i == 1 and t == 2)) for i in range(3)]
        chunks = batched.step_batch(eps, batch)
        assert chunks.shape == (3, 4, 2) and chunks.dtype == np.float32
        for i in range(3):
            np.testing.assert_array_equal(chunks[i], alone[i].step(batch[i]))
    assert [e.context_len for e in eps] == [4, 2, 4]
    assert batched.context_len == 0, "the policy's own episode is not stepped"
    bad = [obs(rng), obs(rng), obs(rng, state=np.array([0.0, np.nan, 1.0], np.float32))]
    with pytest.raises(robottt.ObservationError, match="observation 2 of the batch"):
        batched.step_batch(eps, bad)
    assert [e.context_len for e in eps] == [4, 2, 4]
    with pytest.raises(ValueError, match="appears twice"):
        batched.step_batch([eps[0], eps[0]], bad[:2])
    with pytest.raises(ValueError, match="one observation per episode"):
        batched.step_batch(eps, bad[:2])
    with pytest.raises(ValueError, match="not an Episode"):
        batched.step_batch([eps[0], "x"], bad[:2])
    batched.reset_episode(eps[1])
    assert eps[1].context_len == 0
    # A context-only step of one episode (a video pre-roll frame), then a step of all three.
    frame = obs(rng)
    batched.observe_context({"images": frame["images"], "instruction": "x"}, eps[0])
    alone[0].observe_context({"images": frame["images"], "instruction": "x"})
    assert [e.context_len for e in eps] == [5, 0, 4] and batched.context_len == 0
    alone[1].reset()
    batch = [obs(rng, first=i == 1) for i in range(3)]
    chunks = batched.step_batch(eps, batch)
    for i in range(3):
        np.testing.assert_array_equal(chunks[i], alone[i].step(batch[i]))


def test_threads_is_a_checked_process_wide_setting(tmp_path):
    """Policy.threads: 1 by default, the same chunks at 2, ValueError outside 1..1024."""
    path = str(write_checkpoint(tmp_path / "m.safetensors"))
    pol = robottt.Policy.load(path)
    assert pol.threads == 1
    rng = np.random.default_rng(2)
    seq = [obs(rng, first=t == 0) for t in range(3)]
    pol.set_seed(1)
    one = [pol.step(o) for o in seq]
    try:
        pol.threads = 2
        assert robottt.Policy.load(path).threads == 2, "the setting is process-wide"
        pol.reset()
        pol.set_seed(1)
        np.testing.assert_array_equal(np.stack(one), np.stack([pol.step(o) for o in seq]))
        for bad in (0, 1025):
            with pytest.raises(ValueError, match="threads"):
                pol.threads = bad
        assert pol.threads == 2
    finally:
        pol.threads = 1


def test_import_robottt_needs_no_torch():
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import robottt\n"
        "assert robottt.Policy.__module__ == 'robottt._engine'\n"
        "assert 'torch' not in [m for m, v in sys.modules.items() if v is not None]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
