"""The training recipe: LR schedule, sequence action forcing, TBPTT, loss masks, memory."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from robottt.data.synthetic import cue_memory_dataset
from robottt.data.windows import WindowSampler, normalization_stats, video_imitation_sample
from robottt.model import PolicyConfig, RoboTTTPolicy, tokenize
from robottt.train.batch import n_supervised, to_batch
from robottt.train.cue_memory import CPU_OVERRIDES
from robottt.train.forcing import sample_tau
from robottt.train.loop import draw_batch
from robottt.train.schedule import lr_at
from robottt.train.tbptt import train_window

torch.set_num_threads(1)  # the CI machine is shared: more threads than free cores spin


def _policy(mixer="ttt_mlp", seed=0):
    torch.manual_seed(seed)
    cfg = PolicyConfig.preset("tiny", mixer=mixer, **CPU_OVERRIDES)
    eps, _ = cue_memory_dataset(8, 16, image_size=cfg.image_size)
    return RoboTTTPolicy(cfg, normalization_stats(eps)), eps


def _batch(policy, eps, T, B=2, seed=0, shared=False):
    sampler = WindowSampler(eps, T, policy.cfg.horizon)
    return draw_batch(
        sampler,
        B,
        policy.cfg,
        np.random.default_rng(seed),
        torch.Generator().manual_seed(seed),
        tokenize,
        shared_tau=shared,
    )


# ---- learning-rate schedule


def test_lr_schedule_values():
    kw = dict(base_lr=1e-3, warmup_steps=10, total_steps=110, min_lr_ratio=0.1)
    assert lr_at(0, **kw) == pytest.approx(1e-4)  # warmup starts above 0
    assert lr_at(4, **kw) == pytest.approx(5e-4)
    assert lr_at(9, **kw) == pytest.approx(1e-3)
    assert lr_at(10, **kw) == pytest.approx(1e-3)  # cosine starts at the peak
    assert lr_at(10 + 50, **kw) == pytest.approx(
        1e-4 + 0.5 * 9e-4 * (1 + math.cos(math.pi * 50 / 99))
    )
    assert lr_at(109, **kw) == pytest.approx(1e-4)  # last planned step: the floor
    assert lr_at(500, **kw) == pytest.approx(1e-4)  # past the plan: stays at the floor
    vals = [lr_at(s, **kw) for s in range(10, 110)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))  # monotone decay
    assert lr_at(0, base_lr=1.0, warmup_steps=0, total_steps=1) == 1.0
    with pytest.raises(ValueError, match="total_steps"):
        lr_at(0, base_lr=1.0, warmup_steps=0, total_steps=0)
    with pytest.raises(ValueError, match="min_lr_ratio"):
        lr_at(0, base_lr=1.0, warmup_steps=0, total_steps=5, min_lr_ratio=2.0)


# ---- sequence action forcing


def test_tau_per_step_and_shared():
    g = torch.Generator().manual_seed(0)
    tau = sample_tau(64, 32, shared=False, generator=g)
    assert tau.shape == (64, 32)
    assert all(len(set(row.tolist())) == 32 for row in tau)  # a distinct τ for every step
    assert 0.0 <= float(tau.min()) and float(tau.max()) <= 0.999
    # E[τ] = 0.999·(1 − E[s]), s ~ Beta(1.5, 1): E[s] = 0.6
    assert float(tau.mean()) == pytest.approx(0.999 * 0.4, abs=0.01)
    shared = sample_tau(64, 32, shared=True, generator=g)
    assert (shared == shared[:, :1]).all()  # one τ over the sequence
    assert len(set(shared[:, 0].tolist())) == 64  # but different sequences differ


@pytest.mark.parametrize("shared", [False, True])
def test_trainer_batch_feeds_tau_to_model(shared):
    policy, eps = _policy()
    batch = _batch(policy, eps, T=6, shared=shared)
    distinct = [len(set(row.tolist())) for row in batch["tau"]]
    assert distinct == ([1, 1] if shared else [6, 6])
    _, info, _ = policy(batch, policy.initial_state(2), shared_tau=shared)
    torch.testing.assert_close(info["tau"], batch["tau"])  # the model evaluates at the drawn τ


# ---- TBPTT


def _w0_params(policy):
    return {
        n: p
        for n, p in policy.named_parameters()
        if n.endswith("_0") or n.endswith(".W0") or n.endswith(".b0")
    }


def test_tbptt_cuts_gradient_at_segment_boundary():
    policy, eps = _policy()
    T, S = 8, 4
    batch = _batch(policy, eps, T=T)
    batch["supervise"][:, :S] = False  # only segment 2 has a loss

    def state_grad(segment):
        policy.zero_grad(set_to_none=True)
        b = dict(batch)
        b["state"] = batch["state"].clone().requires_grad_(True)
        train_window(policy, b, segment=segment, n_supervised_total=n_supervised(b))
        return b["state"].grad

    g_tbptt = state_grad(S)
    assert g_tbptt is not None and g_tbptt[:, S:].abs().sum() > 0
    assert g_tbptt[:, :S].abs().max() == 0  # segment 2's loss: zero gradient to segment 1's inputs
    g_full = state_grad(T)
    assert g_full[:, :S].abs().sum() > 0  # without the cut the gradient does reach segment 1


def test_tbptt_w0_gets_gradient_and_loss_is_window_mean():
    policy, eps = _policy()
    batch = _batch(policy, eps, T=8)
    w0 = _w0_params(policy)
    assert sorted(n.rsplit(".", 1)[1] for n in w0) == ["W1_0", "W2_0", "b1_0", "b2_0"]
    res = {}
    for S in (8, 2):
        policy.zero_grad(set_to_none=True)
        res[S] = train_window(policy, batch, segment=S, n_supervised_total=n_supervised(batch))
        for name, p in w0.items():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert res[2]["segments"] == 4 and res[8]["segments"] == 1
    # the same forward, cut differently: the window loss (mean over supervised steps) is equal
    assert res[2]["loss"] == pytest.approx(res[8]["loss"], rel=1e-5)
    _, info, _ = policy(batch, policy.initial_state(2))
    assert res[8]["loss"] == pytest.approx(info["loss"], rel=1e-6)


class _SavedTensorPeak:
    """Peak bytes of tensors held by autograd graphs (saved for backward), deduplicated by
    storage."""

    def __init__(self):
        self.live, self.peak, self.refs = 0, 0, {}

    def _pack(self, t):
        tracker = self

        class Holder:
            def __init__(self, t):
                self.t = t
                self.key = t.untyped_storage().data_ptr()
                n = tracker.refs.get(self.key, (0, t.untyped_storage().nbytes()))
                if n[0] == 0:
                    tracker.live += n[1]
                    tracker.peak = max(tracker.peak, tracker.live)
                tracker.refs[self.key] = (n[0] + 1, n[1])

            def __del__(self):
                c, nb = tracker.refs[self.key]
                if c == 1:
                    del tracker.refs[self.key]
                    tracker.live -= nb
                else:
                    tracker.refs[self.key] = (c - 1, nb)

        return Holder(t)

    def __enter__(self):
        self._ctx = torch.autograd.graph.saved_tensors_hooks(self._pack, lambda h: h.t)
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)


def _graph_peak(T, S, B=2):
    policy, eps = _policy()
    batch = _batch(policy, eps, T=T, B=B)
    with _SavedTensorPeak() as m:
        train_window(policy, batch, segment=S, n_supervised_total=n_supervised(batch))
    return m.peak


def test_tbptt_peak_graph_memory_depends_on_segment_not_window():
    S = 4
    short, long_, no_cut = _graph_peak(S, S), _graph_peak(4 * S, S), _graph_peak(4 * S, 4 * S)
    print(
        f"saved-tensor peak: T=S={S}: {short / 2**20:.2f} MiB, T=4S: {long_ / 2**20:.2f} MiB, "
        f"T=4S without cuts: {no_cut / 2**20:.2f} MiB"
    )
    assert long_ <= 1.15 * short
    assert no_cut >= 3 * short  # the measure does see the graph grow with the segment


_RSS_SCRIPT = (
    r"""
import json, resource, sys, numpy as np, torch
torch.set_num_threads(1)
from robottt.data.synthetic import cue_memory_dataset
from robottt.data.windows import WindowSampler, normalization_stats
from robottt.model import PolicyConfig, RoboTTTPolicy, tokenize
from robottt.train.batch import n_supervised
from robottt.train.loop import draw_batch
from robottt.train.tbptt import train_window
T, S, B = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
torch.manual_seed(0)
cfg = PolicyConfig.preset("tiny", mixer="ttt_mlp")
eps, _ = cue_memory_dataset(4, T, image_size=cfg.image_size)
policy = RoboTTTPolicy(cfg, normalization_stats(eps))
sampler = WindowSampler(eps, T, cfg.horizon)
batch = draw_batch(sampler, B, cfg, np.random.default_rng(0), """
    r"""torch.Generator().manual_seed(0), tokenize, shared_tau=False)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
train_window(policy, batch, segment=S, n_supervised_total=n_supervised(batch))
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"T": T, "S": S, "maxrss_before_kib": before, "maxrss_kib": after}))
"""
)


@pytest.mark.slow
def test_tbptt_process_peak_rss_tiny():
    """Whole-process peak RSS (ru_maxrss), one subprocess per setting, the real tiny preset.

    glibc is told to serve blocks of 64 KiB and more with mmap and to give freed memory
    back, so that the peak RSS follows the live tensors rather than the allocator's cache.
    """
    S, B = 8, 4
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", MALLOC_TRIM_THRESHOLD_="65536")
    out = {}
    for T, seg in ((S, S), (4 * S, S), (4 * S, 4 * S)):
        r = subprocess.run(
            [sys.executable, "-c", _RSS_SCRIPT, str(T), str(seg), str(B)],
            capture_output=True,
            text=True,
            check=True,
            env=env,
        )
        out[(T, seg)] = json.loads(r.stdout.strip().splitlines()[-1])
    for (T, seg), rec in out.items():
        print(
            f"T={T} S={seg}: peak RSS {rec['maxrss_kib'] / 1024:.0f} MiB (before the window "
            f"{rec['maxrss_before_kib'] / 1024:.0f} MiB)"
        )

    def growth(k):
        return out[k]["maxrss_kib"] - out[k]["maxrss_before_kib"]

    assert out[(4 * S, S)]["maxrss_kib"] <= 1.15 * out[(S, S)]["maxrss_kib"]
    # the window's own growth (graph, grads, batch): bounded by S, not T
    assert growth((4 * S, S)) <= 1.35 * growth((S, S))
    # without cuts the graph spans 4S steps: the measure sees it
    assert growth((4 * S, 4 * S)) >= 2 * growth((4 * S, S))


# ---- loss masks


def test_context_only_steps_change_state_but_have_no_loss():
    policy, eps = _policy()
    cfg = policy.cfg
    video, _ = cue_memory_dataset(1, 6, image_size=cfg.image_size, seed=7)
    sample = video_imitation_sample(video[0], eps[0])  # 6 context-only steps, then 16 robot steps
    sampler = WindowSampler([sample], 22, cfg.horizon)
    windows = sampler.sample(1, np.random.default_rng(0))
    batch = to_batch(windows, max_lang_tokens=cfg.max_lang_tokens, tokenize=tokenize)
    g = torch.Generator().manual_seed(0)
    batch["tau"] = torch.rand(1, 22, generator=g)
    batch["noise"] = torch.randn(1, 22, cfg.horizon, cfg.action_dim, generator=g)
    assert n_supervised(batch) == 16

    # the context segment alone: no loss, but the fast weights move away from W0
    ctx = {k: (v[:, :6] if v.dim() >= 2 and k != "lang_tokens" else v) for k, v in batch.items()}
    state0 = policy.initial_state(1)
    loss, info, state = policy(ctx, state0)
    assert info["n_supervised"] == 0 and float(loss.detach()) == 0.0
    assert (state.blocks[0].W1 - state0.blocks[0].W1).abs().max() > 0

    # garbage targets / τ / noise on context-only steps do not change the loss
    loss_a, info_a, _ = policy(batch, policy.initial_state(1))
    junk = dict(batch)
    junk["actions"] = batch["actions"].clone()
    junk["actions"][:, :6] = 1e3
    junk["noise"] = batch["noise"].clone()
    junk["noise"][:, :6] = -5.0
    junk["tau"] = batch["tau"].clone()
    junk["tau"][:, :6] = 0.9
    loss_b, _, _ = policy(junk, policy.initial_state(1))
    assert info_a["n_supervised"] == 16
    assert float(loss_b.detach()) == float(loss_a.detach())
    # but their images reach the later loss through the state
    other = dict(batch)
    other["images"] = batch["images"].clone()
    other["images"][:, :6] = 255 - other["images"][:, :6]
    loss_c, _, _ = policy(other, policy.initial_state(1))
    assert float(loss_c.detach()) != float(loss_a.detach())


def test_dagger_policy_steps_are_context_with_state():
    from robottt.data.episode import SOURCES
    from robottt.data.windows import dagger_sample

    policy, eps = _policy()
    cfg = policy.cfg
    ep = eps[0]
    ep.source[:] = SOURCES.index("policy")
    ep.source[10:] = SOURCES.index("correction")
    sample = dagger_sample(ep)
    windows = WindowSampler([sample], len(sample), cfg.horizon).sample(1, np.random.default_rng(0))
    batch = to_batch(windows, max_lang_tokens=cfg.max_lang_tokens, tokenize=tokenize)
    g = torch.Generator().manual_seed(1)
    batch["tau"] = torch.full(
        (1, len(sample)), 0.9
    )  # near data: the action tokens carry the actions
    batch["noise"] = torch.randn(1, len(sample), cfg.horizon, cfg.action_dim, generator=g)
    assert n_supervised(batch) == len(sample) - 10 and not batch["context_only"].any()
    loss_a, info, _ = policy(batch, policy.initial_state(1))
    assert info["n_supervised"] == len(sample) - 10
    moved = dict(batch)
    moved["actions"] = batch["actions"].clone()
    moved["actions"][:, :10] += 0.5  # the policy's own actions: not targets, but seen as context
    loss_b, _, _ = policy(moved, policy.initial_state(1))
    assert float(loss_b.detach()) != float(loss_a.detach())
