"""Training data: the cue-memory generator, sample builders, window sampler, normalization,
loader."""

import subprocess
import sys

import numpy as np
import pytest
from robottt.data.dataset import load_episode_dir
from robottt.data.episode import SOURCES, Episode
from robottt.data.synthetic import (
    N_CUES,
    classify_cue,
    cue_memory_dataset,
    cue_memory_episode,
    cue_targets,
)
from robottt.data.windows import (
    WindowSampler,
    build_samples,
    chunk_targets,
    correction_segments,
    dagger_sample,
    normalization_stats,
    validate_normalization,
    video_imitation_sample,
)


def _episode(n, source="expert", action=None, n_cams=1, size=8):
    act = np.arange(n, dtype=np.float32)[:, None].repeat(2, 1) if action is None else action
    is_first = np.zeros(n, bool)
    is_first[0] = True
    src = (
        np.full(n, SOURCES.index(source), np.uint8)
        if isinstance(source, str)
        else np.asarray(source, np.uint8)
    )
    return Episode(
        images=np.full((n, n_cams, size, size, 3), 7, np.uint8),
        state=np.ones((n, 3), np.float32),
        action=act,
        is_first=is_first,
        context_only=np.zeros(n, bool),
        supervise=np.ones(n, bool),
        source=src,
        stage=np.zeros(n, np.int32),
        instruction="do it",
        camera_names=[f"c{i}" for i in range(n_cams)],
    )


def test_cue_memory_cue_only_at_step_zero():
    eps = [cue_memory_episode(c, 12, go_steps=4, seed=5) for c in range(N_CUES)]
    firsts = [ep.images[0] for ep in eps]
    for i in range(N_CUES):
        for j in range(i + 1, N_CUES):
            assert not np.array_equal(firsts[i], firsts[j])
    for ep in eps[1:]:
        np.testing.assert_array_equal(ep.images[1:], eps[0].images[1:])  # later frames identical
        np.testing.assert_array_equal(ep.state, eps[0].state)  # same seed: same proprioception
    # the final actions identify the cue, earlier ones do not
    for c, ep in enumerate(eps):
        assert classify_cue(ep.action[-1]) == c
        np.testing.assert_array_equal(ep.action[:-4], eps[0].action[:-4])
    t = cue_targets(14)
    d = np.sqrt(((t[:, None] - t[None]) ** 2).sum(-1))
    assert d[~np.eye(N_CUES, dtype=bool)].min() >= 1.2 - 1e-6


def test_cue_memory_dataset_draws_all_cues_and_validates():
    eps, cues = cue_memory_dataset(64, 10, seed=1)
    assert len(eps) == 64 and set(cues.tolist()) == set(range(N_CUES))
    assert all(classify_cue(ep.action[-1]) == c for ep, c in zip(eps, cues))
    with pytest.raises(ValueError, match="cue must be"):
        cue_memory_episode(4, 10)
    with pytest.raises(ValueError, match="length"):
        cue_memory_episode(0, 3, go_steps=4)


def test_chunk_targets_hold_at_run_end():
    src = [SOURCES.index(s) for s in ["policy"] * 3 + ["correction"] * 3 + ["policy"] * 4]
    ep = _episode(10, source=src)
    tg = chunk_targets(ep, 4)
    # a correction step's target stops at the last correction (step 5) and holds it
    np.testing.assert_array_equal(tg[4, :, 0], [4, 5, 5, 5])
    # a plain expert episode: same as Episode.chunk_targets
    plain = _episode(10)
    np.testing.assert_array_equal(chunk_targets(plain, 4), plain.chunk_targets(4))


def test_video_imitation_sample_flags():
    video, robot = _episode(5, "human_video"), _episode(7)
    s = video_imitation_sample(video, robot)
    assert len(s) == 12
    np.testing.assert_array_equal(s.is_first, [True] + [False] * 11)
    np.testing.assert_array_equal(s.context_only, [True] * 5 + [False] * 7)
    np.testing.assert_array_equal(s.supervise, [False] * 5 + [True] * 7)
    assert (s.state[:5] == 0).all() and (s.action[:5] == 0).all()
    assert (s.source[:5] == SOURCES.index("human_video")).all()
    with pytest.raises(ValueError, match="image shapes differ"):
        video_imitation_sample(_episode(3, size=16), robot)


def test_dagger_sample_flags():
    src = [SOURCES.index(s) for s in ["policy"] * 3 + ["correction"] * 2 + ["policy"] * 2]
    s = dagger_sample(_episode(7, source=src))
    np.testing.assert_array_equal(s.supervise, [False] * 3 + [True] * 2 + [False] * 2)
    assert not s.context_only.any()  # the policy's actions stay as context, with their state
    with pytest.raises(ValueError, match="nothing to learn"):
        dagger_sample(_episode(4, source="policy"))
    with pytest.raises(ValueError, match="unknown sources"):
        dagger_sample(_episode(4), supervise_sources=("oracle",))


def test_sample_modes_of_dagger_rollouts():
    """The DAgger arms' samples from one set of rollouts: distillation keeps the failure as
    context, BC on corrections cuts each correction out on its own, BC on everything
    supervises every robot step; rollouts without a correction have nothing to distil."""
    P, C = SOURCES.index("policy"), SOURCES.index("correction")
    roll = _episode(9, source=[P, P, C, C, P, P, C, C, C])
    clean = _episode(4, source="policy")
    distil = build_samples([roll, clean], "dagger_distill")
    assert len(distil) == 1 and distil[0].supervise.tolist() == [0, 0, 1, 1, 0, 0, 1, 1, 1]
    segs = correction_segments(roll)
    assert [len(x) for x in segs] == [2, 3] and all(x.supervise.all() for x in segs)
    assert all(x.is_first[0] and not x.is_first[1:].any() for x in segs)
    np.testing.assert_array_equal(segs[1].action, roll.action[6:9])
    assert [len(x) for x in build_samples([roll, clean], "bc_corrections")] == [2, 3]
    everything = build_samples([roll, clean], "bc_all")
    assert len(everything) == 2 and all(x.supervise.all() for x in everything)
    assert build_samples([clean], "as_recorded") == [clean]
    with pytest.raises(ValueError, match="no episode has a correction"):
        build_samples([clean], "dagger_distill")
    with pytest.raises(ValueError, match="samples must be one of"):
        build_samples([roll], "bc_some")


def test_window_sampler_pads_and_covers():
    eps = [_episode(5), _episode(12)]
    s = WindowSampler(eps, context=8, horizon=3)
    assert len(s) == 1 + 5  # one window of the short episode, 5 positions in the long one
    w = s.window(0, 0)
    np.testing.assert_array_equal(w["valid"], [True] * 5 + [False] * 3)
    assert (
        not w["supervise"][5:].any()
        and (w["images"][5:] == 0).all()
        and (w["actions"][5:] == 0).all()
    )
    np.testing.assert_array_equal(w["actions"][4, :, 0], [4, 4, 4])  # held at the episode's end
    w = s.window(1, 3)
    assert w["is_first"][0] and not w["is_first"][1:].any()
    np.testing.assert_array_equal(w["actions"][0, :, 0], [3, 4, 5])
    b = s.sample(64, np.random.default_rng(0))
    assert b["images"].shape == (64, 8, 1, 8, 8, 3) and b["actions"].shape == (64, 8, 3, 2)
    starts = {int(x) for x in b["actions"][:, 0, 0, 0]}
    assert starts == {0, 1, 2, 3, 4}  # every window position is drawn
    with pytest.raises(ValueError, match="does not match"):
        WindowSampler([_episode(5), _episode(5, n_cams=2)], 4, 2)


def test_normalization_stats_floor_and_context_only():
    ep = video_imitation_sample(_episode(4, "human_video"), _episode(6))
    norm = normalization_stats([ep], std_floor=0.05)
    assert norm["state"]["mean"] == [1.0, 1.0, 1.0]  # context-only zeros left out
    assert norm["state"]["std"] == [0.05] * 3  # constant dims floored
    np.testing.assert_allclose(norm["action"]["mean"], [2.5, 2.5])
    np.testing.assert_allclose(norm["action"]["std"], [np.std(np.arange(6))] * 2)
    validate_normalization(norm, 3, 2)
    with pytest.raises(ValueError, match="state.mean must be a list of 4"):
        validate_normalization(norm, 4, 2)


def test_loader_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_episode_dir(tmp_path / "nope")
    with pytest.raises(ValueError, match="no \\*.mcap"):
        load_episode_dir(tmp_path)


def test_loader_reports_missing_reader(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"")
    # Run where robottt.episode_log cannot be imported, whether or not it is built here.
    code = (
        "import sys; sys.modules['robottt.episode_log'] = None\n"
        "from robottt.data.dataset import load_episode_dir\n"
        "try:\n"
        f"    load_episode_dir({str(tmp_path)!r})\n"
        "except ImportError as e:\n"
        "    print('IMPORT-ERROR', e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert "IMPORT-ERROR" in out and "robottt.episode_log" in out and "make setup" in out


def test_loader_calls_reader_per_file(tmp_path, monkeypatch):
    import types

    for name in ("b.mcap", "a.mcap", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    seen = []
    fake = types.ModuleType("robottt.episode_log")

    def read_episode(path):
        seen.append(path)
        return _episode(4)

    fake.read_episode = read_episode
    monkeypatch.setitem(sys.modules, "robottt.episode_log", fake)
    eps = load_episode_dir(tmp_path)
    assert len(eps) == 2 and [p.rsplit("/", 1)[1] for p in seen] == ["a.mcap", "b.mcap"]


def test_loader_reads_episode_logs_written_by_the_engine(tmp_path):
    try:
        from robottt.episode_log import write_episode
    except (ImportError, AttributeError) as e:
        pytest.skip(f"native episode log not built here ({e}); `make setup` builds it")
    eps, _ = cue_memory_dataset(3, 10, image_size=16, seed=4)
    for i, ep in enumerate(eps):
        write_episode(tmp_path / f"ep{i:03d}.mcap", ep)
    back = load_episode_dir(tmp_path)
    assert len(back) == 3
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.supervise, b.supervise)
        assert a.instruction == b.instruction
