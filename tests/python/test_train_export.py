"""Export to model.safetensors (docs/design.md §5) and the validating loader."""

import json

import numpy as np
import pytest
import torch
from robottt.data.synthetic import cue_memory_dataset
from robottt.data.windows import normalization_stats
from robottt.export import (
    FORMAT_VERSION,
    KEY_CAMERAS,
    KEY_CONFIG,
    KEY_INSTRUCTION,
    KEY_NORMALIZATION,
    KEY_VERSION,
    load_safetensors,
    read_metadata,
    save_policy,
)
from robottt.model import PolicyConfig, RoboTTTPolicy
from robottt.train.cue_memory import CPU_OVERRIDES
from safetensors.torch import load_file, save_file

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    torch.manual_seed(3)
    cfg = PolicyConfig.preset("tiny", mixer="ttt_mlp", **CPU_OVERRIDES)
    eps, _ = cue_memory_dataset(4, 8, image_size=cfg.image_size)
    policy = RoboTTTPolicy(cfg, normalization_stats(eps))
    with torch.no_grad():  # make the weights differ from a fresh init
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("export") / "model.safetensors"
    save_policy(policy, path, ["top"], instruction="reach it")
    return policy, eps, path


def _step_chunks(policy, ep, steps=3):
    policy.reset()
    rng = np.random.default_rng(0)
    out = []
    for t in range(steps):
        obs = {
            "images": ep.images[t],
            "state": ep.state[t],
            "instruction": ep.instruction,
            "is_first": t == 0,
            "noise": rng.standard_normal((policy.cfg.horizon, policy.cfg.action_dim)).astype(
                np.float32
            ),
        }
        out.append(policy.step(obs))
    return np.stack(out)


def test_export_metadata_and_names(exported):
    policy, _, path = exported
    meta = read_metadata(path)
    assert meta[KEY_VERSION] == str(FORMAT_VERSION) == "1"
    assert PolicyConfig.from_json(meta[KEY_CONFIG]) == policy.cfg
    assert json.loads(meta[KEY_NORMALIZATION]) == policy.normalization
    assert json.loads(meta[KEY_CAMERAS]) == ["top"]
    assert meta[KEY_INSTRUCTION] == "reach it"
    tensors = load_file(str(path))
    sd = policy.state_dict()
    assert set(tensors) == set(sd)
    assert all(t.dtype == torch.float32 for t in tensors.values())
    for k, v in sd.items():
        torch.testing.assert_close(tensors[k], v.float(), rtol=0, atol=0)


def test_round_trip_same_actions(exported):
    policy, eps, path = exported
    loaded = load_safetensors(path)
    assert loaded.cfg == policy.cfg and loaded.normalization == policy.normalization
    np.testing.assert_array_equal(_step_chunks(loaded, eps[0]), _step_chunks(policy.eval(), eps[0]))


def _rewrite(path, out, mutate_tensors=None, mutate_meta=None):
    tensors = load_file(str(path))
    meta = read_metadata(path)
    if mutate_tensors:
        mutate_tensors(tensors)
    if mutate_meta:
        mutate_meta(meta)
    save_file(tensors, str(out), metadata=meta)
    return out


def test_all_tensor_mismatches_in_one_error(exported, tmp_path):
    _, _, path = exported

    def mutate(t):
        del t["head.registers"]
        t["head.action_pos"] = torch.zeros(3, 3)
        t["head.extra"] = torch.zeros(2)
        t["vl.cam_pos"] = t["vl.cam_pos"].double()
        t["head.no_state"] = torch.full_like(t["head.no_state"], float("nan"))

    bad = _rewrite(path, tmp_path / "bad.safetensors", mutate_tensors=mutate)
    with pytest.raises(ValueError) as e:
        load_safetensors(bad)
    msg = str(e.value)
    for part in (
        "5 problem(s)",
        "missing tensors: ['head.registers']",
        "unexpected tensors: ['head.extra']",
        "head.action_pos: shape [3, 3]",
        "vl.cam_pos: dtype float64",
        "head.no_state: has NaN/Inf",
    ):
        assert part in msg, (part, msg)


def test_config_mismatch_reports_every_tensor(exported, tmp_path):
    _, _, path = exported

    def wider(meta):
        cfg = json.loads(meta[KEY_CONFIG])
        cfg["d_model"] = 64
        meta[KEY_CONFIG] = json.dumps(cfg)

    bad = _rewrite(path, tmp_path / "wide.safetensors", mutate_meta=wider)
    with pytest.raises(ValueError, match="does not match its config") as e:
        load_safetensors(bad)
    assert "head.registers: shape [1, 32], expected [1, 64]" in str(e.value)
    assert "vl.patch_pos: shape" in str(e.value) and "head.action_pos: shape" in str(e.value)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda m: m.__setitem__(KEY_VERSION, "2"), "unknown robottt.format_version '2'"),
        (lambda m: m.pop(KEY_VERSION), "lacks 'robottt.format_version'"),
        (lambda m: m.__setitem__(KEY_CONFIG, '{"d_model": 33}'), "robottt.config is invalid"),
        (lambda m: m.__setitem__(KEY_CONFIG, '{"colour": 1}'), "unknown PolicyConfig fields"),
        (lambda m: m.pop(KEY_NORMALIZATION), "lacks 'robottt.normalization'"),
        (
            lambda m: m.__setitem__(KEY_NORMALIZATION, '{"state": {}}'),
            "robottt.normalization is invalid",
        ),
        (lambda m: m.__setitem__(KEY_CAMERAS, '["a", "b"]'), "names 2 cameras"),
    ],
)
def test_bad_metadata(exported, tmp_path, mutate, match):
    _, _, path = exported
    bad = _rewrite(path, tmp_path / "m.safetensors", mutate_meta=mutate)
    with pytest.raises(ValueError, match=match):
        load_safetensors(bad)


def test_not_a_safetensors_file(tmp_path):
    p = tmp_path / "x.safetensors"
    p.write_bytes(b"not safetensors at all")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        load_safetensors(p)
    with pytest.raises(ValueError, match="does not exist"):
        load_safetensors(tmp_path / "missing.safetensors")


def test_export_refuses_nan_weights(exported, tmp_path):
    policy, _, _ = exported
    broken = RoboTTTPolicy(policy.cfg, policy.normalization)
    with torch.no_grad():
        broken.head.registers[0, 0] = float("inf")
    with pytest.raises(ValueError, match="head.registers.*NaN/Inf"):
        save_policy(broken, tmp_path / "nan.safetensors", ["top"])
    with pytest.raises(ValueError, match="1 camera names for a config with n_cams = 1|camera"):
        save_policy(policy, tmp_path / "c.safetensors", ["a", "b"])


def test_engine_loads_the_export_and_agrees(exported):
    try:
        from robottt._engine import Policy
    except (ImportError, AttributeError) as e:
        pytest.skip(f"native engine not built here ({e}); `make setup` builds it")
    policy, eps, path = exported
    engine = Policy.load(str(path))
    assert engine.config == policy.cfg.to_dict()
    rng = np.random.default_rng(1)
    engine.reset()
    policy.eval().reset()
    ep = eps[0]
    for t in range(4):
        obs = {
            "images": ep.images[t],
            "state": ep.state[t],
            "instruction": ep.instruction,
            "is_first": t == 0,
            "noise": rng.standard_normal((policy.cfg.horizon, policy.cfg.action_dim)).astype(
                np.float32
            ),
        }
        np.testing.assert_allclose(engine.step(obs), policy.step(obs), rtol=1e-4, atol=1e-5)
