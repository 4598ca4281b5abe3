"""The per-frame Pose-Object Graph (Algorithm 1 of the paper) of one episode.

Per frame of the ``[graph] camera``: detect (``[graph] detector``), place each detection in 3D from the
depth image by ``[graph] depth`` (``perception.backprojection``; RGB-only, ``plane``: from the box and the
support plane, ``perception.plane``), transform to the base frame, connect
(chain edges, end effector to every object). Invalid depth or a missing joint state keeps the node,
flagged. The grasp and occlusion rules are ``perception.grasp``'s.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from annotator.config import PipelineConfig
from annotator.perception.grasp import (
    OCCLUDED_MAX,
    VIEW_POINTS,
    VIEW_TOL_M,
    VIEW_VOXEL_M,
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
    from annotator.geometry import transform_points
    from annotator.perception.backprojection import estimate_point
    from annotator.perception.detectors import DetectorInput

    g = cfg.graph
    cam = g.camera
    K = inp.K[cam]
    T_all = inp.camera_T[cam]
    images = frame_images(inp, cfg, cam)
    lay = inp.layout
    n_robot = len(lay.links)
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
        T = T_all[f]
        pose_ok = bool(np.isfinite(T).all())
        positions = [list(map(float, p)) for p in inp.robot_positions[f]]
        valid = [state_ok] * n_robot
        reason = ["" if state_ok else "no joint state at this frame"] * n_robot
        types = list(lay.types)
        labels = list(lay.labels)
        det_rows = []
        plane_held = held_in_image(K, T, [d.bbox for d in dets], grippers.tcp[f], grippers.closure[f]) \
            if plane and g.grasp_radius_m > 0 and grippers.closure is not None else {}
        for k_det, d in enumerate(dets):
            est = plane_depth_estimate(K, T, d.bbox, imgs.height, g, plane_held.get(k_det), grippers.tcp[f]) if plane else \
                estimate_point(imgs.depth, K, d.bbox, d.mask, g.depth, g.min_depth_m, g.max_depth_m)
            node = len(positions)
            ok, why = est.valid, est.reason
            p_base = np.full(3, np.nan)
            method: str = g.depth
            if ok and not pose_ok:
                ok, why = False, "no camera pose at this frame (joint state missing)"
            if ok:
                p_base = transform_points(T, np.asarray(est.point_cam))
                pts = transform_points(T, est.points) if est.points is not None else None
                held = held_by(pts, grippers, f, g.grasp_radius_m) if g.depth == "centroid" else \
                    plane_held.get(k_det)
                if held is not None:
                    p_base = inp.robot_positions[f, lay.end_effector_nodes[held]].copy()
                    method = "grasp"
                    stats["held_detections"] += 1
            positions.append([float(v) for v in p_base])
            valid.append(ok)
            reason.append(why)
            types.append("object")
            labels.append(d.label)
            det_rows.append({"label": d.label, "score": float(d.score), "bbox": [float(b) for b in d.bbox],
                             "depth_m": float(est.depth_m), "point_cam": [float(v) for v in est.point_cam],
                             "point_base": [float(v) for v in p_base], "valid": ok, "reason": why, "node": node,
                             "method": method})
            if method == "centroid" and est.points is not None and ok:
                clean = est.occluded <= OCCLUDED_MAX
                cloud = voxel_means(pts, VIEW_VOXEL_M) if clean else subsample(pts, VIEW_POINTS)
                views.append(ObjectView(f, len(det_rows) - 1, node, d.label, p_base, cloud, est.occluded,
                                   VIEW_TOL_M + 0.5 * est.depth_m / K[0, 0]))
            stats["detections"] += 1
            stats["invalid_detections"] += int(not ok)
        edges = [list(e) for e in lay.edges]
        edges += [[ee, n_robot + k] for ee in lay.end_effector_nodes for k in range(len(dets))]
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
