"""Runs one stage for one episode: skip when current, otherwise run, then write the marker.

Every stage module exposes ``run(episode, cfg, work) -> dict`` (stats). The stage writes its output
through ``Workdir.stage_output`` (atomic); this module writes the completion marker afterwards,
with the hash of the config sections the stage reads and the hash of its upstream marker. The
CLI verbs, the local pool and Ray all call ``run_stage``; none of them holds stage logic.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from annotator.config import PipelineConfig
from annotator.workdir import Workdir

# Which config sections each stage reads (its config hash covers exactly these).
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "align": ("robot", "cameras", "streams", "align"),
    "graph": ("robot", "cameras", "graph"),
    "cot": ("cot", "graph", "robot"),
}
UPSTREAM = {"align": "ingest", "graph": "align", "cot": "graph"}
EPISODE_STAGES = ("align", "graph", "cot")


@dataclass(frozen=True)
class StageResult:
    episode: str
    stage: str
    skipped: bool
    stats: dict[str, Any]


def stage_hashes(stage: str, episode: str, cfg: PipelineConfig, work: Workdir) -> tuple[str, str]:
    config_hash = cfg.section_hash(*STAGE_SECTIONS[stage])
    input_hash = work.marker_hash(episode, UPSTREAM[stage])
    return config_hash, input_hash


def run_stage(stage: str, episode: str, cfg: PipelineConfig, work: Workdir, force: bool = False) -> StageResult:
    """Run ``stage`` for ``episode`` unless its output is complete and current."""
    config_hash, input_hash = stage_hashes(stage, episode, cfg, work)
    if not force and work.is_current(episode, stage, config_hash, input_hash):
        rec = work.done_record(episode, stage) or {}
        return StageResult(episode, stage, True, rec.get("stats", {}))
    module = importlib.import_module(f"annotator.stages.{stage}")
    stats: dict[str, Any] = module.run(episode, cfg, work)
    work.mark_done(episode, stage, config_hash, input_hash, stats)
    return StageResult(episode, stage, False, stats)
