"""Log readers behind one interface: ``open_log(path) -> LogSource``.

```
with open_log(path) as log:
    log.format                      # "mcap" | "rosbag1" | "rosbag2" | "lerobot"
    log.topics()                    # {"/joint_states": TopicInfo("sensor_msgs/msg/JointState", 900, ...)}
    log.metadata()                  # MCAP metadata records {name: {key: value}} ({} for bags)
    for m in log.messages(["/joint_states"]):   # log-time order, decoded rosbags objects
        m.topic, m.msgtype, m.log_time_ns, m.msg
```
The format is told from the content, never the name: MCAP by its magic ``\\x89MCAP0\\r\\n``, a ROS 1
bag by ``#ROSBAG V2.0``, a ROS 2 bag as a folder with ``metadata.yaml`` (a folder holding a single
``.mcap`` and no metadata.yaml is read as that MCAP), a LeRobot dataset (v2.x / v3.0) as a folder with a
``meta/info.json`` that has a ``codebase_version`` (``sources.lerobot_source``: one episode per LeRobot
episode).
"""

from __future__ import annotations

from pathlib import Path

from annotator.errors import LogError
from annotator.sources.base import (
    LogSource,
    Message,
    SourceFormat,
    TopicInfo,
    normalize_topic,
    similar_topics,
)
from annotator.sources.digest import LogDigest

__all__ = [
    "LogSource",
    "Message",
    "SourceFormat",
    "TopicInfo",
    "detect_format",
    "normalize_topic",
    "open_log",
    "similar_topics",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


def _sniff(path: Path) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read(16)
    except OSError as err:
        raise LogError(
            f"{path}: cannot be read ({err.strerror}); check the path and its permissions"
        ) from err


def detect_format(path: Path) -> tuple[SourceFormat, Path]:
    """``(format, path to open)`` of a log, from its content; LogError when it is not a log."""
    path = Path(path)
    if not path.exists():
        raise LogError(
            f"{path}: no such file or folder; pass an MCAP file, a ROS 1 bag or a ROS 2 bag folder"
        )
    if path.is_dir():
        from annotator.sources.lerobot_source import is_lerobot

        if is_lerobot(path):
            return "lerobot", path
        if (path / "metadata.yaml").is_file():
            return "rosbag2", path
        storages = sorted(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
        mcaps = [p for p in storages if _sniff(p).startswith(MCAP_MAGIC)]
        if len(storages) == 1 and mcaps:
            return "mcap", mcaps[0]
        if storages:
            raise LogError(
                f"{path}: a ROS 2 bag folder without metadata.yaml; recreate it with 'ros2 bag reindex {path}'"
            )
        raise LogError(
            f"{path}: a folder, but not a ROS 2 bag (no metadata.yaml, .db3 or .mcap inside) nor a LeRobot "
            "dataset (no meta/info.json)"
        )
    if path.stat().st_size == 0:
        raise LogError(f"{path}: empty file (0 bytes); the recording wrote nothing - re-record it")
    head = _sniff(path)
    if head.startswith(MCAP_MAGIC):
        return "mcap", path
    if head.startswith(ROSBAG1_MAGIC):
        return "rosbag1", path
    if head.startswith(b"#ROSBAG V1"):
        raise LogError(f"{path}: a ROS 1 bag of format 1.x; migrate it with 'rosbag fix' to V2.0")
    if head.startswith(SQLITE_MAGIC):
        raise LogError(
            f"{path}: a ROS 2 sqlite3 storage file; pass the bag folder (with metadata.yaml) instead"
        )
    raise LogError(
        f"{path}: not a log (starts with {head[:8]!r}); pass an MCAP file, a ROS 1 bag or a ROS 2 bag folder"
    )


def open_log(path: Path | str, digest: LogDigest | None = None) -> LogSource:
    """Open a log for reading (a context manager). With ``digest``, the bytes the reader reads feed the
    log's content digest (``annotator.sources.digest``)."""
    fmt, target = detect_format(Path(path))
    fd = digest.for_file(target) if digest is not None else None
    if fmt == "mcap":
        from annotator.sources.mcap_source import McapSource

        return McapSource(target, fd)
    if fmt == "lerobot":
        from annotator.sources.lerobot_source import LeRobotSource

        return LeRobotSource(target)
    from annotator.sources.bag_source import BagSource

    return BagSource(target, ros1=fmt == "rosbag1", digest=fd)
