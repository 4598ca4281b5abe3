"""ROS 1 bags and ROS 2 bag folders through rosbags' readers, typed by the bag's own definitions.

This is what rosbags' ``AnyReader`` does, minus its one assumption we cannot keep: AnyReader tells
ROS 1 from ROS 2 by the ``.bag`` suffix, we by the content (``open_log``). Types are registered from
the definitions embedded in the bag's connections (ROS 1 always has them; ROS 2 sqlite3 bags since
Iron); without them ROS 2 Humble's (ROS 1 Noetic's) definitions are used.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from annotator import rosmsg
from annotator.errors import LogError
from annotator.sources.base import LogSource, Message, TopicInfo, decode, merge_topic, normalize_topic


class BagSource(LogSource):
    def __init__(self, path: Path, ros1: bool) -> None:
        super().__init__(path)
        self._ros1 = ros1
        self.format = "rosbag1" if ros1 else "rosbag2"
        kind = "ROS 1 bag" if ros1 else "ROS 2 bag"
        try:
            if ros1:
                from rosbags.rosbag1 import Reader as Reader1

                self._reader: Any = Reader1(self.path)
            else:
                from rosbags.rosbag2 import Reader as Reader2

                self._reader = Reader2(self.path)
            self._reader.open()
        except Exception as err:  # rosbags raises ReaderError, but also yaml/sqlite/struct errors
            hint = "reindex it with 'rosbag reindex'" if ros1 else "check metadata.yaml and the storage files"
            raise LogError(f"{self.path}: unreadable {kind} ({_reason(err)}); {hint}") from err
        self._store = self._typestore()
        self._topics: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
            merge_topic(self._topics, normalize_topic(conn.topic), conn.msgtype, int(conn.msgcount))
        if not ros1:
            self._check_not_empty()

    def end_time_ns(self) -> int | None:
        try:  # rosbags: one past the latest message's time
            end = int(self._reader.end_time)
        except Exception:  # noqa: BLE001 - an empty or unindexed bag has no end time
            return None
        return end - 1 if end > 0 else None

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001 - closing a half-open reader must not hide the first error
            pass

    def _typestore(self) -> Any:
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
        from rosbags.typesys.base import TypesysError

        typs: dict[str, Any] = {}
        if any(not c.msgdef.data for c in self._reader.connections):
            default = rosmsg.ros1_typestore() if self._ros1 else rosmsg.TYPESTORE
            typs.update(default.fielddefs)
        sep = "=" * 80 + "\n"
        for conn in self._reader.connections:
            fmt, data = conn.msgdef.format, conn.msgdef.data
            try:
                if fmt == MessageDefinitionFormat.MSG and data:
                    typs.update(get_types_from_msg(data, conn.msgtype))
                elif fmt == MessageDefinitionFormat.IDL and data:
                    if data.startswith(f"{sep}IDL: "):
                        for part in data.split(sep)[1:]:
                            typs.update(get_types_from_idl(part.split("\n", 1)[1]))
                    else:
                        typs.update(get_types_from_idl(data))
            except (TypesysError, ValueError, IndexError) as err:
                raise LogError(
                    f"{self.path}: topic {conn.topic}: the embedded definition of {conn.msgtype} does not parse "
                    f"({_reason(err)}); the bag is corrupt"
                ) from err
        store = get_typestore(Stores.EMPTY)
        try:
            store.register(typs)
        except TypesysError as err:
            raise LogError(f"{self.path}: inconsistent message definitions ({_reason(err)})") from err
        return store

    def _check_not_empty(self) -> None:
        """rosbags yields no messages from some storages whose metadata.yaml lists many: refuse them."""
        listed = sum(info.count for info in self._topics.values())
        if listed == 0:
            return
        for _ in self._raw(None):
            return
        raise LogError(
            f"{self.path}: the bag storage yields no messages although metadata.yaml lists {listed}; "
            "rosbags cannot read this storage (e.g. an old rosbag2 metadata version) - convert the bag with "
            "'ros2 bag convert' or re-record it"
        )

    def topics(self) -> dict[str, TopicInfo]:
        return self._topics

    def _raw(
        self, wanted: set[str] | None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[tuple[Any, int, bytes]]:
        conns = [c for c in self._reader.connections if wanted is None or normalize_topic(c.topic) in wanted]
        if wanted is not None and not conns:
            return
        try:
            yield from self._reader.messages(connections=conns, start=start_ns, stop=end_ns)
        except Exception as err:  # ReaderError, sqlite3, lz4/bz2 errors
            if isinstance(err, LogError):
                raise
            raise LogError(
                f"{self.path}: corrupt {self.format} while reading messages ({_reason(err)})"
            ) from err

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[Message]:
        from rosbags.serde import SerdeError

        wanted = self._resolve(topics)
        for conn, timestamp, raw in self._raw(wanted, start_ns, end_ns):
            topic = normalize_topic(conn.topic)
            try:
                msg, trimmed = decode(self._store, raw, conn.msgtype, ros1=self._ros1)
            except (SerdeError, KeyError) as err:
                raise LogError(
                    f"{self.path}: topic {topic}: a {conn.msgtype} message does not decode ({_reason(err)})"
                ) from err
            if trimmed:
                self._note_trimmed(topic)
            yield Message(topic, conn.msgtype, int(timestamp), msg)


def _reason(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text[:200]
