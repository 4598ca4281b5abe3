"""Forward kinematics against independent implementations, on real URDFs and real joint states."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from annotator.errors import GeometryError, RobotModelError
from annotator.geometry import quat_xyzw_to_matrix, transform_points
from annotator.kinematics import (
    RobotModel,
    camera_poses,
    resolve_mount,
)
from tests.conftest import REALDATA, ROOT

BAXTER = REALDATA / "robots" / "baxter" / "baxter_description" / "urdf" / "baxter.urdf"
WX200 = REALDATA / "robots" / "interbotix_xsarm" / "wx200.urdf"
WX200_BAG = REALDATA / "logs" / "interbotix_wx200_waist_diagnostics.bag"
BAXTER_JOINTS = [f"{s}_{j}" for s in ("left", "right") for j in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")]
WX_JOINTS = ["waist", "shoulder", "elbow", "wrist_angle", "wrist_rotate", "gripper", "left_finger"]


def _yourdfpy(urdf: Path):  # type: ignore[no-untyped-def]
    import yourdfpy

    return yourdfpy.URDF.load(str(urdf), load_meshes=False, load_collision_meshes=False, build_scene_graph=True)


def test_baxter_both_arms_match_yourdfpy() -> None:
    model = RobotModel(BAXTER, "base", BAXTER_JOINTS, ["left_gripper", "right_gripper"])
    rng = np.random.default_rng(7)
    q = rng.uniform(-1.5, 1.5, size=(20, len(BAXTER_JOINTS)))
    links = ["left_gripper", "right_gripper", "left_lower_elbow", "right_wrist", "left_hand_camera"]
    ours = model.link_poses(q, links)
    ref = _yourdfpy(BAXTER)
    for f in range(len(q)):
        cfg = {n: float(v) for n, v in zip(BAXTER_JOINTS, q[f], strict=True)}
        cfg["head_pan"] = 0.0
        ref.update_cfg(cfg)
        for i, link in enumerate(links):
            T = ref.get_transform(link, "base")
            np.testing.assert_allclose(ours[f, i], T, atol=1e-6, err_msg=f"frame {f} link {link}")
    # The arms really moved: the grippers cover a large workspace.
    assert np.ptp(ours[:, 0, :3, 3], axis=0).max() > 0.5


def test_baxter_graph_layout_follows_each_arm() -> None:
    model = RobotModel(BAXTER, "base", BAXTER_JOINTS, ["left_gripper", "right_gripper"])
    layout = model.graph_layout()
    assert layout.labels[:8] == (*BAXTER_JOINTS[:7], "left_gripper")
    assert layout.types.count("end_effector") == 2 and layout.end_effector_nodes == (7, 15)
    assert (7, 8) not in layout.edges and (6, 7) in layout.edges and len(layout.edges) == 14


def _wx200_states() -> tuple[list[str], np.ndarray]:
    from rosbags.highlevel import AnyReader

    rows = []
    names: list[str] = []
    with AnyReader([WX200_BAG]) as reader:
        conns = [c for c in reader.connections if c.topic == "/wx200/joint_states"]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            names = list(msg.name)
            rows.append(np.asarray(msg.position, dtype=np.float64))
    return names, np.stack(rows)


def test_wx200_real_joint_states_match_yourdfpy_with_mimic_finger() -> None:
    names, states = _wx200_states()
    assert len(states) > 10_000
    col = [names.index(j) for j in WX_JOINTS]
    q = states[:, col]  # the bag order is not ours: map by name
    model = RobotModel(WX200, "wx200/base_link", WX_JOINTS, ["wx200/ee_gripper_link"])
    links = ["wx200/ee_gripper_link", "wx200/right_finger_link", "wx200/left_finger_link", "wx200/wrist_link"]
    ours = model.link_poses(q, links)  # every frame, one call
    assert ours.shape == (len(q), 4, 4, 4)
    ref = _yourdfpy(WX200)
    for f in range(0, len(q), 53):
        ref.update_cfg({n: float(v) for n, v in zip(WX_JOINTS, q[f], strict=True)})
        for i, link in enumerate(links):
            np.testing.assert_allclose(ours[f, i], ref.get_transform(link, "wx200/base_link"), atol=1e-6)
    assert ours[:, 0, :3, 3].std(axis=0).max() > 1e-2  # the waist test really moves the arm


def test_mimic_joint_is_filled_from_the_mimicked_joint() -> None:
    model = RobotModel(WX200, "wx200/base_link", WX_JOINTS, ["wx200/ee_gripper_link"])
    q = np.zeros((2, len(WX_JOINTS)))
    q[1, WX_JOINTS.index("left_finger")] = 0.03
    th = model.chain_inputs(q)
    params = model._param_names
    assert th[1, params.index("right_finger")] == pytest.approx(-0.03)
    d = model.positions(q, ["wx200/right_finger_link"])[:, 0]
    assert np.linalg.norm(d[1] - d[0]) == pytest.approx(0.03, abs=1e-9)


def test_wrong_names_raise_robot_model_error_naming_link_and_urdf() -> None:
    with pytest.raises(RobotModelError, match=r"baxter\.urdf.*'left_tcp'"):
        RobotModel(BAXTER, "base", BAXTER_JOINTS, ["left_tcp", "right_gripper"])
    with pytest.raises(RobotModelError, match=r"'left_elbow'"):
        RobotModel(BAXTER, "base", ["left_elbow"], ["left_gripper"])
    with pytest.raises(RobotModelError, match="not found"):
        RobotModel(Path("/nonexistent/robot.urdf"), "base", BAXTER_JOINTS, [])
    model = RobotModel(BAXTER, "base", BAXTER_JOINTS, ["left_gripper"])
    # The head camera moves with head_pan, which the state vector lacks: refuse, don't guess zero.
    with pytest.raises(RobotModelError, match="head_pan"):
        model.link_poses(np.zeros((1, 14)), ["head_camera"])


def test_camera_mount_walks_tf_static_to_a_moving_link() -> None:
    model = RobotModel(BAXTER, "base", BAXTER_JOINTS, ["left_gripper"])
    tf = [
        {"parent": "left_hand", "child": "cam_link", "translation": [0.0, 0.05, 0.02], "rotation_xyzw": [0, 0, 0, 1]},
        {"parent": "cam_link", "child": "cam_optical", "translation": [0.0, 0.0, 0.0],
         "rotation_xyzw": [-0.5, 0.5, -0.5, 0.5]},
    ]
    mount = resolve_mount(model, tf, "cam_optical")
    assert mount.link == "left_hand" and mount.path == ("cam_optical", "cam_link", "left_hand")
    q = np.random.default_rng(1).uniform(-1, 1, (5, 14))
    T = camera_poses(model, mount, q)
    T_hand = model.link_poses(q, ["left_hand"])[:, 0]
    expected = transform_points(T_hand, np.array([0.0, 0.05, 0.02]))
    np.testing.assert_allclose(T[:, :3, 3], expected, atol=1e-12)
    # optical z (forward) = link x
    np.testing.assert_allclose(T[:, :3, 2], T_hand[:, :3, 0], atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix([-0.5, 0.5, -0.5, 0.5])[:, 2], [1, 0, 0], atol=1e-12)
    with pytest.raises(GeometryError, match="nowhere_frame"):
        resolve_mount(model, tf, "nowhere_frame")
    with pytest.raises(GeometryError, match="'mystery'"):
        resolve_mount(model, [{"parent": "mystery", "child": "c", "translation": [0, 0, 0],
                               "rotation_xyzw": [0, 0, 0, 1]}], "c")



def test_one_tf_walk_is_strict_about_loops_for_the_graph_and_the_shards() -> None:
    """/tf_static is walked once (kinematics.walk_tf_static): the shards' info.json extrinsics use the
    graph's walk, so a loop is an error there too (the shards used to stop silently, issue #12)."""
    from dataclasses import replace

    from annotator.config import load_pipeline
    from annotator.kinematics import walk_tf_static
    from annotator.shards.meta import camera_mounts

    def rec(parent: str, child: str, x: float) -> dict[str, object]:
        return {"parent": parent, "child": child, "translation": [x, 0.0, 0.0], "rotation_xyzw": [0, 0, 0, 1]}

    chain = [rec("base_link", "mount", 0.5), rec("mount", "cam", 0.25)]
    end, T, path = walk_tf_static(chain, "/cam", "base_link")
    assert (end, path) == ("base_link", ("cam", "mount", "base_link"))
    np.testing.assert_allclose(T[:3, 3], [0.75, 0.0, 0.0])
    loop = [rec("a", "cam", 0.1), rec("b", "a", 0.1), rec("a", "b", 0.1)]
    with pytest.raises(GeometryError, match="loop through 'a'"):
        walk_tf_static(loop, "cam", "base_link", "tf_static.json")

    cfg = load_pipeline(ROOT / "pipelines" / "sim_food_preparation.toml")
    cfg = replace(cfg, cameras={"head": replace(cfg.cameras["head"], frame="cam")})
    got = camera_mounts(cfg, chain, ["head"], "tf_static.json")["head"]
    assert got["parent"] == "base_link" and got["static"] is True
    assert got["T_parent_cam"][3] == pytest.approx(0.75)
    assert camera_mounts(cfg, [], ["head"], "x")["head"] == {"parent": None, "T_parent_cam": None, "static": False}
    with pytest.raises(GeometryError, match="tf_static.json: frame 'cam'"):
        camera_mounts(cfg, loop, ["head"], "tf_static.json")


SIM_URDF = ROOT / "sample_data" / "robots" / "bimanual_panda" / "bimanual_panda.urdf"
SIM_LINKS_EXTRA = ["left_leftfinger", "left_rightfinger", "right_rightfinger", "head_camera_optical_frame",
                   "left_wrist_camera_optical_frame", "right_wrist_camera_optical_frame"]


def _sim_fk_error(q: np.ndarray) -> float:
    """Max |FK − MuJoCo| (m) over frames ``q`` (config order) for every graph node and camera frame."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import re

    import mujoco

    from annotator.config import load_pipeline
    from annotator.sim.scene import load_robot_spec
    from tests.conftest import pipeline_for

    cfg = load_pipeline(pipeline_for("food_preparation"))
    model = RobotModel.from_config(cfg.robot)
    links = [*model.graph_layout().links, *SIM_LINKS_EXTRA]
    ours = model.positions(q, links)
    mj = load_robot_spec(SIM_URDF).compile()
    data = mujoco.MjData(mj)
    text = SIM_URDF.read_text()
    mimic = {m.group(1): (m.group(2), float(m.group(3)), float(m.group(4))) for m in re.finditer(
        r'<joint name="([^"]+)"[^>]*>(?:(?!</joint>).)*?<mimic joint="([^"]+)" multiplier="([^"]+)" '
        r'offset="([^"]+)"', text, flags=re.S)}
    assert mimic, "the sim URDF's fingers are mimic joints"

    def adr(name: str) -> int:
        return int(mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)])

    cols = [adr(j) for j in cfg.robot.joints]
    ids = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, link) for link in links]
    assert min(ids) >= 0
    base = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, cfg.robot.base_frame)
    worst = 0.0
    for f in range(len(q)):
        data.qpos[:] = 0.0
        data.qpos[cols] = q[f]
        for j, (src, mult, off) in mimic.items():
            data.qpos[adr(j)] = mult * q[f, list(cfg.robot.joints).index(src)] + off
        mujoco.mj_kinematics(mj, data)
        R = data.xmat[base].reshape(3, 3)
        p = (data.xpos[ids] - data.xpos[base]) @ R
        worst = max(worst, float(np.abs(p - ours[f]).max()))
    return worst


def test_sim_robot_fk_matches_mujoco_on_random_configurations() -> None:
    rng = np.random.default_rng(11)
    q = rng.uniform(-1.5, 1.5, (50, 16))
    q[:, [7, 15]] = rng.uniform(0, 0.04, (50, 2))
    assert _sim_fk_error(q) < 1e-5


def test_sim_robot_fk_matches_mujoco_over_an_episode(staged_work) -> None:  # type: ignore[no-untyped-def]
    """FK of the pipeline URDF against MuJoCo's body positions for every frame's joint vector."""
    import pyarrow.parquet as pq

    from annotator.workdir import Workdir

    work = Workdir(staged_work("align"))
    (episode,) = work.episodes()
    frames = pq.read_table(work.stage_dir(episode, "align") / "frames.parquet", columns=["state"])
    q = np.array(frames.column("state").to_pylist(), dtype=np.float64)
    q = q[np.isfinite(q).all(axis=1)]
    assert len(q) > 30 and np.ptp(q, axis=0).max() > 0.1
    assert _sim_fk_error(q) < 1e-5


def _mujoco_from_urdf(mujoco, text: str):  # type: ignore[no-untyped-def]
    """Load a URDF into MuJoCo keeping every link a body (no fusing of fixed joints), geometry dropped."""
    import re

    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    text = re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)
    text = re.sub(r"<mujoco>.*?</mujoco>", "", text, flags=re.S)
    m = re.search(r"<robot[^>]*>", text)
    assert m is not None
    opts = '<mujoco><compiler fusestatic="false" discardvisual="true" inertiafromgeom="false" balanceinertia="true"/></mujoco>'
    return mujoco.MjModel.from_xml_string(text[: m.end()] + opts + text[m.end():])


def test_mujoco_reference_loader_agrees_on_a_real_urdf() -> None:
    """The MuJoCo reference used for the sim robot, checked on the WidowX with its mimic finger."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    mj_model = _mujoco_from_urdf(mujoco, WX200.read_text())
    data = mujoco.MjData(mj_model)
    model = RobotModel(WX200, "wx200/base_link", WX_JOINTS, ["wx200/ee_gripper_link"])
    links = ["wx200/ee_gripper_link", "wx200/wrist_link", "wx200/left_finger_link"]
    q = np.random.default_rng(3).uniform(-1, 1, (20, len(WX_JOINTS)))
    q[:, -1] = np.abs(q[:, -1]) * 0.03
    ours = model.positions(q, links)
    ids = [mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, link) for link in links]
    base = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "wx200/base_link")
    adr = [mj_model.jnt_qposadr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in WX_JOINTS]
    for f in range(len(q)):
        data.qpos[:] = 0.0
        data.qpos[adr] = q[f]
        mujoco.mj_kinematics(mj_model, data)
        R = data.xmat[base].reshape(3, 3) if base >= 0 else np.eye(3)
        p0 = data.xpos[base] if base >= 0 else np.zeros(3)
        np.testing.assert_allclose((data.xpos[ids] - p0) @ R, ours[f], atol=1e-9)


def test_gripper_fingers_found_from_the_urdf_tree() -> None:
    wx = RobotModel(WX200, "wx200/base_link", WX_JOINTS, ["wx200/ee_gripper_link"])
    g = wx.gripper("wx200/ee_gripper_link")
    assert g.joints == ("left_finger",) and g.limits == ((0.015, 0.037),)
    assert set(g.finger_links) == {"wx200/left_finger_link", "wx200/right_finger_link"}  # the mimic one too
    baxter = RobotModel(BAXTER, "base", BAXTER_JOINTS, ["left_gripper"])
    assert baxter.gripper("left_gripper").joints == ()  # Baxter's URDF has no finger joints
