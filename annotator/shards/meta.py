"""The shard folder's ``meta/`` files: info.json, episodes.jsonl, episodes_stats.jsonl, stats.json, split.json."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

import annotator
from annotator import artifacts, schemas
from annotator.config import PipelineConfig
from annotator.shards import columns as C
from annotator.shards.columns import CameraPlan
from annotator.shards.plan import EpisodeRecord
from annotator.shards.stats import merged_stats, weighted_stats
from annotator.workdir import Workdir, dumps_json, file_hash


def split_episodes(ids: list[str], val_fraction: float) -> dict[str, list[int]]:
    """Validation = the ``ceil(val_fraction·n)`` episodes with the smallest sha256(id) (none if n < 2)."""
    n = len(ids)
    n_val = 0 if n < 2 or val_fraction <= 0 else min(n - 1, max(1, int(np.ceil(val_fraction * n))))
    order = sorted(range(n), key=lambda i: hashlib.sha256(ids[i].encode()).hexdigest())
    val = sorted(order[:n_val])
    return {"train": [i for i in range(n) if i not in set(val)], "validation": val}


def _robot_name(cfg: PipelineConfig) -> str:
    if cfg.robot.name:
        return cfg.robot.name
    import xml.etree.ElementTree as ET

    try:
        return str(ET.parse(cfg.robot.urdf).getroot().get("name", ""))
    except (ET.ParseError, OSError):
        return ""


def _features(cfg: PipelineConfig, cameras: list[CameraPlan]) -> dict[str, Any]:
    J, H = len(cfg.robot.joints), cfg.action_horizon
    joints = list(cfg.robot.joints)
    feats: dict[str, Any] = {
        C.EPISODE_INDEX: {"dtype": "int64", "shape": [1], "names": None},
        C.FRAME_INDEX: {"dtype": "int64", "shape": [1], "names": None},
        C.INDEX: {"dtype": "int64", "shape": [1], "names": None},
        C.TIMESTAMP: {"dtype": "float64", "shape": [1], "names": None, "unit": "s"},
        C.TASK_INDEX: {"dtype": "int64", "shape": [1], "names": None},
        C.TASK: {"dtype": "string", "shape": [1], "names": None},
        C.STAMP_NS: {"dtype": "int64", "shape": [1], "names": None, "unit": "ns"},
        C.OBSERVATION_STATE: {"dtype": "float32", "shape": [J], "names": joints},
        C.ACTION: {"dtype": "float32", "shape": [H, J], "names": ["horizon", joints]},
        C.ACTION_IS_PAD: {"dtype": "bool", "shape": [H], "names": None},
        C.GRAPH_NODE_POSITIONS: {"dtype": "float32", "shape": [-1, 3], "names": ["node", ["x", "y", "z"]]},
        C.GRAPH_NODE_TYPES: {"dtype": "string", "shape": [-1], "names": None},
        C.GRAPH_NODE_LABELS: {"dtype": "string", "shape": [-1], "names": None},
        C.GRAPH_EDGE_INDEX: {"dtype": "int32", "shape": [-1, 2], "names": None},
        C.GRAPH_NODE_VALID: {"dtype": "bool", "shape": [-1], "names": None},
        C.DETECTIONS: {"dtype": "struct", "shape": [-1], "names": None},
        C.COT_TEXT: {"dtype": "string", "shape": [1], "names": None},
        C.COT_JSON: {"dtype": "string", "shape": [1], "names": None},
    }
    for c in cameras:
        feats[C.image_column(c.name)] = {
            "dtype": "image",
            "encoding": c.rgb_encoding,
            "shape": [c.height, c.width, 3],
            "names": ["height", "width", "channel"],
            "nullable": True,
        }
        if c.depth_encoding:
            feats[C.depth_column(c.name)] = {
                "dtype": "uint16",
                "encoding": c.depth_encoding,
                "unit": "mm",
                "shape": list(c.depth_shape or ()),
                "names": ["height", "width"],
                "nullable": True,
            }
        feats[C.extrinsics_column(c.name)] = {
            "dtype": "float64",
            "shape": [4, 4],
            "names": None,
            "nullable": True,
        }
    return feats


def camera_mounts(cfg: PipelineConfig, tf_static: list[dict[str, Any]], cameras: list[str], where: str) -> dict[str, Any]:
    """info.json ``cameras.<c>.extrinsics``: ``{parent, T_parent_cam[16], static}`` per camera.

    /tf_static is followed from the camera frame up towards the base frame by the graph stage's own walk
    (``kinematics.walk_tf_static``; a loop is an error). ``static`` is true when the chain reaches the base
    (a fixed camera); otherwise ``parent`` is the frame the camera is mounted on (a wrist camera's hand
    link) and per-frame poses are in the rows; a frame not in /tf_static has ``parent`` null.
    """
    from annotator.kinematics import walk_tf_static

    out: dict[str, Any] = {}
    for name in cameras:
        parent, T, path = walk_tf_static(tf_static, cfg.cameras[name].frame, cfg.robot.base_frame, where)
        if len(path) == 1:
            out[name] = {"parent": None, "T_parent_cam": None, "static": False}
        else:
            out[name] = {"parent": parent, "T_parent_cam": [float(v) for v in T.reshape(-1)],
                         "static": parent == cfg.robot.base_frame}
    return out


def _camera_meta(work: Workdir, cfg: PipelineConfig, ep: str, cameras: list[CameraPlan]) -> dict[str, Any]:
    ingest = work.require(ep, "ingest")
    info = artifacts.read_optional_json(ingest / artifacts.CAMERA_INFO_FILE, {})
    tf = artifacts.read_optional_json(ingest / artifacts.TF_STATIC_FILE, [])
    mounts = camera_mounts(cfg, tf, [c.name for c in cameras], str(ingest / artifacts.TF_STATIC_FILE))
    out = {}
    for c in cameras:
        cam = cfg.cameras[c.name]
        ci = info.get(c.name, {})
        K = ci.get("K")
        if K is None and cam.intrinsics:
            fx, fy, cx, cy = cam.intrinsics
            K = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        out[c.name] = {
            "frame": cam.frame,
            "width": c.width,
            "height": c.height,
            "K": K,
            "D": ci.get("D", []),
            "distortion_model": ci.get("distortion_model", ""),
            "rgb_encoding": c.rgb_encoding,
            "depth": (
                {
                    "encoding": c.depth_encoding,
                    "shape": list(c.depth_shape or ()),
                    "dtype": "uint16",
                    "unit": "mm",
                    # Depth with intrinsics / a frame of its own ([cameras.<name>] depth_info, depth_frame).
                    **({"K": info.get(f"{c.name}.{artifacts.DEPTH_INFO_SUFFIX}", {}).get("K") or K,
                        "frame": cam.depth_frame or cam.frame} if cam.depth_info or cam.depth_frame else {}),
                }
                if c.depth_encoding
                else None
            ),
            "extrinsics": mounts[c.name],
            "columns": {
                "image": C.image_column(c.name),
                "extrinsics": C.extrinsics_column(c.name),
                **({"depth": C.depth_column(c.name)} if c.depth_encoding else {}),
            },
        }
    return out


def _jsonl(rows: list[dict[str, Any]]) -> bytes:
    return "".join(json.dumps(r, sort_keys=True, allow_nan=False) + "\n" for r in rows).encode()


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)



def write_meta(
    tmp: Path,
    work: Workdir,
    cfg: PipelineConfig,
    cameras: list[CameraPlan],
    records: list[EpisodeRecord],
    tasks: list[str],
    shard_files: list[str],
    pipeline_hash: str,
) -> None:
    per_ep = []
    ep_rows = []
    for r in records:
        assert r.state_values is not None and r.action_values is not None
        s = {C.OBSERVATION_STATE: weighted_stats(r.state_values), C.ACTION: weighted_stats(r.action_values)}
        per_ep.append(s)
        ep_rows.append({"episode_index": r.index, "stats": s})
    stats = {
        key: merged_stats(
            [p[key] for p in per_ep],
            [
                (r.state_values if key == C.OBSERVATION_STATE else r.action_values)  # type: ignore[misc]
                for r in records
            ],
        )
        for key in (C.OBSERVATION_STATE, C.ACTION)
    }
    split = split_episodes([r.episode for r in records], cfg.shard.val_fraction)
    episodes = [
        {
            "episode_index": r.index,
            "episode": r.episode,
            "source_log": r.source_log,
            "task": r.task,
            "task_index": tasks.index(r.task),
            "task_name": r.task_name,
            "variant": r.variant,
            "length": r.length,
            "row_start": r.row_start,
            "row_end": r.row_start + r.length,
            "shard": r.shard,
            "frames_total": r.frames_total,
            "frames_dropped": r.frames_dropped,
            "split": "validation" if r.index in split["validation"] else "train",
        }
        for r in records
    ]
    # fps from the median reference-frame period of the first episode
    frames = pq.read_table(
        work.stage_dir(records[0].episode, "align") / artifacts.FRAMES_FILE, columns=["stamp_ns"]
    )
    st = frames.column("stamp_ns").to_numpy()
    fps = round(1e9 / float(np.median(np.diff(st))), 3) if len(st) > 1 else 0.0
    urdf = cfg.robot.urdf
    info = {
        "schema": {"name": C.SCHEMA_NAME, "version": schemas.version(C.SCHEMA_NAME)},
        "annotator_version": annotator.__version__,
        "fps": fps,
        "action_horizon": cfg.action_horizon,
        "row_group_rows": cfg.shard.row_group_rows,
        "features": _features(cfg, cameras),
        "cameras": _camera_meta(work, cfg, records[0].episode, cameras),
        "robot": {
            "name": _robot_name(cfg),
            "urdf": urdf.name,
            "urdf_sha256_16": file_hash(urdf) if urdf.is_file() else "",
            "base_frame": cfg.robot.base_frame,
            "joints": list(cfg.robot.joints),
            "end_effectors": list(cfg.robot.end_effectors),
        },
        "pipeline": {"name": cfg.name, "hash": pipeline_hash, "config": cfg.to_dict()},
        "tasks": tasks,
        "files": shard_files,
        "stats": {
            "file": "meta/stats.json",
            "quantiles": "exact over all rows (weighted inverted CDF)",
            "moments": "per episode, merged",
        },
        "totals": {
            "episodes": len(records),
            "frames": sum(r.length for r in records),
            "shards": len(shard_files),
            "tasks": len(tasks),
            "train_episodes": len(split["train"]),
            "validation_episodes": len(split["validation"]),
        },
    }
    meta = tmp / "meta"
    _write(meta / "episodes.jsonl", _jsonl(episodes))
    _write(meta / "episodes_stats.jsonl", _jsonl(ep_rows))
    _write(meta / "stats.json", dumps_json(stats))
    _write(
        meta / "split.json",
        dumps_json(
            {
                "train": split["train"],
                "validation": split["validation"],
                "train_episodes": [records[i].episode for i in split["train"]],
                "validation_episodes": [records[i].episode for i in split["validation"]],
                "rule": f"validation = the ceil({cfg.shard.val_fraction}*n) episodes with the smallest sha256(episode id)",
            }
        ),
    )
    _write(meta / "info.json", dumps_json(info))  # written last
