# Two commands do all the set-up: `make demo` and `make test` (see README.md).
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEV_STAMP := $(VENV)/.installed-dev
export MUJOCO_GL ?= egl
export RAY_USAGE_STATS_ENABLED := 0
export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER := 0

DEMO_WORK ?= demo_out/work
DEMO_SHARDS ?= demo_out/shards
SAMPLE_LOG := $(wildcard sample_data/episodes/*.mcap)

.PHONY: demo test lint typecheck install install-dev clean bench

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch==2.13.0 first: a local CPU build (a plain `torch` would pull a multi-GB CUDA build).
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0 -e .
	touch $@

$(DEV_STAMP): $(STAMP)
	$(BIN)/pip install -q --disable-pip-version-check torch==2.13.0 -e '.[dev,ray]'
	touch $@

install: $(STAMP)
install-dev: $(DEV_STAMP)

demo: $(STAMP)
	$(BIN)/annotate run $(SAMPLE_LOG) --pipeline pipelines/sim_food_preparation.toml --work $(DEMO_WORK) --out $(DEMO_SHARDS)
	$(BIN)/annotate validate $(DEMO_SHARDS)
	$(BIN)/annotate view --work $(DEMO_WORK) --episode $$(ls $(DEMO_WORK)/episodes | head -n1) --save demo_out/episode.rrd
	$(BIN)/annotate train --shards $(DEMO_SHARDS) --steps 30 --out demo_out/train
	@echo "demo: shards in $(DEMO_SHARDS), recording in demo_out/episode.rrd (open with: $(BIN)/rerun demo_out/episode.rrd), model in demo_out/train"

lint: $(DEV_STAMP)
	$(BIN)/ruff check annotator tests benchmarks
	$(BIN)/ruff format --check annotator tests benchmarks

typecheck: $(DEV_STAMP)
	$(BIN)/mypy

test: $(DEV_STAMP)
	$(BIN)/ruff check annotator tests benchmarks
	$(BIN)/mypy
	$(BIN)/python -m pytest

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf demo_out .pytest_cache .mypy_cache .ruff_cache
