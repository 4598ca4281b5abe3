"""Image and depth payloads of the shards, read a row group at a time from the ingest stream tables, or
from the log where a table is an index of it (``with_log_payloads``).

Colour passes through as logged (JPEG/PNG; raw images are JPEG-encoded); depth becomes uint16
millimetres (``depth_to_mm``) or stays the source's 16-bit PNG.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from annotator.errors import SchemaError, WorkdirError
from annotator.shards.columns import DEPTH_PNG, DEPTH_RAW, CameraPlan
from annotator.shards.plan import PASSTHROUGH_RGB, PNG_MAGIC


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



def paired_rows(frames: pa.Table, column: str, sl: np.ndarray) -> np.ndarray:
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


def with_log_payloads(t: pa.Table, rows: np.ndarray, stream: str, payloads: Any) -> pa.Table:
    """``t`` (rows ``rows`` of ``stream``'s table) with its ``data`` read from the log when the table is an
    index of it (``payloads``: a ``sources.payloads.LogPayloads`` of the episode, or None)."""
    if payloads is None or stream not in payloads.indexes:
        return t
    from annotator.sources.payloads import binary_array

    values = [None if r < 0 else payloads.get(stream, int(r)) for r in rows.tolist()]
    data = binary_array(values, pa.binary())
    at = t.schema.get_field_index("data")
    return t.append_column("data", data) if at < 0 else t.set_column(at, "data", data)


def image_payloads(
    fetcher: RowFetcher, frames: pa.Table, column: str, sl: np.ndarray, cam: CameraPlan, payloads: Any = None
) -> pa.Array:
    rows = paired_rows(frames, column, sl)
    t = with_log_payloads(fetcher.take(rows), rows, cam.rgb_stream, payloads)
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


def depth_payloads(
    fetcher: RowFetcher, frames: pa.Table, column: str, sl: np.ndarray, cam: CameraPlan, payloads: Any = None
) -> pa.Array:
    rows = paired_rows(frames, column, sl)
    t = with_log_payloads(fetcher.take(rows), rows, cam.depth_stream, payloads)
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
