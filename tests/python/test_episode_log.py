"""The episode log from Python: the Rust writer/reader round trip, the official reader,
truncated files and bad input."""

import os

import numpy as np
import pytest
from robottt.data import Episode

episode_log = pytest.importorskip("robottt.episode_log", reason="native module not built")


def make_episode(t=40, n_cams=2, h=16, w=20, horizon=4, seed=0):
    rng = np.random.default_rng(seed)
    ctx = np.zeros(t, bool)
    ctx[:5] = True
    return Episode(
        images=rng.integers(0, 256, (t, n_cams, h, w, 3), dtype=np.uint8),
        state=np.where(ctx[:, None], 0, rng.normal(size=(t, 14))).astype(np.float32),
        action=np.where(ctx[:, None], 0, rng.normal(size=(t, 14))).astype(np.float32),
        is_first=np.arange(t) == 0,
        context_only=ctx,
        supervise=~ctx,
        source=np.where(ctx, 3, 0),
        stage=np.arange(t) // 10,
        instruction="touch the cued target",
        camera_names=["top", "left_wrist"][:n_cams],
        task="reach-cued",
        seed=seed,
        success=True,
        stages_completed=3,
        action_chunk=rng.normal(size=(t, horizon, 14)).astype(np.float32),
    )


def assert_same(a: Episode, b: Episode, steps=None):
    n = len(b) if steps is None else steps
    np.testing.assert_array_equal(a.images[:n], b.images)
    np.testing.assert_array_equal(a.state[:n], b.state)
    live = ~a.context_only[:n]
    np.testing.assert_array_equal(a.action[:n][live], b.action[live])
    np.testing.assert_array_equal(a.action_chunk[:n][live], b.action_chunk[live])
    for f in ("is_first", "context_only", "supervise", "source", "stage"):
        np.testing.assert_array_equal(getattr(a, f)[:n], getattr(b, f), err_msg=f)
    assert b.instruction == a.instruction and b.camera_names == a.camera_names


def test_round_trip_bit_exact(tmp_path):
    ep = make_episode()
    path = tmp_path / "ep.mcap"
    assert episode_log.write_episode(path, ep) == len(ep)
    back = episode_log.read_episode(path)
    assert back.truncation is None
    assert back.success is True and back.stages_completed == 3
    assert back.task == "reach-cued"
    assert_same(ep, back)
    # log time = t / fps
    assert back.stamp_ns[1] - back.stamp_ns[0] == round(1e9 / 30)


def test_official_reader_sees_every_channel(tmp_path):
    mcap_reader = pytest.importorskip("mcap.reader")
    ep = make_episode(t=12)
    path = tmp_path / "ep.mcap"
    episode_log.write_episode(path, ep)
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        counts = {}
        for _schema, channel, _msg in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        meta = [m for m in reader.iter_metadata() if m.name == "robottt.episode"]
    assert counts["/step"] == 12
    assert counts["/observation/state"] == 12
    assert counts["/camera/top"] == 12 and counts["/camera/left_wrist"] == 12
    assert counts["/action/applied"] == 12 - 5  # context-only steps have no action
    assert meta, "robottt.episode metadata record missing"


def test_truncated_file_yields_complete_chunks_and_recovers(tmp_path):
    ep = make_episode(t=60, h=32, w=32)
    path = tmp_path / "ep.mcap"
    episode_log.write_episode(path, ep, chunk_size=8 * 1024)
    cut = tmp_path / "cut.mcap"
    size = os.path.getsize(path)
    with open(path, "rb") as f, open(cut, "wb") as g:
        g.write(f.read(size * 2 // 3))
    back = episode_log.read_episode(cut)
    assert back.truncation is not None and "truncated" in back.truncation
    assert 0 < len(back) < len(ep)
    assert_same(ep, back, steps=len(back))
    with pytest.raises(episode_log.CorruptLogError):
        episode_log.read_episode(cut, allow_truncated=False)
    fixed = tmp_path / "fixed.mcap"
    report = episode_log.recover(cut, fixed)
    assert report["steps"] == len(back)
    again = episode_log.read_episode(fixed)
    assert again.truncation is None and len(again) == len(back)


def test_not_a_log_and_bad_step(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap" * 10)
    with pytest.raises(episode_log.EpisodeLogError):
        episode_log.read_episode(junk)
    ep = make_episode(t=3)
    w = episode_log.EpisodeLogWriter(tmp_path / "w.mcap", episode_log.episode_meta(ep))
    w.write_step(0, state=ep.state[0], images=ep.images[0], is_first=True)
    with pytest.raises(episode_log.LogInputError):
        w.write_step(1, state=np.zeros(13, np.float32), images=ep.images[1], is_first=False)
    with pytest.raises(episode_log.LogInputError):
        w.write_step(1, state=ep.state[1], images=ep.images[1][:, :8], is_first=False)
    assert w.finish(success=False) == 1  # the bad steps wrote nothing
    back = episode_log.read_episode(tmp_path / "w.mcap")
    assert len(back) == 1 and back.success is False
