"""Image payloads of log messages: read as ingest reads them, and fetched back from the log by the index
the ingest stage wrote.

Ingest keeps the payload (``data``) of only the image streams a later stage computes on
(``ingest.payload_policy``: the ``[graph]`` camera's depth and segmentation); every other image stream's table
is an *index*: one row per message with its stamps, encoding, size, and its position in the log,
``(log_time_ns, log_seq)`` (``log_seq``: its place among the stream's messages of that same log time,
almost always 0), with ``data`` null. The shard stage (and the viewer, the graph stage's colour images,
the openai generator) read those payloads straight from the log with ``LogPayloads``: one pass over the
log-time window of the rows asked for, in log order, through the log readers (mcap's chunk index,
rosbags' connection index and sqlite timestamps skip what lies outside the window).

A log is checked against the fingerprint ingest recorded (``fingerprint.log_fingerprint``) when it is opened,
and every message fetched against its index row (header stamp, payload size): a log that moved, was
deleted or changed since ingest is a one-line ``LogError`` naming it. ``artifacts.open_log_payloads``
opens one for an episode of a work folder.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from annotator.errors import LogError, TopicError

# Index columns of an image stream table (schema ingest_image) without the payload.
INDEX_COLUMNS = ["stamp_ns", "log_time_ns", "log_seq", "encoding", "width", "height", "step", "size"]


def stamp_ns(header: Any) -> int:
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


def image_payload(msg: Any, where: str) -> tuple[str, int, int, int, Any]:
    """(encoding, width, height, step, payload) of a CompressedImage or Image message: the payload exactly
    as logged (an Image's trailing bytes beyond height*step removed), a read-only numpy view where the
    decoder gives one (copied once, later, into an Arrow column)."""
    raw = msg.data
    compressed = msg.__msgtype__ == "sensor_msgs/msg/CompressedImage"
    data: Any = (raw if isinstance(raw, np.ndarray) and raw.dtype == np.uint8 and raw.ndim == 1
                 and not raw.flags.writeable and not compressed else _bytes(raw))
    if compressed:
        got = compressed_encoding(str(msg.format), data)
        if got is None:
            raise TopicError(
                f"{where}: a CompressedImage (format '{msg.format}') is neither JPEG nor PNG; "
                "only JPEG/PNG images can be ingested"
            )
        return got[0], got[1], got[2], 0, data
    encoding, width, height, step = str(msg.encoding), int(msg.width), int(msg.height), int(msg.step)
    need = height * step
    if len(data) < need:
        raise TopicError(
            f"{where}: an Image has {len(data)} data bytes, less than height*step = {need}; the log is corrupt"
        )
    return encoding, width, height, step, data[:need]


def binary_array(values: Sequence[Any], typ: Any) -> Any:
    """A binary Arrow array of byte strings / uint8 arrays (None: null), copied once (what ``pa.array``
    makes of the bytes)."""
    import pyarrow as pa

    if all(v is None for v in values):
        return pa.nulls(len(values), typ)
    parts = [np.zeros(0, dtype=np.uint8) if v is None else
             np.frombuffer(v, dtype=np.uint8) if not isinstance(v, np.ndarray) else v.reshape(-1) for v in values]
    lengths = np.fromiter((len(v) for v in parts), dtype=np.int64, count=len(parts))
    if not pa.types.is_binary(typ) or int(lengths.sum()) >= 2**31 - 1:  # int32 offsets: let Arrow decide
        return pa.array([v.tobytes() if isinstance(v, np.ndarray) else v for v in values], type=typ)
    offsets = np.zeros(len(parts) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.concatenate(parts) if parts else np.zeros(0, dtype=np.uint8)
    nulls = [v is None for v in values]
    validity = pa.array([not n for n in nulls], type=pa.bool_()).buffers()[1] if any(nulls) else None
    return pa.Array.from_buffers(typ, len(parts), [validity, pa.py_buffer(offsets), pa.py_buffer(flat)],
                                 null_count=sum(nulls))


@dataclass(frozen=True)
class StreamIndex:
    """One image stream's index as ingest wrote it (``streams/<stream>.parquet`` without ``data``)."""

    stream: str
    topic: str
    log_time_ns: np.ndarray  # int64 [N]
    log_seq: np.ndarray  # int64 [N]
    stamp_ns: np.ndarray  # int64 [N]
    size: np.ndarray  # int64 [N], payload bytes
    path: Path  # the table, for messages

    @classmethod
    def read(cls, path: Path, stream: str, topic: str) -> StreamIndex:
        import pyarrow.parquet as pq

        from annotator.errors import WorkdirError

        try:
            t = pq.read_table(path, columns=["stamp_ns", "log_time_ns", "log_seq", "size"])
        except (OSError, KeyError) as err:
            raise WorkdirError(
                f"{path}: not an ingest index of this version ({err}); rerun 'annotate ingest --force'"
            ) from err

        def col(name: str) -> np.ndarray:
            return np.asarray(t.column(name).to_numpy(zero_copy_only=False), dtype=np.int64)

        return cls(stream, topic, col("log_time_ns"), col("log_seq"), col("stamp_ns"), col("size"), path)


class LogPayloads:
    """The payloads of index rows, read from the log in log order (a context manager).

    ``get(stream, row)`` returns the payload bytes (what ingest would have stored) as a uint8 array.
    Rows are served from one forward pass over the log-time window of ``wanted`` (every row of the
    given streams when None): a message of a wanted row met on the way is kept until asked for, and a
    stream's kept rows before the row just served are dropped, so memory stays bounded for callers that
    ask in (nearly) log order; a row asked for again after it was dropped is read on its own.
    """

    def __init__(
        self,
        log: Path,
        indexes: Sequence[StreamIndex],
        wanted: dict[str, np.ndarray] | None = None,
        fingerprint: dict[str, Any] | None = None,
        extract: Any = None,
        identity: Any = None,
    ) -> None:
        from annotator.sources import open_log
        from annotator.sources.fingerprint import verify_log_unchanged

        self.log = Path(log)
        verify_log_unchanged(self.log, fingerprint, identity)
        self._extract = extract or image_payload
        self.indexes = {ix.stream: ix for ix in indexes}
        self._by_topic: dict[str, list[StreamIndex]] = {}
        for ix in indexes:
            self._by_topic.setdefault(ix.topic, []).append(ix)
        # (stream) -> {(log_time, seq): row} of the rows to keep when met
        self._want: dict[str, dict[tuple[int, int], int]] = {}
        lo, hi = None, None
        for ix in indexes:
            rows = np.arange(len(ix.log_time_ns)) if wanted is None else np.asarray(wanted.get(ix.stream, []))
            rows = np.unique(rows[(rows >= 0) & (rows < len(ix.log_time_ns))]).astype(np.int64)
            self._want[ix.stream] = {
                (int(ix.log_time_ns[r]), int(ix.log_seq[r])): int(r) for r in rows.tolist()
            }
            if len(rows):
                t = ix.log_time_ns[rows]
                lo = int(t.min()) if lo is None else min(lo, int(t.min()))
                hi = int(t.max()) + 1 if hi is None else max(hi, int(t.max()) + 1)
        self._src: Any = None
        self._it: Iterator[Any] | None = None
        self._window = (lo, hi)
        self._kept: dict[tuple[str, int], np.ndarray] = {}
        self._served: dict[str, int] = {}
        self._seq: dict[str, tuple[int, int]] = {}  # topic -> (last log time, messages at it)
        self._open = open_log

    def __enter__(self) -> LogPayloads:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._it = None
        self._kept.clear()
        if self._src is not None:
            self._src.close()
            self._src = None

    def _source(self) -> Any:
        if self._src is None:
            try:
                self._src = self._open(self.log)
            except LogError as err:
                raise LogError(f"{self.log}: cannot be read back since ingest ({err}); rerun 'annotate ingest --force'") from err
        return self._src

    def _changed(self, what: str) -> LogError:
        return LogError(
            f"{self.log}: changed since ingest ({what}); put the original back or rerun 'annotate ingest --force' "
            "and the later stages"
        )

    def _messages(self, topics: list[str], lo: int | None, hi: int | None) -> Iterator[tuple[str, int, int, Any]]:
        """(topic, log time, seq, message) of ``topics`` in [lo, hi), in log order."""
        seq: dict[str, tuple[int, int]] = {}
        for m in self._source().messages(topics, lo, hi):
            last, n = seq.get(m.topic, (-1, 0))
            n = n + 1 if m.log_time_ns == last else 0
            seq[m.topic] = (m.log_time_ns, n)
            yield m.topic, m.log_time_ns, n, m.msg

    def _check(self, ix: StreamIndex, row: int, msg: Any) -> np.ndarray:
        where = f"topic {ix.topic}, message {row} of stream {ix.stream}"
        data = self._extract(msg, f"{self.log}: topic {ix.topic}")[4]
        if stamp_ns(msg.header) != int(ix.stamp_ns[row]) or len(data) != int(ix.size[row]):
            raise self._changed(f"{where} differs from its index {ix.path}")
        return np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data

    def get(self, stream: str, row: int) -> np.ndarray:
        ix = self.indexes[stream]
        key = (stream, int(row))
        got = self._kept.get(key)
        if got is None:
            got = self._advance(ix, int(row))
        # a stream's rows before this one are not asked for again by an in-order reader
        prev = self._served.get(stream, -1)
        if row > prev:
            for r in [r for (s, r) in self._kept if s == stream and r < row]:
                del self._kept[(stream, r)]
            self._served[stream] = int(row)
        return got

    def _advance(self, ix: StreamIndex, row: int) -> np.ndarray:
        if not 0 <= row < len(ix.log_time_ns):
            raise self._changed(f"stream {ix.stream} has no message {row} in its index {ix.path}")
        target = (int(ix.log_time_ns[row]), int(ix.log_seq[row]))
        served = self._served.get(ix.stream, -1)
        if row >= served and self._it is None and self._window[0] is not None:
            self._it = self._messages(sorted(self._by_topic), *self._window)
        if row >= served and self._it is not None and target in self._want.get(ix.stream, {}):
            for topic, t, n, msg in self._it:
                hit: np.ndarray | None = None
                for other in self._by_topic.get(topic, ()):
                    r = self._want[other.stream].get((t, n))
                    if r is None or r < self._served.get(other.stream, -1):
                        continue
                    data = self._check(other, r, msg)
                    if other.stream == ix.stream and r == row:
                        hit = data
                    self._kept[(other.stream, r)] = data
                if hit is not None:
                    return hit
            self._it = None  # the window is spent
            raise self._changed(f"message {row} of stream {ix.stream} (log time {target[0]} ns) is missing")
        # not in the forward pass (asked for again, or not announced): read it alone
        for _topic, t, n, msg in self._messages([ix.topic], target[0], target[0] + 1):
            if (t, n) == target:
                return self._check(ix, row, msg)
        raise self._changed(f"message {row} of stream {ix.stream} (log time {target[0]} ns) is missing")

    def column(self, stream: str, rows: np.ndarray) -> Any:
        """A binary Arrow array of the payloads of ``rows`` (-1: null), copied once."""
        import pyarrow as pa

        values = [None if r < 0 else self.get(stream, int(r)) for r in np.asarray(rows).tolist()]
        return binary_array(values, pa.binary())
