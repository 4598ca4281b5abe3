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

.PHONY: demo test test-latest lint typecheck install install-dev lock clean bench

# Exact versions: requirements/lock.txt (made by `make lock`) constrains every install below, so
# `make demo` (the package) and `make test` (with the dev and ray extras) get the same versions on
# every machine. torch==2.13.0 is the local CPU build (pip finds it through its find-links; a plain
# `torch` would pull a multi-GB CUDA build). The package itself is built without build isolation,
# with the locked setuptools. requirements/check_env.py then refuses a venv where a package we need
# is not pinned by the lock (a dependency added without `make lock`), a CUDA torch or nvidia-* packages.
LOCK := requirements/lock.txt
PIP := $(BIN)/pip install -q --disable-pip-version-check
CHECK_ENV := $(BIN)/python requirements/check_env.py $(LOCK)

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml $(LOCK) | $(BIN)/python
	$(PIP) -c $(LOCK) torch==2.13.0 setuptools
	$(PIP) -c $(LOCK) torch==2.13.0 --no-build-isolation -e .
	$(CHECK_ENV)
	touch $@

$(DEV_STAMP): $(STAMP)
	$(PIP) -c $(LOCK) torch==2.13.0 --no-build-isolation -e '.[dev,ray]'
	$(CHECK_ENV) --extras dev,ray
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

# Refresh the lock with the newest releases (`make lock LOCK_FLAGS=` re-resolves keeping the
# current pins, e.g. after adding a dependency). pip-compile runs from its own small venv.
LOCK_VENV := .venv-lock
LOCK_FLAGS ?= --upgrade
$(LOCK_VENV)/bin/pip-compile:
	$(PY) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install -q --disable-pip-version-check pip-tools==7.6.2

lock: | $(LOCK_VENV)/bin/pip-compile
	CUSTOM_COMPILE_COMMAND="make lock" $(LOCK_VENV)/bin/pip-compile --quiet $(LOCK_FLAGS) \
	    --strip-extras --allow-unsafe --no-emit-index-url --no-emit-find-links \
	    --extra dev --extra ray --output-file $(LOCK) pyproject.toml requirements/lock.in

# The newest releases instead of the lock, in a venv of their own, then the tests: drift is seen
# here before users see it (not part of CI). The versions that differ from the lock are listed first.
LATEST_VENV ?= .venv-latest
test-latest:
	test -x $(LATEST_VENV)/bin/python || $(PY) -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/pip install -q --disable-pip-version-check --upgrade --upgrade-strategy eager \
	    torch==2.13.0 -e '.[dev,ray]'
	$(LATEST_VENV)/bin/python requirements/check_env.py $(LOCK) --extras dev,ray --report
	$(LATEST_VENV)/bin/python -m pytest

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

# The real lerobot (its own venv, .venv-lerobot; ~2 min 15 s to build once) loads our v3.0 and v2.1 exports.
.PHONY: check-lerobot
check-lerobot: $(STAMP)
	ANNOTATE=$(BIN)/annotate bash tools/check_lerobot.sh

clean:
	rm -rf demo_out .pytest_cache .mypy_cache .ruff_cache $(LATEST_VENV)
