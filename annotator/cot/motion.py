"""What the episode's own motion says: feasibility at the start, grasps, the plan, the current subtask.

Pure functions over the typed views of ``inputs``:

- ``judge_feasibility``: a target is present when the detector saw it in at least half of the
  first ``feasibility_frames`` frames (one missed detection, or one false positive, changes nothing).
- ``gripper_intervals``: closed intervals of one gripper, from its finger joint with hysteresis
  (closed below ``gripper_closed_below_m``, open again above ``gripper_open_above_m``).
- ``grasp_events``: each closing, with the object nearest the closing end effector.
- ``build_plan``: per present target a ``pick`` and a ``place`` step, with the arm that grasped it
  (or the arm on its side, y > 0 = left, when no grasp happened), ordered by when each step completes
  in the episode (a pick completes when the gripper closes on the target, a place when it opens).
- ``current_step``: the first step not yet completed at frame t.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from annotator.config import CotConfig
from annotator.cot.inputs import CotInputs, FrameView, Vec3

# How many of the latest valid detections before a closing are averaged (median) for an object's position.
_POSITION_SAMPLES = 5


@dataclass(frozen=True)
class Feasibility:
    targets_present: tuple[str, ...]
    targets_missing: tuple[str, ...]
    # Frames used, and per target label the number of them in which it was detected.
    frames_used: int
    counts: tuple[tuple[str, int], ...]

    @property
    def status(self) -> str:
        """``full`` (every target present), ``partial`` or ``none``."""
        if not self.targets_missing:
            return "full"
        return "partial" if self.targets_present else "none"


@dataclass(frozen=True)
class GraspEvent:
    arm: str
    close_frame: int
    # The frame at which the gripper opened again; None if it stayed closed to the end.
    open_frame: int | None
    # The object nearest the closing end effector (None when nothing was within reach).
    label: str | None
    distance_m: float | None


@dataclass(frozen=True)
class PlanStep:
    subtask: str  # "pick" | "place"
    arm: str
    target: str
    # The frame at which the step completes in this episode (None: never).
    done_frame: int | None
    # True when the arm comes from the side rule (no grasp of this target was seen).
    fallback: bool


def judge_feasibility(inputs: CotInputs, cot: CotConfig) -> Feasibility:
    k = min(cot.feasibility_frames, inputs.n_frames)
    counts = []
    present: list[str] = []
    missing: list[str] = []
    for target in cot.targets:
        n = sum(1 for f in inputs.frames[:k] if any(d.label == target.label for d in f.detections))
        counts.append((target.label, n))
        (present if k > 0 and 2 * n >= k else missing).append(target.label)
    return Feasibility(tuple(present), tuple(missing), k, tuple(counts))


def gripper_intervals(finger: np.ndarray, closed_below: float, open_above: float) -> list[tuple[int, int | None]]:
    """``[(close_frame, open_frame | None)]``: transitions open -> closed -> open with hysteresis.

    A gripper closed at the first frame has not closed in the episode: only a closing counts. NaN
    samples (no state) keep the previous state.
    """
    out: list[tuple[int, int | None]] = []
    finite = finger[np.isfinite(finger)]
    closed = bool(finite.size and finite[0] < closed_below)
    start: int | None = None
    for i, v in enumerate(finger):
        if not math.isfinite(v):
            continue
        if not closed and v < closed_below:
            closed, start = True, i
        elif closed and v > open_above:
            closed = False
            if start is not None:
                out.append((start, i))
            start = None
    if closed and start is not None:
        out.append((start, None))
    return out


def _median_position(frames: Iterable[FrameView], label: str) -> Vec3 | None:
    """Median of the first ``_POSITION_SAMPLES`` valid 3D detections of ``label`` in ``frames``."""
    pts = []
    for f in frames:
        d = f.best(label)
        if d is not None and d.point_base is not None:
            pts.append(d.point_base)
            if len(pts) == _POSITION_SAMPLES:
                break
    if not pts:
        return None
    m = np.median(np.asarray(pts), axis=0)
    return (float(m[0]), float(m[1]), float(m[2]))


def object_position_before(inputs: CotInputs, label: str, frame: int) -> Vec3 | None:
    """Median of the latest valid 3D detections of ``label`` at or before ``frame``."""
    return _median_position(reversed(inputs.frames[: frame + 1]), label)


# A gripper configured in [robot] grippers counts as closed once it has travelled this fraction of the way
# from open to closed, and as open again once back within OPEN_AGAIN_FRACTION of open (the Panda's
# [cot] defaults, 0.036 and 0.038 m of 0.04 m, as fractions).
CLOSED_FRACTION = 0.1
OPEN_AGAIN_FRACTION = 0.05


def gripper_signal(inputs: CotInputs, k: int, cot: CotConfig) -> tuple[np.ndarray, float, float]:
    """Arm ``k``'s gripper as (signal, closed below, open above) for ``gripper_intervals``: a configured
    gripper ([robot] grippers) as its openness 1 = open .. 0 = closed (either direction of its joint),
    else its finger joint in metres against [cot] gripper_closed_below_m / gripper_open_above_m."""
    arm = inputs.arms[k]
    q = inputs.gripper(k)
    if math.isnan(arm.open_value):
        return q, cot.gripper_closed_below_m, cot.gripper_open_above_m
    openness = (q - arm.closed_value) / (arm.open_value - arm.closed_value)
    return openness, 1.0 - CLOSED_FRACTION, 1.0 - OPEN_AGAIN_FRACTION


def _graspable(inputs: CotInputs, until: int, cot: CotConfig) -> list[str]:
    """Labels detected up to ``until``, without the destination (nothing grasps the plate)."""
    seen = dict.fromkeys(d.label for f in inputs.frames[: until + 1] for d in f.detections)
    return [label for label in seen if label != cot.destination]


def grasp_events(inputs: CotInputs, cot: CotConfig) -> list[GraspEvent]:
    """Every gripper closing in the episode with the nearest object to its end effector."""
    events = []
    for k, arm in enumerate(inputs.arms):
        for close, opened in gripper_intervals(*gripper_signal(inputs, k, cot)):
            ee = _ee_near(inputs, k, close)
            best: tuple[float, str] | None = None
            if ee is not None:
                for label in _graspable(inputs, close, cot):
                    p = object_position_before(inputs, label, close)
                    if p is None:
                        continue
                    dist = float(np.linalg.norm(np.subtract(p, ee)))
                    if dist <= cot.grasp_max_distance_m and (best is None or dist < best[0]):
                        best = (dist, label)
            events.append(
                GraspEvent(arm.name, close, opened, best[1] if best else None, best[0] if best else None)
            )
    return sorted(events, key=lambda e: (e.close_frame, e.arm))


def _ee_near(inputs: CotInputs, arm: int, frame: int) -> Vec3 | None:
    """The arm's end effector at ``frame`` (or the nearest earlier frame where it is valid)."""
    for f in reversed(inputs.frames[: frame + 1]):
        p = f.end_effectors[arm]
        if p is not None:
            return p
    return None


def _start_position(inputs: CotInputs, label: str) -> Vec3 | None:
    """Median of the first valid 3D detections of ``label`` in the episode."""
    return _median_position(inputs.frames, label)


def side_arm(inputs: CotInputs, label: str) -> str:
    """The arm on the object's side: y > 0 (REP-103 left) -> the arm whose end effector starts leftmost."""
    ys = []
    for k in range(len(inputs.arms)):
        p = next((f.end_effectors[k] for f in inputs.frames if f.end_effectors[k] is not None), None)
        ys.append(p[1] if p is not None else 0.0)
    order = sorted(range(len(inputs.arms)), key=lambda k: ys[k])  # rightmost first
    p = _start_position(inputs, label)
    left = p is not None and p[1] > 0.0
    return inputs.arms[order[-1] if left else order[0]].name


def build_plan(inputs: CotInputs, feas: Feasibility, events: list[GraspEvent], destination: str) -> list[PlanStep]:
    """The ordered subtasks for the present targets (empty when none is present)."""
    del destination  # the destination is rendered, not planned per step
    steps: list[tuple[tuple[float, int, int], PlanStep]] = []
    for ti, target in enumerate(feas.targets_present):
        mine = [e for e in events if e.label == target]
        if mine:
            arm = mine[0].arm
            last = [e for e in mine if e.arm == arm][-1]
            pick_done: int | None = last.close_frame
            place_done = last.open_frame
            fallback = False
        else:
            arm, pick_done, place_done, fallback = side_arm(inputs, target), None, None, True
        for kind, (name, done) in enumerate((("pick", pick_done), ("place", place_done))):
            key = (math.inf if done is None else float(done), ti, kind)
            steps.append((key, PlanStep(name, arm, target, done, fallback)))
    steps.sort(key=lambda s: s[0])
    return [s for _, s in steps]


def current_step(plan: list[PlanStep], frame: int) -> int | None:
    """Index of the first step not completed at ``frame`` (None once all are done, or no plan)."""
    for i, step in enumerate(plan):
        if step.done_frame is None or step.done_frame > frame:
            return i
    return None


def future_frames(t: int, delta_t: int, n_frames: int) -> tuple[int, bool, int, bool]:
    """``(t', t' clamped, t'', t'' clamped)``: t' = floor(t/Δt)·Δt + Δt and t'' = t + Δt, clamped to
    the last frame."""
    last = n_frames - 1
    t1 = (t // delta_t) * delta_t + delta_t
    t2 = t + delta_t
    return min(t1, last), t1 > last, min(t2, last), t2 > last
