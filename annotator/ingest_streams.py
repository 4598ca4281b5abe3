"""The ingest stage's stream tables: ROS messages -> rows of ``ingest_image`` / ``ingest_joints`` /
``ingest_poses`` tables, written in row groups as they fill (``StreamWriter``).

Payloads stay exactly as logged, never decoded; JPEG/PNG width and height are read from the header
bytes (``sources.payloads.image_payload``). An image stream not ``stored`` (``stages.ingest.payload_policy``)
is an index of the log: its ``data`` is null, ``size`` and ``(log_time_ns, log_seq)`` locate the message. Raw payload columns (depth, segmentation) are LZ4 without dictionary or statistics, the rest
zstd. The stage itself (which topics, side files, markers) is ``stages/ingest.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import TopicError
from annotator.sources.payloads import (
    binary_array,
    compressed_encoding,
    image_payload,
    jpeg_size,
    png_size,
    stamp_ns,
)

__all__ = ["StreamPlan", "StreamWriter", "compressed_encoding", "jpeg_size", "msg_field", "png_size"]

# Rows per row group: images, and joint or pose rows.
IMAGE_BATCH = 64
ROW_BATCH = 4096
# Payload encodings that are compressed already (CompressedImage): stored as they are.
ENCODED_PAYLOADS = ("jpeg", "png", "compresseddepth")
# The schema (schemas/*.json) of each kind of stream.
SCHEMA_OF_KIND = {"image": "ingest_image", "joints": "ingest_joints", "poses": "ingest_poses"}


@dataclass(frozen=True)
class StreamPlan:
    name: str  # the ingest stream name, e.g. "head.rgb"
    topic: str  # normalised topic
    kind: str  # image | joints | poses
    accepted: tuple[str, ...]
    key: str  # the config key that names the topic, e.g. "[cameras.head] rgb"
    # An image stream whose payload is kept in its table (stages.ingest.payload_policy); else the table is
    # an index of the log's messages (every image table also carries each message's position and size).
    stored: bool = True
    # An image stream whose payloads the shard stage reads from the log (by the index), not the table.
    from_log: bool = False


def msg_field(msg: Any, name: str) -> Any:
    """A field, accepting the ROS 1 upper-case spelling (``K`` for ``k``)."""
    try:
        return getattr(msg, name)
    except AttributeError:
        return getattr(msg, name.upper())


class StreamWriter:
    """Rows of one stream, flushed to a ParquetWriter in row groups."""

    def __init__(self, plan: StreamPlan, path: Path) -> None:
        from annotator import schemas

        self.plan = plan
        self.path = path
        self.schema = schemas.schema(SCHEMA_OF_KIND[plan.kind])
        self.batch = IMAGE_BATCH if plan.kind == "image" else ROW_BATCH
        self.cols: dict[str, list[Any]] = {f.name: [] for f in self.schema}
        self.rows = 0
        self.bytes = 0
        self._writer: Any = None
        self._last = (-1, 0)  # (log time, messages at it) of the latest message

    def add(self, log: Path, log_time_ns: int, msg: Any) -> None:
        row = getattr(self, f"_row_{self.plan.kind}")(log, msg)
        row["log_time_ns"] = int(log_time_ns)
        if self.plan.kind == "image":  # the position in the log: (log time, place among messages at it)
            last, n = self._last
            self._last = (int(log_time_ns), n + 1 if log_time_ns == last else 0)
            row["log_seq"] = self._last[1]
        for k, v in row.items():
            self.cols[k].append(v)
        self.rows += 1
        if len(self.cols["stamp_ns"]) >= self.batch:
            self.flush()

    def _row_image(self, log: Path, msg: Any) -> dict[str, Any]:
        encoding, width, height, step, data = image_payload(msg, f"{log}: topic {self.plan.topic}")
        self.bytes += len(data)
        return {
            "stamp_ns": stamp_ns(msg.header),
            "frame_id": str(msg.header.frame_id),
            "encoding": encoding,
            "width": width,
            "height": height,
            "step": step,
            "size": len(data),
            "data": data if self.plan.stored else None,
        }

    def _row_joints(self, log: Path, msg: Any) -> dict[str, Any]:
        names = [str(n) for n in msg.name]
        pos = np.asarray(msg.position, dtype=np.float64)
        vel = np.asarray(msg.velocity, dtype=np.float64)
        eff = np.asarray(msg.effort, dtype=np.float64)
        if len(pos) != len(names):
            raise TopicError(
                f"{log}: topic {self.plan.topic}: a JointState has {len(names)} names but {len(pos)} positions"
            )
        return {
            "stamp_ns": stamp_ns(msg.header),
            "frame_id": str(msg.header.frame_id),
            "name": names,
            "position": pos,
            "velocity": vel,
            "effort": eff,
        }

    def _row_poses(self, log: Path, msg: Any) -> dict[str, Any]:
        pos = np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses], dtype=np.float64)
        quat = np.array(
            [[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in msg.poses],
            dtype=np.float64,
        )
        return {
            "stamp_ns": stamp_ns(msg.header),
            "frame_id": str(msg.header.frame_id),
            "position": pos.reshape(-1, 3),
            "orientation_xyzw": quat.reshape(-1, 4),
        }

    def _arrays(self) -> list[Any]:
        import pyarrow as pa

        out = []
        for f in self.schema:
            values = self.cols[f.name]
            if f.name == "data" and any(v is None or isinstance(v, np.ndarray) for v in values):
                out.append(binary_array(values, f.type))
            elif (
                f.name in ("position", "velocity", "effort", "orientation_xyzw")
                and values
                and isinstance(values[0], np.ndarray)
            ):
                out.append(_list_array(values, f.type))
            else:
                out.append(pa.array(values, type=f.type))
        return out

    def flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._writer is None:
            self._writer = pq.ParquetWriter(self.path, self.schema, **self._options())
        if self.cols["stamp_ns"]:
            self._writer.write_table(pa.Table.from_arrays(self._arrays(), schema=self.schema))
            for v in self.cols.values():
                v.clear()

    def _options(self) -> dict[str, Any]:
        """zstd for the small columns; an image table's payloads: as they are when already JPEG/PNG,
        else (raw depth, segmentation) LZ4, which writes and reads 3-4x faster than zstd for ~1.6x the
        bytes (a work-folder file, read back by the graph and shard stages; the shards use zstd).
        No dictionary or statistics for the payloads: hashing or comparing megabytes buys nothing."""
        if self.plan.kind != "image":
            return {"compression": "zstd"}
        encoded = all(str(e).lower() in ENCODED_PAYLOADS for e in self.cols["encoding"])
        compression = {f.name: "zstd" for f in self.schema}
        compression["data"] = "none" if encoded and self.cols["encoding"] else "lz4"
        return {
            "compression": compression,
            "use_dictionary": ["frame_id", "encoding"],
            "write_statistics": ["stamp_ns", "log_time_ns"],
        }

    def close(self) -> None:
        self.flush()
        self._writer.close()


def _list_array(values: list[np.ndarray], typ: Any) -> Any:
    """A list<float64> or list<fixed_size_list<float64, N>> Arrow array from numpy rows (no Python floats)."""
    import pyarrow as pa

    lengths = np.fromiter((len(v) for v in values), dtype=np.int32, count=len(values))
    offsets = np.zeros(len(values) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = (
        np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in values])
        if values
        else np.zeros(0)
    )
    inner = typ.value_type
    if pa.types.is_fixed_size_list(inner):
        child: Any = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float64()), inner.list_size)
    else:
        child = pa.array(flat, type=pa.float64())
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), child, type=typ)
