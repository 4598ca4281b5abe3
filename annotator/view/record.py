"""Rerun logging of an ``EpisodeView``: small functions, one per kind of data, over plain arrays.

Entity paths (see docs/view.md):
```
world                                   identity Transform3D from the base frame (parent_frame=<base>)
world/<robot>/...                       the URDF geometry (rerun.urdf.UrdfTree), in its link frames
world/robot/tf_static, world/robot/joints/<joint>   its fixed and moving joint transforms
world/cameras/<cam>                     Transform3D T_base_cam per frame
world/cameras/<cam>/image               Pinhole (intrinsics), rgb (EncodedImage), depth (DepthImage),
                                        detections, future_boxes (Boxes2D, graph camera)
world/graph/{robot_nodes,object_nodes,invalid_nodes,invalid_rays,kinematic_edges,object_edges}
world/future/{objects_imagined,objects_actual,end_effectors_imagined,end_effectors_actual,offsets}
world/truth/objects                     Boxes3D: the simulator's true object poses (sim logs only)
timeseries/joints/<joint>/{state,command,frame_state,frame_command,imagined}
timeseries/align/<stream>/{abs_dt_ms,flagged}, timeseries/align/frame_invalid
text/cot, text/alignment_report
```
Timelines: ``frame_index`` (sequence) and ``stamp`` (the source clock's stamp_ns, a timestamp);
the 150 Hz joint streams are on ``stamp`` alone.
"""

from __future__ import annotations

import json
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np

from annotator.view.model import CameraView, EpisodeView, GraphFrame

if TYPE_CHECKING:
    import rerun as rr

from annotator.view.future import log_future
from annotator.view.series import log_alignment_series, log_joint_series
from annotator.view.timelines import (
    INVALID_COLOR,
    KINEMATIC_EDGE_COLOR,
    OBJECT_COLOR,
    OBJECT_EDGE_COLOR,
    ROBOT_COLOR,
    TRUTH_COLOR,
    PointPart,
    point_part,
    points_columns,
    set_frame_time,
    time_columns,
)

# ----------------------------------------------------------------------------------- scene


def log_base_frame(rec: rr.RecordingStream, base_frame: str) -> None:
    """Make ``world`` the robot base frame, so the URDF's named link frames and the entity tree meet."""
    import rerun as rr

    rec.log("world", rr.Transform3D(parent_frame=base_frame), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def log_robot(rec: rr.RecordingStream, ep: EpisodeView) -> list[str]:
    """The URDF (static geometry) posed per frame from the joint states; returns the joints driven."""
    import rerun as rr
    import rerun.urdf as rru

    if ep.urdf is None or not ep.urdf.is_file():
        return []
    # Geometry under world/<robot name>/ in the URDF's named link frames; its static joint transforms
    # at world/robot/tf_static, the moving ones at world/robot/joints/<joint>.
    tree = rru.UrdfTree.from_file_path(ep.urdf, "world", static_transform_entity_path="world/robot/tf_static")
    # rerun-sdk 0.46 renamed log_urdf_to_recording (now deprecated) to log_to_recording
    (getattr(tree, "log_to_recording", None) or tree.log_urdf_to_recording)(rec)
    if ep.state is None:
        return []
    index = {j: i for i, j in enumerate(ep.joint_names)}
    driven = []
    for joint in tree.joints():
        if joint.joint_type == "fixed":
            continue
        mimic = joint.mimic
        if joint.name in index:
            values = ep.state[:, index[joint.name]]
        elif mimic is not None and mimic.joint in index:
            values = mimic.multiplier * ep.state[:, index[mimic.joint]] + mimic.offset
        else:
            continue
        ok = np.nonzero(np.isfinite(values))[0]
        if ok.size == 0:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cols = joint.compute_transform_columns(values[ok].tolist(), clamp=False)
        rr.send_columns(
            f"world/robot/joints/{joint.name}", indexes=time_columns(ep, ok), columns=cols, recording=rec
        )
        driven.append(joint.name)
    return driven


def log_camera(rec: rr.RecordingStream, ep: EpisodeView, cam: CameraView) -> None:
    """Pinhole under T_base_cam, encoded images as they are, the depth image with its scale."""
    import rerun as rr

    root = f"world/cameras/{cam.name}"
    if cam.T_base_cam is not None:
        ok = np.nonzero(np.all(np.isfinite(cam.T_base_cam.reshape(-1, 16)), axis=1))[0]
        if ok.size:
            T = cam.T_base_cam[ok]
            rr.send_columns(
                root,
                indexes=time_columns(ep, ok),
                columns=rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3]),
                recording=rec,
            )
    rec.log(
        f"{root}/image",
        rr.Pinhole(
            image_from_camera=cam.K,
            resolution=[cam.width, cam.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.12,
        ),
        static=True,
    )
    if cam.images:
        rr.send_columns(
            f"{root}/image/rgb",
            indexes=time_columns(ep, cam.image_frames),
            columns=rr.EncodedImage.columns(blob=list(cam.images), media_type=list(cam.media_types)),
            recording=rec,
        )
    if cam.depth_frames is not None and cam.depth:
        for frame, depth in zip(cam.depth_frames, cam.depth, strict=True):
            set_frame_time(rec, ep, int(frame))
            rec.log(f"{root}/image/depth", rr.DepthImage(depth, meter=cam.depth_meter))
        rec.reset_time()


def log_detections(rec: rr.RecordingStream, ep: EpisodeView, camera: str) -> None:
    """The graph stage's detections as labelled 2D boxes on the graph camera's image."""
    import rerun as rr

    g = ep.graph
    if g is None or not g.graphs:
        return
    centers, halves, labels, colors, lengths = [], [], [], [], []
    for graph in g.graphs:
        n = 0
        for det in graph.detections:
            box = det.get("bbox")
            if box is None or len(box) != 4:
                continue
            x0, y0, x1, y1 = (float(v) for v in box)
            centers.append(((x0 + x1) / 2, (y0 + y1) / 2))
            halves.append(((x1 - x0) / 2, (y1 - y0) / 2))
            score = det.get("score")
            text = str(det.get("label", ""))
            if score is not None:
                text += f" {float(score):.2f}"
            if not det.get("valid", True):
                text += f" ✗ {det.get('reason') or 'invalid'}"
            labels.append(text)
            colors.append(OBJECT_COLOR if det.get("valid", True) else INVALID_COLOR)
            n += 1
        lengths.append(n)
    cols = rr.Boxes2D.columns(
        centers=np.asarray(centers).reshape(-1, 2),
        half_sizes=np.asarray(halves).reshape(-1, 2),
        labels=labels,
        colors=np.asarray(colors, dtype=np.uint8).reshape(-1, 3),
    )
    rr.send_columns(
        f"world/cameras/{camera}/image/detections",
        indexes=time_columns(ep, g.frames),
        columns=cols.partition(lengths),
        recording=rec,
    )


def split_nodes(graph: GraphFrame) -> dict[str, np.ndarray]:
    """Indices of the robot (joint / end-effector) nodes, object nodes and invalid nodes of a graph."""
    types = np.asarray(graph.types)
    finite = np.all(np.isfinite(graph.positions), axis=1) if graph.positions.size else np.zeros(0, bool)
    robot = np.isin(types, ("joint", "end_effector"))
    return {
        "robot_nodes": np.nonzero(robot & finite)[0],
        "object_nodes": np.nonzero(~robot & finite)[0],
        "invalid_nodes": np.nonzero(~graph.valid & finite)[0],
    }


def split_edges(graph: GraphFrame) -> dict[str, np.ndarray]:
    """The edges [k, 2] between robot nodes and those touching an object node (both ends finite)."""
    n = len(graph.types)
    e = graph.edges.reshape(-1, 2).astype(np.int64)
    e = e[np.all((e >= 0) & (e < n), axis=1)]
    types = np.asarray(graph.types, dtype=object)
    finite = np.all(np.isfinite(graph.positions), axis=1)
    e = e[finite[e[:, 0]] & finite[e[:, 1]]]
    touches = (types[e[:, 0]] == "object") | (types[e[:, 1]] == "object")
    return {"kinematic_edges": e[~touches], "object_edges": e[touches]}


INVALID_RAY_M = 2.0  # length of the ray drawn for an object node without a position


def invalid_rays(
    graph: GraphFrame, K: np.ndarray, T_base_cam: np.ndarray
) -> tuple[list[np.ndarray], list[str]]:
    """For each invalid object node with no position: the camera ray through its box centre (base
    frame, ``INVALID_RAY_M`` long), labelled with the reason, so the viewer shows where it was seen."""
    if not np.all(np.isfinite(T_base_cam)):
        return [], []
    rays, labels = [], []
    Kinv = np.linalg.inv(K)
    for det in graph.detections:
        i, box = det.get("node"), det.get("bbox")
        if not isinstance(i, int) or not (0 <= i < len(graph.types)) or box is None or len(box) != 4:
            continue
        if graph.valid[i] or np.all(np.isfinite(graph.positions[i])):
            continue
        d = T_base_cam[:3, :3] @ (Kinv @ np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2, 1.0]))
        origin = T_base_cam[:3, 3]
        rays.append(np.stack([origin, origin + INVALID_RAY_M * d / np.linalg.norm(d)]))
        labels.append(f"{graph.labels[i]} ✗ {graph.reasons[i] or det.get('reason') or 'invalid'}")
    return rays, labels


def log_graph(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """Nodes as 3D points in two colours (invalid ones marked), edges as 3D lines, as stored; an
    invalid object node without a position as a red ray through its detection box."""
    import rerun as rr

    g = ep.graph
    if g is None or not g.graphs:
        return
    times = time_columns(ep, g.frames)
    parts: dict[str, list[PointPart]] = {"robot_nodes": [], "object_nodes": [], "invalid_nodes": []}
    strips: dict[str, list[np.ndarray]] = {"kinematic_edges": [], "object_edges": []}
    cam = ep.camera(ep.graph_camera)
    rays: list[list[np.ndarray]] = []
    ray_labels: list[str] = []
    for frame, graph in zip(g.frames, g.graphs, strict=True):
        nodes = split_nodes(graph)
        is_ee = np.asarray(graph.types, dtype=object) == "end_effector"
        for name, base, radius in (("robot_nodes", ROBOT_COLOR, 0.012), ("object_nodes", OBJECT_COLOR, 0.02)):
            idx = nodes[name]
            colors = np.where(graph.valid[idx, None], np.array(base), np.array(INVALID_COLOR))
            radii = np.where(is_ee[idx], 0.02, radius)
            parts[name].append((graph.positions[idx], [graph.labels[i] for i in idx], colors, radii))
        idx = nodes["invalid_nodes"]
        labels = [f"{graph.labels[i]} ✗ {graph.reasons[i] or 'invalid'}" for i in idx]
        parts["invalid_nodes"].append(point_part(list(graph.positions[idx]), labels, INVALID_COLOR, 0.03))
        for name, e in split_edges(graph).items():
            strips[name].append(graph.positions[e])  # [k, 2, 3]
        if cam is not None and cam.T_base_cam is not None:
            r, lab = invalid_rays(graph, cam.K, cam.T_base_cam[frame])
            rays.append(r)
            ray_labels += lab
    for name, plist in parts.items():
        cols, lengths = points_columns(plist)
        rr.send_columns(f"world/graph/{name}", indexes=times, columns=cols.partition(lengths), recording=rec)
    for name, color in (("kinematic_edges", KINEMATIC_EDGE_COLOR), ("object_edges", OBJECT_EDGE_COLOR)):
        lengths = [len(s) for s in strips[name]]
        total = sum(lengths)
        cols = rr.LineStrips3D.columns(
            strips=np.concatenate(strips[name]).astype(np.float32).reshape(-1, 2, 3),
            colors=np.tile(color, (total, 1)).astype(np.uint8),
            radii=np.full(total, 0.004, dtype=np.float32),
        )
        rr.send_columns(f"world/graph/{name}", indexes=times, columns=cols.partition(lengths), recording=rec)
    if ray_labels:
        flat = [r for frame_rays in rays for r in frame_rays]
        cols = rr.LineStrips3D.columns(
            strips=np.asarray(flat, dtype=np.float32).reshape(-1, 2, 3),
            labels=ray_labels,
            colors=np.tile(INVALID_COLOR, (len(flat), 1)).astype(np.uint8),
            radii=np.full(len(flat), 0.003, dtype=np.float32),
        )
        rr.send_columns(
            "world/graph/invalid_rays",
            indexes=time_columns(ep, g.frames[: len(rays)]),
            columns=cols.partition([len(r) for r in rays]),
            recording=rec,
        )


# ------------------------------------------------------------------------------------ text


def cot_markdown(text: str, record: dict[str, Any]) -> str:
    """The CoT text of a frame (one paragraph per tagged line) and its structured record."""
    body = "\n\n".join(line for line in text.splitlines() if line.strip()) + "\n" if text else ""
    if record:
        # one top-level key per line (json's C encoder: an indented dump is 10x slower in pure Python)
        lines = ",\n".join(
            f"  {json.dumps(k)}: {json.dumps(record[k], sort_keys=True)}" for k in sorted(record)
        )
        body += "\n### record\n\n```json\n{\n" + lines + "\n}\n```\n"
    return body


def log_text(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """The CoT text of each frame, and the alignment report, as text documents."""
    import rerun as rr

    if ep.cot is not None and ep.cot.texts:
        docs = [cot_markdown(t, r) for t, r in zip(ep.cot.texts, ep.cot.records, strict=True)]
        rr.send_columns(
            "text/cot",
            indexes=time_columns(ep, ep.cot.frames),
            columns=rr.TextDocument.columns(text=docs, media_type=["text/markdown"] * len(docs)),
            recording=rec,
        )
    lines = [
        f"# {ep.episode}",
        "",
        f"source: `{ep.source}`",
        f"stages: {', '.join(ep.stages) or 'none'}",
        f"frames: {ep.num_frames}",
    ]
    if ep.align_report:
        try:
            report = json.dumps(json.loads(ep.align_report), indent=2, sort_keys=True)
        except json.JSONDecodeError:
            report = ep.align_report
        lines += ["", "## Alignment report", "", "```json", report, "```"]
    rec.log(
        "text/alignment_report", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True
    )


def log_truth(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """The simulator's true object poses as labelled wireframe boxes (to judge the graph against)."""
    import rerun as rr

    tr = ep.truth
    if tr is None or tr.frames.size == 0:
        return
    n, m = tr.positions.shape[:2]
    rec.log(
        "world/truth/objects",
        rr.Boxes3D.from_fields(
            half_sizes=tr.sizes / 2,
            labels=list(tr.labels),
            colors=[TRUTH_COLOR] * m,
            fill_mode="majorwireframe",
        ),
        static=True,
    )
    cols = rr.Boxes3D.columns(
        centers=tr.positions.reshape(-1, 3), quaternions=tr.orientations_xyzw.reshape(-1, 4)
    )
    rr.send_columns(
        "world/truth/objects",
        indexes=time_columns(ep, tr.frames),
        columns=cols.partition([m] * n),
        recording=rec,
    )


def record_episode(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """Log everything there is of an episode into ``rec``."""
    log_base_frame(rec, ep.base_frame)
    log_robot(rec, ep)
    for cam in ep.cameras:
        log_camera(rec, ep, cam)
    log_detections(rec, ep, ep.graph_camera)
    log_graph(rec, ep)
    log_future(rec, ep)
    log_truth(rec, ep)
    log_joint_series(rec, ep)
    log_alignment_series(rec, ep)
    log_text(rec, ep)
