"""Log writers of the simulator: MCAP (ROS 2 profile), ROS 2 bags and ROS 1 bags behind one interface.

```
with open_log_writer(path, "mcap") as log:
    log.write("/joint_states", "sensor_msgs/msg/JointState", log_time_ns, rosmsg.joint_state(...))
    log.set_metadata("episode", {"json": "..."})
```
Messages are ROS 2 message objects (``annotator.rosmsg``); the ROS 1 writer converts them to their
Noetic counterparts. Formats:

- ``mcap``: one ``.mcap`` file, profile ``ros2``, ``ros2msg`` schemas (the concatenated definition),
  ``cdr`` messages, chunks compressed with ``compression`` (``zstd`` | ``lz4`` | ``none``), and one
  MCAP metadata record per ``set_metadata`` call.
- ``rosbag2``: a ROS 2 bag folder (metadata.yaml version 9) with the sqlite3 storage, the ROS 2 Humble
  default that every ROS 2 tool reads; messages uncompressed (``compression`` is ignored: JPEG does not
  compress further and per-message zstd slows every reader down).
- ``rosbag1``: a ROS 1 bag (``#ROSBAG V2.0``), chunks ``lz4`` (``zstd`` maps to lz4, which ROS 1 has
  no codec for) or ``bz2``, or uncompressed with ``none``.

Bags have no metadata records: metadata is carried by the ``/episode_metadata`` String topic (the
simulator writes it in every format); ``set_metadata`` is a no-op for bags apart from being recorded in
``LogWriter.metadata``.

A writer refuses to overwrite an existing path. Everything is written under a temporary name next to
the target and renamed into place on a clean close; on an exception nothing is left behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal

from annotator import rosmsg
from annotator.errors import LogError

LogFormat = Literal["mcap", "rosbag2", "rosbag1"]
FORMATS: tuple[str, ...] = ("mcap", "rosbag2", "rosbag1")
COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "bz2", "none")
# MCAP chunk size (bytes): 4 MB chunks let zstd see several frames of each depth/segmentation stream
# (a 7 s 320x240 sim episode: 13.2 MB with mcap's default 1 MB, 11.1 MB with 4 MB).
MCAP_CHUNK_SIZE = 4 * 1024 * 1024


class LogWriter:
    """Base class: keeps the temporary location and the rename; subclasses write one format."""

    format: str = ""

    def __init__(self, path: Path, compression: str) -> None:
        self.path = Path(path)
        self.compression = compression
        self.metadata: dict[str, dict[str, str]] = {}
        self.counts: dict[str, int] = {}
        self._types: dict[str, str] = {}
        # A private folder next to the target (same file system: the rename is atomic).
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.path.parent))
        self._tmp_target = self._tmpdir / self.path.name
        self._closed = False

    # -------------------------------------------------------------------------------- interface
    def write(self, topic: str, msgtype: str, log_time_ns: int, msg: object) -> None:
        """Append one message (a ROS 2 message object of ``msgtype``) at ``log_time_ns``."""
        if self._closed:
            raise RuntimeError(f"{self.path}: writer is closed")
        known = self._types.setdefault(topic, msgtype)
        if known != msgtype:
            raise ValueError(f"{self.path}: topic {topic} was written as {known}, not {msgtype}")
        if int(log_time_ns) < 0:
            raise ValueError(f"{self.path}: topic {topic}: negative log time {log_time_ns}")
        self._write(topic, msgtype, int(log_time_ns), msg)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def set_metadata(self, name: str, data: dict[str, str]) -> None:
        """A named string-to-string metadata record (an MCAP metadata record; kept in memory for bags)."""
        if self._closed:
            raise RuntimeError(f"{self.path}: writer is closed")
        clean = {str(k): str(v) for k, v in data.items()}
        self.metadata[name] = clean
        self._set_metadata(name, clean)

    def close(self) -> None:
        """Finish the log and move it into place."""
        if self._closed:
            return
        self._closed = True
        try:
            self._finish()
            if self.path.exists() or self.path.is_symlink():
                raise LogError(f"{self.path}: appeared while writing; refusing to overwrite it")
            os.replace(self._tmp_target, self.path)
        finally:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    def abort(self) -> None:
        """Drop everything written so far."""
        if self._closed:
            return
        self._closed = True
        try:
            self._abort()
        finally:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -------------------------------------------------------------------------------- per format
    def _write(self, topic: str, msgtype: str, log_time_ns: int, msg: object) -> None:
        raise NotImplementedError

    def _set_metadata(self, name: str, data: dict[str, str]) -> None:
        """Bags: nothing to write (the metadata topic carries it)."""

    def _finish(self) -> None:
        raise NotImplementedError

    def _abort(self) -> None:
        """Release resources; the temporary folder is removed by the caller."""


class McapLogWriter(LogWriter):
    format = "mcap"

    def __init__(self, path: Path, compression: str) -> None:
        from mcap.writer import CompressionType, Writer

        ctype = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(
            compression
        )
        if ctype is None:
            raise ValueError(f"{path}: MCAP chunk compression must be zstd, lz4 or none, got {compression!r}")
        super().__init__(path, compression)
        self._fh: IO[bytes] = open(self._tmp_target, "wb")  # noqa: SIM115 - closed in _finish/_abort
        self._writer = Writer(self._fh, compression=ctype, chunk_size=MCAP_CHUNK_SIZE)
        self._writer.start(profile="ros2", library="graphcot-annotator")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def _channel(self, topic: str, msgtype: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(msgtype)
            if sid is None:
                sid = self._writer.register_schema(
                    name=msgtype, encoding="ros2msg", data=rosmsg.msgdef(msgtype).encode()
                )
                self._schemas[msgtype] = sid
            ch = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
            self._channels[topic] = ch
        return ch

    def _write(self, topic: str, msgtype: str, log_time_ns: int, msg: object) -> None:
        ch = self._channel(topic, msgtype)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._writer.add_message(
            channel_id=ch,
            log_time=log_time_ns,
            data=rosmsg.serialize(msg, msgtype),
            publish_time=log_time_ns,
            sequence=seq,
        )

    def _set_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def _finish(self) -> None:
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()

    def _abort(self) -> None:
        self._fh.close()


class Rosbag2LogWriter(LogWriter):
    format = "rosbag2"

    def __init__(self, path: Path, compression: str) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        super().__init__(path, compression)
        self._writer = Writer(self._tmp_target, version=9, storage_plugin=StoragePlugin.SQLITE3)
        self._writer.open()
        self._conns: dict[str, Any] = {}

    def _write(self, topic: str, msgtype: str, log_time_ns: int, msg: object) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=rosmsg.TYPESTORE)
            self._conns[topic] = conn
        self._writer.write(conn, log_time_ns, rosmsg.serialize(msg, msgtype))

    def _finish(self) -> None:
        self._writer.close()

    def _abort(self) -> None:
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - the folder is being discarded anyway
            pass


class Rosbag1LogWriter(LogWriter):
    format = "rosbag1"

    def __init__(self, path: Path, compression: str) -> None:
        from rosbags.rosbag1 import Writer

        fmt = {
            "zstd": Writer.CompressionFormat.LZ4,
            "lz4": Writer.CompressionFormat.LZ4,
            "bz2": Writer.CompressionFormat.BZ2,
        }
        if compression not in fmt and compression != "none":
            raise ValueError(f"{path}: ROS 1 chunk compression must be lz4, bz2 or none, got {compression!r}")
        super().__init__(path, compression)
        self._writer = Writer(self._tmp_target)
        if compression in fmt:
            self._writer.set_compression(fmt[compression])
        self._writer.open()
        self._conns: dict[str, Any] = {}
        self._store = rosmsg.ros1_typestore()

    def _write(self, topic: str, msgtype: str, log_time_ns: int, msg: object) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self._store)
            self._conns[topic] = conn
        data = self._store.serialize_ros1(rosmsg.to_ros1(msg, msgtype), msgtype)
        self._writer.write(conn, log_time_ns, bytes(data))

    def _finish(self) -> None:
        self._writer.close()

    def _abort(self) -> None:
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - the file is being discarded anyway
            pass


_WRITERS: dict[str, type[LogWriter]] = {
    "mcap": McapLogWriter,
    "rosbag2": Rosbag2LogWriter,
    "rosbag1": Rosbag1LogWriter,
}


def open_log_writer(path: Path, fmt: LogFormat, compression: str = "zstd") -> LogWriter:
    """A writer of ``fmt`` that creates ``path`` on close; refuses a path that exists."""
    path = Path(path)
    if fmt not in _WRITERS:
        raise ValueError(f"{path}: log format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if path.exists() or path.is_symlink():
        raise LogError(
            f"{path}: already exists; refusing to overwrite it (delete it or choose another output)"
        )
    if not path.parent.is_dir():
        raise LogError(f"{path}: the folder {path.parent} does not exist")
    return _WRITERS[fmt](path, compression)
