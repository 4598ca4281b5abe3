"""Read one episode of a shard folder (docs/shards.md) into an ``EpisodeView``.

Shards hold one row per kept frame: images, depth, extrinsics, state, the graph and the CoT. The
150 Hz streams, the alignment and its report stay in the work folder (view that for them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from annotator.config import CotConfig
from annotator.errors import WorkdirError
from annotator.perception.images import decode_depth_units
from annotator.shards import columns as C
from annotator.view.model import (
    MEDIA_TYPES,
    CameraView,
    CotView,
    EpisodeView,
    GraphFrame,
    GraphView,
    list_column,
    parse_record,
    pose_matrix,
)
from annotator.workdir import read_json


def _episode_entry(shards: Path, episode: str | None) -> dict[str, Any]:
    path = shards / "meta" / "episodes.jsonl"
    if not path.is_file():
        raise WorkdirError(
            f"{shards}: not a shard folder (no meta/episodes.jsonl); give the --out of 'annotate shard'"
        )
    import json

    rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    if episode is None:
        if len(rows) != 1:
            raise WorkdirError(
                f"{path}: {len(rows)} episodes; pick one with --episode INDEX (0..{len(rows) - 1})"
            )
        return rows[0]
    for r in rows:
        if str(r.get("episode_index")) == episode or r.get("episode") == episode:
            return r
    raise WorkdirError(
        f"{path}: no episode '{episode}' (give an episode_index 0..{len(rows) - 1} or an episode id)"
    )


def load_shard_episode(shards: Path, episode: str | None) -> EpisodeView:
    """Episode ``episode`` (index or id; optional when there is one) of the shard folder ``shards``."""
    shards = Path(shards)
    entry = _episode_entry(shards, episode)
    info = read_json(shards / "meta" / "info.json")
    robot = info.get("robot", {})
    config = info.get("pipeline", {}).get("config", {})
    joints = tuple(robot.get("joints") or config.get("robot", {}).get("joints") or ())
    shard_file = shards / str(entry["shard"])
    try:
        t = pq.read_table(shard_file, filters=[(C.EPISODE_INDEX, "=", int(entry["episode_index"]))])
    except (OSError, ValueError) as err:
        raise WorkdirError(f"{shard_file}: unreadable ({err}); rebuild it with 'annotate shard'") from err
    t = t.sort_by(C.FRAME_INDEX)
    n = t.num_rows
    frame_index = np.asarray(t.column(C.FRAME_INDEX).to_numpy(), dtype=np.int64)
    stamp_ns = np.asarray(t.column(C.STAMP_NS).to_numpy(), dtype=np.int64)
    state = list_column(t.column(C.OBSERVATION_STATE).to_pylist(), len(joints))
    graph_camera = str(config.get("graph", {}).get("camera", "head"))

    cameras = []
    for name, cam in (info.get("cameras") or {}).items():
        cols = cam.get("columns", {})
        img_col = cols.get("image", C.image_column(name))
        if img_col not in t.schema.names or cam.get("K") is None:
            continue
        imgs = t.column(img_col).to_pylist()
        have = np.array([i for i, v in enumerate(imgs) if v is not None], dtype=np.int64)
        media = MEDIA_TYPES.get(str(cam.get("rgb_encoding", "jpeg")).lower(), "image/jpeg")
        ext_col = cols.get("extrinsics", C.extrinsics_column(name))
        T = None
        if ext_col in t.schema.names:
            T = np.full((n, 4, 4), np.nan)
            for i, v in enumerate(t.column(ext_col).to_pylist()):
                if v is not None:
                    T[i] = pose_matrix(v)
        depth_frames, depth, meter = None, [], 1000.0  # shard depth is uint16 millimetres
        dcol, dinfo = cols.get("depth"), cam.get("depth")
        if name == graph_camera and dcol and dinfo and dcol in t.schema.names:
            h, w = (list(dinfo.get("shape") or []) + [cam["height"], cam["width"]])[:2]
            frames = []
            for i, v in enumerate(t.column(dcol).to_pylist()):
                if v is None:
                    continue
                enc = "png" if dinfo.get("encoding") == C.DEPTH_PNG else "16UC1"
                row = {"encoding": enc, "width": int(w), "height": int(h), "step": 0, "data": v}
                arr, meter = decode_depth_units(row, 0.001, f"{shard_file} {dcol} row {i}")
                depth.append(arr)
                frames.append(i)
            depth_frames = np.asarray(frames, dtype=np.int64)
        cameras.append(
            CameraView(
                name=name,
                K=np.asarray(cam["K"], dtype=np.float64).reshape(3, 3),
                width=int(cam["width"]),
                height=int(cam["height"]),
                image_frames=have,
                images=tuple(imgs[i] for i in have),
                media_types=(media,) * len(have),
                T_base_cam=T,
                depth_frames=depth_frames,
                depth=tuple(depth),
                depth_meter=meter,
            )
        )

    def col(name: str) -> list[Any]:
        return t.column(name).to_pylist() if name in t.schema.names else [None] * n

    graphs = []
    for pos, types, labels, valid, edges, dets in zip(
        col(C.GRAPH_NODE_POSITIONS),
        col(C.GRAPH_NODE_TYPES),
        col(C.GRAPH_NODE_LABELS),
        col(C.GRAPH_NODE_VALID),
        col(C.GRAPH_EDGE_INDEX),
        col(C.DETECTIONS),
        strict=True,
    ):
        pts = np.asarray(pos or np.zeros((0, 3)), dtype=np.float64).reshape(-1, 3)
        k = pts.shape[0]
        graphs.append(
            GraphFrame(
                positions=pts,
                types=tuple(types or ("object",) * k),
                labels=tuple(labels or ("",) * k),
                valid=np.asarray(valid if valid is not None else [True] * k, dtype=bool),
                reasons=("",) * k,
                edges=np.asarray(edges or np.zeros((0, 2)), np.int32).reshape(-1, 2),
                detections=tuple(dets or ()),
            )
        )
    texts, jsons = col(C.COT_TEXT), col(C.COT_JSON)
    cot = (
        CotView(
            frames=np.arange(n, dtype=np.int64),
            texts=tuple(x or "" for x in texts),
            records=tuple(parse_record(j) for j in jsons),
        )
        if any(jsons)
        else None
    )
    urdf = Path(str(config.get("robot", {}).get("urdf", "")))
    return EpisodeView(
        episode=str(entry.get("episode", entry["episode_index"])),
        source=str(shards),
        base_frame=str(robot.get("base_frame", "base_link")),
        joint_names=joints,
        frame_index=frame_index,
        stamp_ns=stamp_ns,
        state=state,
        cameras=tuple(cameras),
        graph=GraphView(frames=np.arange(n, dtype=np.int64), graphs=tuple(graphs)),
        cot=cot,
        delta_t=int(config.get("cot", {}).get("delta_t", CotConfig.delta_t)),
        urdf=urdf if urdf.is_file() else None,
        end_effectors=tuple(robot.get("end_effectors") or ()),
        graph_camera=graph_camera,
        stages=("shards",),
    )
