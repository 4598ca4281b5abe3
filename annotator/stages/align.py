"""The align stage: one row per reference-camera frame, every other stream matched to it.

Reads the ingest stage's per-stream tables of one episode and writes ``align/frames.parquet`` (schema
``align_frames``, see ``frame_schema``) and ``align/report.json`` (per-stream counts, rates, offsets,
unmatched and dropped frames, clock warnings). The rules themselves live in ``annotator.alignment``.

Decisions (documented in pipelines/README.md, [align]):
- Clock: ``[streams] clock`` picks ``stamp_ns`` (header) or ``log_time_ns`` (log) for every stream.
- Reference stamps must strictly increase in log order (else StampError naming file, topic, row).
  Other streams out of order are sorted (stable) and counted in the report; two rows with the same
  stamp in any stream are a StampError.
- Cameras (rgb, depth, segmentation, truth) and the truth object poses: nearest within the tolerance,
  each partner used at most once. ``valid`` needs every rgb and depth stream, the state and (when a
  command topic is configured) the command.
- A required stream that does not overlap the reference in time at all is an AlignmentError.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from annotator import alignment as al
from annotator.artifacts import FRAMES_FILE, META_ALIGN, REPORT_FILE, STREAMS_DIR, write_table
from annotator.config import PipelineConfig
from annotator.errors import AlignmentError, StampError, WorkdirError
from annotator.workdir import Workdir, dumps_json

if TYPE_CHECKING:
    import pyarrow as pa

CAMERA_KINDS = ("rgb", "depth", "segmentation", "truth")
# Header and log time further apart than this on a stream is a clock warning.
CLOCK_DISAGREE_NS = 1_000_000_000


# With [align] state_max_gap_ms = 0, the largest joint-sample gap used is this many median periods of
# the stream (a dropped message or two of jitter is bridged, a stalled stream is not).
STATE_GAP_PERIODS = 3


def state_max_gap_ns(cfg: PipelineConfig, stamps: npt.NDArray[np.int64]) -> tuple[int, str]:
    """The largest gap (ns) between joint samples that may be used, and where it comes from: the
    explicit ``[align] state_max_gap_ms``, else STATE_GAP_PERIODS median periods of ``stamps``."""
    if cfg.align.state_max_gap_ms > 0:
        return int(round(cfg.align.state_max_gap_ms * 1e6)), "[align] state_max_gap_ms"  # the user's
    period = al.median_period_ns(stamps) if stamps.size >= 2 else 0
    return STATE_GAP_PERIODS * int(period), (f"{STATE_GAP_PERIODS} x the stream's median period "
                                             f"{_ms(period)} ms")


# ----------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class StreamSpec:
    """A stream the frame table matches to the reference."""

    name: str  # ingest stream name, e.g. "left_wrist.rgb"
    topic: str
    required: bool


@dataclass(frozen=True)
class Stamps:
    """One stream's stamps on the chosen clock, sorted, with the ingest row of each."""

    spec: StreamSpec
    path: Path
    sorted_ns: npt.NDArray[np.int64]
    rows: npt.NDArray[np.int64]  # ingest row of each sorted stamp
    out_of_order: int
    header_log_offset_ns: int  # median(log_time - header stamp)


def stream_specs(cfg: PipelineConfig) -> list[StreamSpec]:
    """Streams matched like cameras, in output order: per camera rgb, depth, segmentation, truth."""
    specs: list[StreamSpec] = []
    for cam_name, cam in cfg.cameras.items():
        for kind in CAMERA_KINDS:
            topic = getattr(cam, kind)
            if topic:
                # In plane mode the graph camera's depth (if configured at all) is not needed for a valid frame.
                plane = kind == "depth" and cam_name == cfg.graph.camera and cfg.graph.depth == "plane"
                specs.append(StreamSpec(f"{cam_name}.{kind}", topic, kind in ("rgb", "depth") and not plane))
    if cfg.streams.truth_object_poses:
        specs.append(StreamSpec("truth_object_poses", cfg.streams.truth_object_poses, False))
    return specs


def _stream_path(src: Path, name: str, topic: str) -> Path:
    path = src / STREAMS_DIR / f"{name}.parquet"
    if not path.is_file():
        raise WorkdirError(
            f"{path}: missing (stream '{name}', topic {topic}); rerun 'annotate ingest' with this pipeline"
        )
    return path


def _clock_column(cfg: PipelineConfig) -> str:
    return "stamp_ns" if cfg.streams.clock == "header" else "log_time_ns"


def _stamps_from_arrays(path: Path, spec: StreamSpec, header: npt.NDArray[np.int64], log: npt.NDArray[np.int64],
                        clock_col: str, rows: npt.NDArray[np.int64], is_reference: bool = False) -> Stamps:
    """Sort one stream's stamps on the chosen clock; refuse duplicates (and a disordered reference)."""
    t = header if clock_col == "stamp_ns" else log
    where = f"{path}: topic {spec.topic}"
    if is_reference:
        bad = al.first_non_increasing(t)
        if bad is not None:
            what = "repeats" if t[bad] == t[bad - 1] else "goes back from"
            raise StampError(
                f"{where}: the reference camera's {clock_col} at row {int(rows[bad])} ({int(t[bad])}) {what} "
                f"row {int(rows[bad - 1])} ({int(t[bad - 1])}); reference stamps must strictly increase: "
                f"choose the other [streams] clock or another [align] reference"
            )
    order, out_of_order = al.sort_order(t)
    s = t[order]
    dup = al.first_duplicate(s)
    if dup is not None:
        raise StampError(
            f"{where}: rows {int(rows[order[dup - 1]])} and {int(rows[order[dup]])} have the same {clock_col} "
            f"{int(s[dup])}; a stream must not repeat a stamp: fix the recording or choose the other "
            f"[streams] clock"
        )
    offset = int(np.median(log - header)) if t.size else 0
    return Stamps(spec, path, s, rows[order].astype(np.int64), out_of_order, offset)


def load_stamps(path: Path, spec: StreamSpec, clock_col: str, is_reference: bool = False) -> Stamps:
    """Read one stream's stamps (only the two stamp columns are read, never the payload)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=["stamp_ns", "log_time_ns"])
    header = table["stamp_ns"].to_numpy().astype(np.int64)
    log = table["log_time_ns"].to_numpy().astype(np.int64)
    rows = np.arange(table.num_rows, dtype=np.int64)
    return _stamps_from_arrays(path, spec, header, log, clock_col, rows, is_reference)


@dataclass(frozen=True)
class Joints:
    """A JointState stream reordered into the pipeline's joint order, sorted by stamp."""

    stamps: Stamps  # only the complete messages
    values: npt.NDArray[np.float64]  # (M, J), row i at stamps.sorted_ns[i]
    incomplete: int  # messages left out because they lacked a configured joint (or held NaN)


def load_joints(path: Path, spec: StreamSpec, clock_col: str, joints: tuple[str, ...]) -> Joints:
    """Read a JointState table and map each message's positions by name into ``joints`` order.

    Names are mapped per message, so their order (and extra names, e.g. mimic joints) may vary.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=["stamp_ns", "log_time_ns", "name", "position"])
    where = f"{path}: topic {spec.topic}"
    n = table.num_rows
    names = table["name"].combine_chunks()
    pos = table["position"].combine_chunks()
    values = np.full((n, len(joints)), np.nan)
    if n:
        n_len = pc.list_value_length(names).to_numpy(zero_copy_only=False)
        p_len = pc.list_value_length(pos).to_numpy(zero_copy_only=False)
        if np.any(n_len != p_len):
            row = int(np.flatnonzero(n_len != p_len)[0])
            raise AlignmentError(
                f"{where}: message at row {row} has {int(n_len[row])} names but {int(p_len[row])} positions; "
                f"every JointState name needs a position"
            )
        flat = pc.dictionary_encode(pc.list_flatten(names))
        if isinstance(flat, pa.ChunkedArray):
            flat = flat.combine_chunks()
        if len(flat):
            assert isinstance(flat, pa.DictionaryArray)
            parent = pc.list_parent_indices(names).to_numpy().astype(np.int64)
            flat_pos = pc.list_flatten(pos).to_numpy(zero_copy_only=False).astype(np.float64)
            lookup = {name: i for i, name in enumerate(joints)}
            col_of = np.array([lookup.get(s, -1) for s in flat.dictionary.to_pylist()], dtype=np.int64)
            col = col_of[flat.indices.to_numpy(zero_copy_only=False).astype(np.int64)]
            keep = col >= 0
            values[parent[keep], col[keep]] = flat_pos[keep]
    present = ~np.isnan(values)
    never = [j for i, j in enumerate(joints) if not present[:, i].any()]
    if never:
        raise AlignmentError(
            f"{where}: joint '{never[0]}' of [robot] joints is in none of its {n} messages; "
            f"fix [robot] joints or the [streams] topic"
        )
    rows = np.flatnonzero(present.all(axis=1)).astype(np.int64)
    header = table["stamp_ns"].to_numpy().astype(np.int64)[rows]
    log = table["log_time_ns"].to_numpy().astype(np.int64)[rows]
    stamps = _stamps_from_arrays(path, spec, header, log, clock_col, rows)
    return Joints(stamps, values[stamps.rows], int(n - rows.size))


# ----------------------------------------------------------------------------- output schema
def frame_schema(stream_names: list[str], n_joints: int, block_k: int,
                 meta: dict[str, Any] | None = None) -> pa.Schema:
    """The full ``align_frames`` Arrow schema for these streams, J joints and blocks of K samples.

    Fixed columns come from ``schemas/align_frames.json``; the per-stream and size-dependent ones
    are built here. ``meta`` is stored as JSON under the ``graphcot.align`` schema metadata key.
    """
    import pyarrow as pa

    from annotator.schemas import schema

    base = schema("align_frames")
    vec = pa.list_(pa.float64(), n_joints)
    dynamic: dict[str, Any] = {}
    for s in stream_names:
        dynamic[f"{s}.row"] = pa.field(f"{s}.row", pa.int64(), nullable=True)
        dynamic[f"{s}.stamp_ns"] = pa.field(f"{s}.stamp_ns", pa.int64(), nullable=True)
        dynamic[f"{s}.dt_ns"] = pa.field(f"{s}.dt_ns", pa.int64(), nullable=True)
        dynamic[f"{s}.valid"] = pa.field(f"{s}.valid", pa.bool_(), nullable=False)
    dynamic["state"] = pa.field("state", vec, nullable=False)
    dynamic["command"] = pa.field("command", vec, nullable=False)
    dynamic["command.block"] = pa.field("command.block", pa.list_(vec, block_k), nullable=False)
    dynamic["command.block_mask"] = pa.field("command.block_mask", pa.list_(pa.bool_(), block_k), nullable=False)
    dynamic["command.block_stamps_ns"] = pa.field(
        "command.block_stamps_ns", pa.list_(pa.int64(), block_k), nullable=False
    )
    fixed = {f.name: f for f in base}
    order = ["frame_index", "stamp_ns", "valid"]
    for s in stream_names:
        order += [f"{s}.row", f"{s}.stamp_ns", f"{s}.dt_ns", f"{s}.valid"]
    order += ["state", "state.valid", "state.gap_ns", "command", "command.valid", "command.stamp_ns",
              "command.block", "command.block_mask", "command.block_stamps_ns"]
    fields = [fixed.get(name) or dynamic[name] for name in order]
    metadata = dict(base.metadata or {})
    if meta is not None:
        metadata[META_ALIGN] = json.dumps(meta, sort_keys=True).encode()
    return pa.schema(fields, metadata=metadata)


# ----------------------------------------------------------------------------- the stage
# A reference gap of more than this many periods (3 or more frames in a row missing) is a warning.
REFERENCE_GAP_PERIODS = 3.5


def _ms(ns: float) -> float:
    return round(float(ns) / 1e6, 3)


def _overlaps(a: npt.NDArray[np.int64], b: npt.NDArray[np.int64]) -> bool:
    return bool(a.size and b.size and a[0] <= b[-1] and b[0] <= a[-1])


def _no_overlap_error(st: Stamps, ref: Stamps, clock: str) -> AlignmentError:
    span = f"{int(st.sorted_ns[0])}..{int(st.sorted_ns[-1])}" if st.sorted_ns.size else "no messages"
    return AlignmentError(
        f"{st.path}: topic {st.spec.topic} ({span} ns, {clock} clock) does not overlap the reference "
        f"{ref.spec.topic} ({int(ref.sorted_ns[0])}..{int(ref.sorted_ns[-1])} ns) at all; its frames cannot be "
        f"paired: check the recording, or the [streams] clock"
    )


def _stream_report(st: Stamps, clock: str) -> dict[str, Any]:
    s = st.sorted_ns
    return {
        "topic": st.spec.topic,
        "count": int(s.size),
        "rate_hz": al.rate_hz(s),
        "dropped": al.estimate_dropped(s),
        "out_of_order": st.out_of_order,
        "first_ns": int(s[0]) if s.size else None,
        "last_ns": int(s[-1]) if s.size else None,
        "header_log_offset_ms": _ms(st.header_log_offset_ns),
    }


def _clock_warnings(st: Stamps, clock: str) -> list[str]:
    w = []
    if abs(st.header_log_offset_ns) > CLOCK_DISAGREE_NS:
        w.append(
            f"{st.spec.topic}: header stamps and log time differ by {st.header_log_offset_ns / 1e9:.3f} s "
            f"(median); align uses the {clock} clock"
        )
    if st.out_of_order:
        w.append(f"{st.spec.topic}: {st.out_of_order} messages out of order on the {clock} clock (sorted)")
    return w


def run(episode: str, cfg: PipelineConfig, work: Workdir) -> dict[str, Any]:
    """Align one episode; write align/frames.parquet and align/report.json; return the stats."""
    import pyarrow as pa

    src = work.require(episode, "ingest")
    clock = cfg.streams.clock
    clock_col = _clock_column(cfg)
    joints = cfg.robot.joints
    warnings: list[str] = []

    specs = stream_specs(cfg)
    ref_name = f"{cfg.align.reference}.rgb"
    ref_spec = next(s for s in specs if s.name == ref_name)
    ref = load_stamps(_stream_path(src, ref_name, ref_spec.topic), ref_spec, clock_col, is_reference=True)
    t = ref.sorted_ns
    n = int(t.size)
    if n < 2:
        raise AlignmentError(
            f"{ref.path}: topic {ref_spec.topic} has {n} frame(s); the reference camera needs at least 2"
        )
    period = al.median_period_ns(t)
    tol = int(round(cfg.align.camera_tolerance_ms * 1e6)) if cfg.align.camera_tolerance_ms > 0 else period // 2
    warnings += _clock_warnings(ref, clock)
    # A long gap in the reference camera leaves those instants without rows at all: say so.
    for i in np.flatnonzero(np.diff(t) > REFERENCE_GAP_PERIODS * period):
        gap = int(t[i + 1] - t[i])
        warnings.append(
            f"{ref_spec.topic}: the reference camera has no frame for {_ms(gap)} ms after frame {int(i)} (about "
            f"{round(gap / period) - 1} frames missing); those instants have no rows"
        )

    columns: dict[str, Any] = {
        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        "stamp_ns": pa.array(t),
    }
    streams_report: dict[str, Any] = {}
    required_ok = np.ones(n, dtype=bool)
    for spec in specs:
        if spec.name == ref_name:
            st = ref
            index = np.arange(n, dtype=np.int64)
            m = al.Match(index, np.zeros(n, np.int64), 0)
        else:
            st = load_stamps(_stream_path(src, spec.name, spec.topic), spec, clock_col)
            warnings += _clock_warnings(st, clock)
            if not _overlaps(st.sorted_ns, t):
                if spec.required:
                    raise _no_overlap_error(st, ref, clock)
                warnings.append(f"{spec.topic}: does not overlap the reference in time at all; never paired")
            m = al.match_nearest(t, st.sorted_ns, tol)
            if m.conflicts:
                warnings.append(
                    f"{spec.topic}: {m.conflicts} frames shared a nearest message; paired one to one "
                    f"({m.reassigned} with a message other than their nearest)"
                )
        ok = m.valid
        safe = np.where(ok, m.index, 0)
        rows = st.rows[safe] if st.sorted_ns.size else np.zeros(n, np.int64)
        stamps = st.sorted_ns[safe] if st.sorted_ns.size else np.zeros(n, np.int64)
        columns[f"{spec.name}.row"] = pa.array(rows, mask=~ok, type=pa.int64())
        columns[f"{spec.name}.stamp_ns"] = pa.array(stamps, mask=~ok, type=pa.int64())
        columns[f"{spec.name}.dt_ns"] = pa.array(m.dt_ns, mask=~ok, type=pa.int64())
        columns[f"{spec.name}.valid"] = pa.array(ok)
        if spec.required:
            required_ok &= ok
        rep = _stream_report(st, clock)
        rep.update(
            required=spec.required,
            matched=int(ok.sum()),
            unmatched=int(n - ok.sum()),
            conflicts=m.conflicts,
            reassigned=m.reassigned,
            offset_ms=al.offset_stats_ms(m.dt_ns[ok]),
        )
        streams_report[spec.name] = rep

    # Joint state: sampled at every frame stamp.
    js_spec = StreamSpec("joint_state", cfg.streams.joint_state, True)
    js = load_joints(_stream_path(src, "joint_state", js_spec.topic), js_spec, clock_col, joints)
    max_gap, gap_source = state_max_gap_ns(cfg, js.stamps.sorted_ns)
    warnings += _clock_warnings(js.stamps, clock)
    if not _overlaps(js.stamps.sorted_ns, t):
        raise _no_overlap_error(js.stamps, ref, clock)
    state = al.sample_at(js.stamps.sorted_ns, js.values, t, cfg.align.state, max_gap)
    vec_t = pa.list_(pa.float64(), len(joints))
    columns["state"] = pa.FixedSizeListArray.from_arrays(pa.array(state.values.ravel()), type=vec_t)
    columns["state.valid"] = pa.array(state.valid)
    columns["state.gap_ns"] = pa.array(state.gap_ns, mask=state.gap_ns < 0, type=pa.int64())
    gaps = state.gap_ns[state.gap_ns >= 0]
    state_report = _stream_report(js.stamps, clock)
    state_report.update(
        mode=cfg.align.state,
        max_gap_ms=_ms(max_gap),
        max_gap_from=gap_source,
        invalid=int(n - state.valid.sum()),
        outside=int(np.count_nonzero(state.gap_ns < 0)),
        gap_ms={"max": _ms(gaps.max()) if gaps.size else None,
                "p95": _ms(np.percentile(gaps, 95)) if gaps.size else None},
        incomplete_messages=js.incomplete,
    )
    if js.incomplete:
        warnings.append(f"{js_spec.topic}: {js.incomplete} messages lack a configured joint (left out)")
    if state_report["invalid"]:
        warnings.append(
            f"{js_spec.topic}: state refused at {state_report['invalid']} frames "
            f"({state_report['outside']} outside the stream, the rest a gap > {_ms(max_gap)} ms: {gap_source}); "
            f"to accept longer gaps raise [align] state_max_gap_ms in {cfg.source}"
        )
    valid = required_ok & state.valid

    # Commands: the one in effect at each frame, and the raw samples up to the next frame.
    command_report: dict[str, Any] | None = None
    if cfg.streams.joint_command:
        c_spec = StreamSpec("joint_command", cfg.streams.joint_command, True)
        cmd = load_joints(_stream_path(src, "joint_command", c_spec.topic), c_spec, clock_col, joints)
        warnings += _clock_warnings(cmd.stamps, clock)
        if not _overlaps(cmd.stamps.sorted_ns, t):
            raise _no_overlap_error(cmd.stamps, ref, clock)
        cmd_gap, cmd_gap_source = state_max_gap_ns(cfg, cmd.stamps.sorted_ns)
        held = al.hold_previous(cmd.stamps.sorted_ns, cmd.values, t, cmd_gap)
        blocks = al.blocks_between(cmd.stamps.sorted_ns, cmd.values, t)
        c_values, c_valid = held.values, held.valid
        c_stamp = np.where(held.valid, cmd.stamps.sorted_ns[np.clip(held.index, 0, None)], 0)
        command_report = _stream_report(cmd.stamps, clock)
        command_report.update(
            invalid=int(n - held.valid.sum()),
            max_gap_ms=_ms(cmd_gap),
            max_gap_from=cmd_gap_source,
            block_k=blocks.k,
            block_samples=int(blocks.count.sum()),
            incomplete_messages=cmd.incomplete,
        )
        if cmd.incomplete:
            warnings.append(f"{c_spec.topic}: {cmd.incomplete} messages lack a configured joint (left out)")
        if command_report["invalid"]:
            warnings.append(
                f"{c_spec.topic}: no command in effect at {command_report['invalid']} frames (a command holds for "
                f"{_ms(cmd_gap)} ms, {cmd_gap_source}); to hold commands longer raise [align] state_max_gap_ms "
                f"in {cfg.source}"
            )
        valid &= c_valid
    else:
        empty = np.zeros((0, len(joints)))
        blocks = al.blocks_between(np.zeros(0, np.int64), empty, t)
        c_values = np.full((n, len(joints)), np.nan)
        c_valid = np.zeros(n, dtype=bool)
        c_stamp = np.zeros(n, np.int64)
    k = blocks.k
    columns["command"] = pa.FixedSizeListArray.from_arrays(pa.array(c_values.ravel()), type=vec_t)
    columns["command.valid"] = pa.array(c_valid)
    columns["command.stamp_ns"] = pa.array(c_stamp, mask=~c_valid, type=pa.int64())
    inner = pa.FixedSizeListArray.from_arrays(pa.array(blocks.values.ravel()), type=vec_t)
    columns["command.block"] = pa.FixedSizeListArray.from_arrays(inner, type=pa.list_(vec_t, k))
    columns["command.block_mask"] = pa.FixedSizeListArray.from_arrays(
        pa.array(blocks.mask.ravel()), type=pa.list_(pa.bool_(), k))
    columns["command.block_stamps_ns"] = pa.FixedSizeListArray.from_arrays(
        pa.array(blocks.stamps_ns.ravel()), type=pa.list_(pa.int64(), k))
    columns["valid"] = pa.array(valid)

    meta = {
        "clock": clock,
        "reference": ref_name,
        "reference_topic": ref_spec.topic,
        "tolerance_ns": tol,
        "joints": list(joints),
        "state_mode": cfg.align.state,
        "state_max_gap_ns": max_gap,
        "block_k": k,
        "required": [s.name for s in specs if s.required],
    }
    schema = frame_schema([s.name for s in specs], len(joints), k, meta)
    table = pa.table([columns[f.name] for f in schema], schema=schema)

    report: dict[str, Any] = {
        "episode": episode,
        "clock": clock,
        "reference": {"stream": ref_name, "topic": ref_spec.topic, "period_ms": _ms(period),
                      "rate_hz": al.rate_hz(t)},
        "tolerance_ms": _ms(tol),
        "frames": n,
        "valid_frames": int(valid.sum()),
        "streams": streams_report,
        "state": state_report,
        "command": command_report,
        "warnings": warnings,
    }
    lines = summary_lines(report)
    print("\n".join(lines))
    with work.stage_output(episode, "align") as tmp:
        write_table(tmp / FRAMES_FILE, table)
        (tmp / REPORT_FILE).write_bytes(dumps_json(report))
    return {
        "frames": n,
        "valid_frames": int(valid.sum()),
        "clock": clock,
        "tolerance_ms": _ms(tol),
        "block_k": k,
        "warnings": len(warnings),
        "summary_lines": lines,
        "report": report,
    }


def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def summary_lines(report: dict[str, Any]) -> list[str]:
    """The one-screen summary of an alignment report."""
    ref = report["reference"]
    lines = [
        f"align {report['episode']}: {report['frames']} frames ({report['valid_frames']} valid) on the "
        f"{report['clock']} clock; reference {ref['stream']} {_f(ref['rate_hz'])} Hz, tolerance "
        f"{report['tolerance_ms']:.3f} ms",
        f"{'stream':<26}{'count':>7}{'Hz':>8}{'matched':>8}{'unmatch':>8}{'dropped':>8}  offset mean/p95/max ms",
    ]
    for name, s in report["streams"].items():
        o = s["offset_ms"]
        lines.append(
            f"{name:<26}{s['count']:>7}{_f(s['rate_hz']):>8}{s['matched']:>8}{s['unmatched']:>8}{s['dropped']:>8}"
            f"  {_f(o['mean'], '{:.3f}')}/{_f(o['p95'], '{:.3f}')}/{_f(o['max'], '{:.3f}')}"
        )
    st = report["state"]
    lines.append(
        f"{'state':<26}{st['count']:>7}{_f(st['rate_hz']):>8}  {st['mode']}: refused {st['invalid']}, "
        f"dropped {st['dropped']}, gap max {_f(st['gap_ms']['max'], '{:.3f}')} ms"
    )
    c = report["command"]
    if c is not None:
        lines.append(
            f"{'command':<26}{c['count']:>7}{_f(c['rate_hz']):>8}  refused {c['invalid']}, dropped {c['dropped']}, "
            f"block K={c['block_k']}"
        )
    if report["warnings"]:
        lines.append("warnings:")
        lines += [f"  - {w}" for w in report["warnings"][:12]]
        if len(report["warnings"]) > 12:
            lines.append(f"  ... {len(report['warnings']) - 12} more in report.json")
    return lines
