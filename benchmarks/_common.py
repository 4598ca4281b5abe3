"""What the benchmark scripts share: the repository root, the sim pipelines, a simulated episode, and an
episode staged up to a stage. Imported as ``_common`` (a script's folder is on ``sys.path``)."""

from __future__ import annotations

import argparse
import contextlib
import io
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent


def episode_args(ap: argparse.ArgumentParser, seconds: float = 8.0, resolution: str = "320x240") -> None:
    """The options of a benchmark over one simulated episode: --seconds, --resolution, --repeat, --task."""
    ap.add_argument("--seconds", type=float, default=seconds)
    ap.add_argument("--resolution", default=resolution)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--task", default="food_preparation")


def pipeline_path(task: str = "food_preparation") -> Path:
    return ROOT / "pipelines" / f"sim_{task}.toml"


def load(task: str = "food_preparation") -> Any:
    """The sim pipeline of ``task`` (a PipelineConfig)."""
    from annotator.config import load_pipeline

    return load_pipeline(pipeline_path(task))


def simulate(out: Path, task: str = "food_preparation", seconds: float = 8.0, resolution: str = "320x240",
             episodes: int = 1, fmt: str = "mcap", seed: int = 0, variant: int = 1) -> list[Path]:
    """Simulated logs (``annotate sim`` with these options) under ``out``."""
    from annotator.sim.generate import SimOptions
    from annotator.sim.generate import simulate as run_sim

    opts = SimOptions.parse(task=task, variant=variant, episodes=episodes, seconds=seconds,
                            resolution=resolution, fmt=fmt, seed=seed, out=out)
    return list(run_sim(opts))


def stage(log: Path, cfg: Any, work_root: Path, upto: str = "cot") -> str:
    """Ingest ``log`` into a work folder and run the episode stages up to and including ``upto``
    (``"ingest"``: none); the episode id. What the stages print is swallowed."""
    from annotator.stages.ingest import ingest_logs
    from annotator.stages.runner import EPISODE_STAGES, run_stage
    from annotator.workdir import Workdir

    work = Workdir(work_root)
    with contextlib.redirect_stdout(io.StringIO()):
        ((episode, _stats),) = list(ingest_logs([log], cfg, work))
        if upto != "ingest":
            for s in EPISODE_STAGES[: EPISODE_STAGES.index(upto) + 1]:
                run_stage(s, episode, cfg, work)
    return episode
