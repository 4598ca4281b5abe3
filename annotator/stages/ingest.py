"""The ingest stage: one episode of a log -> per-stream Parquet tables, camera_info, tf_static, metadata.

``ingest_logs(logs, cfg, work)`` takes each log as its episodes (``annotator.episode_plan``: the whole log,
or the ``[episodes]`` windows of a split one), reads every configured topic in one pass over the
episode's part of the log and writes ``W/episodes/<ep>/ingest/`` (docs/ARCHITECTURE.md, "The work
folder"):

- ``streams/<stream>.parquet``: ``<camera>.rgb|depth|segmentation`` (schema ``ingest_image``, payloads
  exactly as logged, never decoded; JPEG/PNG width and height read from the header bytes; only the
  payloads a later stage computes on are kept, ``payload_policy``: the others' tables index the log;
  the shard stage reads the colour and depth payloads from the log),
  ``<camera>.truth``, ``joint_state``, ``joint_command`` (``ingest_joints``), ``truth_object_poses``
  (``ingest_poses``). One row per message in log order, written in row groups as they fill (64 images,
  4096 joint or pose rows), so memory does not grow with the log's length.
- ``camera_info.json``: the first CameraInfo of each camera (else ``[cameras.X] intrinsics``).
- ``tf_static.json``: every transform of the tf_static topic (tf2_msgs/TFMessage or tf/tfMessage).
- ``metadata.json``: the episode, the log and its fingerprint (``sources.fingerprint``), its topics, the
  streams whose payloads the shard stage reads from the log, and the simulator's episode metadata.

An episode whose completion marker matches the config (sections robot, cameras, streams, episodes), the
episode's window and the log is skipped. The log is matched by its identity (``annotator.sources.digest``),
which the marker records as ``"source"``: every file's size and mtime (equal: the log is unchanged, nothing
is read) and a content digest of every byte (the sizes equal but an mtime not: the digest decides),
computed from the bytes the reader reads while ingesting. ``check_log`` is that check for a later stage
that reads the log again.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from annotator import artifacts
from annotator.config import PipelineConfig
from annotator.episode_plan import EpisodePlan, plan_episodes, require_log
from annotator.errors import GeometryError, LogError, TopicError
from annotator.ingest_streams import StreamPlan, StreamWriter, msg_field
from annotator.sources.digest import LogDigest, LogIdentity, check_unchanged, stat_identity
from annotator.sources.fingerprint import log_fingerprint
from annotator.workdir import Workdir, atomic_write_json

STAGE = "ingest"
CONFIG_SECTIONS = ("robot", "cameras", "streams", "episodes")

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
RAW_IMAGE_TYPES = ("sensor_msgs/msg/Image",)
JOINT_TYPES = ("sensor_msgs/msg/JointState",)
POSE_TYPES = ("geometry_msgs/msg/PoseArray",)
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
STRING_TYPES = ("std_msgs/msg/String",)


def payload_policy(cfg: PipelineConfig, stream: str) -> tuple[bool, bool]:
    """``(stored, from_log)`` for image stream ``stream`` (``<camera>.<kind>``): whether ingest keeps its
    payloads in its table (what the graph stage computes on: the ``[graph]`` camera's depth and
    segmentation), and whether the shard stage reads them from the log (every colour and depth stream:
    the log is read once more, in order, and each payload is written once, never copied through the
    work folder). A stream not stored is an index of the log (``sources.payloads.LogPayloads``)."""
    camera, _, kind = stream.rpartition(".")
    return camera == cfg.graph.camera and kind in ("depth", "segmentation"), kind in ("rgb", "depth")


def recorded_source(work: Workdir, episode: str) -> LogIdentity | None:
    """The log identity (content digest, file sizes and mtimes) the ingest marker of ``episode`` records."""
    rec = work.done_record(episode, STAGE)
    return LogIdentity.from_json(rec.get("source")) if rec else None


def check_log(work: Workdir, episode: str, log: Path) -> None:
    """For a stage that reads the log again: ``LogError`` unless ``log`` is the content ingest read."""
    check_unchanged(Path(log), recorded_source(work, episode), episode)


def _digest_cache(work: Workdir, log: Path) -> Path:
    key = hashlib.sha256(str(Path(log).resolve()).encode()).hexdigest()[:16]
    return work.root / "cache" / "digests" / f"{key}.json"


def _digest_of_the_same_log(work: Workdir, log: Path) -> LogIdentity | None:
    """The identity another episode of ``log`` (a split log, a LeRobot dataset) recorded, while the log's
    sizes and mtimes are the same (the fast path's trust): one full read per log, not per episode."""
    path = _digest_cache(work, log)
    if not path.is_file():
        return None
    try:
        rec = LogIdentity.from_json(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return rec if rec is not None and rec.files == stat_identity(log) else None


def _remember_digest(work: Workdir, log: Path, source: LogIdentity) -> None:
    atomic_write_json(_digest_cache(work, log), source.to_json())


def _is_current(work: Workdir, episode: str, config_hash: str, window: str, log: Path) -> bool:
    rec = work.done_record(episode, STAGE)
    if not rec or rec.get("config_hash") != config_hash:
        return False
    source = LogIdentity.from_json(rec.get("source"))
    return source is not None and rec.get("input_hash") == source.digest + window and source.matches(log)


# ----------------------------------------------------------------------------- the plan of one log


def stream_plans(cfg: PipelineConfig) -> list[StreamPlan]:
    """Every stream the pipeline configures, each a required topic of the log."""
    from annotator.sources import normalize_topic

    plans: list[StreamPlan] = []
    for cam_name, cam in cfg.cameras.items():
        for kind, accepted in (
            ("rgb", IMAGE_TYPES),
            ("depth", IMAGE_TYPES),
            ("segmentation", RAW_IMAGE_TYPES),
        ):
            topic = getattr(cam, kind)
            if topic:
                name = f"{cam_name}.{kind}"
                plans.append(
                    StreamPlan(
                        name,
                        normalize_topic(topic),
                        "image",
                        accepted,
                        f"[cameras.{cam_name}] {kind}",
                        *payload_policy(cfg, name),
                    )
                )
        if cam.truth:
            plans.append(
                StreamPlan(
                    f"{cam_name}.truth",
                    normalize_topic(cam.truth),
                    "joints",
                    JOINT_TYPES,
                    f"[cameras.{cam_name}] truth",
                )
            )
    s = cfg.streams
    for name, topic, kind, accepted in (
        ("joint_state", s.joint_state, "joints", JOINT_TYPES),
        ("joint_command", s.joint_command, "joints", JOINT_TYPES),
        ("truth_object_poses", s.truth_object_poses, "poses", POSE_TYPES),
    ):
        if topic:
            plans.append(StreamPlan(name, normalize_topic(topic), kind, accepted, f"[streams] {name}"))
    return plans


def _check_topic(
    log: Path, cfg: PipelineConfig, topics: dict[str, Any], topic: str, key: str, accepted: tuple[str, ...]
) -> None:
    """TopicError unless ``topic`` is in the log, has messages and one of the ``accepted`` types."""
    info = topics.get(topic)
    if info is None:
        from annotator.sources import similar_topics

        hint = similar_topics(topic, topics, accepted)
        raise TopicError(f"{log}: topic {topic} ({key}) is not in the log ({hint}); fix {key} in {cfg.source}")
    bad = [t for t in info.msgtypes if t not in accepted]
    if bad:
        raise TopicError(
            f"{log}: topic {topic} ({key}) carries {bad[0]}, expected {' or '.join(accepted)}; "
            f"point {key} in {cfg.source} at a topic of that type"
        )
    if info.count == 0:
        raise TopicError(
            f"{log}: topic {topic} ({key}) has no messages; record it or fix {key} in {cfg.source}"
        )


# ----------------------------------------------------------------------------- side files


def camera_record(msg: Any, topic: str) -> dict[str, Any]:
    K = [float(x) for x in np.asarray(msg_field(msg, "k"), dtype=np.float64).reshape(-1)]
    D = [float(x) for x in np.asarray(msg_field(msg, "d"), dtype=np.float64).reshape(-1)]
    return {
        "width": int(msg.width),
        "height": int(msg.height),
        "K": K,
        "D": D,
        "distortion_model": str(msg.distortion_model),
        "frame_id": str(msg.header.frame_id),
        "source": topic,
    }


def _usable_K(K: list[float]) -> bool:
    return len(K) == 9 and K[0] > 0 and K[4] > 0


def tf_records(msg: Any) -> list[dict[str, Any]]:
    out = []
    for ts in msg.transforms:
        t, q = ts.transform.translation, ts.transform.rotation
        out.append(
            {
                "parent": str(ts.header.frame_id).lstrip("/"),
                "child": str(ts.child_frame_id).lstrip("/"),
                "translation": [float(t.x), float(t.y), float(t.z)],
                "rotation_xyzw": [float(q.x), float(q.y), float(q.z), float(q.w)],
            }
        )
    return out


def _parse_metadata_json(text: str, where: str) -> dict[str, Any]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise TopicError(f"{where}: the episode metadata is not JSON ({err.msg} at {err.pos})") from err
    if not isinstance(data, dict):
        raise TopicError(f"{where}: the episode metadata is JSON but not an object")
    return data


def _metadata_from_record(record: dict[str, str], where: str) -> dict[str, Any]:
    """An MCAP metadata record as episode metadata: ``{"json": "<object>"}`` or one JSON value per key."""
    if set(record) == {"json"}:
        return _parse_metadata_json(record["json"], where)
    out: dict[str, Any] = {}
    for k, v in record.items():
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


# ----------------------------------------------------------------------------- the stage


@dataclass
class _Episode:
    log: Path
    episode: str
    writers: dict[str, StreamWriter] = field(default_factory=dict)


def ingest_logs(
    logs: Sequence[Path | EpisodePlan], cfg: PipelineConfig, work: Workdir
) -> Iterator[tuple[str, dict[str, Any]]]:
    """Ingest each log as its episodes (``[episodes]``: one, id = file or folder stem, unless split), or
    each given ``EpisodePlan``; yield ``(episode, stats)``.

    Stats carry ``skipped: True`` when the episode's marker was current and nothing was read.
    """
    work.save_pipeline(cfg)
    config_hash = cfg.section_hash(*CONFIG_SECTIONS)
    seen: dict[str, Path] = {}
    for item in logs:
        plans = [item] if isinstance(item, EpisodePlan) else plan_episodes(Path(item), cfg)
        for plan in plans:
            log, ep = Path(plan.log), plan.episode
            if ep in seen:
                raise LogError(
                    f"{log}: episode id '{ep}' is also the id of an episode of {seen[ep]}; give the logs "
                    "different names"
                )
            seen[ep] = log
            require_log(log)  # a plan given as such may name a log that is gone since
            window = f":{plan.start_ns}-{plan.end_ns}" if plan.split else ""
            if _is_current(work, ep, config_hash, window, log):
                _follow_moved_log(work, ep, log)
                rec = work.done_record(ep, STAGE) or {}
                yield ep, {**rec.get("stats", {}), "skipped": True}
                continue
            source = _digest_of_the_same_log(work, log)  # another episode of this log computed it
            if source is None:
                digest = LogDigest(log)  # fed by the reader's own reads; the rest read at the end
                stats = ingest_one(plan, cfg, work, digest)
                source = LogIdentity(digest.hexdigest(), digest.identity)
                _remember_digest(work, log, source)
            else:
                stats = ingest_one(plan, cfg, work)
            work.mark_done(ep, STAGE, config_hash=config_hash, input_hash=source.digest + window, stats=stats,
                           source=source.to_json())
            yield ep, {**stats, "skipped": False}


def _follow_moved_log(work: Workdir, episode: str, log: Path) -> None:
    """A current episode whose log was given from a new place (moved or copied, the same content by
    its identity, ``sources.digest``): its metadata names the new place, so the stages that read payloads from the log find
    it. Nothing else changes (the marker, and so every later stage, stays current)."""
    path = work.stage_dir(episode, STAGE) / artifacts.METADATA_FILE
    md = artifacts.read_optional_json(path, None)
    here = str(Path(log).resolve())
    if not isinstance(md, dict) or md.get("source_log") in (None, here):
        return
    md["source_log"] = here
    md[artifacts.SOURCE_FINGERPRINT_KEY] = log_fingerprint(Path(log))
    atomic_write_json(path, md)


def ingest_one(
    plan: EpisodePlan, cfg: PipelineConfig, work: Workdir, digest: LogDigest | None = None
) -> dict[str, Any]:
    """Read one episode (its log, or its window of a split log) into ``W/episodes/<episode>/ingest``
    (atomically); return the stats. With ``digest``, the bytes read feed the log's content digest."""
    from annotator.sources import normalize_topic, open_log

    log, episode = Path(plan.log), plan.episode
    window = (plan.start_ns, plan.end_ns) if plan.split else None

    with open_log(log, digest) as src:
        topics = src.topics()
        plans = stream_plans(cfg)
        for p in plans:
            _check_topic(log, cfg, topics, p.topic, p.key, p.accepted)

        # the side topics: CameraInfo, tf_static, episode metadata
        info_topics: dict[str, list[str]] = {}  # topic -> cameras
        cameras: dict[str, dict[str, Any]] = {}
        for cam_name, cam in cfg.cameras.items():
            topic = normalize_topic(cam.info) if cam.info else ""
            if topic and topic in topics and topics[topic].count > 0:
                _check_topic(log, cfg, topics, topic, f"[cameras.{cam_name}] info", INFO_TYPES)
                info_topics.setdefault(topic, []).append(cam_name)
            elif not cam.intrinsics:
                why = f"its info topic {topic} is not in the log" if topic else "no info topic is configured"
                raise GeometryError(
                    f"{log}: camera '{cam_name}' has no CameraInfo ({why}); add [cameras.{cam_name}] "
                    f'info = "<CameraInfo topic>" or intrinsics = [fx, fy, cx, cy] to {cfg.source}'
                )
        for cam_name, cam in cfg.cameras.items():  # a depth stream's own CameraInfo: "<camera>.depth"
            if cam.depth_info:
                topic = normalize_topic(cam.depth_info)
                _check_topic(log, cfg, topics, topic, f"[cameras.{cam_name}] depth_info", INFO_TYPES)
                info_topics.setdefault(topic, []).append(f"{cam_name}.{artifacts.DEPTH_INFO_SUFFIX}")
        tf_topic = normalize_topic(cfg.streams.tf_static) if cfg.streams.tf_static else ""
        if tf_topic and tf_topic in topics and topics[tf_topic].count > 0:
            _check_topic(log, cfg, topics, tf_topic, "[streams] tf_static", TF_TYPES)
        else:
            tf_topic = ""
        md_topic = normalize_topic(cfg.streams.metadata) if cfg.streams.metadata else ""
        if md_topic and md_topic in topics and topics[md_topic].count > 0:
            _check_topic(log, cfg, topics, md_topic, "[streams] metadata", STRING_TYPES)
        else:
            md_topic = ""
        _check_graph_camera_mount(src, cfg, tf_topic, log)

        by_topic: dict[str, list[StreamWriter]] = {}
        tf: dict[tuple[str, str], dict[str, Any]] = {}
        sim: dict[str, Any] = {}
        first_image_size: dict[str, tuple[int, int]] = {}
        with work.stage_output(episode, STAGE) as tmp:
            (tmp / artifacts.STREAMS_DIR).mkdir()
            writers = [StreamWriter(p, tmp / artifacts.STREAMS_DIR / f"{p.name}.parquet") for p in plans]
            for w in writers:
                by_topic.setdefault(w.plan.topic, []).append(w)
            wanted = set(by_topic) | set(info_topics) | ({tf_topic} - {""}) | ({md_topic} - {""})
            first_time: int | None = None
            last_time = 0
            # A split log's episode: its window of the streams; tf_static and the metadata of the whole log
            # (latched once, usually at its start). One pass otherwise.
            latched = ({tf_topic, md_topic} - {""}) if window else set()
            passes = [(sorted(latched), None, None), (sorted(wanted - latched), *window)] if window else [
                (sorted(wanted), None, None)
            ]
            messages = (m for topics_, a, b in passes if topics_ for m in src.messages(topics_, a, b))
            for m in messages:
                if m.topic not in latched:
                    first_time = m.log_time_ns if first_time is None else first_time
                    last_time = m.log_time_ns
                for w in by_topic.get(m.topic, ()):
                    w.add(log, m.log_time_ns, m.msg)
                    if (
                        w.plan.kind == "image"
                        and w.plan.name.endswith(".rgb")
                        and w.plan.name not in first_image_size
                    ):
                        first_image_size[w.plan.name] = (w.cols["width"][-1], w.cols["height"][-1])
                for cam_name in info_topics.get(m.topic, ()):
                    if cam_name not in cameras:
                        cameras[cam_name] = camera_record(m.msg, m.topic)
                if m.topic == tf_topic:
                    for tr in tf_records(m.msg):
                        tf[(tr["parent"], tr["child"])] = tr
                if m.topic == md_topic and not sim:
                    sim = _parse_metadata_json(str(m.msg.data), f"{log}: topic {md_topic}")
            for w in writers:
                w.close()
                if w.rows == 0 and window:
                    raise TopicError(
                        f"{log}: topic {w.plan.topic} ({w.plan.key}) has no messages in the window of episode "
                        f"'{episode}' (log time [{window[0]}, {window[1]}) ns); check [episodes] in {cfg.source}"
                    )
                if w.rows == 0:
                    raise TopicError(
                        f"{log}: topic {w.plan.topic} ({w.plan.key}) yielded no messages although the index lists "
                        f"{topics[w.plan.topic].count}; the log is damaged - re-record or repair it"
                    )

            for cam_name, cam in cfg.cameras.items():
                dinfo = cameras.get(f"{cam_name}.{artifacts.DEPTH_INFO_SUFFIX}")
                if cam.depth_info and (dinfo is None or not _usable_K(dinfo["K"])):
                    raise GeometryError(
                        f"{log}: camera '{cam_name}': the CameraInfo on {cam.depth_info} ([cameras.{cam_name}] "
                        f"depth_info) has no focal length (K = {dinfo['K'] if dinfo else []}); point depth_info at "
                        f"the depth stream's CameraInfo topic in {cfg.source}"
                    )
            # cameras without a usable CameraInfo: the configured intrinsics
            for cam_name, cam in cfg.cameras.items():
                info = cameras.get(cam_name)
                if info is not None and _usable_K(info["K"]):
                    if info["width"] == 0 or info["height"] == 0:
                        info["width"], info["height"] = first_image_size.get(f"{cam_name}.rgb", (0, 0))
                    continue
                if not cam.intrinsics:
                    raise GeometryError(
                        f"{log}: camera '{cam_name}': the CameraInfo on {cam.info} has no focal length (K = "
                        f"{info['K'] if info else []}); add [cameras.{cam_name}] intrinsics = [fx, fy, cx, cy] to "
                        f"{cfg.source}"
                    )
                fx, fy, cx, cy = cam.intrinsics
                width, height = first_image_size.get(f"{cam_name}.rgb", (0, 0))
                cameras[cam_name] = {
                    "width": width,
                    "height": height,
                    "K": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                    "D": [0.0] * 5,
                    "distortion_model": "plumb_bob",
                    "frame_id": cam.frame,
                    "source": "config",
                }
            records = src.metadata()
            if not md_topic and records.get("episode"):
                sim = _metadata_from_record(records["episode"], f"{log}: MCAP metadata 'episode'")
            atomic_write_json(tmp / artifacts.CAMERA_INFO_FILE, {c: cameras[c] for c in sorted(cameras)})
            atomic_write_json(tmp / artifacts.TF_STATIC_FILE, [tf[k] for k in sorted(tf)])
            atomic_write_json(
                tmp / artifacts.METADATA_FILE,
                {
                    "episode": episode,
                    "source_log": str(Path(log).resolve()),
                    "format": src.format,
                    "topics": {t: {"type": i.msgtype, "count": i.count} for t, i in sorted(topics.items())},
                    "sim": sim,
                    "log_metadata": records,
                    "trimmed_messages": dict(sorted(src.trimmed.items())),
                    "window_ns": list(window) if window else None,
                    artifacts.SOURCE_FINGERPRINT_KEY: log_fingerprint(log),
                    # the image streams whose payloads the shard stage reads from the log
                    artifacts.LOG_PAYLOADS_KEY: sorted(p.name for p in plans if p.kind == "image" and p.from_log),
                },
            )
        duration = (last_time - first_time) / 1e9 if first_time is not None else 0.0
        stats: dict[str, Any] = {
            "format": src.format,
            "bytes": _log_size(log),
            "seconds": round(duration, 3),
            "messages": {w.plan.name: w.rows for w in writers},
            "payload_bytes": sum(w.bytes for w in writers),
            "tf_static": len(tf),
        }
        if src.trimmed:
            stats["trimmed_messages"] = dict(sorted(src.trimmed.items()))
        return stats


def _check_graph_camera_mount(src: Any, cfg: PipelineConfig, tf_topic: str, log: Path) -> None:
    """Before the payloads are read: the graph camera's frame is a URDF link or mounted on one through
    the log's /tf_static (what the graph stage needs; a mistake found in a second, not after align)."""
    from annotator.kinematics import check_camera_frame
    from annotator.urdf import urdf_names

    g = cfg.graph.camera
    frame = cfg.cameras[g].frame
    if frame.lstrip("/") in urdf_names(cfg.robot.urdf)[0]:
        return
    tf = [tr for m in (src.messages([tf_topic]) if tf_topic else ()) for tr in tf_records(m.msg)]
    check_camera_frame(cfg.robot.urdf, cfg.robot.base_frame, tf, frame, f"[cameras.{g}] frame", log)


def _log_size(log: Path) -> int:
    p = Path(log)
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size
