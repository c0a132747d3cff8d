# The two commands of the README: `make demo` and `make test`. Both set up what they need.
SHELL := /bin/bash
VENV  := .venv
PY    := $(VENV)/bin/python
PIP   := $(VENV)/bin/pip
export CARGO_TARGET_DIR ?= $(CURDIR)/target
export MUJOCO_GL ?= egl

.PHONY: setup test test-rust test-python lint demo bench clean-venv lerobot-venv test-lerobot fuzz

# Python venv with the trainer, sim and dev extras; the native module built in place.
# openpi-client (the real client of tests/python/test_openpi_endpoint.py) goes in without
# its dependencies: its numpy<2 pin is stale (it runs on numpy 2); the others are listed.
$(VENV)/.deps-stamp: pyproject.toml Makefile
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q "numpy>=1.24" "torch>=2.2" "safetensors>=0.4" "tqdm>=4.60" "matplotlib>=3.7" \
	  "mcap>=1.1" "mujoco>=3.1" "gymnasium>=0.29" "imageio>=2.30" "pytest>=8" "maturin>=1.9,<2" \
	  "iceoryx2==0.10.0" "websockets>=13" "msgpack>=1.0" "ruff==0.17.7" "mypy>=1.10" \
	  "pyarrow>=14" "av>=12" "portal==3.8.3" "dm-tree>=0.1.8" "onnx==1.23.2" "onnxruntime==1.32.0"
	$(PIP) install -q --no-deps "openpi-client==0.1.2"
	touch $@

# The wheel's sources: every crate but the daemon's (the bindings do not link it).
$(VENV)/.engine-stamp: $(VENV)/.deps-stamp $(shell find crates src -path crates/robottt-serve -prune -o \( -name '*.rs' -o -name Cargo.toml \) -print 2>/dev/null) Cargo.toml Cargo.lock
	VIRTUAL_ENV=$(CURDIR)/$(VENV) PATH=$(CURDIR)/$(VENV)/bin:$$PATH maturin develop --release -q
	touch $@

setup: $(VENV)/.engine-stamp

# Rust and Python held to one standard: formatters, linters with warnings as errors, and
# the native module's stubs checked against the built module.
lint: setup
	@date +'%T lint'
	cargo fmt --all --check
	cargo clippy --all-targets -q -- -D warnings
	PYO3_PYTHON=$(CURDIR)/$(PY) cargo clippy -p py-robottt --all-targets -q -- -D warnings
	$(VENV)/bin/ruff format --check -q .
	$(VENV)/bin/ruff check -q .
	MYPYPATH=python $(PY) -m mypy.stubtest robottt._engine

test-rust:
	@date +'%T test-rust'
	cargo test -q

# --durations: the slowest cases, to keep the suite inside its budget (README).
test-python: setup
	@date +'%T test-python'
	$(PY) -m pytest -q --durations=25 tests/python

# Everything: formatting, lints, Rust tests, pytest (slow tests are out of the default run).
test: setup lint test-rust test-python
	@date +'%T test done'

# The real `lerobot` package (Python 3.12, about 5 GB) in its own venv, for the slow cases of
# tests/python/test_lerobot.py: its datasets read here, ours opened by it (docs/lerobot.md).
LEROBOT_PY ?= $(shell command -v python3.12 || PYENV_VERSION=3.12.1 pyenv which python3.12 2>/dev/null)
.venv-lerobot/.stamp:
	@test -n "$(LEROBOT_PY)" || { echo "lerobot needs Python >= 3.12 (python3.12 not found)"; exit 1; }
	$(LEROBOT_PY) -m venv .venv-lerobot
	.venv-lerobot/bin/pip install -q "lerobot[dataset]==0.6.1"
	touch $@

lerobot-venv: .venv-lerobot/.stamp

test-lerobot: setup lerobot-venv
	$(PY) -m pytest -q -m slow tests/python/test_lerobot.py

# The end-to-end demo (see README).
demo: setup
	$(PY) -m robottt.demo

# Fuzzing (docs/reliability.md): every decoder of outside bytes, in release, one target after
# the other, each for FUZZ_CASES cases or FUZZ_SECONDS seconds, whichever comes first; the
# short runs are #[test]s of crates/robottt-fuzz, part of test-rust. Failing cases and the
# table rows land in $(CARGO_TARGET_DIR)/fuzz/.
FUZZ_CASES   ?= 1000000
FUZZ_SECONDS ?= 600
FUZZ_SEED    ?= 1
fuzz:
	cargo build --release -q -p robottt-fuzz
	$(CARGO_TARGET_DIR)/release/robottt-fuzz run --cases $(FUZZ_CASES) --seconds $(FUZZ_SECONDS) \
	  --seed $(FUZZ_SEED) --out $(CARGO_TARGET_DIR)/fuzz --table $(CARGO_TARGET_DIR)/fuzz/table.md

# Benchmarks (docs/benchmarks.md): the layer and step benches, then latency against context
# length with its report (table, plot, PyTorch comparison) in benches/out/.
bench: setup
	cargo bench --bench ttt_step
	cargo bench --bench policy_step
	cargo bench --bench step_batch
	$(PY) benches/report.py
