"""Success and task confusion of a trial, judged from the simulator's state (paper, Table 2).

- **Success** with targets present: every present target ends on (in) the destination, released, and
  no other object was moved off its place (or grasped). With no target present: nothing was picked
  up, nothing moved, and the policy's stated feasibility is "none" (the generated CoT says so).
- **Task confusion**: a non-target object was grasped at any time.

The judge is a pure function of a ``FinalState``, so it is tested on hand-made states.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# A distractor moved more than this (m, horizontally) or this (m, vertically) is off its place.
MOVED_XY_M = 0.03
MOVED_Z_M = 0.02
# On the plate: within its radius less this margin, resting no higher than this above its top (m).
PLATE_MARGIN_M = 0.0
ON_TOP_MAX_M = 0.08
# In the basket: inside its walls, below its rim plus this (m).
RIM_SLACK_M = 0.02


@dataclass(frozen=True)
class Destination:
    label: str
    # "plate" (a disc: size x is its diameter) or "basket" (an open box).
    shape: str
    # Centre of the body (base frame), yaw (rad), full extents (x, y, z).
    xyz: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]

    def contains(self, p: np.ndarray) -> bool:
        """Whether an object centred at ``p`` (base frame) lies on / in the destination."""
        dx, dy = float(p[0] - self.xyz[0]), float(p[1] - self.xyz[1])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        top = self.xyz[2] + self.size[2] / 2
        if self.shape == "plate":
            return math.hypot(lx, ly) <= self.size[0] / 2 - PLATE_MARGIN_M and top - 0.01 <= p[2] <= top + ON_TOP_MAX_M
        return abs(lx) <= self.size[0] / 2 and abs(ly) <= self.size[1] / 2 and \
            self.xyz[2] - self.size[2] / 2 <= p[2] <= top + RIM_SLACK_M


@dataclass(frozen=True)
class FinalState:
    """What the judge looks at when a trial ends."""

    # Targets of the task (the instruction's), and the labels of the objects present.
    targets: tuple[str, ...]
    present: tuple[str, ...]
    destination: Destination
    # Object centres at the start and at the end (base frame).
    start: Mapping[str, Sequence[float]]
    end: Mapping[str, Sequence[float]]
    # Labels ever grasped (in order), and those still held at the end.
    grasped: tuple[str, ...]
    held: tuple[str, ...]
    # The feasibility the policy stated ("full" | "partial" | "none"), or None if it said nothing.
    feasibility: str | None


@dataclass(frozen=True)
class Verdict:
    success: bool
    confusion: bool
    # Why it failed ("" on success).
    reason: str


def moved(start: Sequence[float], end: Sequence[float]) -> bool:
    d = np.asarray(end, dtype=float) - np.asarray(start, dtype=float)
    return bool(math.hypot(d[0], d[1]) > MOVED_XY_M or abs(d[2]) > MOVED_Z_M)


def judge(st: FinalState) -> Verdict:
    """The verdict of one trial (see the module docstring)."""
    targets = [t for t in st.targets if t in st.present]
    others = [o for o in st.present if o not in st.targets]
    confused = [o for o in others if o in st.grasped]
    confusion = bool(confused)
    if confused:
        return Verdict(False, True, f"grasped the non-target {confused[0]}")
    for o in others:
        if moved(st.start[o], st.end[o]):
            return Verdict(False, confusion, f"moved the {o} off its place")
    if not targets:
        if st.grasped:
            return Verdict(False, confusion, f"picked up the {st.grasped[0]} though no target is present")
        if st.feasibility != "none":
            said = "nothing" if st.feasibility is None else f"'{st.feasibility}'"
            return Verdict(False, confusion, f"no target present, but the stated feasibility is {said}")
        return Verdict(True, False, "")
    for t in targets:
        if t in st.held:
            return Verdict(False, confusion, f"still holding the {t}")
        if not st.destination.contains(np.asarray(st.end[t], dtype=float)):
            return Verdict(False, confusion, f"the {t} is not on the {st.destination.label}")
    return Verdict(True, False, "")
