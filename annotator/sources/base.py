"""The one log-reader interface: ``LogSource`` with ``topics()``, ``metadata()`` and ``messages()``.

Topic names are normalised to start with ``/`` (ROS 2 ``ros2 bag record`` writes them with one, some
tools without); several connections of one topic are merged. Messages come in log-time order as
decoded rosbags message objects (ROS 1 bags give ROS 1 field names: ``CameraInfo.K``, ``Header.seq``).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from annotator.errors import LogError
from annotator.rosmsg import normalize_msgtype

SourceFormat = Literal["mcap", "rosbag1", "rosbag2", "lerobot"]

ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


def normalize_topic(topic: str) -> str:
    """``joint_states`` and ``/joint_states`` name the same topic; trailing slashes are dropped."""
    t = topic.strip()
    t = "/" + t.lstrip("/")
    return t.rstrip("/") if len(t) > 1 else t


@dataclass(frozen=True)
class TopicInfo:
    # The message type, e.g. "sensor_msgs/msg/JointState" (the first connection's when they differ).
    msgtype: str
    # Messages on the topic (summed over its connections), as the log's index reports them.
    count: int
    # Every message type seen on the topic's connections (one entry unless the log mixes types).
    msgtypes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Message:
    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


class LogSource:
    """A readable log. Use as a context manager; ``open_log`` picks the subclass from the content."""

    format: SourceFormat

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        # Messages per topic decoded only after dropping trailing bytes beyond the message (real
        # RealSense bags append 4 bytes to every Image); reported by ingest.
        self.trimmed: dict[str, int] = {}

    def topics(self) -> dict[str, TopicInfo]:
        raise NotImplementedError

    def metadata(self) -> dict[str, dict[str, str]]:
        """MCAP metadata records (name -> string map); bags have none."""
        return {}

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[Message]:
        """Decoded messages of ``topics`` (all when None) in log-time order; with ``start_ns`` /
        ``end_ns``, only those with ``start_ns <= log time < end_ns``."""
        raise NotImplementedError

    def end_time_ns(self) -> int | None:
        """The log time of the log's last message, when its index says; else None."""
        return None

    def close(self) -> None:
        """Release the file."""

    def __enter__(self) -> LogSource:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ----------------------------------------------------------------------------- helpers
    def _resolve(self, topics: Iterable[str] | None) -> set[str] | None:
        """The log's (normalised) names of the requested topics; unknown ones are ignored."""
        if topics is None:
            return None
        return {normalize_topic(t) for t in topics}

    def _note_trimmed(self, topic: str) -> None:
        self.trimmed[topic] = self.trimmed.get(topic, 0) + 1


def similar_topics(topic: str, topics: dict[str, TopicInfo], accepted: tuple[str, ...] = ()) -> str:
    """The hint for a topic missing from a log: the closest names among topics of an ``accepted`` type
    (any type when empty), or, where no name is close, the topics of that type; says so when the log
    has none of that type."""
    import difflib

    fits = sorted(t for t, i in topics.items() if not accepted or any(m in accepted for m in i.msgtypes))
    close = difflib.get_close_matches(normalize_topic(topic), fits, n=3, cutoff=0.5)
    kind = " or ".join(accepted) if accepted else ""
    if close:
        return f"similar{' ' + kind if kind else ''} topics: {', '.join(close)}"
    if accepted and fits:
        more = f" (+{len(fits) - 3} more)" if len(fits) > 3 else ""
        return f"{kind} topics in the log: {', '.join(fits[:3])}{more}"
    if accepted:
        return f"the log has no {kind} topic among its {len(topics)}"
    return f"{len(topics)} topics in the log"


def merge_topic(infos: dict[str, TopicInfo], topic: str, msgtype: str, count: int) -> None:
    """Add one connection to ``infos`` (merging connections of one topic); ``pkg/Type`` is read as
    ``pkg/msg/Type``."""
    msgtype = normalize_msgtype(msgtype) if msgtype else msgtype
    old = infos.get(topic)
    if old is None:
        infos[topic] = TopicInfo(msgtype, count, (msgtype,))
        return
    types = old.msgtypes if msgtype in old.msgtypes else (*old.msgtypes, msgtype)
    infos[topic] = TopicInfo(old.msgtype, old.count + count, types)


def decompress_message(data: bytes | memoryview) -> bytes | memoryview:
    """A ROS 2 payload as CDR: one compressed per message (rosbag2's compression mode 'message', read
    without its metadata.yaml) is a zstd frame, which no CDR payload can be (those start 00 0x)."""
    if bytes(data[:4]) != ZSTD_MAGIC:
        return data
    import zstandard

    try:
        return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
    except zstandard.ZstdError as err:
        from rosbags.serde import SerdeError

        raise SerdeError(f"a per-message zstd frame does not decompress ({err})") from err


def decode(store: Any, data: bytes | memoryview, msgtype: str, ros1: bool) -> tuple[Any, bool]:
    """Decode with a rosbags typestore; tolerate bytes after the end of the message.

    Returns ``(message, trimmed)``; ``trimmed`` is True when trailing bytes were dropped. Anything else
    that does not decode raises rosbags' ``SerdeError``. A per-message zstd frame (ROS 2) is
    decompressed first.
    """
    from rosbags.serde import SerdeError

    if not ros1:
        data = decompress_message(data)

    try:
        if ros1:
            return store.deserialize_ros1(data, msgtype), False
        return store.deserialize_cdr(data, msgtype), False
    except SerdeError as err:
        if "size mismatch" not in str(err):
            raise
    msgdef = store.get_msgdef(msgtype)
    try:
        if ros1:
            msg, pos = msgdef.deserialize_ros1(data, 0, msgdef.cls, store)
            ok = pos <= len(data)
        else:
            little = bool(data[1])
            func = msgdef.deserialize_cdr_le if little else msgdef.deserialize_cdr_be
            msg, pos = func(data[4:], 0, msgdef.cls, store)
            ok = pos + 4 <= len(data)
    except (struct.error, UnicodeDecodeError, ValueError, IndexError) as exc:
        raise SerdeError(f"Could not deserialize {msgtype!r}: {exc}") from exc
    if not ok:  # pragma: no cover - the strict decoder would have raised struct.error
        raise SerdeError(f"{msgtype!r}: message is shorter than its definition")
    return msg, True


def log_error(path: Path, what: str, hint: str) -> LogError:
    return LogError(f"{path}: {what}; {hint}")
