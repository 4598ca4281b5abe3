"""annotator.rosmsg: constructors serialise to valid CDR / ROS 1 bytes and keep every value."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from annotator import rosmsg
from annotator.geometry import quat_xyzw_to_matrix


def roundtrip(msg: object) -> object:
    msgtype = msg.__msgtype__  # type: ignore[attr-defined]
    return rosmsg.deserialize(rosmsg.serialize(msg), msgtype)


def test_header_stamp_split_and_back() -> None:
    ns = 1_700_000_123_456_789_012
    h = roundtrip(rosmsg.header(ns, "base_link"))
    assert h.stamp.sec == 1_700_000_123 and h.stamp.nanosec == 456_789_012  # type: ignore[attr-defined]
    assert rosmsg.stamp_ns(h.stamp) == ns  # type: ignore[attr-defined]
    assert h.frame_id == "base_link"  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="negative"):
        rosmsg.stamp(-1)


def test_image_roundtrip_keeps_pixels_and_step() -> None:
    depth = (np.arange(12 * 7, dtype=np.uint16) * 37).reshape(12, 7)
    img = roundtrip(rosmsg.image(5, "cam", "16UC1", depth))
    assert (img.height, img.width, img.step, img.encoding) == (12, 7, 14, "16UC1")  # type: ignore[attr-defined]
    back = np.frombuffer(img.data.tobytes(), dtype="<u2").reshape(12, 7)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(back, depth)
    rgb = np.random.default_rng(0).integers(0, 255, (4, 5, 3), dtype=np.uint8)
    img = roundtrip(rosmsg.image(5, "cam", "rgb8", rgb))
    assert img.step == 15  # type: ignore[attr-defined]
    np.testing.assert_array_equal(img.data.reshape(4, 5, 3), rgb)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="dtype"):
        rosmsg.image(5, "cam", "16UC1", depth.astype(np.float32))
    with pytest.raises(ValueError, match="channel"):
        rosmsg.image(5, "cam", "rgb8", depth.astype(np.uint8))


def test_compressed_image_and_string() -> None:
    payload = b"\xff\xd8\xff\xe0 not really a jpeg \xff\xd9"
    msg = roundtrip(rosmsg.compressed_image(7, "cam", "jpeg", payload))
    assert msg.format == "jpeg" and msg.data.tobytes() == payload  # type: ignore[attr-defined]
    assert roundtrip(rosmsg.string('{"a": "ü"}')).data == '{"a": "ü"}'  # type: ignore[attr-defined]


def test_camera_info_projection_from_k() -> None:
    K = np.array([[300.0, 0, 160.5], [0, 310.0, 120.25], [0, 0, 1]])
    info = roundtrip(rosmsg.camera_info(9, "cam_optical", 320, 240, K))
    np.testing.assert_array_equal(info.k.reshape(3, 3), K)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(info.p.reshape(3, 4)[:, :3], K)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(info.d, np.zeros(5))  # type: ignore[attr-defined]
    assert (info.width, info.height, info.distortion_model) == (320, 240, "plumb_bob")  # type: ignore[attr-defined]


def test_joint_state_optional_arrays_and_checks() -> None:
    js = roundtrip(rosmsg.joint_state(3, ["a", "b"], [0.5, -1.0], velocity=[1.0, 2.0]))
    assert js.name == ["a", "b"]  # type: ignore[attr-defined]
    np.testing.assert_array_equal(js.position, [0.5, -1.0])  # type: ignore[attr-defined]
    np.testing.assert_array_equal(js.velocity, [1.0, 2.0])  # type: ignore[attr-defined]
    assert len(js.effort) == 0  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="2 joint names but 3 positions"):
        rosmsg.joint_state(3, ["a", "b"], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="efforts"):
        rosmsg.joint_state(3, ["a", "b"], [1.0, 2.0], effort=[1.0])


def test_tf_message_carries_T_parent_child() -> None:
    R = Rotation.from_euler("xyz", [0.3, -1.2, 2.9]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.1, -0.2, 1.5]
    tf = roundtrip(rosmsg.tf_message([("base_link", "head_camera", T, 42)]))
    (ts,) = tf.transforms  # type: ignore[attr-defined]
    assert ts.header.frame_id == "base_link" and ts.child_frame_id == "head_camera"
    assert rosmsg.stamp_ns(ts.header.stamp) == 42
    t, q = ts.transform.translation, ts.transform.rotation
    np.testing.assert_allclose([t.x, t.y, t.z], T[:3, 3])
    assert q.w >= 0
    np.testing.assert_allclose(quat_xyzw_to_matrix([q.x, q.y, q.z, q.w]), R, atol=1e-12)
    # a point in the child frame maps into the parent frame: p_parent = T_parent_child @ p_child
    p_child = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(
        Rotation.from_quat([q.x, q.y, q.z, q.w]).apply(p_child) + T[:3, 3], (T @ np.append(p_child, 1.0))[:3]
    )
    with pytest.raises(ValueError, match="4x4"):
        rosmsg.tf_message([("a", "b", np.eye(3), 0)])


def test_pose_array() -> None:
    pos = np.array([[0.1, 0.2, 0.3], [1.0, 2.0, 3.0]])
    quat = np.array([[0, 0, 0, 1.0], [0, 0, np.sin(0.5), np.cos(0.5)]])
    pa = roundtrip(rosmsg.pose_array(11, "base_link", pos, quat))
    got = np.array([[p.position.x, p.position.y, p.position.z] for p in pa.poses])  # type: ignore[attr-defined]
    gq = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in pa.poses])  # type: ignore[attr-defined]
    np.testing.assert_array_equal(got, pos)
    np.testing.assert_array_equal(gq, quat)


def test_to_ros1_renames_fields_and_serialises() -> None:
    store = rosmsg.ros1_typestore()
    info = rosmsg.camera_info(1_500_000_000, "cam", 4, 3, np.diag([2.0, 3.0, 1.0]), D=[0.1, 0, 0, 0, 0])
    r1 = rosmsg.to_ros1(info)
    assert r1.header.seq == 0 and r1.header.frame_id == "cam"
    np.testing.assert_array_equal(r1.K, info.k)
    np.testing.assert_array_equal(r1.D, [0.1, 0, 0, 0, 0])
    back = store.deserialize_ros1(
        store.serialize_ros1(r1, "sensor_msgs/msg/CameraInfo"), "sensor_msgs/msg/CameraInfo"
    )
    assert rosmsg.stamp_ns(back.header.stamp) == 1_500_000_000
    np.testing.assert_array_equal(back.P, info.p)
    tf = rosmsg.to_ros1(rosmsg.tf_message([("a", "b", np.eye(4), 5)]))
    data = store.serialize_ros1(tf, "tf2_msgs/msg/TFMessage")
    (ts,) = store.deserialize_ros1(data, "tf2_msgs/msg/TFMessage").transforms
    assert (ts.header.frame_id, ts.child_frame_id, ts.transform.rotation.w) == ("a", "b", 1.0)


def test_msgdef_is_concatenated_definition() -> None:
    text = rosmsg.msgdef("sensor_msgs/msg/CameraInfo")
    assert "MSG: std_msgs/Header" in text and "MSG: sensor_msgs/RegionOfInterest" in text
