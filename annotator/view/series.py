"""Rerun logging of the time series: the joint streams (state, command, per frame) and the alignment."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from annotator.view.future import future_frame, future_state_vector
from annotator.view.model import EpisodeView
from annotator.view.timelines import (
    COMMAND_COLOR,
    IMAGINED_COLOR,
    INVALID_COLOR,
    STATE_COLOR,
    clock_column,
    log_series,
    time_columns,
)

if TYPE_CHECKING:
    import rerun as rr


def log_joint_series(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """Each joint's state and command: the 150 Hz streams on the clock, the per-frame values on both."""
    import rerun as rr

    for j, joint in enumerate(ep.joint_names):
        root = f"timeseries/joints/{joint}"
        for s in ep.joint_streams:
            ok = np.isfinite(s.position[:, j])
            if not ok.any():
                continue
            color = STATE_COLOR if s.name == "state" else COMMAND_COLOR
            rec.log(
                f"{root}/{s.name}", rr.SeriesLines(colors=[color], names=[f"{s.name} (150 Hz)"]), static=True
            )
            log_series(rec, f"{root}/{s.name}", [clock_column(s.stamp_ns[ok])], s.position[ok, j])
        for name, arr in (("frame_state", ep.state), ("frame_command", ep.command)):
            if arr is None:
                continue
            ok = np.nonzero(np.isfinite(arr[:, j]))[0]
            if ok.size == 0:
                continue
            rec.log(
                f"{root}/{name}",
                rr.SeriesPoints(
                    colors=[STATE_COLOR if name == "frame_state" else COMMAND_COLOR],
                    names=[name.replace("_", " ") + " (frame)"],
                    markers=["circle"],
                    marker_sizes=[1.5],
                ),
                static=True,
            )
            log_series(rec, f"{root}/{name}", time_columns(ep, ok), arr[ok, j])
    log_imagined_state(rec, ep)


def log_imagined_state(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """The CoT's imagined state at t'' = t + Δt, plotted at t'' so it overlays the actual state there."""
    import rerun as rr

    c = ep.cot
    if c is None:
        return
    pos_of = {int(f): i for i, f in enumerate(ep.frame_index)}
    targets, vectors = [], []
    for p, record in zip(c.frames, c.records, strict=True):
        t = int(ep.frame_index[p])
        q = future_state_vector(record, ep.joint_names)
        tpp = future_frame(record, "future_state_frame", t + ep.delta_t)
        if q is None or tpp not in pos_of:
            continue
        targets.append(pos_of[tpp])
        vectors.append(q)
    if not targets:
        return
    order = np.argsort(np.asarray(targets), kind="stable")
    frames = np.asarray(targets)[order]
    q = np.asarray(vectors)[order]
    for j, joint in enumerate(ep.joint_names):
        ok = np.isfinite(q[:, j])
        if not ok.any():
            continue
        path = f"timeseries/joints/{joint}/imagined"
        rec.log(
            path,
            rr.SeriesPoints(
                colors=[IMAGINED_COLOR],
                names=["CoT imagined (t+Δt)"],
                markers=["diamond"],
                marker_sizes=[2.0],
            ),
            static=True,
        )
        log_series(rec, path, time_columns(ep, frames[ok]), q[ok, j])


def log_alignment_series(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """Each stream's |Δt| (ms) per frame; flagged frames (not valid) as red crosses."""
    import rerun as rr

    for a in ep.alignment:
        root = f"timeseries/align/{a.stream}"
        absdt = np.abs(a.dt_ns) / 1e6
        ok = np.nonzero(np.isfinite(absdt))[0]
        rec.log(f"{root}/abs_dt_ms", rr.SeriesLines(names=[f"{a.stream} |Δt| ms"]), static=True)
        if ok.size:
            log_series(rec, f"{root}/abs_dt_ms", time_columns(ep, ok), absdt[ok])
        bad = np.nonzero(~a.valid)[0]
        if bad.size:
            rec.log(
                f"{root}/flagged",
                rr.SeriesPoints(
                    colors=[INVALID_COLOR],
                    markers=["cross"],
                    marker_sizes=[4.0],
                    names=[f"{a.stream} flagged"],
                ),
                static=True,
            )
            log_series(rec, f"{root}/flagged", time_columns(ep, bad), np.nan_to_num(absdt[bad], nan=0.0))
    if ep.frame_valid is not None:
        bad = np.nonzero(~ep.frame_valid)[0]
        if bad.size:
            rec.log(
                "timeseries/align/frame_invalid",
                rr.SeriesPoints(
                    colors=[INVALID_COLOR], markers=["asterisk"], marker_sizes=[5.0], names=["frame invalid"]
                ),
                static=True,
            )
            log_series(rec, "timeseries/align/frame_invalid", time_columns(ep, bad), np.zeros(bad.size))
