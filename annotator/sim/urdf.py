"""Generator of ``sample_data/robots/bimanual_panda/bimanual_panda.urdf`` (primitive geometry only).

The committed URDF is the single source of truth (the simulator and forward kinematics read the
file, not this module); this module only documents how it was made and regenerates it:
``python -m annotator.sim.urdf`` (writes the file in place).

Kinematics: two Franka Emika Panda arms with the parameters of ``franka_description``
(``panda_arm.xacro`` / ``hand.xacro``: joint origins, axes and limits), a fixed torso, a head RGB-D
camera and one RGB-D camera on each hand. Optical frames follow REP-103 (z forward, x right, y down).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

URDF_PATH = (
    Path(__file__).resolve().parents[2] / "sample_data" / "robots" / "bimanual_panda" / "bimanual_panda.urdf"
)

# Arm mounts in base_link: y offset of each shoulder, height of the arm bases (the table top).
ARM_MOUNT_Y = 0.26
ARM_MOUNT_Z = 0.75
# Head camera body position in base_link and its downward pitch (rad).
HEAD_XYZ = (-0.02, 0.0, 1.42)
HEAD_PITCH = 0.88
# Wrist camera: position in the hand frame and the point (hand frame) its optical axis goes through.
WRIST_CAM_XYZ = (0.065, 0.0, 0.035)
WRIST_CAM_LOOK_AT = (0.0, 0.0, 0.16)

PI = math.pi
# (name, origin xyz, origin rpy, lower, upper, effort, velocity), franka_description values.
PANDA_JOINTS = [
    ("joint1", (0, 0, 0.333), (0, 0, 0), -2.8973, 2.8973, 87, 2.175),
    ("joint2", (0, 0, 0), (-PI / 2, 0, 0), -1.7628, 1.7628, 87, 2.175),
    ("joint3", (0, -0.316, 0), (PI / 2, 0, 0), -2.8973, 2.8973, 87, 2.175),
    ("joint4", (0.0825, 0, 0), (PI / 2, 0, 0), -3.0718, -0.0698, 87, 2.175),
    ("joint5", (-0.0825, 0.384, 0), (-PI / 2, 0, 0), -2.8973, 2.8973, 12, 2.61),
    ("joint6", (0, 0, 0), (PI / 2, 0, 0), -0.0175, 3.7525, 12, 2.61),
    ("joint7", (0.088, 0, 0), (PI / 2, 0, 0), -2.8973, 2.8973, 12, 2.61),
]
# Link masses (kg) of franka_description's inertial values, link0..link7.
PANDA_MASSES = [3.06, 2.34, 2.36, 2.38, 2.43, 3.5, 1.47, 0.45]

# Primitive geometry per link: list of (kind, dims, xyz, rpy) in the link frame.
Geom = tuple[str, tuple[float, ...], tuple[float, float, float], tuple[float, float, float]]
LINK_GEOMS: dict[str, list[Geom]] = {
    "link0": [("cylinder", (0.065, 0.14), (0, 0, 0.07), (0, 0, 0))],
    "link1": [("cylinder", (0.06, 0.19), (0, 0, -0.1), (0, 0, 0))],
    "link2": [("cylinder", (0.06, 0.22), (0, -0.09, 0), (PI / 2, 0, 0))],
    "link3": [
        ("cylinder", (0.055, 0.16), (0, 0, -0.075), (0, 0, 0)),
        ("cylinder", (0.05, 0.1), (0.0825, 0, 0), (PI / 2, 0, 0)),
    ],
    "link4": [("cylinder", (0.05, 0.14), (-0.04, 0.07, 0), (PI / 2, 0, 0))],
    "link5": [("cylinder", (0.05, 0.26), (0, 0.0, -0.13), (0, 0, 0))],
    "link6": [("cylinder", (0.048, 0.1), (0.044, 0, 0), (0, PI / 2, 0))],
    "link7": [("cylinder", (0.045, 0.09), (0, 0, 0.055), (0, 0, 0))],
    "hand": [("box", (0.05, 0.20, 0.062), (0, 0, 0.03), (0, 0, 0))],
}
TORSO_GEOMS: list[Geom] = [
    ("box", (0.24, 0.36, 1.3), (-0.17, 0, 0.65), (0, 0, 0)),
    ("box", (0.16, 0.72, 0.06), (-0.04, 0, 0.72), (0, 0, 0)),
    ("box", (0.06, 0.06, 0.12), (-0.05, 0, 1.36), (0, 0, 0)),
]


def rpy_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (fixed axes X, Y, Z: R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    pitch = math.asin(-max(-1.0, min(1.0, float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return roll, pitch, yaw


def _f(v: float) -> str:
    if v == 0:
        return "0"
    s = repr(float(v))
    return s[:-2] if s.endswith(".0") else s


def _vec(v: tuple[float, ...]) -> str:
    return " ".join(_f(float(x)) for x in v)


def _geom_xml(g: Geom) -> str:
    kind, dims, xyz, rpy = g
    if kind == "box":
        shape = f'<box size="{_vec(dims)}"/>'
    elif kind == "cylinder":
        shape = f'<cylinder radius="{_f(dims[0])}" length="{_f(dims[1])}"/>'
    else:
        shape = f'<sphere radius="{_f(dims[0])}"/>'
    origin = f'<origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>'
    return (
        f"    <visual>{origin}<geometry>{shape}</geometry></visual>\n"
        f"    <collision>{origin}<geometry>{shape}</geometry></collision>\n"
    )


def _link(
    name: str,
    geoms: Sequence[Geom] = (),
    mass: float = 0.0,
    com: tuple[float, float, float] = (0.0, 0.0, 0.0),
    inertia: float = 0.0,
) -> str:
    body = ""
    if mass > 0:
        i = _f(inertia)
        body += (
            f'    <inertial><origin xyz="{_vec(com)}" rpy="0 0 0"/><mass value="{_f(mass)}"/>'
            f'<inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial>\n'
        )
    body += "".join(_geom_xml(g) for g in geoms)
    return f'  <link name="{name}">\n{body}  </link>\n'


def _joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: tuple[float, ...],
    rpy: tuple[float, ...],
    axis: tuple[float, ...] | None = None,
    limits: tuple[float, float, float, float] | None = None,
    mimic: str | None = None,
) -> str:
    s = f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
    s += f'    <origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/>\n'
    if axis is not None:
        s += f'    <axis xyz="{_vec(axis)}"/>\n'
    if limits is not None:
        lo, hi, eff, vel = limits
        s += f'    <limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{_f(eff)}" velocity="{_f(vel)}"/>\n'
    if mimic is not None:
        s += f'    <mimic joint="{mimic}" multiplier="1" offset="0"/>\n'
    return s + "  </joint>\n"


def _wrist_optical_rpy() -> tuple[float, float, float]:
    z = np.subtract(WRIST_CAM_LOOK_AT, WRIST_CAM_XYZ).astype(float)
    z /= np.linalg.norm(z)
    x = np.array([0.0, 1.0, 0.0])  # image right = the hand's +y (finger axis)
    x -= z * (x @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return rpy_from_matrix(np.stack([x, y, z], axis=1))


def build_urdf() -> str:
    """The URDF text of the bimanual robot."""
    out = [
        '<?xml version="1.0"?>\n',
        "<!-- Generated by `python -m annotator.sim.urdf`; two Franka Panda arms (franka_description\n"
        "     kinematics), a fixed torso, head and wrist RGB-D cameras. Primitive geometry only. -->\n",
        '<robot name="bimanual_panda">\n',
    ]
    out.append(_link("base_link"))
    out.append(_link("torso", TORSO_GEOMS))
    out.append(_joint("torso_joint", "fixed", "base_link", "torso", (0, 0, 0), (0, 0, 0)))
    # head camera: body frame (x forward, z up) pitched down, then the optical frame
    out.append(_link("head_camera_link", [("box", (0.03, 0.10, 0.03), (0, 0, 0), (0, 0, 0))]))
    out.append(
        _joint("head_camera_joint", "fixed", "torso", "head_camera_link", HEAD_XYZ, (0, HEAD_PITCH, 0))
    )
    out.append(_link("head_camera_optical_frame"))
    out.append(
        _joint(
            "head_camera_optical_joint",
            "fixed",
            "head_camera_link",
            "head_camera_optical_frame",
            (0, 0, 0),
            (-PI / 2, 0, -PI / 2),
        )
    )
    wrist_rpy = _wrist_optical_rpy()
    for side, sign in (("left", 1.0), ("right", -1.0)):
        p = f"{side}_"
        out.append(_link(p + "link0", LINK_GEOMS["link0"], PANDA_MASSES[0], (0, 0, 0.05), 0.01))
        out.append(
            _joint(
                p + "mount_joint",
                "fixed",
                "torso",
                p + "link0",
                (0, sign * ARM_MOUNT_Y, ARM_MOUNT_Z),
                (0, 0, 0),
            )
        )
        parent = p + "link0"
        for i, (jn, xyz, rpy, lo, hi, eff, vel) in enumerate(PANDA_JOINTS, start=1):
            child = f"{p}link{i}"
            out.append(
                _link(child, LINK_GEOMS[f"link{i}"], PANDA_MASSES[i], (0, 0, 0), 0.02 if i < 5 else 0.008)
            )
            out.append(_joint(p + jn, "revolute", parent, child, xyz, rpy, (0, 0, 1), (lo, hi, eff, vel)))
            parent = child
        out.append(_link(p + "link8"))
        out.append(_joint(p + "joint8", "fixed", p + "link7", p + "link8", (0, 0, 0.107), (0, 0, 0)))
        out.append(_link(p + "hand", LINK_GEOMS["hand"], 0.73, (0, 0, 0.03), 0.003))
        out.append(_joint(p + "hand_joint", "fixed", p + "link8", p + "hand", (0, 0, 0), (0, 0, -PI / 4)))
        finger: list[Geom] = [("box", (0.02, 0.018, 0.054), (0, 0.009, 0.027), (0, 0, 0))]
        finger2: list[Geom] = [("box", (0.02, 0.018, 0.054), (0, -0.009, 0.027), (0, 0, 0))]
        camera_box: list[Geom] = [("box", (0.02, 0.06, 0.02), (0, 0, -0.012), (0, 0, 0))]
        out.append(_link(p + "leftfinger", finger, 0.015, (0, 0.009, 0.027), 2e-6))
        out.append(
            _joint(
                p + "finger_joint",
                "prismatic",
                p + "hand",
                p + "leftfinger",
                (0, 0, 0.0584),
                (0, 0, 0),
                (0, 1, 0),
                (0.0, 0.04, 100, 0.2),
            )
        )
        out.append(_link(p + "rightfinger", finger2, 0.015, (0, -0.009, 0.027), 2e-6))
        out.append(
            _joint(
                p + "finger_joint2",
                "prismatic",
                p + "hand",
                p + "rightfinger",
                (0, 0, 0.0584),
                (0, 0, 0),
                (0, -1, 0),
                (0.0, 0.04, 100, 0.2),
                mimic=p + "finger_joint",
            )
        )
        out.append(_link(p + "tcp"))
        out.append(_joint(p + "tcp_joint", "fixed", p + "hand", p + "tcp", (0, 0, 0.1034), (0, 0, 0)))
        out.append(_link(p + "wrist_camera_optical_frame", camera_box))
        out.append(
            _joint(
                p + "wrist_camera_joint",
                "fixed",
                p + "hand",
                p + "wrist_camera_optical_frame",
                WRIST_CAM_XYZ,
                wrist_rpy,
            )
        )
    out.append("</robot>\n")
    return "".join(out)


if __name__ == "__main__":
    URDF_PATH.parent.mkdir(parents=True, exist_ok=True)
    URDF_PATH.write_text(build_urdf(), encoding="utf-8")
    print(URDF_PATH)
