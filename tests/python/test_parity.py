"""The bridge: the Rust engine computes the PyTorch policy's function (docs/design.md §5).

For every temporal mixer, a randomly initialised PyTorch policy (every parameter redrawn,
the tanh gates opened to α ≈ 0.5, so that a missed term shows) is exported with the
trainer's exporter; the same 200-step observation sequence (an `is_first` reset in the
middle, a few context-only steps, a context-only reset) with the same noise runs through
`RoboTTTPolicy.step` / `observe_context` and through `robottt._engine.Policy`. Actions and
the final temporal state must agree to 1e-4 relative (max abs error / max abs value).
"""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
engine = pytest.importorskip("robottt._engine")

from robottt.export import save_policy  # noqa: E402
from robottt.model import PolicyConfig, RoboTTTPolicy  # noqa: E402

torch.set_num_threads(1)

STEPS = 200
RESET_AT = 100
CONTEXT_STEPS = {10, 11, 12, 57, 130, 150}
CONTEXT_RESET_AT = 150
TOL = 1e-4

# The tiny preset, narrowed so 6 × 200 steps run in seconds on 2 shared cores; two
# cameras so camera order and positions matter.
SHRINK = dict(d_model=64, n_heads=2, horizon=8, image_size=24, max_lang_tokens=16, n_cams=2)

CASES = {
    "ttt_mlp": dict(mixer="ttt_mlp"),
    "ttt_linear": dict(mixer="ttt_linear"),
    "gdn": dict(mixer="gdn"),
    "kv_attention": dict(mixer="kv_attention"),
    "none": dict(mixer="none"),
    "none_hist1": dict(mixer="none", hist_frames=1),
    "ttt_linear_l2_nogate": dict(mixer="ttt_linear", ttt_qk_l2_norm=True, ttt_use_gate=False),
    "ttt_mlp_advance_first": dict(mixer="ttt_mlp", state_advance="first"),
    "kv_attention_advance_first": dict(mixer="kv_attention", state_advance="first"),
}


def randomize(policy: RoboTTTPolicy, seed: int) -> None:
    """Redraw every parameter: matrices ~ N(0, 1/fan_in), vectors ~ N(0, 0.1²), norm
    weights 1 + N(0, 0.1²), gates α ~ U(0.3, 0.7), GDN A_log = ln U(0.01, 0.11)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.endswith("gate_alpha"):
                p.copy_(0.3 + 0.4 * torch.rand(p.shape, generator=g))
            elif name.endswith("A_log"):
                p.copy_(torch.log(0.01 + 0.1 * torch.rand(p.shape, generator=g)))
            elif p.dim() >= 2:
                p.copy_(
                    torch.randn(p.shape, generator=g)
                    / math.sqrt(p.shape[-2 if p.dim() == 3 else -1])
                )
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))


def make_policy(case: str, seed: int = 0) -> RoboTTTPolicy:
    cfg = PolicyConfig.preset("tiny", **{**SHRINK, **CASES[case]})
    rng = np.random.default_rng(seed)
    norm = {
        "state": {
            "mean": rng.normal(size=cfg.state_dim).tolist(),
            "std": (0.5 + rng.random(cfg.state_dim)).tolist(),
        },
        "action": {
            "mean": rng.normal(size=cfg.action_dim).tolist(),
            "std": (0.5 + rng.random(cfg.action_dim)).tolist(),
        },
    }
    policy = RoboTTTPolicy(cfg, normalization=norm).eval()
    randomize(policy, seed)
    return policy


def observations(cfg: PolicyConfig, seed: int = 1):
    """The golden input sequence: (kind, obs) with kind "step" or "context"."""
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    seq = []
    for t in range(STEPS):
        instruction = "put the red cube in the box" if t < RESET_AT else "wave at the camera"
        obs = {
            "images": rng.integers(0, 256, size=(cfg.n_cams, s, s, 3), dtype=np.uint8),
            "instruction": instruction,
            "is_first": t in (0, RESET_AT, CONTEXT_RESET_AT),
        }
        if t in CONTEXT_STEPS:
            seq.append(("context", obs))
        else:
            obs["state"] = rng.normal(size=cfg.state_dim).astype(np.float32)
            obs["noise"] = rng.normal(size=(cfg.horizon, cfg.action_dim)).astype(np.float32)
            seq.append(("step", obs))
    return seq


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    scale = max(float(np.abs(b).max()), 1e-12)
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max()) / scale


@pytest.mark.parametrize("case", list(CASES))
def test_engine_matches_pytorch(case, tmp_path):
    policy = make_policy(case)
    cfg = policy.cfg
    path = tmp_path / f"{case}.safetensors"
    save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
    eng = engine.Policy.load(str(path))
    assert eng.config == cfg.to_dict()

    torch_actions, eng_actions = [], []
    policy.reset()
    with torch.inference_mode():
        for kind, obs in observations(cfg):
            if kind == "context":
                policy.observe_context(obs)
                eng.observe_context(obs)
            else:
                torch_actions.append(policy.step(obs))
                eng_actions.append(eng.step(obs))
    assert eng.context_len == STEPS - CONTEXT_RESET_AT
    ta, ea = np.stack(torch_actions), np.stack(eng_actions)
    assert ea.shape == ta.shape == (STEPS - len(CONTEXT_STEPS), cfg.horizon, cfg.action_dim)
    err = rel_err(ea, ta)
    print(f"{case}: actions max rel err {err:.2e}")
    assert err <= TOL, f"{case}: actions differ, max abs err / max abs = {err:.3e}"

    want = {k: v.numpy() for k, v in policy.inference_state.to_flat_dict().items()}
    got = eng.state_tensors()
    assert sorted(got) == sorted(want)
    if cfg.mixer != "none":
        assert any(k.endswith(("W", "W1", "S", "k_cache")) for k in got)
    for k in want:
        assert got[k].shape == want[k].shape, k
        if want[k].dtype == np.uint8:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        else:
            e = rel_err(got[k], want[k])
            print(f"{case}: state {k} max rel err {e:.2e}")
            assert e <= TOL, f"{case}: state {k} differs, rel err {e:.3e}"


def test_a_missed_term_would_show(tmp_path):
    """The check is sharp: silencing one block's gate in the engine's checkpoint (a
    temporal branch left out) moves the actions far beyond the tolerance."""
    policy = make_policy("ttt_mlp")
    cfg = policy.cfg
    path = tmp_path / "silenced.safetensors"
    save_policy(policy, path, camera_names=[f"cam{i}" for i in range(cfg.n_cams)])
    with torch.no_grad():
        policy.head.blocks[1].gate_alpha.zero_()
    eng = engine.Policy.load(str(path))
    seq = [o for k, o in observations(cfg) if k == "step"][:20]
    with torch.inference_mode():
        ta = np.stack([policy.step(o) for o in seq])
    ea = np.stack([eng.step(o) for o in seq])
    assert rel_err(ea, ta) > 100 * TOL
