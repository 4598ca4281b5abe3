"""The closed-loop simulator: the scene of one trial, the PD joint controller, the grasp rule, cameras.

A trial starts as a simulated episode does (``annotate sim``: the same layout for the same seed, task,
variant and index, both arms at home, fingers open). Physics runs at 1500 Hz; every 150 Hz tick the
joint targets (the PD set points of the actuators the scripted teleoperator drives) move one step
along a linear ramp from the previous target to the policy's next 30 Hz action. The robot has no
contacts, so a grasp is the weld constraint the teleoperator uses, switched by a rule on the state:
an object is grasped when a gripper closes on it (the fingers' opening is down to the object's width
and the TCP lies inside its box) and released when the command opens the fingers past its width.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from annotator.errors import AnnotatorError

# Control (policy) rate and the number of 150 Hz ticks per control step.
CONTROL_FPS = 30
TICKS_PER_STEP = 5
# Grasp rule: the per-finger opening must be within this of the object's half width (m), and the TCP
# within the object's box grown by this margin (m, every side).
GRASP_WIDTH_SLACK_M = 0.004
GRASP_REACH_M = 0.015
# Release: the commanded per-finger opening exceeds the object's half width by this much (m).
RELEASE_SLACK_M = 0.006


class EvalError(AnnotatorError):
    """A closed-loop evaluation cannot run (bad option, checkpoint or task mismatch)."""


@dataclass(frozen=True)
class GraspRecord:
    # Control step (30 Hz) and tick (150 Hz) of the event.
    step: int
    tick: int
    arm: str
    label: str
    attach: bool


@dataclass(frozen=True)
class Frame:
    """What the cameras saw at one control step (only the cameras asked for)."""

    rgb: dict[str, np.ndarray]
    depth_mm: dict[str, np.ndarray]
    segmentation: dict[str, np.ndarray]


@dataclass
class SimEnv:
    """One trial's live simulation. Build it with ``SimEnv.create``."""

    scene: Any  # annotator.sim.scene.Scene
    data: Any  # mujoco.MjData
    width: int
    height: int
    # Joint targets in [robot] joints (config) order: per arm 7 joints and the finger.
    target: np.ndarray
    tick: int = 0
    held: dict[str, str | None] = field(default_factory=dict)
    grasps: list[GraspRecord] = field(default_factory=list)
    start_poses: dict[str, np.ndarray] = field(default_factory=dict)
    # The teleoperator's IK (a private MjData) and the arms' home joint vectors it solved.
    ik: Any = None
    home: dict[str, np.ndarray] = field(default_factory=dict)
    _renderer: Any = None

    @classmethod
    def create(cls, task: str, variant: int, index: int, seed: int, width: int, height: int) -> SimEnv:
        """The scene of ``annotate sim --task T --variant V --seed S`` episode ``index``, arms at home."""
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        from annotator.sim import teleop
        from annotator.sim.generate import TASK_INDEX
        from annotator.sim.scene import build_scene
        from annotator.sim.tasks import get_task, sample_layout

        spec = get_task(task)
        if variant not in spec.variants:
            raise EvalError(f"annotate eval: --variant {variant}: expected one of {sorted(spec.variants)}")
        ss = np.random.SeedSequence([seed, TASK_INDEX[task], variant, index])
        rng_layout = np.random.default_rng(ss.spawn(3)[0])
        layout = sample_layout(spec, variant, rng_layout)
        scene = build_scene(spec, layout, width, height)
        data = mujoco.MjData(scene.model)
        ik = teleop.ArmIK(scene)
        home = teleop.home_arms(scene, data, ik)
        env = cls(scene, data, width, height, np.zeros(len(scene.joint_names)), ik=ik, home=home)
        env.target = env.state().copy()
        env.held = {"left": None, "right": None}
        env.start_poses = env.object_positions()
        return env

    # ----------------------------------------------------------------------------- state
    @property
    def step_index(self) -> int:
        return self.tick // TICKS_PER_STEP

    @property
    def seconds(self) -> float:
        from annotator.sim.scene import CONTROL_HZ

        return self.tick / CONTROL_HZ

    def state(self) -> np.ndarray:
        """The measured joint positions in [robot] joints order (``observation.state``)."""
        adr = [self.scene.qpos_adr[n] for n in self.scene.joint_names]
        return np.asarray(self.data.qpos[adr], dtype=np.float64).copy()

    def object_positions(self) -> dict[str, np.ndarray]:
        """Centre of every graspable object's body (base frame = world), metres."""
        return {lab: self.data.xpos[self.scene.body_ids[lab]].copy() for lab in self.scene.free_qpos}

    def object_speed(self) -> float:
        """The largest linear speed of a graspable object (m/s)."""
        speeds = [float(np.linalg.norm(self.data.qvel[self._dof(lab) : self._dof(lab) + 3]))
                  for lab in self.scene.free_qpos]
        return max(speeds, default=0.0)

    def _dof(self, label: str) -> int:
        import mujoco

        jid = mujoco.mj_name2id(self.scene.model, mujoco.mjtObj.mjOBJ_JOINT, f"obj_{label}_free")
        return int(self.scene.model.jnt_dofadr[jid])

    # ----------------------------------------------------------------------------- control
    def execute(self, action: np.ndarray) -> None:
        """One 30 Hz control step: ramp the targets to ``action`` (config order) over 5 ticks."""
        import mujoco

        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.target.shape or not np.isfinite(action).all():
            raise EvalError(f"policy action of shape {action.shape} (finite: {bool(np.isfinite(action).all())}); "
                            f"expected {self.target.shape} finite joint targets")
        start = self.target.copy()
        sub = self._substeps()
        for k in range(1, TICKS_PER_STEP + 1):
            cmd = start + (action - start) * (k / TICKS_PER_STEP)
            self._set_ctrl(cmd)
            self._grasp_rule(cmd)
            mujoco.mj_step(self.scene.model, self.data, nstep=sub)
            self.tick += 1
        self.target = action.copy()

    def _substeps(self) -> int:
        from annotator.sim.scene import CONTROL_HZ, PHYSICS_HZ

        return PHYSICS_HZ // CONTROL_HZ

    def _set_ctrl(self, cmd: np.ndarray) -> None:
        for name, v in zip(self.scene.joint_names, cmd, strict=True):
            self.data.ctrl[self.scene.actuator[name]] = v

    def _finger(self, arm: str) -> int:
        return self.scene.joint_names.index(f"{arm}_finger_joint")

    def _grasp_rule(self, cmd: np.ndarray) -> None:
        from annotator.sim import teleop
        from annotator.sim.scene import ARMS

        task = self.scene.task
        for arm in ARMS:
            grip_cmd = float(cmd[self._finger(arm)])
            held = self.held.get(arm)
            if held is not None:
                if grip_cmd > task.spec(held).size[1] / 2 + RELEASE_SLACK_M:
                    teleop.detach(self.data, self.scene, arm, held)
                    self.held[arm] = None
                    self.grasps.append(GraspRecord(self.step_index, self.tick, arm, held, False))
                continue
            opening = float(self.data.qpos[self.scene.qpos_adr[f"{arm}_finger_joint"]])
            if grip_cmd >= teleop.OPEN - 1e-4 or grip_cmd > opening + 1e-4:
                continue  # not closing
            tcp = self.data.site_xpos[self.scene.tcp_site[arm]]
            for label in self.scene.free_qpos:
                if label in self.held.values():
                    continue
                half = task.spec(label).size[1] / 2
                if abs(opening - half) <= GRASP_WIDTH_SLACK_M and self._tcp_inside(tcp, label):
                    teleop.attach(self.scene.model, self.data, self.scene, arm, label)
                    self.held[arm] = label
                    self.grasps.append(GraspRecord(self.step_index, self.tick, arm, label, True))
                    break

    def _tcp_inside(self, tcp: np.ndarray, label: str) -> bool:
        body = self.scene.body_ids[label]
        R = self.data.xmat[body].reshape(3, 3)
        local = R.T @ (tcp - self.data.xpos[body])
        half = np.asarray(self.scene.task.spec(label).size) / 2 + GRASP_REACH_M
        return bool(np.all(np.abs(local) <= half))

    # ----------------------------------------------------------------------------- cameras
    def render(self, cameras: tuple[str, ...], with_depth: tuple[str, ...] = ()) -> Frame:
        """RGB of ``cameras``; depth (uint16 mm) and instance ids of ``with_depth`` as well."""
        from annotator.sim.generate import render_camera
        from annotator.sim.render import SceneRenderer
        from annotator.sim.scene import ZFAR_M

        if self._renderer is None:
            self._renderer = SceneRenderer(self.scene.model, self.width, self.height)
        rgb, depth, seg = {}, {}, {}
        for cam in dict.fromkeys((*cameras, *with_depth)):
            rgb[cam], d, s = render_camera(self._renderer, self.data, self.scene, cam, ZFAR_M)
            if cam in with_depth:
                depth[cam], seg[cam] = d, s
        return Frame(rgb, depth, seg)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
