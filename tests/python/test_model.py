"""RoboTTTPolicy: state_dict names (docs/model.md), training segments, inference steps."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from robottt.model import MIXERS, PolicyConfig, RoboTTTPolicy, tokenize_batch  # noqa: E402

torch.set_num_threads(1)
B, T = 2, 4


# The tiny preset narrowed further so that the behaviour tests run in seconds on 2 shared
# cores; the state_dict test also runs on the plain tiny preset.
SHRINK = dict(d_model=64, n_heads=2, horizon=8, image_size=24, max_lang_tokens=16)


def make_policy(mixer="ttt_mlp", seed=0, shrink=True, **kw):
    torch.manual_seed(seed)
    return RoboTTTPolicy(
        PolicyConfig.preset("tiny", mixer=mixer, **{**(SHRINK if shrink else {}), **kw})
    )


def make_batch(cfg, B=B, T=T, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    f = lambda: torch.zeros(B, T, dtype=torch.bool)  # noqa: E731
    batch = dict(
        images=torch.randint(0, 256, (B, T, cfg.n_cams, s, s, 3), generator=g, dtype=torch.uint8),
        state=torch.randn(B, T, cfg.state_dim, generator=g),
        actions=torch.randn(B, T, cfg.horizon, cfg.action_dim, generator=g),
        lang_tokens=tokenize_batch(
            ["put the red cube in the box", "wave"][:B] + ["x"] * max(0, B - 2), cfg.max_lang_tokens
        ),
        is_first=f(),
        context_only=f(),
        supervise=~f(),
        valid=~f(),
        tau=torch.rand(B, T, generator=g),
        noise=torch.randn(B, T, cfg.horizon, cfg.action_dim, generator=g),
    )
    batch["is_first"][:, 0] = True
    return batch


def flat(state, index=0):
    return state.to_flat_dict(index)


def assert_states_close(a, b, tol=1e-5):
    assert a.keys() == b.keys()
    for k in a:
        if a[k].dtype == torch.uint8:
            assert torch.equal(a[k], b[k]), k
        else:
            torch.testing.assert_close(a[k], b[k], rtol=tol, atol=tol, msg=k)


# ---- state_dict names: the list of docs/model.md ------------------------------------


def expected_state_dict(cfg):
    D, nh, d, r = cfg.d_model, cfg.n_heads, cfg.head_dim, cfg.mlp_ratio
    P, S, A, H, R = cfg.patch_size, cfg.state_dim, cfg.action_dim, cfg.horizon, cfg.n_registers
    e = {}

    def lin(name, out, inp, bias=True):
        e[f"{name}.weight"] = (out, inp)
        if bias:
            e[f"{name}.bias"] = (out,)

    def ln(name, dim=D):
        e[f"{name}.weight"] = (dim,)
        e[f"{name}.bias"] = (dim,)

    def attn(name, bias=True):
        for p in ("q_proj", "k_proj", "v_proj", "o_proj"):
            lin(f"{name}.{p}", D, D, bias)

    lin("vl.patch_embed", D, 3 * P * P)
    e["vl.cam_pos"] = (cfg.n_cams, D)
    e["vl.patch_pos"] = (cfg.n_patches, D)
    if cfg.hist_frames > 0:
        e["vl.hist_pos"] = (cfg.hist_frames + 1, D)
    e["vl.lang_embed.weight"] = (257, D)
    e["vl.lang_pos"] = (cfg.max_lang_tokens, D)
    for i in range(cfg.vl_layers):
        p = f"vl.layers.{i}"
        ln(f"{p}.norm1")
        attn(f"{p}.attn")
        ln(f"{p}.norm2")
        lin(f"{p}.mlp.fc1", r * D, D)
        lin(f"{p}.mlp.fc2", D, r * D)
    ln("vl.norm_out")
    lin("head.time_mlp.fc1", D, D)
    lin("head.time_mlp.fc2", D, D)
    lin("head.state_mlp.fc1", D, S)
    lin("head.state_mlp.fc2", D, D)
    e["head.no_state"] = (D,)
    e["head.registers"] = (R, D)
    lin("head.action_in.fc1", D, A)
    lin("head.action_in.fc2", D, 2 * D)
    lin("head.action_in.fc3", D, D)
    e["head.action_pos"] = (H, D)
    e["head.no_action"] = (D,)
    for i in range(cfg.dit_blocks):
        p = f"head.blocks.{i}"
        lin(f"{p}.adaln", 6 * D, D)
        attn(f"{p}.self_attn")
        attn(f"{p}.cross_attn")
        lin(f"{p}.ffn.fc1", r * D, D)
        lin(f"{p}.ffn.fc2", D, r * D)
        if cfg.mixer == "none":
            continue
        ln(f"{p}.temporal_norm")
        e[f"{p}.gate_alpha"] = (D,)
        t = f"{p}.temporal"
        for q in ("q_proj", "k_proj", "v_proj"):
            lin(f"{t}.{q}", D, D, bias=False)
        if cfg.mixer in ("ttt_linear", "ttt_mlp"):
            lin(f"{t}.lr_proj", nh, D)
            e[f"{t}.ttt_norm.weight"] = (nh, d)
            e[f"{t}.ttt_norm.bias"] = (nh, d)
            if cfg.mixer == "ttt_linear":
                e[f"{t}.W0"], e[f"{t}.b0"] = (nh, d, d), (nh, d)
            else:
                e[f"{t}.W1_0"], e[f"{t}.b1_0"] = (nh, d, 4 * d), (nh, 4 * d)
                e[f"{t}.W2_0"], e[f"{t}.b2_0"] = (nh, 4 * d, d), (nh, d)
            ln(f"{t}.post_norm")
            if cfg.ttt_use_gate:
                lin(f"{t}.g_proj", D, D, bias=False)
        elif cfg.mixer == "gdn":
            lin(f"{t}.a_proj", nh, D, bias=False)
            e[f"{t}.dt_bias"], e[f"{t}.A_log"] = (nh,), (nh,)
            lin(f"{t}.b_proj", nh, D, bias=False)
            lin(f"{t}.g_proj", D, D, bias=False)
            e[f"{t}.o_norm.weight"] = (d,)
        lin(f"{t}.o_proj", D, D, bias=False)
    lin("head.final_adaln", 2 * D, D)
    lin("head.action_out", A, D)
    return e


@pytest.mark.parametrize("mixer", MIXERS)
@pytest.mark.parametrize("extra", [{}, {"hist_frames": 2, "ttt_use_gate": False}])
@pytest.mark.parametrize("shrink", [False, True])
def test_state_dict_names_and_shapes_match_model_md(mixer, extra, shrink):
    p = make_policy(mixer, shrink=shrink, **extra)
    got = {k: tuple(v.shape) for k, v in p.state_dict().items()}
    want = expected_state_dict(p.cfg)
    assert sorted(set(got) - set(want)) == [] and sorted(set(want) - set(got)) == []
    assert got == want
    assert all(v.dtype == torch.float32 for v in p.state_dict().values())


def test_normalization_is_not_in_state_dict_but_exposed():
    cfg = PolicyConfig()
    norm = {
        "state": {"mean": [1.0] * 14, "std": [2.0] * 14},
        "action": {"mean": [0.5] * 14, "std": [3.0] * 14},
    }
    p = RoboTTTPolicy(cfg, normalization=norm)
    assert not any("mean" in k or "std" in k for k in p.state_dict())
    assert p.normalization == norm
    bad = {
        "state": {"mean": [0.0] * 3, "std": [1.0] * 14},
        "action": {"mean": [0.0] * 14, "std": [0.0] * 14},
    }
    with pytest.raises(ValueError) as e:
        RoboTTTPolicy(cfg, normalization=bad)
    assert "['state']['mean']" in str(e.value) and "['action']['std']" in str(e.value)


# ---- training -----------------------------------------------------------------------


@pytest.mark.parametrize("mixer", MIXERS)
def test_forward_backward_every_mixer(mixer):
    p = make_policy(mixer, hist_frames=1)
    batch = make_batch(p.cfg)
    batch.pop("tau"), batch.pop("noise")
    batch["context_only"][0, 1] = True
    batch["supervise"][1, 2] = False
    batch["valid"][1, 3] = False
    loss, info, state = p(batch)
    assert torch.isfinite(loss) and info["loss"] == pytest.approx(loss.item())
    assert info["n_supervised"] == B * T - 3
    loss.backward()
    grads = {k: v.grad for k, v in p.named_parameters()}
    assert all(torch.isfinite(g).all() for g in grads.values() if g is not None)
    # Only the context-only embeddings may lack a gradient, and here there is a context step.
    assert [k for k, g in grads.items() if g is None] == []
    assert grads["head.action_out.weight"].abs().sum() > 0
    if mixer != "none":
        assert grads["head.blocks.0.temporal.o_proj.weight"].abs().sum() > 0
        assert grads["head.blocks.0.gate_alpha"].abs().sum() > 0
    # The state detaches at a TBPTT boundary and carries into the next segment.
    state = state.detach()
    batch2 = make_batch(p.cfg, seed=1)
    batch2["is_first"][:] = False
    loss2, _, _ = p(batch2, state)
    loss2.backward()
    assert torch.isfinite(loss2)


@pytest.mark.parametrize("mixer", ["ttt_mlp", "ttt_linear"])
def test_initial_fast_weights_get_gradients(mixer):
    p = make_policy(mixer)
    loss, _, state = p(make_batch(p.cfg))
    loss.backward()
    names = ["W0", "b0"] if mixer == "ttt_linear" else ["W1_0", "b1_0", "W2_0", "b2_0"]
    for i in range(p.cfg.dit_blocks):
        for n in names:
            g = p.get_parameter(f"head.blocks.{i}.temporal.{n}").grad
            assert g is not None and g.abs().sum() > 0, n
    # ... and the projections through the gradient of the inner gradient.
    assert p.get_parameter("head.blocks.0.temporal.k_proj.weight").grad.abs().sum() > 0
    assert p.get_parameter("head.blocks.0.temporal.ttt_norm.weight").grad.abs().sum() > 0


@pytest.mark.parametrize("mixer", MIXERS)
def test_context_only_steps_advance_state_without_loss(mixer):
    p = make_policy(mixer)
    batch = make_batch(p.cfg, T=3)
    batch["context_only"][:, :2] = True
    batch["actions"].requires_grad_(True)
    loss, info, state = p(batch)
    assert info["n_supervised"] == B
    loss.backward()
    g = batch["actions"].grad
    assert g[:, :2].abs().max() == 0 and g[:, 2].abs().max() > 0
    # Two context-only steps alone change the state.
    ctx = {k: v[:, :2] if k != "lang_tokens" else v for k, v in make_batch(p.cfg, T=3).items()}
    ctx["context_only"][:] = True
    loss0, info0, s = p(ctx)
    assert info0["n_supervised"] == 0 and loss0.item() == 0.0
    if mixer != "none":
        init, after = flat(p.initial_state(B)), flat(s)
        assert any(not torch.equal(init[k], after[k]) for k in init)
        if mixer == "kv_attention":
            assert after["head.blocks.0.temporal.k_cache"].shape[1] == 2 * p.cfg.n_tokens


def test_unsupervised_policy_steps_keep_their_action_tokens():
    # supervise=False without context_only (a DAgger policy step): no loss of its own, but its
    # action tokens feed the state, so a later supervised step's loss depends on them.
    p = make_policy("ttt_linear")
    batch = make_batch(p.cfg, T=3)
    batch["supervise"][:, :2] = False
    batch["actions"].requires_grad_(True)
    loss, info, _ = p(batch)
    loss.backward()
    assert info["n_supervised"] == B and batch["actions"].grad[:, :2].abs().max() > 0


@pytest.mark.parametrize("mixer", MIXERS)
def test_is_first_inside_a_segment_resets(mixer):
    p = make_policy(mixer, hist_frames=1)
    batch = make_batch(p.cfg, T=5)
    batch["is_first"][0, 2] = True
    _, info, state = p(batch)
    tail = {k: (v[:, 2:] if k != "lang_tokens" else v) for k, v in batch.items()}
    tail["is_first"][:, 0] = True
    _, info_tail, state_tail = p(tail)
    torch.testing.assert_close(
        info["per_step_mse"][0, 2:], info_tail["per_step_mse"][0], rtol=1e-5, atol=1e-6
    )
    assert_states_close(flat(state, 0), flat(state_tail, 0))
    # Sequence 1 did not reset: its tail differs from a fresh start (unless there is no memory).
    if mixer != "none":
        assert not torch.allclose(
            info["per_step_mse"][1, 2:], info_tail["per_step_mse"][1], rtol=1e-4
        )


@pytest.mark.parametrize("mixer", ["ttt_mlp", "gdn", "kv_attention"])
def test_padding_steps_do_not_advance_the_state(mixer):
    p = make_policy(mixer, hist_frames=1)
    batch = make_batch(p.cfg, B=1, T=4)
    batch["valid"][0, 3] = False
    loss, info, state = p(batch)
    loss.backward()
    grads = {k: v.grad.clone() for k, v in p.named_parameters() if v.grad is not None}
    p.zero_grad()
    short = {k: (v[:, :3] if k != "lang_tokens" else v) for k, v in batch.items()}
    loss_s, info_s, state_s = p(short)
    loss_s.backward()
    assert info["n_supervised"] == 3
    assert info["loss"] == pytest.approx(info_s["loss"], rel=1e-5)
    assert_states_close(flat(state), flat(state_s))
    for k, g in grads.items():  # a padding step adds nothing to any gradient
        torch.testing.assert_close(
            g, dict(p.named_parameters())[k].grad, rtol=1e-5, atol=1e-7, msg=k
        )


def test_shared_tau_draws_one_tau_per_sequence():
    p = make_policy("none")
    batch = make_batch(p.cfg)
    batch.pop("tau")
    _, info, _ = p(batch, shared_tau=True)
    tau = info["tau"]
    assert torch.all(tau == tau[:, :1]) and tau[0, 0] != tau[1, 0]
    _, info, _ = p(batch)
    assert len(set(info["tau"].flatten().tolist())) == B * T


def test_fast_weights_stay_float32_under_bf16_autocast():
    p = make_policy("ttt_mlp")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _, state = p(make_batch(p.cfg, T=2))
    assert torch.isfinite(loss)
    assert all(v.dtype == torch.float32 for v in flat(state).values())


def test_batch_errors_name_the_fields():
    p = make_policy("none")
    batch = make_batch(p.cfg)
    batch["images"] = batch["images"][..., :2]
    batch["valid"] = batch["valid"].float()
    del batch["supervise"]
    with pytest.raises(ValueError, match="supervise"):
        p(batch)
    batch["supervise"] = batch["is_first"].clone()
    with pytest.raises(ValueError) as e:
        p(batch)
    assert "images" in str(e.value) and "valid" in str(e.value)


# ---- inference ----------------------------------------------------------------------


def obs_at(batch, t, b=0, instruction="put the red cube in the box", noise=True):
    o = {
        "images": batch["images"][b, t].numpy(),
        "state": batch["state"][b, t].numpy(),
        "instruction": instruction,
        "is_first": bool(batch["is_first"][b, t]),
    }
    if noise:
        o["noise"] = batch["noise"][b, t].numpy()
    return o


@pytest.mark.parametrize("mixer", MIXERS)
def test_inference_with_one_euler_step_matches_training_at_tau_zero(mixer):
    # With K = 1 the single evaluation is at τ = 0 on x = ε, which is what a training step at
    # τ = 0 sees: same state path (hand gradient vs autograd, batched VL vs per step) and
    # v = chunk − ε, so the training MSE against a equals mean((chunk − a)²).
    p = make_policy(mixer, hist_frames=1, num_inference_steps=1)
    batch = make_batch(p.cfg, B=1, T=3)
    batch["tau"][:] = 0.0
    batch["context_only"][0, 1] = True
    _, info, state = p(batch)
    p.reset()
    for t in range(3):
        if batch["context_only"][0, t]:
            p.observe_context(obs_at(batch, t))
            continue
        chunk = p.step(obs_at(batch, t))
        mse = ((torch.from_numpy(chunk) - batch["actions"][0, t]) ** 2).mean()
        assert mse.item() == pytest.approx(info["per_step_mse"][0, t].item(), rel=1e-4)
    assert_states_close(flat(p.inference_state), flat(state), tol=1e-4)


@pytest.mark.parametrize("mixer", ["ttt_mlp", "ttt_linear", "gdn", "kv_attention"])
def test_step_evaluations_share_w_t_and_the_last_one_advances(mixer):
    p = make_policy(mixer)
    batch = make_batch(p.cfg, B=1, T=2)
    p.reset()
    p.step(obs_at(batch, 0))
    w_t = p.inference_state
    chunk, trace = p.predict_chunk(obs_at(batch, 1), trace=True)
    K = p.cfg.num_inference_steps
    assert chunk.shape == (p.cfg.horizon, p.cfg.action_dim) and len(trace) == K
    after = flat(p.inference_state)
    # The kept state is the last evaluation's, bit for bit.
    for blk, rec in zip(p.inference_state.blocks, trace[-1][2]):
        for name, t in blk.tensors().items():
            assert torch.equal(t, rec.tensors()[name]), name
    # Each evaluation started from W_t: redo evaluation k from W_t and compare its state.
    with torch.no_grad():
        o = p._obs_tensors(obs_at(batch, 1), context_only=False)
        frames, _ = p.frames_with_history(o["images"], w_t.history, w_t.history_valid)
        cross_kv_in, key_mask = p.vl(frames, o["lang"])
        cross = p.head.cross_kv(cross_kv_in)
        q = p.normalize_state(o["state"])
        for tau_k, x, states in trace:
            tau = torch.full((1,), tau_k)
            toks = p.head.embed_tokens(q, x, tau, torch.zeros(1, dtype=torch.bool))
            _, redo = p.head.evaluate(toks, p.head.embed_time(tau), cross, key_mask, w_t.blocks)
            for a, r in zip(redo, states):
                for name, t in a.tensors().items():
                    torch.testing.assert_close(t, r.tensors()[name], rtol=1e-6, atol=1e-7)
    # Evaluations differ from each other (each reads its own x_τ, τ).
    first, second = trace[0][2][0].tensors(), trace[1][2][0].tensors()
    name = next(iter(first))
    assert not torch.allclose(first[name], second[name])
    # Once per step: the step count, and the KV cache grows by n, not K·n.
    assert int(p.inference_state.steps[0]) == 2
    if mixer == "kv_attention":
        assert after["head.blocks.0.temporal.k_cache"].shape[1] == 2 * p.cfg.n_tokens


@pytest.mark.parametrize("mixer", ["ttt_mlp", "ttt_linear", "gdn", "kv_attention"])
def test_state_advance_first_carries_the_noise_evaluation_and_no_ground_truth(mixer):
    """state_advance = "first": inference keeps the τ = 0 evaluation's state; training
    carries the state of an extra τ = 0 evaluation on noise0, the same state inference
    reaches with x_0 = noise0, whatever the actions (the ground truth never enters it)."""
    p = make_policy(mixer, state_advance="first", hist_frames=1)
    batch = make_batch(p.cfg, B=1, T=4)
    batch["context_only"][0, 2] = True
    batch["noise0"] = batch["noise"].clone()
    _, info, state = p(batch)
    assert info["n_supervised"] == 3
    other = dict(batch, actions=batch["actions"] * 3.0 + 1.0, tau=batch["tau"].flip(1))
    _, _, state_other = p(other)
    assert_states_close(flat(state), flat(state_other), tol=0)  # no trace of a or τ in the state
    p.reset()
    for t in range(4):
        if batch["context_only"][0, t]:
            p.observe_context(obs_at(batch, t))
        else:
            chunk, trace = p.predict_chunk(obs_at(batch, t), trace=True)
            for blk, rec in zip(p.inference_state.blocks, trace[0][2]):  # the first evaluation's
                for name, x in blk.tensors().items():
                    assert torch.equal(x, rec.tensors()[name]), name
    assert_states_close(flat(p.inference_state), flat(state), tol=1e-4)
    # With "last" the training state does depend on the noised ground truth.
    q = make_policy(mixer, hist_frames=1)
    _, _, a = q(batch)
    _, _, b = q(other)
    assert any(
        not torch.allclose(x, flat(b)[k]) for k, x in flat(a).items() if x.dtype != torch.uint8
    )
    with pytest.raises(ValueError, match="state_advance"):
        PolicyConfig.preset("tiny", state_advance="middle")


@pytest.mark.parametrize("mixer", ["ttt_mlp", "ttt_linear", "gdn", "kv_attention"])
def test_state_advance_first_one_pass_equals_two_evaluations(mixer):
    """The loss and τ = 0 evaluations of a step run as one pass over a doubled batch: the
    loss, every gradient and the carried state equal those of two evaluations one after
    the other, with a reset, a padding step and a context-only step in the window."""
    B_, T_ = 3, 5
    results = []
    for one_pass in (True, False):
        p = make_policy(mixer, state_advance="first", hist_frames=1)
        p.pair_in_one_pass = one_pass
        batch = make_batch(p.cfg, B=B_, T=T_)
        batch["noise0"] = torch.randn(
            batch["noise"].shape, generator=torch.Generator().manual_seed(7)
        )
        batch["is_first"][1, 3] = True
        batch["valid"][2, 4] = False
        batch["context_only"][0, 2] = True
        loss, info, state = p(batch)
        loss.backward()
        grads = {k: v.grad.clone() for k, v in p.named_parameters() if v.grad is not None}
        results.append((float(loss.detach()), info["per_step_mse"], state, grads))
    (l1, m1, s1, g1), (l2, m2, s2, g2) = results
    assert l1 == pytest.approx(l2, rel=1e-6)
    torch.testing.assert_close(m1, m2, rtol=1e-5, atol=1e-7)
    for i in range(B_):
        assert_states_close(flat(s1, i), flat(s2, i), tol=1e-5)
    assert g1.keys() == g2.keys() and len(g1) > 0
    for k in g1:
        torch.testing.assert_close(g1[k], g2[k], rtol=1e-4, atol=1e-6, msg=k)


@pytest.mark.parametrize("mixer", ["ttt_mlp", "gdn"])
def test_state_advance_first_runs_one_evaluation_on_all_context_steps(mixer):
    """Where every sequence of the batch is context-only (a watched cue and delay), the
    loss and τ = 0 evaluations agree, so one is run: the loss, every gradient and the
    carried state equal those of the doubled pass."""
    results = []
    for single in (True, False):
        p = make_policy(mixer, state_advance="first")
        p.single_pass_on_context = single
        batch = make_batch(p.cfg, B=3, T=5)
        batch["context_only"][:, :3] = True  # steps 0-2 for all: one evaluation each
        batch["context_only"][1, 3] = True  # step 3 for one sequence only: doubled
        loss, info, state = p(batch)
        loss.backward()
        grads = {k: v.grad.clone() for k, v in p.named_parameters() if v.grad is not None}
        results.append((float(loss.detach()), state, grads))
    (l1, s1, g1), (l2, s2, g2) = results
    assert l1 == pytest.approx(l2, rel=1e-6)
    for i in range(3):
        assert_states_close(flat(s1, i), flat(s2, i), tol=1e-5)
    assert g1.keys() == g2.keys() and len(g1) > 0
    for k in g1:
        torch.testing.assert_close(g1[k], g2[k], rtol=1e-4, atol=1e-6, msg=k)


def test_compiled_head_trains_like_the_eager_one():
    """``compile_head`` (torch.compile of the per-step evaluation, hand inner gradient) gives
    the loss and gradients of the eager policy; it refuses the autograd inner gradient."""
    batch = None
    out = {}
    for compiled in (False, True):
        torch.manual_seed(0)
        cfg = PolicyConfig.preset("tiny", mixer="ttt_mlp", state_advance="first", **SHRINK)
        p = RoboTTTPolicy(cfg, inner_grad="hand")
        if compiled:
            p.compile_head()
        batch = batch or make_batch(cfg, B=2, T=3)
        loss, _, state = p(batch)
        loss.backward()
        out[compiled] = (
            float(loss.detach()),
            {k: v.grad.clone() for k, v in p.named_parameters() if v.grad is not None},
            flat(state),
        )
    assert out[True][0] == pytest.approx(out[False][0], rel=1e-5)
    for k, g in out[False][1].items():
        torch.testing.assert_close(out[True][1][k], g, rtol=1e-3, atol=1e-5, msg=k)
    assert_states_close(out[True][2], out[False][2], tol=1e-4)
    with pytest.raises(ValueError, match="inner_grad"):
        make_policy("ttt_mlp").compile_head()


def test_a_failing_compiled_head_falls_back_to_eager_with_a_warning():
    torch.manual_seed(0)
    cfg = PolicyConfig.preset("tiny", mixer="ttt_linear", **SHRINK)
    p = RoboTTTPolicy(cfg, inner_grad="hand")
    batch = make_batch(cfg, B=1, T=2)
    ref, _, _ = p(batch)

    def broken(*args):
        raise RuntimeError("no C++ compiler found")

    p._compiled_evaluate = broken
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler found.*running eagerly"):
        loss, _, _ = p(batch)
    assert float(loss.detach()) == float(ref.detach()) and p._compiled_evaluate is None


def test_step_returns_physical_units():
    cfg = PolicyConfig.preset("tiny", **SHRINK)
    mean, std = np.linspace(-1, 1, 14), np.linspace(0.5, 2, 14)
    norm = {
        "state": {"mean": [0.0] * 14, "std": [1.0] * 14},
        "action": {"mean": mean.tolist(), "std": std.tolist()},
    }
    torch.manual_seed(0)
    p_phys = RoboTTTPolicy(cfg, normalization=norm)
    p_id = RoboTTTPolicy(cfg)
    p_id.load_state_dict(p_phys.state_dict())
    batch = make_batch(cfg, B=1, T=2)
    for t in range(2):
        a = p_phys.step(obs_at(batch, t))
        b = p_id.step(obs_at(batch, t))
        assert a.shape == (cfg.horizon, 14) and a.dtype == np.float32
        np.testing.assert_allclose(a, b * std + mean, rtol=1e-5, atol=1e-5)
    assert not np.allclose(a, b)


def test_reset_and_is_first_restart_the_episode():
    p = make_policy("ttt_mlp")
    batch = make_batch(p.cfg, B=1, T=3)
    first = p.step(obs_at(batch, 0))
    p.step(obs_at(batch, 1))
    p.reset()
    np.testing.assert_array_equal(p.step(obs_at(batch, 0)), first)
    p.step(obs_at(batch, 1))
    np.testing.assert_array_equal(p.step(obs_at(batch, 0)), first)  # is_first = True
    o = obs_at(batch, 0)
    o["is_first"] = False
    assert not np.array_equal(p.step(o), first)


def test_state_export_round_trips():
    p = make_policy("ttt_mlp", hist_frames=1)
    batch = make_batch(p.cfg, B=1, T=3)
    p.step(obs_at(batch, 0))
    snap = p.inference_state.to_flat_dict()
    assert set(snap) == {
        f"head.blocks.{i}.temporal.{n}" for i in range(2) for n in ("W1", "b1", "W2", "b2")
    } | {"vl.history"}
    c = p.cfg
    assert snap["head.blocks.0.temporal.W1"].shape == (c.n_heads, c.head_dim, 4 * c.head_dim)
    assert snap["vl.history"].shape == (1, 1, c.image_size, c.image_size, 3)
    assert snap["vl.history"].dtype == torch.uint8
    a = p.step(obs_at(batch, 1))
    p.reset()
    p.inference_state = p.initial_state(1).load_flat_dict(snap)
    np.testing.assert_allclose(p.step(obs_at(batch, 1)), a, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="missing"):
        p.initial_state(1).load_flat_dict({})


def test_obs_errors_name_the_fields():
    p = make_policy("none")
    with pytest.raises(ValueError) as e:
        p.step(
            {"images": np.zeros((1, 32, 32, 3), np.uint8), "state": np.zeros(3), "instruction": "x"}
        )
    assert "images" in str(e.value) and "state" in str(e.value)
    with pytest.raises(ValueError, match="instruction"):
        p.step({"images": np.zeros((1, 24, 24, 3), np.uint8), "state": np.zeros(14)})
