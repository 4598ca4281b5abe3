"""A LeRobot dataset folder (v3.0, or v2.0 / v2.1) read as a log.

Told by its ``meta/info.json`` with a ``codebase_version``. Each LeRobot episode is one of our episodes:
``lerobot_episodes(path)`` gives their ids and log-time windows and ``episodes.plan_episodes`` returns
those, whatever ``[episodes] split`` says. Log time is virtual: episode e's frame k is at
``e * EPISODE_SPAN_NS + round(timestamp * 1e9)``. Header stamps are the dataset's ``stamp_ns`` feature
where it has one (our own exports keep the true time there), else that log time.

Topics (one message per frame, ``frame_id`` = the feature key):

- ``/<video key>`` (``observation.images.<camera>``): sensor_msgs/Image rgb8, the decoded video frame
  (PyAV); an ``image`` feature's PNG/JPEG bytes as sensor_msgs/CompressedImage.
- ``/observation.state``, ``/action`` (and any other 1-D float feature): sensor_msgs/JointState with the
  feature's ``names`` as joint names (``<key>_<i>`` where it has none).
- a 2-D ``uint16`` feature (our ``depth.<camera>``): sensor_msgs/Image 16UC1.
- ``/<video key>/camera_info``: sensor_msgs/CameraInfo, only where the dataset is one of our exports
  (``info.json`` ``graphcot.cameras``); otherwise give ``[cameras.X] intrinsics`` in the pipeline.

``metadata()`` holds ``{"episode": {"json": ...}}`` for the episode of the latest ``messages()`` window:
``{"instruction": <its LeRobot task>, "lerobot": {...}}`` (the CoT's instruction unless ``[cot]`` has one).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import LogError
from annotator.sources.base import LogSource, Message, TopicInfo

EPISODE_SPAN_NS = 10_000 * 1_000_000_000  # 10,000 s of virtual log time per episode
VECTOR_DTYPES = ("float32", "float64", "int32", "int64")


def is_lerobot(path: Path) -> bool:
    info = Path(path) / "meta" / "info.json"
    if not info.is_file():
        return False
    try:
        return "codebase_version" in json.loads(info.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        return False


@dataclass(frozen=True)
class LeRobotEpisode:
    index: int
    id: str
    length: int
    tasks: tuple[str, ...]
    # v3.0: the global row range and each video's [from, to) seconds inside its file.
    row_from: int
    row_to: int
    data_file: str
    videos: tuple[tuple[str, str, float, float], ...]  # (key, file, from_s, to_s)

    @property
    def window(self) -> tuple[int, int]:
        return self.index * EPISODE_SPAN_NS, (self.index + 1) * EPISODE_SPAN_NS


def _table(path: Path) -> Any:
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except (OSError, ValueError) as err:
        raise LogError(f"{path}: unreadable Parquet ({err}); the LeRobot dataset is damaged") from err


class LeRobotDataset:
    """The parts of a LeRobot folder we read: info, episodes, rows, videos."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        try:
            self.info: dict[str, Any] = json.loads(
                (self.root / "meta" / "info.json").read_text(encoding="utf-8")
            )
        except (OSError, json.JSONDecodeError) as err:
            raise LogError(f"{self.root}/meta/info.json: unreadable ({err}); not a LeRobot dataset") from err
        self.version = str(self.info.get("codebase_version", ""))
        if not (self.version.startswith("v3.") or self.version in ("v2.0", "v2.1")):
            raise LogError(
                f"{self.root}: LeRobot dataset version {self.version!r}; only v2.0, v2.1 and v3.0 are read"
            )
        try:
            self.fps = int(self.info["fps"])
            self.features: dict[str, dict[str, Any]] = dict(self.info["features"])
        except (KeyError, TypeError, ValueError) as err:
            raise LogError(f"{self.root}/meta/info.json: no usable 'fps' / 'features' ({err})") from err
        self.ours: dict[str, Any] = self.info.get("graphcot") or {}
        self.episodes = self._episodes()

    def _episodes(self) -> list[LeRobotEpisode]:
        stem = self.root.resolve().name
        out = []
        if self.version.startswith("v3."):
            files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise LogError(
                    f"{self.root}: no meta/episodes/chunk-*/file-*.parquet; the dataset is incomplete"
                )
            rows = [r for f in files for r in _table(f).to_pylist()]
            rows.sort(key=lambda r: int(r["episode_index"]))
            vkeys = self.video_keys
            for r in rows:
                e = int(r["episode_index"])
                data = self.info["data_path"].format(
                    chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
                )
                vids = tuple(
                    (
                        k,
                        self.info["video_path"].format(
                            video_key=k,
                            chunk_index=r[f"videos/{k}/chunk_index"],
                            file_index=r[f"videos/{k}/file_index"],
                        ),
                        float(r[f"videos/{k}/from_timestamp"]),
                        float(r[f"videos/{k}/to_timestamp"]),
                    )
                    for k in vkeys
                )
                out.append(
                    LeRobotEpisode(
                        e,
                        str(r.get("graphcot/episode") or f"{stem}_ep{e:06d}"),
                        int(r["length"]),
                        tuple(r.get("tasks") or ()),
                        int(r["dataset_from_index"]),
                        int(r["dataset_to_index"]),
                        data,
                        vids,
                    )
                )
            return out
        path = self.root / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise LogError(f"{path}: missing; the v2.x dataset is incomplete")
        rows = [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]
        chunks = int(self.info.get("chunks_size", 1000))
        for r in sorted(rows, key=lambda r: int(r["episode_index"])):
            e = int(r["episode_index"])
            data = self.info["data_path"].format(episode_chunk=e // chunks, episode_index=e)
            vids = tuple(
                (
                    k,
                    self.info["video_path"].format(episode_chunk=e // chunks, video_key=k, episode_index=e),
                    0.0,
                    int(r["length"]) / self.fps,
                )
                for k in self.video_keys
            )
            out.append(
                LeRobotEpisode(
                    e,
                    str(r.get("graphcot/episode") or f"{stem}_ep{e:06d}"),
                    int(r["length"]),
                    tuple(r.get("tasks") or ()),
                    -1,
                    -1,
                    data,
                    vids,
                )
            )
        return out

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    def rows(self, ep: LeRobotEpisode, columns: list[str]) -> dict[str, list[Any]]:
        """The episode's rows of ``columns`` (plus timestamp), in frame order."""
        import pyarrow.parquet as pq

        path = self.root / ep.data_file
        if not path.is_file():
            raise LogError(f"{path}: missing; the LeRobot dataset is incomplete")
        want = sorted({*columns, "timestamp", "frame_index", "episode_index"})
        try:
            t = pq.read_table(path, columns=want, filters=[("episode_index", "=", ep.index)])
        except (OSError, ValueError) as err:
            raise LogError(f"{path}: unreadable Parquet ({err}); the LeRobot dataset is damaged") from err
        t = t.sort_by("frame_index")
        if t.num_rows != ep.length:
            raise LogError(f"{path}: episode {ep.index} has {t.num_rows} rows, its metadata says {ep.length}")
        return {c: t[c].to_pylist() for c in want}


def _ros(msgtype: str, /, **kw: Any) -> Any:
    from annotator import rosmsg

    return rosmsg.TYPESTORE.types[msgtype](**kw)


def _header(stamp_ns: int, frame_id: str) -> Any:
    t = _ros(
        "builtin_interfaces/msg/Time",
        sec=int(stamp_ns // 1_000_000_000),
        nanosec=int(stamp_ns % 1_000_000_000),
    )
    return _ros("std_msgs/msg/Header", stamp=t, frame_id=frame_id)


class LeRobotSource(LogSource):
    format = "lerobot"

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.ds = LeRobotDataset(path)
        self._last: LeRobotEpisode | None = None
        self._topics = self._topic_kinds()

    def _topic_kinds(self) -> dict[str, tuple[str, str]]:
        """topic -> (kind, feature key)."""
        out: dict[str, tuple[str, str]] = {}
        for key, f in self.ds.features.items():
            dtype, shape = f.get("dtype"), list(f.get("shape") or [])
            if dtype == "video":
                out["/" + key] = ("video", key)
            elif dtype == "image":
                out["/" + key] = ("image", key)
            elif dtype == "uint16" and len(shape) == 2:
                out["/" + key] = ("depth", key)
            elif (
                dtype in VECTOR_DTYPES
                and len(shape) == 1
                and key not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
                and (key in ("observation.state", "action") or (dtype.startswith("float") and shape[0] > 1))
            ):
                out["/" + key] = ("joints", key)
        for name, cam in (self.ds.ours.get("cameras") or {}).items():
            key = cam.get("video") or f"observation.images.{name}"
            if "/" + key in out:
                out[f"/{key}/camera_info"] = ("info", name)
        return out

    def topics(self) -> dict[str, TopicInfo]:
        total = sum(e.length for e in self.ds.episodes)
        types = {
            "video": "sensor_msgs/msg/Image",
            "image": "sensor_msgs/msg/CompressedImage",
            "depth": "sensor_msgs/msg/Image",
            "joints": "sensor_msgs/msg/JointState",
            "info": "sensor_msgs/msg/CameraInfo",
        }
        return {t: TopicInfo(types[k], total, (types[k],)) for t, (k, _) in sorted(self._topics.items())}

    def end_time_ns(self) -> int | None:
        return self.ds.episodes[-1].window[1] - 1 if self.ds.episodes else None

    def metadata(self) -> dict[str, dict[str, str]]:
        ep = self._last
        if ep is None:
            return {}
        rec = {
            "instruction": ep.tasks[0] if ep.tasks else "",
            "lerobot": {
                "dataset": str(self.ds.root.resolve()),
                "version": self.ds.version,
                "episode_index": ep.index,
                "tasks": list(ep.tasks),
                "fps": self.ds.fps,
            },
        }
        return {"episode": {"json": json.dumps(rec, sort_keys=True)}}

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[Message]:
        wanted = sorted(
            self._topics if topics is None else (self._resolve(topics) or set()) & set(self._topics)
        )
        if not wanted:
            return
        for ep in self.ds.episodes:
            a, b = ep.window
            if (start_ns is not None and b <= start_ns) or (end_ns is not None and a >= end_ns):
                continue
            self._last = ep
            yield from self._episode_messages(ep, wanted)

    def _episode_messages(self, ep: LeRobotEpisode, wanted: list[str]) -> Iterator[Message]:
        from annotator.lerobot.video import video_frames

        kinds = {t: self._topics[t] for t in wanted}
        cols = [k for kind, k in kinds.values() if kind in ("image", "depth", "joints")]
        if "stamp_ns" in self.ds.features:
            cols.append("stamp_ns")
        rows = self.ds.rows(ep, cols)
        base = ep.window[0]
        log_times = [base + int(round(float(ts) * 1e9)) for ts in rows["timestamp"]]
        stamps = [int(s) for s in rows["stamp_ns"]] if "stamp_ns" in rows else log_times
        videos: dict[str, Iterator[tuple[int, np.ndarray]]] = {}
        for topic, (kind, key) in kinds.items():
            if kind == "video":
                vid = next(v for v in ep.videos if v[0] == key)
                videos[topic] = video_frames(self.ds.root / vid[1], vid[2], vid[3], self.ds.fps)
        infos = {t: self._camera_info(k) for t, (kind, k) in kinds.items() if kind == "info"}
        for r in range(ep.length):
            t_log, stamp = log_times[r], stamps[r]
            for topic in wanted:
                kind, key = kinds[topic]
                if kind == "video":
                    got = next(videos[topic], None)
                    if got is None or got[0] != r:
                        raise LogError(
                            f"{self.ds.root}: video {key} of episode {ep.index} lacks frame {r} "
                            f"(got {None if got is None else got[0]}); the dataset is damaged"
                        )
                    rgb = got[1]
                    msg = _ros(
                        "sensor_msgs/msg/Image",
                        header=_header(stamp, key),
                        height=rgb.shape[0],
                        width=rgb.shape[1],
                        encoding="rgb8",
                        is_bigendian=0,
                        step=rgb.shape[1] * 3,
                        data=rgb.reshape(-1),
                    )
                elif kind == "image":
                    v = rows[key][r]
                    data = v.get("bytes") if isinstance(v, dict) else v
                    if data is None:
                        raise LogError(
                            f"{self.ds.root}: image {key} of episode {ep.index} frame {r} has no bytes"
                        )
                    msg = _ros(
                        "sensor_msgs/msg/CompressedImage",
                        header=_header(stamp, key),
                        format="png",
                        data=np.frombuffer(data, dtype=np.uint8),
                    )
                elif kind == "depth":
                    d = np.asarray(rows[key][r], dtype=np.uint16)
                    msg = _ros(
                        "sensor_msgs/msg/Image",
                        header=_header(stamp, key),
                        height=d.shape[0],
                        width=d.shape[1],
                        encoding="16UC1",
                        is_bigendian=0,
                        step=d.shape[1] * 2,
                        data=d.astype("<u2").view(np.uint8).reshape(-1),
                    )
                elif kind == "joints":
                    pos = np.asarray(rows[key][r], dtype=np.float64).reshape(-1)
                    msg = _ros(
                        "sensor_msgs/msg/JointState",
                        header=_header(stamp, key),
                        name=self.joint_names(key, len(pos)),
                        position=pos,
                        velocity=np.zeros(0),
                        effort=np.zeros(0),
                    )
                else:  # camera info: once per frame, like a driver
                    msg = infos[topic](stamp)
                yield Message(topic, msg.__msgtype__, t_log, msg)

    def joint_names(self, key: str, n: int) -> list[str]:
        names = self.ds.features[key].get("names")
        if isinstance(names, dict):  # v2.0 style {"motors": [...]}
            names = next(iter(names.values()), None)
        if isinstance(names, list) and len(names) == n and all(isinstance(x, str) for x in names):
            return list(names)
        return [f"{key}_{i}" for i in range(n)]

    def _camera_info(self, name: str) -> Any:
        cam = self.ds.ours["cameras"][name]

        def make(stamp: int) -> Any:
            roi = _ros(
                "sensor_msgs/msg/RegionOfInterest",
                x_offset=0,
                y_offset=0,
                height=0,
                width=0,
                do_rectify=False,
            )
            return _ros(
                "sensor_msgs/msg/CameraInfo",
                header=_header(stamp, str(cam.get("frame", ""))),
                height=int(cam["height"]),
                width=int(cam["width"]),
                distortion_model=str(cam.get("distortion_model", "plumb_bob")),
                d=np.asarray(cam.get("D", []), dtype=np.float64),
                k=np.asarray(cam["K"], dtype=np.float64),
                r=np.eye(3).reshape(-1),
                p=np.zeros(12),
                binning_x=0,
                binning_y=0,
                roi=roi,
            )

        return make


def lerobot_episodes(path: Path) -> list[tuple[str, int, int]]:
    """(episode id, window start, window end) of each episode of the dataset at ``path``."""
    ds = LeRobotDataset(path)
    return [(e.id, *e.window) for e in ds.episodes]


def write_detections(path: Path, camera: str, out: Path) -> int:
    """Write the ``graph.detections`` of one of our exports as a precomputed-detections file
    (docs/detections.md) for ``camera``, keyed by the episode ids and header stamps this source gives;
    the number of lines written."""
    from annotator.workdir import atomic_write_bytes

    ds = LeRobotDataset(path)
    if "graph.detections" not in ds.features:
        raise LogError(f"{path}: no graph.detections feature; not a dataset exported by 'annotate export'")
    lines = []
    for ep in ds.episodes:
        rows = ds.rows(ep, ["graph.detections", *(["stamp_ns"] if "stamp_ns" in ds.features else [])])
        base = ep.window[0]
        for r in range(ep.length):
            stamp = (
                int(rows["stamp_ns"][r])
                if "stamp_ns" in rows
                else base + int(round(float(rows["timestamp"][r]) * 1e9))
            )
            dets = [
                {"label": d["label"], "score": d["score"], "bbox": d["bbox"]}
                for d in json.loads(rows["graph.detections"][r])
            ]
            lines.append(
                json.dumps(
                    {"episode": ep.id, "camera": camera, "stamp_ns": stamp, "detections": dets},
                    sort_keys=True,
                )
            )
    atomic_write_bytes(Path(out), "".join(x + "\n" for x in lines).encode())
    return len(lines)
