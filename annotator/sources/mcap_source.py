"""MCAP files (ROS 2 profile, ``cdr`` messages): mcap's raw reader + rosbags' CDR deserialiser.

The message types come from the file's own ``ros2msg``/``ros2idl`` schemas (what the recorder had);
a schema without a definition (or a type a definition references without defining) falls back to
ROS 2 Humble's; ``pkg/Type`` names are read as ``pkg/msg/Type``; payloads compressed one by one with
zstd (rosbag2's per-message compression, read without metadata.yaml) are decompressed. Decoding is rosbags' ``deserialize_cdr``
(about twice as fast as mcap_ros2 for JointState, and numpy arrays); a type rosbags cannot parse or
decode falls back to mcap_ros2's decoder of the embedded schema.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from annotator import rosmsg
from annotator.errors import LogError, TopicError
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

MCAP_MAGIC = b"\x89MCAP0\r\n"


class McapSource(LogSource):
    format = "mcap"

    def __init__(self, path: Path, digest: FileDigest | None = None) -> None:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        super().__init__(path)
        size = self.path.stat().st_size
        # every byte the reader reads also feeds the log's content digest (when ingest asks for it)
        self._fh: Any = DigestingFile(open(self.path, "rb"), digest)  # noqa: SIM115 - closed in close()
        try:
            head = self._fh.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise LogError(
                    f"{self.path}: not an MCAP file (bad magic); pass an MCAP, a ROS 1 bag or a ROS 2 bag folder"
                )
            self._fh.seek(max(0, size - len(MCAP_MAGIC)))
            if size < 2 * len(MCAP_MAGIC) or self._fh.read() != MCAP_MAGIC:
                raise LogError(
                    f"{self.path}: truncated MCAP (no end magic: the recording was cut off); recover it "
                    f"with 'mcap recover {self.path.name} -o fixed.mcap' and ingest that"
                )
            self._fh.seek(0)
            self._reader = make_reader(self._fh)  # type: ignore[arg-type]  # a file in all it uses
            self._summary = self._reader.get_summary()
        except LogError:
            self._fh.close()
            raise
        except (McapError, EOFError, ValueError, OSError) as err:
            self._fh.close()
            raise LogError(f"{self.path}: unreadable MCAP ({err}); check the file or re-record it") from err
        self._topics: dict[str, TopicInfo] | None = None
        self._store: Any = None
        self._fallback: dict[int, Any] = {}  # schema id -> mcap_ros2 decoder
        self._bad_schema: set[str] = set()

    def close(self) -> None:
        self._fh.close()

    # ----------------------------------------------------------------------------- summary
    def topics(self) -> dict[str, TopicInfo]:
        if self._topics is not None:
            return self._topics
        infos: dict[str, TopicInfo] = {}
        if self._summary is not None and self._summary.statistics is not None:
            counts = self._summary.statistics.channel_message_counts
            for cid, ch in sorted(self._summary.channels.items()):
                schema = self._summary.schemas.get(ch.schema_id)
                merge_topic(
                    infos, normalize_topic(ch.topic), schema.name if schema else "", counts.get(cid, 0)
                )
        else:  # no statistics: count by reading the records once
            counts2: dict[int, int] = {}
            channels: dict[int, Any] = {}
            schemas: dict[int, Any] = {}
            for schema, ch, _msg in self._iter_raw(None):
                counts2[ch.id] = counts2.get(ch.id, 0) + 1
                channels[ch.id] = ch
                if schema is not None:
                    schemas[ch.id] = schema
            for cid, ch in sorted(channels.items()):
                merge_topic(
                    infos,
                    normalize_topic(ch.topic),
                    schemas[cid].name if cid in schemas else "",
                    counts2[cid],
                )
        self._topics = infos
        return infos

    def end_time_ns(self) -> int | None:
        stats = self._summary.statistics if self._summary is not None else None
        return int(stats.message_end_time) if stats is not None and stats.message_count else None

    def metadata(self) -> dict[str, dict[str, str]]:
        from mcap.exceptions import McapError

        try:
            return {m.name: dict(m.metadata) for m in self._reader.iter_metadata()}
        except (McapError, EOFError, ValueError) as err:
            raise LogError(f"{self.path}: unreadable MCAP metadata ({err}); check the file") from err

    # ----------------------------------------------------------------------------- messages
    def _iter_raw(
        self, topics: list[str] | None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[tuple[Any, Any, Any]]:
        from mcap.exceptions import McapError

        try:
            yield from self._reader.iter_messages(
                topics=topics, starting_at=start_ns, ending_before=end_ns, log_time_order=True
            )
        except (McapError, EOFError, ValueError, KeyError) as err:
            raise LogError(
                f"{self.path}: corrupt MCAP while reading messages ({type(err).__name__}: {err}); recover it with 'mcap recover'"
            ) from err
        except Exception as err:  # zstd/lz4 decompression errors have no common base class
            if type(err).__module__.split(".")[0] in ("zstandard", "lz4", "_zstd"):
                raise LogError(
                    f"{self.path}: corrupt MCAP chunk ({err}); recover it with 'mcap recover'"
                ) from err
            raise

    def _typestore(self) -> Any:
        """One typestore of the file's embedded schemas (Humble's for schemas without a definition)."""
        if self._store is not None:
            return self._store
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
        from rosbags.typesys.base import TypesysError

        typs: dict[str, Any] = {}
        missing_defs = False
        schemas = self._summary.schemas.values() if self._summary is not None else []
        for schema in schemas:
            text = schema.data.decode("utf-8", errors="replace")
            try:
                if schema.encoding == "ros2msg" and text.strip():
                    typs.update(get_types_from_msg(text, schema.name))
                elif schema.encoding == "ros2idl" and text.strip():
                    typs.update(get_types_from_idl(text))
                elif rosmsg.normalize_msgtype(schema.name) in rosmsg.TYPESTORE.types:
                    missing_defs = True
                else:
                    self._bad_schema.add(rosmsg.normalize_msgtype(schema.name))
            except (TypesysError, ValueError, KeyError):
                self._bad_schema.add(rosmsg.normalize_msgtype(schema.name))
        if missing_defs:  # Humble's definitions under the file's own
            typs = {**rosmsg.TYPESTORE.fielddefs, **typs}
        typs = rosmsg.complete_types(typs, rosmsg.TYPESTORE)
        store = get_typestore(Stores.EMPTY)
        try:
            store.register(typs)
        except TypesysError:
            store = rosmsg.TYPESTORE
        self._store = store
        return store

    def _decode(self, schema: Any, channel: Any, topic: str, data: bytes) -> Any:
        if channel.message_encoding != "cdr":
            raise TopicError(
                f"{self.path}: topic {topic} has message encoding '{channel.message_encoding}', not ROS 2 'cdr'; "
                "only ROS 2 MCAPs are supported"
            )
        name = rosmsg.normalize_msgtype(schema.name) if schema is not None else ""
        try:
            data = bytes(decompress_message(data))
        except Exception as err:  # noqa: BLE001 - SerdeError of a broken zstd frame
            raise LogError(f"{self.path}: topic {topic}: {err}; the log is corrupt") from err
        store = self._typestore()
        if name and name not in self._bad_schema:
            if name not in store.types and name in rosmsg.TYPESTORE.types:
                store = rosmsg.TYPESTORE
            try:
                msg, trimmed = decode(store, data, name, ros1=False)
            except Exception:  # noqa: BLE001 - whatever rosbags refuses, mcap_ros2 gets a try
                self._bad_schema.add(name)
            else:
                if trimmed:
                    self._note_trimmed(topic)
                return msg
        return self._decode_fallback(schema, topic, data)

    def _decode_fallback(self, schema: Any, topic: str, data: bytes) -> Any:
        if schema is None:
            raise TopicError(f"{self.path}: topic {topic} has no schema; cannot decode it")
        dec = self._fallback.get(schema.id)
        if dec is None:
            from mcap_ros2.decoder import DecoderFactory

            dec = DecoderFactory().decoder_for("cdr", schema)
            if dec is None:
                raise TopicError(
                    f"{self.path}: topic {topic}: no decoder for schema {schema.name} ({schema.encoding})"
                )
            self._fallback[schema.id] = dec
        try:
            return dec(data)
        except Exception as err:  # mcap_ros2 raises plain exceptions on malformed data
            raise LogError(
                f"{self.path}: topic {topic}: a {schema.name} message does not decode ({err}); the log is corrupt"
            ) from err

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[Message]:
        wanted = self._resolve(topics)
        names: list[str] | None = None
        if wanted is not None:
            # the log may spell a topic without its leading slash: ask for the log's own spelling
            channels = self._summary.channels.values() if self._summary is not None else []
            names = sorted({ch.topic for ch in channels if normalize_topic(ch.topic) in wanted})
            if self._summary is None:
                names = sorted({*wanted, *(w.lstrip("/") for w in wanted)})
            if not names:
                return
        topic_of: dict[int, str] = {}  # channel id -> normalised topic
        for schema, channel, message in self._iter_raw(names, start_ns, end_ns):
            topic = topic_of.get(channel.id)
            if topic is None:
                topic = topic_of[channel.id] = normalize_topic(channel.topic)
            if wanted is not None and topic not in wanted:
                continue
            msg = self._decode(schema, channel, topic, message.data)
            yield Message(
                topic, rosmsg.normalize_msgtype(schema.name) if schema is not None else "", message.log_time, msg
            )
