"""LeRobot v3.0 in and out (docs/lerobot.md): round trips, the mapping's units, errors that
name the problem, the decode cache, the trainer on imported data, and no network at all.

The cases with the real ``lerobot`` package are marked slow: they need its own venv
(``make lerobot-venv``: Python 3.12, ``lerobot[dataset]``), which they build once."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyarrow")
pytest.importorskip("av")

from robottt.data import Episode  # noqa: E402
from robottt.data.lerobot import (  # noqa: E402
    LeRobotFormatError,
    Mapping,
    export_episodes,
    load_lerobot,
    read_info,
)

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    """Any connection to a non-loopback address fails the test; the hub is offline."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    real = socket.socket.connect

    def guarded(self, address):
        host = address[0] if isinstance(address, tuple) else address
        if isinstance(host, str) and host not in ("127.0.0.1", "::1", "localhost"):
            if self.family in (socket.AF_INET, socket.AF_INET6):
                raise AssertionError(f"network access to {address} during a LeRobot test")
        return real(self, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)


@pytest.fixture(scope="module")
def station_episodes():
    """Three reach-cued episodes of the station at 32×32, one with a policy chunk and a
    context-only pre-roll, so every column of ours is exercised."""
    from robottt.sim.record import record_episode

    eps = [record_episode("reach-cued", seed, image_size=32) for seed in range(3)]
    ep = eps[1]
    t = len(ep)
    rng = np.random.default_rng(0)
    ep.action_chunk = rng.normal(size=(t, 4, ep.action_dim)).astype(np.float32)
    ep.context_only[:3] = True
    ep.state[:3] = 0
    ep.action[:3] = 0
    ep.supervise[:3] = False
    ep.source[:3] = 3
    ep.stamp_ns = (np.arange(t, dtype=np.uint64) * 33_333_333) + np.uint64(1 << 40)
    for e in (eps[0], eps[2]):
        e.action_chunk = np.repeat(e.action[:, None], 4, axis=1)
        e.stamp_ns = np.arange(len(e), dtype=np.uint64) * 33_333_333
    return eps


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255**2 / mse)


FIELDS = ("state", "action", "is_first", "context_only", "supervise", "source", "stage")


def test_lossless_round_trip_is_bit_exact(station_episodes, tmp_path):
    s = export_episodes(station_episodes, tmp_path / "ds", codec="lossless", progress=False)
    assert s["episodes"] == 3 and s["frames"] == sum(len(e) for e in station_episodes)
    back = load_lerobot(tmp_path / "ds", progress=False)
    for a, b in zip(station_episodes, back):
        for k in FIELDS:
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
        np.testing.assert_array_equal(a.images, b.images)
        np.testing.assert_array_equal(a.action_chunk, b.action_chunk)
        np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)
        assert b.state.dtype == np.float32 and b.images.dtype == np.uint8
        assert (a.instruction, a.task, a.seed, a.success, a.fps, a.camera_names) == (
            b.instruction,
            b.task,
            b.seed,
            b.success,
            b.fps,
            b.camera_names,
        )


def test_default_codec_keeps_40_db_and_exact_numbers(station_episodes, tmp_path):
    export_episodes(station_episodes, tmp_path / "ds", progress=False)
    back = load_lerobot(tmp_path / "ds", progress=False)
    for a, b in zip(station_episodes, back):
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.action, b.action)
        assert _psnr(a.images, b.images) >= 40.0
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.top"]["info"]["video.codec"] == "h264"


def test_the_layout_is_lerobots(station_episodes, tmp_path):
    """What LeRobot's loader relies on: counts, the data columns = the non-video features,
    the tasks' pandas index, the episodes' rows and their video spans."""
    import pyarrow.parquet as pq

    export_episodes(station_episodes, tmp_path / "ds", codec="lossless", progress=False)
    root = tmp_path / "ds"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    assert data.num_rows == info["total_frames"]
    assert data.column_names == [k for k, f in info["features"].items() if f["dtype"] != "video"]
    assert data.schema.field("observation.state").type.list_size == 14
    ts = data.column("timestamp").to_numpy()
    fi = data.column("frame_index").to_numpy()
    np.testing.assert_allclose(ts, (fi / 30.0).astype(np.float32))
    assert data.column("index").to_pylist() == list(range(info["total_frames"]))
    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    meta = read_info(root)
    prev_to = 0.0
    for i, (row, ep) in enumerate(zip(meta.episodes, station_episodes)):
        assert row["episode_index"] == i and row["length"] == len(ep)
        assert row["videos/observation.images.top/from_timestamp"] == pytest.approx(prev_to)
        prev_to = row["videos/observation.images.top/to_timestamp"]
        assert prev_to - row["videos/observation.images.top/from_timestamp"] == pytest.approx(
            len(ep) / 30.0
        )
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)
    allstate = np.concatenate([e.state for e in station_episodes])
    np.testing.assert_allclose(
        stats["observation.state"]["mean"], allstate.mean(0), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(
        stats["observation.state"]["std"], allstate.std(0), rtol=1e-4, atol=1e-6
    )


def test_files_roll_over_at_their_size(station_episodes, tmp_path):
    export_episodes(
        station_episodes,
        tmp_path / "ds",
        codec="lossless",
        data_files_size_in_mb=1e-6,
        video_files_size_in_mb=1e-6,
        progress=False,
    )
    root = tmp_path / "ds"
    assert len(list((root / "data").rglob("*.parquet"))) == 3
    assert len(list((root / "videos").rglob("*.mp4"))) == 3
    back = load_lerobot(root, progress=False)
    for a, b in zip(station_episodes, back):
        np.testing.assert_array_equal(a.images, b.images)


def test_export_overwrites_nothing_and_leaves_nothing_when_it_fails(station_episodes, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    with pytest.raises(FileExistsError, match="overwrites nothing"):
        export_episodes(station_episodes, out, progress=False)
    assert (out / "mine.txt").read_text() == "keep"
    odd = Episode(
        **{**station_episodes[0].__dict__, "images": station_episodes[0].images[:, :, :16, :16]}
    )
    with pytest.raises(ValueError, match="does not fit episode 0"):
        export_episodes([station_episodes[0], odd], tmp_path / "other", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_decoded_frames_are_cached(station_episodes, tmp_path, monkeypatch):
    export_episodes(station_episodes[:1], tmp_path / "ds", progress=False)
    first = load_lerobot(
        tmp_path / "ds", image_size=16, cache_dir=tmp_path / "cache", progress=False
    )
    assert len(list((tmp_path / "cache").glob("*.frames.npy"))) == 1

    def no_decode(*a, **k):
        raise AssertionError("decoded again")

    monkeypatch.setattr("robottt.data.lerobot.read.decode_video", no_decode)
    again = load_lerobot(
        tmp_path / "ds", image_size=16, cache_dir=tmp_path / "cache", progress=False
    )
    np.testing.assert_array_equal(first[0].images, again[0].images)
    assert again[0].images.shape[2:4] == (16, 16)


def _foreign(tmp_path: Path, station_episodes, *, codebase="v3.0") -> Path:
    """A dataset as another tool writes it: degrees, a gripper in 0…100, its own names,
    no meta/robottt.json, a 48×32 camera."""
    export_episodes(station_episodes[:2], tmp_path / "f", codec="lossless", progress=False)
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "f"
    (root / "meta" / "robottt.json").unlink()
    p = root / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(p)
    grip = np.zeros(14, bool)
    grip[[6, 13]] = True
    for name in ("observation.state", "action"):
        v = np.stack(t.column(name).to_numpy(zero_copy_only=False)).astype(np.float64)
        v = np.where(grip, v * 100.0, np.rad2deg(v)).astype(np.float32)
        arr = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), 14)
        t = t.set_column(t.column_names.index(name), name, arr)
    pq.write_table(t, p)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = codebase
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


MAP = {
    "cameras": {"top": "observation.images.top"},
    "joint_units": "deg",
    "gripper": {"closed": 0.0, "open": 100.0},
}


def test_a_foreign_dataset_needs_its_units_declared(station_episodes, tmp_path):
    root = _foreign(tmp_path, station_episodes)
    with pytest.raises(LeRobotFormatError, match="not written by robottt"):
        load_lerobot(root, progress=False)
    with pytest.raises(LeRobotFormatError, match="joint units"):
        load_lerobot(root, Mapping(cameras=MAP["cameras"]), progress=False)
    with pytest.raises(LeRobotFormatError, match="gripper convention"):
        load_lerobot(root, Mapping(cameras=MAP["cameras"], joint_units="deg"), progress=False)
    with pytest.raises(LeRobotFormatError, match="not joint angles"):
        load_lerobot(root, Mapping(**{**MAP, "joint_units": "rad"}), progress=False)
    with pytest.raises(LeRobotFormatError, match="declared range is wrong"):
        load_lerobot(
            root, Mapping(**{**MAP, "gripper": {"closed": 0.0, "open": 1.0}}), progress=False
        )
    back = load_lerobot(root, Mapping(**MAP), progress=False)
    for a, b in zip(station_episodes, back):
        np.testing.assert_allclose(b.state, a.state, atol=1e-5)
        np.testing.assert_allclose(b.action, a.action, atol=1e-5)
    flipped = Mapping(**{**MAP, "gripper": {"closed": 100.0, "open": 0.0}})
    b = load_lerobot(root, flipped, progress=False)[0]
    np.testing.assert_allclose(b.state[:, 6], 1 - station_episodes[0].state[:, 6], atol=1e-5)


def test_a_mapping_file_selects_and_orders_by_name(station_episodes, tmp_path):
    root = _foreign(tmp_path, station_episodes)
    names = [f"right_joint_{i}.pos" for i in range(6)] + ["right_gripper.pos"]
    f = tmp_path / "map.toml"
    f.write_text(
        'joint_units = "deg"\n'
        "gripper = { closed = 0.0, open = 100.0 }\n"
        f"state_names = {json.dumps(names)}\n"
        f"action_names = {json.dumps(names)}\n"
        'instruction = "touch it"\n'
        "[cameras]\n"
        'top = "observation.images.top"\n'
    )
    b = load_lerobot(root, Mapping.load(f), progress=False)[0]
    assert b.state.shape[1] == 7 and b.instruction == "touch it"
    np.testing.assert_allclose(b.state, station_episodes[0].state[:, 7:], atol=1e-5)
    f.write_text('joint_units = "deg"\nbogus = 1\n[cameras]\ntop = "x"\n')
    with pytest.raises(ValueError, match="unknown keys"):
        Mapping.load(f)
    with pytest.raises(LeRobotFormatError, match="not a video or image feature"):
        load_lerobot(root, Mapping(**{**MAP, "cameras": {"top": "observation.images.wrist"}}))


def test_crop_and_squash_resizes(station_episodes, tmp_path):
    root = tmp_path / "wide"
    ep = station_episodes[0]
    wide = Episode(**{**ep.__dict__, "images": np.concatenate([ep.images] * 2, axis=3)})  # 32×64
    export_episodes([wide], root, codec="lossless", progress=False)
    with pytest.raises(LeRobotFormatError, match="give image_size"):
        load_lerobot(root, progress=False)
    crop = load_lerobot(
        root,
        Mapping(
            **{
                **MAP,
                "joint_units": "rad",
                "gripper": {"closed": 0.0, "open": 1.0},
                "resize": "crop",
            }
        ),
        image_size=32,
        progress=False,
    )[0]
    # The centred 32×32 square of two tiled copies is the right half of one and the left
    # half of the next: exactly the original shifted by 16 columns.
    np.testing.assert_array_equal(crop.images[:, 0], np.roll(ep.images[:, 0], 16, axis=2))
    squash = load_lerobot(root, image_size=32, progress=False)[0]
    assert squash.images.shape == ep.images.shape


def test_other_versions_and_broken_files_are_refused(station_episodes, tmp_path):
    root = _foreign(tmp_path, station_episodes, codebase="v2.1")
    with pytest.raises(LeRobotFormatError, match="v2.1.*v3.0"):
        read_info(root)
    with pytest.raises(LeRobotFormatError, match="no meta/info.json"):
        read_info(tmp_path)
    export_episodes(station_episodes[:1], tmp_path / "ok", progress=False)
    (tmp_path / "ok" / "meta" / "info.json").write_text("{not json")
    with pytest.raises(LeRobotFormatError, match="not JSON"):
        read_info(tmp_path / "ok")
    export_episodes(station_episodes[:1], tmp_path / "cut", progress=False)
    video = next((tmp_path / "cut" / "videos").rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[:200])
    with pytest.raises(LeRobotFormatError, match="video"):
        load_lerobot(tmp_path / "cut", progress=False)


def test_cli_info_export_import(station_episodes, tmp_path):
    from robottt.episode_log import write_episode

    logs = tmp_path / "logs"
    logs.mkdir()
    for i, ep in enumerate(station_episodes):
        write_episode(logs / f"ep{i}.mcap", ep)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    run = [sys.executable, "-m", "robottt.data.lerobot"]
    r = subprocess.run(
        run + ["export", str(logs), "--out", str(tmp_path / "ds"), "--codec", "lossless"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    r = subprocess.run(
        run + ["info", str(tmp_path / "ds")], capture_output=True, text=True, env=env
    )
    assert r.returncode == 0 and "3 episodes" in r.stdout and "written by robottt" in r.stdout
    r = subprocess.run(
        run + ["import", str(tmp_path / "ds"), "--cache", str(tmp_path / "c")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0 and "timesteps/s" in r.stdout, r.stderr
    r = subprocess.run(
        run + ["export", str(logs), "--out", str(tmp_path / "ds")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 2 and "overwrites nothing" in r.stderr
    back = load_lerobot(tmp_path / "ds", progress=False)
    meta = json.loads((tmp_path / "ds" / "meta" / "robottt.json").read_text())
    assert meta["episodes"][0]["source_file"].endswith("ep0.mcap")
    np.testing.assert_array_equal(back[1].images, station_episodes[1].images)


def test_trainer_reads_lerobot_and_validates_on_held_out_episodes(station_episodes, tmp_path):
    from robottt.train.loop import TrainConfig, train

    export_episodes(station_episodes, tmp_path / "ds", progress=False)
    out = tmp_path / "run"
    cfg = TrainConfig(
        out=str(out),
        data=f"lerobot:{tmp_path / 'ds'}",
        config_overrides={"image_size": 32},
        context=16,
        segment=8,
        steps=2,
        batch_size=2,
        val_episodes=1,
        val_every=1,
        progress=False,
        export=False,
    )
    s = train(cfg)
    val = [json.loads(x) for x in (out / "val.jsonl").read_text().splitlines()]
    assert [r["step"] for r in val] == [1, 2]
    for r in val:
        assert np.isfinite(r["val_loss"]) and r["val_action_err"] > 0
        assert len(r["val_action_err_h"]) == 16 and r["val_steps"] > 0
    assert {"step": 2, **s["val"]} == val[-1] and (out / "loss.png").is_file()
    with pytest.raises(ValueError, match="leaves no training episode"):
        train(TrainConfig(**{**cfg.__dict__, "out": str(tmp_path / "r2"), "val_episodes": 3}))


# ---- the real lerobot package (its own venv; slow) ----------------------------------------


def _lerobot(*args) -> subprocess.CompletedProcess:
    if not LEROBOT_PY.exists():  # built once (Python 3.12, lerobot[dataset]; about 4 GB)
        subprocess.run(["make", "-s", "lerobot-venv"], cwd=ROOT, check=True, timeout=3600)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    env.pop("PYTHONPATH", None)
    peer = Path(__file__).with_name("lerobot_peer.py")
    r = subprocess.run(
        [str(LEROBOT_PY), str(peer), *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


@pytest.mark.slow
def test_a_dataset_written_by_lerobot_is_read_and_trained_on(tmp_path):
    from robottt.train.loop import TrainConfig, train

    _lerobot("write", tmp_path / "theirs")
    m = Mapping(
        cameras={"top": "observation.images.top"},
        joint_units="rad",
        gripper={"closed": 0.0, "open": 1.0},
    )
    eps = load_lerobot(tmp_path / "theirs", m, progress=False)
    assert [len(e) for e in eps] == [20, 25, 30]
    assert [e.instruction for e in eps] == ["task 0", "task 1", "task 0"]
    from lerobot_peer import frame  # the peer's own rule for its frames

    for e, ep in enumerate(eps):
        want = [frame(e, t) for t in range(len(ep))]
        np.testing.assert_array_equal(ep.state, np.stack([q for _, q in want]))
        np.testing.assert_array_equal(ep.action, np.stack([q for _, q in want]) + np.float32(0.01))
        imgs = np.stack([im for im, _ in want])
        assert _psnr(ep.images[:, 0], imgs) > 30  # their AV1 at crf 30
        # Each frame is the one at its own timestamp, not a neighbour.
        for t in range(1, len(ep) - 1):
            here = _psnr(ep.images[t, 0], imgs[t])
            assert here > max(
                _psnr(ep.images[t, 0], imgs[t - 1]), _psnr(ep.images[t, 0], imgs[t + 1])
            )
    assert eps[0].images.shape == (20, 1, 32, 32, 3)
    mapfile = tmp_path / "map.json"
    mapfile.write_text(json.dumps(m.to_dict()))
    s = train(
        TrainConfig(
            out=str(tmp_path / "run"),
            data=f"lerobot:{tmp_path / 'theirs'}",
            lerobot_mapping=str(mapfile),
            config_overrides={"image_size": 32},
            context=16,
            segment=8,
            steps=3,
            batch_size=2,
            progress=False,
            export=False,
        )
    )
    assert s["step"] == 3 and np.isfinite(s["final_loss"])


@pytest.mark.slow
def test_what_we_export_is_opened_by_lerobot(station_episodes, tmp_path):
    export_episodes(station_episodes, tmp_path / "ours", progress=False)
    _lerobot("read", tmp_path / "ours", tmp_path / "out.json")
    got = json.loads((tmp_path / "out.json").read_text())
    total = sum(len(e) for e in station_episodes)
    assert got["len"] == total and got["episodes"] == 3
    np.testing.assert_array_equal(
        np.array(got["state"], np.float32), np.concatenate([e.state for e in station_episodes])
    )
    np.testing.assert_array_equal(
        np.array(got["action"], np.float32), np.concatenate([e.action for e in station_episodes])
    )
    theirs = np.array(got["image"]).transpose(0, 2, 3, 1)  # CHW → HWC
    ours = load_lerobot(tmp_path / "ours", progress=False)
    np.testing.assert_array_equal(theirs, np.concatenate([e.images[:, 0] for e in ours]))
    assert set(got["task"]) == {station_episodes[0].instruction}
    shutil.rmtree(tmp_path / "ours")


def test_av1_with_episodes_shorter_than_its_look_ahead(station_episodes, tmp_path):
    """SVT-AV1 writes nothing for its first frames: a short episode must not trip the
    file-size check of the rollover (a regression)."""
    ep = station_episodes[0]
    short = Episode(
        **{
            **ep.__dict__,
            **{k: getattr(ep, k)[:5] for k in ("images", "state", "action", "is_first")},
            **{k: getattr(ep, k)[:5] for k in ("context_only", "supervise", "source", "stage")},
            "action_chunk": ep.action_chunk[:5],
            "stamp_ns": ep.stamp_ns[:5],
        }
    )
    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    export_episodes([short, short], tmp_path / "ds", codec="av1", progress=False)
    # SVT-AV1 makes a root caller's thread SCHED_FIFO 99; the writer puts it back.
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
    back = load_lerobot(tmp_path / "ds", progress=False)
    assert [len(e) for e in back] == [5, 5]
    assert _psnr(back[0].images, short.images) > 25
