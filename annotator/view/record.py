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
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from annotator.view.episode import CameraView, EpisodeView, GraphFrame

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
    tree.log_urdf_to_recording(rec)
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


PointPart = tuple[np.ndarray, list[str], np.ndarray, np.ndarray]


def _part(
    points: list[np.ndarray], labels: list[str], color: tuple[int, int, int], radius: float
) -> PointPart:
    return (
        np.asarray(points, dtype=np.float64).reshape(-1, 3),
        labels,
        np.tile(color, (len(points), 1)),
        np.full(len(points), radius),
    )


def _points_columns(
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
        parts["invalid_nodes"].append(_part(list(graph.positions[idx]), labels, INVALID_COLOR, 0.03))
        for name, e in split_edges(graph).items():
            strips[name].append(graph.positions[e])  # [k, 2, 3]
        if cam is not None and cam.T_base_cam is not None:
            r, lab = invalid_rays(graph, cam.K, cam.T_base_cam[frame])
            rays.append(r)
            ray_labels += lab
    for name, plist in parts.items():
        cols, lengths = _points_columns(plist)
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


# ------------------------------------------------------------------------------ CoT future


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
            parts[f"{kind}_imagined"].append(_part(im_pos, im_lab, IMAGINED_COLOR, radius))
            actual_color = ACTUAL_FUTURE_COLOR if kind == "objects" else ROBOT_COLOR
            parts[f"{kind}_actual"].append(_part(act_pos, act_lab, actual_color, radius))
        offsets.append(segs)
        fb = future_boxes(record)
        boxes += fb
        box_lengths.append(len(fb))
    times = time_columns(ep, c.frames)
    for name, plist in parts.items():
        if any(len(pp[1]) for pp in plist):
            cols, lengths = _points_columns(plist)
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


# ------------------------------------------------------------------------------ time series


def _series(rec: rr.RecordingStream, path: str, indexes: Iterable[rr.TimeColumn], values: np.ndarray) -> None:
    import rerun as rr

    rr.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values), recording=rec)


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
            _series(rec, f"{root}/{s.name}", [clock_column(s.stamp_ns[ok])], s.position[ok, j])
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
            _series(rec, f"{root}/{name}", time_columns(ep, ok), arr[ok, j])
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
        _series(rec, path, time_columns(ep, frames[ok]), q[ok, j])


def log_alignment_series(rec: rr.RecordingStream, ep: EpisodeView) -> None:
    """Each stream's |Δt| (ms) per frame; flagged frames (not valid) as red crosses."""
    import rerun as rr

    for a in ep.alignment:
        root = f"timeseries/align/{a.stream}"
        absdt = np.abs(a.dt_ns) / 1e6
        ok = np.nonzero(np.isfinite(absdt))[0]
        rec.log(f"{root}/abs_dt_ms", rr.SeriesLines(names=[f"{a.stream} |Δt| ms"]), static=True)
        if ok.size:
            _series(rec, f"{root}/abs_dt_ms", time_columns(ep, ok), absdt[ok])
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
            _series(rec, f"{root}/flagged", time_columns(ep, bad), np.nan_to_num(absdt[bad], nan=0.0))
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
            _series(rec, "timeseries/align/frame_invalid", time_columns(ep, bad), np.zeros(bad.size))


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
