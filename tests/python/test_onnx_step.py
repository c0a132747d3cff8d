"""robottt.onnx_step: the policy's control step exported to ONNX and run by ONNX Runtime
computes what the Rust engine and ``RoboTTTPolicy.step`` compute.

For each mixer a random checkpoint (every parameter redrawn at O(1) scale, the tanh gates
opened to α = 0.5 so the temporal branch matters) runs a 20-step episode with given noise
and instructions of several lengths (the dynamic token axis, the empty instruction included)
through all three. Actions and the state after 20 steps agree to TOL relative (max abs
error / max abs value); measured max abs differences are printed (~1e-6 here).
"""

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
engine = pytest.importorskip("robottt._engine")
pytest.importorskip("onnx", reason="onnx not installed (pip install onnx onnxruntime)")
pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install onnxruntime)")

from robottt.export import save_policy  # noqa: E402
from robottt.model import PolicyConfig, RoboTTTPolicy  # noqa: E402
from robottt.onnx_step import OrtStepper, PolicyStep, export_step, initial_state  # noqa: E402

torch.set_num_threads(1)

STEPS = 20
TOL = 1e-5
SHRINK = dict(d_model=64, n_heads=2, horizon=8, image_size=24, max_lang_tokens=16, n_cams=2)
CASES = {
    "ttt_mlp": dict(mixer="ttt_mlp"),
    "ttt_linear": dict(mixer="ttt_linear"),
    "gdn": dict(mixer="gdn"),
    "none": dict(mixer="none"),
    "none_hist1": dict(mixer="none", hist_frames=1),
    "ttt_mlp_advance_first": dict(mixer="ttt_mlp", state_advance="first"),
}
# Over max_lang_tokens (truncated), short, empty (one pad token in the graph).
INSTRUCTIONS = ("put the red cube in the box", "wave", "")


def make_policy(case: str, seed: int = 0) -> RoboTTTPolicy:
    """Matrices ~ N(0, 1/fan_in), vectors ~ N(0, 0.1²), norm weights 1 + N(0, 0.1²),
    GDN A_log = ln U(0.01, 0.11), gates 0.5; a non-trivial normalization."""
    cfg = PolicyConfig.preset("tiny", **{**SHRINK, **CASES[case]})
    rng = np.random.default_rng(seed)
    norm = {
        k: {"mean": rng.normal(size=n).tolist(), "std": (0.5 + rng.random(n)).tolist()}
        for k, n in (("state", cfg.state_dim), ("action", cfg.action_dim))
    }
    policy = RoboTTTPolicy(cfg, normalization=norm, inner_grad="hand").eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.endswith("gate_alpha"):
                p.fill_(0.5)
            elif name.endswith("A_log"):
                p.copy_(torch.log(0.01 + 0.1 * torch.rand(p.shape, generator=g)))
            elif p.dim() >= 2:
                fan_in = p.shape[-2 if p.dim() == 3 else -1]
                p.copy_(torch.randn(p.shape, generator=g) / math.sqrt(fan_in))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
    return policy


def episode(cfg: PolicyConfig, seed: int = 1) -> list:
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    return [
        {
            "images": rng.integers(0, 256, size=(cfg.n_cams, s, s, 3), dtype=np.uint8),
            "state": rng.normal(size=cfg.state_dim).astype(np.float32),
            "noise": rng.normal(size=(cfg.horizon, cfg.action_dim)).astype(np.float32),
            "instruction": INSTRUCTIONS[t % len(INSTRUCTIONS)],
            "is_first": t == 0,
        }
        for t in range(STEPS)
    ]


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return max_abs(a, b) / max(float(np.abs(b).max()), 1e-12)


def max_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    """build(case) → (policy, engine, fresh OrtStepper); each case exported once per module."""
    exported = {}

    def make(case: str):
        if case not in exported:
            policy = make_policy(case)
            d = tmp_path_factory.mktemp(case)
            cams = [f"cam{i}" for i in range(policy.cfg.n_cams)]
            save_policy(policy, d / "model.safetensors", camera_names=cams)
            exported[case] = (policy, d / "model.safetensors", export_step(policy, d / "step.onnx"))
        policy, st_path, onnx_path = exported[case]
        policy.reset()
        eng = engine.Policy.load(str(st_path))
        return policy, eng, OrtStepper(onnx_path, initial_state(policy), threads=1)

    return make


@pytest.mark.parametrize("case", list(CASES))
def test_ort_matches_engine_and_pytorch(case, build):
    policy, eng, ort_step = build(case)
    obs = episode(policy.cfg)
    with torch.inference_mode():
        ta = np.stack([policy.step(o) for o in obs])
    ea = np.stack([eng.step(o) for o in obs])
    oa = np.stack([ort_step.step(o) for o in obs])
    assert oa.shape == ea.shape == ta.shape == (STEPS, policy.cfg.horizon, policy.cfg.action_dim)
    print(
        f"{case}: max |a| {np.abs(ta).max():.2f}; max abs diff ort-engine {max_abs(oa, ea):.1e}, "
        f"ort-torch {max_abs(oa, ta):.1e}, engine-torch {max_abs(ea, ta):.1e}"
    )
    assert rel_err(oa, ea) <= TOL, f"{case}: ORT vs engine {rel_err(oa, ea):.2e}"
    assert rel_err(oa, ta) <= TOL, f"{case}: ORT vs torch {rel_err(oa, ta):.2e}"

    got, want = ort_step.state_tensors(), eng.state_tensors()
    assert int(got.pop("steps")) == eng.context_len == STEPS
    if "vl.history_valid" in got:
        assert bool(got.pop("vl.history_valid"))
    assert sorted(got) == sorted(want) == sorted(policy.inference_state.to_flat_dict())
    for k in want:
        assert got[k].shape == want[k].shape, k
        if want[k].dtype == np.uint8:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        else:
            print(f"{case}: state {k} max abs diff ort-engine {max_abs(got[k], want[k]):.1e}")
            assert rel_err(got[k], want[k]) <= TOL, k


def test_reset_replays_the_episode(build):
    """reset() (and is_first without it) restarts from the initial state: the same
    episode gives the same chunks, bit for bit; the state stays in the same two buffers."""
    policy, _, ort_step = build("ttt_mlp")
    obs = episode(policy.cfg)
    buffers = lambda: [(v.data_ptr(), v.shape()) for b in ort_step._bufs for v in b.values()]  # noqa: E731
    before = buffers()
    first = np.stack([ort_step.step(o) for o in obs])
    ort_step.reset()
    again = np.stack([ort_step.step({**o, "is_first": False}) for o in obs])
    np.testing.assert_array_equal(again, first)
    by_flag = np.stack([ort_step.step(o) for o in obs])  # obs[0] has is_first
    np.testing.assert_array_equal(by_flag, first)
    assert int(ort_step.state_tensors()["steps"]) == STEPS
    assert buffers() == before  # ORT wrote into the bound OrtValues, nothing reallocated


def test_kv_attention_is_refused():
    with pytest.raises(ValueError, match="kv_attention"):
        PolicyStep(RoboTTTPolicy(PolicyConfig.preset("tiny", **SHRINK, mixer="kv_attention")))
