"""Every real third-party log in tests/data/realdata/logs either reads correctly or fails with its reason.

Counts and types are the ones documented with the files' origins; origins and licences:
tests/data/realdata/README.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from _synthetic import stub_urdf

from annotator.config import load_pipeline
from annotator.sources import open_log
from annotator.stages.ingest import ingest_logs
from annotator.workdir import Workdir
from tests.conftest import REALDATA

LOGS = REALDATA / "logs"

# What each file is known to hold: format, total messages, {topic: (type, count)} for the topics we check.
EXPECTED: dict[str, tuple[str, int, dict[str, tuple[str, int]]]] = {
    "interbotix_wx200_waist_diagnostics.bag": (
        "rosbag1",
        11621,
        {
            "/wx200/joint_states": ("sensor_msgs/msg/JointState", 10598),
            "/wx200/commands/joint_single": ("interbotix_xs_sdk/msg/JointSingleCommand", 1002),
            "/wx200/temperatures/joint_group": ("interbotix_xsarm_diagnostic_tool/msg/JointTemps", 21),
        },
    ),
    "realsense_d4xx_rgbd_test_rs.bag": (
        "rosbag1",
        375,
        {
            "/device_0/sensor_0/Depth_0/image/data": ("sensor_msgs/msg/Image", 6),
            "/device_0/sensor_1/Color_0/image/data": ("sensor_msgs/msg/Image", 5),
            "/device_0/sensor_0/Depth_0/info/camera_info": ("sensor_msgs/msg/CameraInfo", 1),
            "/device_0/sensor_1/Color_0/info/camera_info": ("sensor_msgs/msg/CameraInfo", 1),
            "/device_0/sensor_0/Depth_0/tf/0": ("geometry_msgs/msg/Transform", 1),
        },
    ),
    "rerun_ros2_all_sensor_msgs.mcap": (
        "mcap",
        194,
        {
            "/compressed_image": ("sensor_msgs/msg/CompressedImage", 1),
            "/image": ("sensor_msgs/msg/Image", 1),
            "/camera_info": ("sensor_msgs/msg/CameraInfo", 1),
            "/joint_state": ("sensor_msgs/msg/JointState", 15),
            "/imu": ("sensor_msgs/msg/Imu", 1),
            "/point_cloud2": ("sensor_msgs/msg/PointCloud2", 1),
            "/temperature": ("sensor_msgs/msg/Temperature", 0),
            "/relative_humidity": ("sensor_msgs/msg/RelativeHumidity", 0),
            "/parameter_events": ("rcl_interfaces/msg/ParameterEvent", 0),
            "/events/write_split": ("rosbag2_interfaces/msg/WriteSplitEvent", 0),
        },
    ),
    "rosbagjs_turtlesim_example_lz4.bag": (
        "rosbag1",
        8647,
        {
            "/tf": ("tf/msg/tfMessage", 2688),
            "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
            "/turtle1/pose": ("turtlesim/msg/Pose", 1344),
        },
    ),
    "rosbagjs_turtlesim_example_bz2.bag": (
        "rosbag1",
        8647,
        {
            "/tf": ("tf/msg/tfMessage", 2688),
            "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
            "/turtle1/pose": ("turtlesim/msg/Pose", 1344),
        },
    ),
    # rosbag2 metadata version 4: rosbags alone yields none of these (QoS spelled apart), we all 20
    **{
        f"rosbag2_talker_{storage}": (
            "rosbag2",
            20,
            {
                "/topic": ("std_msgs/msg/String", 10),
                "/rosout": ("rcl_interfaces/msg/Log", 10),
                "/parameter_events": ("rcl_interfaces/msg/ParameterEvent", 0),
            },
        )
        for storage in ("sqlite3", "mcap")
    },
}


def test_every_file_is_covered() -> None:
    assert sorted(p.name for p in LOGS.iterdir()) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_reads_with_documented_counts(name: str) -> None:
    fmt, total, topics = EXPECTED[name]
    with open_log(LOGS / name) as log:
        assert log.format == fmt
        info = log.topics()
        for topic, (msgtype, count) in topics.items():
            assert (info[topic].msgtype, info[topic].count) == (msgtype, count), topic
        n, last = 0, -1
        per_topic: dict[str, int] = {}
        for m in log.messages():
            assert m.log_time_ns >= last
            last = m.log_time_ns
            per_topic[m.topic] = per_topic.get(m.topic, 0) + 1
            n += 1
        assert n == total == sum(i.count for i in info.values())
        assert per_topic == {t: i.count for t, i in info.items() if i.count}


def test_interbotix_joint_states() -> None:
    with open_log(LOGS / "interbotix_wx200_waist_diagnostics.bag") as log:
        msgs = list(log.messages(["wx200/joint_states"]))  # without the slash
    assert len(msgs) == 10598
    first = msgs[0].msg
    assert list(first.name) == [
        "waist",
        "shoulder",
        "elbow",
        "wrist_angle",
        "wrist_rotate",
        "gripper",
        "left_finger",
        "right_finger",
    ]
    assert first.header.frame_id == ""
    waist = np.array([m.msg.position[0] for m in msgs])
    assert np.ptp(waist) > 0.5  # the waist actually moves in this diagnostic
    span = (msgs[-1].log_time_ns - msgs[0].log_time_ns) / 1e9
    assert 100 < span < 110 and 95 < len(msgs) / span < 105


def test_realsense_trailing_bytes_and_frames() -> None:
    depth_topic = "/device_0/sensor_0/Depth_0/image/data"
    color_topic = "/device_0/sensor_1/Color_0/image/data"
    with open_log(LOGS / "realsense_d4xx_rgbd_test_rs.bag") as log:
        depth = [m.msg for m in log.messages([depth_topic])]
        color = [m.msg for m in log.messages([color_topic])]
        infos = {m.topic: m.msg for m in log.messages(["/device_0/sensor_1/Color_0/info/camera_info"])}
        assert log.trimmed == {depth_topic: 6, color_topic: 5}
    assert len(depth) == 6 and len(color) == 5
    for d in depth:
        assert (d.encoding, d.width, d.height, d.step) == ("mono16", 640, 480, 1280)
        img = np.frombuffer(d.data.tobytes()[: 480 * 1280], "<u2").reshape(480, 640)
        assert 0 < np.count_nonzero(img) < img.size  # real depth: valid and missing pixels
    for c in color:
        assert (c.encoding, c.width, c.height, c.step) == ("rgb8", 640, 480, 1920)
        assert len(c.data) >= 480 * 1920
    (info,) = infos.values()
    assert info.K[0] > 0 and info.D.tolist() == [0.0] * 5 and info.header.stamp.sec == 0


def test_turtlesim_legacy_tf_decodes() -> None:
    for name in ("rosbagjs_turtlesim_example_lz4.bag", "rosbagjs_turtlesim_example_bz2.bag"):
        with open_log(LOGS / name) as log:
            tf = [m.msg for m in log.messages(["/tf"])]
            (static,) = [m.msg for m in log.messages(["/tf_static"])]
        assert len(tf) == 2688
        children = {t.child_frame_id for msg in tf for t in msg.transforms}
        assert children and all(isinstance(c, str) for c in children)
        q = tf[100].transforms[0].transform.rotation
        assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1) < 1e-6
        assert len(static.transforms) >= 1


RERUN_PIPELINE = """
name = "rerun_ros2_mcap"
[robot]
urdf = "{urdf}"
base_frame = "base_link"
joints = ["shoulder_joint", "elbow_joint", "wrist_joint", "gripper_joint"]
end_effectors = ["gripper_link"]

[cameras.cam]
rgb = "compressed_image"
info = "/camera_info"
frame = "base_link"

[cameras.raw]
rgb = "/image"
info = "/camera_info"
frame = "base_link"

[streams]
joint_state = "/joint_state"

[align]
reference = "cam"

[graph]
camera = "cam"
depth = "plane"  # the log's cameras are RGB only (a depth-less graph camera in another mode is refused)
support_z_m = 0.0
"""


def test_ingest_the_rerun_mcap(tmp_path: Path) -> None:
    # The log's joints ("shoulder_joint", ...) are no real robot's: a stand-in URDF names them (the
    # loader checks every [robot] name against the URDF).
    urdf = tmp_path / "rerun_arm.urdf"
    urdf.write_text(stub_urdf(["shoulder_joint", "elbow_joint", "wrist_joint", "gripper_joint"],
                              end_effectors=("gripper_link",), name="rerun_arm"))
    toml = tmp_path / "rerun.toml"
    toml.write_text(RERUN_PIPELINE.format(urdf=urdf))
    cfg = load_pipeline(toml)
    work = Workdir(tmp_path / "work")
    log = LOGS / "rerun_ros2_all_sensor_msgs.mcap"
    ((ep, stats),) = ingest_logs([log], cfg, work)
    assert ep == "rerun_ros2_all_sensor_msgs"
    assert stats["messages"] == {"cam.rgb": 1, "raw.rgb": 1, "joint_state": 15}
    ing = work.stage_dir(ep, "ingest")
    from annotator.artifacts import payload_values

    def first_row(stream: str) -> dict[str, Any]:
        """The stream's first row, its payload read back from the log (ingest indexes colour, #17)."""
        t = pq.read_table(ing / "streams" / f"{stream}.parquet")
        row = t.to_pylist()[0]
        row["data"] = payload_values(ing, cfg, stream, t.column("data").take([0]), np.arange(1))[0]
        return row

    cam = first_row("cam.rgb")
    assert (cam["encoding"], cam["width"], cam["height"], cam["step"]) == ("jpeg", 640, 480, 0)
    import cv2

    assert cv2.imdecode(np.frombuffer(cam["data"], np.uint8), cv2.IMREAD_COLOR).shape == (480, 640, 3)
    raw = first_row("raw.rgb")
    assert (raw["encoding"], raw["width"], raw["height"], raw["step"], len(raw["data"])) == (
        "rgb8",
        640,
        480,
        1920,
        921600,
    )
    js = pq.read_table(ing / "streams" / "joint_state.parquet")
    assert js.column("name")[0].as_py() == ["shoulder_joint", "elbow_joint", "wrist_joint", "gripper_joint"]
    assert js.column("position")[1].as_py()[0] == pytest.approx(0.04991671, abs=1e-8)
    lag = np.array(js.column("log_time_ns").to_pylist()) - np.array(js.column("stamp_ns").to_pylist())
    assert (lag > 0).all()  # header stamps lag log time in this recording
    info = json.loads((ing / "camera_info.json").read_text())
    assert info["cam"] == info["raw"]
    assert info["cam"]["K"] == [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]
    meta = json.loads((ing / "metadata.json").read_text())
    assert meta["format"] == "mcap" and meta["sim"] == {}
    assert meta["log_metadata"] == {"rosbag2": {"ROS_DISTRO": "humble"}}
    assert meta["topics"]["/temperature"] == {"type": "sensor_msgs/msg/Temperature", "count": 0}
    assert json.loads((ing / "tf_static.json").read_text()) == []
