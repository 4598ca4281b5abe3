"""``annotate inspect``: what a log holds, read the way ingest reads it, before any pipeline exists.

``survey_log(path)`` reads every message of a log once (through ``annotator.sources``, so every log
the pipeline reads, quirks included) and keeps, per topic: message type, count, rate (log time),
first and last header stamp and log time, the median header-minus-log-time offset, the frame id, the
image size and encoding (first message), a CameraInfo's size and focal length, a JointState's names
(and the joints that only ever repeat another's position: mimics), and tf's parent/child pairs.
``render(survey)`` is the text ``annotate inspect`` prints; ``annotator.pipeline_draft`` turns
surveys into a pipeline TOML.

Times are int64 nanoseconds; printed as seconds. ``offset`` = header stamp - log time (median over the
messages with a non-zero stamp): 0 for a recorder stamping on receipt, seconds for a clock mismatch.
"""

from __future__ import annotations

from array import array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from annotator.sources import open_log

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
JOINT_TYPE = "sensor_msgs/msg/JointState"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
STRING_TYPE = "std_msgs/msg/String"
# JointState samples kept per topic to tell mimic joints (exact repeats of another joint).
MIMIC_SAMPLES = 2000


@dataclass(frozen=True)
class TopicSurvey:
    topic: str
    msgtype: str
    # Messages as the log's index lists them, and as read.
    count: int
    read: int = 0
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    # Header stamps (None: the type has no header; 0 stamps are kept: some drivers write them).
    first_stamp_ns: int | None = None
    last_stamp_ns: int | None = None
    # Median header stamp - log time over the messages with a non-zero stamp.
    offset_ns: int | None = None
    frame_id: str = ""
    # Images: "640x480 rgb8", "jpeg 320x240"; CameraInfo: "640x480 fx=604.1".
    image: str = ""
    width: int = 0
    height: int = 0
    encoding: str = ""
    # JointState: the first message's names, and (mimic, of) pairs that only repeat another joint.
    joint_names: tuple[str, ...] = ()
    repeats: tuple[tuple[str, str], ...] = ()
    # tf: (parent, child) pairs seen.
    transforms: tuple[tuple[str, str], ...] = ()
    # std_msgs/String: the first message (its first 64 kB), e.g. a simulator's JSON metadata.
    text: str = ""

    @property
    def rate_hz(self) -> float | None:
        if self.read < 2 or self.first_log_ns is None or self.last_log_ns is None:
            return None
        span = self.last_log_ns - self.first_log_ns
        return (self.read - 1) / (span / 1e9) if span > 0 else None


@dataclass(frozen=True)
class LogSurvey:
    path: Path
    format: str
    topics: tuple[TopicSurvey, ...]
    # Messages decoded only after dropping trailing bytes, per topic (e.g. RealSense images).
    trimmed: dict[str, int] = field(default_factory=dict)
    # MCAP metadata records (name -> string map).
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def by_type(self, *msgtypes: str) -> list[TopicSurvey]:
        return [t for t in self.topics if t.msgtype in msgtypes]

    def topic(self, name: str) -> TopicSurvey | None:
        return next((t for t in self.topics if t.topic == name), None)


class _Acc:
    """What is gathered about one topic while the log is read."""

    def __init__(self, topic: str, msgtype: str, count: int) -> None:
        self.topic, self.msgtype, self.count = topic, msgtype, count
        self.read = 0
        self.first_log: int | None = None
        self.last_log: int | None = None
        self.first_stamp: int | None = None
        self.last_stamp: int | None = None
        self.offsets = array("q")  # header - log time, ns (8 bytes a message)
        self.frame_id = ""
        self.image = ""
        self.size = (0, 0)
        self.encoding = ""
        self.names: tuple[str, ...] = ()
        self.positions: list[np.ndarray] = []
        self.transforms: dict[tuple[str, str], None] = {}
        self.text = ""

    def add(self, log_ns: int, msg: Any) -> None:
        first = self.read == 0
        self.read += 1
        self.first_log = log_ns if self.first_log is None else min(self.first_log, log_ns)
        self.last_log = log_ns if self.last_log is None else max(self.last_log, log_ns)
        header = getattr(msg, "header", None)
        stamp = _stamp_ns(getattr(header, "stamp", None))
        if stamp is not None:
            self.first_stamp = stamp if self.first_stamp is None else min(self.first_stamp, stamp)
            self.last_stamp = stamp if self.last_stamp is None else max(self.last_stamp, stamp)
            if stamp != 0:
                self.offsets.append(stamp - log_ns)
            if first:
                self.frame_id = str(getattr(header, "frame_id", "")).lstrip("/")
        if first:
            self._describe(msg)
        if self.msgtype == JOINT_TYPE and len(self.positions) < MIMIC_SAMPLES:
            if tuple(msg.name) == self.names:
                pos = np.asarray(msg.position, dtype=np.float64)
                if pos.shape == (len(self.names),):
                    self.positions.append(pos)
        if self.msgtype in TF_TYPES:
            for ts in msg.transforms:
                pair = (str(ts.header.frame_id).lstrip("/"), str(ts.child_frame_id).lstrip("/"))
                self.transforms.setdefault(pair, None)

    def _describe(self, msg: Any) -> None:
        if self.msgtype == "sensor_msgs/msg/Image":
            self.size = (int(msg.width), int(msg.height))
            self.encoding = str(msg.encoding)
            self.image = f"{msg.width}x{msg.height} {msg.encoding}"
        elif self.msgtype == "sensor_msgs/msg/CompressedImage":
            from annotator.ingest_streams import compressed_encoding

            data = bytes(np.asarray(msg.data, dtype=np.uint8).tobytes())
            got = compressed_encoding(str(msg.format), data)
            if got is None:
                self.encoding = str(msg.format)
                self.image = f"{msg.format} (not JPEG/PNG)"
            else:
                self.encoding, w, h = got
                self.size = (w, h)
                self.image = f"{self.encoding} {w}x{h}"
        elif self.msgtype == INFO_TYPE:
            K = np.asarray(getattr(msg, "k", getattr(msg, "K", [])), dtype=np.float64).reshape(-1)
            self.size = (int(msg.width), int(msg.height))
            fx = f" fx={K[0]:.1f}" if K.size == 9 else ""
            self.image = f"{msg.width}x{msg.height}{fx}"
        elif self.msgtype == JOINT_TYPE:
            self.names = tuple(str(n) for n in msg.name)
        elif self.msgtype == STRING_TYPE:
            self.text = str(msg.data)[:65536]

    def survey(self) -> TopicSurvey:
        return TopicSurvey(
            topic=self.topic,
            msgtype=self.msgtype,
            count=self.count,
            read=self.read,
            first_log_ns=self.first_log,
            last_log_ns=self.last_log,
            first_stamp_ns=self.first_stamp,
            last_stamp_ns=self.last_stamp,
            offset_ns=_median_low(self.offsets),
            frame_id=self.frame_id,
            image=self.image,
            width=self.size[0],
            height=self.size[1],
            encoding=self.encoding,
            joint_names=self.names,
            repeats=_repeats(self.names, self.positions),
            transforms=tuple(self.transforms),
            text=self.text,
        )


def _median_low(values: array[int]) -> int | None:
    if not values:
        return None
    arr = np.sort(np.frombuffer(values, dtype=np.int64))
    return int(arr[(len(arr) - 1) // 2])


def _stamp_ns(t: Any) -> int | None:
    """Nanoseconds of a header stamp; None where the field is not a ROS time (custom types)."""
    try:
        return int(t.sec) * 1_000_000_000 + int(getattr(t, "nanosec", getattr(t, "nsec", 0)))
    except (AttributeError, TypeError, ValueError):
        return None


def _repeats(names: tuple[str, ...], positions: list[np.ndarray]) -> tuple[tuple[str, str], ...]:
    """(joint, of): joints whose every sampled position equals an earlier joint's (and that move)."""
    if len(positions) < 2:
        return ()
    P = np.stack(positions)
    out: list[tuple[str, str]] = []
    for j in range(1, len(names)):
        if np.ptp(P[:, j]) == 0.0:
            continue  # a joint that never moves repeats every other still joint: no evidence
        for i in range(j):
            if all(names[i] != r for r, _ in out) and np.array_equal(P[:, i], P[:, j]):
                out.append((names[j], names[i]))
                break
    return tuple(out)


def survey_log(path: Path) -> LogSurvey:
    """Read the whole log once; LogError / TopicError (one line, naming the log) where it cannot be read."""
    with open_log(path) as log:
        infos = log.topics()
        acc = {t: _Acc(t, i.msgtype, i.count) for t, i in infos.items()}
        for m in log.messages():
            a = acc.get(m.topic)
            if a is None:  # pragma: no cover - a source yields only topics it listed
                a = acc[m.topic] = _Acc(m.topic, m.msgtype, 0)
            a.add(m.log_time_ns, m.msg)
        return LogSurvey(
            path=Path(path),
            format=log.format,
            topics=tuple(acc[t].survey() for t in sorted(acc)),
            trimmed=dict(log.trimmed),
            metadata=log.metadata(),
        )


# ----------------------------------------------------------------------------------- printing


def _sec(ns: int | None) -> str:
    return "-" if ns is None else f"{ns / 1e9:.3f}"


def _span(a: int | None, b: int | None) -> str:
    return "-" if a is None or b is None else f"{_sec(a)}..{_sec(b)}"


def render(s: LogSurvey) -> str:
    """The text ``annotate inspect`` prints for one log."""
    starts = [t.first_log_ns for t in s.topics if t.first_log_ns is not None]
    ends = [t.last_log_ns for t in s.topics if t.last_log_ns is not None]
    total = sum(t.read for t in s.topics)
    length = f", {(max(ends) - min(starts)) / 1e9:.1f} s" if starts and ends else ""
    lines = [f"{s.path}: {s.format}, {len(s.topics)} topics, {total} messages{length}"]
    head = ("topic", "type", "count", "rate Hz", "log time s", "header stamp s", "offset ms", "frame", "image / info")
    rows = [head]
    for t in s.topics:
        rate = t.rate_hz
        rows.append(
            (
                t.topic,
                t.msgtype,
                str(t.read) if t.read == t.count else f"{t.read} (index: {t.count})",
                "-" if rate is None else f"{rate:.2f}",
                _span(t.first_log_ns, t.last_log_ns),
                _span(t.first_stamp_ns, t.last_stamp_ns),
                "-" if t.offset_ns is None else f"{t.offset_ns / 1e6:+.1f}",
                t.frame_id or "-",
                t.image or (f"{len(t.joint_names)} joints" if t.joint_names else "-"),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    for r in rows:
        lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    for t in s.topics:
        if t.joint_names:
            lines.append(f"  {t.topic} joints: {', '.join(t.joint_names)}")
        for joint, of in t.repeats:
            lines.append(f"  {t.topic}: {joint} only repeats {of} (a mimic joint?)")
        if t.transforms:
            pairs = ", ".join(f"{p}->{c}" for p, c in t.transforms[:12])
            more = f" (+{len(t.transforms) - 12} more)" if len(t.transforms) > 12 else ""
            lines.append(f"  {t.topic} transforms: {pairs}{more}")
    for topic, n in sorted(s.trimmed.items()):
        lines.append(f"  {topic}: {n} message(s) carry bytes beyond their definition (dropped when read)")
    empty = [t.topic for t in s.topics if t.count == 0]
    if empty:
        lines.append(f"  no messages on: {', '.join(empty)}")
    return "\n".join(lines)



def survey_logs(logs: Sequence[Path]) -> Iterator[tuple[str, LogSurvey | None]]:
    """``annotate inspect``: each log's text and survey. A log that cannot be read yields its one-line
    reason (and None) and the others are still read; the first such error is raised at the end."""
    from annotator.errors import AnnotatorError

    failed: AnnotatorError | None = None
    for log in logs:
        try:
            survey = survey_log(Path(log))
        except AnnotatorError as err:
            failed = failed or err
            yield f"{log}: cannot be read: {err}", None
            continue
        yield render(survey) + "\n", survey
    if failed is not None:
        raise failed
