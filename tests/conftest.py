"""Shared fixtures: simulated logs and staged work folders, made once per test session.

Tests build their own inputs; these fixtures cache the expensive ones (simulation, staging) so the
whole suite stays within CI's budget. Use the factories, e.g. ``sim_log(variant=2)`` or
``staged_work("graph", variant=2)``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

ROOT = Path(__file__).resolve().parent.parent
PIPELINES = ROOT / "pipelines"
# Real third-party logs and URDFs, vendored with their licences (tests/data/realdata/README.md).
REALDATA = ROOT / "tests" / "data" / "realdata"

# The default simulated episode of the test suite: short and small, but long enough for a full
# bimanual pick and place.
TEST_SECONDS = 6.0
TEST_RESOLUTION = "160x120"


def pipeline_for(task: str) -> Path:
    return PIPELINES / f"sim_{task}.toml"


def pipeline_text(task: str = "food_preparation") -> str:
    """The sim pipeline's TOML with its URDF path made absolute, to be edited and written elsewhere."""
    return pipeline_for(task).read_text().replace('urdf = "../', f'urdf = "{ROOT}/')


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """Factory of simulated logs, cached per argument set: ``sim_log(task=..., variant=..., fmt=...)``."""
    from annotator.sim.generate import SimOptions, simulate

    cache: dict[tuple[object, ...], Path] = {}
    root = tmp_path_factory.mktemp("sim_logs")

    def make(
        task: str = "food_preparation",
        variant: int = 1,
        fmt: str = "mcap",
        seconds: float = TEST_SECONDS,
        resolution: str = TEST_RESOLUTION,
        seed: int = 0,
    ) -> Path:
        key = (task, variant, fmt, seconds, resolution, seed)
        if key not in cache:
            out = root / "_".join(str(k) for k in key)
            opts = SimOptions.parse(task=task, variant=variant, episodes=1, seconds=seconds,
                                    resolution=resolution, fmt=fmt, seed=seed, out=out)
            (path,) = simulate(opts)
            cache[key] = path
        return cache[key]

    return make


@pytest.fixture(scope="session")
def staged_work(sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """Factory of work folders run up to and including ``stage`` for one simulated log.

    ``staged_work("graph", task="food_preparation", variant=1, fmt="mcap")`` returns the work folder.
    Treat it as read-only: copy it (shutil.copytree) before changing anything.
    """
    from annotator.config import load_pipeline
    from annotator.stages.ingest import ingest_logs
    from annotator.stages.runner import EPISODE_STAGES, run_stage
    from annotator.workdir import Workdir

    cache: dict[tuple[object, ...], Path] = {}
    root = tmp_path_factory.mktemp("staged")

    def make(stage: str = "cot", task: str = "food_preparation", variant: int = 1, **log_args: object) -> Path:
        key = (task, variant, tuple(sorted(log_args.items())))
        log = sim_log(task=task, variant=variant, **log_args)
        work_path = root / "_".join(str(k) for k in (task, variant, *log_args.values()))
        work = Workdir(work_path)
        cfg = load_pipeline(pipeline_for(task))
        if key not in cache:
            list(ingest_logs([log], cfg, work))
            cache[key] = work_path
        (episode,) = work.episodes()
        if stage != "ingest":
            for s in EPISODE_STAGES[: EPISODE_STAGES.index(stage) + 1]:
                run_stage(s, episode, cfg, work)
        return work_path

    return make
