"""The graph stage: the per-frame Pose-Object Graph (Algorithm 1 of the paper), plus the calibration check.

Reads ``align/frames.parquet`` and the ingest stage's images, camera_info.json, tf_static.json and
metadata.json of one episode; writes ``graph/graph.parquet`` (schema ``graph``) and
``graph/calibration.json``.

Per episode: forward kinematics of every frame's joint vector in one batched call (joint and
end-effector nodes, camera poses: ``/tf_static`` mount composed with FK), then per frame of the
``[graph] camera``: detect (``[graph] detector``), place each detection in 3D from the depth image by
``[graph] depth`` (``perception.backprojection``), transform to the base frame, connect (chain edges,
end effector to every object). Invalid depth or a missing joint state keeps the node, flagged.

Two episode-level rules of the default ``centroid`` mode (documented in pipelines/README.md, [graph]):
an object between the fingers of a gripper and touching its TCP is *held* and placed at the end
effector (``held_by``; the hand hides most of it), and a resting object seen partly hidden keeps the
estimate of its latest clear view when its visible points have not moved (``keep_through_occlusion``).
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.config import PipelineConfig
from annotator.errors import GeometryError, WorkdirError
from annotator.workdir import Workdir, atomic_write_bytes, dumps_json, read_json

GRAPH_FILE = "graph.parquet"
CALIBRATION_FILE = "calibration.json"
META_GRAPH = b"graphcot.graph"
# The calibration check of the graph stage looks at about this many evenly spaced frames (a median
# over them flags a wrong extrinsic as well as all frames would, at a third of the cost for 6 s at
# 30 Hz); `annotate calibrate` looks at every frame.
CALIBRATION_FRAMES = 60


# ----------------------------------------------------------------------------- inputs
class RowReader:
    """Random access to rows of an ingest image table, one cached row group at a time."""

    COLUMNS = ["stamp_ns", "encoding", "width", "height", "step", "data"]

    def __init__(self, path: Path) -> None:
        import pyarrow.parquet as pq

        if not path.is_file():
            raise WorkdirError(f"{path}: missing; rerun 'annotate ingest' with this pipeline")
        self.path = path
        self.file = pq.ParquetFile(path)
        sizes = [self.file.metadata.row_group(g).num_rows for g in range(self.file.num_row_groups)]
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._group = -1
        self._cols: dict[str, Any] = {}

    def row(self, i: int, columns: list[str] | None = None) -> dict[str, Any]:
        """Row ``i`` (all of COLUMNS, or just ``columns``); a row group's column is read once, when first asked."""
        g = int(np.searchsorted(self.starts, i, side="right") - 1)
        if not (0 <= i < self.starts[-1]):
            raise WorkdirError(f"{self.path}: row {i} does not exist; rerun 'annotate align --force'")
        if g != self._group:
            self._cols = {}
            self._group = g
        wanted = self.COLUMNS if columns is None else columns
        missing = [c for c in wanted if c not in self._cols]
        if missing:
            table = self.file.read_row_group(g, columns=missing)
            self._cols.update({c: table.column(c).combine_chunks() for c in missing})
        k = i - int(self.starts[g])
        return {c: _binary_view(self._cols[c], k) if c == "data" else self._cols[c][k].as_py() for c in wanted}


def _binary_view(arr: Any, k: int) -> memoryview:
    """Value ``k`` of a binary Arrow array as a read-only view of its buffer (no copy of the payload)."""
    import pyarrow as pa

    offsets = np.frombuffer(arr.buffers()[1], dtype=np.int64 if pa.types.is_large_binary(arr.type) else np.int32)
    lo, hi = int(offsets[arr.offset + k]), int(offsets[arr.offset + k + 1])
    buf = arr.buffers()[2]
    return memoryview(buf)[lo:hi] if buf is not None else memoryview(b"")


@dataclass
class EpisodeInputs:
    """What the graph stage and the calibration check read for one episode."""

    episode: str
    frames: Any  # pyarrow Table (align_frames)
    frame_index: np.ndarray
    stamp_ns: np.ndarray
    q: np.ndarray  # (F, J), NaN rows where state.valid is false
    state_valid: np.ndarray
    model: Any  # kinematics.RobotModel
    layout: Any  # kinematics.GraphLayout
    robot_positions: np.ndarray  # (F, R, 3) base frame, NaN where the state is invalid
    K: dict[str, np.ndarray]
    sizes: dict[str, tuple[int, int]]
    # T_base_cam (F, 4, 4) per camera whose mount is known; NaN rows where its pose is unknown.
    camera_T: dict[str, np.ndarray]
    camera_missing: dict[str, str]
    metadata: dict[str, Any]
    ingest_dir: Path
    # T_base_link (F, 4, 4) of every link FK was evaluated for (nodes, camera mounts, fingers).
    link_T: dict[str, np.ndarray]

    def rows(self, camera: str, kind: str) -> np.ndarray:
        """Ingest row per frame of stream ``<camera>.<kind>`` (-1 where unmatched or not configured)."""
        name = f"{camera}.{kind}.row"
        if name not in self.frames.schema.names:
            return np.full(len(self.frame_index), -1, dtype=np.int64)
        col = self.frames.column(name)
        return np.asarray(col.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)

    def reader(self, camera: str, kind: str) -> RowReader:
        return RowReader(self.ingest_dir / "streams" / f"{camera}.{kind}.parquet")


def _intrinsics(cfg: PipelineConfig, infos: dict[str, Any], cam: str, where: Path) -> tuple[np.ndarray, tuple[int, int]]:
    from annotator.perception.backprojection import intrinsics_matrix

    info = infos.get(cam)
    c = cfg.cameras[cam]
    if info and (info.get("K") or info.get("k")):
        K = intrinsics_matrix(info, f"{where}: camera '{cam}'")
        return K, (int(info.get("width", 0)), int(info.get("height", 0)))
    if c.intrinsics:
        fx, fy, cx, cy = c.intrinsics
        w = int((info or {}).get("width", 0))
        h = int((info or {}).get("height", 0))
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), (w, h)
    raise GeometryError(f"{where}: camera '{cam}' has no intrinsics (no CameraInfo on {c.info or 'any topic'}); "
                        f"set [cameras.{cam}] info or intrinsics")


def load_episode(episode: str, cfg: PipelineConfig, work: Workdir) -> EpisodeInputs:
    from annotator.kinematics import RobotModel, resolve_mount
    from annotator.stages.align import FRAMES_FILE, read_frames

    align_dir = work.require(episode, "align")
    ingest_dir = work.require(episode, "ingest")
    frames = read_frames(align_dir / FRAMES_FILE)
    n = frames.num_rows
    frame_index = frames.column("frame_index").to_numpy()
    stamp_ns = frames.column("stamp_ns").to_numpy()
    J = len(cfg.robot.joints)
    q = np.asarray(frames.column("state").combine_chunks().flatten().to_numpy(zero_copy_only=False),
                   dtype=np.float64).reshape(n, J) if n else np.zeros((0, J))
    state_valid = np.asarray(frames.column("state.valid").to_numpy(zero_copy_only=False), dtype=bool)
    state_valid &= np.isfinite(q).all(axis=1)
    q_safe = np.where(state_valid[:, None], q, 0.0)

    model = RobotModel.from_config(cfg.robot)
    layout = model.graph_layout()
    info_path = ingest_dir / "camera_info.json"
    tf_path = ingest_dir / "tf_static.json"
    tf_static = read_json(tf_path) if tf_path.is_file() else []
    mounts: dict[str, Any] = {}
    missing: dict[str, str] = {}
    for cam, c in cfg.cameras.items():
        try:
            mounts[cam] = resolve_mount(model, tf_static, c.frame, str(tf_path))
        except GeometryError as err:
            if cam == cfg.graph.camera:
                raise
            missing[cam] = str(err)
    fingers = [link for ee in cfg.robot.end_effectors for link in model.gripper(ee).finger_links]
    # Every link the stage needs, for every frame, in one batched FK call.
    links = list(dict.fromkeys([*layout.links, *(m.link for m in mounts.values()), *fingers]))
    T_links = model.link_poses(q_safe, links) if n else np.zeros((0, len(links), 4, 4))
    link_T = {link: T_links[:, i] for i, link in enumerate(links)}
    robot = np.stack([link_T[link][:, :3, 3] for link in layout.links], axis=1) if n else \
        np.zeros((0, len(layout.links), 3))
    robot[~state_valid] = np.nan

    infos = read_json(info_path) if info_path.is_file() else {}
    K: dict[str, np.ndarray] = {}
    sizes: dict[str, tuple[int, int]] = {}
    camera_T: dict[str, np.ndarray] = {}
    for cam in cfg.cameras:
        try:
            K[cam], sizes[cam] = _intrinsics(cfg, infos, cam, info_path)
        except GeometryError as err:
            if cam == cfg.graph.camera:
                raise
            missing[cam] = str(err)
            continue
        if cam in mounts:
            mount = mounts[cam]
            T = link_T[mount.link] @ mount.T_link_frame
            if not model.is_static(mount.link):
                T[~state_valid] = np.nan
            camera_T[cam] = T
    meta_path = ingest_dir / "metadata.json"
    metadata = read_json(meta_path) if meta_path.is_file() else {}
    return EpisodeInputs(episode, frames, frame_index, stamp_ns, q, state_valid, model, layout, robot, K, sizes,
                         camera_T, missing, metadata, ingest_dir, link_T)


# ----------------------------------------------------------------------------- per-frame images
@dataclass(frozen=True)
class FrameImages:
    stamp_ns: int
    width: int
    height: int
    rgb: Callable[[], np.ndarray] | None
    segmentation: Callable[[], np.ndarray] | None
    # Decodes the depth image (None: no depth at this frame); ``depth`` calls it once, when first read.
    depth_fn: Callable[[], np.ndarray] | None = None

    @functools.cached_property
    def depth(self) -> np.ndarray | None:
        """(H, W) float32 metres, or None."""
        return self.depth_fn() if self.depth_fn is not None else None


# Depth encodings whose decoded shape is the row's (height, width): decoded only when read.
_RAW_DEPTH = ("16uc1", "mono16", "32fc1")


def frame_images(inp: EpisodeInputs, cfg: PipelineConfig, camera: str) -> Callable[[int], FrameImages]:
    """A function frame position -> the camera's depth, colour and segmentation, each decoded when read."""
    from annotator.perception.images import decode_depth, decode_ids, decode_rgb

    cam = cfg.cameras[camera]
    readers: dict[str, RowReader] = {}
    rows = {k: inp.rows(camera, k) for k in ("rgb", "depth", "segmentation")}

    def reader(kind: str) -> RowReader:
        if kind not in readers:
            readers[kind] = inp.reader(camera, kind)
        return readers[kind]

    def get(f: int) -> FrameImages:
        depth_fn = None
        stamp = int(inp.stamp_ns[f])
        w, h = inp.sizes.get(camera, (0, 0))
        if rows["depth"][f] >= 0:
            i = int(rows["depth"][f])

            def depth_fn(i: int = i) -> np.ndarray:
                return decode_depth(reader("depth").row(i), cam.depth_scale, f"{reader('depth').path} row {i}")

            head = reader("depth").row(i, ["stamp_ns", "encoding", "width", "height"])
            stamp = int(head["stamp_ns"])
            if str(head["encoding"]).lower() in _RAW_DEPTH:
                h, w = int(head["height"]), int(head["width"])
            else:  # compressed: the shape is the decoded image's
                depth = depth_fn()
                h, w = depth.shape

                def depth_fn(depth: np.ndarray = depth) -> np.ndarray:  # type: ignore[misc]
                    return depth
        rgb = seg = None
        if rows["rgb"][f] >= 0:
            r = int(rows["rgb"][f])
            stamp = int(reader("rgb").row(r, ["stamp_ns"])["stamp_ns"])

            def rgb_fn(r: int = r) -> np.ndarray:
                return decode_rgb(reader("rgb").row(r), f"{reader('rgb').path} row {r}")

            rgb = rgb_fn
        if rows["segmentation"][f] >= 0:
            s = int(rows["segmentation"][f])

            def seg_fn(s: int = s) -> np.ndarray:
                return decode_ids(reader("segmentation").row(s), f"{reader('segmentation').path} row {s}")

            seg = seg_fn
        return FrameImages(stamp, w, h, rgb, seg, depth_fn)

    return get


# ----------------------------------------------------------------------------- the stage
def graph_schema(meta: dict[str, Any]) -> Any:

    from annotator.schemas import schema

    base = schema("graph")
    md = dict(base.metadata or {})
    md[META_GRAPH] = json.dumps(meta, sort_keys=True).encode()
    return base.with_metadata(md)


def build_graphs(inp: EpisodeInputs, cfg: PipelineConfig, detector: Any) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    """The graph table's columns (python lists) and stats."""
    from annotator.kinematics import transform_points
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
    stats = {"frames": len(inp.frame_index), "frames_without_image": 0, "frames_without_state": 0,
             "detections": 0, "invalid_detections": 0, "held_detections": 0, "object_nodes_per_frame_max": 0,
             "frames_with_depth": 0, "frames_zero_depth": 0}
    classes = set(g.classes)
    cam_names = [c for c in cfg.cameras if c in inp.camera_T]
    grippers = gripper_states(inp, cfg)
    views: list[_View] = []
    for f in range(len(inp.frame_index)):
        imgs = images(f)
        image_ok = imgs.depth is not None and (not need_seg or imgs.segmentation is not None)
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
        for d in dets:
            est = estimate_point(imgs.depth, K, d.bbox, d.mask, g.depth, g.min_depth_m, g.max_depth_m)
            node = len(positions)
            ok, why = est.valid, est.reason
            p_base = np.full(3, np.nan)
            method: str = g.depth
            if ok and not pose_ok:
                ok, why = False, "no camera pose at this frame (joint state missing)"
            if ok:
                p_base = transform_points(T, np.asarray(est.point_cam))
                pts = transform_points(T, est.points) if est.points is not None else None
                held = held_by(pts, grippers, f, g.grasp_radius_m) if g.depth == "centroid" else None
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
                cloud = _voxel_means(pts, VIEW_VOXEL_M) if clean else _subsample(pts, VIEW_POINTS)
                views.append(_View(f, len(det_rows) - 1, node, d.label, p_base, cloud, est.occluded,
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
    return cols, stats


# Views of an object with at most this fraction of its outline hidden are references.
OCCLUDED_MAX = 0.05
# An occluded view whose visible points lie within this (plus half a pixel's footprint) of a
# reference's points shows an object that has not moved.
VIEW_TOL_M = 0.005
# Occluded views are compared by at most this many of their points; references are kept as the means
# of their points in cubes of this size (the tolerance grows by its half diagonal).
VIEW_POINTS = 400
VIEW_VOXEL_M = 0.004


@dataclass(frozen=True)
class _View:
    frame: int
    det: int  # index in the frame's detections
    node: int
    label: str
    position: np.ndarray  # the estimate (base frame)
    cloud: np.ndarray  # visible points (base frame), subsampled
    occluded: float
    tol: float


def _subsample(points: np.ndarray | None, n: int) -> np.ndarray:
    if points is None:
        return np.zeros((0, 3))
    step = max(1, -(-len(points) // n))
    return points[::step]


def _voxel_means(points: np.ndarray | None, size: float) -> np.ndarray:
    """The mean point of each occupied cube of side ``size`` (a deterministic, even thinning)."""
    if points is None or len(points) == 0:
        return np.zeros((0, 3))
    keys = np.floor(points / size).astype(np.int64)
    lo = keys.min(axis=0)
    span = [int(s) for s in keys.max(axis=0) - lo + 1]
    cells = span[0] * span[1] * span[2]
    if not np.isfinite(points).all() or cells >= 1 << 62:  # not packable into one int64 key
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
    else:
        # One int64 key per cube whose order is the rows' lexicographic order (np.unique's, axis=0).
        packed = ((keys[:, 0] - lo[0]) * span[1] + (keys[:, 1] - lo[1])) * span[2] + (keys[:, 2] - lo[2])
        if cells <= max(4 * len(points), 1 << 16):  # linear time: a dense count over the cubes
            counts = np.bincount(packed, minlength=cells)
            occupied = np.flatnonzero(counts)
            lut = np.zeros(cells, dtype=np.intp)
            lut[occupied] = np.arange(len(occupied))
            inverse, counts = lut[packed], counts[occupied]
        else:
            _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    # bincount sums in point order, as np.add.at does: the same float64 sums, bit for bit.
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


def keep_through_occlusion(views: list[_View], cols: dict[str, list[Any]]) -> int:
    """Objects at rest seen partly hidden keep the estimate of their latest unhidden view.

    A hidden part shifts the visible centroid. When a view is occluded (more than OCCLUDED_MAX of its
    outline lies against something nearer) and its visible points all lie on the latest unoccluded
    view of the same label (the object has not moved, only lost pixels), that view's estimate stands.
    Runs forward, then backward (an object hidden from the start takes its first clear view).
    """
    from scipy.spatial import cKDTree

    changed = 0
    done: set[tuple[int, int]] = set()
    trees: dict[int, Any] = {}
    for order in (views, views[::-1]):
        ref: dict[str, _View] = {}
        for v in order:
            if v.occluded <= OCCLUDED_MAX:
                ref[v.label] = v
                continue
            r = ref.get(v.label)
            if r is None or (v.frame, v.det) in done or len(v.cloud) == 0:
                continue
            if id(r) not in trees:
                trees[id(r)] = cKDTree(r.cloud)
            d, _ = trees[id(r)].query(v.cloud)
            if float(np.percentile(d, 90)) > max(v.tol, r.tol) + 0.87 * VIEW_VOXEL_M:
                continue
            pos = [float(x) for x in r.position]
            cols["node_positions"][v.frame][v.node] = pos
            det = cols["detections"][v.frame][v.det]
            det["point_base"] = pos
            det["method"] = f"occluded: kept from frame {int(cols['frame_index'][r.frame])}"
            done.add((v.frame, v.det))
            changed += 1
    return changed


# Slack (m) on the finger opening when testing that an object lies between the fingers.
FINGER_SLACK_M = 0.01


@dataclass(frozen=True)
class GripperStates:
    """Per frame and end effector: its TCP, closing axis, finger opening and approach direction."""

    tcp: np.ndarray  # (F, E, 3)
    axis: np.ndarray  # (F, E, 3) unit vector between the two finger links
    opening: np.ndarray  # (F, E) distance between the finger links (m)
    approach: np.ndarray  # (F, E, 3) unit vector from the arm's last joint towards the TCP, ⟂ axis


def gripper_states(inp: EpisodeInputs, cfg: PipelineConfig) -> GripperStates:
    n = len(inp.frame_index)
    ees = list(cfg.robot.end_effectors)
    axis = np.full((n, len(ees), 3), np.nan)
    opening = np.full((n, len(ees)), np.nan)
    tcp = inp.robot_positions[:, list(inp.layout.end_effector_nodes)]
    for e, ee in enumerate(ees):
        g = inp.model.gripper(ee)
        if not g.joints or len(g.finger_links) != 2 or n == 0:
            continue
        d = inp.link_T[g.finger_links[1]][:, :3, 3] - inp.link_T[g.finger_links[0]][:, :3, 3]
        opening[:, e] = np.linalg.norm(d, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            axis[:, e] = d / opening[:, e, None]
    approach = np.full_like(axis, np.nan)
    for e, node in enumerate(inp.layout.end_effector_nodes):
        if node > 0 and inp.layout.types[node - 1] == "joint":
            a = tcp[:, e] - inp.robot_positions[:, node - 1]
            a -= np.einsum("fi,fi->f", a, np.nan_to_num(axis[:, e]))[:, None] * np.nan_to_num(axis[:, e])
            with np.errstate(invalid="ignore", divide="ignore"):
                approach[:, e] = a / np.linalg.norm(a, axis=1, keepdims=True)
    return GripperStates(tcp, axis, opening, approach)


def held_by(points_base: np.ndarray | None, grippers: GripperStates, f: int, radius: float) -> int | None:
    """The end effector holding an object, from its visible points (base frame) at frame ``f``, or None.

    A held object is mostly hidden by the hand, so its visible points say little about its centre;
    the closed fingers do: the object lies between them, centred on the TCP. An object is held by a
    gripper when its visible points come within ``radius`` of the TCP, lie between the fingers (90% of
    them within half the finger opening + ``FINGER_SLACK_M`` along the closing axis: a large support
    such as the table or a plate under the fingers is not) and surround the TCP along the approach
    direction (an object still below the fingertips is not held yet).
    """
    if points_base is None or radius <= 0 or len(points_base) == 0:
        return None
    best, best_d = None, np.inf
    for e in range(grippers.tcp.shape[1]):
        if not (np.isfinite(grippers.axis[f, e]).all() and np.isfinite(grippers.approach[f, e]).all()):
            continue
        rel = points_base - grippers.tcp[f, e]
        d = math.sqrt(float(np.min(np.einsum("ij,ij->i", rel, rel))))
        if d > radius or d >= best_d:  # not within reach (or another gripper is nearer): the rest is moot
            continue
        across = np.abs(rel @ grippers.axis[f, e])
        along = rel @ grippers.approach[f, e]
        between = float(np.partition(across, int(0.9 * (len(across) - 1)))[int(0.9 * (len(across) - 1))]) \
            <= grippers.opening[f, e] / 2 + FINGER_SLACK_M
        around = float(along.min()) - FINGER_SLACK_M <= 0.0 <= float(along.max()) + FINGER_SLACK_M
        if d <= radius and between and around and d < best_d:
            best, best_d = e, d
    return best


def run(episode: str, cfg: PipelineConfig, work: Workdir) -> dict[str, Any]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from annotator.perception.calibration import calibration_check
    from annotator.perception.detectors import make_detector

    inp = load_episode(episode, cfg, work)
    detector = make_detector(cfg, inp.metadata, episode, str(inp.ingest_dir / "metadata.json"))
    cols, stats = build_graphs(inp, cfg, detector)
    if stats["frames_with_depth"] and stats["frames_zero_depth"] == stats["frames_with_depth"]:
        cam = cfg.graph.camera
        raise GeometryError(
            f"{inp.ingest_dir / 'streams' / f'{cam}.depth.parquet'}: every depth image of camera '{cam}' (topic "
            f"{cfg.cameras[cam].depth}) is all zero (no return); check the depth topic and [cameras.{cam}] "
            f"depth_scale, or re-record"
        )
    meta = {"camera": cfg.graph.camera, "detector": cfg.graph.detector, "depth_mode": cfg.graph.depth,
            "base_frame": cfg.robot.base_frame, "robot_nodes": len(inp.layout.links),
            "end_effectors": list(cfg.robot.end_effectors), "classes": list(cfg.graph.classes)}
    sch = graph_schema(meta)
    table = pa.table({f.name: pa.array(cols[f.name], type=f.type) for f in sch}, schema=sch)
    calib = calibration_check(inp, cfg, detections=cols["detections"], max_frames=CALIBRATION_FRAMES)
    if inp.camera_missing:
        stats["cameras_without_pose"] = sorted(inp.camera_missing)
    stats["calibration_px_median"] = {k: v["median_px"] for k, v in calib.per_effector.items()}
    with work.stage_output(episode, "graph") as tmp:
        pq.write_table(table, tmp / GRAPH_FILE, compression="zstd")
        atomic_write_bytes(tmp / CALIBRATION_FILE, dumps_json(calib.to_dict()))
    return _jsonable(stats)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, np.integer | np.floating):
        return _jsonable(obj.item())
    return obj


def read_graph(path: Path) -> Any:
    """Read a ``graph/graph.parquet`` and check its schema name, version and columns."""
    import pyarrow.parquet as pq

    from annotator.errors import SchemaError
    from annotator.schemas import SCHEMA_NAME_KEY, SCHEMA_VERSION_KEY, check_table, schema, version

    table = pq.read_table(path)
    meta = table.schema.metadata or {}
    if meta.get(SCHEMA_NAME_KEY) != b"graph" or meta.get(SCHEMA_VERSION_KEY) != str(version("graph")).encode():
        raise SchemaError(f"{path}: not a graph table of version {version('graph')}; rerun 'annotate graph --force'")
    check_table(table, schema("graph"), str(path))
    return table
