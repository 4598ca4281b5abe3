"""The ingest stage's stream tables: ROS messages -> rows of ``ingest_image`` / ``ingest_joints`` /
``ingest_poses`` tables, written in row groups as they fill (``StreamWriter``).

Payloads stay exactly as logged, never decoded; JPEG/PNG width and height are read from the header
bytes. Raw payload columns (depth, segmentation) are LZ4 without dictionary or statistics, the rest
zstd. The stage itself (which topics, side files, markers) is ``stages/ingest.py``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import TopicError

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


def msg_field(msg: Any, name: str) -> Any:
    """A field, accepting the ROS 1 upper-case spelling (``K`` for ``k``)."""
    try:
        return getattr(msg, name)
    except AttributeError:
        return getattr(msg, name.upper())


def _stamp_ns(header: Any) -> int:
    t = header.stamp
    return int(t.sec) * 1_000_000_000 + int(getattr(t, "nanosec", getattr(t, "nsec", 0)))


def _bytes(data: Any) -> bytes:
    if isinstance(data, np.ndarray):
        return data.tobytes()
    if isinstance(data, bytes | bytearray | memoryview):
        return bytes(data)
    return bytes(np.asarray(data, dtype=np.uint8))  # mcap_ros2 may give a list of ints


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's SOF marker, without decoding; None if not a JPEG."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # standalone markers
            i += 2
            continue
        if marker == 0xD9:
            return None
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                return None
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(width), int(height)
        i += 2 + length
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk; None if not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def compressed_encoding(fmt: str, data: bytes) -> tuple[str, int, int] | None:
    """(encoding, width, height) of a CompressedImage payload: jpeg | png | compresseddepth."""
    size = jpeg_size(data)
    if size is not None:
        return "jpeg", *size
    size = png_size(data)
    if size is not None:
        return "png", *size
    if "compresseddepth" in fmt.lower().replace(" ", ""):  # image_transport: 12-byte header + PNG
        size = png_size(data[12:])
        if size is not None:
            return "compresseddepth", *size
    return None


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

    def add(self, log: Path, log_time_ns: int, msg: Any) -> None:
        row = getattr(self, f"_row_{self.plan.kind}")(log, msg)
        row["log_time_ns"] = int(log_time_ns)
        for k, v in row.items():
            self.cols[k].append(v)
        self.rows += 1
        if len(self.cols["stamp_ns"]) >= self.batch:
            self.flush()

    def _row_image(self, log: Path, msg: Any) -> dict[str, Any]:
        raw = msg.data
        where = f"{log}: topic {self.plan.topic}"
        # A raw Image's pixels stay a (read-only: its buffer cannot be reused) numpy view until the flush
        # copies them once into the Arrow column.
        data: Any = (raw if isinstance(raw, np.ndarray) and raw.dtype == np.uint8 and raw.ndim == 1
                     and not raw.flags.writeable and msg.__msgtype__ != "sensor_msgs/msg/CompressedImage"
                     else _bytes(raw))
        if msg.__msgtype__ == "sensor_msgs/msg/CompressedImage":
            got = compressed_encoding(str(msg.format), data)
            if got is None:
                raise TopicError(
                    f"{where}: a CompressedImage (format '{msg.format}') is neither JPEG nor PNG; "
                    "only JPEG/PNG images can be ingested"
                )
            encoding, width, height = got
            step = 0
        else:
            encoding, width, height, step = str(msg.encoding), int(msg.width), int(msg.height), int(msg.step)
            need = height * step
            if len(data) < need:
                raise TopicError(
                    f"{where}: an Image has {len(data)} data bytes, less than height*step = {need}; the log is corrupt"
                )
            data = data[:need]
        self.bytes += len(data)
        return {
            "stamp_ns": _stamp_ns(msg.header),
            "frame_id": str(msg.header.frame_id),
            "encoding": encoding,
            "width": width,
            "height": height,
            "step": step,
            "data": data,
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
            "stamp_ns": _stamp_ns(msg.header),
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
            "stamp_ns": _stamp_ns(msg.header),
            "frame_id": str(msg.header.frame_id),
            "position": pos.reshape(-1, 3),
            "orientation_xyzw": quat.reshape(-1, 4),
        }

    def _arrays(self) -> list[Any]:
        import pyarrow as pa

        out = []
        for f in self.schema:
            values = self.cols[f.name]
            if f.name == "data" and any(isinstance(v, np.ndarray) for v in values):
                out.append(_binary_array(values, f.type))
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


def _binary_array(values: list[Any], typ: Any) -> Any:
    """A binary Arrow array of byte strings / uint8 arrays, copied once (what ``pa.array`` makes of the bytes)."""
    import pyarrow as pa

    parts = [np.frombuffer(v, dtype=np.uint8) if not isinstance(v, np.ndarray) else v.reshape(-1) for v in values]
    lengths = np.fromiter((len(v) for v in parts), dtype=np.int64, count=len(parts))
    if not pa.types.is_binary(typ) or int(lengths.sum()) >= 2**31 - 1:  # int32 offsets: let Arrow decide
        return pa.array([v.tobytes() if isinstance(v, np.ndarray) else v for v in values], type=typ)
    offsets = np.zeros(len(parts) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.concatenate(parts) if parts else np.zeros(0, dtype=np.uint8)
    return pa.Array.from_buffers(typ, len(parts), [None, pa.py_buffer(offsets), pa.py_buffer(flat)])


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
