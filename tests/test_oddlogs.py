"""Old and odd logs (issue #14): each quirk written faithfully in tmp_path, or the vendored real bag.

- ROS 1 connections whose definitions embed ``roslib/Header`` (pre-Fuerte bags) or leave a type out;
- type names without ``/msg/`` (``sensor_msgs/Image``) in rosbag2 and MCAP;
- rosbag2 storage compressed per message with zstd, read through metadata.yaml or as a bare MCAP;
- the ros2/rosbag2 talker bags (metadata version 4) in both storages (tests/data/realdata/logs).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

from annotator import rosmsg
from annotator.errors import LogError
from annotator.sources import open_log

DATA = Path(__file__).resolve().parent / "data" / "realdata" / "logs"

# sensor_msgs/JointState as a ROS 1 bag of 2010 (before Fuerte) carries it: the header is roslib's.
PRE_FUERTE_JOINT_STATE = """Header header

string[] name
float64[] position
float64[] velocity
float64[] effort

================================================================================
MSG: roslib/Header
# Standard metadata for higher-level flow data types
#sequence ID: consecutively increasing ID
uint32 seq
#Two-integer timestamp that is expressed as:
# * stamp.secs: seconds (stamp_secs) since epoch
# * stamp.nsecs: nanoseconds since stamp_secs
time stamp
#Frame this data is associated with
string frame_id
"""
JOINT_STATE_MD5 = "3066dcd76a6cfaef579bd0f34173e9fd"


def _write_ros1(path: Path, msgdef: str, n: int = 5) -> None:
    store = rosmsg.ros1_typestore()
    writer = Writer1(path)
    writer.open()
    conn = writer.add_connection("/joint_states", "sensor_msgs/msg/JointState", msgdef=msgdef, md5sum=JOINT_STATE_MD5)
    for i in range(n):
        t = 1_262_304_000_000_000_000 + i * 10_000_000
        msg = rosmsg.to_ros1(rosmsg.joint_state(t - 3, ["r_shoulder_pan_joint", "r_elbow_flex_joint"], [0.1 * i, -1.0]))
        msg = type(msg)(**{**msg.__dict__, "header": type(msg.header)(seq=i, stamp=msg.header.stamp, frame_id="base_link")})
        writer.write(conn, t, store.serialize_ros1(msg, "sensor_msgs/msg/JointState"))
    writer.close()


def test_pre_fuerte_roslib_header_decodes(tmp_path: Path) -> None:
    bag = tmp_path / "pr2_joint_states.bag"
    _write_ros1(bag, PRE_FUERTE_JOINT_STATE)
    with open_log(bag) as log:
        assert log.topics()["/joint_states"].msgtype == "sensor_msgs/msg/JointState"
        msgs = list(log.messages())
    assert len(msgs) == 5 and not log.trimmed
    for i, m in enumerate(msgs):
        assert m.msg.header.seq == i and m.msg.header.frame_id == "base_link"
        assert rosmsg.stamp_ns(m.msg.header.stamp) == m.log_time_ns - 3
        assert list(m.msg.name) == ["r_shoulder_pan_joint", "r_elbow_flex_joint"]
        np.testing.assert_allclose(m.msg.position, [0.1 * i, -1.0])


def test_legacy_definition_without_its_types_uses_noetics(tmp_path: Path) -> None:
    """A definition that names std_msgs/Header but does not embed it (hand-made bags do this)."""
    bag = tmp_path / "bare.bag"
    _write_ros1(bag, PRE_FUERTE_JOINT_STATE.split("=" * 80)[0], n=2)
    with open_log(bag) as log:
        msgs = list(log.messages())
    assert [m.msg.header.seq for m in msgs] == [0, 1]


def test_undefined_type_is_named(tmp_path: Path) -> None:
    bag = tmp_path / "custom.bag"
    writer = Writer1(bag)
    writer.open()
    conn = writer.add_connection(
        "/cmd", "my_pkg/msg/Cmd", msgdef="my_pkg/Gains gains\nfloat64 x\n", md5sum="0" * 32
    )
    writer.write(conn, 1, b"\x00" * 16)
    writer.close()
    with open_log(bag) as log, pytest.raises(LogError) as err:
        list(log.messages())
    text = str(err.value)
    assert str(bag) in text and "/cmd" in text and "my_pkg/msg/Gains" in text and "\n" not in text


def _image() -> object:
    return rosmsg.image(7, "cam", "rgb8", np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3))


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_rosbag2_type_names_without_msg(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = tmp_path / "bag"
    writer = Writer2(bag, version=9, storage_plugin=storage)
    writer.open()
    conn = writer.add_connection(
        "/cam/image_raw", "sensor_msgs/Image", msgdef=rosmsg.msgdef("sensor_msgs/msg/Image"), rihs01="RIHS01_0"
    )
    writer.write(conn, 7, rosmsg.serialize(_image()))
    writer.close()
    with open_log(bag) as log:
        assert log.topics()["/cam/image_raw"].msgtypes == ("sensor_msgs/msg/Image",)
        (m,) = list(log.messages())
    assert m.msgtype == "sensor_msgs/msg/Image" and (m.msg.width, m.msg.height, m.msg.encoding) == (3, 2, "rgb8")


def test_mcap_type_names_without_msg(tmp_path: Path) -> None:
    from mcap.writer import Writer as McapWriter

    path = tmp_path / "x.mcap"
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start("ros2", "test")
        sid = w.register_schema("sensor_msgs/Image", "ros2msg", rosmsg.msgdef("sensor_msgs/msg/Image").encode())
        cid = w.register_channel("/cam/image_raw", "cdr", sid)
        w.add_message(cid, log_time=7, data=rosmsg.serialize(_image()), publish_time=7)
        w.finish()
    with open_log(path) as log:
        assert log.topics()["/cam/image_raw"].msgtype == "sensor_msgs/msg/Image"
        (m,) = list(log.messages())
    assert m.msgtype == "sensor_msgs/msg/Image" and bytes(m.msg.data) == bytes(range(18))


def _write_per_message_zstd(bag: Path, storage: StoragePlugin) -> None:
    writer = Writer2(bag, version=8, storage_plugin=storage)
    writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    writer.open()
    conn = writer.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=rosmsg.TYPESTORE)
    for i in range(6):
        t = 1_000_000_000 + i * 10_000_000
        writer.write(conn, t, rosmsg.serialize(rosmsg.joint_state(t, ["a", "b"], [i, -i])))
    writer.close()


@pytest.mark.parametrize("storage", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_per_message_zstd(tmp_path: Path, storage: StoragePlugin) -> None:
    bag = tmp_path / "zbag"
    _write_per_message_zstd(bag, storage)
    assert "compression_mode: message" in (bag / "metadata.yaml").read_text()
    targets = [bag]
    if storage == StoragePlugin.MCAP:
        (mcap,) = bag.glob("*.mcap")
        # the storage file on its own, and the folder without metadata.yaml (read as that MCAP)
        bare = tmp_path / "bare"
        bare.mkdir()
        shutil.copy(mcap, bare / mcap.name)
        targets += [mcap, bare]
        with open(mcap, "rb") as fh:
            assert b"\x28\xb5\x2f\xfd" in fh.read()  # the payloads really are zstd frames
    for target in targets:
        with open_log(target) as log:
            msgs = list(log.messages(["/joint_states"]))
        assert [list(m.msg.position) for m in msgs] == [[i, -i] for i in range(6)], target
        assert [rosmsg.stamp_ns(m.msg.header.stamp) for m in msgs] == [m.log_time_ns for m in msgs]


def test_corrupt_zstd_frame_is_refused(tmp_path: Path) -> None:
    from mcap.writer import Writer as McapWriter

    path = tmp_path / "z.mcap"
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start("ros2", "test")
        sid = w.register_schema(
            "sensor_msgs/msg/JointState", "ros2msg", rosmsg.msgdef("sensor_msgs/msg/JointState").encode()
        )
        cid = w.register_channel("/joint_states", "cdr", sid)
        w.add_message(cid, log_time=1, data=b"\x28\xb5\x2f\xfd" + b"\x00" * 12, publish_time=1)
        w.finish()
    with open_log(path) as log, pytest.raises(LogError, match="zstd") as err:
        list(log.messages())
    assert str(path) in str(err.value)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_talker_bags_read_in_both_storages(storage: str) -> None:
    bag = DATA / f"rosbag2_talker_{storage}"
    with open_log(bag) as log:
        topics = log.topics()
        assert {t: (i.msgtype, i.count) for t, i in topics.items()} == {
            "/topic": ("std_msgs/msg/String", 10),
            "/rosout": ("rcl_interfaces/msg/Log", 10),
            "/parameter_events": ("rcl_interfaces/msg/ParameterEvent", 0),
        }
        msgs = list(log.messages())
    assert len(msgs) == 20 and not log.trimmed
    assert [m.msg.data for m in msgs if m.topic == "/topic"] == [f"Hello, world! {i}" for i in range(10)]
    # the sqlite3 storage embeds a truncated Log definition ("uint8 level"): Humble's is used
    logs = [m.msg for m in msgs if m.topic == "/rosout"]
    assert [x.msg for x in logs] == [f"Publishing: 'Hello, world! {i}'" for i in range(10)]
    assert {x.name for x in logs} == {"minimal_publisher"}
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times) and times[0] == 1585866235112411371
