"""The MuJoCo scene: the bimanual URDF loaded through MjSpec, plus table, objects, lights and cameras.

The robot comes from the one URDF (``sample_data/robots/bimanual_panda/bimanual_panda.urdf``) with its
fixed links kept as bodies, so each camera sits in its URDF optical-frame body, rotated by pi about x
(MuJoCo cameras look down -z with +y up; the optical frame looks down +z with +y down). The robot's
geoms are visual only (no contacts); grasped objects are held by weld equality constraints that the
teleoperator activates at grasp time, so objects really move in the simulation.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from annotator.errors import RobotModelError
from annotator.sim.tasks import RACK_TOP_Z, RACK_X, TABLE_TOP_Z, Placement, TaskSpec

URDF = (
    Path(__file__).resolve().parents[2] / "sample_data" / "robots" / "bimanual_panda" / "bimanual_panda.urdf"
)
ARMS = ("left", "right")
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
# Physics and control rates: 10 physics steps per control tick.
PHYSICS_HZ = 1500
CONTROL_HZ = 150
# PD gains of the arm joints (joint1..7) and the finger (stiffness as MuJoCo Menagerie's Panda, damping
# near critical for this model: the velocity lag kv/kp stays ~25 ms).
KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
KV = (120.0, 120.0, 90.0, 90.0, 40.0, 40.0, 30.0)
FINGER_KP, FINGER_KV = 400.0, 20.0
# Cameras: URDF optical frame link, vertical field of view (deg).
CAMERAS: dict[str, tuple[str, float]] = {
    "head": ("head_camera_optical_frame", 60.0),
    "left_wrist": ("left_wrist_camera_optical_frame", 70.0),
    "right_wrist": ("right_wrist_camera_optical_frame", 70.0),
}
# Near and far clip planes (metres); depth at the far plane means "no return".
ZNEAR_M, ZFAR_M = 0.02, 6.0
# Segmentation instance ids of the grippers (objects are numbered 1..N in metadata order).
GRIPPER_IDS = {"left": 100, "right": 101}
# MuJoCo's camera frame in the optical frame (rotation by pi about x), as a quaternion (w, x, y, z).
CAM_QUAT_IN_OPTICAL = (0.0, 1.0, 0.0, 0.0)

ROBOT_COLOURS = {
    "link": (0.92, 0.92, 0.92, 1),
    "hand": (0.25, 0.25, 0.27, 1),
    "finger": (0.15, 0.15, 0.15, 1),
    "torso": (0.35, 0.38, 0.42, 1),
    "camera": (0.1, 0.1, 0.1, 1),
}


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


@dataclass
class Scene:
    """A compiled scene with the indices the teleoperator, renderer and recorder need."""

    model: Any  # mujoco.MjModel
    task: TaskSpec
    layout: list[Placement]
    # Object labels in metadata order (graspable objects in task order, then the destination).
    labels: list[str]
    body_ids: dict[str, int]
    # qpos address of each graspable object's free joint.
    free_qpos: dict[str, int]
    # Config-order joint names (16) and their qpos / dof addresses; all 18 names incl. mimic joints.
    joint_names: list[str]
    qpos_adr: dict[str, int]
    dof_adr: dict[str, int]
    actuator: dict[str, int]
    tcp_site: dict[str, int]
    hand_body: dict[str, int]
    # Weld equality id per (arm, label).
    weld: dict[tuple[str, str], int]
    camera_ids: dict[str, int]
    fovy_deg: dict[str, float]
    # geom id -> segmentation instance id (0 = background).
    seg_lut: np.ndarray
    seg_ids: dict[str, int]


def config_joint_order() -> list[str]:
    return [f"{a}_{j}" for a in ARMS for j in (*ARM_JOINTS, "finger_joint")]


def load_robot_spec(urdf: Path = URDF) -> Any:
    """The URDF as an MjSpec, fixed links kept as bodies (so optical frames exist)."""
    import mujoco

    if not urdf.is_file():
        raise RobotModelError(
            f"{urdf}: robot URDF not found; regenerate it with 'python -m annotator.sim.urdf'"
        )
    text = urdf.read_text(encoding="utf-8")
    marker = '<robot name="bimanual_panda">'
    if marker not in text:
        raise RobotModelError(f'{urdf}: expected a <robot name="bimanual_panda"> element')
    text = text.replace(
        marker,
        marker + '\n<mujoco><compiler fusestatic="false" discardvisual="false" '
        'strippath="false" angle="radian"/></mujoco>',
        1,
    )
    return mujoco.MjSpec.from_string(text)


def build_scene(task: TaskSpec, layout: list[Placement], width: int, height: int) -> Scene:
    """Compile the scene for one episode (objects at ``layout``; the arms start where the caller sets them)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    spec = load_robot_spec()
    spec.modelname = f"bimanual_panda_{task.name}"
    spec.option.timestep = 1.0 / PHYSICS_HZ
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.noslip_iterations = 0
    spec.visual.global_.offwidth = max(width, 640)
    spec.visual.global_.offheight = max(height, 480)
    # shadows off: with them an RGB pass is 3-6x slower (STACK-NOTES); the lights still shade the scene
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.stat.extent = 2.0
    spec.stat.center = [0.4, 0.0, 0.8]
    spec.visual.map.znear = ZNEAR_M / 2.0
    spec.visual.map.zfar = ZFAR_M / 2.0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]

    # robot: colours, no contacts, gravity compensation, joint armature and actuators
    # the URDF importer makes a visual (contype 0) and a collision copy of every shape: keep the visual one
    for g in [g for g in spec.geoms if g.contype != 0 or g.conaffinity != 0]:
        spec.delete(g)
    for g in spec.geoms:
        g.group = 0
        body = g.parent.name
        key = (
            "finger"
            if "finger" in body
            else "hand"
            if body.endswith("hand")
            else "torso"
            if body == "torso"
            else "camera"
            if "camera" in body
            else "link"
        )
        g.rgba = list(ROBOT_COLOURS[key])
    for b in spec.bodies:
        if b.name not in ("world",):
            b.gravcomp = 1.0
    for j in spec.joints:
        j.armature = 0.1 if "finger" not in j.name else 0.01
        j.damping = [1.0 if "finger" not in j.name else 2.0, 0.0, 0.0]
    for arm in ARMS:
        for i, jn in enumerate(ARM_JOINTS):
            name = f"{arm}_{jn}"
            act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=KP[i], kv=KV[i])
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-200.0, 200.0] if i < 4 else [-60.0, 60.0]
        name = f"{arm}_finger_joint"
        act = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=FINGER_KP, kv=FINGER_KV)
        spec.body(f"{arm}_tcp").add_site(name=f"{arm}_tcp_site", size=[0.005, 0, 0], group=5)
    for cam, (frame, fovy) in CAMERAS.items():
        body = spec.body(frame)
        if body is None:
            raise RobotModelError(f"{URDF}: link '{frame}' (camera '{cam}') not found")
        body.add_camera(name=cam, quat=list(CAM_QUAT_IN_OPTICAL), fovy=fovy)

    # world: floor, table, lights
    wb = spec.worldbody
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05], rgba=[0.55, 0.5, 0.45, 1])
    wb.add_geom(
        name="table",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.42, 0.65, 0.02],
        pos=[0.57, 0.0, TABLE_TOP_Z - 0.02],
        rgba=[0.62, 0.45, 0.3, 1],
    )
    for lx in (0.18, 0.96):
        for ly in (-0.6, 0.6):
            wb.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[0.025, 0.025, (TABLE_TOP_Z - 0.04) / 2],
                pos=[lx, ly, (TABLE_TOP_Z - 0.04) / 2],
                rgba=[0.4, 0.3, 0.2, 1],
            )
    wb.add_geom(
        name="back_wall",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.02, 2.0, 1.2],
        pos=[1.6, 0, 1.2],
        rgba=[0.8, 0.82, 0.85, 1],
    )
    wb.add_light(
        name="key",
        pos=[0.6, 0.3, 2.6],
        dir=[-0.1, -0.1, -1.0],
        castshadow=False,
        diffuse=[0.6, 0.6, 0.6],
        specular=[0.1, 0.1, 0.1],
    )
    wb.add_light(
        name="fill", pos=[0.0, -1.0, 2.0], dir=[0.3, 0.5, -0.7], castshadow=False, diffuse=[0.25, 0.25, 0.25]
    )
    if task.name == "outfit_selection":
        cx, hx = (RACK_X[0] + RACK_X[1]) / 2, (RACK_X[1] - RACK_X[0]) / 2
        wb.add_geom(
            name="rack",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[hx, 0.5, 0.01],
            pos=[cx, 0.0, RACK_TOP_Z - 0.01],
            rgba=[0.75, 0.75, 0.78, 1],
        )
        for ly in (-0.48, 0.48):
            wb.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[hx, 0.01, (RACK_TOP_Z - TABLE_TOP_Z - 0.02) / 2],
                pos=[cx, ly, (RACK_TOP_Z + TABLE_TOP_Z - 0.02) / 2],
                rgba=[0.55, 0.55, 0.58, 1],
            )
        wb.add_geom(
            name="rack_bar",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[0.008, 0.48, 0],
            fromto=[RACK_X[1] - 0.02, -0.48, RACK_TOP_Z + 0.25, RACK_X[1] - 0.02, 0.48, RACK_TOP_Z + 0.25],
            rgba=[0.55, 0.55, 0.58, 1],
        )
        for ly in (-0.48, 0.48):
            wb.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[0.008, 0, 0],
                fromto=[RACK_X[1] - 0.02, ly, RACK_TOP_Z, RACK_X[1] - 0.02, ly, RACK_TOP_Z + 0.25],
                rgba=[0.55, 0.55, 0.58, 1],
            )

    # objects: the destination is static, the others have free joints
    place = {p.label: p for p in layout}
    labels = [o.label for o in task.objects if o.label in place] + [task.destination.label]
    for label in labels:
        p = place[label]
        o = task.spec(label)
        sx, sy, sz = o.size
        if o is task.destination:
            body = wb.add_body(name=f"obj_{label}", pos=list(p.xyz), quat=_yaw_quat(p.yaw))
            if o.shape == "plate":
                body.add_geom(
                    name=f"{label}_0",
                    type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                    size=[sx / 2, sz / 2, 0],
                    rgba=list(o.rgba),
                    friction=[1.0, 0.01, 0.001],
                )
            else:  # basket: a floor and four walls, open at the top
                t = 0.008
                parts = [
                    ([sx / 2, sy / 2, t / 2], [0, 0, -sz / 2 + t / 2]),
                    ([t / 2, sy / 2, sz / 2], [sx / 2 - t / 2, 0, 0]),
                    ([t / 2, sy / 2, sz / 2], [-sx / 2 + t / 2, 0, 0]),
                    ([sx / 2, t / 2, sz / 2], [0, sy / 2 - t / 2, 0]),
                    ([sx / 2, t / 2, sz / 2], [0, -sy / 2 + t / 2, 0]),
                ]
                for k, (size, pos) in enumerate(parts):
                    body.add_geom(
                        name=f"{label}_{k}",
                        type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=size,
                        pos=pos,
                        rgba=list(o.rgba),
                    )
            continue
        body = wb.add_body(name=f"obj_{label}", pos=list(p.xyz), quat=_yaw_quat(p.yaw))
        body.add_freejoint(name=f"obj_{label}_free")
        # condim 6: torsional and rolling friction, so round objects come to rest
        kw: dict[str, Any] = {
            "rgba": list(o.rgba),
            "mass": o.mass,
            "friction": [1.2, 0.02, 0.002],
            "condim": 6,
        }
        if o.shape == "box":
            body.add_geom(
                name=f"{label}_0", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx / 2, sy / 2, sz / 2], **kw
            )
        elif o.shape == "ellipsoid":
            body.add_geom(
                name=f"{label}_0", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[sx / 2, sy / 2, sz / 2], **kw
            )
        elif o.shape == "capsule":  # along the local x axis
            r = sy / 2
            body.add_geom(
                name=f"{label}_0",
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[r, sx / 2 - r, 0],
                quat=[math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0],
                **kw,
            )
        else:
            raise ValueError(o.shape)
        for arm in ARMS:
            spec.add_equality(
                name=f"weld_{arm}_{label}",
                type=mujoco.mjtEq.mjEQ_WELD,
                objtype=mujoco.mjtObj.mjOBJ_BODY,
                name1=f"{arm}_hand",
                name2=f"obj_{label}",
                active=False,
                solref=[0.01, 1.0],
            )
    model = spec.compile()

    def jid(name: str) -> int:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if i < 0:
            raise RobotModelError(f"{URDF}: joint '{name}' not found")
        return int(i)

    all_joints = [f"{a}_{j}" for a in ARMS for j in (*ARM_JOINTS, "finger_joint", "finger_joint2")]
    qpos_adr = {n: int(model.jnt_qposadr[jid(n)]) for n in all_joints}
    dof_adr = {n: int(model.jnt_dofadr[jid(n)]) for n in all_joints}
    actuator = {
        n: int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n)) for n in config_joint_order()
    }
    body_ids = {lab: int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"obj_{lab}")) for lab in labels}
    free_qpos = {
        lab: int(model.jnt_qposadr[jid(f"obj_{lab}_free")]) for lab in labels if lab != task.destination.label
    }
    weld = {
        (arm, lab): int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"weld_{arm}_{lab}"))
        for arm in ARMS
        for lab in free_qpos
    }
    seg_ids = {lab: i + 1 for i, lab in enumerate(labels)}
    seg_ids.update({f"{a}_gripper": GRIPPER_IDS[a] for a in ARMS})
    lut = np.zeros(model.ngeom + 1, dtype=np.uint16)  # last entry: background (-1)
    for g in range(model.ngeom):
        bname = model.body(int(model.geom_bodyid[g])).name
        if bname.startswith("obj_"):
            lut[g] = seg_ids[bname[4:]]
        for a in ARMS:
            if bname in (f"{a}_hand", f"{a}_leftfinger", f"{a}_rightfinger"):
                lut[g] = GRIPPER_IDS[a]
    return Scene(
        model=model,
        task=task,
        layout=layout,
        labels=labels,
        body_ids=body_ids,
        free_qpos=free_qpos,
        joint_names=config_joint_order(),
        qpos_adr=qpos_adr,
        dof_adr=dof_adr,
        actuator=actuator,
        tcp_site={a: int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, f"{a}_tcp_site")) for a in ARMS},
        hand_body={a: int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{a}_hand")) for a in ARMS},
        weld=weld,
        camera_ids={c: int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c)) for c in CAMERAS},
        fovy_deg={c: f for c, (_frame, f) in CAMERAS.items()},
        seg_lut=lut,
        seg_ids=seg_ids,
    )
