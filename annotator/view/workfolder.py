"""Read one episode of a work folder (whatever stages exist) into an ``EpisodeView``.

ingest is required; align, graph and cot are used when complete. Without align, the reference
camera's images define the frames and the other cameras are placed at the nearest frame (a
preview only: the align stage is the one home of the matching rules).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import WorkdirError
from annotator.view.model import (
    MEDIA_TYPES,
    AlignSeries,
    CameraView,
    CotView,
    EpisodeView,
    GraphFrame,
    GraphView,
    JointSeries,
    TruthObjects,
    list_column,
    parse_record,
    pose_matrix,
)
from annotator.workdir import DONE, Workdir, read_json


def _read(path: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except FileNotFoundError as err:
        raise WorkdirError(f"{path}: missing; rerun the stage that writes it") from err
    except (pa.ArrowInvalid, KeyError) as err:
        raise WorkdirError(f"{path}: unreadable ({err}); rerun the stage that writes it") from err


def _done(work: Workdir, episode: str, stage: str) -> bool:
    return (work.stage_dir(episode, stage) / DONE).is_file()


def _clock_column(cfg: PipelineConfig) -> str:
    return "stamp_ns" if cfg.streams.clock == "header" else "log_time_ns"


def _col(table: pa.Table, name: str) -> list[Any]:
    return table.column(name).to_pylist() if name in table.schema.names else [None] * table.num_rows


def _payloads(path: Path, cfg: PipelineConfig, t: pa.Table, rows: np.ndarray) -> list[Any]:
    """The ``data`` of the rows ``t`` (taken at ``rows``): read from the log where the table is an index."""
    from annotator.artifacts import payload_values

    if not t.column("data").null_count:
        return t.column("data").to_pylist()
    return payload_values(path.parent.parent, cfg, path.name[: -len(".parquet")], t.column("data"), rows)


def _images(path: Path, rows: np.ndarray, cfg: PipelineConfig) -> tuple[tuple[bytes, ...], tuple[str, ...]]:
    t = _read(path, ["data", "encoding"]).take(pa.array(rows, type=pa.int64()))
    data = tuple(_payloads(path, cfg, t, rows))
    media = tuple(
        MEDIA_TYPES.get(str(e).split()[0].lower(), "image/jpeg") for e in t.column("encoding").to_pylist()
    )
    return data, media


def depth_images(path: Path, rows: np.ndarray, depth_scale: float) -> tuple[tuple[np.ndarray, ...], float]:
    """The depth images at ingest rows ``rows`` as stored, and their units per metre (rr.DepthImage's
    ``meter``), through the graph stage's decoder (``perception.images.decode_depth_units``)."""
    from annotator.perception.images import decode_depth_units

    t = _read(path, ["data", "encoding", "width", "height", "step"]).take(pa.array(rows, type=pa.int64()))
    out: list[np.ndarray] = []
    meter = 1.0 / depth_scale
    for i, row in enumerate(t.to_pylist()):
        arr, meter = decode_depth_units(row, depth_scale, f"{path} row {int(rows[i])}")
        out.append(arr)
    return tuple(out), meter


def _joint_series(path: Path, name: str, joints: tuple[str, ...], clock: str) -> JointSeries | None:
    if not path.is_file():
        return None
    t = _read(path, [clock, "name", "position"])
    stamps = np.asarray(t.column(clock).to_numpy(), dtype=np.int64)
    names = t.column("name").to_pylist()
    pos = t.column("position").to_pylist()
    out = np.full((t.num_rows, len(joints)), np.nan)
    index: dict[tuple[str, ...], list[tuple[int, int]]] = {}
    for i, (n, p) in enumerate(zip(names, pos, strict=True)):
        key = tuple(n)
        pairs = index.get(key)
        if pairs is None:
            where = {j: k for k, j in enumerate(key)}
            pairs = [(c, where[j]) for c, j in enumerate(joints) if j in where]
            index[key] = pairs
        for c, k in pairs:
            if k < len(p):
                out[i, c] = p[k]
    return JointSeries(name=name, stamp_ns=stamps, position=out)


def _nearest(stamps: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the nearest entry of sorted ``stamps`` for each ``t`` (-1 if stamps is empty)."""
    if stamps.size == 0:
        return np.full(t.shape[0], -1, dtype=np.int64)
    j = np.searchsorted(stamps, t)
    lo = np.clip(j - 1, 0, stamps.size - 1)
    hi = np.clip(j, 0, stamps.size - 1)
    return np.where(np.abs(stamps[hi] - t) < np.abs(stamps[lo] - t), hi, lo).astype(np.int64)


def _camera_k(info: dict[str, Any], cam: str) -> tuple[np.ndarray, int, int]:
    """K, width, height from ingest/camera_info.json (ingest fills it from CameraInfo or the config)."""
    from annotator.errors import GeometryError
    from annotator.perception.backprojection import intrinsics_matrix

    ci = info.get(cam)
    if not ci:
        raise GeometryError(f"camera_info.json: camera '{cam}' has no entry; rerun 'annotate ingest'")
    return intrinsics_matrix(ci, f"camera_info.json: camera '{cam}'"), int(ci["width"]), int(ci["height"])


def kinematic_camera_poses(
    cfg: PipelineConfig, tf_static: list[dict[str, Any]], state: np.ndarray | None, cameras: dict[str, str]
) -> dict[str, np.ndarray]:
    """T_base_cam (F, 4, 4) for cameras posed before the graph stage has run, through the graph stage's
    own resolution (``kinematics.resolve_mount``: /tf_static up to a URDF link, then forward
    kinematics). A camera that cannot be posed is left out: the graph stage reports why."""
    from annotator.errors import AnnotatorError
    from annotator.kinematics import RobotModel, camera_poses, resolve_mount

    try:
        model = RobotModel.from_config(cfg.robot)
    except AnnotatorError:
        return {}
    out: dict[str, np.ndarray] = {}
    for cam, frame in cameras.items():
        try:
            mount = resolve_mount(model, tf_static, frame)
            if model.is_static(mount.link):
                out[cam] = camera_poses(model, mount, np.zeros(len(cfg.robot.joints)))[0]
            elif state is not None:
                out[cam] = camera_poses(model, mount, state)
        except AnnotatorError:
            continue
    return out


def _truth_objects(ingest: Path, rows: np.ndarray | None) -> TruthObjects | None:
    """The simulator's true object poses at the frames align matched them to (labels from metadata)."""
    path = ingest / artifacts.STREAMS_DIR / "truth_object_poses.parquet"
    if rows is None or not path.is_file() or not (ingest / artifacts.METADATA_FILE).is_file():
        return None
    objects = (read_json(ingest / artifacts.METADATA_FILE).get("sim") or {}).get("objects") or []
    if not objects:
        return None
    have = np.nonzero(rows >= 0)[0]
    t = _read(path, ["position", "orientation_xyzw"]).take(pa.array(rows[have], type=pa.int64()))
    m = len(objects)
    pos = [p for p in t.column("position").to_pylist()]
    quat = [q for q in t.column("orientation_xyzw").to_pylist()]
    keep = [i for i in range(len(have)) if len(pos[i]) == m and len(quat[i]) == m]
    if not keep:
        return None
    return TruthObjects(
        frames=have[keep],
        labels=tuple(str(o.get("label", "")) for o in objects),
        sizes=np.asarray([o.get("size") or [0.05, 0.05, 0.05] for o in objects], dtype=np.float64).reshape(
            m, 3
        ),
        positions=np.asarray([pos[i] for i in keep], dtype=np.float64).reshape(-1, m, 3),
        orientations_xyzw=np.asarray([quat[i] for i in keep], dtype=np.float64).reshape(-1, m, 4),
    )


def load_work_episode(work: Workdir, episode: str, cfg: PipelineConfig) -> EpisodeView:
    """The episode's data from every complete stage of the work folder."""
    ingest = work.require(episode, "ingest")
    clock = _clock_column(cfg)
    joints = cfg.robot.joints
    info = artifacts.read_optional_json(ingest / artifacts.CAMERA_INFO_FILE, {})
    tf_static = artifacts.read_optional_json(ingest / artifacts.TF_STATIC_FILE, [])
    stages = ["ingest"]
    ref = cfg.align.reference

    state = command = frame_valid = None
    alignment: list[AlignSeries] = []
    align_report = ""
    rows: dict[str, np.ndarray] = {}  # stream -> ingest row per frame (-1 = none)
    if _done(work, episode, "align"):
        stages.append("align")
        adir = work.stage_dir(episode, "align")
        ft = _read(adir / artifacts.FRAMES_FILE)
        names = ft.schema.names
        frame_index = np.asarray(ft.column("frame_index").to_numpy(), dtype=np.int64)
        stamp_ns = np.asarray(ft.column("stamp_ns").to_numpy(), dtype=np.int64)
        n = ft.num_rows
        if "state" in names:
            state = list_column(ft.column("state").to_pylist(), len(joints))
            if "state.valid" in names:
                state[~np.asarray(_col(ft, "state.valid"), dtype=bool)] = np.nan
        if "command" in names:
            command = list_column(ft.column("command").to_pylist(), len(joints))
            if "command.valid" in names:
                cv = np.array([bool(v) for v in _col(ft, "command.valid")])
                command[~cv] = np.nan
        if "valid" in names:
            frame_valid = np.array([bool(v) for v in _col(ft, "valid")])
        for col in names:
            if not col.endswith(".dt_ns"):
                continue
            s = col[: -len(".dt_ns")]
            dt = np.array([np.nan if v is None else float(v) for v in _col(ft, col)])
            valid = (
                np.array([bool(v) for v in _col(ft, f"{s}.valid")])
                if f"{s}.valid" in names
                else np.isfinite(dt)
            )
            alignment.append(AlignSeries(stream=s, dt_ns=dt, valid=valid))
            if f"{s}.row" in names:
                rows[s] = np.array(
                    [-1 if v is None else int(v) for v in _col(ft, f"{s}.row")], dtype=np.int64
                )
        if (adir / artifacts.REPORT_FILE).is_file():
            align_report = (adir / artifacts.REPORT_FILE).read_text(encoding="utf-8")
        if n and f"{ref}.rgb" not in rows:
            rows[f"{ref}.rgb"] = np.arange(n)  # the reference defines the frames
    else:
        ref_t = _read(artifacts.stream_path(work, episode, f"{ref}.rgb"), [clock])
        stamp_ns = np.sort(np.asarray(ref_t.column(clock).to_numpy(), dtype=np.int64))  # log order -> stamps
        frame_index = np.arange(stamp_ns.shape[0], dtype=np.int64)
        for cam in cfg.cameras:
            for kind in ("rgb", "depth"):
                path = artifacts.stream_path(work, episode, f"{cam}.{kind}")
                if not path.is_file():
                    continue
                st = np.asarray(_read(path, [clock]).column(clock).to_numpy(), dtype=np.int64)
                order = np.argsort(st, kind="stable")
                near = _nearest(st[order], stamp_ns)
                rows[f"{cam}.{kind}"] = order[near] if st.size else near

    # ---------------------------------------------------------------- graph
    graph = None
    poses: dict[str, np.ndarray] = {}
    pos_of = {int(f): i for i, f in enumerate(frame_index)}
    if _done(work, episode, "graph"):
        stages.append("graph")
        gt = _read(work.stage_dir(episode, "graph") / artifacts.GRAPH_FILE)
        gframes, graphs = [], []
        cols = {
            c: _col(gt, c)
            for c in (
                "frame_index",
                "node_positions",
                "node_types",
                "node_labels",
                "node_valid",
                "node_reason",
                "edge_index",
                "detections",
                "camera_poses",
            )
        }
        for r in range(gt.num_rows):
            fi = cols["frame_index"][r]
            if fi is None or int(fi) not in pos_of:
                continue
            p = pos_of[int(fi)]
            pts = np.asarray(cols["node_positions"][r] or np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
            nn = pts.shape[0]
            edges = np.asarray(cols["edge_index"][r] or np.zeros((0, 2)), dtype=np.int32).reshape(-1, 2)
            graphs.append(
                GraphFrame(
                    positions=pts,
                    types=tuple(cols["node_types"][r] or ("object",) * nn),
                    labels=tuple(cols["node_labels"][r] or ("",) * nn),
                    valid=np.asarray(
                        cols["node_valid"][r] if cols["node_valid"][r] is not None else [True] * nn,
                        dtype=bool,
                    ),
                    reasons=tuple(x or "" for x in (cols["node_reason"][r] or ("",) * nn)),
                    edges=edges,
                    detections=tuple(cols["detections"][r] or ()),
                )
            )
            gframes.append(p)
            for cp in cols["camera_poses"][r] or ():
                cam = cp.get("camera")
                if cam in cfg.cameras and cp.get("T_base_cam") is not None:
                    poses.setdefault(cam, np.full((frame_index.shape[0], 4, 4), np.nan))[p] = pose_matrix(
                        cp["T_base_cam"]
                    )
        graph = GraphView(frames=np.asarray(gframes, dtype=np.int64), graphs=tuple(graphs))
    frames_of = {cam: c.frame for cam, c in cfg.cameras.items()}
    missing = {cam: f for cam, f in frames_of.items() if cam not in poses}
    if missing:  # before the graph stage: pose the cameras the way it will
        for cam, T in kinematic_camera_poses(cfg, tf_static, state, missing).items():
            poses[cam] = T if T.ndim == 3 else np.broadcast_to(T, (frame_index.shape[0], 4, 4)).copy()

    # ---------------------------------------------------------------- cameras
    cameras: list[CameraView] = []
    for cam, ccfg in cfg.cameras.items():
        rgb_rows = rows.get(f"{cam}.rgb")
        rgb_path = artifacts.stream_path(work, episode, f"{cam}.rgb")
        if rgb_rows is None or not rgb_path.is_file():
            continue
        K, w, h = _camera_k(info, cam)
        have = np.nonzero(rgb_rows >= 0)[0]
        images, media = _images(rgb_path, rgb_rows[have], cfg)
        depth_frames: np.ndarray | None = None
        depth: tuple[np.ndarray, ...] = ()
        meter = 1.0 / ccfg.depth_scale
        drows = rows.get(f"{cam}.depth")
        dpath = artifacts.stream_path(work, episode, f"{cam}.depth")
        if cam == cfg.graph.camera and ccfg.depth and drows is not None and dpath.is_file():
            dhave = np.nonzero(drows >= 0)[0]
            depth, meter = depth_images(dpath, drows[dhave], ccfg.depth_scale)
            depth_frames = dhave
        cameras.append(
            CameraView(
                name=cam,
                K=K,
                width=w,
                height=h,
                image_frames=have,
                images=images,
                media_types=media,
                T_base_cam=poses.get(cam),
                depth_frames=depth_frames,
                depth=depth,
                depth_meter=meter,
            )
        )

    # ---------------------------------------------------------------- 150 Hz streams
    joint_streams = [
        s
        for s in (
            _joint_series(artifacts.stream_path(work, episode, "joint_state"), "state", joints, clock),
            _joint_series(artifacts.stream_path(work, episode, "joint_command"), "command", joints, clock),
        )
        if s is not None
    ]

    truth = _truth_objects(ingest, rows.get("truth_object_poses"))

    # ---------------------------------------------------------------- cot
    cot = None
    if _done(work, episode, "cot"):
        stages.append("cot")
        ct = _read(work.stage_dir(episode, "cot") / artifacts.COT_FILE)
        cf, texts, recs = [], [], []
        for fi, text, js in zip(_col(ct, "frame_index"), _col(ct, "text"), _col(ct, "json"), strict=True):
            if fi is None or int(fi) not in pos_of:
                continue
            cf.append(pos_of[int(fi)])
            texts.append(text or "")
            recs.append(parse_record(js))
        cot = CotView(frames=np.asarray(cf, dtype=np.int64), texts=tuple(texts), records=tuple(recs))

    return EpisodeView(
        episode=episode,
        source=str(work.root),
        base_frame=cfg.robot.base_frame,
        joint_names=joints,
        frame_index=frame_index,
        stamp_ns=stamp_ns,
        state=state,
        command=command,
        frame_valid=frame_valid,
        cameras=tuple(cameras),
        joint_streams=tuple(joint_streams),
        alignment=tuple(alignment),
        graph=graph,
        cot=cot,
        truth=truth,
        align_report=align_report,
        delta_t=cfg.cot.delta_t,
        urdf=cfg.robot.urdf,
        end_effectors=cfg.robot.end_effectors,
        graph_camera=cfg.graph.camera,
        stages=tuple(stages),
    )
