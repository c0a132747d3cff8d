"""Security posture: nothing from outside is ever unpickled.

Checkpoints are safetensors, logs MCAP, network and shared-memory payloads fixed layouts
or msgpack; the trainer's own resume file is the one ``torch.load``, with
``weights_only=True``. This scans every Python source of the package, the benches and
the tests for the ways a pickle gets loaded."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SOURCES = sorted(
    p
    for d in ("python", "benches", "tests")
    for p in (ROOT / d).rglob("*.py")
    if "__pycache__" not in p.parts
)
# Loading that runs pickle: the module itself, its relatives, and numpy's opt-in.
FORBIDDEN = re.compile(
    r"\bimport (c?pickle|dill|joblib|marshal|shelve)\b"
    r"|\bfrom (c?pickle|dill|joblib|marshal|shelve) import"
    r"|allow_pickle\s*=\s*True|\.load_pickle\(|pd\.read_pickle"
)
TORCH_LOAD = re.compile(r"torch\.load\(([^)]*)\)")


def test_no_module_loads_a_pickle():
    assert len(SOURCES) > 50, "the scan found too few files: is the layout still right?"
    bad = []
    for p in SOURCES:
        if p.name == Path(__file__).name:
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if FORBIDDEN.search(line):
                bad.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, "pickle loading in the sources:\n" + "\n".join(bad)


def test_torch_load_only_with_weights_only_on_the_trainers_resume_file():
    calls = []
    for p in SOURCES:
        if p.name == Path(__file__).name:
            continue
        for m in TORCH_LOAD.finditer(p.read_text()):
            calls.append((p.relative_to(ROOT).as_posix(), m.group(1)))
    assert calls, "no torch.load found at all: is the pattern still right?"
    for where, args in calls:
        assert "weights_only=True" in args, f"{where}: torch.load({args}) without weights_only=True"
    # The trainer's checkpoint module, and tests that read the checkpoints the trainer wrote.
    others = {w for w, _ in calls} - {"python/robottt/train/checkpoint.py"}
    assert all(w.startswith("tests/") for w in others), calls


def test_numpy_loads_refuse_pickles_explicitly():
    for p in SOURCES:
        if p.name == Path(__file__).name:
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if re.search(r"\bnp\.load\(", line):
                assert "allow_pickle=False" in line, f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
