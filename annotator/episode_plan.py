"""How logs become episodes (``[episodes]`` of the pipeline, pipelines/README.md).

``plan_episodes(log, cfg)`` gives the episodes of one log as ``EpisodePlan`` s: the log, the episode id
and, for a split log, the log-time window ``[start_ns, end_ns)`` the episode covers. ``split = "none"``
(the default) does not open the log: the log is one episode named after the file. ``"topic"`` starts an
episode at each message of the marker topic; ``"gap"`` ends one where the reference camera's rgb topic
is silent for longer than ``gap_s``. The ingest stage reads each plan's window; every later stage sees
an ordinary episode. A LeRobot dataset folder is split by its own episodes (``sources.lerobot_source``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from annotator.config import PipelineConfig
from annotator.errors import LogError, TopicError


@dataclass(frozen=True)
class EpisodePlan:
    log: Path
    episode: str
    # The log-time window [start_ns, end_ns) of an episode of a split log; None: the whole log (or,
    # for end_ns, up to its end).
    start_ns: int | None = None
    end_ns: int | None = None

    @property
    def split(self) -> bool:
        return self.start_ns is not None


def episode_id(log: Path) -> str:
    """The episode id of a log: its file (or bag folder) name without the suffix."""
    return Path(Path(log).resolve().name).stem


def require_log(log: Path) -> None:
    """LogError unless ``log`` exists."""
    if not Path(log).exists():
        raise LogError(f"{log}: no such file or folder; pass an MCAP file, a ROS 1 bag or a ROS 2 bag folder")


def plan_episodes(log: Path, cfg: PipelineConfig) -> list[EpisodePlan]:
    """The episodes of ``log`` under ``cfg.episodes`` (LogError / TopicError naming the log and key)."""
    log = Path(log)
    require_log(log)
    stem = episode_id(log)
    ep = cfg.episodes
    if log.is_dir():
        from annotator.sources.lerobot_source import is_lerobot, lerobot_episodes

        if is_lerobot(log):  # one of our episodes per LeRobot episode, whatever [episodes] says
            return [EpisodePlan(log, eid, a, b) for eid, a, b in lerobot_episodes(log)]
    if ep.split == "none":
        return [EpisodePlan(log, stem)]
    from annotator.sources import normalize_topic, open_log, similar_topics

    with open_log(log) as src:
        topics = src.topics()
        if ep.split == "topic":
            topic, key = normalize_topic(ep.topic), "[episodes] topic"
        else:
            ref = cfg.align.reference
            topic, key = normalize_topic(cfg.cameras[ref].rgb), f"[cameras.{ref}] rgb"
        if topic not in topics:
            raise TopicError(
                f"{log}: topic {topic} ({key}) is not in the log ({similar_topics(topic, topics)}), so "
                f"[episodes] split = \"{ep.split}\" finds no episode; fix {key} in {cfg.source} or set "
                'split = "none"'
            )
        if topics[topic].count == 0:
            raise TopicError(
                f"{log}: topic {topic} ({key}) has no messages, so [episodes] split = \"{ep.split}\" finds no "
                f"episode; fix {key} in {cfg.source} or set split = \"none\""
            )
        stamps = sorted({m.log_time_ns for m in src.messages([topic])})
        end = src.end_time_ns()
    windows = _topic_windows(stamps, end) if ep.split == "topic" else _gap_windows(stamps, ep.gap_s)
    min_ns = int(round(ep.min_s * 1e9))
    kept = [(a, b) for a, b, length in windows if length >= min_ns]
    if not kept:
        raise LogError(
            f"{log}: [episodes] split = \"{ep.split}\" finds {len(windows)} piece(s), none of at least "
            f"min_s = {ep.min_s:g} s; check [episodes] in {cfg.source}"
        )
    return [EpisodePlan(log, f"{stem}_{k:03d}", a, b) for k, (a, b) in enumerate(kept)]


def _topic_windows(starts: list[int], end: int | None) -> list[tuple[int, int | None, int]]:
    """(start, end, length) from each marker to the next; the last one to the end of the log."""
    out: list[tuple[int, int | None, int]] = []
    for a, b in zip(starts, [*starts[1:], None], strict=True):
        if b is not None:
            out.append((a, b, b - a))
        else:  # the last one: to the end of the log (of unknown length when the log does not say)
            out.append((a, None, end + 1 - a if end is not None else 2**62))
    return out


def _gap_windows(stamps: list[int], gap_s: float) -> list[tuple[int, int | None, int]]:
    """(start, end, length) of each run of camera frames without a silence longer than ``gap_s``; the
    window reaches ``min(gap_s / 2, 1 s)`` past the first and last frame (the joint samples around them)."""
    gap = int(round(gap_s * 1e9))
    margin = min(gap // 2, 1_000_000_000)
    runs: list[list[int]] = []
    for t in stamps:
        if runs and t - runs[-1][-1] <= gap:
            runs[-1].append(t)
        else:
            runs.append([t])
    return [(r[0] - margin, r[-1] + margin, r[-1] - r[0]) for r in runs]
