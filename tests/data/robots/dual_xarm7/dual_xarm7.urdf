<?xml version="1.0"?>
<!-- Two UFACTORY xArm7 arms with the xArm gripper on one base (kinematics only).
     Joint origins, axes and limits transcribed from xArm-Developer/xarm_ros, xarm_description:
     urdf/xarm7/xarm7.urdf.xacro (xarm7 macro) and urdf/gripper/xarm_gripper.urdf.xacro, BSD-3-Clause
     (see LICENSE); each arm prefixed left_/right_ as xarm_ros dual-arm launches do, meshes and
     inertials left out. The gripper: drive_joint 0 = open, 0.85 = closed; five mimic joints
     (two outer knuckles with the fingers on them, two inner knuckles). -->
<robot name="dual_xarm7">
  <link name="base_link"/>
  <joint name="left_base_joint" type="fixed"><parent link="base_link"/><child link="left_link_base"/><origin xyz="0 0.3 0" rpy="0 0 0"/></joint>
  <link name="left_link_base"/>
  <link name="left_link1"/>
  <link name="left_link2"/>
  <link name="left_link3"/>
  <link name="left_link4"/>
  <link name="left_link5"/>
  <link name="left_link6"/>
  <link name="left_link7"/>
  <link name="left_link_eef"/>
  <link name="left_xarm_gripper_base_link"/>
  <link name="left_link_tcp"/>
  <link name="left_left_outer_knuckle"/>
  <link name="left_left_finger"/>
  <link name="left_left_inner_knuckle"/>
  <link name="left_right_outer_knuckle"/>
  <link name="left_right_finger"/>
  <link name="left_right_inner_knuckle"/>
  <joint name="left_joint1" type="revolute"><parent link="left_link_base"/><child link="left_link1"/><origin xyz="0 0 0.267" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint2" type="revolute"><parent link="left_link1"/><child link="left_link2"/><origin xyz="0 0 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-2.059" upper="2.0944" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint3" type="revolute"><parent link="left_link2"/><child link="left_link3"/><origin xyz="0 -0.293 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint4" type="revolute"><parent link="left_link3"/><child link="left_link4"/><origin xyz="0.0525 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-0.19198" upper="3.927" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint5" type="revolute"><parent link="left_link4"/><child link="left_link5"/><origin xyz="0.0775 -0.3425 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint6" type="revolute"><parent link="left_link5"/><child link="left_link6"/><origin xyz="0 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-1.69297" upper="3.141592653589793" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint7" type="revolute"><parent link="left_link6"/><child link="left_link7"/><origin xyz="0.076 0.097 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="left_joint_eef" type="fixed"><parent link="left_link7"/><child link="left_link_eef"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="left_gripper_fix" type="fixed"><parent link="left_link_eef"/><child link="left_xarm_gripper_base_link"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="left_drive_joint" type="revolute"><parent link="left_xarm_gripper_base_link"/><child link="left_left_outer_knuckle"/><origin xyz="0 0.035 0.059098" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/></joint>
  <joint name="left_left_finger_joint" type="revolute"><parent link="left_left_outer_knuckle"/><child link="left_left_finger"/><origin xyz="0 0.035465 0.042039" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="left_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="left_left_inner_knuckle_joint" type="revolute"><parent link="left_xarm_gripper_base_link"/><child link="left_left_inner_knuckle"/><origin xyz="0 0.02 0.074098" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="left_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="left_right_outer_knuckle_joint" type="revolute"><parent link="left_xarm_gripper_base_link"/><child link="left_right_outer_knuckle"/><origin xyz="0 -0.035 0.059098" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="left_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="left_right_finger_joint" type="revolute"><parent link="left_right_outer_knuckle"/><child link="left_right_finger"/><origin xyz="0 -0.035465 0.042039" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="left_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="left_right_inner_knuckle_joint" type="revolute"><parent link="left_xarm_gripper_base_link"/><child link="left_right_inner_knuckle"/><origin xyz="0 -0.02 0.074098" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="left_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="left_joint_tcp" type="fixed"><parent link="left_xarm_gripper_base_link"/><child link="left_link_tcp"/><origin xyz="0 0 0.172" rpy="0 0 0"/></joint>
  <joint name="right_base_joint" type="fixed"><parent link="base_link"/><child link="right_link_base"/><origin xyz="0 -0.3 0" rpy="0 0 0"/></joint>
  <link name="right_link_base"/>
  <link name="right_link1"/>
  <link name="right_link2"/>
  <link name="right_link3"/>
  <link name="right_link4"/>
  <link name="right_link5"/>
  <link name="right_link6"/>
  <link name="right_link7"/>
  <link name="right_link_eef"/>
  <link name="right_xarm_gripper_base_link"/>
  <link name="right_link_tcp"/>
  <link name="right_left_outer_knuckle"/>
  <link name="right_left_finger"/>
  <link name="right_left_inner_knuckle"/>
  <link name="right_right_outer_knuckle"/>
  <link name="right_right_finger"/>
  <link name="right_right_inner_knuckle"/>
  <joint name="right_joint1" type="revolute"><parent link="right_link_base"/><child link="right_link1"/><origin xyz="0 0 0.267" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint2" type="revolute"><parent link="right_link1"/><child link="right_link2"/><origin xyz="0 0 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-2.059" upper="2.0944" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint3" type="revolute"><parent link="right_link2"/><child link="right_link3"/><origin xyz="0 -0.293 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint4" type="revolute"><parent link="right_link3"/><child link="right_link4"/><origin xyz="0.0525 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-0.19198" upper="3.927" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint5" type="revolute"><parent link="right_link4"/><child link="right_link5"/><origin xyz="0.0775 -0.3425 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint6" type="revolute"><parent link="right_link5"/><child link="right_link6"/><origin xyz="0 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-1.69297" upper="3.141592653589793" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint7" type="revolute"><parent link="right_link6"/><child link="right_link7"/><origin xyz="0.076 0.097 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185307179586" upper="6.283185307179586" effort="50.0" velocity="3.14"/></joint>
  <joint name="right_joint_eef" type="fixed"><parent link="right_link7"/><child link="right_link_eef"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="right_gripper_fix" type="fixed"><parent link="right_link_eef"/><child link="right_xarm_gripper_base_link"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="right_drive_joint" type="revolute"><parent link="right_xarm_gripper_base_link"/><child link="right_left_outer_knuckle"/><origin xyz="0 0.035 0.059098" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/></joint>
  <joint name="right_left_finger_joint" type="revolute"><parent link="right_left_outer_knuckle"/><child link="right_left_finger"/><origin xyz="0 0.035465 0.042039" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="right_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="right_left_inner_knuckle_joint" type="revolute"><parent link="right_xarm_gripper_base_link"/><child link="right_left_inner_knuckle"/><origin xyz="0 0.02 0.074098" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="right_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="right_right_outer_knuckle_joint" type="revolute"><parent link="right_xarm_gripper_base_link"/><child link="right_right_outer_knuckle"/><origin xyz="0 -0.035 0.059098" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="right_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="right_right_finger_joint" type="revolute"><parent link="right_right_outer_knuckle"/><child link="right_right_finger"/><origin xyz="0 -0.035465 0.042039" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="right_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="right_right_inner_knuckle_joint" type="revolute"><parent link="right_xarm_gripper_base_link"/><child link="right_right_inner_knuckle"/><origin xyz="0 -0.02 0.074098" rpy="0 0 0"/><axis xyz="-1 0 0"/><limit lower="0" upper="0.85" effort="50" velocity="2.0"/><mimic joint="right_drive_joint" multiplier="1" offset="0"/></joint>
  <joint name="right_joint_tcp" type="fixed"><parent link="right_xarm_gripper_base_link"/><child link="right_link_tcp"/><origin xyz="0 0 0.172" rpy="0 0 0"/></joint>
</robot>
