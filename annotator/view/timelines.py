"""The viewer's timelines, colours and the time-column helpers every Rerun logging module shares."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import numpy as np

from annotator.view.model import EpisodeView

if TYPE_CHECKING:
    import rerun as rr

FRAME_TIMELINE = "frame_index"
CLOCK_TIMELINE = "stamp"

ROBOT_COLOR = (255, 140, 0)  # joint and end-effector nodes
OBJECT_COLOR = (40, 180, 90)  # object nodes
INVALID_COLOR = (230, 30, 30)  # invalid nodes / detections, flagged frames
KINEMATIC_EDGE_COLOR = (255, 190, 90)
OBJECT_EDGE_COLOR = (120, 200, 255)
IMAGINED_COLOR = (220, 60, 220)  # the CoT's imagined future
ACTUAL_FUTURE_COLOR = (40, 180, 90)
STATE_COLOR = (60, 120, 220)
TRUTH_COLOR = (200, 200, 200)  # simulator ground truth
COMMAND_COLOR = (255, 140, 0)


def time_columns(ep: EpisodeView, frames: np.ndarray) -> list[rr.TimeColumn]:
    """Both timelines for the given frame positions."""
    import rerun as rr

    frames = np.asarray(frames, dtype=np.int64)
    return [
        rr.TimeColumn(FRAME_TIMELINE, sequence=ep.frame_index[frames]),
        rr.TimeColumn(CLOCK_TIMELINE, timestamp=ep.stamp_ns[frames].astype("datetime64[ns]")),
    ]


def clock_column(stamp_ns: np.ndarray) -> rr.TimeColumn:
    import rerun as rr

    return rr.TimeColumn(
        CLOCK_TIMELINE, timestamp=np.asarray(stamp_ns, dtype=np.int64).astype("datetime64[ns]")
    )


def set_frame_time(rec: rr.RecordingStream, ep: EpisodeView, frame: int) -> None:
    rec.set_time(FRAME_TIMELINE, sequence=int(ep.frame_index[frame]))
    rec.set_time(CLOCK_TIMELINE, timestamp=np.datetime64(int(ep.stamp_ns[frame]), "ns"))


def log_series(rec: rr.RecordingStream, path: str, indexes: Iterable[rr.TimeColumn], values: np.ndarray) -> None:
    import rerun as rr

    rr.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values), recording=rec)


PointPart = tuple[np.ndarray, list[str], np.ndarray, np.ndarray]


def point_part(
    points: list[np.ndarray], labels: list[str], color: tuple[int, int, int], radius: float
) -> PointPart:
    return (
        np.asarray(points, dtype=np.float64).reshape(-1, 3),
        labels,
        np.tile(color, (len(points), 1)),
        np.full(len(points), radius),
    )


def points_columns(
    parts: list[tuple[np.ndarray, list[str], np.ndarray, np.ndarray]],
) -> tuple[Any, list[int]]:
    import rerun as rr

    pos = [p for p, *_ in parts]
    lengths = [len(p) for p in pos]
    cols = rr.Points3D.columns(
        positions=np.concatenate(pos).reshape(-1, 3) if pos else np.zeros((0, 3)),
        labels=[label for _, labels, _, _ in parts for label in labels],
        colors=np.concatenate([c for *_, c, _ in parts]).reshape(-1, 3).astype(np.uint8) if parts else None,
        radii=np.concatenate([r for *_, r in parts]).astype(np.float32) if parts else None,
    )
    return cols, lengths
