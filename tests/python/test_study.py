"""The study machinery (docs/studies.md): plans, keys, Wilson intervals, the CLI, and the
smoke size of every study end to end (its table, JSON and plot exist and agree)."""

import json
import math
import os
import shutil
from pathlib import Path

import pytest
from robottt.study import EVAL_SEED, STUDIES
from robottt.study.__main__ import main
from robottt.study.plan import Run, wilson

ROOT = Path(__file__).resolve().parents[2]


def test_wilson_interval_matches_the_closed_form():
    lo, hi = wilson(8, 20)
    assert (round(lo, 4), round(hi, 4)) == (0.2188, 0.6134)
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    assert wilson(0, 0) == (0.0, 1.0)
    lo, hi = wilson(50, 50)
    assert hi == 1.0 and math.isclose(lo, 0.9287, abs_tol=1e-4)


def test_a_small_chance_is_printed_with_its_digits():
    from robottt.study.report import _percent

    # sequence-recall k = 6 at 4 pads: 1 / (4 * 3^5), which "0%" would hide.
    assert _percent(1 / 972) == "0.1%"
    assert (_percent(0.25), _percent(0.0), _percent(1 / 24)) == ("25%", "0%", "4%")


def test_plans_have_distinct_keys_and_reach_their_parents():
    for study in STUDIES.values():
        for size in study.module.SIZES.values():
            cells = study.module.plan(size, 100_000)
            keys = [c.key() for c in cells]
            assert len(set(keys)) == len(keys), study.name
            runs = {c.run.key() for c in cells}
            for c in cells:
                p = c.run.parent
                while p is not None:  # a parent is a run of the same arm at an earlier setting
                    assert p.arm == c.run.arm
                    p = p.parent
            assert len(runs) <= len(cells)
            # the evaluation seeds never change a run, only its cells
            again = study.module.plan(size, 200_000)
            assert {c.run.key() for c in again} == runs
            assert not {c.key() for c in again} & set(keys)


def test_a_run_of_an_unknown_arm_is_refused():
    mh = STUDIES["memory-horizon"].module
    cell = mh.plan(mh.SIZES["smoke"], 0)[0]
    with pytest.raises(ValueError, match="unknown arm 'lstm'"):
        Run("lstm", {}, 0, cell.run.data, cell.run.recipe)


def test_cli_names_bad_input(capsys):
    with pytest.raises(SystemExit) as e:
        main(["no-such-study"])
    assert e.value.code == 2 and "unknown study 'no-such-study'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["memory-horizon", "--workers", "0"])
    assert main(["--list"]) == 0
    assert "memory-horizon" in capsys.readouterr().out
    assert main(["memory-horizon", "--estimate"]) == 0
    out = capsys.readouterr().out
    assert "core-hours" in out and "ttt_mlp" in out


def test_only_selects_cells_by_arm_setting_and_seed(capsys):
    from robottt.study.__main__ import parse_selector, selected

    mh = STUDIES["memory-horizon"].module
    cells = mh.plan(mh.SIZES["full"], EVAL_SEED, None)
    pick = [parse_selector("gdn/delay=256/s1")]
    chosen = [c for c in cells if selected(c, pick)]
    assert [(c.arm_name, c.run.setting, c.run.train_seed) for c in chosen] == [
        ("gdn", {"delay": 256}, 1)
    ]
    every_gdn = [c for c in cells if selected(c, [parse_selector("gdn")])]
    assert len(every_gdn) > 1 and all(c.arm_name == "gdn" for c in every_gdn)
    assert parse_selector("ttt_mlp/s2") == ("ttt_mlp", None, 2)
    for bad in ("", "gdn/delay", "gdn/x=1/s1/extra", "/s1"):
        with pytest.raises(ValueError, match="--only"):
            parse_selector(bad)
    with pytest.raises(SystemExit):
        main(["memory-horizon", "--only", "gdn/nonsense"])
    assert "neither KEY=VALUE nor sSEED" in capsys.readouterr().err
    assert main(["memory-horizon", "--only", "no_such_arm", "--no-train"]) == 2
    assert "selects none" in capsys.readouterr().err


def check_step_loss(cache, tmp_path, capsys):
    """robottt.study.step_loss on a fine-tune of the smoke cache: its parent's per-step loss on
    the fine-tune's first batch, whose mean is the fine-tune's first logged loss."""
    from robottt.study import step_loss

    runs = [d for d in sorted(cache.glob("run-*")) if "init" in read_run(d)["train_args"]]
    assert runs, "the smoke memory-horizon has no curriculum fine-tune"
    child = runs[0]
    first = json.loads((child / "metrics.jsonl").read_text().splitlines()[0])["loss"]
    capsys.readouterr()
    js, png = tmp_path / "step_loss.json", tmp_path / "step_loss.png"
    assert step_loss.main([str(child), "--json", str(js), "--plot", str(png)]) == 0
    doc = json.loads(js.read_text())
    assert doc["ranges"][0]["loss"] == pytest.approx(first, rel=0.02)
    parent = read_run(Path(read_run(child)["train_args"]["init"]).parent)
    cue = STUDIES["memory-horizon"].module.STATION["cue_steps"]
    assert cue + parent["setting"]["delay"] in doc["edges"]
    assert png.stat().st_size > 1000 and "steps [" in capsys.readouterr().out
    assert step_loss.main([str(tmp_path)]) == 2  # not a run directory: said, nothing written
    # The study moved (a clone elsewhere): run.json's paths are found again by name.
    moved, away = tmp_path / "elsewhere" / "cache", cache.with_name("cache-away")
    shutil.copytree(cache, moved)
    cache.rename(away)
    try:
        js2 = tmp_path / "moved.json"
        assert step_loss.main([str(moved / child.name), "--json", str(js2)]) == 0
        assert json.loads(js2.read_text())["ranges"] == doc["ranges"]
        shutil.rmtree(moved / read_run(moved / child.name)["train_args"]["data"].split("/")[-1])
        assert step_loss.main([str(moved / child.name)]) == 2  # its data gone: said
        assert "not here nor beside the run" in capsys.readouterr().err
    finally:
        away.rename(cache)


def check_memory_span(out):
    """The memory-span diagnostic over the smoke study's store: a record per one-segment
    run and wait, a table and a plot; a rerun probes nothing again (its cache)."""
    from robottt.study import memory_span

    runs = memory_span.store_runs(out / "store", ("ttt_mlp",))
    # D = 8, D = 16 and its second seed; the 16-step-segment diagnostic is left out.
    assert sorted((td, s) for _, td, s, _ in runs) == [(8, 0), (16, 0), (16, 1)]
    args = ["--out", str(out), "--arms", "ttt_mlp", "--delays", "4", "8", "--reps", "1"]
    assert memory_span.main([*args, "--no-progress"]) == 0
    recs = json.loads((out / "span.json").read_text())
    assert len(recs) == 2 * len(runs)
    for r in recs:
        assert r["n"] == 4 and r["accuracy"] == r["hits"] / 4 and r["chance"] == 0.25
        assert sum(map(sum, r["confusion"])) == 4
    assert (out / "span.png").stat().st_size > 1000
    assert f"| `ttt_mlp` | {runs[0][1]} | {runs[0][2]} |" in (out / "span.md").read_text()
    cached = sorted((out / "cache" / "span").iterdir())
    assert memory_span.main([*args, "--no-progress"]) == 0
    assert sorted((out / "cache" / "span").iterdir()) == cached
    assert json.loads((out / "span.json").read_text()) == recs
    assert memory_span.main(["--out", str(out), "--arms", "kv_attention"]) == 2


def read_run(d):
    return json.loads((Path(d) / "run.json").read_text())


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_smoke_study_writes_a_table_json_and_plot_that_agree(name, tmp_path, capsys):
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = tmp_path / name
    assert (
        main([name, "--size", "smoke", "--out", str(out), "--no-progress", "--workers", "1"]) == 0
    )
    doc = json.loads((out / "results.json").read_text())
    study = STUDIES[name]
    cells = study.module.plan(study.module.SIZES["smoke"], 100_000)
    assert doc["study"] == name and doc["size"] == "smoke" and doc["cells_missing"] == 0
    assert len(doc["records"]) == len(cells)
    table = (out / "results.md").read_text()
    for r in doc["records"]:
        for key in ("study", "arm", "mixer", "setting", "train_seed", "episodes", "successes"):
            assert key in r
        assert r["success_rate"] == r["successes"] / r["episodes"]
        assert tuple(r["ci95"]) == pytest.approx(wilson(r["successes"], r["episodes"]))
        assert f"({r['successes']}/{r['episodes']};" in table
        assert f"| `{r['arm']}` | {r['train_seed']} |" in table
    assert (out / "success.png").stat().st_size > 1000
    if name == "memory-horizon":  # per cue and the touch rate, a table of their own
        assert "touch any pad" in table and "; touched " in table
        check_step_loss(out / "cache", tmp_path, capsys)
        check_memory_span(out)
    if name == "perturbation":  # the study's measure, a table of its own
        assert "Reinstalled (" in table
        for r in doc["records"]:
            assert f"({r['reinstalled_count']}/{r['removals']};" in table
    if name == "context-scaling":  # stages, and the first part by the cue's first part
        assert "Stages completed (" in table
        for r in doc["records"]:
            first = r["first_right_by_part"].values()
            assert sum(v["episodes"] for v in first) == r["episodes"]
            assert sum(v["right"] for v in first) == round(r["at_least"][0] * r["episodes"])
    # A rerun trains and evaluates nothing: the same records from the cache.
    capsys.readouterr()
    assert (
        main([name, "--size", "smoke", "--out", str(out), "--no-progress", "--workers", "1"]) == 0
    )
    again = json.loads((out / "results.json").read_text())
    assert [r["successes"] for r in again["records"]] == [r["successes"] for r in doc["records"]]
    # A cell whose evaluation is gone (from the cache and the store) is evaluated again;
    # nothing else is redone.
    evals = sorted((out / "cache").glob("eval-*.json"))
    evals[0].unlink()
    (out / "store" / evals[0].name).unlink()
    assert (
        main(
            [
                name,
                "--size",
                "smoke",
                "--out",
                str(out),
                "--no-progress",
                "--workers",
                "1",
                "--no-train",
            ]
        )
        == 0
    )
    assert evals[0].exists()
    third = json.loads((out / "results.json").read_text())
    assert [r["successes"] for r in third["records"]] == [r["successes"] for r in doc["records"]]
    # A fresh checkout holds the store only: the report comes back whole without training.
    shutil.rmtree(out / "cache")
    capsys.readouterr()
    assert main([name, "--size", "smoke", "--out", str(out), "--no-progress", "--no-train"]) == 0
    assert "stored or parked runs and evaluations copied" in capsys.readouterr().out
    fourth = json.loads((out / "results.json").read_text())
    assert fourth["cells_missing"] == 0
    assert [r["successes"] for r in fourth["records"]] == [r["successes"] for r in doc["records"]]


def test_video_imitation_holds_out_configurations_from_training():
    """The split is fixed in code: a quarter (rounded up) of the configurations held out;
    training episodes only of seen ones; each evaluation cell's seeds only of its own."""
    from robottt.study import video_imitation as vi

    seen, held = vi.split(vi.STATION)
    configs = vi.configurations(vi.STATION)
    assert len(configs) == 4 * 3 * 3 and len(held) == math.ceil(len(configs) / 4)
    assert not set(seen) & set(held) and len(seen) + len(held) == len(configs)
    assert vi.split(vi.STATION) == (seen, held)  # seeded: the same split every time
    cells = vi.plan(vi.SIZES["full"], 100_000)
    train_configs = {vi.configuration_of(s, vi.STATION) for s in cells[0].run.data.seeds}
    assert train_configs <= set(seen) and len(cells[0].run.data.seeds) == 128
    for c in cells:
        want = set(held) if c.fields["configurations"] == "held_out" else set(seen)
        assert {vi.configuration_of(s, vi.STATION) for s in c.seeds} <= want
        assert len(c.seeds) == c.episodes == 50 and min(c.seeds) >= 100_000
    control = [c for c in cells if c.arm_name == "ttt_mlp_other_video"]
    assert len(control) == 1 and control[0].extra == {"preroll": "other"}


def test_a_parked_run_resumes_elsewhere_to_the_weights_of_an_uninterrupted_one(tmp_path):
    """A run cut off with its machine (parked, the cache then lost) resumes from the store
    on a fresh cache and ends with the same weights, bit for bit, as one never stopped."""
    from robottt.study import stages
    from robottt.train import loop
    from robottt.train.metrics import read_jsonl
    from safetensors.torch import load_file

    os.environ.setdefault("MUJOCO_GL", "egl")
    cs = STUDIES["context-scaling"].module
    base = cs.plan(cs.SIZES["smoke"], 0)[0].run
    run = Run(base.arm, base.setting, 0, base.data, {**base.recipe, "steps": 4, "warmup": 1})
    first, fresh, whole, store = (tmp_path / x for x in ("first", "fresh", "whole", "store"))
    stages.record_data(first, [run.data], 1, False)
    for cache in (fresh, whole):
        shutil.copytree(stages.data_dir(first, run.data), stages.data_dir(cache, run.data))
    # The first machine trains two steps of four, checkpointing each, and goes away.
    d = stages._write_run_json(first, run)
    cut = loop.TrainConfig(
        out=str(d),
        threads=1,
        progress=False,
        resume=True,
        stop_after=2,
        **stages._targs(first, run, 1),
    )
    loop.train(cut)
    assert stages.park(first, store, [run]) == [(d.name, 2)]
    assert stages.park(first, store, [run]) == []  # nothing newer than what is parked
    assert (stages.park_dir(store, d.name) / "ckpt.pt").exists()
    # A fresh machine: the parked checkpoint comes in with the store and resumes at step 3.
    assert stages.hydrate(store, fresh) == 1
    stages.train_runs(fresh, [run], 1, False, store)
    assert stages.run_done(fresh, run) and (store / d.name / "model.safetensors").exists()
    assert not stages.park_dir(store, d.name).exists()  # finished: its parked copy is gone
    steps = [r["step"] for r in read_jsonl(stages.run_dir(fresh, run) / "metrics.jsonl")]
    assert steps == sorted(set(steps)) and steps[-1] == 4
    assert len(read_run(stages.run_dir(fresh, run))["starts"]) == 2
    assert "starting fresh" not in (stages.run_dir(fresh, run) / "train.log").read_text()
    stages.train_runs(whole, [run], 1, False, None)
    resumed = load_file(stages.run_dir(fresh, run) / "model.safetensors")
    never_stopped = load_file(stages.run_dir(whole, run) / "model.safetensors")
    assert resumed.keys() == never_stopped.keys()
    for k, v in resumed.items():
        assert v.equal(never_stopped[k]), k
