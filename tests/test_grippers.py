"""Any gripper (#14): [robot] grippers names each arm's gripper joint, its open and closed values (either
direction) and its finger pads; the grasp rule and the CoT use them. Tested on a dual xArm7 with the
xArm gripper (tests/data/robots/dual_xarm7: drive_joint 0 = open, 0.85 = closed, four knuckle links on
the hand), at the level of forward kinematics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from annotator.config import load_pipeline
from annotator.errors import ConfigError

XARM = Path(__file__).resolve().parent / "data" / "robots" / "dual_xarm7" / "dual_xarm7.urdf"
ARM = [f"joint{i}" for i in range(1, 8)]
JOINTS = [f"left_{j}" for j in ARM] + ["left_drive_joint"] + [f"right_{j}" for j in ARM] + ["right_drive_joint"]
GRIPPERS = """
[[robot.grippers]]
joint = "left_drive_joint"
open = 0.0
closed = 0.85
finger_links = ["left_left_finger", "left_right_finger"]

[[robot.grippers]]
joint = "right_drive_joint"
open = 0.0
closed = 0.85
finger_links = ["right_left_finger", "right_right_finger"]
"""


def _pipeline(tmp_path: Path, grippers: str = GRIPPERS, name: str = "xarm.toml") -> Path:
    joints = ", ".join(f'"{j}"' for j in JOINTS)
    text = f"""
[robot]
urdf = "{XARM}"
base_frame = "base_link"
joints = [{joints}]
end_effectors = ["left_link_tcp", "right_link_tcp"]
{grippers}
[cameras.head]
rgb = "/head/color/image_raw"
depth = "/head/depth/image_raw"
info = "/head/color/camera_info"
frame = "base_link"

[streams]
joint_state = "/joint_states"
"""
    path = tmp_path / name
    path.write_text(text)
    return path


def _graph_inputs(cfg, q: np.ndarray):  # type: ignore[no-untyped-def]
    """The graph's per-episode inputs for joint vectors ``q`` (F, J): FK of the nodes and the fingers."""
    from annotator.kinematics import RobotModel
    from annotator.perception.inputs import GraphInputs

    model = RobotModel.from_config(cfg.robot)
    layout = model.graph_layout()
    fingers = [link for ee in cfg.robot.end_effectors for link in model.gripper(ee).finger_links]
    links = list(dict.fromkeys([*layout.links, *fingers]))
    T = model.link_poses(q, links)
    link_T = {link: T[:, i] for i, link in enumerate(links)}
    robot = np.stack([link_T[link][:, :3, 3] for link in layout.links], axis=1)
    n = len(q)
    return GraphInputs("ep", None, np.arange(n), np.arange(n) * 33_000_000, q, np.ones(n, bool), model, layout,
                       robot, {}, {}, {}, {}, {}, Path(), link_T)


def _reach_down() -> np.ndarray:
    """Both arms bent so that the TCP points down over the table; the grippers open (drive 0)."""
    arm = [0.0, 0.4, 0.0, 1.2, 0.0, 0.8, 0.0]
    return np.array(arm + [0.0] + arm + [0.0], dtype=np.float64)


def test_xarm_gripper_config_is_used_by_the_kinematics(tmp_path: Path) -> None:
    from annotator.kinematics import RobotModel

    cfg = load_pipeline(_pipeline(tmp_path))
    g = RobotModel.from_config(cfg.robot).gripper("left_link_tcp")
    assert g.joints == ("left_drive_joint",) and g.finger_links == ("left_left_finger", "left_right_finger")
    assert (g.open, g.closed) == (0.0, 0.85)
    np.testing.assert_allclose(g.closure(np.array([0.0, 0.425, 0.85])), [0.0, 0.5, 1.0])
    # Without [robot] grippers the URDF says nothing of the direction: the hand carries four knuckle links.
    bare = RobotModel.from_config(load_pipeline(_pipeline(tmp_path, "", "bare.toml")).robot).gripper("left_link_tcp")
    assert len(bare.finger_links) == 4 and all("knuckle" in link for link in bare.finger_links)


def test_grasp_rule_with_the_xarm_gripper(tmp_path: Path) -> None:
    from annotator.perception.grasp import gripper_states, held_by

    cfg = load_pipeline(_pipeline(tmp_path))
    q = np.stack([_reach_down(), _reach_down()])
    q[1, JOINTS.index("left_drive_joint")] = 0.5  # closing on something
    inp = _graph_inputs(cfg, q)
    g = gripper_states(inp, cfg)
    assert not g.unusable
    np.testing.assert_allclose(g.closure[:, 0], [0.0, 0.5 / 0.85])
    # The finger pads' distance is the opening: it shrinks as drive_joint rises (0 = open).
    assert g.opening[1, 0] < g.opening[0, 0] - 0.01
    # The closing axis runs between the two fingers, perpendicular to the approach direction.
    assert abs(float(g.axis[1, 0] @ g.approach[1, 0])) < 1e-9
    # A 3 cm ball centred on the left TCP, between the fingers: held by the left gripper (index 0).
    rng = np.random.default_rng(0)
    ball = rng.normal(size=(300, 3))
    ball = 0.015 * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    tcp = inp.robot_positions[1, inp.layout.end_effector_nodes[0]]
    assert held_by(tcp + ball, g, 1, 0.05) == 0
    # The same ball 12 cm beside the fingers (along the closing axis): not held.
    assert held_by(tcp + 0.12 * g.axis[1, 0] + ball, g, 1, 0.05) is None

    # Without [robot] grippers the rule cannot use the xArm gripper, and says so (it was skipped silently).
    bare = load_pipeline(_pipeline(tmp_path, "", "bare.toml"))
    gb = gripper_states(_graph_inputs(bare, q), bare)
    why = dict(gb.unusable)
    assert set(why) == {"left_link_tcp", "right_link_tcp"}
    assert "4 finger links" in why["left_link_tcp"] and "[robot] grippers" in why["left_link_tcp"]
    assert held_by(tcp + ball, gb, 1, 0.05) is None


def test_cot_grasp_events_with_a_gripper_that_closes_upwards(tmp_path: Path) -> None:
    from annotator.cot.inputs import CotInputs, FrameView, GraphDetection, resolve_arms
    from annotator.cot.motion import grasp_events

    drive = [0.0, 0.0, 0.3, 0.55, 0.55, 0.55, 0.2, 0.0, 0.0]  # open, close on the cup, open again (back within 5% of open at 7)
    q = np.tile(_reach_down(), (len(drive), 1))
    q[:, JOINTS.index("left_drive_joint")] = drive
    cup = GraphDetection("cup", 0.9, (0.0, 0.0, 10.0, 10.0), (0.5, 0.3, 0.1))
    frames = tuple(FrameView(i, (cup,), ((0.5, 0.3, 0.12), (0.5, -0.3, 0.3))) for i in range(len(drive)))
    cfg = load_pipeline(_pipeline(tmp_path))
    arms = resolve_arms(cfg)
    assert [a.gripper_joint for a in arms] == ["left_drive_joint", "right_drive_joint"]
    events = grasp_events(CotInputs("ep", frames, q, tuple(JOINTS), arms), cfg.cot)
    assert [(e.arm, e.close_frame, e.open_frame, e.label) for e in events] == [("left", 2, 7, "cup")]
    # Without [robot] grippers no joint of the arm is named like a finger: a one-line error, not a silent skip.
    bare = load_pipeline(_pipeline(tmp_path, "", "bare.toml"))
    with pytest.raises(ConfigError, match=r"\[cot\] gripper_joints: no joint of arm 'left'.*set \[robot\] grippers"):
        resolve_arms(bare)
    # Named only as [cot] gripper_joints, the joint is read as a Panda finger in metres (closed below
    # 0.036): drive 0 = open looks closed, and the "grasp" is found where the gripper opened (frame 7).
    legacy_cfg = load_pipeline(_pipeline(tmp_path, '[cot]\ngripper_joints = ["left_drive_joint", "right_drive_joint"]\n',
                                         "legacy.toml"))
    legacy = grasp_events(CotInputs("ep", frames, q, tuple(JOINTS), resolve_arms(legacy_cfg)), legacy_cfg.cot)
    assert [(e.close_frame, e.open_frame) for e in legacy] == [(7, None)]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace('joint = "right_drive_joint"', 'joint = "right_joint9"'),
         r"\[robot\] grippers\[1\] joint: 'right_joint9' is not in \[robot\] joints"),
        (lambda s: s.replace("closed = 0.85", "closed = 0.0", 1),
         r"\[robot\] grippers\[0\] open/closed: need two different finite joint values"),
        (lambda s: s.replace('finger_links = ["left_left_finger", "left_right_finger"]',
                             'finger_links = ["left_left_finger"]'),
         r"\[robot\] grippers\[0\] finger_links: need two links"),
        (lambda s: s.replace(GRIPPERS.split("\n\n")[1], ""),
         r"\[robot\] grippers: need one per \[robot\] end_effectors entry"),
        (lambda s: s.replace('"left_right_finger"]', '"left_pad"]'),
         r"\[robot\] grippers finger_links names link 'left_pad', which the URDF lacks"),
    ],
)
def test_bad_gripper_config_is_one_line(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    from annotator.kinematics import RobotModel

    path = tmp_path / "bad.toml"
    path.write_text(edit(_pipeline(tmp_path).read_text()))
    with pytest.raises(Exception, match=message) as err:
        RobotModel.from_config(load_pipeline(path).robot)
    from annotator.errors import RobotModelError

    assert "\n" not in str(err.value)
    assert isinstance(err.value, ConfigError | RobotModelError)
    assert str(path) in str(err.value) or str(XARM) in str(err.value)
