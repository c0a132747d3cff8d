"""Unit tests of robottt.model pieces: config, inner gradients, mixers, flow matching."""

import json
import re
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from robottt.model import PolicyConfig, tokenize, tokenize_batch  # noqa: E402
from robottt.model import flow_matching as fm  # noqa: E402
from robottt.model.state import TTTLinearState  # noqa: E402
from robottt.model.ttt_linear import TTTLinear, ttt_linear_hand_grad  # noqa: E402
from robottt.model.ttt_mlp import TTTMLP, ttt_mlp_hand_grad  # noqa: E402

torch.set_num_threads(1)
MODEL_MD = Path(__file__).resolve().parents[2] / "docs" / "model.md"


# ---- config ---------------------------------------------------------------------------


def test_config_fields_are_those_of_model_md():
    text = MODEL_MD.read_text()
    table = text.split("## Configuration")[1].split("\n## ")[0]
    names = []
    for line in table.splitlines():
        if line.startswith("| `"):
            names += re.findall(r"`([a-z_0-9]+)`", line.split("|")[1])
    assert names, "no field names parsed from docs/model.md"
    cfg = PolicyConfig()
    assert list(json.loads(cfg.to_json())) == names


@pytest.mark.parametrize(
    "name,d,nh,vl,dit,R,cams,img,patch",
    [
        ("tiny", 128, 4, 2, 2, 4, 1, 48, 8),
        ("small", 256, 4, 2, 4, 4, 3, 64, 8),
        ("base", 512, 8, 4, 8, 8, 3, 128, 16),
    ],
)
def test_presets_follow_design(name, d, nh, vl, dit, R, cams, img, patch):
    c = PolicyConfig.preset(name)
    assert (c.name, c.d_model, c.n_heads, c.vl_layers, c.dit_blocks, c.n_registers) == (
        name,
        d,
        nh,
        vl,
        dit,
        R,
    )
    assert (c.horizon, c.num_inference_steps, c.n_cams, c.image_size, c.patch_size) == (
        16,
        4,
        cams,
        img,
        patch,
    )


def test_config_json_round_trip_and_overrides():
    c = PolicyConfig.preset("small", mixer="gdn", hist_frames=1, gdn_a_init=[1, 16])
    back = PolicyConfig.from_json(c.to_json())
    assert back == c and back.mixer == "gdn" and back.gdn_a_init == [1.0, 16.0]
    assert PolicyConfig(mixer="ttt_linear").base_lr == 1.0
    assert PolicyConfig(mixer="ttt_mlp").base_lr == 0.1
    assert PolicyConfig(ttt_base_lr=0.5).base_lr == 0.5


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(d_model=130), "n_heads"),
        (dict(mixer="lstm"), "mixer"),
        (dict(image_size=50), "patch_size"),
        (dict(gdn_a_init=[0.2, 0.1]), "gdn_a_init"),
        (dict(hist_frames=-1), "hist_frames"),
        (dict(horizon=0), "horizon"),
        (dict(ttt_base_lr=-1.0), "ttt_base_lr"),
        (dict(ttt_use_gate=1), "ttt_use_gate"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PolicyConfig(**kwargs)


def test_config_reports_every_problem_and_unknown_names():
    with pytest.raises(ValueError) as e:
        PolicyConfig(mixer="lstm", horizon=0, ln_eps=0.0)
    for f in ("mixer", "horizon", "ln_eps"):
        assert f in str(e.value)
    with pytest.raises(ValueError, match="huge"):
        PolicyConfig.preset("huge")
    with pytest.raises(ValueError, match="d_modle"):
        PolicyConfig.preset("tiny", d_modle=64)
    with pytest.raises(ValueError, match="extra"):
        PolicyConfig.from_json(json.dumps({**PolicyConfig().to_dict(), "extra": 1}))


def test_tokenize_bytes_truncation_and_padding():
    assert tokenize("hé", 48) == [104, 195, 169]
    assert tokenize("abcdef", 4) == [97, 98, 99, 100]
    t = tokenize_batch(["ab", "c"], 48)
    assert t.tolist() == [[97, 98], [99, 256]] and t.dtype == torch.long


# ---- inner gradients ------------------------------------------------------------------


def _inner_inputs(B=2, nh=3, n=5, d=8, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s, std=1.0: (torch.randn(*s, generator=g) * std).to(dtype)  # noqa: E731
    k, target = r(B, nh, n, d), r(B, nh, n, d)
    weight = torch.rand(B, nh, n, generator=g).to(dtype) * 0.1
    gamma, beta = 1.0 + r(nh, d, std=0.3), r(nh, d, std=0.3)
    return k, target, weight, gamma, beta, r


def _ln(Z, gamma, beta, eps=1e-6):
    return (
        torch.nn.functional.layer_norm(Z, Z.shape[-1:], eps=eps) * gamma[None, :, None]
        + beta[None, :, None]
    )


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-12)])
def test_ttt_linear_hand_gradient_matches_autograd(dtype, tol):
    k, target, weight, gamma, beta, r = _inner_inputs(dtype=dtype)
    W = r(2, 3, 8, 8, std=0.5).requires_grad_()
    b = r(2, 3, 8, std=0.5).requires_grad_()
    loss = (0.5 * (_ln(k @ W + b[:, :, None], gamma, beta) - target).pow(2).sum(-1) * weight).sum()
    gW, gb = torch.autograd.grad(loss, [W, b])
    hW, hb = ttt_linear_hand_grad(W.detach(), b.detach(), k, target, weight, gamma, beta, 1e-6)
    scale = gW.abs().max()
    assert scale > 1e-3
    torch.testing.assert_close(hW, gW, rtol=tol, atol=tol * scale)
    torch.testing.assert_close(hb, gb, rtol=tol, atol=tol * gb.abs().max())


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 2e-5), (torch.float64, 1e-12)])
def test_ttt_mlp_hand_gradient_matches_autograd(dtype, tol):
    k, target, weight, gamma, beta, r = _inner_inputs(dtype=dtype)
    W1, b1 = r(2, 3, 8, 32, std=0.5).requires_grad_(), r(2, 3, 32, std=0.5).requires_grad_()
    W2, b2 = r(2, 3, 32, 8, std=0.5).requires_grad_(), r(2, 3, 8, std=0.5).requires_grad_()
    gelu = lambda x: torch.nn.functional.gelu(x, approximate="tanh")  # noqa: E731
    Z2 = gelu(k @ W1 + b1[:, :, None]) @ W2 + b2[:, :, None]
    loss = (0.5 * (_ln(Z2, gamma, beta) - target).pow(2).sum(-1) * weight).sum()
    auto = torch.autograd.grad(loss, [W1, b1, W2, b2])
    hand = ttt_mlp_hand_grad(
        W1.detach(), b1.detach(), W2.detach(), b2.detach(), k, target, weight, gamma, beta, 1e-6
    )
    for h, a in zip(hand, auto):
        assert a.abs().max() > 1e-4
        torch.testing.assert_close(h, a, rtol=tol, atol=tol * a.abs().max())


@pytest.mark.parametrize("cls", [TTTLinear, TTTMLP])
@pytest.mark.parametrize("l2", [False, True])
def test_ttt_layer_autograd_and_hand_paths_agree(cls, l2):
    torch.manual_seed(0)
    cfg = PolicyConfig(d_model=32, n_heads=2, ttt_qk_l2_norm=l2, ttt_base_lr=1.0)
    layer = cls(cfg)
    x = torch.randn(3, 7, 32)
    state = layer.initial_state(3)
    out_a, st_a = layer(x, state)
    layer.inner_grad = "hand"
    out_h, st_h = layer(x, state)
    torch.testing.assert_close(out_h, out_a, rtol=1e-5, atol=1e-6)
    for name, t in st_a.tensors().items():
        torch.testing.assert_close(
            st_h.tensors()[name], t, rtol=1e-5, atol=2e-5 * t.abs().max().item()
        )
        assert not torch.equal(t, state.tensors()[name]), f"{name} did not change"


@pytest.mark.parametrize("cls", [TTTLinear, TTTMLP])
def test_ttt_update_is_invariant_to_token_order(cls):
    torch.manual_seed(1)
    cfg = PolicyConfig(d_model=32, n_heads=2)
    layer = cls(cfg)
    x = torch.randn(2, 9, 32)
    perm = torch.randperm(9)
    state = layer.initial_state(2)
    out, st = layer(x, state)
    out_p, st_p = layer(x[:, perm], state)
    for name, t in st.tensors().items():
        torch.testing.assert_close(st_p.tensors()[name], t, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(out_p, out[:, perm], rtol=1e-5, atol=1e-6)


def test_ttt_inner_step_is_one_gradient_step_at_w_t():
    # ℓ summed with weights η/n decreases after the update (a descent step from W_t).
    torch.manual_seed(2)
    cfg = PolicyConfig(d_model=32, n_heads=2, mixer="ttt_linear", ttt_base_lr=1.0)
    layer = TTTLinear(cfg, inner_grad="hand")
    x = torch.randn(1, 6, 32)
    state = TTTLinearState(torch.randn(1, 2, 16, 16) * 0.3, torch.zeros(1, 2, 16))
    _, new = layer(x, state)
    k = layer.k_proj(x).view(1, 6, 2, 16).transpose(1, 2)
    v = layer.v_proj(x).view(1, 6, 2, 16).transpose(1, 2)
    loss = lambda s: (layer.inner_ln(k @ s.W + s.b[:, :, None]) - (v - k)).pow(2).sum()  # noqa: E731
    assert loss(new) < loss(state)


# ---- flow matching ---------------------------------------------------------------------


def test_tau_sampler_range_and_mean():
    tau = fm.sample_tau((200_000,), torch.Generator().manual_seed(0))
    assert tau.min() >= 0.0 and tau.max() <= 0.999
    # s ~ Beta(1.5, 1): E[s] = 0.6, so E[τ] = 0.999·0.4; P(τ < 0.5) = 1 − 0.5^1.5.
    assert abs(tau.mean().item() - 0.999 * 0.4) < 0.003
    assert abs((tau < 0.999 * 0.5).float().mean().item() - (1 - 0.5**1.5)) < 0.005


def test_interpolation_and_euler_reach_the_data():
    g = torch.Generator().manual_seed(0)
    a, eps = torch.randn(4, 16, 14, generator=g), torch.randn(4, 16, 14, generator=g)
    tau = torch.tensor([0.0, 0.3, 0.7, 1.0])
    x = fm.interpolate(a, eps, tau)
    torch.testing.assert_close(x[0], eps[0])
    torch.testing.assert_close(x[3], a[3])
    u = fm.target_velocity(a, eps)
    # The exact velocity of the straight path carries any x_τ to a in K Euler steps.
    x1 = fm.euler_integrate(lambda x, t: u, eps, 4)
    torch.testing.assert_close(x1, a)
    assert fm.euler_taus(4) == [0.0, 0.25, 0.5, 0.75]


# ---- GDN ----------------------------------------------------------------------------


def test_gdn_closed_form_equals_token_loop():
    from robottt.model.gdn import gated_delta_chunk, gated_delta_sequential
    from robottt.model.layers import l2norm

    g = torch.Generator().manual_seed(0)
    B, nh, n, d = 2, 3, 13, 8
    q = l2norm(torch.randn(B, nh, n, d, generator=g, dtype=torch.float64))
    k = l2norm(torch.randn(B, nh, n, d, generator=g, dtype=torch.float64)).requires_grad_()
    v = torch.randn(B, nh, n, d, generator=g, dtype=torch.float64)
    alpha = (0.5 + 0.5 * torch.rand(B, nh, n, generator=g, dtype=torch.float64)).requires_grad_()
    beta = torch.rand(B, nh, n, generator=g, dtype=torch.float64)
    S0 = torch.randn(B, nh, d, d, generator=g, dtype=torch.float64)
    o_ref, S_ref = gated_delta_sequential(q, k, v, alpha, beta, S0)
    o, S = gated_delta_chunk(q, k, v, alpha, beta, S0)
    torch.testing.assert_close(o, o_ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(S, S_ref, rtol=1e-10, atol=1e-10)
    gr = torch.autograd.grad((o_ref.sum() + S_ref.pow(2).sum()), [k, alpha])
    gc = torch.autograd.grad((o.sum() + S.pow(2).sum()), [k, alpha])
    for a, b in zip(gc, gr):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    # float32, the dtype the model runs in
    o32, S32 = gated_delta_chunk(*(t.detach().float() for t in (q, k, v, alpha, beta, S0)))
    torch.testing.assert_close(o32.double(), o_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(S32.double(), S_ref, rtol=1e-5, atol=1e-5)


def test_gdn_forgets_with_its_decay():
    from robottt.model.gdn import GatedDeltaNet

    torch.manual_seed(0)
    fast = GatedDeltaNet(PolicyConfig(d_model=32, n_heads=2, mixer="gdn", gdn_a_init=[1.0, 16.0]))
    slow = GatedDeltaNet(PolicyConfig(d_model=32, n_heads=2, mixer="gdn"))
    x = torch.randn(1, 21, 32)
    s_fast = fast(x, fast.initial_state(1))[1].S
    s_slow = slow(x, slow.initial_state(1))[1].S
    # After writing, zero input keeps decaying S (α < 1): the fast init forgets much more.
    z = torch.zeros(1, 21, 32)
    kept_fast = fast(z, type(fast.initial_state(1))(s_fast))[1].S.norm() / s_fast.norm()
    kept_slow = slow(z, type(slow.initial_state(1))(s_slow))[1].S.norm() / s_slow.norm()
    assert kept_fast < 0.5 * kept_slow and kept_slow > 0.5
