"""benches/transport.py reads the Rust client's figures from the Rust bench's output."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def load_bench():
    spec = importlib.util.spec_from_file_location(
        "transport_bench", ROOT / "benches" / "transport.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_parses_the_rust_clients_lines_as_printed_by_transport_rs():
    src = (ROOT / "crates" / "robottt-serve" / "benches" / "transport.rs").read_text()
    # The format string of transport.rs, so a change to it breaks this test.
    assert (
        '"iceoryx2 round trip, Rust client, spin daemon {spin_us} us client {client_spin_us} us, '
        'n={}: p50 {:.1} us, p90 {:.1} us, p99 {:.1} us, max {:.1} us ({:.1} s, {:.2} s CPU)"'
    ) in src
    out = (
        "warming up\n"
        "iceoryx2 round trip, Rust client, spin daemon 0 us client 0 us, n=19500: "
        "p50 121.8 us, p90 300.2 us, p99 530.7 us, max 2210.0 us (3.1 s, 2.93 s CPU)\n"
        "iceoryx2 round trip, Rust client, spin daemon 200 us client 0 us, n=19500: "
        "p50 16.1 us, p90 20.0 us, p99 54.9 us, max 812.4 us (0.4 s, 0.78 s CPU)\n"
    )
    runs = load_bench().parse_rust_lines(out)
    assert list(runs) == ["0", "200:0"]  # keys as --spin-us spells them
    r = runs["200:0"]
    assert (r["n"], r["p50_us"], r["p90_us"], r["p99_us"], r["max_us"]) == (
        19500,
        16.1,
        20.0,
        54.9,
        812.4,
    )
    assert r["cpu_us_per_rtt"] == pytest.approx(0.78 / 19500 * 1e6)
    assert load_bench().parse_rust_lines("nothing here") == {}


@pytest.mark.parametrize("pin", ["x", "0", "0:99999"])
def test_a_bad_pin_is_refused_before_anything_runs(pin, capsys):
    with pytest.raises(SystemExit) as e:
        load_bench().main(["--pin", pin, "--n", "1"])
    assert e.value.code == 2 and "--pin" in capsys.readouterr().err


def test_a_pinned_server_starts_on_its_cpu(monkeypatch):
    import os
    import subprocess

    bench = load_bench()
    cpu = min(os.sched_getaffinity(0))
    monkeypatch.setattr(bench, "SERVER_CPUS", {cpu})
    p = bench.server_popen(
        ["python3", "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.communicate(timeout=30)[0].strip() == str([cpu])
