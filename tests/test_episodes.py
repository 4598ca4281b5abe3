"""[episodes]: one long log with two demonstrations becomes two episodes, each equal to the demonstration
recorded on its own."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import pipeline_for, pipeline_text

from annotator import rosmsg
from annotator.config import PipelineConfig, load_pipeline
from annotator.driver import RunOptions, run_pipeline
from annotator.episode_plan import EpisodePlan, plan_episodes
from annotator.errors import ConfigError, LogError, TopicError
from annotator.workdir import Workdir

MARKER = "/episode_start"
PAUSE_NS = 5_000_000_000  # between the two demonstrations


def two_demo_log(src: Path, out: Path) -> tuple[Path, list[int], int]:
    """The simulated log ``src`` recorded twice in one MCAP, the second copy PAUSE_NS after the first
    (log time; the payloads, header stamps included, are the same bytes), with a std_msgs/String on
    MARKER at the start of each copy. Returns the log, the marker times and the first copy's last time."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        t0, t1 = summary.statistics.message_start_time, summary.statistics.message_end_time
        messages = [(ch.id, m.log_time, m.publish_time, m.data) for _s, ch, m in reader.iter_messages()]
        metadata = [(r.name, dict(r.metadata)) for r in reader.iter_metadata()]
    shift = t1 - t0 + PAUSE_NS
    starts = [t0, t0 + shift]
    with open(out, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        schema_ids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in sorted(summary.schemas.items())
        }
        channel_ids = {
            cid: w.register_channel(ch.topic, ch.message_encoding, schema_ids[ch.schema_id], dict(ch.metadata))
            for cid, ch in sorted(summary.channels.items())
        }
        string = "std_msgs/msg/String"
        marker = w.register_channel(
            MARKER, "cdr", w.register_schema(string, "ros2msg", rosmsg.msgdef(string).encode())
        )
        for k, start in enumerate(starts):
            data = rosmsg.serialize(rosmsg.TYPESTORE.types[string](data=f"demo {k}"), string)
            w.add_message(marker, log_time=start, data=data, publish_time=start)
            for cid, log_time, publish_time, payload in messages:
                off = k * shift
                w.add_message(channel_ids[cid], log_time=log_time + off, data=payload, publish_time=publish_time + off)
        for name, md in metadata:
            w.add_metadata(name, md)
        w.finish()
    return out, starts, t1


def with_episodes(cfg: PipelineConfig, **kw: object) -> PipelineConfig:
    return dataclasses.replace(cfg, episodes=dataclasses.replace(cfg.episodes, **kw))  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def demo_log(sim_log: Callable[..., Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[int], int]:
    return two_demo_log(sim_log(), tmp_path_factory.mktemp("episodes") / "session.mcap")


def test_plans_by_marker_topic_and_by_camera_gap(demo_log: tuple[Path, list[int], int]) -> None:
    log, starts, first_end = demo_log
    cfg = load_pipeline(pipeline_for("food_preparation"))
    assert plan_episodes(log, cfg) == [EpisodePlan(log, "session")]  # split = "none": the whole log

    by_topic = plan_episodes(log, with_episodes(cfg, split="topic", topic=MARKER))
    assert [(p.episode, p.start_ns, p.end_ns) for p in by_topic] == [
        ("session_000", starts[0], starts[1]),
        ("session_001", starts[1], None),
    ]
    by_gap = plan_episodes(log, with_episodes(cfg, split="gap", gap_s=2.0))
    assert [p.episode for p in by_gap] == ["session_000", "session_001"]
    # each window holds one copy's camera frames, with a margin for the joint samples around them
    assert starts[0] - 1_000_000_000 <= by_gap[0].start_ns < starts[0] + 100_000_000  # type: ignore[operator]
    assert first_end < by_gap[0].end_ns < starts[1]  # type: ignore[operator]
    assert starts[1] - 1_000_000_000 <= by_gap[1].start_ns < starts[1] + 100_000_000  # type: ignore[operator]
    # a gap longer than the pause: one episode
    assert [p.episode for p in plan_episodes(log, with_episodes(cfg, split="gap", gap_s=30.0))] == ["session_000"]


def test_min_s_and_a_missing_marker_topic_are_clear_errors(demo_log: tuple[Path, list[int], int]) -> None:
    log, _starts, _end = demo_log
    cfg = load_pipeline(pipeline_for("food_preparation"))
    with pytest.raises(LogError, match=r"session\.mcap: \[episodes\] split = \"topic\" finds 2 piece\(s\), none of at least min_s = 1e\+06 s"):
        plan_episodes(log, with_episodes(cfg, split="topic", topic=MARKER, min_s=1e6))
    with pytest.raises(
        TopicError, match=r"session\.mcap: topic /no_such_marker \(\[episodes\] topic\) is not in the log \(\d+ topics"
    ):
        plan_episodes(log, with_episodes(cfg, split="topic", topic="/no_such_marker"))


def test_each_episode_of_a_split_log_equals_the_demonstration_alone(
    demo_log: tuple[Path, list[int], int], staged_work: Callable[..., Path], tmp_path: Path
) -> None:
    log, starts, _end = demo_log
    cfg = with_episodes(load_pipeline(pipeline_for("food_preparation")), split="topic", topic=MARKER)
    res = run_pipeline(RunOptions(logs=(log,), work=tmp_path / "W", out=tmp_path / "S", workers=1), cfg)
    assert res.ok, res.render()
    assert [o.episode for o in res.outcomes] == ["session_000", "session_001"]
    assert res.shard_summary["episodes"] == 2

    alone = Workdir(staged_work("cot"))
    (ep_alone,) = alone.episodes()
    want_graph = pq.read_table(alone.stage_dir(ep_alone, "graph") / "graph.parquet")
    want_cot = pq.read_table(alone.stage_dir(ep_alone, "cot") / "cot.parquet")
    work = Workdir(tmp_path / "W")
    for k, ep in enumerate(("session_000", "session_001")):
        md = pq.read_table(work.stage_dir(ep, "align") / "frames.parquet").num_rows
        assert md == want_graph.num_rows
        assert pq.read_table(work.stage_dir(ep, "graph") / "graph.parquet").equals(want_graph)
        got_cot = pq.read_table(work.stage_dir(ep, "cot") / "cot.parquet")
        # the same reasoning; the template's phrasings (scene, feedback) are seeded by the episode id
        worded = {"episode", "scene", "feedback"}
        for g, w in zip(got_cot.column("json").to_pylist(), want_cot.column("json").to_pylist(), strict=True):
            g, w = json.loads(g), json.loads(w)
            assert {k: v for k, v in g.items() if k not in worded} == {k: v for k, v in w.items() if k not in worded}
            assert g["episode"] == ep
        meta = json.loads((work.stage_dir(ep, "ingest") / "metadata.json").read_text())
        assert meta["window_ns"] == [starts[k], starts[1] if k == 0 else None]

    # the other rule gives the same episodes' graphs
    gap = with_episodes(load_pipeline(pipeline_for("food_preparation")), split="gap", gap_s=2.0)
    res = run_pipeline(RunOptions(logs=(log,), work=tmp_path / "WG", out=tmp_path / "SG", workers=1), gap)
    assert res.ok, res.render()
    for ep in ("session_000", "session_001"):
        got = pq.read_table(Workdir(tmp_path / "WG").stage_dir(ep, "graph") / "graph.parquet")
        assert got.equals(want_graph)


def test_a_log_without_the_marker_fails_alone(
    demo_log: tuple[Path, list[int], int], sim_log: Callable[..., Path], tmp_path: Path
) -> None:
    log, _starts, _end = demo_log
    cfg = with_episodes(load_pipeline(pipeline_for("food_preparation")), split="topic", topic=MARKER)
    plain = sim_log()  # no marker topic
    res = run_pipeline(RunOptions(logs=(log, plain), work=tmp_path / "W", out=tmp_path / "S", workers=1), cfg)
    assert not res.ok
    by = {o.episode: o for o in res.outcomes}
    assert by["session_000"].ok and by["session_001"].ok
    bad = by[plain.stem]
    assert bad.stages == {"ingest": "failed"} and f"topic {MARKER} ([episodes] topic) is not in the log" in bad.reason
    assert res.shard_summary["episodes"] == 2  # built from the complete episodes


def test_a_marker_split_needs_its_topic(tmp_path: Path) -> None:
    p = tmp_path / "p.toml"
    p.write_text(pipeline_text() + '\n[episodes]\nsplit = "topic"\n')
    with pytest.raises(ConfigError, match=r"\[episodes\] topic: split = \"topic\" needs the marker topic"):
        load_pipeline(p)


@pytest.mark.parametrize("fmt", ["mcap", "rosbag1", "rosbag2"])
def test_every_reader_reads_a_log_time_window(sim_log: Callable[..., Path], fmt: str) -> None:
    """The window an episode of a split log is read in: [start, end) of log time, in every format."""
    from annotator.sources import open_log

    with open_log(sim_log(fmt=fmt)) as src:
        times = [m.log_time_ns for m in src.messages(["/joint_states"])]
        a, b = times[100], times[400]
        got = [m.log_time_ns for m in src.messages(["/joint_states"], a, b)]
        tail = [m.log_time_ns for m in src.messages(["/joint_states"], b, None)]
        end = src.end_time_ns()
    assert got == [t for t in times if a <= t < b] and len(got) == 300
    assert tail == times[400:]
    assert end is not None and end >= times[-1]
