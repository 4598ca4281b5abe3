"""Topic hints (issue #14): a missing topic's "similar" suggestions are of the key's message type, and
an absent ``[episodes] topic`` is said to be absent, not empty."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from conftest import pipeline_for

from annotator import rosmsg
from annotator.config import load_pipeline
from annotator.episode_plan import plan_episodes
from annotator.errors import TopicError
from annotator.sources import open_log, similar_topics
from annotator.stages.ingest import JOINT_TYPES


def write_interbotix_like(path: Path, empty: tuple[str, ...] = ()) -> None:
    """An MCAP shaped like the Interbotix diagnostics bag: joint states beside custom command topics."""
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start("ros2", "test")
        js = w.register_schema(
            "sensor_msgs/msg/JointState", "ros2msg", rosmsg.msgdef("sensor_msgs/msg/JointState").encode()
        )
        cmd = w.register_schema("interbotix_xs_msgs/msg/JointGroupCommand", "ros2msg", b"string name\nfloat32[] cmd\n")
        channels = {
            "/wx200/joint_states": w.register_channel("/wx200/joint_states", "cdr", js),
            "/wx200/commands/joint_group": w.register_channel("/wx200/commands/joint_group", "cdr", cmd),
            "/wx200/commands/joint_single": w.register_channel("/wx200/commands/joint_single", "cdr", cmd),
        }
        for name in empty:
            channels[name] = w.register_channel(name, "cdr", cmd)
        for i in range(3):
            t = 1_000_000_000 + i * 10_000_000
            data = rosmsg.serialize(rosmsg.joint_state(t, ["waist"], [0.1 * i]))
            w.add_message(channels["/wx200/joint_states"], log_time=t, data=data, publish_time=t)
            w.add_message(
                channels["/wx200/commands/joint_group"], log_time=t, data=b"\x00\x01\x00\x00" + b"\x00" * 12, publish_time=t
            )
        w.finish()


def test_suggestions_are_of_the_keys_type(tmp_path: Path) -> None:
    log = tmp_path / "wx200.mcap"
    write_interbotix_like(log)
    with open_log(log) as src:
        topics = src.topics()
    # by name alone the command topics are closest; by type only the joint states fit
    hint = similar_topics("/wx200/commands/joint_states", topics, JOINT_TYPES)
    assert "/wx200/joint_states" in hint and "commands" not in hint
    assert hint.startswith("similar sensor_msgs/msg/JointState topics:")
    # no name close at all: the topics of that type are listed
    assert similar_topics("/arm/state", topics, JOINT_TYPES) == (
        "sensor_msgs/msg/JointState topics in the log: /wx200/joint_states"
    )
    # no topic of that type
    only_cmd = {t: i for t, i in topics.items() if "commands" in t}
    assert similar_topics("/joint_states", only_cmd, JOINT_TYPES) == (
        "the log has no sensor_msgs/msg/JointState topic among its 2"
    )
    # a key of any type ([episodes] topic): every topic is a candidate
    assert "/wx200/commands/joint_single" in similar_topics("/wx200/commands/joint_singles", topics)


def test_episode_marker_topic_absent_or_empty(tmp_path: Path) -> None:
    log = tmp_path / "session.mcap"
    write_interbotix_like(log, empty=("/episode_start",))
    base = load_pipeline(pipeline_for("food_preparation"))

    def cfg(topic: str):  # type: ignore[no-untyped-def]
        return dataclasses.replace(base, episodes=dataclasses.replace(base.episodes, split="topic", topic=topic))

    with pytest.raises(TopicError) as err:
        plan_episodes(log, cfg("/episode_starts"))
    text = str(err.value)
    assert "topic /episode_starts ([episodes] topic) is not in the log (similar topics: /episode_start)" in text
    assert "has no messages" not in text and "\n" not in text
    with pytest.raises(TopicError, match=r"topic /episode_start \(\[episodes\] topic\) has no messages"):
        plan_episodes(log, cfg("/episode_start"))
