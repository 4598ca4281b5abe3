"""The per-frame Pose-Object Graph (Algorithm 1 of the paper) of one episode.

Per frame of the ``[graph] camera``: detect (``[graph] detector``), keep the boxes ``perception.boxes``
keeps (classes, clipped, per-class scores, NMS), place each detection in 3D from the depth image by
``[graph] depth`` (``perception.kernels.estimate_pixels``: the ``backprojection`` modes, ``centroid``
compiled), transform to the base frame, and with ``[graph] temporal = "causal"`` (default) fuse them
over time per object (``perception.tracking``: a frame's nodes depend on it and earlier frames only);
connect (chain edges, end effector to every object). Invalid depth or a missing joint state keeps the
node, flagged. The grasp rule is ``perception.grasp``'s (and, with ``temporal = "none"``, its
episode-level occlusion rule).

``frame_graph`` is one frame's work: ``build_graphs`` calls it for every frame of a recorded episode,
the closed-loop evaluation (``eval.online_graph``) for every control step of a live simulation, so both
build the same graph from the same images (each with its own ``Tracker`` for the episode).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from annotator.config import PipelineConfig
from annotator.perception.grasp import (
    OCCLUDED_MAX,
    VIEW_POINTS,
    VIEW_TOL_M,
    VIEW_VOXEL_M,
    GripperStates,
    ObjectView,
    gripper_states,
    held_by,
    keep_through_occlusion,
    subsample,
    voxel_means,
)
from annotator.perception.inputs import GraphInputs, frame_images
from annotator.perception.plane import held_in_image, plane_depth_estimate


def build_graphs(inp: GraphInputs, cfg: PipelineConfig, detector: Any) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    """The graph table's columns (python lists) and stats."""
    from annotator.perception.boxes import filter_detections
    from annotator.perception.detectors import DetectorInput
    from annotator.perception.tracking import Tracker

    g = cfg.graph
    cam = g.camera
    K = inp.K[cam]
    T_all = inp.camera_T[cam]
    images = frame_images(inp, cfg, cam)
    lay = inp.layout
    need_seg = g.detector == "sim"
    cols: dict[str, list[Any]] = {k: [] for k in ("frame_index", "stamp_ns", "image_valid", "node_positions",
                                                   "node_types", "node_labels", "node_valid", "node_reason",
                                                   "edge_index", "detections", "camera_poses")}
    stats: dict[str, Any] = {
        "frames": len(inp.frame_index), "frames_without_image": 0, "frames_without_state": 0, "detections": 0,
        "invalid_detections": 0, "held_detections": 0, "object_nodes_per_frame_max": 0, "frames_with_depth": 0,
        "frames_zero_depth": 0, "dropped_score": 0, "dropped_duplicate": 0, "dropped_outside": 0,
        "dropped_class": 0}
    tracker = Tracker(g.classes) if g.temporal == "causal" else None
    if tracker is not None:
        stats.update({"tracks": 0, "predicted_nodes": 0, "fused_nodes": 0, "unconfirmed_detections": 0})
    cam_names = [c for c in cfg.cameras if c in inp.camera_T]
    grippers = gripper_states(inp, cfg)
    views: list[ObjectView] = []
    plane = g.depth == "plane"  # RGB-only (perception.plane): the colour image and the support plane, no depth
    for f in range(len(inp.frame_index)):
        imgs = images(f)
        image_ok = (imgs.rgb is not None if plane else imgs.depth is not None) and \
            (not need_seg or imgs.segmentation is not None)
        if imgs.depth is not None:  # an all-zero depth image: its nodes are flagged; all of them: an error (run)
            stats["frames_with_depth"] += 1
            stats["frames_zero_depth"] += int(not np.any(imgs.depth > 0))
        dets = []
        if image_ok:
            dets = detector.detect(DetectorInput(inp.episode, cam, int(inp.frame_index[f]), imgs.stamp_ns,
                                                 imgs.width, imgs.height, imgs.rgb, imgs.segmentation))
            dets, dropped = filter_detections(dets, imgs.width, imgs.height, g.classes, g.min_score, g.min_scores,
                                              g.nms_iou)
            for key, n in dropped.items():
                stats[f"dropped_{key}"] += n
        else:
            stats["frames_without_image"] += 1
        state_ok = bool(inp.state_valid[f])
        if not state_ok:
            stats["frames_without_state"] += 1
        fg = frame_graph(lay, inp.robot_positions[f], state_ok, T_all[f], K, imgs.depth, dets, g, grippers, f,
                         tracker, float(inp.stamp_ns[f]) * 1e-9, image_height=imgs.height)
        for m in fg.measured:
            est, ok, pts = m.estimate, m.row["valid"], m.points_base
            stats["held_detections"] += int(m.held is not None)
            if tracker is None and m.row["method"] == "centroid" and est.points is not None and ok:
                clean = est.occluded <= OCCLUDED_MAX
                cloud = voxel_means(pts, VIEW_VOXEL_M) if clean else subsample(pts, VIEW_POINTS)
                views.append(ObjectView(f, m.row["node"] - len(lay.links), m.row["node"], m.row["label"],
                                        np.asarray(m.row["point_base"]), cloud, est.occluded,
                                        VIEW_TOL_M + 0.5 * est.depth_m / K[0, 0]))
            stats["detections"] += 1
            stats["invalid_detections"] += int(not ok)
        if tracker is not None:
            stats["tracks"] = tracker.next_id
            stats["predicted_nodes"] += sum(o.row["method"] == "predicted" for o in fg.objects)
            stats["fused_nodes"] += sum(o.row["method"] == "fused" for o in fg.objects)
            stats["unconfirmed_detections"] += len(dets) - sum(o.estimate is not None for o in fg.objects)
        stats["object_nodes_per_frame_max"] = max(stats["object_nodes_per_frame_max"], len(fg.objects))
        cols["frame_index"].append(int(inp.frame_index[f]))
        cols["stamp_ns"].append(int(inp.stamp_ns[f]))
        cols["image_valid"].append(bool(image_ok))
        cols["node_positions"].append(fg.positions)
        cols["node_types"].append(fg.types)
        cols["node_labels"].append(fg.labels)
        cols["node_valid"].append(fg.valid)
        cols["node_reason"].append(fg.reason)
        cols["edge_index"].append(fg.edges)
        cols["detections"].append([o.row for o in fg.objects])
        cols["camera_poses"].append([{"camera": c, "T_base_cam": [float(v) for v in inp.camera_T[c][f].ravel()]}
                                     for c in cam_names if np.isfinite(inp.camera_T[c][f]).all()])
    if tracker is None:
        stats["kept_through_occlusion"] = keep_through_occlusion(views, cols)
    if grippers.unusable:  # the held-object rule is off for these end effectors: say why
        stats["grasp_rule_off"] = dict(grippers.unusable)
    return cols, stats


@dataclass(frozen=True)
class ObjectNode:
    """One object node (or one detection placed in 3D), and what the episode-level rules need of it."""

    # The row of the graph table's ``detections`` column.
    row: dict[str, Any]
    # The depth estimate (camera frame) and its visible points in the base frame (``centroid`` mode);
    # None for a node carried forward by the tracker without a detection of its own.
    estimate: Any
    points_base: np.ndarray | None
    # The end effector holding it (index into ``[robot] end_effectors``), or None.
    held: int | None


@dataclass(frozen=True)
class FrameGraph:
    """One frame's graph: robot nodes first (the layout's order), then the object nodes."""

    positions: list[list[float]]
    types: list[str]
    labels: list[str]
    valid: list[bool]
    reason: list[str]
    edges: list[list[int]]
    objects: list[ObjectNode]
    # Every detection of the frame placed in 3D (without a tracker: ``objects``).
    measured: list[ObjectNode]


def frame_graph(layout: Any, robot_positions: np.ndarray, state_ok: bool, T_base_cam: np.ndarray, K: np.ndarray,
                depth: np.ndarray | None, detections: Sequence[Any], graph: Any, grippers: GripperStates | None,
                f: int, tracker: Any = None, stamp_s: float = 0.0, image_height: int | None = None) -> FrameGraph:
    """The graph of frame ``f`` (the row of ``grippers`` to use).

    ``robot_positions`` (R, 3): the layout's nodes in the base frame; ``state_ok``: whether the joint
    state is valid; ``T_base_cam``: the graph camera's pose (NaN if unknown); ``depth`` (H, W) metres;
    ``detections``: ``perception.detectors.Detection`` already filtered (``boxes.filter_detections``);
    ``graph``: the ``[graph]`` config (depth mode, depth range, grasp radius). With a
    ``perception.tracking.Tracker`` (``[graph] temporal = "causal"``), the object nodes are its answer
    for this frame (at ``stamp_s`` seconds); fed every frame in order, it sees nothing later.
    ``image_height``: the colour image's height in pixels (``plane`` mode, RGB-only: ``depth`` is None,
    nodes come from ``perception.plane``).
    """
    from annotator.geometry import invert_transform, transform_points
    from annotator.perception.kernels import estimate_pixels
    from annotator.perception.tracking import Measurement

    n_robot = len(layout.links)
    ee_nodes = list(layout.end_effector_nodes)
    pose_ok = bool(np.isfinite(T_base_cam).all())
    T_cam_base = invert_transform(T_base_cam) if pose_ok else None
    tcp_cam = None
    if T_cam_base is not None and grippers is not None:
        with np.errstate(invalid="ignore"):
            tcp_cam = transform_points(T_cam_base, grippers.tcp[f])
    measured: list[ObjectNode] = []
    plane = graph.depth == "plane"
    tcp = grippers.tcp[f] if grippers is not None else None
    plane_held: dict[int, int] = {}
    if plane and grippers is not None and grippers.closure is not None and graph.grasp_radius_m > 0:
        plane_held = held_in_image(K, T_base_cam, [d.bbox for d in detections], grippers.tcp[f], grippers.closure[f])
    for k, d in enumerate(detections):
        if plane:
            if image_height is None:
                raise ValueError("frame_graph: plane mode needs image_height")
            est = plane_depth_estimate(K, T_base_cam, d.bbox, image_height, graph, plane_held.get(k), tcp)
        else:
            est = estimate_pixels(depth, K, d.bbox, d.pixel_index(), graph.depth, graph.min_depth_m,
                                  graph.max_depth_m)
        ok, why = est.valid, est.reason
        p_base = np.full(3, np.nan)
        method: str = graph.depth
        pts = None
        held = None
        if ok and not pose_ok:
            ok, why = False, "no camera pose at this frame (joint state missing)"
        if ok:
            p_base = transform_points(T_base_cam, np.asarray(est.point_cam))
            if est.points is not None and graph.depth == "centroid" and grippers is not None and (
                    tracker is None or _within_reach(est, tcp_cam, graph.grasp_radius_m)):
                pts = transform_points(T_base_cam, est.points)
                held = held_by(pts, grippers, f, graph.grasp_radius_m)
            elif plane:
                held = plane_held.get(k)
            if held is not None:
                p_base = robot_positions[ee_nodes[held]].copy()
                method = "grasp"
        row = {"label": d.label, "score": float(d.score), "bbox": [float(b) for b in d.bbox],
               "depth_m": float(est.depth_m), "point_cam": [float(v) for v in est.point_cam],
               "point_base": [float(v) for v in p_base], "valid": ok, "reason": why, "node": n_robot + k,
               "method": method}
        measured.append(ObjectNode(row, est, pts, held))
    if tracker is None:
        objects = measured
    else:
        ms = [Measurement(o.row["label"], np.asarray(o.row["point_base"]) if o.row["valid"] else None, o.held,
                          o.estimate.occluded > OCCLUDED_MAX, o.row) for o in measured]
        ee = robot_positions[ee_nodes] if state_ok else None
        objects = []
        for j, nd in enumerate(tracker.step(stamp_s, ms, ee)):
            own = measured[nd.measurement] if nd.measurement is not None else None
            rec = dict(own.row) if own is not None else dict(nd.payload)
            objects.append(ObjectNode(_node_record(nd, rec, n_robot + j, T_cam_base, graph.depth),
                                      own.estimate if own is not None else None,
                                      own.points_base if own is not None else None, nd.held_by))
    positions = [list(map(float, p)) for p in robot_positions] + [list(o.row["point_base"]) for o in objects]
    valid = [state_ok] * n_robot + [bool(o.row["valid"]) for o in objects]
    reason = ["" if state_ok else "no joint state at this frame"] * n_robot + [str(o.row["reason"]) for o in objects]
    types = list(layout.types) + ["object"] * len(objects)
    labels = list(layout.labels) + [o.row["label"] for o in objects]
    edges = [list(e) for e in layout.edges]
    edges += [[ee_n, n_robot + k] for ee_n in ee_nodes for k in range(len(objects))]
    return FrameGraph(positions, types, labels, valid, reason, edges, objects, measured)


def _within_reach(est: Any, tcp_cam: np.ndarray | None, radius: float) -> bool:
    """Whether any end effector (camera frame) lies within ``radius`` of the bounding box of an estimate's
    points: a cheap, conservative test before ``held_by`` (which needs the points in the base frame)."""
    pts = est.points
    if tcp_cam is None or radius <= 0 or pts is None or len(pts) == 0:
        return False
    if est.bounds is not None:
        lo, hi = est.bounds
    else:  # per column: axis-0 reductions of (N, 3) are slow
        lo = np.array([pts[:, k].min() for k in range(3)])
        hi = np.array([pts[:, k].max() for k in range(3)])
    gap = np.maximum(np.maximum(lo - tcp_cam, tcp_cam - hi), 0.0)
    with np.errstate(invalid="ignore"):
        return bool(np.any(np.einsum("ij,ij->i", gap, gap) <= (radius + 1e-6) ** 2))


def _node_record(node: Any, rec: dict[str, Any], index: int, T_cam_base: np.ndarray | None,
                 mode: str) -> dict[str, Any]:
    """The detection record of a tracker's node (``perception.tracking.Node``): the record of its detection
    (this frame's, or the latest when carried forward), placed where the tracker put it, with how
    (``method``)."""
    from annotator.geometry import transform_points

    rec["node"] = index
    if node.track < 0:  # an invalid detection: its record as it is
        return rec
    p = np.asarray(node.position, dtype=np.float64)
    rec["point_base"] = [float(v) for v in p]
    rec["valid"], rec["reason"] = True, ""
    if node.method:
        rec["method"] = node.method
        cam = transform_points(T_cam_base, p) if T_cam_base is not None else np.full(3, np.nan)
        rec["point_cam"] = [float(v) for v in cam]
        rec["depth_m"] = float(cam[2])
    else:
        rec["method"] = mode
    return rec
