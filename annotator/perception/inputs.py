"""The graph stage's inputs of one episode: the frame table, forward kinematics, camera poses and images.

``load_graph_inputs`` reads ``align/frames.parquet`` and the ingest stage's camera_info.json,
tf_static.json and metadata.json, evaluates forward kinematics of every frame's joint vector in one
batched call (joint and end-effector nodes, camera poses: the ``/tf_static`` mount composed with FK)
and returns a ``GraphInputs``; ``frame_images`` gives a frame's depth, colour and segmentation,
each decoded when first read. Used by the graph stage and the calibration check.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import GeometryError, WorkdirError
from annotator.perception.registration import DepthRegistration, register_depth
from annotator.workdir import Workdir


class RowReader:
    """Random access to rows of an ingest image table, one cached row group at a time."""

    COLUMNS = ["stamp_ns", "encoding", "width", "height", "step", "data"]

    def __init__(self, path: Path, log_payload: Callable[[int], Any] | None = None) -> None:
        import pyarrow.parquet as pq

        # where the table is an index of the log (ingest.payload_policy): row -> its payload from the log
        self._log_payload = log_payload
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
            self._cols.update({c: _one_array(table.column(c)) for c in missing})
        k = i - int(self.starts[g])
        out = {c: _binary_view(self._cols[c], k) if c == "data" else self._cols[c][k].as_py() for c in wanted}
        if "data" in out and not self._cols["data"][k].is_valid:
            if self._log_payload is None:
                raise WorkdirError(f"{self.path}: row {i} has no payload; rerun 'annotate ingest --force'")
            out["data"] = memoryview(self._log_payload(i))
        return out


def _one_array(col: Any) -> Any:
    """A chunked column as one Arrow array: its chunk when there is one (``combine_chunks`` copies it)."""
    return col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()


def _binary_view(arr: Any, k: int) -> memoryview:
    """Value ``k`` of a binary Arrow array as a read-only view of its buffer (no copy of the payload)."""
    import pyarrow as pa

    offsets = np.frombuffer(arr.buffers()[1], dtype=np.int64 if pa.types.is_large_binary(arr.type) else np.int32)
    lo, hi = int(offsets[arr.offset + k]), int(offsets[arr.offset + k + 1])
    buf = arr.buffers()[2]
    return memoryview(buf)[lo:hi] if buf is not None else memoryview(b"")


@dataclass
class GraphInputs:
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
    # Cameras whose depth has intrinsics or a frame of its own ([cameras.<name>] depth_info, depth_frame).
    registration: dict[str, DepthRegistration] = field(default_factory=dict)

    def rows(self, camera: str, kind: str) -> np.ndarray:
        """Ingest row per frame of stream ``<camera>.<kind>`` (-1 where unmatched or not configured)."""
        name = f"{camera}.{kind}.row"
        if name not in self.frames.schema.names:
            return np.full(len(self.frame_index), -1, dtype=np.int64)
        col = self.frames.column(name)
        return np.asarray(col.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)

    def reader(self, camera: str, kind: str, cfg: PipelineConfig | None = None) -> RowReader:
        """Rows of stream ``<camera>.<kind>``; with ``cfg``, the payloads its table does not keep are read
        from the log (in frame order: one pass over it), opened when the first one is asked for."""
        stream = f"{camera}.{kind}"
        opened: list[Any] = []

        def from_log(i: int) -> Any:
            if not opened:
                assert cfg is not None
                opened.append(artifacts.open_log_payloads(self.ingest_dir, cfg, {stream: self.rows(camera, kind)}))
            return opened[0].get(stream, i)

        path = self.ingest_dir / artifacts.STREAMS_DIR / f"{stream}.parquet"
        return RowReader(path, from_log if cfg is not None else None)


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


def load_graph_inputs(episode: str, cfg: PipelineConfig, work: Workdir) -> GraphInputs:
    from annotator.kinematics import RobotModel, resolve_mount

    align_dir = work.require(episode, "align")
    ingest_dir = work.require(episode, "ingest")
    frames = artifacts.read_frames(align_dir / artifacts.FRAMES_FILE)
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
    info_path = ingest_dir / artifacts.CAMERA_INFO_FILE
    tf_path = ingest_dir / artifacts.TF_STATIC_FILE
    tf_static = artifacts.read_optional_json(tf_path, [])
    mounts: dict[str, Any] = {}
    missing: dict[str, str] = {}
    for cam, c in cfg.cameras.items():
        try:
            mounts[cam] = resolve_mount(model, tf_static, c.frame, str(tf_path))
        except GeometryError as err:
            if cam == cfg.graph.camera:
                raise
            missing[cam] = str(err)
    depth_mounts: dict[str, Any] = {}
    for cam, c in cfg.cameras.items():
        if c.depth_frame and cam in mounts:
            try:
                depth_mounts[cam] = resolve_mount(model, tf_static, c.depth_frame, f"{tf_path} ([cameras.{cam}] depth_frame)")
            except GeometryError as err:
                if cam == cfg.graph.camera:
                    raise
                missing[cam] = str(err)
    fingers = [link for ee in cfg.robot.end_effectors for link in model.gripper(ee).finger_links]
    # Every link the stage needs, for every frame, in one batched FK call.
    links = list(dict.fromkeys([*layout.links, *(m.link for m in (*mounts.values(), *depth_mounts.values())),
                                *fingers]))
    T_links = model.link_poses(q_safe, links) if n else np.zeros((0, len(links), 4, 4))
    link_T = {link: T_links[:, i] for i, link in enumerate(links)}
    robot = np.stack([link_T[link][:, :3, 3] for link in layout.links], axis=1) if n else \
        np.zeros((0, len(layout.links), 3))
    robot[~state_valid] = np.nan

    infos = artifacts.read_optional_json(info_path, {})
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
    registration = _registrations(cfg, infos, info_path, mounts, depth_mounts, link_T, n)
    metadata = artifacts.read_optional_json(ingest_dir / artifacts.METADATA_FILE, {})
    return GraphInputs(episode, frames, frame_index, stamp_ns, q, state_valid, model, layout, robot, K, sizes,
                         camera_T, missing, metadata, ingest_dir, link_T, registration)


def _registrations(cfg: PipelineConfig, infos: dict[str, Any], info_path: Path, mounts: dict[str, Any],
                   depth_mounts: dict[str, Any], link_T: dict[str, np.ndarray], n: int) -> dict[str, DepthRegistration]:
    """Per camera with depth_info or depth_frame: the depth K and T_color_depth of every frame."""
    from annotator.geometry import invert_transform
    from annotator.perception.backprojection import intrinsics_matrix

    out: dict[str, DepthRegistration] = {}
    for cam, c in cfg.cameras.items():
        if not (c.depth_info or c.depth_frame) or cam not in mounts:
            continue
        info = infos.get(f"{cam}.{artifacts.DEPTH_INFO_SUFFIX}")
        if c.depth_info:
            if not info:
                raise WorkdirError(f"{info_path}: no depth CameraInfo of camera '{cam}' ([cameras.{cam}] depth_info); "
                                   f"rerun 'annotate ingest --force' with this pipeline")
            K_d = intrinsics_matrix(info, f"{info_path}: camera '{cam}' depth ({c.depth_info})")
            size = (int(info.get("width", 0)), int(info.get("height", 0)))
        else:  # another frame, the colour intrinsics
            K_d, size = None, (0, 0)
        T = np.tile(np.eye(4), (n, 1, 1))
        if cam in depth_mounts:
            mc, md = mounts[cam], depth_mounts[cam]
            T_base_c = link_T[mc.link] @ mc.T_link_frame
            T_base_d = link_T[md.link] @ md.T_link_frame
            T = np.stack([invert_transform(a) @ b for a, b in zip(T_base_c, T_base_d, strict=True)]) if n else \
                np.zeros((0, 4, 4))
        out[cam] = DepthRegistration(K_d if K_d is not None else np.full((3, 3), np.nan), size, T)
    return out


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




def frame_images(inp: GraphInputs, cfg: PipelineConfig, camera: str) -> Callable[[int], FrameImages]:
    """A function frame position -> the camera's depth, colour and segmentation, each decoded when read."""
    from annotator.perception.images import RAW_DEPTH_ENCODINGS, decode_depth, decode_ids, decode_rgb

    cam = cfg.cameras[camera]
    readers: dict[str, RowReader] = {}
    rows = {k: inp.rows(camera, k) for k in ("rgb", "depth", "segmentation")}

    def reader(kind: str) -> RowReader:
        if kind not in readers:
            readers[kind] = inp.reader(camera, kind, cfg)
        return readers[kind]

    reg = inp.registration.get(camera)

    def get(f: int) -> FrameImages:
        depth_fn = None
        stamp = int(inp.stamp_ns[f])
        w, h = inp.sizes.get(camera, (0, 0))
        if rows["depth"][f] >= 0 and reg is not None:  # depth of its own: registered to colour when read
            i = int(rows["depth"][f])

            def depth_fn(i: int = i) -> np.ndarray:
                raw = decode_depth(reader("depth").row(i), cam.depth_scale, f"{reader('depth').path} row {i}")
                if reg.depth_size[0] and raw.shape != (reg.depth_size[1], reg.depth_size[0]):
                    raise GeometryError(
                        f"{reader('depth').path} row {i}: the depth image of camera '{camera}' is {raw.shape[1]}x"
                        f"{raw.shape[0]} but its CameraInfo ([cameras.{camera}] depth_info {cam.depth_info}) says "
                        f"{reg.depth_size[0]}x{reg.depth_size[1]}; point depth_info at the depth stream's CameraInfo")
                K_d = reg.K_depth if np.isfinite(reg.K_depth).all() else inp.K[camera]
                return register_depth(raw, K_d, inp.K[camera], reg.T_color_depth[f], (w, h))

            stamp = int(reader("depth").row(i, ["stamp_ns"])["stamp_ns"])
            if not (w and h):
                raise GeometryError(f"camera '{camera}': the colour image's size is unknown (CameraInfo width/height "
                                    f"0); depth cannot be registered to it: set [cameras.{camera}] info")
        elif rows["depth"][f] >= 0:
            i = int(rows["depth"][f])

            def depth_fn(i: int = i) -> np.ndarray:
                return decode_depth(reader("depth").row(i), cam.depth_scale, f"{reader('depth').path} row {i}")

            head = reader("depth").row(i, ["stamp_ns", "encoding", "width", "height"])
            stamp = int(head["stamp_ns"])
            if str(head["encoding"]).lower() in RAW_DEPTH_ENCODINGS:
                h, w = int(head["height"]), int(head["width"])
            else:  # compressed: the shape is the decoded image's
                depth = depth_fn()
                h, w = depth.shape

                def depth_fn(depth: np.ndarray = depth) -> np.ndarray:  # type: ignore[misc]
                    return depth
            cw, ch = inp.sizes.get(camera, (0, 0))
            if cw and ch and (w, h) != (cw, ch):
                raise GeometryError(
                    f"{reader('depth').path} row {i}: the depth image of camera '{camera}' is {w}x{h} but its colour "
                    f"image {cw}x{ch}: depth is not registered to colour; set [cameras.{camera}] depth_info to the "
                    f"depth stream's CameraInfo topic (and depth_frame to its frame)")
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
