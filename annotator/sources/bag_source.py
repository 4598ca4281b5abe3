"""ROS 1 bags and ROS 2 bag folders through rosbags' readers, typed by the bag's own definitions.

This is what rosbags' ``AnyReader`` does, minus its one assumption we cannot keep: AnyReader tells
ROS 1 from ROS 2 by the ``.bag`` suffix, we by the content (``open_log``). Types are registered from
the definitions embedded in the bag's connections (ROS 1 always has them; ROS 2 sqlite3 bags since
Iron); without them ROS 2 Humble's (ROS 1 Noetic's) definitions are used, and so they are for types
an embedded definition references without defining (``rosmsg.complete_types``: pre-Fuerte bags embed
``roslib/Header``). A message that decodes under its embedded definition only by leaving bytes over
is decoded with the distribution's definition when that one fits exactly (test fixtures embed
truncated definitions).

Messages of a ROS 2 bag folder are read storage by storage, pairing each storage's connections with
metadata.yaml's by topic and type: rosbags also compares the QoS profiles, which metadata version 4
spells differently from its storages (0 against the maximum for "no deadline"), and then yields
nothing. Per-message compression (mode 'message') is undone here.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from annotator import rosmsg
from annotator.errors import LogError
from annotator.sources.base import (
    LogSource,
    Message,
    TopicInfo,
    decode,
    decompress_message,
    merge_topic,
    normalize_topic,
)
from annotator.sources.digest import DigestingFile, FileDigest


class BagSource(LogSource):
    def __init__(self, path: Path, ros1: bool, digest: FileDigest | None = None) -> None:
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
            if ros1 and digest is not None and getattr(self._reader, "bio", None) is not None:
                # the chunk reads feed the content digest (what open() read is read again at the end)
                self._reader.bio = DigestingFile(self._reader.bio, digest)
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
            typs.update((rosmsg.ros1_typestore() if self._ros1 else rosmsg.TYPESTORE).fielddefs)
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
        default = rosmsg.ros1_typestore() if self._ros1 else rosmsg.TYPESTORE
        typs = rosmsg.complete_types(typs, default)
        # types whose embedded definition differs from the distribution's: a second try on leftovers
        self._alt = {name for name, fd in typs.items() if name in default.fielddefs and default.fielddefs[name] != fd}
        self._default = default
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
        if not conns:
            return
        try:
            if self._ros1:
                yield from self._reader.messages(connections=conns, start=start_ns, stop=end_ns)
            else:
                yield from self._raw2(conns, start_ns, end_ns)
        except Exception as err:  # ReaderError, sqlite3, lz4/bz2 errors
            if isinstance(err, LogError):
                raise
            raise LogError(
                f"{self.path}: corrupt {self.format} while reading messages ({_reason(err)})"
            ) from err

    def _raw2(self, conns: list[Any], start_ns: int | None, end_ns: int | None) -> Iterator[tuple[Any, int, bytes]]:
        """rosbags' DirectoryReader.messages, pairing connections by topic and type only."""
        folder = self._reader.storage
        storages = getattr(folder, "storages", None)
        if storages is None:  # not a folder reader: nothing to pair
            yield from self._reader.messages(connections=conns, start=start_ns, stop=end_ns)
            return
        per_message = (folder.metadata.compression_mode or "") == "message"
        ours = {(c.topic, c.msgtype): c for c in conns}
        for storage in storages:
            pairs = {x.id: ours[(x.topic, x.msgtype)] for x in storage.connections if (x.topic, x.msgtype) in ours}
            wanted = [x for x in storage.connections if x.id in pairs]
            if not wanted:
                continue
            for sconn, timestamp, data in storage.messages(wanted, start_ns, end_ns):
                yield pairs[sconn.id], timestamp, bytes(decompress_message(data)) if per_message else data

    def _decode(self, raw: bytes, msgtype: str) -> tuple[Any, bool]:
        from rosbags.serde import SerdeError

        msg, trimmed = decode(self._store, raw, msgtype, ros1=self._ros1)
        if trimmed and msgtype in self._alt:
            try:
                return decode(self._default, raw, msgtype, ros1=self._ros1)[0], False
            except (SerdeError, KeyError):
                pass
        return msg, trimmed

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[Message]:
        from rosbags.serde import SerdeError

        wanted = self._resolve(topics)
        for conn, timestamp, raw in self._raw(wanted, start_ns, end_ns):
            topic = normalize_topic(conn.topic)
            msgtype = rosmsg.normalize_msgtype(conn.msgtype)
            try:
                msg, trimmed = self._decode(raw, msgtype)
            except KeyError as err:
                raise LogError(
                    f"{self.path}: topic {topic}: a {msgtype} message does not decode (its definition uses "
                    f"{err.args[0]}, which neither the bag nor ROS {'Noetic' if self._ros1 else 'Humble'} "
                    "defines); the bag's connection header is incomplete"
                ) from err
            except SerdeError as err:
                raise LogError(
                    f"{self.path}: topic {topic}: a {msgtype} message does not decode ({_reason(err)}); "
                    "its data does not match the bag's message definition"
                ) from err
            if trimmed:
                self._note_trimmed(topic)
            yield Message(topic, msgtype, int(timestamp), msg)


def _reason(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text[:200]
