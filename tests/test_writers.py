"""annotator.sim.writers: each format round-trips through the upstream readers (rosbags, mcap, mcap_ros2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from annotator import rosmsg
from annotator.errors import LogError
from annotator.sim.writers import open_log_writer

SUFFIX = {"mcap": ".mcap", "rosbag2": "", "rosbag1": ".bag"}
NAMES = ["j2", "j1", "j3"]


def write_sample(path: Path, fmt: str, compression: str = "zstd") -> dict[str, int]:
    rng = np.random.default_rng(1)
    depth = rng.integers(0, 5000, (6, 8), dtype=np.uint16)
    counts: dict[str, int] = {}
    with open_log_writer(path, fmt, compression) as log:  # type: ignore[arg-type]
        log.write(
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            1_000,
            rosmsg.tf_message([("base_link", "cam", np.eye(4), 0)]),
        )
        log.write("/episode_metadata", "std_msgs/msg/String", 1_000, rosmsg.string('{"seed": 3}'))
        for i in range(50):
            t = 1_000_000 + i * 6_666_667
            log.write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                t + 500,
                rosmsg.joint_state(t, NAMES, [i, -i, 0.5 * i]),
            )
        for i in range(3):
            t = 2_000_000 + i * 33_333_333
            log.write(
                "/cam/depth", "sensor_msgs/msg/Image", t + 900, rosmsg.image(t, "cam", "16UC1", depth + i)
            )
            log.write(
                "/cam/info",
                "sensor_msgs/msg/CameraInfo",
                t + 901,
                rosmsg.camera_info(t, "cam", 8, 6, np.diag([5.0, 5.0, 1.0])),
            )
        log.set_metadata("episode", {"json": '{"seed": 3}'})
        counts = dict(log.counts)
    return counts


@pytest.mark.parametrize("fmt", ["mcap", "rosbag2", "rosbag1"])
def test_roundtrip_through_rosbags_anyreader(tmp_path: Path, fmt: str) -> None:
    from rosbags.highlevel import AnyReader

    path = tmp_path / f"ep{SUFFIX[fmt]}"
    counts = write_sample(path, fmt)
    assert counts == {
        "/tf_static": 1,
        "/episode_metadata": 1,
        "/joint_states": 50,
        "/cam/depth": 3,
        "/cam/info": 3,
    }
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left behind
    with AnyReader([path], default_typestore=rosmsg.TYPESTORE) as reader:
        got = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert got["/joint_states"] == ("sensor_msgs/msg/JointState", 50)
        assert got["/cam/depth"] == ("sensor_msgs/msg/Image", 3)
        assert got["/tf_static"] == ("tf2_msgs/msg/TFMessage", 1)
        times, positions, depth_sum, ks = [], [], [], []
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            times.append(t)
            if conn.topic == "/joint_states":
                assert list(msg.name) == NAMES
                positions.append(msg.position[0])
                assert rosmsg.stamp_ns(msg.header.stamp) == t - 500
            elif conn.topic == "/cam/depth":
                depth_sum.append(int(np.frombuffer(msg.data.tobytes(), "<u2").astype(np.int64).sum()))
                assert (msg.width, msg.height, msg.step) == (8, 6, 16)
            elif conn.topic == "/cam/info":
                ks.append(msg.K if fmt == "rosbag1" else msg.k)
            elif conn.topic == "/episode_metadata":
                assert msg.data == '{"seed": 3}'
        assert times == sorted(times)
        assert positions == list(range(50))
        assert depth_sum[1] - depth_sum[0] == 48 and depth_sum[2] - depth_sum[1] == 48
        np.testing.assert_array_equal(ks[0], [5, 0, 0, 0, 5, 0, 0, 0, 1])


def test_mcap_is_ros2_profile_with_metadata_and_decodes_with_mcap_ros2(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "ep.mcap"
    write_sample(path, "mcap")
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [
            ("episode", {"json": '{"seed": 3}'})
        ]
        decoded = [
            (ch.topic, msg) for _s, ch, _m, msg in reader.iter_decoded_messages(topics=["/joint_states"])
        ]
        assert len(decoded) == 50
        assert list(decoded[7][1].name) == NAMES and decoded[7][1].position[1] == -7


def test_rosbag1_compression_choices(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Reader

    for comp in ("bz2", "none", "lz4"):
        path = tmp_path / f"{comp}.bag"
        write_sample(path, "rosbag1", comp)
        assert path.read_bytes().startswith(b"#ROSBAG V2.0\n")
        with Reader(path) as reader:
            assert reader.message_count == 58
            conn = next(c for c in reader.connections if c.topic == "/cam/info")
            assert "float64[9] K" in conn.msgdef.data  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="lz4, bz2 or none"):
        open_log_writer(tmp_path / "x.bag", "rosbag1", "snappy")
    assert not (tmp_path / "x.bag").exists()


def test_rosbag2_folder_layout(tmp_path: Path) -> None:
    path = tmp_path / "episode_0"
    write_sample(path, "rosbag2")
    assert sorted(p.name for p in path.iterdir()) == ["episode_0.db3", "metadata.yaml"]
    assert "version: 9" in (path / "metadata.yaml").read_text()


def test_refuses_to_overwrite_and_leaves_nothing_on_error(tmp_path: Path) -> None:
    for fmt in ("mcap", "rosbag2", "rosbag1"):
        existing = tmp_path / f"exists_{fmt}"
        existing.write_bytes(b"keep me")
        with pytest.raises(LogError, match="already exists"):
            open_log_writer(existing, fmt)  # type: ignore[arg-type]
        assert existing.read_bytes() == b"keep me"
        target = tmp_path / f"broken_{fmt}"
        with pytest.raises(RuntimeError, match="boom"):
            with open_log_writer(target, fmt) as log:  # type: ignore[arg-type]
                log.write("/s", "std_msgs/msg/String", 5, rosmsg.string("x"))
                raise RuntimeError("boom")
        assert not target.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists_mcap", "exists_rosbag1", "exists_rosbag2"]


def test_topic_type_is_fixed(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="was written as std_msgs/msg/String"):
        with open_log_writer(tmp_path / "t.mcap", "mcap") as log:
            log.write("/s", "std_msgs/msg/String", 5, rosmsg.string("x"))
            log.write("/s", "sensor_msgs/msg/JointState", 6, rosmsg.joint_state(0, ["a"], [1.0]))
    assert not (tmp_path / "t.mcap").exists()


def test_same_input_gives_identical_bytes(tmp_path: Path) -> None:
    for fmt in ("mcap", "rosbag1"):
        a, b = tmp_path / f"a{SUFFIX[fmt]}", tmp_path / f"b{SUFFIX[fmt]}"
        write_sample(a, fmt)
        write_sample(b, fmt)
        assert a.read_bytes() == b.read_bytes()
