"""The ``shard`` stage: join every episode's frames, graph and CoT into Parquet shards plus ``meta/``.

```
S/data/shard-00000.parquet   one row per reference frame (schema ``shard``, zstd, row groups of
                             [shard] row_group_rows); episodes are never split across files
S/meta/info.json             schema version, fps, features, cameras, robot, pipeline, totals
S/meta/episodes.jsonl        one line per episode: index, source log, task, variant, length, rows, shard
S/meta/episodes_stats.jsonl  per-episode statistics of state and action
S/meta/stats.json            the merged statistics (mean, std, min, max, q01, q99, count)
S/meta/split.json            train / validation episodes (deterministic, by a hash of the episode id)
```
The whole folder is written under a hidden temporary sibling and renamed into place when complete,
so a crash (even SIGKILL) never leaves a folder that looks complete. docs/shards.md is the reference.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import annotator
from annotator import schemas
from annotator.config import PipelineConfig
from annotator.errors import SchemaError, WorkdirError
from annotator.workdir import Workdir, atomic_dir, dumps_json, file_hash, read_json

SCHEMA_NAME = "shard"
ANNOTATOR_VERSION_KEY = b"graphcot.annotator_version"
PIPELINE_HASH_KEY = b"graphcot.pipeline_hash"
# Depth column encodings (field metadata ``encoding`` and info.json cameras.<c>.depth.encoding).
DEPTH_RAW = "raw-u16le"  # the uint16 mm array's bytes, row-major; the Parquet column is zstd-compressed
DEPTH_PNG = "png"  # the source's 16-bit PNG bytes, as logged
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
RAW_DEPTH_ENCODINGS = ("16uc1", "mono16", "32fc1")
PASSTHROUGH_RGB = ("jpeg", "jpg", "png")
QUANTILES = {"q01": 0.01, "q99": 0.99}


def image_column(camera: str) -> str:
    return f"observation.images.{camera}"


def depth_column(camera: str) -> str:
    return f"observation.depth.{camera}"


def extrinsics_column(camera: str) -> str:
    return f"observation.extrinsics.{camera}"


# ------------------------------------------------------------------------------------------ geometry


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (np.asarray(q, dtype=np.float64) / np.linalg.norm(q)).tolist()
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def static_mount(tf_static: list[dict[str, Any]], frame: str, base_frame: str) -> dict[str, Any]:
    """Compose /tf_static from ``frame`` up towards ``base_frame``: {parent, T_parent_cam[16], static}.

    ``static`` is true when the chain reaches the base (a fixed camera); otherwise ``parent`` is the
    moving link the camera is mounted on (a wrist camera) and per-frame poses are in the rows.
    """
    by_child = {t["child"]: t for t in tf_static}
    T = np.eye(4)
    cur = frame
    seen = set()
    while cur != base_frame and cur in by_child and cur not in seen:
        seen.add(cur)
        t = by_child[cur]
        step = np.eye(4)
        step[:3, :3] = quat_xyzw_to_matrix(np.asarray(t["rotation_xyzw"]))
        step[:3, 3] = t["translation"]
        T = step @ T
        cur = t["parent"]
    if cur == frame:
        return {"parent": None, "T_parent_cam": None, "static": False}
    return {"parent": cur, "T_parent_cam": [float(v) for v in T.reshape(-1)], "static": cur == base_frame}


# ------------------------------------------------------------------------------------------ statistics


@dataclass
class WeightedValues:
    """Per-joint values with integer weights (how many rows/chunk entries each value stands for)."""

    values: np.ndarray  # [n, J] float64
    weights: np.ndarray  # [n] int64


def weighted_stats(wv: WeightedValues) -> dict[str, Any]:
    """mean, std (population), min, max, q01, q99 (exact, inverted CDF) and count, per joint."""
    w = wv.weights.astype(np.float64)
    keep = wv.weights > 0
    v, w = wv.values[keep], w[keep]
    count = int(wv.weights.sum())
    if count == 0:
        raise SchemaError("statistics: no values (every row is padding)")
    mean = (v * w[:, None]).sum(axis=0) / w.sum()
    var = (((v - mean) ** 2) * w[:, None]).sum(axis=0) / w.sum()
    out: dict[str, Any] = {
        "count": count,
        "mean": mean.tolist(),
        "std": np.sqrt(var).tolist(),
        "min": v.min(axis=0).tolist(),
        "max": v.max(axis=0).tolist(),
    }
    for key, q in QUANTILES.items():
        out[key] = [
            float(np.quantile(v[:, j], q, method="inverted_cdf", weights=w)) for j in range(v.shape[1])
        ]
    return out


def merge_moments(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Merge per-episode count/mean/std/min/max (Chan et al.'s parallel variance)."""
    n = 0.0
    mean = np.zeros(len(parts[0]["mean"]))
    m2 = np.zeros_like(mean)
    for p in parts:
        nb, mb = float(p["count"]), np.asarray(p["mean"])
        m2b = np.asarray(p["std"]) ** 2 * nb
        delta = mb - mean
        tot = n + nb
        mean = mean + delta * nb / tot
        m2 = m2 + m2b + delta**2 * n * nb / tot
        n = tot
    return {
        "count": int(n),
        "mean": mean.tolist(),
        "std": np.sqrt(m2 / n).tolist(),
        "min": np.min([p["min"] for p in parts], axis=0).tolist(),
        "max": np.max([p["max"] for p in parts], axis=0).tolist(),
    }


def merged_stats(per_episode: list[dict[str, Any]], values: list[WeightedValues]) -> dict[str, Any]:
    """Moments merged from the episodes; quantiles exact over all rows (weighted inverted CDF)."""
    merged = merge_moments(per_episode)
    allv = WeightedValues(
        np.concatenate([v.values for v in values]), np.concatenate([v.weights for v in values])
    )
    exact = weighted_stats(allv)
    for key in QUANTILES:
        merged[key] = exact[key]
    return merged


# ------------------------------------------------------------------------------------------ ingest rows


class RowFetcher:
    """Reads rows of an ingest stream table one row group at a time (never the whole file)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        self.file = pq.ParquetFile(path)
        self.columns = columns
        sizes = [self.file.metadata.row_group(i).num_rows for i in range(self.file.num_row_groups)]
        self.starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.num_rows = int(self.starts[-1])
        self._cache: dict[int, pa.Table] = {}

    def take(self, rows: np.ndarray) -> pa.Table:
        """Rows ``rows`` (int64, -1 = null row) as a table of ``columns``."""
        valid = rows >= 0
        if np.any(rows[valid] >= self.num_rows):
            bad = int(rows[valid].max())
            raise WorkdirError(
                f"{self.path}: row {bad} is referenced by align/frames.parquet but the table has "
                f"{self.num_rows} rows; rerun 'annotate align --force'"
            )
        groups = sorted(set(np.searchsorted(self.starts, rows[valid], side="right").tolist()))
        groups = [g - 1 for g in groups]
        for g in list(self._cache):
            if g not in groups:
                del self._cache[g]
        for g in groups:
            if g not in self._cache:
                self._cache[g] = self.file.read_row_group(g, columns=self.columns)
        if not groups:
            empty = self.file.schema_arrow.empty_table().select(self.columns)
            return pa.table({c: pa.nulls(len(rows), empty.schema.field(c).type) for c in self.columns})
        table = pa.concat_tables([self._cache[g] for g in groups])
        offsets = np.zeros(len(rows), dtype=np.int64)
        base = 0
        for g in groups:
            sel = valid & (rows >= self.starts[g]) & (rows < self.starts[g + 1])
            offsets[sel] = rows[sel] - self.starts[g] + base
            base += int(self.starts[g + 1] - self.starts[g])
        if valid.all() and len(rows) and np.array_equal(offsets, np.arange(offsets[0], offsets[0] + len(rows))):
            return table.slice(int(offsets[0]), len(rows))  # consecutive rows: no copy
        idx = pa.array(offsets, mask=~valid)
        return table.take(idx)


# ------------------------------------------------------------------------------------------ depth


def depth_to_mm(
    data: bytes, encoding: str, width: int, height: int, step: int, depth_scale: float
) -> np.ndarray:
    """A raw depth payload (16UC1/mono16 in units of ``depth_scale`` m, or 32FC1 metres) as uint16 mm."""
    enc = encoding.lower()
    if enc == "32fc1":
        row = step // 4 if step else width
        m = np.frombuffer(data, dtype="<f4", count=height * row).reshape(height, row)[:, :width]
        mm = np.where(np.isfinite(m), np.rint(m * 1000.0), 0.0)
        return np.clip(mm, 0, 65535).astype(np.uint16)
    row = step // 2 if step else width
    raw = np.frombuffer(data, dtype="<u2", count=height * row).reshape(height, row)[:, :width]
    if abs(depth_scale - 0.001) < 1e-12:
        return np.ascontiguousarray(raw)
    return np.clip(np.rint(raw.astype(np.float64) * depth_scale * 1000.0), 0, 65535).astype(np.uint16)


def strip_png_header(data: bytes) -> bytes:
    """The PNG inside a payload (ROS compressedDepth prefixes a 12-byte header)."""
    at = data.find(PNG_MAGIC, 0, 64)
    return data[at:] if at > 0 else data


# ------------------------------------------------------------------------------------------ plan


@dataclass(frozen=True)
class CameraPlan:
    name: str
    rgb_stream: str
    depth_stream: str  # "" when no depth
    rgb_encoding: str
    width: int
    height: int
    depth_encoding: str  # DEPTH_RAW | DEPTH_PNG | ""
    depth_shape: tuple[int, int] | None
    depth_scale: float


@dataclass
class EpisodeRecord:
    episode: str
    index: int
    source_log: str
    task: str
    task_name: str
    variant: Any
    length: int = 0
    row_start: int = 0
    shard: str = ""
    frames_total: int = 0
    frames_dropped: dict[str, int] = field(default_factory=dict)
    state_values: WeightedValues | None = None
    action_values: WeightedValues | None = None


def _stream_path(work: Workdir, episode: str, stream: str) -> Path:
    return work.stage_dir(episode, "ingest") / "streams" / f"{stream}.parquet"


def _first_row(path: Path, columns: list[str]) -> dict[str, Any] | None:
    pf = pq.ParquetFile(path)
    if pf.metadata.num_rows == 0:
        return None
    rg = pf.read_row_group(0, columns=columns).slice(0, 1).to_pylist()
    return rg[0] if rg else None


def plan_cameras(work: Workdir, cfg: PipelineConfig, episodes: list[str]) -> list[CameraPlan]:
    """Each camera's encodings and sizes, checked to be the same in every episode."""
    plans = []
    for name, cam in cfg.cameras.items():
        seen: dict[str, tuple[Any, ...]] = {}
        for ep in episodes:
            rgb = _stream_path(work, ep, f"{name}.rgb")
            if not rgb.is_file():
                raise WorkdirError(
                    f"{rgb}: missing; camera '{name}' ({cam.rgb}) was not ingested for episode '{ep}'"
                )
            first = _first_row(rgb, ["encoding", "width", "height"])
            rgb_key = (first["encoding"].lower(), first["width"], first["height"]) if first else None
            depth_key: tuple[Any, ...] | None = None
            dpath = _stream_path(work, ep, f"{name}.depth")
            if cam.depth and dpath.is_file():
                d = _first_row(dpath, ["encoding", "width", "height", "data"])
                if d is not None:
                    enc = d["encoding"].lower()
                    if enc in RAW_DEPTH_ENCODINGS:
                        depth_key = (DEPTH_RAW, d["height"], d["width"])
                    elif enc == "png" or PNG_MAGIC in d["data"][:64]:
                        depth_key = (DEPTH_PNG, d["height"], d["width"])
                    else:
                        raise SchemaError(
                            f"{dpath}: depth encoding '{d['encoding']}' of camera '{name}' is not "
                            "supported (16UC1, mono16, 32FC1 or PNG)"
                        )
            for key, val in (("rgb", rgb_key), ("depth", depth_key)):
                if val is None:
                    continue
                if key in seen and seen[key] != val:
                    raise SchemaError(
                        f"{_stream_path(work, ep, name + '.' + key)}: camera '{name}' {key} is {val} "
                        f"but an earlier episode had {seen[key]}; shard episodes of one setup together"
                    )
                seen.setdefault(key, val)
        if "rgb" not in seen:
            raise WorkdirError(f"camera '{name}' has no images in any episode; check [cameras.{name}] rgb")
        enc, w, h = seen["rgb"]
        rgb_encoding = enc if enc in PASSTHROUGH_RGB else "jpeg"
        dk = seen.get("depth")
        plans.append(
            CameraPlan(
                name=name,
                rgb_stream=f"{name}.rgb",
                depth_stream=f"{name}.depth" if dk else "",
                rgb_encoding="jpeg" if rgb_encoding == "jpg" else rgb_encoding,
                width=int(w),
                height=int(h),
                depth_encoding=dk[0] if dk else "",
                depth_shape=(int(dk[1]), int(dk[2])) if dk else None,
                depth_scale=cfg.cameras[name].depth_scale,
            )
        )
    return plans


def shard_schema(cfg: PipelineConfig, cameras: list[CameraPlan], pipeline_hash: str) -> pa.Schema:
    extra = []
    for c in cameras:
        extra.append(
            pa.field(
                image_column(c.name),
                pa.binary(),
                nullable=True,
                metadata={"encoding": c.rgb_encoding, "shape": json.dumps([c.height, c.width, 3])},
            )
        )
        if c.depth_encoding:
            extra.append(
                pa.field(
                    depth_column(c.name),
                    pa.binary(),
                    nullable=True,
                    metadata={
                        "encoding": c.depth_encoding,
                        "dtype": "uint16",
                        "unit": "mm",
                        "shape": json.dumps(list(c.depth_shape or ())),
                    },
                )
            )
        extra.append(
            pa.field(
                extrinsics_column(c.name),
                pa.list_(pa.float64(), 16),
                nullable=True,
                metadata={"meaning": "T_base_cam, row-major 4x4"},
            )
        )
    base = schemas.schema(SCHEMA_NAME, extra)
    meta = dict(base.metadata or {})
    meta[ANNOTATOR_VERSION_KEY] = annotator.__version__.encode()
    meta[PIPELINE_HASH_KEY] = pipeline_hash.encode()
    return base.with_metadata(meta)


def _leaf_paths(schema: pa.Schema) -> list[str]:
    buf = io.BytesIO()
    pq.write_table(schema.empty_table(), buf)
    md = pq.read_metadata(io.BytesIO(buf.getvalue()))
    return [md.schema.column(i).path for i in range(md.num_columns)]


def _writer_options(schema: pa.Schema, cfg: PipelineConfig) -> dict[str, Any]:
    """zstd everywhere except the JPEG/PNG columns (they do not compress further)."""
    encoded = {f.name for f in schema if f.name.startswith("observation.images.")}
    encoded |= {
        f.name
        for f in schema
        if f.name.startswith("observation.depth.")
        and (f.metadata or {}).get(b"encoding") == DEPTH_PNG.encode()
    }
    compression = {p: ("none" if p in encoded else "zstd") for p in _leaf_paths(schema)}
    return {
        "compression": compression,
        "compression_level": {p: cfg.shard.zstd_level for p, c in compression.items() if c == "zstd"},
        "use_dictionary": ["task"],
        "write_statistics": ["episode_index", "frame_index", "index", "stamp_ns", "timestamp"],
    }


# ------------------------------------------------------------------------------------------ one episode


def _instruction(cfg: PipelineConfig, metadata: dict[str, Any]) -> str:
    sim = metadata.get("sim") or {}
    return cfg.cot.instruction or str(sim.get("instruction", ""))


def _col(table: pa.Table, name: str, where: Path) -> pa.ChunkedArray:
    if name not in table.schema.names:
        raise SchemaError(f"{where}: column '{name}' is missing; rerun the stage that writes it with --force")
    return table.column(name)


def _matrix(col: pa.ChunkedArray, width: int) -> np.ndarray:
    """A list<float64> column as [rows, width] float64 (null rows or wrong lengths become NaN rows)."""
    arr = col.combine_chunks()
    lengths = pc.fill_null(pc.list_value_length(arr), -1).to_numpy()
    if arr.null_count == 0 and np.all(lengths == width):
        return np.asarray(pc.list_flatten(arr).to_numpy(zero_copy_only=False), np.float64).reshape(
            len(arr), width
        )
    return np.asarray(
        [v if v is not None and len(v) == width else [np.nan] * width for v in arr.to_pylist()],
        dtype=np.float64,
    ).reshape(len(arr), width)


def _forward_fill(values: np.ndarray, valid: np.ndarray, initial: np.ndarray) -> np.ndarray:
    idx = np.where(valid, np.arange(len(valid)), -1)
    idx = np.maximum.accumulate(idx)
    out = values[np.clip(idx, 0, None)].copy()
    out[idx < 0] = initial
    return out


def action_chunks(
    commands: np.ndarray, valid: np.ndarray, positions: np.ndarray, horizon: int, initial: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Chunks a_{t+1..t+H} for frame positions ``positions``: values [R, H, J] and is_pad [R, H].

    A step past the episode end or with an invalid command is padding and repeats the last valid command.
    """
    n = len(commands)
    filled = _forward_fill(commands, valid, initial)
    pos = positions[:, None] + np.arange(1, horizon + 1)[None, :]
    clipped = np.clip(pos, 0, n - 1)
    is_pad = (pos >= n) | ~valid[clipped]
    return filled[clipped], is_pad


def _episode_tables(
    work: Workdir,
    cfg: PipelineConfig,
    cameras: list[CameraPlan],
    rec: EpisodeRecord,
    task_index: int,
    schema: pa.Schema,
) -> Iterator[pa.Table]:
    """The episode's rows as tables of at most ``row_group_rows`` rows (bounded memory)."""
    ep = rec.episode
    frames_path = work.require(ep, "align") / "frames.parquet"
    graph_path = work.require(ep, "graph") / "graph.parquet"
    cot_path = work.require(ep, "cot") / "cot.parquet"
    fschema = pq.read_schema(frames_path)
    wanted = ["frame_index", "stamp_ns", "state", "state.valid", "command", "command.valid"]
    for c in cameras:
        for stream in (c.rgb_stream, c.depth_stream):
            if stream:
                wanted += [f"{stream}.row", f"{stream}.valid"]
    frames = pq.read_table(frames_path, columns=[c for c in wanted if c in fschema.names])
    graph = pq.read_table(graph_path)
    cot = pq.read_table(cot_path, columns=["frame_index", "text", "json"])

    frame_index = _col(frames, "frame_index", frames_path).to_numpy().astype(np.int64)
    stamp = _col(frames, "stamp_ns", frames_path).to_numpy().astype(np.int64)
    state_col = _col(frames, "state", frames_path)
    widths = set(pc.list_value_length(state_col.combine_chunks()).drop_null().to_pylist())
    if widths - {len(cfg.robot.joints)}:
        raise SchemaError(
            f"{frames_path}: column 'state' has {sorted(widths)[-1]} joints, [robot] joints lists "
            f"{len(cfg.robot.joints)}; rerun 'annotate align --work {work.root} --force'"
        )
    state = _matrix(state_col, len(cfg.robot.joints))
    state_valid = _col(frames, "state.valid", frames_path).to_numpy(zero_copy_only=False).astype(bool)
    n_frames = len(frame_index)
    rec.frames_total = n_frames
    if n_frames == 0:
        raise WorkdirError(f"{frames_path}: no frames in episode '{ep}'; check the align report")
    if cfg.streams.joint_command and "command" in frames.schema.names:
        cmd = _matrix(frames.column("command"), state.shape[1])
        cmd_valid = _col(frames, "command.valid", frames_path).to_numpy(zero_copy_only=False).astype(bool)
    else:  # no command stream: the action is the next measured state
        cmd, cmd_valid = state, state_valid
    cmd_valid = cmd_valid & np.isfinite(cmd).all(axis=1)
    state_valid = state_valid & np.isfinite(state).all(axis=1)

    gpos = {int(f): i for i, f in enumerate(_col(graph, "frame_index", graph_path).to_pylist())}
    cpos = {int(f): i for i, f in enumerate(_col(cot, "frame_index", cot_path).to_pylist())}
    in_graph = np.array([int(f) in gpos for f in frame_index])
    in_cot = np.array([int(f) in cpos for f in frame_index])
    keep = state_valid & in_graph & in_cot
    rec.frames_dropped = {
        "state_invalid": int((~state_valid).sum()),
        "no_graph": int((~in_graph).sum()),
        "no_cot": int((~in_cot).sum()),
    }
    positions = np.flatnonzero(keep)
    if len(positions) == 0:
        raise WorkdirError(f"{frames_path}: episode '{ep}' has no frame with a valid state, graph and CoT")
    if np.any(np.diff(stamp[positions]) <= 0):
        raise WorkdirError(
            f"{frames_path}: reference stamps of episode '{ep}' are not strictly increasing; "
            "rerun 'annotate align --force'"
        )
    H = cfg.action_horizon
    initial = state[positions[0]]
    actions, is_pad = action_chunks(cmd, cmd_valid, positions, H, initial)
    rec.length = len(positions)

    # Statistics inputs: state per row; action per (frame, joint) weighted by non-pad chunk entries.
    rec.state_values = WeightedValues(
        state[positions].astype(np.float32).astype(np.float64), np.ones(len(positions), dtype=np.int64)
    )
    chunk_pos = (positions[:, None] + np.arange(1, H + 1)[None, :])[~is_pad]
    weights = np.bincount(chunk_pos, minlength=n_frames).astype(np.int64)
    filled = _forward_fill(cmd, cmd_valid, initial)
    rec.action_values = WeightedValues(filled.astype(np.float32).astype(np.float64), weights)

    g_take = pa.array([gpos[int(f)] for f in frame_index[positions]], type=pa.int64())
    c_take = pa.array([cpos[int(f)] for f in frame_index[positions]], type=pa.int64())
    graph_rows = graph.take(g_take)
    cot_rows = cot.take(c_take)
    t0 = int(stamp[0])

    fetchers: dict[str, RowFetcher] = {}
    for c in cameras:
        fetch_cols = ["encoding", "width", "height", "step", "data"]
        fetchers[c.rgb_stream] = RowFetcher(_stream_path(work, ep, c.rgb_stream), fetch_cols)
        if c.depth_stream:
            dpath = _stream_path(work, ep, c.depth_stream)
            if dpath.is_file():
                fetchers[c.depth_stream] = RowFetcher(dpath, fetch_cols)

    step = max(1, cfg.shard.row_group_rows)
    for lo in range(0, len(positions), step):
        sl = positions[lo : lo + step]
        n = len(sl)
        cols: dict[str, pa.Array | pa.ChunkedArray] = {}
        cols["episode_index"] = pa.array(np.full(n, rec.index, dtype=np.int64))
        cols["frame_index"] = pa.array(frame_index[sl])
        cols["index"] = pa.array(np.arange(rec.row_start + lo, rec.row_start + lo + n, dtype=np.int64))
        cols["timestamp"] = pa.array((stamp[sl] - t0).astype(np.float64) / 1e9)
        cols["task_index"] = pa.array(np.full(n, task_index, dtype=np.int64))
        cols["task"] = pa.array([rec.task] * n, type=pa.string())
        cols["stamp_ns"] = pa.array(stamp[sl])
        J = state.shape[1]
        st = state[sl].astype(np.float32)
        cols["observation.state"] = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n + 1) * J, J, dtype=np.int32)), pa.array(st.reshape(-1))
        )
        act = actions[lo : lo + n].astype(np.float32)
        inner = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n * H + 1) * J, J, dtype=np.int32)), pa.array(act.reshape(-1))
        )
        cols["action"] = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n + 1) * H, H, dtype=np.int32)), inner
        )
        cols["action_is_pad"] = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n + 1) * H, H, dtype=np.int32)), pa.array(is_pad[lo : lo + n].reshape(-1))
        )
        g = graph_rows.slice(lo, n)
        for src, dst in (
            ("node_positions", "graph.node_positions"),
            ("node_types", "graph.node_types"),
            ("node_labels", "graph.node_labels"),
            ("edge_index", "graph.edge_index"),
            ("node_valid", "graph.node_valid"),
            ("detections", "detections"),
        ):
            col = _col(g, src, graph_path)
            try:
                cols[dst] = col.cast(schema.field(dst).type)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
                raise SchemaError(
                    f"{graph_path}: column '{src}' ({col.type}) cannot become shard column '{dst}' "
                    f"({schema.field(dst).type}): {err}"
                ) from err
        c_sl = cot_rows.slice(lo, n)
        cols["cot.text"] = c_sl.column("text")
        cols["cot.json"] = c_sl.column("json")
        poses = g.column("camera_poses").to_pylist() if "camera_poses" in g.schema.names else [None] * n
        for c in cameras:
            cols[image_column(c.name)] = _images(fetchers[c.rgb_stream], frames, f"{c.rgb_stream}.row", sl, c)
            if c.depth_encoding:
                f = fetchers.get(c.depth_stream)
                cols[depth_column(c.name)] = (
                    _depth(f, frames, f"{c.depth_stream}.row", sl, c) if f else pa.nulls(n, pa.binary())
                )
            ext = []
            for p in poses:
                m = next((q["T_base_cam"] for q in (p or []) if q["camera"] == c.name), None)
                ext.append([float(v) for v in m] if m is not None else None)
            cols[extrinsics_column(c.name)] = pa.array(ext, type=pa.list_(pa.float64(), 16))
        yield pa.table([cols[f.name] for f in schema], schema=schema)


def _rows(frames: pa.Table, column: str, sl: np.ndarray) -> np.ndarray:
    """Ingest rows of the frames ``sl`` for ``<stream>.row``; -1 where align paired nothing (or flagged
    the pairing invalid): such an image is null in the shard, never a far frame."""
    if column not in frames.schema.names:
        return np.full(len(sl), -1, dtype=np.int64)
    arr = frames.column(column).take(pa.array(sl))
    rows = np.array(pc.fill_null(arr, -1).to_numpy(), dtype=np.int64)
    valid_col = column[: -len(".row")] + ".valid"
    if valid_col in frames.schema.names:
        valid = pc.fill_null(frames.column(valid_col).take(pa.array(sl)), False).to_numpy(
            zero_copy_only=False
        )
        rows[~np.asarray(valid, dtype=bool)] = -1
    return rows


def _images(fetcher: RowFetcher, frames: pa.Table, column: str, sl: np.ndarray, cam: CameraPlan) -> pa.Array:
    rows = _rows(frames, column, sl)
    t = fetcher.take(rows)
    encs = set(v.lower() for v in t.column("encoding").drop_null().to_pylist())
    if encs <= set(PASSTHROUGH_RGB):
        return t.column("data").combine_chunks()
    import cv2

    out: list[bytes | None] = []
    for r in t.to_pylist():
        if r["encoding"] is None:
            out.append(None)
        elif r["encoding"].lower() in PASSTHROUGH_RGB:
            out.append(r["data"])
        else:
            out.append(_encode_raw_rgb(cv2, r, fetcher.path))
    return pa.array(out, type=pa.binary())


def _encode_raw_rgb(cv2: Any, r: dict[str, Any], where: Path) -> bytes:
    enc = r["encoding"].lower()
    h, w, step = r["height"], r["width"], r["step"]
    ch = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}.get(enc)
    if ch is None:
        raise SchemaError(
            f"{where}: image encoding '{r['encoding']}' is not supported (jpeg, png, rgb8, bgr8, mono8)"
        )
    flat = np.frombuffer(r["data"], dtype=np.uint8, count=h * (step or w * ch)).reshape(h, step or w * ch)
    img = flat[:, : w * ch].reshape(h, w, ch)
    if enc in ("rgb8", "rgba8"):
        img = img[..., 2::-1] if ch >= 3 else img
    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(img[..., :3] if ch >= 3 else img), [cv2.IMWRITE_JPEG_QUALITY, 95]
    )
    if not ok:
        raise SchemaError(f"{where}: could not JPEG-encode a {enc} image")
    return bytes(buf)


def _depth_is_mm_already(t: pa.Table, cam: CameraPlan) -> bool:
    """True when every depth payload of ``t`` is already what ``depth_to_mm`` would make of it: 16-bit
    millimetres (``depth_scale`` 0.001), rows without padding, of the episode's shape; then the bytes are
    passed through as they are (no Python-level copy per frame)."""
    if cam.depth_encoding != DEPTH_RAW or abs(cam.depth_scale - 0.001) >= 1e-12 or t.num_rows == 0:
        return False
    if t.column("data").null_count == t.num_rows:
        return False
    # Null rows (frames without depth) are null in every column: their checks are null and pass.
    w = t.column("width").cast(pa.int64())
    h = t.column("height").cast(pa.int64())
    step = t.column("step").cast(pa.int64())
    checks = [
        pc.not_equal(pc.utf8_lower(t.column("encoding")), "32fc1"),
        pc.or_(pc.equal(step, 0), pc.equal(step, pc.multiply(w, 2))),
        pc.equal(pc.binary_length(t.column("data")).cast(pa.int64()), pc.multiply(pc.multiply(w, h), 2)),
    ]
    if cam.depth_shape:
        checks += [pc.equal(h, cam.depth_shape[0]), pc.equal(w, cam.depth_shape[1])]
    return all(bool(pc.all(c.fill_null(True)).as_py()) for c in checks)


def _depth(fetcher: RowFetcher, frames: pa.Table, column: str, sl: np.ndarray, cam: CameraPlan) -> pa.Array:
    rows = _rows(frames, column, sl)
    t = fetcher.take(rows)
    if _depth_is_mm_already(t, cam):
        return t.column("data").combine_chunks()
    out: list[bytes | None] = []
    for r in t.to_pylist():
        if r["data"] is None:
            out.append(None)
        elif cam.depth_encoding == DEPTH_PNG:
            out.append(strip_png_header(r["data"]))
        else:
            mm = depth_to_mm(r["data"], r["encoding"], r["width"], r["height"], r["step"], cam.depth_scale)
            if cam.depth_shape and mm.shape != cam.depth_shape:
                raise SchemaError(
                    f"{fetcher.path}: a depth frame of camera '{cam.name}' is {mm.shape}, the episode's "
                    f"first is {cam.depth_shape}"
                )
            out.append(mm.tobytes())
    return pa.array(out, type=pa.binary())


# ------------------------------------------------------------------------------------------ meta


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
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "timestamp": {"dtype": "float64", "shape": [1], "names": None, "unit": "s"},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "task": {"dtype": "string", "shape": [1], "names": None},
        "stamp_ns": {"dtype": "int64", "shape": [1], "names": None, "unit": "ns"},
        "observation.state": {"dtype": "float32", "shape": [J], "names": joints},
        "action": {"dtype": "float32", "shape": [H, J], "names": ["horizon", joints]},
        "action_is_pad": {"dtype": "bool", "shape": [H], "names": None},
        "graph.node_positions": {"dtype": "float32", "shape": [-1, 3], "names": ["node", ["x", "y", "z"]]},
        "graph.node_types": {"dtype": "string", "shape": [-1], "names": None},
        "graph.node_labels": {"dtype": "string", "shape": [-1], "names": None},
        "graph.edge_index": {"dtype": "int32", "shape": [-1, 2], "names": None},
        "graph.node_valid": {"dtype": "bool", "shape": [-1], "names": None},
        "detections": {"dtype": "struct", "shape": [-1], "names": None},
        "cot.text": {"dtype": "string", "shape": [1], "names": None},
        "cot.json": {"dtype": "string", "shape": [1], "names": None},
    }
    for c in cameras:
        feats[image_column(c.name)] = {
            "dtype": "image",
            "encoding": c.rgb_encoding,
            "shape": [c.height, c.width, 3],
            "names": ["height", "width", "channel"],
            "nullable": True,
        }
        if c.depth_encoding:
            feats[depth_column(c.name)] = {
                "dtype": "uint16",
                "encoding": c.depth_encoding,
                "unit": "mm",
                "shape": list(c.depth_shape or ()),
                "names": ["height", "width"],
                "nullable": True,
            }
        feats[extrinsics_column(c.name)] = {
            "dtype": "float64",
            "shape": [4, 4],
            "names": None,
            "nullable": True,
        }
    return feats


def _camera_meta(work: Workdir, cfg: PipelineConfig, ep: str, cameras: list[CameraPlan]) -> dict[str, Any]:
    ingest = work.require(ep, "ingest")
    info = read_json(ingest / "camera_info.json") if (ingest / "camera_info.json").is_file() else {}
    tf = read_json(ingest / "tf_static.json") if (ingest / "tf_static.json").is_file() else []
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
                }
                if c.depth_encoding
                else None
            ),
            "extrinsics": static_mount(tf, cam.frame, cfg.robot.base_frame),
            "columns": {
                "image": image_column(c.name),
                "extrinsics": extrinsics_column(c.name),
                **({"depth": depth_column(c.name)} if c.depth_encoding else {}),
            },
        }
    return out


def _jsonl(rows: list[dict[str, Any]]) -> bytes:
    return "".join(json.dumps(r, sort_keys=True, allow_nan=False) + "\n" for r in rows).encode()


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


# ------------------------------------------------------------------------------------------ entry point


class ShardBuilder:
    """Writes a shard folder one episode at a time, in the order the episodes are added.

    ``annotate run`` adds each episode as soon as it and every episode before it are complete, so the
    shards are written while later episodes are still being processed; ``build_shards`` adds a list.
    The result depends only on the episodes added and their order: episode_index counts the added
    episodes, task_index is the task's place in ``info.tasks`` (tasks in order of first appearance),
    and a new shard file starts after the episode that brings the current one past the target size.
    Use as a context manager: ``finish()`` renames the folder into place; leaving the block without it
    (an error, ``abort()``) removes everything written.
    """

    def __init__(self, work: Workdir, cfg: PipelineConfig, out: Path) -> None:
        self.work, self.cfg, self.out = work, cfg, Path(out)
        if self.out.exists() and (
            not self.out.is_dir() or (any(self.out.iterdir()) and not (self.out / "meta" / "info.json").is_file())
        ):
            raise WorkdirError(f"{self.out}: exists and is not a shard folder; choose another --out or remove it")
        self.pipeline_hash = cfg.hash()
        self.cameras: list[CameraPlan] | None = None
        self.schema: pa.Schema | None = None
        self.records: list[EpisodeRecord] = []
        self.tasks: list[str] = []
        self.shard_files: list[str] = []
        self.rows = 0
        self._wopts: dict[str, Any] = {}
        self._writer: pq.ParquetWriter | None = None
        self._current = ""
        self._cm: Any = None
        self.tmp = Path()
        self.finished = False

    def __enter__(self) -> ShardBuilder:
        self._cm = atomic_dir(self.out)
        self.tmp = self._cm.__enter__()
        (self.tmp / "data").mkdir()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self.finished:
            return
        self._close_writer()
        if exc_type is None:  # left without finish(): nothing is kept
            self._cm.__exit__(WorkdirError, WorkdirError(f"{self.out}: shard build abandoned"), None)
        else:
            self._cm.__exit__(exc_type, exc, tb)

    def abort(self) -> None:
        """Remove everything written so far; the old shard folder (if any) stays as it was."""
        if not self.finished and self._cm is not None:
            self.__exit__(None, None, None)
            self.finished = True

    def _close_writer(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def add(self, episode: str) -> None:
        """Append one complete episode (ingest, align, graph and cot done) to the shards."""
        work, cfg = self.work, self.cfg
        for stage in ("ingest", "align", "graph", "cot"):
            work.require(episode, stage)
        if self.cameras is None:
            self.cameras = plan_cameras(work, cfg, [episode])
            self.schema = shard_schema(cfg, self.cameras, self.pipeline_hash)
            self._wopts = _writer_options(self.schema, cfg)
        else:  # the same encodings and sizes as the first episode, or a clear error
            plan_cameras(work, cfg, [self.records[0].episode, episode])
        assert self.schema is not None
        md = read_json(work.stage_dir(episode, "ingest") / "metadata.json")
        sim = md.get("sim") or {}
        rec = EpisodeRecord(
            episode=episode,
            index=len(self.records),
            source_log=str(md.get("source_log", "")),
            task=_instruction(cfg, md),
            task_name=str(sim.get("task", cfg.name)),
            variant=sim.get("variant"),
        )
        if rec.task not in self.tasks:
            self.tasks.append(rec.task)
        if self._writer is None:
            self._current = f"data/shard-{len(self.shard_files):05d}.parquet"
            self.shard_files.append(self._current)
            self._writer = pq.ParquetWriter(self.tmp / self._current, self.schema, **self._wopts)
        rec.row_start, rec.shard = self.rows, self._current
        for t in _episode_tables(work, cfg, self.cameras, rec, self.tasks.index(rec.task), self.schema):
            self._writer.write_table(t, row_group_size=max(1, cfg.shard.row_group_rows))
        self.rows += rec.length
        self.records.append(rec)
        if (self.tmp / self._current).stat().st_size >= cfg.shard.target_shard_mb * 1024 * 1024:
            self._close_writer()

    def finish(self) -> dict[str, Any]:
        """Write meta/ and rename the folder into place; the summary of what was written."""
        if not self.records:
            raise WorkdirError(f"{self.work.root}: no episodes to shard")
        assert self.cameras is not None
        self._close_writer()
        _write_meta(self.tmp, self.work, self.cfg, self.cameras, self.records, self.tasks, self.shard_files,
                    self.pipeline_hash)
        self._cm.__exit__(None, None, None)
        self.finished = True
        size = sum((self.out / f).stat().st_size for f in self.shard_files)
        return {
            "episodes": len(self.records),
            "frames": self.rows,
            "shards": len(self.shard_files),
            "mb": round(size / 1e6, 3),
            "out": str(self.out),
        }


def build_shards(work: Workdir, cfg: PipelineConfig, episodes: list[str], out: Path) -> dict[str, Any]:
    """Write the shard folder ``out`` from the completed episodes, in sorted order (module docstring)."""
    episodes = sorted(episodes)
    if not episodes:
        raise WorkdirError(f"{work.root}: no episodes to shard")
    with ShardBuilder(work, cfg, out) as builder:  # each add checks its episode; an error keeps nothing
        for ep in episodes:
            builder.add(ep)
        return builder.finish()


def _write_meta(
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
        s = {"observation.state": weighted_stats(r.state_values), "action": weighted_stats(r.action_values)}
        per_ep.append(s)
        ep_rows.append({"episode_index": r.index, "stats": s})
    stats = {
        key: merged_stats(
            [p[key] for p in per_ep],
            [
                (r.state_values if key == "observation.state" else r.action_values)  # type: ignore[misc]
                for r in records
            ],
        )
        for key in ("observation.state", "action")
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
        work.stage_dir(records[0].episode, "align") / "frames.parquet", columns=["stamp_ns"]
    )
    st = frames.column("stamp_ns").to_numpy()
    fps = round(1e9 / float(np.median(np.diff(st))), 3) if len(st) > 1 else 0.0
    urdf = cfg.robot.urdf
    info = {
        "schema": {"name": SCHEMA_NAME, "version": schemas.version(SCHEMA_NAME)},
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
