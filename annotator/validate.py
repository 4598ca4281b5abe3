"""``annotate validate S``: check a shard folder the way a trainer relies on it.

Checks, each reported with its first problem (file, row, column) and a count of the others:
``meta`` (info, episodes, stats, split present and readable), ``schema_version`` (known, and which
annotator wrote each file), ``columns`` (every column of the schema with its type), ``indices``
(episode/frame/global indices against meta/episodes.jsonl), ``stamps`` (within an episode ``stamp_ns``
> 0 and strictly increasing, ``timestamp`` strictly increasing and equal to ``(stamp_ns - the episode's
first stamp_ns) / 1e9`` within 1 us), ``statistics`` (each row group's Parquet min/max/null count, where
written, equal to its data: readers prune row groups by them), ``finite`` (no NaN or infinity in numbers), ``images`` (JPEG/PNG markers on every row,
full decode of a sample), ``depth`` (sizes, PNG decode of a sample), ``stats`` (present, complete and
equal to statistics recomputed from the rows), ``split`` (every episode in exactly one split).
The data files are read one row group at a time.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from annotator import schemas
from annotator.shards import columns as C

KNOWN_SCHEMA_VERSIONS = (1,)
CHECKS = (
    "meta",
    "schema_version",
    "columns",
    "indices",
    "stamps",
    "statistics",
    "finite",
    "images",
    "depth",
    "stats",
    "split",
)
STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")
JPEG_SOI, JPEG_EOI, PNG_MAGIC = b"\xff\xd8", b"\xff\xd9", b"\x89PNG\r\n\x1a\n"
# |timestamp - (stamp_ns - first stamp_ns) / 1e9| allowed, seconds.
TIMESTAMP_TOLERANCE_S = 1e-6
FINITE_COLUMNS = (C.TIMESTAMP, C.OBSERVATION_STATE, C.ACTION, C.GRAPH_NODE_POSITIONS)


@dataclass
class Report:
    """What ``validate_shards`` found. ``ok`` is true when no check found a problem."""

    path: Path
    problems: dict[str, list[str]] = field(default_factory=lambda: defaultdict(list))
    writers: list[str] = field(default_factory=list)
    rows: int = 0
    files: int = 0
    images_decoded: int = 0
    skipped: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not any(self.problems.values())

    def add(self, kind: str, message: str) -> None:
        self.problems[kind].append(message)

    def render(self) -> str:
        lines = [
            f"validate {self.path}: {'ok' if self.ok else 'FAILED'} ({self.files} files, {self.rows} rows, "
            f"{self.images_decoded} images decoded)"
        ]
        for w in self.writers:
            lines.append(f"  written by {w}")
        for kind in CHECKS:
            msgs = self.problems.get(kind, [])
            if kind in self.skipped and not msgs:
                lines.append(f"  skip {kind}")
            elif not msgs:
                lines.append(f"  ok   {kind}")
            else:
                more = f" (+{len(msgs) - 1} more)" if len(msgs) > 1 else ""
                lines.append(f"  FAIL {kind}: {msgs[0]}{more}")
        return "\n".join(lines)


def _read_json(report: Report, path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        report.add("meta", f"{path}: missing; rerun 'annotate shard'")
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        report.add("meta", f"{path}: not valid JSON ({err})")
    return None


def _read_episodes(report: Report, path: Path) -> list[dict[str, Any]] | None:
    if not path.is_file():
        report.add("meta", f"{path}: missing; rerun 'annotate shard'")
        return None
    out = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines()):
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as err:
            report.add("meta", f"{path}: line {i + 1} is not valid JSON ({err})")
            return None
    return out


def expected_schema(version: int, info: dict[str, Any]) -> list[tuple[str, pa.DataType | None]]:
    """(column, type) of a shard file: the schema file's fields, then the per-camera columns."""
    spec = schemas.load_schema_file("shard")
    if int(spec["version"]) != version:  # only one version exists so far
        return []
    cols: list[tuple[str, pa.DataType | None]] = [
        (f["name"], schemas.parse_type(f["type"])) for f in spec["fields"]
    ]
    for cam in info.get("cameras", {}).values():
        for key, typ in (
            ("image", pa.binary()),
            ("depth", pa.binary()),
            ("extrinsics", pa.list_(pa.float64(), 16)),
        ):
            if key in cam.get("columns", {}):
                cols.append((cam["columns"][key], typ))
    return cols


@dataclass
class _Acc:
    """Running sums for comparing stats.json with the data."""

    n: int = 0
    total: np.ndarray | None = None
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None

    def add(self, values: np.ndarray) -> None:
        if values.size == 0:
            return
        v = values.astype(np.float64)
        s, mn, mx = v.sum(axis=0), v.min(axis=0), v.max(axis=0)
        self.total = s if self.total is None else self.total + s
        self.lo = mn if self.lo is None else np.minimum(self.lo, mn)
        self.hi = mx if self.hi is None else np.maximum(self.hi, mx)
        self.n += len(v)


def _flat(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    while (
        pa.types.is_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
        or pa.types.is_large_list(arr.type)
    ):
        arr = pc.list_flatten(arr)
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.float64)


def _sample_rows(n: int, sample: int | None) -> set[int]:
    if sample is None or n <= sample:
        return set(range(n))
    if sample <= 1:
        return {0}
    return {round(i * (n - 1) / (sample - 1)) for i in range(sample)}


def validate_shards(path: Path, sample: int | None = 4) -> Report:
    """Check the shard folder ``path``; ``sample`` images per camera and row group are fully decoded
    (None: every image). Every image's JPEG/PNG markers are checked regardless."""
    path = Path(path)
    report = Report(path)
    if not path.is_dir():
        report.add("meta", f"{path}: not a folder; pass the --out of 'annotate shard'")
        return report
    info = _read_json(report, path / "meta" / "info.json")
    if not isinstance(info, dict):
        report.skipped.extend(CHECKS[1:])
        return report
    episodes = _read_episodes(report, path / "meta" / "episodes.jsonl")
    stats = _read_json(report, path / "meta" / "stats.json")
    split = _read_json(report, path / "meta" / "split.json")

    info_version = (info.get("schema") or {}).get("version")
    if info_version not in KNOWN_SCHEMA_VERSIONS:
        report.add(
            "schema_version",
            f"{path / 'meta/info.json'}: schema version {info_version!r} is not known "
            f"(this annotator reads {', '.join(map(str, KNOWN_SCHEMA_VERSIONS))}); use the annotator that "
            f"wrote it ({info.get('annotator_version', '?')}) or rerun 'annotate shard'",
        )
    files = list(info.get("files", []))
    on_disk = sorted(str(p.relative_to(path)) for p in (path / "data").glob("*.parquet"))
    for extra in sorted(set(on_disk) - set(files)):
        report.add("meta", f"{path / extra}: not listed in meta/info.json files")

    eps_by_index = {int(e["episode_index"]): e for e in (episodes or [])}
    if split is not None and episodes is not None:
        tr, va = set(split.get("train", [])), set(split.get("validation", []))
        if tr & va:
            report.add("split", f"{path / 'meta/split.json'}: episode {sorted(tr & va)[0]} is in both splits")
        missing = sorted(set(eps_by_index) - tr - va)
        if missing:
            report.add("split", f"{path / 'meta/split.json'}: episode {missing[0]} is in no split")
        unknown = sorted((tr | va) - set(eps_by_index))
        if unknown:
            report.add(
                "split", f"{path / 'meta/split.json'}: episode {unknown[0]} is not in meta/episodes.jsonl"
            )

    cameras = info.get("cameras", {})
    image_cols = {cam["columns"]["image"]: (name, cam) for name, cam in cameras.items() if "columns" in cam}
    depth_cols = {
        cam["columns"]["depth"]: (name, cam)
        for name, cam in cameras.items()
        if "depth" in cam.get("columns", {})
    }
    state_acc, action_acc = _Acc(), _Acc()
    seen_rows: dict[int, int] = defaultdict(int)
    last_stamp: dict[int, int] = {}
    first_stamp: dict[int, int] = {}
    last_time: dict[int, float] = {}
    last_frame: dict[int, int] = {}
    expect_index = 0
    writers = set()
    unread: set[str] = set()  # files whose rows could not be checked (their problem is already reported)

    for rel in files:
        fpath = path / rel
        if not fpath.is_file():
            report.add("meta", f"{fpath}: listed in meta/info.json but missing")
            unread.add(rel)
            continue
        try:
            pf = pq.ParquetFile(fpath)
        except (pa.ArrowInvalid, OSError) as err:
            report.add("meta", f"{fpath}: not a readable Parquet file ({err})")
            unread.add(rel)
            continue
        report.files += 1
        meta = pf.schema_arrow.metadata or {}
        fver = meta.get(schemas.SCHEMA_VERSION_KEY, b"?").decode()
        writers.add(
            f"annotator {meta.get(b'graphcot.annotator_version', b'?').decode()}, schema "
            f"{meta.get(schemas.SCHEMA_NAME_KEY, b'?').decode()} v{fver}"
        )
        if not fver.isdigit() or int(fver) not in KNOWN_SCHEMA_VERSIONS:
            report.add(
                "schema_version",
                f"{fpath}: schema version '{fver}' in the Parquet metadata is not known "
                f"(this annotator reads {', '.join(map(str, KNOWN_SCHEMA_VERSIONS))})",
            )
            unread.add(rel)
            expect_index += pf.metadata.num_rows
            continue
        names = pf.schema_arrow.names
        for col, typ in expected_schema(int(fver), info):
            if col not in names:
                report.add("columns", f"{fpath}: column '{col}' is missing")
            elif typ is not None and pf.schema_arrow.field(col).type != typ:
                report.add(
                    "columns",
                    f"{fpath}: column '{col}' has type {pf.schema_arrow.field(col).type}, expected {typ}",
                )
        row0 = 0
        for g in range(pf.num_row_groups):
            t = pf.read_row_group(g)
            n = t.num_rows
            report.rows += n
            _check_indices(
                report, fpath, t, row0, eps_by_index, rel, seen_rows, last_frame, last_stamp, expect_index
            )
            _check_timestamps(report, fpath, t, row0, first_stamp, last_time)
            _check_statistics(report, fpath, pf, g, t)
            expect_index += n
            _check_finite(report, fpath, t, row0)
            _check_images(report, fpath, t, row0, image_cols, sample)
            _check_depth(report, fpath, t, row0, depth_cols, sample)
            if C.OBSERVATION_STATE in t.schema.names:
                st = _flat(t.column(C.OBSERVATION_STATE))
                if n and st.size % n == 0:
                    state_acc.add(st.reshape(n, -1))
            if C.ACTION in t.schema.names and C.ACTION_IS_PAD in t.schema.names:
                act = _flat(t.column(C.ACTION))
                pad = _flat(t.column(C.ACTION_IS_PAD)).astype(bool)
                if pad.size and act.size % pad.size == 0:
                    action_acc.add(act.reshape(pad.size, -1)[~pad])
            row0 += n
    report.writers = sorted(writers)
    for idx, e in sorted(eps_by_index.items()):
        if e.get("shard") in unread:
            continue
        if seen_rows.get(idx, 0) != int(e.get("length", -1)):
            report.add(
                "indices",
                f"{path / 'meta/episodes.jsonl'}: episode {idx} has length {e.get('length')} but "
                f"{seen_rows.get(idx, 0)} rows in the data",
            )
    if stats is not None:
        _check_stats(
            report,
            path / "meta" / "stats.json",
            stats,
            {C.OBSERVATION_STATE: state_acc, C.ACTION: action_acc},
        )
    return report


def _where(fpath: Path, t: pa.Table, row0: int, i: int) -> str:
    ep = t.column(C.EPISODE_INDEX)[i].as_py() if C.EPISODE_INDEX in t.schema.names else "?"
    fr = t.column(C.FRAME_INDEX)[i].as_py() if C.FRAME_INDEX in t.schema.names else "?"
    return f"{fpath}: row {row0 + i} (episode {ep}, frame {fr})"


def _check_indices(
    report: Report,
    fpath: Path,
    t: pa.Table,
    row0: int,
    eps: dict[int, dict[str, Any]],
    rel: str,
    seen: dict[int, int],
    last_frame: dict[int, int],
    last_stamp: dict[int, int],
    expect_index: int,
) -> None:
    cols = t.schema.names
    if not all(c in cols for c in (C.EPISODE_INDEX, C.FRAME_INDEX, C.INDEX)):
        return
    ep = t.column(C.EPISODE_INDEX).to_numpy()
    fr = t.column(C.FRAME_INDEX).to_numpy()
    ix = t.column(C.INDEX).to_numpy()
    st = t.column(C.STAMP_NS).to_numpy() if C.STAMP_NS in cols else None
    for i in range(t.num_rows):
        e = int(ep[i])
        meta = eps.get(e)
        if ix[i] != expect_index + i:
            report.add("indices", f"{_where(fpath, t, row0, i)}: index {ix[i]}, expected {expect_index + i}")
        if meta is None:
            report.add(
                "indices", f"{_where(fpath, t, row0, i)}: episode_index {e} is not in meta/episodes.jsonl"
            )
            continue
        if meta.get("shard") != rel:
            report.add("indices", f"{_where(fpath, t, row0, i)}: episode {e} belongs to {meta.get('shard')}")
        if not (int(meta["row_start"]) <= ix[i] < int(meta["row_end"])):
            report.add(
                "indices",
                f"{_where(fpath, t, row0, i)}: index {ix[i]} is outside the episode's rows "
                f"[{meta['row_start']}, {meta['row_end']})",
            )
        if e in last_frame and fr[i] <= last_frame[e]:
            report.add(
                "indices", f"{_where(fpath, t, row0, i)}: frame_index {fr[i]} is not after {last_frame[e]}"
            )
        last_frame[e] = int(fr[i])
        seen[e] += 1
        if st is not None:
            if st[i] <= 0:
                report.add("stamps", f"{_where(fpath, t, row0, i)}: stamp_ns {st[i]} is not a time (must be > 0)")
            if e in last_stamp and st[i] <= last_stamp[e]:
                report.add(
                    "stamps",
                    f"{_where(fpath, t, row0, i)}: stamp_ns {st[i]} is not after the previous "
                    f"{last_stamp[e]}",
                )
            last_stamp[e] = int(st[i])


def _check_timestamps(
    report: Report, fpath: Path, t: pa.Table, row0: int, first_stamp: dict[int, int], last_time: dict[int, float]
) -> None:
    """``timestamp`` (LeRobot's seconds from the episode start) strictly increases and is the header
    stamp's offset from the episode's first frame."""
    cols = t.schema.names
    if not all(c in cols for c in (C.EPISODE_INDEX, C.STAMP_NS, C.TIMESTAMP)):
        return
    ep = t.column(C.EPISODE_INDEX).to_numpy()
    st = t.column(C.STAMP_NS).to_numpy()
    ts = np.asarray(t.column(C.TIMESTAMP).to_numpy(zero_copy_only=False), dtype=np.float64)
    for i in range(t.num_rows):
        e = int(ep[i])
        first = first_stamp.setdefault(e, int(st[i]))
        want = (int(st[i]) - first) / 1e9
        if not abs(ts[i] - want) <= TIMESTAMP_TOLERANCE_S:
            report.add(
                "stamps",
                f"{_where(fpath, t, row0, i)}: timestamp {ts[i]:.9f} s is not (stamp_ns - the episode's first "
                f"stamp_ns) = {want:.9f} s; rebuild the shards with 'annotate shard'",
            )
        if e in last_time and not ts[i] > last_time[e]:
            report.add(
                "stamps", f"{_where(fpath, t, row0, i)}: timestamp {ts[i]:.9f} is not after the previous {last_time[e]:.9f}"
            )
        last_time[e] = float(ts[i])


def _leaf_columns(schema: pa.Schema) -> dict[int, str]:
    """Parquet leaf column index -> top-level field name, for fields with one numeric leaf."""
    def leaves(typ: pa.DataType) -> list[pa.DataType]:
        if pa.types.is_list(typ) or pa.types.is_large_list(typ) or pa.types.is_fixed_size_list(typ):
            return leaves(typ.value_type)
        if pa.types.is_struct(typ):
            return [leaf for i in range(typ.num_fields) for leaf in leaves(typ.field(i).type)]
        return [typ]

    out: dict[int, str] = {}
    k = 0
    for f in schema:
        ls = leaves(f.type)
        if len(ls) == 1 and (pa.types.is_integer(ls[0]) or pa.types.is_floating(ls[0])):
            out[k] = f.name
        k += len(ls)
    return out


def _check_statistics(report: Report, fpath: Path, pf: pq.ParquetFile, g: int, t: pa.Table) -> None:
    """A row group's min/max/null count in the footer against its data (written for the index and time
    columns: a reader that filters on them skips row groups by these numbers)."""
    rg = pf.metadata.row_group(g)
    for j, name in _leaf_columns(pf.schema_arrow).items():
        stats = rg.column(j).statistics
        if stats is None or name not in t.schema.names:
            continue
        col = t.column(name)
        flat = col.combine_chunks()
        while not (pa.types.is_integer(flat.type) or pa.types.is_floating(flat.type)):
            flat = pc.list_flatten(flat)
        if stats.has_null_count and not (pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type)):
            if stats.null_count != col.null_count:
                report.add("statistics", f"{fpath}: row group {g}, column '{name}': the footer says "
                           f"{stats.null_count} nulls, the data has {col.null_count}")
        if not stats.has_min_max or len(flat) == flat.null_count:
            continue
        mm = pc.min_max(flat).as_py()
        for which, claimed in (("min", stats.min), ("max", stats.max)):
            if claimed != mm[which]:
                report.add("statistics", f"{fpath}: row group {g}, column '{name}': the footer's {which} is "
                           f"{claimed}, the data's is {mm[which]}; the file is damaged - rebuild the shards")


def _check_finite(report: Report, fpath: Path, t: pa.Table, row0: int) -> None:
    for col in FINITE_COLUMNS:
        if col not in t.schema.names:
            continue
        arr = t.column(col).combine_chunks()
        values = _flat(arr)
        if np.isfinite(values).all():
            continue
        # find the first bad row
        for i in range(t.num_rows):
            if not np.isfinite(_flat(arr.slice(i, 1))).all():
                report.add(
                    "finite", f"{_where(fpath, t, row0, i)}: column '{col}' has a NaN or infinite value"
                )
                break


def _check_images(
    report: Report, fpath: Path, t: pa.Table, row0: int, cols: dict[str, tuple[str, Any]], sample: int | None
) -> None:
    import cv2

    for col, (_name, cam) in cols.items():
        if col not in t.schema.names:
            continue
        enc = cam.get("rgb_encoding", "jpeg")
        values = t.column(col).to_pylist()
        chosen = _sample_rows(len(values), sample)
        for i, data in enumerate(values):
            if data is None:
                continue
            if enc == "jpeg":
                bad = not data.startswith(JPEG_SOI) or JPEG_EOI not in data[-16:]
            else:
                bad = not data.startswith(PNG_MAGIC)
            if not bad and i in chosen:
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                report.images_decoded += 1
                bad = img is None or img.shape[:2] != (cam.get("height"), cam.get("width"))
            if bad:
                report.add(
                    "images",
                    f"{_where(fpath, t, row0, i)}: column '{col}' holds an image that does not "
                    f"decode as a {cam.get('width')}x{cam.get('height')} {enc}",
                )


def _check_depth(
    report: Report, fpath: Path, t: pa.Table, row0: int, cols: dict[str, tuple[str, Any]], sample: int | None
) -> None:
    import cv2

    for col, (_name, cam) in cols.items():
        if col not in t.schema.names:
            continue
        d = cam.get("depth") or {}
        h, w = (d.get("shape") or [0, 0])[:2]
        values = t.column(col).to_pylist()
        chosen = _sample_rows(len(values), sample)
        for i, data in enumerate(values):
            if data is None:
                continue
            if d.get("encoding") == "png":
                bad = not data.startswith(PNG_MAGIC)
                if not bad and i in chosen:
                    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                    bad = img is None or img.dtype != np.uint16 or img.shape[:2] != (h, w)
            else:
                bad = len(data) != h * w * 2
            if bad:
                report.add(
                    "depth",
                    f"{_where(fpath, t, row0, i)}: column '{col}' is not a {w}x{h} uint16 depth image "
                    f"({d.get('encoding')})",
                )


def _check_stats(report: Report, where: Path, stats: dict[str, Any], accs: dict[str, _Acc]) -> None:
    for key, acc in accs.items():
        s = stats.get(key)
        if not isinstance(s, dict):
            report.add("stats", f"{where}: '{key}' is missing; rerun 'annotate shard'")
            continue
        missing = [k for k in (*STAT_KEYS, "count") if k not in s]
        if missing:
            report.add("stats", f"{where}: '{key}.{missing[0]}' is missing; rerun 'annotate shard'")
            continue
        arrs = {k: np.asarray(s[k], dtype=np.float64) for k in STAT_KEYS}
        if acc.total is None or acc.lo is None or acc.hi is None:
            continue
        dim = len(acc.total)
        bad_len = [k for k, a in arrs.items() if a.shape != (dim,)]
        if bad_len:
            report.add(
                "stats", f"{where}: '{key}.{bad_len[0]}' has {arrs[bad_len[0]].size} values, the data {dim}"
            )
            continue
        if not all(np.isfinite(a).all() for a in arrs.values()):
            report.add("stats", f"{where}: '{key}' has a NaN or infinite value")
            continue
        if int(s["count"]) != acc.n:
            report.add("stats", f"{where}: '{key}.count' is {s['count']}, the data has {acc.n} values")
        mean = acc.total / max(acc.n, 1)
        scale = 1e-4 * (1.0 + np.abs(acc.hi - acc.lo))
        checks = (("min", acc.lo), ("max", acc.hi), ("mean", mean))
        for name, got in checks:
            j = np.flatnonzero(np.abs(arrs[name] - got) > scale)
            if len(j):
                report.add(
                    "stats",
                    f"{where}: '{key}.{name}'[{j[0]}] is {arrs[name][j[0]]:.6g}, the data gives "
                    f"{got[j[0]]:.6g}",
                )
        order = (
            (arrs["min"] <= arrs["q01"] + 1e-9)
            & (arrs["q01"] <= arrs["q99"] + 1e-9)
            & (arrs["q99"] <= arrs["max"] + 1e-9)
            & (arrs["std"] >= 0)
        )
        if not order.all():
            bad = int(np.flatnonzero(~order)[0])
            report.add(
                "stats",
                f"{where}: '{key}' dimension {bad}: min <= q01 <= q99 <= max or std >= 0 does not hold",
            )
