"""The per-frame Pose-Object Graph (Algorithm 1 of the paper) of one episode.

Per frame of the ``[graph] camera``: detect (``[graph] detector``), place each detection in 3D from the
depth image by ``[graph] depth`` (``perception.backprojection``; RGB-only, ``plane``: from the box and the
support plane, ``perception.plane``), transform to the base frame, connect
(chain edges, end effector to every object). Invalid depth or a missing joint state keeps the node,
flagged. The grasp and occlusion rules are ``perception.grasp``'s.

``frame_graph`` is one frame's work: ``build_graphs`` calls it for every frame of a recorded episode,
the closed-loop evaluation (``eval.online_graph``) for every control step of a live simulation, so both
build the same graph from the same images.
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
    from annotator.perception.detectors import DetectorInput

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
    stats: dict[str, Any] = {"frames": len(inp.frame_index), "frames_without_image": 0, "frames_without_state": 0,
             "detections": 0, "invalid_detections": 0, "held_detections": 0, "object_nodes_per_frame_max": 0,
             "frames_with_depth": 0, "frames_zero_depth": 0}
    classes = set(g.classes)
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
            dets = [d for d in dets if d.score >= g.min_score and (not classes or d.label in classes)]
        else:
            stats["frames_without_image"] += 1
        state_ok = bool(inp.state_valid[f])
        if not state_ok:
            stats["frames_without_state"] += 1
        fg = frame_graph(lay, inp.robot_positions[f], state_ok, T_all[f], K, imgs.depth, dets, g, grippers, f,
                         image_height=imgs.height)
        det_rows = [o.row for o in fg.objects]
        for k, o in enumerate(fg.objects):
            est, ok, pts = o.estimate, o.row["valid"], o.points_base
            stats["held_detections"] += int(o.held is not None)
            if o.row["method"] == "centroid" and est.points is not None and ok:
                clean = est.occluded <= OCCLUDED_MAX
                cloud = voxel_means(pts, VIEW_VOXEL_M) if clean else subsample(pts, VIEW_POINTS)
                views.append(ObjectView(f, k, o.row["node"], o.row["label"], np.asarray(o.row["point_base"]), cloud,
                                        est.occluded, VIEW_TOL_M + 0.5 * est.depth_m / K[0, 0]))
            stats["detections"] += 1
            stats["invalid_detections"] += int(not ok)
        positions, types, labels, valid, reason, edges = fg.positions, fg.types, fg.labels, fg.valid, fg.reason, \
            fg.edges
        stats["object_nodes_per_frame_max"] = max(stats["object_nodes_per_frame_max"], len(dets))
        cols["frame_index"].append(int(inp.frame_index[f]))
        cols["stamp_ns"].append(int(inp.stamp_ns[f]))
        cols["image_valid"].append(bool(image_ok))
        cols["node_positions"].append(positions)
        cols["node_types"].append(types)
        cols["node_labels"].append(labels)
        cols["node_valid"].append(valid)
        cols["node_reason"].append(reason)
        cols["edge_index"].append(edges)
        cols["detections"].append(det_rows)
        cols["camera_poses"].append([{"camera": c, "T_base_cam": [float(v) for v in inp.camera_T[c][f].ravel()]}
                                     for c in cam_names if np.isfinite(inp.camera_T[c][f]).all()])
    stats["kept_through_occlusion"] = keep_through_occlusion(views, cols)
    if grippers.unusable:  # the held-object rule is off for these end effectors: say why
        stats["grasp_rule_off"] = dict(grippers.unusable)
    return cols, stats


@dataclass(frozen=True)
class ObjectNode:
    """One detection placed in the graph, and what the episode-level rules need of it."""

    # The detection's row of the graph table's ``detections`` column.
    row: dict[str, Any]
    # The depth estimate (camera frame) and its visible points in the base frame (``centroid`` mode).
    estimate: Any
    points_base: np.ndarray | None
    # The end effector holding it (index into ``[robot] end_effectors``), or None.
    held: int | None


@dataclass(frozen=True)
class FrameGraph:
    """One frame's graph: robot nodes first (the layout's order), then one node per detection."""

    positions: list[list[float]]
    types: list[str]
    labels: list[str]
    valid: list[bool]
    reason: list[str]
    edges: list[list[int]]
    objects: list[ObjectNode]


def frame_graph(layout: Any, robot_positions: np.ndarray, state_ok: bool, T_base_cam: np.ndarray, K: np.ndarray,
                depth: np.ndarray | None, detections: Sequence[Any], graph: Any, grippers: GripperStates | None,
                f: int, image_height: int | None = None) -> FrameGraph:
    """The graph of frame ``f`` (the row of ``grippers`` to use).

    ``robot_positions`` (R, 3): the layout's nodes in the base frame; ``state_ok``: whether the joint
    state is valid; ``T_base_cam``: the graph camera's pose (NaN if unknown); ``depth`` (H, W) metres;
    ``detections``: ``perception.detectors.Detection`` already filtered by score and class; ``graph``:
    the ``[graph]`` config (depth mode, depth range, grasp radius); ``image_height``: the colour image's
    height in pixels (``plane`` mode, RGB-only: ``depth`` is None, nodes come from ``perception.plane``).
    """
    from annotator.geometry import transform_points
    from annotator.perception.backprojection import estimate_point

    n_robot = len(layout.links)
    pose_ok = bool(np.isfinite(T_base_cam).all())
    positions = [list(map(float, p)) for p in robot_positions]
    valid = [state_ok] * n_robot
    reason = ["" if state_ok else "no joint state at this frame"] * n_robot
    types = list(layout.types)
    labels = list(layout.labels)
    objects: list[ObjectNode] = []
    plane = graph.depth == "plane"
    tcp = grippers.tcp[f] if grippers is not None else None
    plane_held: dict[int, int] = {}
    if plane and grippers is not None and grippers.closure is not None and graph.grasp_radius_m > 0:
        plane_held = held_in_image(K, T_base_cam, [d.bbox for d in detections], grippers.tcp[f], grippers.closure[f])
    for k_det, d in enumerate(detections):
        if plane:
            if image_height is None:
                raise ValueError("frame_graph: plane mode needs image_height")
            est = plane_depth_estimate(K, T_base_cam, d.bbox, image_height, graph, plane_held.get(k_det), tcp)
        else:
            est = estimate_point(depth, K, d.bbox, d.mask, graph.depth, graph.min_depth_m, graph.max_depth_m)
        node = len(positions)
        ok, why = est.valid, est.reason
        p_base = np.full(3, np.nan)
        method: str = graph.depth
        pts = None
        held = None
        if ok and not pose_ok:
            ok, why = False, "no camera pose at this frame (joint state missing)"
        if ok:
            p_base = transform_points(T_base_cam, np.asarray(est.point_cam))
            pts = transform_points(T_base_cam, est.points) if est.points is not None else None
            if graph.depth == "centroid" and grippers is not None:
                held = held_by(pts, grippers, f, graph.grasp_radius_m)
            elif plane:
                held = plane_held.get(k_det)
            if held is not None:
                p_base = robot_positions[layout.end_effector_nodes[held]].copy()
                method = "grasp"
        positions.append([float(v) for v in p_base])
        valid.append(ok)
        reason.append(why)
        types.append("object")
        labels.append(d.label)
        row = {"label": d.label, "score": float(d.score), "bbox": [float(b) for b in d.bbox],
               "depth_m": float(est.depth_m), "point_cam": [float(v) for v in est.point_cam],
               "point_base": [float(v) for v in p_base], "valid": ok, "reason": why, "node": node,
               "method": method}
        objects.append(ObjectNode(row, est, pts, held))
    edges = [list(e) for e in layout.edges]
    edges += [[ee, n_robot + k] for ee in layout.end_effector_nodes for k in range(len(detections))]
    return FrameGraph(positions, types, labels, valid, reason, edges, objects)
