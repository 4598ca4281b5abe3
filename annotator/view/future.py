"""Rerun logging of the CoT's imagined future (objects, end effectors, boxes and the future state)
against what actually happened Δt frames later."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from annotator.view.model import EpisodeView, GraphFrame
from annotator.view.timelines import (
    ACTUAL_FUTURE_COLOR,
    IMAGINED_COLOR,
    ROBOT_COLOR,
    PointPart,
    point_part,
    points_columns,
    time_columns,
)

if TYPE_CHECKING:
    import rerun as rr


def _vec3(v: Any) -> np.ndarray | None:
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return a[:3] if a.size >= 3 and np.all(np.isfinite(a[:3])) else None


def future_objects(record: dict[str, Any]) -> list[tuple[str, np.ndarray]]:
    """(label, base-frame position) of each object the CoT imagines at t' (record ``future_objects``)."""
    out = []
    for obj in record.get("future_objects") or ():
        if isinstance(obj, dict):
            pos = _vec3(obj.get("position"))
            if pos is not None:
                out.append((str(obj.get("label", "")), pos))
    return out


def future_boxes(record: dict[str, Any]) -> list[tuple[str, list[float]]]:
    """(label, xyxy box in the graph camera) of each object the CoT imagines at t'."""
    out = []
    for obj in record.get("future_objects") or ():
        box = obj.get("bbox") if isinstance(obj, dict) else None
        if isinstance(box, list) and len(box) == 4 and all(isinstance(v, int | float) for v in box):
            out.append((str(obj.get("label", "")), [float(v) for v in box]))
    return out


def future_frame(record: dict[str, Any], key: str, fallback: int) -> int:
    """t' (``key`` = "future_frame") or t'' ("future_state_frame") of a record, else ``fallback``."""
    v = record.get(key)
    return int(v) if isinstance(v, int) and not isinstance(v, bool) else fallback


def future_state_vector(record: dict[str, Any], joints: Sequence[str]) -> np.ndarray | None:
    """The imagined joint vector at t'' in ``joints`` order (NaN for a null or absent joint)."""
    fs = record.get("future_state")
    if not isinstance(fs, dict) or not isinstance(fs.get("joints"), list):
        return None
    names = fs.get("joint_names") or list(joints)
    by_name = {n: v for n, v in zip(names, fs["joints"], strict=False)}
    return np.array(
        [float(by_name[j]) if isinstance(by_name.get(j), int | float) else np.nan for j in joints]
    )


def future_end_effectors(record: dict[str, Any]) -> list[tuple[str, np.ndarray]]:
    """(end-effector name, base-frame position) the CoT gives for t''."""
    fs = record.get("future_state")
    out: list[tuple[str, np.ndarray]] = []
    for item in (fs.get("end_effectors") or ()) if isinstance(fs, dict) else ():
        if isinstance(item, dict):
            p = _vec3(item.get("position"))
            if p is not None:
                out.append((str(item.get("name") or item.get("arm") or ""), p))
    return out


def _actual_at(graph: GraphFrame | None, types: tuple[str, ...], label: str) -> np.ndarray | None:
    """The first valid, finite node of one of ``types`` labelled ``label`` in a graph."""
    if graph is None:
        return None
    for i, (ty, lab) in enumerate(zip(graph.types, graph.labels, strict=True)):
        if ty in types and lab == label and graph.valid[i] and np.all(np.isfinite(graph.positions[i])):
            return graph.positions[i]
    return None


def log_future(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """The CoT's imagined future (objects at t', end effectors at t'') beside the graph's actual
    positions at those frames, with a line from each imagined position to the actual one; the
    imagined boxes on the graph camera's image."""
    import rerun as rr

    c, g = ep.cot, ep.graph
    if c is None or not c.records:
        return
    graph_at = {int(ep.frame_index[p]): gr for p, gr in zip(g.frames, g.graphs, strict=True)} if g else {}
    dt = ep.delta_t
    parts: dict[str, list[PointPart]] = {
        k: []
        for k in ("objects_imagined", "objects_actual", "end_effectors_imagined", "end_effectors_actual")
    }
    offsets: list[list[np.ndarray]] = []
    boxes: list[tuple[str, list[float]]] = []
    box_lengths: list[int] = []
    for p, record in zip(c.frames, c.records, strict=True):
        t = int(ep.frame_index[p])
        segs: list[np.ndarray] = []
        for kind, key, fallback, types, tag in (
            ("objects", "future_frame", (t // dt) * dt + dt, ("object",), "t'"),
            ("end_effectors", "future_state_frame", t + dt, ("end_effector",), "t''"),
        ):
            when = future_frame(record, key, fallback)
            items = future_objects(record) if kind == "objects" else future_end_effectors(record)
            im_pos, im_lab, act_pos, act_lab = [], [], [], []
            for label, pos in items:
                im_pos.append(pos)
                im_lab.append(f"{label} imagined ({tag}={when})")
                actual = _actual_at(graph_at.get(when), types, label)
                if actual is not None:
                    act_pos.append(actual)
                    act_lab.append(f"{label} actual ({tag}={when})")
                    segs.append(np.stack([pos, actual]))
            radius = 0.025 if kind == "objects" else 0.02
            parts[f"{kind}_imagined"].append(point_part(im_pos, im_lab, IMAGINED_COLOR, radius))
            actual_color = ACTUAL_FUTURE_COLOR if kind == "objects" else ROBOT_COLOR
            parts[f"{kind}_actual"].append(point_part(act_pos, act_lab, actual_color, radius))
        offsets.append(segs)
        fb = future_boxes(record)
        boxes += fb
        box_lengths.append(len(fb))
    times = time_columns(ep, c.frames)
    for name, plist in parts.items():
        if any(len(pp[1]) for pp in plist):
            cols, lengths = points_columns(plist)
            rr.send_columns(
                f"world/future/{name}", indexes=times, columns=cols.partition(lengths), recording=rec
            )
    if any(offsets):
        strips = [s for segs in offsets for s in segs]
        cols = rr.LineStrips3D.columns(
            strips=np.asarray(strips, dtype=np.float32).reshape(-1, 2, 3),
            colors=np.tile(IMAGINED_COLOR, (len(strips), 1)).astype(np.uint8),
            radii=np.full(len(strips), 0.003, dtype=np.float32),
        )
        rr.send_columns(
            "world/future/offsets",
            indexes=times,
            columns=cols.partition([len(s) for s in offsets]),
            recording=rec,
        )
    if boxes:
        xyxy = np.asarray([b for _, b in boxes], dtype=np.float64)
        cols = rr.Boxes2D.columns(
            centers=(xyxy[:, :2] + xyxy[:, 2:]) / 2,
            half_sizes=(xyxy[:, 2:] - xyxy[:, :2]) / 2,
            labels=[f"{label} at t'" for label, _ in boxes],
            colors=np.tile(IMAGINED_COLOR, (len(boxes), 1)).astype(np.uint8),
        )
        rr.send_columns(
            f"world/cameras/{ep.graph_camera}/image/future_boxes",
            indexes=times,
            columns=cols.partition(box_lengths),
            recording=rec,
        )
