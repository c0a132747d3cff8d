"""The station environment: API, determinism, memory, experts, variants, recorder, viewer."""

import time

import numpy as np
import pytest
from robottt.data import SOURCES, Episode
from robottt.sim import make, yam
from robottt.sim.record import record, record_episode

TASKS = [("reach-cued", {"n_targets": 4}), ("sequence-recall", {"k": 3}), ("assemble", {"k": 2})]


def _run_expert(env, seed, options=None, limit=10_000):
    obs, info = env.reset(seed=seed, options=options)
    out = [(obs, None)]
    for _ in range(limit):
        a = env.expert_action()
        obs, _, term, trunc, info = env.step(a)
        out.append((obs, a))
        if term or trunc:
            return out, info
    raise AssertionError("episode did not end")


def test_observation_layout():
    env = make("reach-cued", seed=0, cameras=("top",), image_size=48)
    obs, info = env.reset()
    assert obs["images"].shape == (1, 48, 48, 3) and obs["images"].dtype == np.uint8
    assert obs["state"].shape == (14,) and obs["state"].dtype == np.float32
    np.testing.assert_allclose(obs["state"], yam.home_action(), atol=1e-3)
    assert obs["is_first"] and not obs["context_only"] and isinstance(obs["instruction"], str)
    assert {"stage", "success", "stages_completed"} <= set(info)
    env3 = make("reach-cued", seed=0)
    assert env3.reset()[0]["images"].shape == (3, 64, 64, 3)
    assert obs["images"].std() > 5, "the top camera sees an empty frame"
    obs, *_ = env.step(yam.home_action())
    assert not obs["is_first"]


@pytest.mark.parametrize(
    "bad",
    [
        dict(name="nope"),
        dict(name="reach-cued", cameras=("side",)),
        dict(name="reach-cued", image_size=4),
        dict(name="reach-cued", n_targets=1),
        dict(name="sequence-recall", k=11),
        dict(name="assemble", k=0),
        dict(name="reach-cued", k=3),
    ],
)
def test_bad_arguments_raise(bad):
    with pytest.raises(ValueError):
        make(**bad)


def test_bad_actions_and_options_raise():
    env = make("reach-cued", seed=0, cameras=("top",), image_size=32)
    with pytest.raises(ValueError, match="reset"):
        env.step(yam.home_action())
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(14, np.nan))
    with pytest.raises(ValueError, match="cue"):
        env.reset(options={"cue": 9})
    with pytest.raises(ValueError, match="unknown"):
        env.reset(options={"target": 1})


def test_actions_are_clamped_to_the_limits():
    # Without the reach-cued interlock, which would apply the home pose during the cue.
    env = make("reach-cued", seed=0, cameras=("top",), image_size=32, hold_until_go=False)
    env.reset()
    _, _, _, _, info = env.step(np.full(14, 10.0))
    lo, hi = yam.joint_limits()
    np.testing.assert_allclose(info["applied_action"], hi.astype(np.float32))


@pytest.mark.parametrize("name,kw", TASKS)
def test_same_seed_same_episode(name, kw):
    a, _ = _run_expert(make(name, seed=0, cameras=("top",), image_size=32, **kw), seed=5)
    b, _ = _run_expert(make(name, seed=0, cameras=("top",), image_size=32, **kw), seed=5)
    assert len(a) == len(b)
    for (oa, aa), (ob, ab) in zip(a, b):
        np.testing.assert_array_equal(oa["images"], ob["images"])
        np.testing.assert_array_equal(oa["state"], ob["state"])
        if aa is not None:
            np.testing.assert_array_equal(aa, ab)
    c, _ = _run_expert(make(name, seed=0, cameras=("top",), image_size=32, **kw), seed=6)
    assert len(c) != len(a) or any(
        not np.array_equal(x[0]["images"], y[0]["images"]) for x, y in zip(a, c)
    )


def test_reach_cued_interlock_holds_the_arms_until_the_go_lamp():
    """The hold interlock: during cue and delay reach-cued applies the home pose whatever the
    policy commands, so the pose (and every frame) at the go signal is the same for every
    cue, even for a policy whose commands depend on the cue. Without the interlock the same
    commands move the arm: the body would carry the cue past the delay."""
    kw = {"n_targets": 4, "cue_steps": 3, "delay_steps": 4, "layout_seed": 3}
    home = yam.home_action()

    def wild(cue, t):  # cue-dependent commands, large enough to move any joint
        a = home.copy()
        a[[0, 1, 7, 8]] += (
            0.25 * (cue + 1) * np.array([1.0, -0.5, -1.0, 0.5]) * min(1.0, 0.3 * (t + 1))
        )
        return a

    for hold in (True, False):
        env = make("reach-cued", seed=0, cameras=("top",), image_size=32, hold_until_go=hold, **kw)
        at_go = []
        for cue in range(4):
            obs, info = env.reset(seed=5, options={"cue": cue})
            applied = []
            for t in range(kw["cue_steps"] + kw["delay_steps"]):
                assert env.phase in ("cue", "delay")
                obs, _, term, trunc, info = env.step(wild(cue, t))
                assert not (term or trunc)
                applied.append(info["applied_action"])
            assert env.phase == "act"
            at_go.append((obs["state"].copy(), obs["images"].copy()))
            if hold:
                np.testing.assert_allclose(
                    np.array(applied), np.repeat(home[None], len(applied), 0), atol=1e-6
                )
                np.testing.assert_allclose(obs["state"], home, atol=2e-3)
            # In the act phase the commands are applied again.
            obs, _, _, _, info = env.step(wild(cue, 99))
            np.testing.assert_allclose(
                info["applied_action"], np.clip(wild(cue, 99), env.lo, env.hi), atol=1e-6
            )
        env.close()
        states = np.array([s for s, _ in at_go])
        if hold:
            for s, img in at_go[1:]:
                np.testing.assert_array_equal(s, at_go[0][0])
                np.testing.assert_array_equal(img, at_go[0][1])
        else:
            assert np.abs(states[3] - states[0]).max() > 0.1, (
                "without the interlock the commands move the arm"
            )
    with pytest.raises(ValueError, match="hold_until_go"):
        make("reach-cued", seed=0, render=False, hold_until_go=1)


def test_reach_cued_observe_until_go_makes_the_wait_context_only():
    kw = {"n_targets": 4, "cue_steps": 3, "delay_steps": 4, "layout_seed": 3}
    ep = record_episode(
        "reach-cued", 2, cameras=("top",), image_size=32, observe_until_go=True, **kw
    )
    wait = kw["cue_steps"] + kw["delay_steps"]
    assert ep.success and ep.is_first[0]
    assert ep.context_only[:wait].all() and not ep.context_only[wait:].any()
    assert not ep.supervise[:wait].any() and ep.supervise[wait:].all()
    assert not ep.state[:wait].any() and not ep.action[:wait].any()  # no proprioception, no action
    assert ep.images[:wait].std() > 5  # the frames (and so the cue) are there
    plain = record_episode("reach-cued", 2, cameras=("top",), image_size=32, **kw)
    assert not plain.context_only.any()
    np.testing.assert_array_equal(plain.images, ep.images)
    np.testing.assert_array_equal(plain.action[wait:], ep.action[wait:])
    with pytest.raises(ValueError, match="observe_until_go"):
        make("reach-cued", seed=0, render=False, observe_until_go="yes")


@pytest.mark.parametrize(
    "name,kw",
    [
        ("sequence-recall", {"k": 2, "n_pads": 4, "on_steps": 2, "off_steps": 1, "delay_steps": 3}),
        ("assemble", {"k": 2, "on_steps": 2, "off_steps": 1, "delay_steps": 3}),
    ],
)
def test_sequence_recall_and_assemble_have_the_fixed_station_and_the_interlock(name, kw):
    """``layout_seed``: every seed gets that station's layout (pads, parts, sockets) and its
    own cue; ``hold_until_go``: during cue and delay the arms stay at home whatever is
    commanded; ``observe_until_go``: the wait is context-only. Bad values are named."""
    home = yam.home_action()
    fixed = make(name, seed=0, cameras=("top",), image_size=32, layout_seed=7, **kw)
    layouts, cues = [], set()
    for seed in range(6):
        obs, _ = fixed.reset(seed=seed)
        lay = fixed.layout
        layouts.append(np.concatenate([lay.pads.ravel(), lay.parts.ravel(), lay.sockets.ravel()]))
        cues.add(str(lay.cue))
        if seed == 0:
            wait = fixed.task.cue_steps + fixed.task.delay_steps
            for t in range(wait):
                cmd = home + 0.3 * np.sin(np.arange(home.size) + t)
                obs, _, term, trunc, info = fixed.step(cmd)
                np.testing.assert_allclose(info["applied_action"], home, atol=1e-6)
            np.testing.assert_allclose(obs["state"], home, atol=2e-3)
    for lay in layouts[1:]:
        np.testing.assert_array_equal(lay, layouts[0])
    assert len(cues) > 1, "the cue still follows the seed"
    fixed.close()
    free = make(name, seed=0, render=False, **kw)
    drawn = set()
    for seed in range(6):
        free.reset(seed=seed)
        drawn.add(free.layout.parts.tobytes() + free.layout.pads.tobytes())
    assert len(drawn) > 1, "without layout_seed every seed draws its own layout"
    ep = record_episode(name, 3, cameras=("top",), image_size=32, observe_until_go=True, **kw)
    wait = fixed.task.cue_steps + fixed.task.delay_steps
    assert ep.context_only[:wait].all() and not ep.context_only[wait:].any()
    if name == "sequence-recall":
        corners = make(name, seed=0, render=False, **{**kw, "pad_slots": [3, 0, 11, 8]})
        corners.reset(seed=1)
        np.testing.assert_allclose(
            corners.layout.pads, [[-0.23, 0.25], [-0.23, -0.25], [0.23, 0.25], [0.23, -0.25]]
        )
        for slots in ([11, 0, 3, 8], [3, 3, 11, 8], [3, 0, 11]):
            with pytest.raises(ValueError, match="pad_slots"):
                make(name, seed=0, render=False, **{**kw, "pad_slots": slots})
    for bad, match in (
        ({"layout_seed": -1}, "layout_seed"),
        ({"layout_seed": 1.5}, "layout_seed"),
        ({"hold_until_go": 1}, "hold_until_go"),
        ({"observe_until_go": "yes"}, "observe_until_go"),
    ):
        with pytest.raises(ValueError, match=match):
            make(name, seed=0, render=False, **kw, **bad)


@pytest.mark.parametrize(
    "name,kw,cues",
    [
        ("reach-cued", {"n_targets": 4}, (0, 3)),
        ("sequence-recall", {"k": 3}, ([0, 5, 2], [7, 1, 4])),
        ("assemble", {"k": 2}, ([0, 1], [1, 0])),
    ],
)
def test_cue_is_hidden_after_the_cue_phase(name, kw, cues):
    """Two episodes differing only in the cue look the same once the cue phase is over."""
    envs = [make(name, seed=0, image_size=32, **kw) for _ in cues]
    obs = [e.reset(seed=11, options={"cue": c})[0] for e, c in zip(envs, cues)]
    cue_differs = False
    hold = yam.home_action()
    for t in range(envs[0].task.cue_steps + envs[0].task.delay_steps + 5):
        same = np.array_equal(obs[0]["images"], obs[1]["images"])
        if envs[0].phase == "cue":
            cue_differs |= not same
        else:
            assert same, f"step {t} ({envs[0].phase}) reveals the cue"
            np.testing.assert_array_equal(obs[0]["state"], obs[1]["state"])
        obs = [e.step(hold)[0] for e in envs]
    assert cue_differs, "the cue was never visible"
    assert envs[0].layout.subgoals != envs[1].layout.subgoals


@pytest.mark.parametrize("name,kw", TASKS)
@pytest.mark.parametrize("variant", ["plain", "perturb", "video_preroll", "dagger"])
def test_expert_succeeds(name, kw, variant):
    flags = {} if variant == "plain" else {variant: True}
    for seed in (0, 1):
        env = make(name, seed=seed, cameras=("top",), image_size=32, **flags, **kw)
        ep = record_episode(name, seed, variant, env=env)
        assert ep.success, f"{name}/{variant} seed {seed} failed"
        assert ep.stages_completed == len(env.layout.subgoals)
        if name != "assemble":
            assert (
                len(env.layout.subgoals) == {"reach-cued": 1, "sequence-recall": kw.get("k")}[name]
            )


def test_assemble_hands_a_far_part_over():
    env = make("assemble", seed=0, k=2, far_prob=1.0, cameras=("top",), image_size=32)
    env.reset(seed=0)
    subs = env.layout.subgoals
    assert len(subs) == 4 and [g.socket for g in subs[::2]] == [2, 2], (
        "each part goes via the handover spot"
    )
    holders = {0: set(), 1: set()}
    while True:
        _, _, term, trunc, info = env.step(env.expert_action())
        for side, part in env.attached.items():
            if part >= 0:
                holders[part].add(side)
        if term or trunc:
            break
    assert info["success"] and info["stages_completed"] == 4
    assert holders == {0: {"left", "right"}, 1: {"left", "right"}}


@pytest.mark.parametrize("name,kw", TASKS)
def test_a_reused_env_records_the_same_episode(name, kw):
    env = make(name, seed=0, cameras=("top",), image_size=32, perturb=True, **kw)
    record_episode(name, 3, "perturb", env=env)
    again = record_episode(name, 4, "perturb", env=env)
    fresh = record_episode(name, 4, "perturb", image_size=32, **kw)
    np.testing.assert_array_equal(again.images, fresh.images)
    np.testing.assert_array_equal(again.action, fresh.action)
    np.testing.assert_array_equal(again.stage, fresh.stage)


def test_wrong_touch_fails():
    env = make("reach-cued", seed=3, cameras=("top",), image_size=32)
    env.reset(options={"cue": 0})
    from robottt.sim.expert import Expert

    wrong = Expert(wrong=True)
    while True:
        _, _, term, trunc, info = env.step(wrong.act(env))
        if term or trunc:
            break
    assert not info["success"] and "touched pad" in info["failure"]


def test_episode_flags_of_the_variants():
    pre = record_episode("reach-cued", 0, "video_preroll", image_size=32)
    ctx = pre.context_only
    assert ctx[0] and ctx.any() and not ctx.all()
    assert np.all(pre.state[ctx] == 0) and np.all(pre.action[ctx] == 0)
    assert np.all(pre.source[ctx] == SOURCES.index("human_video")) and not pre.supervise[ctx].any()
    # The robot stands still through the whole pre-roll (its frames show only the hand).
    first_robot = int(np.argmin(ctx))
    assert np.all(np.diff(np.flatnonzero(ctx)) == 1) and first_robot > 0
    dag = record_episode("reach-cued", 0, "dagger", image_size=32)
    src = set(dag.source.tolist())
    assert {SOURCES.index("policy"), SOURCES.index("correction")} <= src
    assert np.array_equal(dag.supervise, dag.source == SOURCES.index("correction"))
    plain = record_episode("reach-cued", 0, "plain", image_size=32)
    assert np.all(plain.source == SOURCES.index("expert")) and plain.supervise.all()
    assert plain.is_first[0] and not plain.is_first[1:].any()
    stages = plain.stage
    assert stages[0] == 1 and stages.max() == 3 and np.all(np.diff(stages) >= 0)


def test_perturb_undoes_progress_in_assemble():
    env = make("assemble", seed=0, k=2, perturb=True, cameras=("top",), image_size=32)
    env.reset()
    seen = []
    while True:
        _, _, term, trunc, info = env.step(env.expert_action())
        seen.append(info["stages_completed"])
        if term or trunc:
            break
    assert info["success"]
    assert any(b < a for a, b in zip(seen, seen[1:])), "no placed part was taken out"


def test_record_writes_one_file_per_episode(tmp_path):
    got = {}

    def writer(path, episode):
        assert isinstance(episode, Episode)
        got[path] = episode

    res = record(
        "reach-cued", 3, tmp_path, seed=4, workers=1, writer=writer, progress=False, image_size=32
    )
    assert [r[0] for r in res] == [4, 5, 6]
    assert sorted(got) == sorted(r[3] for r in res)
    assert all(e.task == "reach-cued" and e.camera_names == ["top"] for e in got.values())
    with pytest.raises(ValueError):
        record("reach-cued", 0, tmp_path, writer=writer)


def _marker_writer(path, episode):
    # Test-only stand-in for the MCAP writer: records that the episode reached a worker's writer.
    with open(path + ".done", "w") as f:
        f.write(f"{episode.task} {episode.seed} {len(episode)} {int(episode.success)}\n")


def test_record_in_parallel_workers(tmp_path):
    res = record(
        "reach-cued",
        2,
        tmp_path,
        seed=0,
        workers=2,
        writer=_marker_writer,
        progress=False,
        image_size=32,
    )
    assert [r[0] for r in res] == [0, 1]
    for seed, ok, steps, path in res:
        from pathlib import Path

        assert Path(path + ".done").read_text().split() == [
            "reach-cued",
            str(seed),
            str(steps),
            str(int(ok)),
        ]
    serial = record_episode("reach-cued", 1, image_size=32)
    assert res[1][2] == len(serial), "a worker's episode differs from the same seed in-process"


def test_record_without_the_mcap_writer_says_so(tmp_path, monkeypatch):
    import importlib

    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "robottt.episode_log":
            raise ImportError("no module")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", fake)
    with pytest.raises(RuntimeError, match="episode_log"):
        record("reach-cued", 1, tmp_path, workers=1, progress=False)


def test_viewer_writes_gif_and_png(tmp_path):
    from robottt.sim import viewer

    ep = record_episode(
        "reach-cued", 0, "video_preroll", cameras=("top", "left_wrist"), image_size=32
    )
    tiles = viewer.frames(ep)
    assert tiles.shape == (len(ep), 32, 64, 3)
    gif = viewer.to_gif(ep, tmp_path / "ep.gif")
    png = viewer.to_png_strip(ep, tmp_path / "ep.png", n=5)
    import imageio.v2 as imageio

    gif_frames = imageio.mimread(gif)
    # The GIF encoder merges identical consecutive frames (the robot standing still).
    assert 1 < len(gif_frames) <= len(ep) and gif_frames[0].shape[:2] == (64, 128)
    assert imageio.imread(png).shape[1] > imageio.imread(png).shape[0]


@pytest.mark.slow
@pytest.mark.parametrize("name,kw", TASKS)
@pytest.mark.parametrize("variant", ["plain", "perturb", "video_preroll", "dagger"])
def test_expert_success_rate(name, kw, variant):
    ok = sum(
        record_episode(name, seed, variant, image_size=32, **kw).success for seed in range(100, 140)
    )
    print(f"{name} {variant}: {ok}/40")
    assert ok >= 38


@pytest.mark.slow
@pytest.mark.parametrize(
    "cameras,size", [(("top",), 48), (("top", "left_wrist", "right_wrist"), 64)]
)
def test_step_rate_with_rendering(cameras, size):
    env = make("reach-cued", seed=0, cameras=cameras, image_size=size)
    env.reset()
    hold = yam.home_action()
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 3.0:
        _, _, term, trunc, _ = env.step(hold)
        n += 1
        if term or trunc:
            env.reset()
    rate = n / (time.perf_counter() - t0)
    print(f"{len(cameras)} camera(s) {size}x{size}: {rate:.0f} steps/s")
    assert rate > 30, "slower than real time"


def test_recorded_episode_round_trips_through_the_mcap_log(tmp_path):
    import importlib

    try:
        log = importlib.import_module("robottt.episode_log")
    except (ImportError, AttributeError) as e:
        pytest.skip(f"robottt.episode_log is not built yet: {e}")
    ep = record_episode(
        "reach-cued", 0, "video_preroll", cameras=("top", "left_wrist"), image_size=32
    )
    res = record(
        "reach-cued",
        1,
        tmp_path,
        seed=0,
        variant="video_preroll",
        workers=1,
        progress=False,
        cameras=("top", "left_wrist"),
        image_size=32,
    )
    back = log.read_episode(res[0][3])
    for name in (
        "images",
        "state",
        "action",
        "is_first",
        "context_only",
        "supervise",
        "source",
        "stage",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(ep, name), err_msg=name)
    assert (back.task, back.camera_names, back.success, back.stages_completed) == (
        "reach-cued",
        ["top", "left_wrist"],
        True,
        ep.stages_completed,
    )
    from robottt.sim import viewer

    assert viewer.main([res[0][3], "--gif", str(tmp_path / "ep.gif")]) == 0


def test_reach_cued_pad_slots_fix_the_station_and_the_expert_touches_every_corner():
    from robottt.sim.tasks import CORNER_SLOTS, PAD_SLOTS_X, PAD_SLOTS_Y

    kw = {"n_targets": 4, "cue_steps": 3, "delay_steps": 4, "pad_slots": CORNER_SLOTS}
    env = make("reach-cued", seed=0, render=False, **kw)
    want = np.array(
        [
            [PAD_SLOTS_X[0], PAD_SLOTS_Y[3]],
            [PAD_SLOTS_X[0], PAD_SLOTS_Y[0]],
            [-PAD_SLOTS_X[0], PAD_SLOTS_Y[3]],
            [-PAD_SLOTS_X[0], PAD_SLOTS_Y[0]],
        ]
    )
    for seed in (0, 7):  # the layout does not follow the episode seed
        env.reset(seed=seed)
        np.testing.assert_allclose(env.layout.pads, want)
    assert [env.side_of_pad(i) for i in range(4)] == ["left", "left", "right", "right"]
    env.close()
    env = make("reach-cued", seed=0, render=False, **kw)
    for cue in range(4):  # every corner is reachable: the expert touches each cue's pad
        env.reset(seed=cue, options={"cue": cue})
        for _ in range(env.max_steps):
            *_, term, trunc, info = env.step(env.expert_action())
            if term or trunc:
                break
        assert env.success, (cue, env.failed)
    env.close()
    for bad, msg in (
        ({"pad_slots": (0, 1, 2)}, "pad_slots must be 4 distinct"),
        ({"pad_slots": (0, 1, 2, 2)}, "pad_slots must be 4 distinct"),
        ({"pad_slots": (0, 1, 2, 16)}, "pad_slots must be 4 distinct"),
        ({"pad_slots": (0, 1, 2, True)}, "pad_slots must be 4 distinct"),
        ({"pad_slots": CORNER_SLOTS, "layout_seed": 3}, "not both"),
    ):
        with pytest.raises(ValueError, match=msg):
            make("reach-cued", seed=0, render=False, n_targets=4, **bad)


def test_reach_cued_cue_halo_lights_a_disc_during_the_cue_only():
    from robottt.sim.tasks import CORNER_SLOTS

    kw = {"n_targets": 4, "cue_steps": 2, "delay_steps": 2, "pad_slots": CORNER_SLOTS}
    frames = {}
    for halo in (0.0, 0.08):
        env = make("reach-cued", seed=0, cameras=("top",), image_size=32, cue_halo=halo, **kw)
        obs, _ = env.reset(seed=4, options={"cue": 2})
        seq = [obs["images"].copy()]
        for _ in range(4):
            obs, *_ = env.step(yam.home_action())
            seq.append(obs["images"].copy())
        env.close()
        frames[halo] = seq
    lit = lambda im: int((np.abs(im.astype(int) - frames[0.0][-1].astype(int)).sum(-1) > 60).sum())  # noqa: E731
    assert lit(frames[0.08][0]) > 2 * lit(frames[0.0][0]) > 0  # a larger lit area while cued
    for t in (2, 3, 4):  # after the cue: the same pixels with and without the halo
        np.testing.assert_array_equal(frames[0.08][t], frames[0.0][t])
    for bad in (-0.01, 0.25, True, "big"):
        with pytest.raises(ValueError, match="cue_halo"):
            make("reach-cued", seed=0, render=False, cue_halo=bad)


def test_assemble_cue_halo_lights_each_pair_in_its_color_during_the_cue_only():
    from robottt.sim.tasks import PAIR_COLORS

    kw = {"k": 3, "on_steps": 2, "off_steps": 1, "delay_steps": 2, "far_prob": 0.0}
    frames = {}
    for halo in (0.0, 0.07):
        env = make("assemble", seed=0, cameras=("top",), image_size=32, cue_halo=halo, **kw)
        env.reset(seed=5, options={"cue": [2, 0, 1]})
        seq = [env.render()[0].astype(int)]
        for _ in range(12):
            env.step(yam.home_action())
            seq.append(env.render()[0].astype(int))
        env.close()
        frames[halo] = seq
    for n in range(3):  # pair n of the order is lit at steps 3n, 3n + 1 in PAIR_COLORS[n]
        on, off = frames[0.07][3 * n], frames[0.0][3 * n]
        disc = np.abs(on - off).sum(-1) > 30
        assert disc.sum() >= 20  # two discs of several pixels each
        hue = np.bincount(on[disc].argmax(-1), minlength=3).argmax()
        assert hue == int(np.argmax(PAIR_COLORS[n][:3]))  # in the pair's color
        np.testing.assert_array_equal(frames[0.07][3 * n + 2], frames[0.0][3 * n + 2])  # dark
    for t in range(9, 13):  # after the cue: the same pixels with and without the halo
        np.testing.assert_array_equal(frames[0.07][t], frames[0.0][t])
    for bad in (-0.01, 0.25, True):
        with pytest.raises(ValueError, match="cue_halo"):
            make("assemble", seed=0, render=False, cue_halo=bad)


def test_preroll_of_another_cue_is_shown_but_the_episode_is_judged_on_its_own():
    """``reset(options={"preroll_cue": c})``: the hand demonstrates c; after the pre-roll the
    robot is judged on the episode's own cue, and the touches are recorded in order."""
    from robottt.sim.expert import Expert

    kw = {"k": 2, "n_pads": 4, "pad_slots": [3, 0, 11, 8], "delay_steps": 2}
    env = make(
        "sequence-recall",
        seed=0,
        cameras=("top",),
        image_size=32,
        render=False,
        video_preroll=True,
        **kw,
    )
    try:
        env.reset(seed=3)
        own = list(env.layout.cue)
        other = [own[1], own[0]]
        env.reset(seed=3, options={"preroll_cue": other})
        assert env.preroll_cue == other and list(env.layout.cue) == other
        expert = Expert()
        info = {}
        for _ in range(env.max_steps):
            _, _, term, trunc, info = env.step(expert.act(env))
            if env.phase != "preroll":
                assert list(env.layout.cue) == own  # judged on its own cue from here on
            if term or trunc:
                break
        assert info["success"] and env.touched == own
    finally:
        env.close()
    with pytest.raises(ValueError, match="needs the video_preroll variant"):
        plain = make("sequence-recall", seed=0, render=False, **kw)
        plain.reset(seed=3, options={"preroll_cue": [0, 1]})


def test_sequence_recall_touch_light_lights_the_pads_the_hand_touches_in_the_preroll_only():
    from robottt.sim.tasks import CORNER_SLOTS, PAD_LIT

    kw = {"k": 3, "n_pads": 4, "pad_slots": CORNER_SLOTS, "cue_halo": 0.12}
    seen = {}
    for light in (False, True):
        env = make(
            "sequence-recall", seed=0, cameras=("top",), image_size=32, video_preroll=True,
            touch_light=light, **kw,
        )  # fmt: skip
        obs, info = env.reset(seed=7)
        lit_steps, frames = {}, []
        while True:
            obs, _, term, trunc, info = env.step(env.expert_action())
            lit = [i for i in range(4) if tuple(env.model.geom_rgba[env._pad_geom[i]]) == PAD_LIT]
            on = [i for i in range(4) if env._inside.get(("hand", i), False)]
            if env.phase == "preroll":
                assert lit == (on if light else []), (env.t, lit, on)
                for i in lit:
                    lit_steps[i] = lit_steps.get(i, 0) + 1
            else:
                assert lit == []  # the robot's own touches light nothing
            frames.append(obs["images"][0].astype(int))
            if term or trunc:
                break
        seen[light] = (lit_steps, frames, env.layout.cue)
        env.close()
    lit_steps, frames, cue = seen[True]
    assert sorted(lit_steps) == sorted(set(cue)) and min(lit_steps.values()) >= 2
    assert seen[False][0] == {}
    # The light is in the images: the two renders differ during the pre-roll's touches.
    assert any((np.abs(a - b).sum(-1) > 60).sum() > 4 for a, b in zip(frames, seen[False][1]))
    with pytest.raises(ValueError, match="touch_light"):
        make("sequence-recall", seed=0, render=False, touch_light=1)
