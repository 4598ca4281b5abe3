"""annotator.sources: one reader interface over MCAP, ROS 1 and ROS 2 bags; detection by content; bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from annotator import rosmsg
from annotator.errors import LogError
from annotator.sim.writers import open_log_writer
from annotator.sources import detect_format, normalize_topic, open_log

FORMATS = ("mcap", "rosbag2", "rosbag1")
SUFFIX = {"mcap": ".mcap", "rosbag2": "", "rosbag1": ".bag"}


def write(path: Path, fmt: str, n: int = 40) -> None:
    """Joint states and strings, written deliberately out of log-time order, one topic without a slash."""
    with open_log_writer(path, fmt) as log:  # type: ignore[arg-type]
        for i in range(n):
            t = 1_000_000_000 + ((i * 7) % n) * 10_000_000  # a permutation of the times
            log.write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                t,
                rosmsg.joint_state(t - 5, ["a", "b"], [t, -t]),
            )
            if i % 4 == 0:
                log.write("status", "std_msgs/msg/String", t + 1, rosmsg.string(f"s{t}"))
        log.set_metadata("episode", {"json": "{}", "seed": "4"})


@pytest.mark.parametrize("fmt", FORMATS)
def test_read_back_in_log_time_order(tmp_path: Path, fmt: str) -> None:
    path = tmp_path / f"ep{SUFFIX[fmt]}"
    write(path, fmt)
    with open_log(path) as log:
        assert log.format == fmt
        topics = log.topics()
        assert set(topics) == {"/joint_states", "/status"}  # normalised
        assert (
            topics["/joint_states"].msgtype == "sensor_msgs/msg/JointState"
            and topics["/joint_states"].count == 40
        )
        assert topics["/status"].count == 10
        msgs = list(log.messages())
        times = [m.log_time_ns for m in msgs]
        assert times == sorted(times) and len(msgs) == 50
        js = [m for m in msgs if m.topic == "/joint_states"]
        for m in js:
            assert m.msgtype == "sensor_msgs/msg/JointState"
            assert rosmsg.stamp_ns(m.msg.header.stamp) == m.log_time_ns - 5
            np.testing.assert_array_equal(m.msg.position, [m.log_time_ns, -m.log_time_ns])
        # asking with or without the slash, for one topic only
        only = list(log.messages(["status"]))
        assert [m.topic for m in only] == ["/status"] * 10
        assert only[0].msg.data == f"s{only[0].log_time_ns - 1}"
        assert list(log.messages(["/nope"])) == []
        assert log.metadata() == ({"episode": {"json": "{}", "seed": "4"}} if fmt == "mcap" else {})


def test_format_from_content_not_suffix(tmp_path: Path) -> None:
    for fmt in FORMATS:
        write(tmp_path / f"src_{fmt}{SUFFIX[fmt]}", fmt, n=8)
    disguised = {
        "mcap": tmp_path / "looks_like.bag",
        "rosbag1": tmp_path / "looks_like.mcap",
        "rosbag2": tmp_path / "looks_like.db3",
    }
    for fmt, dst in disguised.items():
        src = tmp_path / f"src_{fmt}{SUFFIX[fmt]}"
        (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
        assert detect_format(dst)[0] == fmt
        with open_log(dst) as log:
            assert log.format == fmt
            assert sum(1 for _ in log.messages()) == 10
    # a folder holding just an MCAP (no metadata.yaml) is read as that MCAP
    folder = tmp_path / "folder"
    folder.mkdir()
    shutil.copy(tmp_path / "src_mcap.mcap", folder / "x.mcap")
    assert detect_format(folder) == ("mcap", folder / "x.mcap")


def test_bad_inputs_name_the_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match=r"empty\.mcap: empty file"):
        open_log(empty)
    text = tmp_path / "notes.bag"
    text.write_text("hello, this is not a bag\n")
    with pytest.raises(LogError, match=r"notes\.bag: not a log"):
        open_log(text)
    with pytest.raises(LogError, match="no such file"):
        open_log(tmp_path / "missing.mcap")
    folder = tmp_path / "plain_folder"
    folder.mkdir()
    with pytest.raises(LogError, match="not a ROS 2 bag"):
        open_log(folder)
    db3_only = tmp_path / "db3_only"
    db3_only.mkdir()
    write(tmp_path / "r2", "rosbag2", n=4)
    shutil.copy(tmp_path / "r2" / "r2.db3", db3_only / "r2.db3")
    with pytest.raises(LogError, match="without metadata.yaml"):
        open_log(db3_only)
    with pytest.raises(LogError, match="pass the bag folder"):
        open_log(db3_only / "r2.db3")


def test_truncated_and_corrupt_logs(tmp_path: Path) -> None:
    good = tmp_path / "good.mcap"
    write(good, "mcap", n=400)
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match=r"cut\.mcap: truncated MCAP .*mcap recover"):
        open_log(cut)
    bag = tmp_path / "good.bag"
    write(bag, "rosbag1", n=400)
    raw = bag.read_bytes()
    cutbag = tmp_path / "cut.bag"
    cutbag.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(LogError, match=r"cut\.bag: unreadable ROS 1 bag"):
        with open_log(cutbag) as log:
            list(log.messages())
    # flip bytes inside the first chunk of the MCAP: the decompressor or the decoder must fail cleanly
    broken = bytearray(data)
    mid = 200
    broken[mid : mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(broken))
    with pytest.raises(LogError, match=r"bad\.mcap"):
        with open_log(bad) as log:
            list(log.messages())


def test_merged_connections_and_trailing_bytes_ros1(tmp_path: Path) -> None:
    """Two connections on one topic merge; an Image with 4 trailing bytes decodes (as in RealSense bags)."""
    from rosbags.rosbag1 import Writer

    store = rosmsg.ros1_typestore()
    path = tmp_path / "x.bag"
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4)
    with Writer(path) as w:
        c1 = w.add_connection("/js", "sensor_msgs/msg/JointState", typestore=store, callerid="/a")
        c2 = w.add_connection("js", "sensor_msgs/msg/JointState", typestore=store, callerid="/b")
        ci = w.add_connection("/img", "sensor_msgs/msg/Image", typestore=store)
        for i in range(6):
            msg = rosmsg.to_ros1(rosmsg.joint_state(i, ["j"], [float(i)]))
            w.write(
                c1 if i % 2 else c2, 100 + i, bytes(store.serialize_ros1(msg, "sensor_msgs/msg/JointState"))
            )
        img = rosmsg.to_ros1(rosmsg.image(9, "cam", "mono16", depth))
        w.write(ci, 200, bytes(store.serialize_ros1(img, "sensor_msgs/msg/Image")) + b"\x01\x02\x03\x04")
    with open_log(path) as log:
        assert log.topics()["/js"].count == 6
        js = list(log.messages(["/js"]))
        assert [float(m.msg.position[0]) for m in js] == [0, 1, 2, 3, 4, 5]
        (im,) = list(log.messages(["/img"]))
        np.testing.assert_array_equal(np.frombuffer(im.msg.data.tobytes(), "<u2").reshape(3, 4), depth)
        assert log.trimmed == {"/img": 1}


def test_mcap_with_custom_type_uses_embedded_schema(tmp_path: Path) -> None:
    """A type no typestore knows decodes from the MCAP's own ros2msg schema."""
    from mcap.writer import Writer

    definition = (
        "string label\nfloat64[] values\nstd_msgs/Header header\n"
        + "=" * 80
        + "\nMSG: std_msgs/Header\n"
        + "builtin_interfaces/Time stamp\nstring frame_id\n"
        + "=" * 80
        + "\nMSG: builtin_interfaces/Time\n"
        + "int32 sec\nuint32 nanosec\n"
    )
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(definition, "my_pkg/msg/Reading"))
    cls = store.types["my_pkg/msg/Reading"]
    path = tmp_path / "custom.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2")
        sid = w.register_schema("my_pkg/msg/Reading", "ros2msg", definition.encode())
        ch = w.register_channel("readings", "cdr", sid)
        for i in range(3):
            msg = cls(label=f"r{i}", values=np.array([i, i / 2]), header=rosmsg.header(i, "f"))
            w.add_message(
                ch,
                log_time=10 + i,
                data=bytes(store.serialize_cdr(msg, "my_pkg/msg/Reading")),
                publish_time=10 + i,
            )
        w.finish()
    with open_log(path) as log:
        assert log.topics()["/readings"].msgtype == "my_pkg/msg/Reading"
        got = list(log.messages(["/readings"]))
        assert [m.msg.label for m in got] == ["r0", "r1", "r2"]
        np.testing.assert_array_equal(got[2].msg.values, [2, 1])


def test_normalize_topic() -> None:
    assert normalize_topic("joint_states") == "/joint_states"
    assert normalize_topic("//a/b/") == "/a/b"
    assert normalize_topic("/") == "/"


def test_rosbag2_folder_with_mcap_storage(tmp_path: Path) -> None:
    """A ROS 2 bag folder whose storage is MCAP (what `ros2 bag record -s mcap` writes) reads as rosbag2."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = tmp_path / "bag_mcap"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/js", "sensor_msgs/msg/JointState", typestore=rosmsg.TYPESTORE)
        for i in range(5):
            w.write(conn, 50 + i, rosmsg.serialize(rosmsg.joint_state(i, ["j"], [i / 2])))
    assert sorted(p.suffix for p in path.iterdir()) == [".mcap", ".yaml"]
    with open_log(path) as log:
        assert log.format == "rosbag2"
        got = [(m.log_time_ns, float(m.msg.position[0])) for m in log.messages(["js"])]
    assert got == [(50 + i, i / 2) for i in range(5)]
