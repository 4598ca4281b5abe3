"""Rates from the data (#14): [align] state_max_gap_ms defaults to STATE_GAP_PERIODS median periods of the
joint stream (of the command stream for commands); an explicit value is the user's override, and a
refusal says which key to change. The old fixed 20 ms default refused every frame of a 30 Hz joint stream."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from annotator import artifacts
from annotator.config import PipelineConfig, load_pipeline
from annotator.stages.align import STATE_GAP_PERIODS
from annotator.stages.runner import run_stage
from annotator.workdir import Workdir
from tests.conftest import PIPELINES
from tests.test_align import EP, col, frames, make_episode


def _thirty_hz(s: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Joint states and commands at 30 Hz (every fifth of the 150 Hz samples)."""
    for name in ("joint_state", "joint_command"):
        h, lg = s[name]
        s[name] = (h[::5], lg[::5])


def _cfg(gap_ms: float) -> PipelineConfig:
    cfg = load_pipeline(PIPELINES / "sim_food_preparation.toml")
    return dataclasses.replace(cfg, align=dataclasses.replace(cfg.align, state_max_gap_ms=gap_ms))


def _report(work: Workdir) -> dict:  # type: ignore[type-arg]
    return json.loads((work.stage_dir(EP, "align") / artifacts.REPORT_FILE).read_text())


def test_default_gap_follows_a_30_hz_joint_stream(tmp_path: Path) -> None:
    cfg = _cfg(0.0)
    assert load_pipeline(PIPELINES / "sim_food_preparation.toml").align.state_max_gap_ms == 20.0  # explicit there
    work = Workdir(tmp_path)
    make_episode(work, cfg, drop=0.0, edit=_thirty_hz)
    run_stage("align", EP, cfg, work)
    t = frames(work)
    inside = col(t, "state.gap_ns") > 0
    assert inside.sum() >= 55 and col(t, "state.valid")[inside].all()
    assert col(t, "command.valid")[inside[: len(inside)]].sum() >= 55
    rep = _report(work)
    period_ms = 1e3 / 30
    assert abs(rep["state"]["max_gap_ms"] - STATE_GAP_PERIODS * period_ms) < 0.01
    assert "median period" in rep["state"]["max_gap_from"]
    assert abs(rep["command"]["max_gap_ms"] - STATE_GAP_PERIODS * period_ms) < 0.01
    assert not [w for w in rep["warnings"] if "state refused" in w or "no command" in w]


def test_explicit_gap_is_the_users_and_refusals_name_the_key(tmp_path: Path) -> None:
    cfg = _cfg(20.0)
    work = Workdir(tmp_path)
    make_episode(work, cfg, drop=0.0, edit=_thirty_hz)
    run_stage("align", EP, cfg, work)
    t = frames(work)
    assert not col(t, "state.valid").any()  # 33 ms between samples > 20 ms: every frame refused
    rep = _report(work)
    assert rep["state"]["max_gap_ms"] == 20.0 and rep["state"]["max_gap_from"] == "[align] state_max_gap_ms"
    (warning,) = [w for w in rep["warnings"] if "state refused" in w]
    assert "raise [align] state_max_gap_ms" in warning and str(cfg.source) in warning
    # The cap also bounds how long a command holds (here 20 ms): its report says where it came from.
    assert rep["command"]["max_gap_ms"] == 20.0 and rep["command"]["max_gap_from"] == "[align] state_max_gap_ms"
