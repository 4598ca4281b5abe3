"""What ``annotate view`` shows, as plain arrays: one ``EpisodeView`` per episode.

The loaders read whatever stages exist for an episode (work folder) or one episode of a shard
folder into these records; ``annotator.view.record`` turns them into Rerun data. Nothing here
imports rerun, so the records can be built and checked without it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from annotator.config import CotConfig

MEDIA_TYPES = {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png"}


@dataclass(frozen=True)
class CameraView:
    """One camera: its intrinsics, encoded images at some frames, and its pose per frame."""

    name: str
    # Row-major 3x3 intrinsics and the image size in pixels.
    K: np.ndarray
    width: int
    height: int
    # Frames (positions into ``EpisodeView.frame_index``) that have an image, and the images.
    image_frames: np.ndarray
    # Encoded bytes (JPEG/PNG, as logged) and their media types, one per entry of image_frames.
    images: tuple[bytes, ...]
    media_types: tuple[str, ...]
    # T_base_cam (4x4) per frame of the episode (NaN where unknown), or None if never known.
    T_base_cam: np.ndarray | None = None
    # Depth images (uint16 in ``1/depth_meter`` metres, or float32 metres) at ``depth_frames``.
    depth_frames: np.ndarray | None = None
    depth: tuple[np.ndarray, ...] = ()
    # Depth units per metre (1000 for millimetres), rr.DepthImage's ``meter``.
    depth_meter: float = 1000.0


@dataclass(frozen=True)
class JointSeries:
    """A joint stream (150 Hz state or command) on the source clock, in ``joint_names`` order."""

    name: str  # "state" or "command"
    stamp_ns: np.ndarray  # int64 [K]
    position: np.ndarray  # float64 [K, J], NaN where a joint is missing in a message


@dataclass(frozen=True)
class AlignSeries:
    """One matched stream's alignment: |Δt| per frame and whether the frame is flagged."""

    stream: str
    dt_ns: np.ndarray  # float64 [F] signed matched - reference, NaN when unmatched
    valid: np.ndarray  # bool [F]


@dataclass(frozen=True)
class GraphFrame:
    """The Pose-Object Graph of one frame, exactly as the graph stage stored it."""

    positions: np.ndarray  # float64 [N, 3], base frame
    types: tuple[str, ...]  # joint | end_effector | object
    labels: tuple[str, ...]
    valid: np.ndarray  # bool [N]
    reasons: tuple[str, ...]
    edges: np.ndarray  # int32 [E, 2]
    detections: tuple[dict[str, Any], ...] = ()


@dataclass(frozen=True)
class GraphView:
    frames: np.ndarray  # positions into EpisodeView.frame_index that have a graph row
    graphs: tuple[GraphFrame, ...]


@dataclass(frozen=True)
class CotView:
    frames: np.ndarray  # positions into EpisodeView.frame_index with a CoT row
    texts: tuple[str, ...]
    records: tuple[dict[str, Any], ...]  # the parsed cot.json record of each row


@dataclass(frozen=True)
class TruthObjects:
    """Simulator ground truth: every object's pose at some frames (base frame)."""

    frames: np.ndarray  # positions into EpisodeView.frame_index
    labels: tuple[str, ...]  # [M], metadata.objects order
    sizes: np.ndarray  # float64 [M, 3] full box sizes (metres)
    positions: np.ndarray  # float64 [len(frames), M, 3]
    orientations_xyzw: np.ndarray  # float64 [len(frames), M, 4]


@dataclass(frozen=True)
class EpisodeView:
    """Everything ``annotate view`` logs for one episode; every optional part may be absent."""

    episode: str
    source: str
    base_frame: str
    joint_names: tuple[str, ...]
    frame_index: np.ndarray  # int64 [F]
    stamp_ns: np.ndarray  # int64 [F], the source clock
    # Per-frame joint state / command (float64 [F, J], NaN when not valid), if aligned.
    state: np.ndarray | None = None
    command: np.ndarray | None = None
    frame_valid: np.ndarray | None = None  # bool [F]
    cameras: tuple[CameraView, ...] = ()
    joint_streams: tuple[JointSeries, ...] = ()
    alignment: tuple[AlignSeries, ...] = ()
    graph: GraphView | None = None
    cot: CotView | None = None
    # The alignment report (JSON text) and the CoT Δt in frames.
    align_report: str = ""
    delta_t: int = CotConfig.delta_t
    urdf: Path | None = None
    end_effectors: tuple[str, ...] = ()
    # Simulator ground truth of the object poses, when the log has it.
    truth: TruthObjects | None = None
    # The camera whose detections became object nodes ([graph] camera).
    graph_camera: str = "head"
    stages: tuple[str, ...] = field(default=())

    @property
    def num_frames(self) -> int:
        return int(self.frame_index.shape[0])

    def camera(self, name: str) -> CameraView | None:
        return next((c for c in self.cameras if c.name == name), None)


# ------------------------------------------------------------------------------------ helpers


def list_column(values: list[Any], width: int) -> np.ndarray:
    """Rows of equal-length lists (None for a missing row) -> float64 [R, width], NaN where missing."""
    out = np.full((len(values), width), np.nan)
    for i, v in enumerate(values):
        if v is not None and len(v) == width:
            out[i] = np.asarray(v, dtype=np.float64)
    return out


def pose_matrix(flat: Any) -> np.ndarray:
    """A row-major 16-vector (T_base_cam as stored by the graph stage) -> 4x4."""
    return np.asarray(flat, dtype=np.float64).reshape(4, 4)


def parse_record(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    try:
        rec = json.loads(text)
    except json.JSONDecodeError:
        return {}
    return rec if isinstance(rec, dict) else {}
