"""robottt.rollout: chunk execution, success accounting against scripted policies, results JSON."""

import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
torch = pytest.importorskip("torch")
torch.set_num_threads(1)

# robottt is imported only after MUJOCO_GL is set (MuJoCo reads it on import) and torch
# was found (the whole module is skipped without it), hence the noqa: E402 below.
from robottt.data import SOURCES  # noqa: E402
from robottt.rollout import (  # noqa: E402
    ChunkExecutor,
    DriverUnavailable,
    evaluate,
    format_table,
    make_driver,
    resolve_engine,
    run_episode,
    summarize,
    write_results,
)
from robottt.rollout.drivers import engine_policy_class  # noqa: E402
from robottt.rollout.evaluate import RESULT_KEYS, leak_warning  # noqa: E402
from robottt.sim import make  # noqa: E402
from robottt.sim.expert import Expert  # noqa: E402

FAST = {"n_targets": 4, "cue_steps": 3, "delay_steps": 3}


# ---- chunk execution -------------------------------------------------------------------------


def test_chunk_executor_executes_n_then_replans():
    ex = ChunkExecutor(execute=3, horizon=5)
    sent = []
    for t in range(8):
        chunk = (
            np.arange(5, dtype=np.float32)[:, None] + 100 * t
        )  # row k of the chunk made at t: 100 t + k
        sent.append(float(ex.offer(chunk)[0]))
    # Adopted at t = 0, 3, 6; in between the adopted chunk's next element goes out.
    assert sent == [0, 1, 2, 300, 301, 302, 600, 601]
    assert ex.replans == 3
    ex.reset()
    assert ex.due and float(ex.offer(np.full((5, 1), 7.0))[0]) == 7.0


def test_chunk_executor_receding_horizon_and_bounds():
    ex = ChunkExecutor(execute=1, horizon=4)
    assert [float(ex.offer(np.full((4, 2), t))[0]) for t in range(4)] == [0, 1, 2, 3]
    assert ex.replans == 4
    with pytest.raises(ValueError, match="execute must be in"):
        ChunkExecutor(execute=0, horizon=4)
    with pytest.raises(ValueError, match="execute must be in"):
        ChunkExecutor(execute=5, horizon=4)
    with pytest.raises(ValueError, match="chunk must be"):
        ChunkExecutor(execute=2, horizon=4).offer(np.zeros((3, 2)))


# ---- scripted drivers on the real station ---------------------------------------------------


class ScriptedDriver:
    """Plans H copies of a scripted policy's action for the current state of ``env``."""

    horizon = 4

    def __init__(self, env, wrong=False):
        self.env, self.expert = env, Expert(wrong=wrong)
        self.resets = self.steps = 0

    def reset(self):
        self.resets += 1

    def step(self, obs):
        self.steps += 1
        return np.repeat(self.expert.act(self.env)[None].astype(np.float32), self.horizon, 0)

    def observe_context(self, obs):
        raise AssertionError("no context-only frames in the plain task")


class MarkerDriver:
    """Chunks whose rows are distinct, recognisable joint targets (home + small offsets)."""

    horizon = 4

    def __init__(self):
        from robottt.sim import yam

        self.home = yam.home_action().astype(np.float32)
        self.t = 0

    def reset(self):
        self.t = 0

    def step(self, obs):
        chunk = np.repeat(self.home[None], self.horizon, 0)
        chunk[:, 0] += 0.01 * self.t + 0.001 * np.arange(
            self.horizon
        )  # left joint 1: 0.01 t + 0.001 k
        self.t += 1
        return chunk

    def observe_context(self, obs):
        raise AssertionError


@pytest.fixture(scope="module")
def env():
    e = make("reach-cued", seed=0, cameras=("top",), image_size=48, render=False, **FAST)
    yield e
    e.close()


def test_scripted_expert_succeeds_and_is_accounted(env):
    drv = ScriptedDriver(env)
    results = []
    for seed in (5, 6):
        ep, res = run_episode(env, drv, seed, execute=1)
        assert res.success and ep.success and res.stages_completed == 1 == res.n_subgoals
        assert res.failure == "" and res.length == len(ep) < env.max_steps
        assert res.cue == env.layout.cue
        assert res.replans == res.length  # execute 1: a re-plan every step
        assert ep.action_chunk.shape == (len(ep), 4, 14)
        assert not ep.supervise.any() and ep.is_first[0] and not ep.is_first[1:].any()
        results.append(res)
    assert drv.resets == 2 and drv.steps == sum(r.length for r in results)
    s = summarize(results)
    assert s["success_rate"] == 1.0 and s["successes"] == 2 and s["stages_mean"] == 1.0


def test_wrong_pad_policy_fails_with_reason(env):
    ep, res = run_episode(env, ScriptedDriver(env, wrong=True), 5, execute=1)
    assert not res.success and res.stages_completed == 0
    assert "touched pad" in res.failure
    s = summarize([res, run_episode(env, ScriptedDriver(env), 6, execute=1)[1]])
    assert s["success_rate"] == 0.5 and s["successes"] == 1 and s["stages_mean"] == 0.5


class HoldDriver(MarkerDriver):
    """Always plans the home pose: a policy that does nothing."""

    def step(self, obs):
        self.t += 1
        return np.repeat(self.home[None], self.horizon, 0)


def test_handover_at_removal_runs_the_expert_then_the_policy():
    """``handover="removal"``: the expert acts (and places a part, which is taken out), the
    policy is stepped all along and acts from the removal on; ``reinstalled`` says whether
    the removed part is back in its socket at the end."""
    kw = dict(k=2, far_prob=0.0, layout_seed=2, on_steps=2, off_steps=1, delay_steps=2)
    e = make("assemble", seed=0, cameras=("top",), image_size=32, render=False, perturb=True, **kw)
    try:
        hold = HoldDriver()
        ep, res = run_episode(e, hold, 4, execute=2, handover="removal")
        h = res.handover_step
        assert h is not None and 0 < h < len(ep)
        assert hold.t == len(ep)  # stepped at every step, the expert's prefix included
        assert (ep.source[:h] == SOURCES.index("expert")).all()
        assert (ep.source[h:] == SOURCES.index("policy")).all()
        assert res.reinstalled is False and not res.success
        np.testing.assert_allclose(ep.action[-1], hold.home, atol=1e-6)  # the policy held
        ep2, res2 = run_episode(e, ScriptedDriver(e), 4, execute=1, handover="removal")
        assert res2.handover_step == h and res2.reinstalled is True and res2.success
        _, plain = run_episode(e, ScriptedDriver(e), 4, execute=1)
        assert plain.handover_step is None and plain.reinstalled is None
        with pytest.raises(ValueError, match="unknown handover 'later'"):
            run_episode(e, hold, 4, handover="later")
    finally:
        e.close()


def test_dagger_rollout_records_the_corrections_and_detect_mode_only_counts():
    """With the corrector (``dagger``) a wrong policy is taken over: those steps are
    recorded as ``correction`` and supervised, the rest ``policy``. With ``"detect"`` the
    same rule only counts: the wrong policy is never taken over and fails."""
    kw = dict(FAST, layout_seed=3)
    for mode in (True, "detect"):
        e = make(
            "reach-cued", seed=0, cameras=("top",), image_size=32, render=False, dagger=mode, **kw
        )
        try:
            drv = ScriptedDriver(e, wrong=True)
            ep, res = run_episode(e, drv, 5, execute=1)
        finally:
            e.close()
        corr = ep.source == SOURCES.index("correction")
        if mode is True:
            assert res.corrected_steps == corr.sum() > 0 and res.success
            np.testing.assert_array_equal(ep.supervise, corr)
            assert (ep.source[~corr] == SOURCES.index("policy")).all()
        else:
            assert not corr.any() and not ep.supervise.any()
            assert res.detections >= 1 and not res.success
    with pytest.raises(ValueError, match="dagger must be"):
        make("reach-cued", seed=0, render=False, dagger="sometimes")


def test_run_episode_applies_the_adopted_chunk_and_times_every_step(env):
    ticks = iter(range(0, 10_000, 1))

    def clock():
        return next(ticks) * 1e-3  # every call 1 ms later: each policy call "takes" 1 ms

    ep, res = run_episode(env, MarkerDriver(), 3, execute=3, clock=clock)
    home = MarkerDriver().home[0]
    t = np.arange(len(ep))
    plan_t, k = (t // 3) * 3, t % 3
    # The adopted chunk's rows are applied once the go lamp is on; before it the station's
    # interlock holds the arms at home (the chunks are adopted and logged all the same).
    wait = FAST["cue_steps"] + FAST["delay_steps"]
    expected = np.where(t < wait, home, home + 0.01 * plan_t + 0.001 * k)
    np.testing.assert_allclose(ep.action[:, 0], expected, atol=1e-6)
    # Every step's own chunk is logged, also between re-plans.
    np.testing.assert_allclose(ep.action_chunk[:, 0, 0], home + 0.01 * t, atol=1e-6)
    assert res.latency_ms == pytest.approx([1.0] * len(ep))
    assert res.replans == -(-len(ep) // 3)
    assert not res.success and res.length == env.max_steps  # it never touches a pad: timeout


# ---- drivers, evaluate, results JSON -------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from robottt.export import save_policy
    from robottt.model import PolicyConfig, RoboTTTPolicy

    torch.manual_seed(0)
    cfg = PolicyConfig.preset(
        "tiny",
        mixer="ttt_mlp",
        d_model=32,
        n_heads=2,
        vl_layers=1,
        dit_blocks=1,
        n_registers=1,
        horizon=4,
    )
    path = tmp_path_factory.mktemp("ckpt") / "model.safetensors"
    save_policy(RoboTTTPolicy(cfg), path, ["top"], "touch the pad that lit up")
    return path


def test_torch_driver_is_deterministic_per_seed(checkpoint, env):
    drv = make_driver(checkpoint, engine="torch")
    a, _ = run_episode(env, drv, 11, execute=2)
    b, _ = run_episode(env, drv, 11, execute=2)
    c, _ = run_episode(env, drv, 12, execute=2)
    np.testing.assert_array_equal(a.action_chunk, b.action_chunk)
    assert not np.array_equal(a.action_chunk[:5], c.action_chunk[:5])


def test_evaluate_results_schema(checkpoint, tmp_path):
    res = evaluate(
        checkpoint,
        "reach-cued",
        episodes=2,
        seed=50,
        execute=2,
        engine="torch",
        workers=1,
        out_dir=tmp_path,
        task_kwargs={**FAST, "act_steps": 4},
        progress=False,
        keep_episodes=True,
    )
    assert set(RESULT_KEYS) <= set(res)
    assert res["episodes"] == 2 == len(res["per_episode"]) == len(res["_episodes"])
    assert [r["seed"] for r in res["per_episode"]] == [50, 51]
    assert res["successes"] == sum(r["success"] for r in res["per_episode"])
    assert res["success_rate"] == res["successes"] / 2
    assert res["length_mean"] == np.mean([r["length"] for r in res["per_episode"]])
    assert res["latency_ms"]["n"] == sum(r["length"] for r in res["per_episode"])
    assert 0 < res["latency_ms"]["p50"] <= res["latency_ms"]["p99"] <= res["latency_ms"]["max"]
    assert res["mixer"] == "ttt_mlp" and res["engine"] == "torch" and res["via_daemon"] is False
    path = write_results(res, tmp_path / "results.json")
    loaded = json.loads(path.read_text())
    assert "_episodes" not in loaded and loaded["per_episode"] == res["per_episode"]
    assert "ttt_mlp" in format_table([res])


def test_parallel_workers_match_one_worker(checkpoint, tmp_path):
    kw = dict(
        episodes=2,
        seed=70,
        execute=4,
        engine="torch",
        task_kwargs={**FAST, "act_steps": 3},
        progress=False,
    )
    one = evaluate(checkpoint, "reach-cued", workers=1, **kw)
    two = evaluate(checkpoint, "reach-cued", workers=2, **kw)
    strip = lambda r: [{k: v for k, v in e.items() if k != "latency_ms"} for e in r["per_episode"]]  # noqa: E731
    assert strip(one) == strip(two)


@pytest.mark.parametrize(
    "task,kw",
    [
        ("reach-cued", {**FAST, "act_steps": 3}),
        # the video pre-roll: context-only steps taken one episode at a time within the batch
        ("sequence-recall", {"k": 1, "n_pads": 4, "video_preroll": True, "delay_steps": 3}),
    ],
)
def test_batched_episodes_match_one_at_a_time(checkpoint, task, kw):
    """``batch``: a worker's episodes stepped together by ``Policy.step_batch`` give each
    episode the chunks, actions and outcome it has alone (five episodes, batches of 3 and 2)."""
    try:
        engine_policy_class()
    except DriverUnavailable as e:
        pytest.skip(f"no Rust engine in this build: {e}")
    args = dict(episodes=5, seed=80, execute=2, engine="rust", workers=1, task_kwargs=kw)
    one = evaluate(checkpoint, task, progress=False, keep_episodes=True, **args)
    batched = evaluate(checkpoint, task, progress=False, keep_episodes=True, batch=3, **args)
    strip = lambda r: [{k: v for k, v in e.items() if k != "latency_ms"} for e in r["per_episode"]]  # noqa: E731
    assert strip(batched) == strip(one)
    if task == "sequence-recall":
        assert all(e.context_only.any() for e in one["_episodes"])
    for a, b in zip(one["_episodes"], batched["_episodes"]):
        np.testing.assert_array_equal(a.action_chunk, b.action_chunk)
        np.testing.assert_array_equal(a.action, b.action)
    with pytest.raises(ValueError, match="Rust engine"):
        evaluate(checkpoint, task, progress=False, **{**args, "engine": "torch"}, batch=2)
    with pytest.raises(ValueError, match="batch must be"):
        evaluate(checkpoint, task, progress=False, **args, batch=0)


def test_driver_errors_are_clear(checkpoint, tmp_path):
    try:
        import robottt.client  # noqa: F401
    except ImportError:
        with pytest.raises(DriverUnavailable, match="robottt-serve client not available yet"):
            make_driver(checkpoint, via_daemon=True)
    try:
        engine_policy_class()
        assert resolve_engine("auto") == "rust"
    except DriverUnavailable as e:
        assert "--engine torch" in str(e)
        assert resolve_engine("auto") == "torch"
        with pytest.raises(DriverUnavailable):
            make_driver(checkpoint, engine="rust")
    with pytest.raises(ValueError, match="engine must be one of"):
        resolve_engine("cuda")
    with pytest.raises(ValueError, match="does not exist"):
        evaluate(tmp_path / "missing.safetensors", episodes=1)
    with pytest.raises(ValueError, match="execute must be in"):
        evaluate(checkpoint, episodes=1, execute=99)


def test_leak_warning_when_an_open_loop_chunk_spans_the_delay():
    assert leak_warning("reach-cued", {"delay_steps": 8}, 8) is None
    assert "carry the cue" in leak_warning("reach-cued", {"delay_steps": 8}, 9)
    assert leak_warning("assemble", {}, 16) is None


def test_fixed_layout_hides_the_cue_from_a_memoryless_policy():
    """With ``layout_seed`` only the cue varies; after the cue phase the frames are the same
    whatever the cue was, and (the hold interlock) so is the pose, even when the policy's
    commands during cue and delay depend on the cue: a policy without memory sees the same
    observation at the go signal for every cue, so it cannot beat chance."""
    from robottt.sim import yam

    e = make("reach-cued", seed=0, cameras=("top",), image_size=48, layout_seed=3, **FAST)
    try:
        firsts, acts, states, cues, pads = [], [], [], set(), []
        for seed in range(12):
            obs, _ = e.reset(seed=seed)
            cues.add(e.layout.cue)
            pads.append(e.layout.pads.copy())
            firsts.append(obs["images"])
            for _t in range(FAST["cue_steps"] + FAST["delay_steps"]):
                a = yam.home_action()
                a[0 if e.layout.cue < 2 else 7] += 0.2 * (
                    e.layout.cue + 1
                )  # a cue-dependent command
                obs, *_ = e.step(a)
            acts.append(obs["images"])
            states.append(obs["state"])
        assert len(cues) >= 3
        for p in pads[1:]:
            np.testing.assert_array_equal(pads[0], p)
        assert any(not np.array_equal(firsts[0], f) for f in firsts[1:])  # the cue shows at first
        for a, s in zip(acts[1:], states[1:]):
            np.testing.assert_array_equal(acts[0], a)  # and is gone when acting starts
            np.testing.assert_array_equal(states[0], s)  # the body does not carry it either
    finally:
        e.close()


def test_rust_and_torch_drivers_agree_in_closed_loop(checkpoint, env):
    """The engine and the PyTorch policy of one checkpoint, fed the same noise, drive the
    same episode (parity through the rollout path, not just one step)."""
    try:
        engine_policy_class()
    except DriverUnavailable as e:
        pytest.skip(f"no Rust engine in this build: {e}")
    a, ra = run_episode(env, make_driver(checkpoint, engine="rust"), 21, execute=2)
    b, rb = run_episode(env, make_driver(checkpoint, engine="torch"), 21, execute=2)
    n = min(len(a), len(b), 10)
    np.testing.assert_allclose(a.action_chunk[:n], b.action_chunk[:n], atol=1e-4)
    assert ra.cue == rb.cue


def test_memory_probe_tells_a_policy_that_knows_the_cue_from_one_that_does_not():
    from robottt.rollout.probe import memory_probe
    from robottt.sim import make as make_env
    from robottt.sim import yam

    kw = {"n_targets": 4, "cue_steps": 3, "delay_steps": 4, "layout_seed": 3}

    class Oracle:
        """Plans the expert's future for the episode's cue (it cheats: reads the layout)."""

        horizon = 6

        def __init__(self, env):
            self.env, self.twin = env, make_env("reach-cued", seed=0, render=False, **kw)
            self.t = 0

        def seed(self, s):
            pass

        def reset(self):
            self.t = 0

        def step(self, obs):
            self.twin.reset(seed=1, options={"cue": self.env.layout.cue})
            acts = []
            for _ in range(self.t + self.horizon):
                acts.append(self.twin.expert_action())
                self.twin.step(acts[-1])
            self.t += 1
            return np.array(acts[-self.horizon :], dtype=np.float32)

        def close(self):
            self.twin.close()

    class Constant(Oracle):
        def step(self, obs):
            return np.repeat(yam.home_action()[None].astype(np.float32), self.horizon, 0)

    good = memory_probe(None, kw, t=5, reps=2, driver_factory=Oracle)
    assert (
        good["hits"] == good["n"] == 8 and good["rows"] == [2, 3, 4, 5] and good["chance"] == 0.25
    )
    bad = memory_probe(None, kw, t=5, reps=2, driver_factory=Constant)
    assert bad["hits"] == 2  # the same guess for every cue: right for one cue's 2 draws
    with pytest.raises(ValueError, match="must be in the delay"):
        memory_probe(None, kw, t=1, driver_factory=Constant)

    # Watching until the go lamp: the wait's frames go to observe_context, the probe asks
    # at the go step by default.
    class WatchingOracle(Oracle):
        watched = 0

        def observe_context(self, obs):
            assert obs["context_only"]
            WatchingOracle.watched += 1
            self.t += 1

    kw_watch = dict(kw, observe_until_go=True)
    kw = kw_watch  # the Oracle's twin gets the same task
    good = memory_probe(None, kw_watch, reps=1, driver_factory=WatchingOracle)
    assert good["t"] == 7 and good["hits"] == good["n"] == 4 and good["rows"] == list(range(6))
    assert WatchingOracle.watched == 4 * 7  # every frame of the cue and the delay, per draw
