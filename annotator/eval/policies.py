"""The policies ``annotate eval`` runs: a trained checkpoint, and two references that prove the judge.

- ``checkpoint``: ``train.policy.GraphCoTPolicy`` fed the rendered cameras (JPEG, as in the shards), the
  live joint state and the graph built online (``online_graph``). Hybrid inference: the CoT is
  generated at the first step and again when the current subtask changes (a gripper takes or lets go
  of an object in the live graph: the template's pick / place boundaries) or, optionally, every K
  steps; in between the action chunk is predicted without reasoning.
- ``scripted``: the teleoperator that made the data (its plan and IK, from the scene's layout).
- ``hold``: keeps the current joint state.

Every policy returns, per 30 Hz control step, the next joint targets (``[robot] joints`` order).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from annotator.eval.env import TICKS_PER_STEP, EvalError, SimEnv

POLICIES = ("checkpoint", "scripted", "hold")


@dataclass(frozen=True)
class Decision:
    # Joint targets of the next control steps (n >= 1, [robot] joints order).
    actions: np.ndarray
    # The CoT generated at this step, or None.
    cot: str | None = None
    # Seconds the policy took (rendering and graph excluded).
    seconds: float = 0.0


@dataclass
class Observation:
    step: int
    state: np.ndarray
    # Encoded colour images per camera (JPEG bytes), for policies that take images.
    images: dict[str, bytes] = field(default_factory=dict)
    graph: Any = None  # online_graph.LiveGraph or None


class Policy(Protocol):
    name: str
    # Cameras whose colour the policy looks at, and whether it needs the live graph.
    cameras: tuple[str, ...]
    needs_graph: bool

    def reset(self, env: SimEnv, seed: int) -> None: ...

    def act(self, obs: Observation) -> Decision: ...

    def feasibility(self) -> str | None:
        """What the policy said about the task's feasibility this trial ("full" | "partial" | "none")."""
        ...


class HoldPolicy:
    """Keeps the current joint state (targets = the measured joints)."""

    name = "hold"
    cameras: tuple[str, ...] = ()
    needs_graph = False

    def reset(self, env: SimEnv, seed: int) -> None:
        pass

    def act(self, obs: Observation) -> Decision:
        return Decision(obs.state[None].copy())

    def feasibility(self) -> str | None:
        return None


class ScriptedPolicy:
    """The scripted teleoperator (``sim.teleop``): its plan from the layout, its IK at 150 Hz."""

    name = "scripted"
    cameras: tuple[str, ...] = ()
    needs_graph = False

    def __init__(self) -> None:
        self._env: SimEnv | None = None
        self._feasibility: str | None = None

    def reset(self, env: SimEnv, seed: int) -> None:
        from annotator.sim import teleop

        self._env = env
        self.plan = teleop.make_plan(env.scene.task, env.scene.layout)
        self.qcmd = {arm: q.copy() for arm, q in env.home.items()}
        self.grip = {arm: teleop.OPEN for arm in env.home}
        present = [t for t in env.scene.task.targets if t in env.scene.free_qpos]
        self._feasibility = "none" if not present else (
            "full" if len(present) == len(env.scene.task.targets) else "partial")

    def act(self, obs: Observation) -> Decision:
        from annotator.sim import teleop
        from annotator.sim.scene import CONTROL_HZ

        env = self._env
        if env is None:
            raise EvalError("scripted policy: act() before reset()")
        t0 = time.perf_counter()
        for k in range(TICKS_PER_STEP):  # the teleoperator's ticks of the next control step
            self.grip = teleop.tick_commands(self.plan, env.ik, self.qcmd, (env.tick + k) / CONTROL_HZ)
        out = np.zeros(len(env.scene.joint_names))
        for i, name in enumerate(env.scene.joint_names):
            arm, joint = name.split("_", 1)
            out[i] = self.grip[arm] if joint == "finger_joint" else self.qcmd[arm][int(joint[-1]) - 1]
        return Decision(out[None], None, time.perf_counter() - t0)

    def feasibility(self) -> str | None:
        return self._feasibility


class CheckpointPolicy:
    """A checkpoint of ``annotate train`` with hybrid CoT inference (see the module docstring)."""

    name = "checkpoint"
    needs_graph = True

    def __init__(self, checkpoint: Path, cot_every: int = 0, flow_steps: int = 10, execute: int = 1) -> None:
        from annotator.errors import AnnotatorError
        from annotator.train.policy import GraphCoTPolicy

        try:
            self.policy = GraphCoTPolicy.load(checkpoint, flow_steps=flow_steps)
        except AnnotatorError:
            raise
        except Exception as err:  # not a torch file, or not one of ours
            raise EvalError(f"{checkpoint}: not a checkpoint of 'annotate train' ({type(err).__name__}: {err}); "
                            f"give DIR/checkpoint.pt") from err
        self.checkpoint = Path(checkpoint)
        self.cameras = tuple(self.policy.transform.cameras)
        self.cot_every = cot_every
        self.execute = execute
        self.instruction = ""
        self._held: tuple[str | None, ...] | None = None
        self._last_cot_step = 0
        self.first_cot: str | None = None
        self.cots: list[tuple[int, str]] = []

    @property
    def source_size(self) -> tuple[int, int] | None:
        """(width, height) of the images the model was trained on (the shards' cameras), if known."""
        sizes = {v for v in self.policy.transform.source_sizes.values() if v[0] > 0}
        return next(iter(sizes)) if len(sizes) == 1 else None

    def reset(self, env: SimEnv, seed: int) -> None:
        from annotator.sim.scene import CAMERAS

        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown:
            raise EvalError(f"{self.checkpoint}: the model takes camera '{unknown[0]}', which the simulator does "
                            f"not have ({', '.join(CAMERAS)}); train on shards of simulated episodes")
        joints = len(env.scene.joint_names)
        if self.policy.model.cfg.joints != joints:
            raise EvalError(f"{self.checkpoint}: the model acts on {self.policy.model.cfg.joints} joints, the "
                            f"simulated robot has {joints}; train on shards of simulated episodes")
        self.policy.reset(seed)
        self.instruction = env.scene.task.instruction
        self._held = None
        self._last_cot_step = 0
        self.first_cot = None
        self.cots = []

    def act(self, obs: Observation) -> Decision:
        held = obs.graph.held if obs.graph is not None else None
        if self._held is not None and held != self._held:
            self.policy.regenerate_cot()  # a grasp or a release: the current subtask changed
        elif self.cot_every > 0 and obs.step - self._last_cot_step >= self.cot_every:
            self.policy.regenerate_cot()
        self._held = held
        g = obs.graph
        observation = {
            "state": obs.state.astype(np.float32),
            "images": {c: obs.images.get(c) for c in self.cameras},
            "node_pos": g.node_pos,
            "node_types": g.node_types,
            "node_valid": g.node_valid,
            "edges": g.edges,
            "task": self.instruction,
        }
        t0 = time.perf_counter()
        out = self.policy.step(observation)
        dt = time.perf_counter() - t0
        if out.cot is not None:
            self._last_cot_step = obs.step
            self.cots.append((obs.step, out.cot))
            if self.first_cot is None:
                self.first_cot = out.cot
        return Decision(out.actions[: max(1, self.execute)].astype(np.float64), out.cot, dt)

    def feasibility(self) -> str | None:
        from annotator.cot.render import parse_feasibility

        return parse_feasibility(self.first_cot) if self.first_cot is not None else None


def make_policy(kind: str, checkpoint: Path | None, cot_every: int = 0, execute: int = 1) -> Any:
    """The policy of ``--policy``; a checkpoint is required (and must exist) for ``checkpoint``."""
    if kind == "hold":
        return HoldPolicy()
    if kind == "scripted":
        return ScriptedPolicy()
    if kind == "checkpoint":
        if checkpoint is None:
            raise EvalError("annotate eval --policy checkpoint: give --checkpoint DIR/checkpoint.pt "
                            "(made by 'annotate train')")
        return CheckpointPolicy(Path(checkpoint), cot_every=cot_every, execute=execute)
    raise EvalError(f"annotate eval --policy '{kind}': expected one of {', '.join(POLICIES)}")
