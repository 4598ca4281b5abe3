"""The simulator's logs, read back with the upstream readers and checked against its ground truth.

The episodes come from the session-scoped ``sim_log`` fixture (simulated once per argument set).
"""

from __future__ import annotations

import functools
import json
import math
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from annotator.errors import ConfigError, LogError
from annotator.sim.generate import KEEP_EDGE_FRAMES, SimOptions

CAMS = ("head", "left_wrist", "right_wrist")
EXPECTED_TYPES = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/joint_commands": "sensor_msgs/msg/JointState",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/episode_metadata": "std_msgs/msg/String",
    "/sim/truth/object_poses": "geometry_msgs/msg/PoseArray",
}
for _c in CAMS:
    EXPECTED_TYPES.update(
        {
            f"/{_c}/color/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
            f"/{_c}/depth/image_raw": "sensor_msgs/msg/Image",
            f"/{_c}/color/camera_info": "sensor_msgs/msg/CameraInfo",
            f"/sim/{_c}/segmentation": "sensor_msgs/msg/Image",
            f"/sim/{_c}/truth": "sensor_msgs/msg/JointState",
        }
    )
CONFIG_JOINTS = [
    f"{a}_{j}" for a in ("left", "right") for j in (*(f"joint{i}" for i in range(1, 8)), "finger_joint")
]
URDF = (
    Path(__file__).resolve().parent.parent
    / "sample_data"
    / "robots"
    / "bimanual_panda"
    / "bimanual_panda.urdf"
)


def ns(t: Any) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


@functools.cache
def read_mcap(
    path: Path,
) -> tuple[dict[str, str], dict[str, list[tuple[int, Any]]], dict[str, dict[str, str]], str]:
    """Types, decoded messages (log time, msg) per topic, metadata records and the profile of an MCAP."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    types: dict[str, str] = {}
    msgs: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        profile = reader.get_header().profile
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert schema is not None
            types[channel.topic] = schema.name
            msgs[channel.topic].append((message.log_time, decoded))
        fh.seek(0)
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    return types, dict(msgs), meta, profile


def metadata_of(msgs: dict[str, list[tuple[int, Any]]]) -> dict[str, Any]:
    ((_t, m),) = msgs["/episode_metadata"]
    return json.loads(m.data)


def quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def tf_matrix(tr: Any) -> np.ndarray:
    T = np.eye(4)
    q = tr.transform.rotation
    T[:3, :3] = quat_matrix(q.x, q.y, q.z, q.w)
    T[:3, 3] = [tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z]
    return T


# ------------------------------------------------------------------------------------------ options


@pytest.mark.parametrize(
    ("kwargs", "culprit"),
    [
        ({"task": "cooking"}, "--task"),
        ({"variant": 4}, "--variant"),
        ({"episodes": 0}, "--episodes"),
        ({"seconds": 0.1}, "--seconds"),
        ({"resolution": "320by240"}, "--resolution"),
        ({"resolution": "8x8"}, "--resolution"),
        ({"fmt": "bag"}, "--format"),
        ({"seed": -1}, "--seed"),
    ],
)
def test_options_refuse_bad_values_naming_the_option(
    kwargs: dict[str, Any], culprit: str, tmp_path: Path
) -> None:
    args: dict[str, Any] = {
        "task": "food_preparation",
        "variant": 1,
        "episodes": 1,
        "seconds": 6.0,
        "resolution": "320x240",
        "fmt": "mcap",
        "seed": 0,
        "out": tmp_path,
    }
    args.update(kwargs)
    with pytest.raises(ConfigError, match=culprit) as info:
        SimOptions.parse(**args)
    assert "\n" not in str(info.value)


def test_options_parse_and_name_logs(tmp_path: Path) -> None:
    o = SimOptions.parse(
        task="outfit_selection",
        variant=2,
        episodes=3,
        seconds=7,
        resolution="640x480",
        fmt="rosbag1",
        seed=5,
        out=tmp_path,
    )
    assert (o.width, o.height, o.seconds) == (640, 480, 7.0)
    assert o.log_path(2) == tmp_path / "outfit_selection_v2_s5_e002.bag"
    o2 = SimOptions.parse(
        task="food_preparation",
        variant=1,
        episodes=1,
        seconds=6,
        resolution="320x240",
        fmt="rosbag2",
        seed=0,
        out=tmp_path,
    )
    assert o2.log_path(0) == tmp_path / "food_preparation_v1_s0_e000"


# ------------------------------------------------------------------------------------------ the MCAP


def test_mcap_topics_types_metadata(sim_log: Callable[..., Path]) -> None:
    path = sim_log()
    assert path.name == "food_preparation_v1_s0_e000.mcap"
    types, msgs, meta, profile = read_mcap(path)
    assert profile == "ros2"
    assert types == EXPECTED_TYPES
    md = metadata_of(msgs)
    assert json.loads(meta["episode"]["json"]) == md
    for key in (
        "task",
        "variant",
        "instruction",
        "seed",
        "objects",
        "objects_present",
        "targets",
        "assignments",
        "segmentation_labels",
        "dropped_frames",
        "renders",
        "resolution",
        "fps",
        "control_hz",
    ):
        assert key in md, key
    assert md["task"] == "food_preparation" and md["variant"] == 1
    assert md["instruction"] == "I want to eat spicy river food."
    assert sorted(md["objects_present"]) == ["egg", "fish", "pepper", "tomato"]
    assert [o["label"] for o in md["objects"]][-1] == "plate"
    assert md["resolution"] == [160, 120] and md["fps"] == 30.0 and md["control_hz"] == 150
    ids = {o["segmentation_id"] for o in md["objects"]}
    assert len(ids) == len(md["objects"]) and 0 not in ids
    assert {md["segmentation_labels"][str(o["segmentation_id"])] for o in md["objects"]} == {
        o["label"] for o in md["objects"]
    }
    assert {"left_gripper", "right_gripper"} <= set(md["segmentation_labels"].values())
    # the camera images are what their types say
    _t, img = msgs["/head/color/image_raw/compressed"][0]
    assert img.format == "jpeg" and bytes(img.data[:2]) == b"\xff\xd8"
    _t, depth = msgs["/head/depth/image_raw"][0]
    assert (depth.encoding, depth.width, depth.height, depth.step) == ("16UC1", 160, 120, 320)
    _t, seg = msgs["/sim/head/segmentation"][0]
    assert seg.encoding == "mono16"


def test_rates_clocks_and_monotonic_stamps(sim_log: Callable[..., Path]) -> None:
    _types, msgs, _meta, _p = read_mcap(sim_log())
    md = metadata_of(msgs)
    for topic, items in msgs.items():
        stamps = np.array([ns(m.header.stamp) for _t, m in items if hasattr(m, "header")], dtype=np.int64)
        if len(stamps) > 1:
            assert (np.diff(stamps) > 0).all(), topic
        logs = np.array([t for t, _m in items], dtype=np.int64)
        assert (np.diff(logs) >= 0).all(), topic
    # 150 Hz joint stream and 30 Hz cameras, within jitter
    js = np.array([ns(m.header.stamp) for _t, m in msgs["/joint_states"]])
    assert np.median(np.diff(js)) == pytest.approx(1e9 / 150, abs=3e5)
    assert np.abs(np.diff(js) - 1e9 / 150).max() < 2.5e6
    for c in CAMS:
        truth = np.array([ns(m.header.stamp) for _t, m in msgs[f"/sim/{c}/truth"]])
        period = np.diff(truth)
        assert np.median(period) == pytest.approx(1e9 / 30, rel=1e-3), c
        # cameras are not phase-locked to the 150 Hz stream: no capture instant is a joint sample instant
        start = md["start_ns"]
        ticks = (truth - start) * 150 / 1e9
        assert np.abs(ticks - np.round(ticks)).min() > 0.05, c
    phases = {c: ns(msgs[f"/sim/{c}/truth"][0][1].header.stamp) for c in CAMS}
    assert len(set(phases.values())) == 3
    # log time = header stamp + transport delay
    for topic, lo, hi in (
        ("/joint_states", 0.2e6, 2e6),
        ("/head/color/image_raw/compressed", 5e6, 30e6),
        ("/left_wrist/depth/image_raw", 5e6, 30e6),
    ):
        d = np.array([t - ns(m.header.stamp) for t, m in msgs[topic]])
        assert d.min() >= lo and d.max() <= hi, topic
        assert d.std() > 0, topic
    # a realistic Unix epoch
    assert 1.6e18 < js[0] < 2.0e18


def test_dropped_frames_accounting(sim_log: Callable[..., Path]) -> None:
    _types, msgs, _meta, _p = read_mcap(sim_log())
    md = metadata_of(msgs)
    total_dropped = 0
    for c in CAMS:
        truth = msgs[f"/sim/{c}/truth"]
        renders = md["renders"][c]
        dropped = md["dropped_frames"][c]
        total_dropped += len(dropped)
        assert [int(m.header.frame_id) for _t, m in truth] == list(range(renders))
        published = msgs[f"/{c}/color/image_raw/compressed"]
        assert len(published) + len(dropped) == renders, c
        for suffix in ("/depth/image_raw", "/color/camera_info"):
            assert len(msgs[f"/{c}{suffix}"]) == len(published)
        assert len(msgs[f"/sim/{c}/segmentation"]) == len(published)
        # each published frame is one render (header stamp = true instant + < 1 ms jitter), none of the dropped
        t_true = np.array([ns(m.header.stamp) for _t, m in truth])
        kept = np.array([i for i in range(renders) if i not in set(dropped)])
        t_pub = np.array([ns(m.header.stamp) for _t, m in published])
        assert np.abs(t_pub - t_true[kept]).max() <= 1_000_000
        if c == "head":
            edges = set(range(KEEP_EDGE_FRAMES)) | set(range(renders - KEEP_EDGE_FRAMES, renders))
            assert not set(dropped) & edges
    assert len(msgs["/sim/truth/object_poses"]) == md["renders"]["head"]
    # a ~2% fraction is dropped across the three cameras of a 6 s episode (540 renders)
    assert 1 <= total_dropped <= 40


def test_joint_states_carry_all_joints_in_their_own_order(sim_log: Callable[..., Path]) -> None:
    _types, msgs, _meta, _p = read_mcap(sim_log())
    _t, first = msgs["/joint_states"][0]
    names = list(first.name)
    assert set(CONFIG_JOINTS) <= set(names)
    assert {"left_finger_joint2", "right_finger_joint2"} <= set(names)
    assert names[: len(CONFIG_JOINTS)] != CONFIG_JOINTS and names[0].startswith("right_")
    _t, cmd = msgs["/joint_commands"][0]
    assert list(cmd.name) == names
    pos = np.array([m.position for _t, m in msgs["/joint_states"]])
    for arm in ("left", "right"):
        a, b = names.index(f"{arm}_finger_joint"), names.index(f"{arm}_finger_joint2")
        assert np.abs(pos[:, a] - pos[:, b]).max() < 2e-3  # the mimic joint follows
        assert pos[:, a].min() < 0.035 < 0.039 < pos[:, a].max()  # the gripper closed and opened
    # the truth joint vector (config order) of a render lies between the bracketing joint samples
    js_t = np.array([ns(m.header.stamp) for _t, m in msgs["/joint_states"]], dtype=np.float64)
    order = [names.index(n) for n in CONFIG_JOINTS]
    for _t, tr in msgs["/sim/head/truth"][::15]:
        assert list(tr.name) == CONFIG_JOINTS
        t = ns(tr.header.stamp)
        interp = np.array([np.interp(t, js_t, pos[:, k]) for k in order])
        assert np.abs(interp - np.array(tr.position)).max() < 0.02
    # commands are the PD targets: the state follows them
    cpos = np.array([m.position for _t, m in msgs["/joint_commands"]])
    assert np.abs(cpos - pos).max() < 0.2
    assert np.abs(cpos[:, order] - cpos[0, order]).max() > 0.3  # the arms moved


def _ray_ellipsoid(o: np.ndarray, d: np.ndarray, c: np.ndarray, R: np.ndarray, radii: np.ndarray) -> float:
    """Distance along the unit ray o + s d to the first hit of an ellipsoid (centre c, axes R, radii)."""
    ol = (R.T @ (o - c)) / radii
    dl = (R.T @ d) / radii
    a, b, cc = dl @ dl, 2 * ol @ dl, ol @ ol - 1
    disc = b * b - 4 * a * cc
    assert disc > 0
    return float((-b - math.sqrt(disc)) / (2 * a))


def test_projection_segmentation_and_depth_match_the_true_geometry(sim_log: Callable[..., Path]) -> None:
    _types, msgs, _meta, _p = read_mcap(sim_log())
    md = metadata_of(msgs)
    ((_t, tf),) = msgs["/tf_static"]
    tfs = {(t.header.frame_id, t.child_frame_id): tf_matrix(t) for t in tf.transforms}
    T_base_cam = tfs[("base_link", "head_camera_optical_frame")]
    objects = md["objects"]
    truth_t = np.array([ns(m.header.stamp) for _t, m in msgs["/sim/head/truth"]])
    checked = 0
    # the first frame and one at the end (objects at rest, arms away), matched to their render by stamp
    for k in (0, len(msgs["/head/depth/image_raw"]) - 1):
        _t, depth_msg = msgs["/head/depth/image_raw"][k]
        _t, seg_msg = msgs["/sim/head/segmentation"][k]
        _t, info = msgs["/head/color/camera_info"][k]
        K = np.array(info.k).reshape(3, 3)
        W, H = info.width, info.height
        depth = np.frombuffer(bytes(depth_msg.data), dtype="<u2").reshape(H, W)
        seg = np.frombuffer(bytes(seg_msg.data), dtype="<u2").reshape(H, W)
        render = int(np.abs(truth_t - ns(depth_msg.header.stamp)).argmin())
        _t, poses = msgs["/sim/truth/object_poses"][render]
        for obj, pose in zip(objects, poses.poses, strict=True):
            c = np.array([pose.position.x, pose.position.y, pose.position.z])
            R = quat_matrix(pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w)
            size = np.array(obj["size"])
            if obj["label"] == "plate":  # aim at the top surface (a disc of known height)
                c = c + R @ np.array([0.0, 0.0, size[2] / 2])
            p_cam = np.linalg.inv(T_base_cam) @ np.append(c, 1.0)
            u, v = K[0, 0] * p_cam[0] / p_cam[2] + K[0, 2], K[1, 1] * p_cam[1] / p_cam[2] + K[1, 2]
            ui, vi = int(round(u)), int(round(v))
            assert 0 <= ui < W and 0 <= vi < H, obj["label"]
            assert seg[vi, ui] == obj["segmentation_id"], obj["label"]
            # the ray through that pixel centre, in the base frame, hits the true surface at the logged depth
            ray_cam = np.array([(ui - K[0, 2]) / K[0, 0], (vi - K[1, 2]) / K[1, 1], 1.0])
            o = T_base_cam[:3, 3]
            d_base = T_base_cam[:3, :3] @ ray_cam
            unit = d_base / np.linalg.norm(d_base)
            if obj["label"] == "plate":
                normal = R[:, 2]
                s = float(normal @ (c - o) / (normal @ unit))
            elif obj["label"] in ("egg", "tomato", "fish"):
                s = _ray_ellipsoid(
                    o, unit, np.array([pose.position.x, pose.position.y, pose.position.z]), R, size / 2
                )
            else:
                continue
            z_expected = s / np.linalg.norm(d_base)  # depth along the optical axis (ray_cam has z = 1)
            assert depth[vi, ui] / 1000.0 == pytest.approx(z_expected, abs=0.003), obj["label"]
            checked += 1
        # the plate's whole top surface, back-projected with K and the extrinsic, is flat at its height
        plate = objects[-1]
        mask = seg == plate["segmentation_id"]
        ys, xs = np.nonzero(mask & (depth > 0))
        z = depth[ys, xs] / 1000.0
        pts = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)])
        world = (T_base_cam @ pts)[:3].T
        top = poses.poses[-1].position.z + plate["size"][2] / 2
        centre = np.array([poses.poses[-1].position.x, poses.poses[-1].position.y])
        inner = np.linalg.norm(world[:, :2] - centre, axis=1) < plate["size"][0] / 2 - 0.01
        inner &= np.all(
            [
                seg[ys, xs] == seg[np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)]
                for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1))
            ],
            axis=0,
        )
        assert inner.sum() > 30
        assert np.abs(world[inner, 2] - top).mean() < 0.001
        assert np.abs(world[inner, 2] - top).max() < 0.004
    assert checked >= 6


def test_variant1_both_targets_picked_and_placed_on_the_plate(sim_log: Callable[..., Path]) -> None:
    _types, msgs, _meta, _p = read_mcap(sim_log())
    md = metadata_of(msgs)
    assert md["targets"] == ["fish", "pepper"]
    assert set(md["assignments"]) == {"fish", "pepper"}
    assert set(md["assignments"].values()) == {"left", "right"}
    labels = [o["label"] for o in md["objects"]]
    first = msgs["/sim/truth/object_poses"][0][1].poses
    last = msgs["/sim/truth/object_poses"][-1][1].poses
    p0 = np.array([[p.position.x, p.position.y, p.position.z] for p in first])
    p1 = np.array([[p.position.x, p.position.y, p.position.z] for p in last])
    plate = labels.index("plate")
    plate_top = p1[plate, 2] + md["objects"][plate]["size"][2] / 2
    for label, arm in md["assignments"].items():
        i = labels.index(label)
        # the arm on the target's side (+y is left) picked it ...
        assert (p0[i, 1] > 0) == (arm == "left"), label
        # ... and it now lies on the plate
        assert np.linalg.norm(p1[i, :2] - p1[plate, :2]) < md["objects"][plate]["size"][0] / 2, label
        assert plate_top < p1[i, 2] < plate_top + 0.05, label
        assert np.linalg.norm(p1[i] - p0[i]) > 0.1, label
    for label in ("egg", "tomato"):
        i = labels.index(label)
        assert np.linalg.norm(p1[i] - p0[i]) < 0.01, label
    assert np.linalg.norm(p1[plate] - p0[plate]) < 1e-6


def test_variant3_nothing_is_grasped(sim_log: Callable[..., Path]) -> None:
    # 5 s: the arms are back home by 4.6 s
    _types, msgs, _meta, _p = read_mcap(sim_log(variant=3, seconds=5.0))
    md = metadata_of(msgs)
    assert md["assignments"] == {}
    assert sorted(md["objects_present"]) == ["egg", "tomato"]
    first = msgs["/sim/truth/object_poses"][0][1].poses
    last = msgs["/sim/truth/object_poses"][-1][1].poses
    for a, b in zip(first, last, strict=True):
        assert (
            math.dist((a.position.x, a.position.y, a.position.z), (b.position.x, b.position.y, b.position.z))
            < 0.005
        )
    pos = np.array([m.position for _t, m in msgs["/joint_states"]])
    assert np.abs(pos - pos[0]).max() > 0.2  # the arms looked around and came back
    assert np.abs(pos[-1] - pos[0]).max() < 0.05


@pytest.mark.parametrize("fmt", ["rosbag2", "rosbag1"])
def test_bags_read_back_with_anyreader(fmt: str, sim_log: Callable[..., Path]) -> None:
    from rosbags.highlevel import AnyReader

    from annotator import rosmsg

    path = sim_log(fmt=fmt, seconds=1.0)
    assert path.is_dir() if fmt == "rosbag2" else path.suffix == ".bag"
    counts: dict[str, int] = defaultdict(int)
    stamps: dict[str, list[int]] = defaultdict(list)
    with AnyReader([path], default_typestore=rosmsg.TYPESTORE) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == EXPECTED_TYPES
        md: dict[str, Any] = {}
        for conn, _t, raw in reader.messages():
            counts[conn.topic] += 1
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/episode_metadata":
                md = json.loads(msg.data)
            elif hasattr(msg, "header"):
                stamps[conn.topic].append(ns(msg.header.stamp))
            if conn.topic == "/head/depth/image_raw" and counts[conn.topic] == 1:
                depth = np.frombuffer(bytes(msg.data), dtype="<u2").reshape(msg.height, msg.width)
                assert msg.encoding == "16UC1" and 300 < np.median(depth) < 3000
    for topic, s in stamps.items():
        assert (np.diff(s) > 0).all(), topic
    for c in CAMS:
        assert counts[f"/{c}/color/image_raw/compressed"] + len(md["dropped_frames"][c]) == md["renders"][c]
        assert counts[f"/sim/{c}/truth"] == md["renders"][c]
    assert counts["/joint_states"] == counts["/joint_commands"] == 151
    assert md["renders"]["head"] in (29, 30)


def test_same_options_give_identical_logs_and_seeds_differ(tmp_path: Path) -> None:
    from annotator.sim.generate import simulate

    def run(out: str, seed: int) -> Path:
        (p,) = simulate(
            SimOptions.parse(
                task="outfit_selection",
                variant=1,
                episodes=1,
                seconds=0.5,
                resolution="32x24",
                fmt="mcap",
                seed=seed,
                out=tmp_path / out,
            )
        )
        return p

    a, b, c = run("a", 0), run("b", 0), run("c", 1)
    assert a.read_bytes() == b.read_bytes()
    md_a, md_c = metadata_of(read_mcap(a)[1]), metadata_of(read_mcap(c)[1])
    assert md_a["initial_poses"] != md_c["initial_poses"]
    assert md_a["start_ns"] != md_c["start_ns"]
    with pytest.raises(LogError, match="already exists"):
        run("a", 0)


def test_mujoco_cameras_coincide_with_the_urdf_optical_frames() -> None:
    """FK of the URDF (yourdfpy) and MuJoCo's camera poses agree at random joint configurations."""
    import mujoco
    import yourdfpy

    from annotator.sim.scene import CAMERAS, build_scene
    from annotator.sim.tasks import FOOD, sample_layout

    scene = build_scene(FOOD, sample_layout(FOOD, 1, np.random.default_rng(0)), 64, 48)
    data = mujoco.MjData(scene.model)
    urdf = yourdfpy.URDF.load(str(URDF), load_meshes=False, build_scene_graph=True)
    names = list(urdf.actuated_joint_names)
    assert names == CONFIG_JOINTS
    rng = np.random.default_rng(1)
    flip = np.diag([1.0, -1.0, -1.0])
    for _ in range(3):
        q = rng.uniform(-1.0, 1.0, len(names))
        q[names.index("left_joint4")] = q[names.index("right_joint4")] = -1.5
        q[names.index("left_finger_joint")] = q[names.index("right_finger_joint")] = 0.02
        urdf.update_cfg(q)
        for n, v in zip(names, q, strict=True):
            data.qpos[scene.qpos_adr[n]] = v
        mujoco.mj_forward(scene.model, data)
        for cam, (frame, _fovy) in CAMERAS.items():
            T = urdf.get_transform(frame, "base_link")
            cid = scene.camera_ids[cam]
            np.testing.assert_allclose(data.cam_xpos[cid], T[:3, 3], atol=1e-9)
            np.testing.assert_allclose(data.cam_xmat[cid].reshape(3, 3) @ flip, T[:3, :3], atol=1e-9)
        for arm in ("left", "right"):
            T = urdf.get_transform(f"{arm}_tcp", "base_link")
            np.testing.assert_allclose(data.site_xpos[scene.tcp_site[arm]], T[:3, 3], atol=1e-9)


def test_tf_static_matches_the_urdf(sim_log: Callable[..., Path]) -> None:
    import yourdfpy

    _types, msgs, _meta, _p = read_mcap(sim_log())
    ((_t, tf),) = msgs["/tf_static"]
    urdf = yourdfpy.URDF.load(str(URDF), load_meshes=False, build_scene_graph=True)
    pairs = {(t.header.frame_id, t.child_frame_id): tf_matrix(t) for t in tf.transforms}
    assert set(pairs) == {
        ("base_link", "head_camera_optical_frame"),
        ("left_hand", "left_wrist_camera_optical_frame"),
        ("right_hand", "right_wrist_camera_optical_frame"),
    }
    for (parent, child), T in pairs.items():
        np.testing.assert_allclose(T, urdf.get_transform(child, parent), atol=1e-9)
        # optical frame: z forward; the head camera looks down at the table
    z_axis = pairs[("base_link", "head_camera_optical_frame")][:3, 2]
    assert z_axis[0] > 0.3 and z_axis[2] < -0.5


def test_grasped_targets_follow_their_gripper_in_the_ground_truth(sim_log: Callable[..., Path]) -> None:
    """While carried, a target keeps a fixed offset from its arm's TCP (FK of the true joints)."""
    import yourdfpy

    _types, msgs, _meta, _p = read_mcap(sim_log())
    md = metadata_of(msgs)
    labels = [o["label"] for o in md["objects"]]
    urdf = yourdfpy.URDF.load(str(URDF), load_meshes=False, build_scene_graph=True)
    truth = msgs["/sim/head/truth"]
    poses = msgs["/sim/truth/object_poses"]
    assert len(truth) == len(poses)
    t0 = ns(truth[0][1].header.stamp)
    lifted = {label: 0 for label in md["assignments"]}
    offsets: dict[str, list[float]] = {label: [] for label in md["assignments"]}
    for (_a, tr), (_b, pa) in zip(truth, poses, strict=True):
        assert ns(tr.header.stamp) == ns(pa.header.stamp)
        t = (ns(tr.header.stamp) - t0) / 1e9
        if not 2.6 < t < 4.1:  # between lift-off and put-down
            continue
        urdf.update_cfg(np.array(tr.position))
        for label, arm in md["assignments"].items():
            tcp = urdf.get_transform(f"{arm}_tcp", "base_link")[:3, 3]
            p = pa.poses[labels.index(label)].position
            obj = np.array([p.x, p.y, p.z])
            offsets[label].append(float(np.linalg.norm(obj - tcp)))
            lifted[label] += obj[2] > 0.75 + 0.06
    for label, d in offsets.items():
        assert len(d) > 20
        assert max(d) < 0.03, label  # held between the fingers
        assert np.std(d) < 0.004, label  # and rigidly so
        assert lifted[label] > 20, label


def test_cli_sim_reports_a_bad_option_in_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from annotator.cli import main

    monkeypatch.setattr("sys.argv", ["annotate", "sim", "--variant", "7", "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as info:
        main()
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--variant" in err
    assert not any(tmp_path.iterdir())


def test_outfit_v1_both_targets_end_in_the_basket(sim_log: Callable[..., Path]) -> None:
    _types, msgs, _meta, _p = read_mcap(sim_log(task="outfit_selection"))
    md = metadata_of(msgs)
    assert md["instruction"] == "It is a hot day today. Get me something to wear."
    assert set(md["assignments"]) == {"t-shirt", "shorts"}
    assert set(md["assignments"].values()) == {"left", "right"}
    labels = [o["label"] for o in md["objects"]]
    assert labels == ["sweater", "t-shirt", "shorts", "basket"]
    first = msgs["/sim/truth/object_poses"][0][1].poses
    last = msgs["/sim/truth/object_poses"][-1][1].poses
    p0 = np.array([[p.position.x, p.position.y, p.position.z] for p in first])
    p1 = np.array([[p.position.x, p.position.y, p.position.z] for p in last])
    basket = labels.index("basket")
    bsize = np.array(md["objects"][basket]["size"])
    bq = last[basket].orientation
    R = quat_matrix(bq.x, bq.y, bq.z, bq.w)
    for label in ("t-shirt", "shorts"):
        i = labels.index(label)
        local = R.T @ (p1[i] - p1[basket])  # inside the basket's walls, resting low in it
        assert np.all(np.abs(local[:2]) < bsize[:2] / 2), label
        assert -bsize[2] / 2 < local[2] < 0.0, label
        assert p0[i, 2] > p1[i, 2] + 0.05, label  # it came from the raised rack
    sweater = labels.index("sweater")
    assert np.linalg.norm(p1[sweater] - p0[sweater]) < 0.005
