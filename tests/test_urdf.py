"""URDFs as ROS loads them (issue #14): transmissions, gazebo and vendor tags are ignored; a broken
URDF is refused with one line that says what is wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from annotator.errors import RobotModelError
from annotator.kinematics import RobotModel

# An excerpt of the PR2 description as its pre-Hydro xacro expands it: old-style transmissions (type
# attribute, PR2 gripper transmission with gap_joint), gazebo blocks with namespaced plugins, plus a
# new-style transmission, ros2_control and a vendor tag.
PR2_STYLE = """<?xml version="1.0"?>
<robot name="pr2" xmlns:controller="http://playerstage.sourceforge.net/gazebo/xmlschema/#controller"
       xmlns:xacro="http://ros.org/wiki/xacro">
  <material name="Grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="base_link">
    <inertial><mass value="116.0"/><origin xyz="-0.061 0 0.1465"/>
      <inertia ixx="5.652" ixy="-0.009" ixz="1.293" iyy="5.669" iyz="-0.007" izz="3.683"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><box size="0.65 0.65 0.3"/></geometry><material name="Grey"/></visual>
  </link>
  <gazebo reference="base_link"><material>PR2/Grey</material><selfCollide>false</selfCollide></gazebo>
  <joint name="torso_lift_joint" type="prismatic">
    <axis xyz="0 0 1"/><limit effort="10000" lower="0.0" upper="0.33" velocity="0.013"/>
    <safety_controller k_position="100" k_velocity="2000000" soft_lower_limit="0.0115" soft_upper_limit="0.325"/>
    <calibration falling="0.00475"/><dynamics damping="20000.0"/>
    <origin rpy="0 0 0" xyz="-0.05 0 0.739675"/>
    <parent link="base_link"/><child link="torso_lift_link"/>
  </joint>
  <link name="torso_lift_link"/>
  <transmission name="torso_lift_trans" type="pr2_mechanism_model/SimpleTransmission">
    <actuator name="torso_lift_motor"/><joint name="torso_lift_joint"/>
    <mechanicalReduction>-52143.33</mechanicalReduction>
  </transmission>
  <joint name="r_shoulder_pan_joint" type="revolute">
    <axis xyz="0 0 1"/><limit effort="30" lower="-2.2853981634" upper="0.714601836603" velocity="2.088"/>
    <origin rpy="0 0 0" xyz="0.0 -0.188 0.0"/>
    <parent link="torso_lift_link"/><child link="r_shoulder_pan_link"/>
  </joint>
  <link name="r_shoulder_pan_link"/>
  <transmission name="r_shoulder_pan_trans" type="pr2_mechanism_model/SimpleTransmission">
    <actuator name="r_shoulder_pan_motor"/><joint name="r_shoulder_pan_joint"/>
    <mechanicalReduction>63.16</mechanicalReduction>
  </transmission>
  <joint name="r_shoulder_lift_joint" type="revolute">
    <axis xyz="0 1 0"/><limit effort="30" lower="-0.5236" upper="1.3963" velocity="2.082"/>
    <origin rpy="0 0 0" xyz="0.1 0 0"/>
    <parent link="r_shoulder_pan_link"/><child link="r_shoulder_lift_link"/>
  </joint>
  <link name="r_shoulder_lift_link"/>
  <transmission name="r_shoulder_lift_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="r_shoulder_lift_joint"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="r_shoulder_lift_motor"><mechanicalReduction>61.89</mechanicalReduction></actuator>
  </transmission>
  <joint name="r_elbow_flex_joint" type="revolute">
    <axis xyz="0 1 0"/><limit effort="30" lower="-2.3213" upper="0.0" velocity="3.3"/>
    <origin rpy="0 0 0" xyz="0.4 0 0"/>
    <parent link="r_shoulder_lift_link"/><child link="r_elbow_flex_link"/>
  </joint>
  <link name="r_elbow_flex_link"/>
  <joint name="r_gripper_joint" type="prismatic">
    <axis xyz="0 1 0"/><limit effort="1000.0" lower="0.0" upper="0.088" velocity="0.2"/>
    <origin rpy="0 0 0" xyz="0.3215 0 0"/>
    <parent link="r_elbow_flex_link"/><child link="r_gripper_palm_link"/>
  </joint>
  <link name="r_gripper_palm_link"/>
  <transmission name="r_gripper_trans" type="pr2_mechanism_model/PR2GripperTransmission">
    <actuator name="r_gripper_motor"/>
    <gap_joint L0="0.0375528" a="0.0683698" b="0.0433849" gear_ratio="40.095" h="0.0" mechanical_reduction="1.0"
               name="r_gripper_joint" phi0="0.518518122146" r="0.0915" screw_reduction="0.004" t0="-0.0001914"
               theta0="0.0628824676201"/>
    <use_simulated_gripper_joint/>
    <passive_joint name="r_gripper_l_finger_joint"/>
  </transmission>
  <gazebo>
    <controller:gazebo_ros_controller_manager name="gazebo_ros_controller_manager" plugin="libgazebo_ros_controller_manager.so">
      <alwaysOn>true</alwaysOn><updateRate>1000.0</updateRate>
    </controller:gazebo_ros_controller_manager>
  </gazebo>
  <ros2_control name="pr2" type="system"><hardware><plugin>mock_components/GenericSystem</plugin></hardware></ros2_control>
  <vendor_calibration date="2010-06-01" serial="pr2-1024"/>
</robot>
"""
JOINTS = ["torso_lift_joint", "r_shoulder_pan_joint", "r_shoulder_lift_joint", "r_elbow_flex_joint", "r_gripper_joint"]


def test_pr2_style_urdf_loads_and_matches_yourdfpy(tmp_path: Path) -> None:
    import yourdfpy

    path = tmp_path / "pr2.urdf"
    path.write_text(PR2_STYLE)
    model = RobotModel(path, "base_link", JOINTS, end_effectors=["r_gripper_palm_link"])
    ref = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    rng = np.random.default_rng(3)
    q = rng.uniform([0.0, -2.2, -0.5, -2.3, 0.0], [0.33, 0.7, 1.39, 0.0, 0.088], size=(6, 5))
    got = model.link_poses(q, ["r_elbow_flex_link", "r_gripper_palm_link"])
    for f in range(len(q)):
        ref.update_cfg(dict(zip(JOINTS, q[f], strict=True)))
        for k, link in enumerate(["r_elbow_flex_link", "r_gripper_palm_link"]):
            np.testing.assert_allclose(got[f, k], ref.get_transform(link, "base_link"), atol=1e-12)


BROKEN = {
    "not XML": (lambda t: t.replace("</robot>", ""), "not well-formed XML at line"),
    "not a robot": (lambda t: t.replace("<robot name", "<sdf name").replace("</robot>", "</sdf>"), "not <robot>"),
    "joint without child": (
        lambda t: t.replace('<child link="r_elbow_flex_link"/>', ""),
        "joint 'r_elbow_flex_joint' has no <child link",
    ),
    "undefined link": (
        lambda t: t.replace('<parent link="r_elbow_flex_link"/>', '<parent link="r_elbo_flex_link"/>'),
        "joint 'r_gripper_joint' names parent link 'r_elbo_flex_link', which the URDF does not define",
    ),
    "joint type": (
        lambda t: t.replace('name="r_elbow_flex_joint" type="revolute"', 'name="r_elbow_flex_joint" type="hinge"'),
        "joint 'r_elbow_flex_joint' has type 'hinge'",
    ),
    "revolute without limit": (
        lambda t: t.replace('<limit effort="30" lower="-2.3213" upper="0.0" velocity="3.3"/>', ""),
        "revolute joint 'r_elbow_flex_joint' has no <limit>",
    ),
    "two roots": (
        lambda t: t.replace('<link name="r_gripper_palm_link"/>', '<link name="r_gripper_palm_link"/><link name="stray"/>'),
        "2 root links (base_link, stray)",
    ),
    "duplicate link": (
        lambda t: t.replace('<link name="r_gripper_palm_link"/>', '<link name="r_gripper_palm_link"/>' * 2),
        "link 'r_gripper_palm_link' is defined twice",
    ),
    "two parents": (
        lambda t: t.replace('<child link="r_gripper_palm_link"/>', '<child link="r_elbow_flex_link"/>'),
        "link 'r_elbow_flex_link' is the child of two joints",
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_urdf_says_what_is_wrong(tmp_path: Path, case: str) -> None:
    edit, expected = BROKEN[case]
    path = tmp_path / "broken.urdf"
    path.write_text(edit(PR2_STYLE))
    with pytest.raises(RobotModelError) as err:
        RobotModel(path, "base_link", JOINTS)
    text = str(err.value)
    assert text.startswith(str(path)) and expected in text and "\n" not in text
    assert "transmission" not in text and "gazebo" not in text  # never blames what ROS ignores
