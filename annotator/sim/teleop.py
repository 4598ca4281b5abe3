"""The scripted teleoperator: a per-arm plan of TCP waypoints, tracked by damped-least-squares IK.

Each arm follows minimum-jerk segments between waypoints (TCP position, yaw of a top-down grasp and
finger opening). Every control tick (150 Hz) the IK takes the previous command and moves it towards
the desired TCP pose using MuJoCo's site Jacobian (damped least squares, null-space pull to the home
posture); the result is the PD target (the command stream). Grasps are weld constraints switched on
when the fingers have closed and off when they open over the destination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from annotator.sim.scene import ARM_JOINTS, ARMS, Scene
from annotator.sim.tasks import Placement, TaskSpec, arm_side

# Finger opening (metres per finger) when open.
OPEN = 0.04
# The rotation of a top-down TCP with yaw 0: x forward, y right, z down.
R_DOWN = np.diag([1.0, -1.0, -1.0])
# The arms' home TCP positions (base frame) and the ready posture the IK starts from.
HOME_TCP = {"left": (0.30, 0.24, 1.10), "right": (0.30, -0.24, 1.10)}
READY_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
# Damped least squares: damping, iterations per tick, null-space gain.
IK_DAMPING = 0.03
IK_ITERS = 3
IK_NULL_GAIN = 0.05
# The largest commanded joint speed (rad/s): Franka's limits are 2.175-2.61 rad/s.
MAX_JOINT_SPEED = 2.0


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tcp_rotation(yaw: float) -> np.ndarray:
    return rot_z(yaw) @ R_DOWN


@dataclass(frozen=True)
class Waypoint:
    t: float
    pos: tuple[float, float, float]
    yaw: float
    grip: float


@dataclass(frozen=True)
class GraspEvent:
    t: float
    arm: str
    label: str
    attach: bool


@dataclass
class Plan:
    waypoints: dict[str, list[Waypoint]]
    events: list[GraspEvent]
    assignments: dict[str, str] = field(default_factory=dict)


def _minjerk(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def sample_plan(wps: list[Waypoint], t: float) -> tuple[np.ndarray, float, float]:
    """Desired TCP position, yaw and finger opening at time t (min-jerk between waypoints)."""
    if t <= wps[0].t:
        w = wps[0]
        return np.array(w.pos), w.yaw, w.grip
    for a, b in zip(wps, wps[1:], strict=False):
        if t <= b.t:
            s = _minjerk((t - a.t) / max(b.t - a.t, 1e-9))
            pos = np.array(a.pos) + s * (np.array(b.pos) - np.array(a.pos))
            return pos, a.yaw + s * (b.yaw - a.yaw), a.grip + s * (b.grip - a.grip)
    w = wps[-1]
    return np.array(w.pos), w.yaw, w.grip


def _grasp_yaw(obj_yaw: float, ref: float) -> float:
    """The TCP yaw that closes the fingers across the object's short (local y) side, nearest ``ref``."""
    cands = [obj_yaw + k * math.pi for k in range(-2, 3)]
    return min(cands, key=lambda y: abs(y - ref))


def make_plan(task: TaskSpec, layout: list[Placement]) -> Plan:
    """Which arm picks which target, and each arm's waypoints (within 6 simulated seconds)."""
    place = {p.label: p for p in layout}
    dest = place[task.destination.label]
    dest_top = dest.xyz[2] + task.destination.size[2] / 2
    present_targets = [t for t in task.targets if t in place]
    assignments = {t: arm_side(place[t].xyz[1]) for t in present_targets}
    wps: dict[str, list[Waypoint]] = {}
    events: list[GraspEvent] = []
    for arm in ARMS:
        home = HOME_TCP[arm]
        mine = [t for t, a in assignments.items() if a == arm]
        w = [Waypoint(0.0, home, 0.0, OPEN), Waypoint(0.5, home, 0.0, OPEN)]
        if mine:
            label = mine[0]
            spec = task.spec(label)
            p = place[label]
            gyaw = _grasp_yaw(p.yaw, 0.0)
            bottom = p.xyz[2] - spec.size[2] / 2
            gz = max(p.xyz[2], bottom + 0.022)
            grasp_dz = gz - p.xyz[2]
            close = max(0.0, spec.size[1] / 2 - 0.002)
            x, y = p.xyz[0], p.xyz[1]
            # put down turned by a quarter turn, long side along the destination's y axis
            ox, oy = task.place_offsets[arm]
            c, s = math.cos(dest.yaw), math.sin(dest.yaw)
            px, py = dest.xyz[0] + c * ox - s * oy, dest.xyz[1] + s * ox + c * oy
            pyaw = min(
                (dest.yaw + math.pi / 2 + k * math.pi for k in range(-2, 3)), key=lambda v: abs(v - gyaw)
            )
            pz = dest_top + task.release_height + spec.size[2] / 2 + grasp_dz
            carry = max(gz, pz) + 0.14
            w += [
                Waypoint(1.45, (x, y, gz + 0.10), gyaw, OPEN),
                Waypoint(1.95, (x, y, gz), gyaw, OPEN),
                Waypoint(2.3, (x, y, gz), gyaw, close),
                Waypoint(2.75, (x, y, carry), gyaw, close),
                Waypoint(3.75, (px, py, carry), pyaw, close),
                Waypoint(4.2, (px, py, pz), pyaw, close),
                Waypoint(4.45, (px, py, pz), pyaw, OPEN),
                Waypoint(4.85, (px, py, pz + 0.12), pyaw, OPEN),
                Waypoint(5.7, home, 0.0, OPEN),
            ]
            events += [GraspEvent(2.25, arm, label, True), GraspEvent(4.3, arm, label, False)]
        elif not assignments:
            # nothing to fetch: look over the table on this side, hover, and come back
            hx = 0.5 * (dest.xyz[0] + 0.62)
            hover = (hx, 0.16 if arm == "left" else -0.16, task.support_z + 0.22)
            w += [
                Waypoint(2.0, hover, 0.0, OPEN),
                Waypoint(3.2, hover, 0.0, OPEN),
                Waypoint(4.6, home, 0.0, OPEN),
            ]
        wps[arm] = w
    return Plan(wps, sorted(events, key=lambda e: (e.t, e.arm)), assignments)


class ArmIK:
    """Damped-least-squares IK on MuJoCo's site Jacobians, over a private MjData (kinematics only)."""

    def __init__(self, scene: Scene) -> None:
        import mujoco

        self._mj = mujoco
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(scene.model)
        self.q_adr = {a: [scene.qpos_adr[f"{a}_{j}"] for j in ARM_JOINTS] for a in ARMS}
        self.v_adr = {a: [scene.dof_adr[f"{a}_{j}"] for j in ARM_JOINTS] for a in ARMS}
        self.v_cols = {a: np.array(self.v_adr[a]) for a in ARMS}
        jids = {
            a: [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, f"{a}_{j}") for j in ARM_JOINTS]
            for a in ARMS
        }
        self.lo = {a: self.model.jnt_range[jids[a], 0] + 0.02 for a in ARMS}
        self.hi = {a: self.model.jnt_range[jids[a], 1] - 0.02 for a in ARMS}
        self.jacp = np.zeros((3, self.model.nv))
        self.jacr = np.zeros((3, self.model.nv))
        self.posture: dict[str, np.ndarray] = {a: np.array(READY_Q) for a in ARMS}

    def tcp_pose(self, arm: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[self.q_adr[arm]] = q
        self._mj.mj_kinematics(self.model, self.data)
        site = self.scene.tcp_site[arm]
        return self.data.site_xpos[site].copy(), self.data.site_xmat[site].reshape(3, 3).copy()

    def step(
        self,
        arm: str,
        q: np.ndarray,
        pos: np.ndarray,
        rot: np.ndarray,
        iters: int = IK_ITERS,
        max_step: float = 0.05,
        max_delta: float | None = None,
    ) -> np.ndarray:
        """A few DLS iterations from ``q`` towards the TCP pose; the total change is capped at ``max_delta``."""
        mj = self._mj
        q0 = np.array(q, dtype=float)
        q = q0.copy()
        site = self.scene.tcp_site[arm]
        cols = self.v_cols[arm]
        damp = (IK_DAMPING**2) * np.eye(6)
        for _ in range(iters):
            self.data.qpos[self.q_adr[arm]] = q
            mj.mj_kinematics(self.model, self.data)
            mj.mj_comPos(self.model, self.data)
            cur = self.data.site_xmat[site].reshape(3, 3)
            # orientation error 0.5 * sum_i cur[:, i] x rot[:, i] (small-angle axis-angle)
            a, b = cur, rot
            werr = 0.5 * np.array(
                [
                    (a[1] * b[2] - a[2] * b[1]).sum(),
                    (a[2] * b[0] - a[0] * b[2]).sum(),
                    (a[0] * b[1] - a[1] * b[0]).sum(),
                ]
            )
            err = np.concatenate([pos - self.data.site_xpos[site], werr])
            mj.mj_jacSite(self.model, self.data, self.jacp, self.jacr, site)
            jac = np.vstack([self.jacp[:, cols], self.jacr[:, cols]])
            # DLS with a null-space pull to the posture v: dq = v + J^T (J J^T + l^2 I)^-1 (err - J v)
            v = IK_NULL_GAIN * (self.posture[arm] - q)
            dq = v + jac.T @ np.linalg.solve(jac @ jac.T + damp, err - jac @ v)
            n = np.abs(dq).max()
            if n > max_step:
                dq *= max_step / n
            q = np.clip(q + dq, self.lo[arm], self.hi[arm])
        if max_delta is not None:
            q = q0 + np.clip(q - q0, -max_delta, max_delta)
        return q

    def solve(
        self, arm: str, q0: np.ndarray, pos: np.ndarray, rot: np.ndarray, iters: int = 300
    ) -> np.ndarray:
        """Converge from q0 (used once for the home posture)."""
        q = np.array(q0, dtype=float)
        for _ in range(iters):
            q = self.step(arm, q, pos, rot, iters=1, max_step=0.1)
        return q


def home_arms(scene: Scene, data: Any, ik: ArmIK) -> dict[str, np.ndarray]:
    """Put both arms at home (IK from the ready posture), fingers open, PD targets on the spot; the
    arms' commanded joint vectors. Sets ``ik.posture`` (the null-space pull) to the home posture."""
    import mujoco

    qcmd: dict[str, np.ndarray] = {}
    for arm in ARMS:
        qcmd[arm] = ik.solve(arm, np.array(READY_Q), np.array(HOME_TCP[arm]), tcp_rotation(0.0))
        ik.posture[arm] = qcmd[arm].copy()
        for j, v in zip(ARM_JOINTS, qcmd[arm], strict=True):
            data.qpos[scene.qpos_adr[f"{arm}_{j}"]] = v
        for j in ("finger_joint", "finger_joint2"):
            data.qpos[scene.qpos_adr[f"{arm}_{j}"]] = OPEN
        for j, v in zip(ARM_JOINTS, qcmd[arm], strict=True):
            data.ctrl[scene.actuator[f"{arm}_{j}"]] = v
        data.ctrl[scene.actuator[f"{arm}_finger_joint"]] = OPEN
    mujoco.mj_forward(scene.model, data)
    return qcmd


def tick_commands(plan: Plan, ik: ArmIK, qcmd: dict[str, np.ndarray], t: float) -> dict[str, float]:
    """One 150 Hz control tick of the teleoperator at time ``t``: moves each arm's commanded joint
    vector in ``qcmd`` (in place) towards the plan's TCP pose; returns each arm's finger command."""
    from annotator.sim.scene import CONTROL_HZ

    grips: dict[str, float] = {}
    for arm in ARMS:
        pos, yaw, grip = sample_plan(plan.waypoints[arm], t)
        qcmd[arm] = ik.step(arm, qcmd[arm], pos, tcp_rotation(yaw), max_delta=MAX_JOINT_SPEED / CONTROL_HZ)
        grips[arm] = float(grip)
    return grips


def attach(model: Any, data: Any, scene: Scene, arm: str, label: str) -> None:
    """Activate the weld of ``label`` to ``arm``'s hand at their current relative pose."""
    import mujoco

    eq = scene.weld[(arm, label)]
    b1, b2 = scene.hand_body[arm], scene.body_ids[label]
    # relpose = pose of body2's frame seen from body1... MuJoCo's weld keeps
    # frame(body1) * relpose == frame(body2); store body2 in body1's frame.
    r1 = data.xmat[b1].reshape(3, 3)
    rel_pos = r1.T @ (data.xpos[b2] - data.xpos[b1])
    q1inv = np.zeros(4)
    mujoco.mju_negQuat(q1inv, data.xquat[b1])
    rel_q = np.zeros(4)
    mujoco.mju_mulQuat(rel_q, q1inv, data.xquat[b2])
    model.eq_data[eq, 0:3] = 0.0
    model.eq_data[eq, 3:6] = rel_pos
    model.eq_data[eq, 6:10] = rel_q
    model.eq_data[eq, 10] = 1.0
    data.eq_active[eq] = 1


def detach(data: Any, scene: Scene, arm: str, label: str) -> None:
    data.eq_active[scene.weld[(arm, label)]] = 0
