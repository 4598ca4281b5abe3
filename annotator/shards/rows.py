"""One episode's shard rows: frames joined with the graph and the CoT, action chunks, camera payloads."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.errors import SchemaError, WorkdirError
from annotator.shards import columns as C
from annotator.shards.columns import CameraPlan
from annotator.shards.payloads import RowFetcher, depth_payloads, image_payloads, paired_rows
from annotator.shards.plan import EpisodeRecord, stream_path
from annotator.shards.stats import WeightedValues
from annotator.workdir import Workdir


def instruction(cfg: PipelineConfig, metadata: dict[str, Any]) -> str:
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


def episode_tables(
    work: Workdir,
    cfg: PipelineConfig,
    cameras: list[CameraPlan],
    rec: EpisodeRecord,
    task_index: int,
    schema: pa.Schema,
) -> Iterator[pa.Table]:
    """The episode's rows as tables of at most ``row_group_rows`` rows (bounded memory)."""
    ep = rec.episode
    frames_path = work.require(ep, "align") / artifacts.FRAMES_FILE
    graph_path = work.require(ep, "graph") / artifacts.GRAPH_FILE
    cot_path = work.require(ep, "cot") / artifacts.COT_FILE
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

    # The streams whose tables index the log: their paired payloads are read from it in one pass, in log
    # order (the log checked against its ingest fingerprint first, before any row is written).
    in_log = artifacts.log_payload_streams(work.stage_dir(ep, "ingest"))
    in_log_rows = {
        s: paired_rows(frames, f"{s}.row", positions)
        for c in cameras
        for s in (c.rgb_stream, c.depth_stream)
        if s and s in in_log
    }
    payloads = artifacts.open_log_payloads(work.stage_dir(ep, "ingest"), cfg, in_log_rows) if in_log_rows else None
    fetchers: dict[str, RowFetcher] = {}

    def cols_of(stream: str) -> list[str]:  # a payload read from the log is not read from the table
        return ["encoding", "width", "height", "step"] + ([] if stream in in_log_rows else ["data"])

    for c in cameras:
        fetchers[c.rgb_stream] = RowFetcher(stream_path(work, ep, c.rgb_stream), cols_of(c.rgb_stream))
        if c.depth_stream:
            dpath = stream_path(work, ep, c.depth_stream)
            if dpath.is_file():
                fetchers[c.depth_stream] = RowFetcher(dpath, cols_of(c.depth_stream))

    step = max(1, cfg.shard.row_group_rows)
    for lo in range(0, len(positions), step):
        sl = positions[lo : lo + step]
        n = len(sl)
        cols: dict[str, pa.Array | pa.ChunkedArray] = {}
        cols[C.EPISODE_INDEX] = pa.array(np.full(n, rec.index, dtype=np.int64))
        cols[C.FRAME_INDEX] = pa.array(frame_index[sl])
        cols[C.INDEX] = pa.array(np.arange(rec.row_start + lo, rec.row_start + lo + n, dtype=np.int64))
        cols[C.TIMESTAMP] = pa.array((stamp[sl] - t0).astype(np.float64) / 1e9)
        cols[C.TASK_INDEX] = pa.array(np.full(n, task_index, dtype=np.int64))
        cols[C.TASK] = pa.array([rec.task] * n, type=pa.string())
        cols[C.STAMP_NS] = pa.array(stamp[sl])
        J = state.shape[1]
        st = state[sl].astype(np.float32)
        cols[C.OBSERVATION_STATE] = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n + 1) * J, J, dtype=np.int32)), pa.array(st.reshape(-1))
        )
        act = actions[lo : lo + n].astype(np.float32)
        inner = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n * H + 1) * J, J, dtype=np.int32)), pa.array(act.reshape(-1))
        )
        cols[C.ACTION] = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n + 1) * H, H, dtype=np.int32)), inner
        )
        cols[C.ACTION_IS_PAD] = pa.ListArray.from_arrays(
            pa.array(np.arange(0, (n + 1) * H, H, dtype=np.int32)), pa.array(is_pad[lo : lo + n].reshape(-1))
        )
        g = graph_rows.slice(lo, n)
        for src, dst in C.FROM_GRAPH:
            col = _col(g, src, graph_path)
            try:
                cols[dst] = col.cast(schema.field(dst).type)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
                raise SchemaError(
                    f"{graph_path}: column '{src}' ({col.type}) cannot become shard column '{dst}' "
                    f"({schema.field(dst).type}): {err}"
                ) from err
        cols[C.GRAPH_NODE_POSITIONS] = _zero_unknown_positions(cols[C.GRAPH_NODE_POSITIONS])
        c_sl = cot_rows.slice(lo, n)
        cols[C.COT_TEXT] = c_sl.column("text")
        cols[C.COT_JSON] = c_sl.column("json")
        poses = g.column("camera_poses").to_pylist() if "camera_poses" in g.schema.names else [None] * n
        for c in cameras:
            cols[C.image_column(c.name)] = image_payloads(
                fetchers[c.rgb_stream], frames, f"{c.rgb_stream}.row", sl, c, payloads
            )
            if c.depth_encoding:
                f = fetchers.get(c.depth_stream)
                cols[C.depth_column(c.name)] = (
                    depth_payloads(f, frames, f"{c.depth_stream}.row", sl, c, payloads)
                    if f else pa.nulls(n, pa.binary())
                )
            ext = []
            for p in poses:
                m = next((q["T_base_cam"] for q in (p or []) if q["camera"] == c.name), None)
                ext.append([float(v) for v in m] if m is not None else None)
            cols[C.extrinsics_column(c.name)] = pa.array(ext, type=pa.list_(pa.float64(), 16))
        yield pa.table([cols[f.name] for f in schema], schema=schema)
    if payloads is not None:
        payloads.close()


def _zero_unknown_positions(col: Any) -> Any:
    """graph.node_positions with the unknown (NaN) coordinates of invalid nodes as 0: ``graph.node_valid``
    says which nodes are known, and a trainer's tensors stay finite (NaN · 0 is NaN)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    inner = arr.flatten()  # fixed_size_list<float32, 3>, the slice's own values
    flat = inner.flatten().to_numpy(zero_copy_only=False)
    if np.isfinite(flat).all():
        return col
    fixed = pa.FixedSizeListArray.from_arrays(pa.array(np.nan_to_num(flat, nan=0.0, posinf=0.0, neginf=0.0),
                                                       type=inner.type.value_type), inner.type.list_size)
    offsets = arr.offsets.to_numpy() - arr.offsets[0].as_py()
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), fixed, type=arr.type)
