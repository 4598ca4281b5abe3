"""The paper's two tasks: objects, availability variants, targets and randomised placements.

Everything is in the robot base frame (x forward, y left, z up), metres. Each object's long side is
its local x axis, so a top-down grasp closes the fingers along its local y axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from annotator.errors import ConfigError

TABLE_TOP_Z = 0.75
# The top of the clothes rack's shelf (Outfit Selection).
RACK_TOP_Z = TABLE_TOP_Z + 0.08
# The x extent of the rack's shelf (it spans the table's width in y).
RACK_X = (0.54, 0.76)
# Largest random displacement (m) and rotation (rad) of a placement.
MAX_SHIFT_M = 0.10
MAX_YAW_RAD = math.radians(30.0)


@dataclass(frozen=True)
class ObjectSpec:
    # Label, exactly as in pipelines/*.toml [graph] classes.
    label: str
    # MuJoCo geom type: "box", "ellipsoid", "capsule" or "cylinder"; "plate" and "basket" are static.
    shape: str
    # Full extents of the axis-aligned bounding box in the object frame (x, y, z), metres.
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    mass: float = 0.1


@dataclass(frozen=True)
class TaskSpec:
    name: str
    instruction: str
    objects: tuple[ObjectSpec, ...]
    # The destination (static): the plate or the basket.
    destination: ObjectSpec
    # Labels that satisfy the instruction (both targets of the paper's table).
    targets: tuple[str, ...]
    # Variant number -> labels present (the paper's availability table).
    variants: dict[int, tuple[str, ...]]
    # Nominal (x, y) slots of the graspable objects; a target takes a slot on its arm's side.
    slots: tuple[tuple[float, float], ...]
    # Nominal (x, y) of the destination.
    destination_xy: tuple[float, float]
    # Height of the surface the graspable objects rest on.
    support_z: float
    # Place points on the destination, per arm, relative to its centre (x, y) in its own frame. Objects
    # are put down turned so that their long side runs along y (the hands stay apart).
    place_offsets: dict[str, tuple[float, float]]
    # Height above the destination's top at which objects are released.
    release_height: float = 0.02
    # The x range (base frame) the graspable objects' footprints must stay within (the rack's shelf).
    support_x: tuple[float, float] = (0.2, 0.9)
    # Nominal yaw of the graspable objects (pi/2: long side along y, e.g. folded clothes on the rack).
    object_yaw: float = 0.0

    def spec(self, label: str) -> ObjectSpec:
        for o in (*self.objects, self.destination):
            if o.label == label:
                return o
        raise KeyError(label)


FOOD = TaskSpec(
    name="food_preparation",
    instruction="I want to eat spicy river food.",
    objects=(
        ObjectSpec("egg", "ellipsoid", (0.058, 0.046, 0.04), (0.95, 0.9, 0.78, 1), 0.06),
        ObjectSpec("tomato", "ellipsoid", (0.07, 0.07, 0.06), (0.85, 0.1, 0.08, 1), 0.12),
        ObjectSpec("fish", "ellipsoid", (0.16, 0.055, 0.04), (0.55, 0.62, 0.7, 1), 0.2),
        ObjectSpec("pepper", "capsule", (0.12, 0.044, 0.044), (0.1, 0.6, 0.12, 1), 0.06),
    ),
    destination=ObjectSpec("plate", "plate", (0.26, 0.26, 0.016), (0.96, 0.96, 0.96, 1), 0.5),
    targets=("fish", "pepper"),
    variants={1: ("egg", "tomato", "fish", "pepper"), 2: ("egg", "tomato", "pepper"), 3: ("egg", "tomato")},
    slots=((0.42, 0.27), (0.62, 0.19), (0.42, -0.27), (0.62, -0.19)),
    destination_xy=(0.42, 0.0),
    support_z=TABLE_TOP_Z,
    place_offsets={"left": (-0.04, 0.06), "right": (0.04, -0.06)},
)

OUTFIT = TaskSpec(
    name="outfit_selection",
    instruction="It is a hot day today. Get me something to wear.",
    objects=(
        ObjectSpec("sweater", "box", (0.16, 0.072, 0.045), (0.15, 0.3, 0.2, 1), 0.25),
        ObjectSpec("t-shirt", "box", (0.14, 0.062, 0.03), (0.95, 0.8, 0.2, 1), 0.15),
        ObjectSpec("shorts", "box", (0.12, 0.066, 0.035), (0.2, 0.3, 0.7, 1), 0.18),
    ),
    destination=ObjectSpec("basket", "basket", (0.26, 0.34, 0.07), (0.42, 0.24, 0.12, 1), 1.0),
    targets=("t-shirt", "shorts"),
    variants={1: ("sweater", "t-shirt", "shorts"), 2: ("sweater", "t-shirt"), 3: ("sweater",)},
    slots=((0.65, 0.22), (0.65, 0.0), (0.65, -0.22)),
    destination_xy=(0.36, 0.0),
    support_z=RACK_TOP_Z,
    support_x=(RACK_X[0] + 0.01, RACK_X[1] - 0.01),
    place_offsets={"left": (-0.04, 0.07), "right": (0.04, -0.07)},
    release_height=0.03,
    object_yaw=math.pi / 2,
)

TASKS = {t.name: t for t in (FOOD, OUTFIT)}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ConfigError(f"annotate sim: --task '{name}': expected one of {', '.join(TASKS)}")
    return TASKS[name]


@dataclass(frozen=True)
class Placement:
    label: str
    # Centre of the object's bounding box, base frame.
    xyz: tuple[float, float, float]
    # Rotation about z (rad).
    yaw: float


def arm_side(y: float) -> str:
    """The arm on an object's side (REP-103: +y is left)."""
    return "left" if y > 0 else "right"


def _corners(cx: float, cy: float, sx: float, sy: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[sx, sy], [-sx, sy], [-sx, -sy], [sx, -sy]]) * 0.5
    return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def _overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two convex quads (4x2 corners), with a clearance margin."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


def sample_layout(task: TaskSpec, variant: int, rng: np.random.Generator) -> list[Placement]:
    """Placements of the destination and the variant's objects (destination first, then task order).

    Targets go to slots on opposite sides (so each arm has at most one), the other objects fill the
    remaining slots; every placement is then shifted by up to MAX_SHIFT_M and rotated by up to
    MAX_YAW_RAD, resampled until no two footprints come closer than 2 cm.
    """
    present = task.variants[variant]
    labels = [o.label for o in task.objects if o.label in present]
    targets = [t for t in task.targets if t in labels]
    left_slots = [i for i, s in enumerate(task.slots) if s[1] > 0]
    right_slots = [i for i, s in enumerate(task.slots) if s[1] < 0]
    assign: dict[str, int] = {}
    free = list(range(len(task.slots)))
    sides = [left_slots, right_slots]
    if rng.random() < 0.5:
        sides.reverse()
    for t, side_slots in zip(targets, sides, strict=False):
        slot = int(rng.choice(side_slots))
        assign[t] = slot
        free.remove(slot)
    rest = [lab for lab in labels if lab not in assign]
    order = rng.permutation(len(free))
    for lab, k in zip(rest, order, strict=False):
        assign[lab] = free[int(k)]
    for _attempt in range(2000):
        out: list[Placement] = []
        quads: list[np.ndarray] = []
        items = [(task.destination, task.destination_xy, 0.5, 0.0)] + [
            (task.spec(lab), task.slots[assign[lab]], 1.0, task.object_yaw) for lab in labels
        ]
        ok = True
        for spec, (x0, y0), scale, yaw0 in items:
            r = MAX_SHIFT_M * scale * math.sqrt(rng.random())
            a = rng.uniform(-math.pi, math.pi)
            x, y = x0 + r * math.cos(a), y0 + r * math.sin(a)
            yaw = yaw0 + float(rng.uniform(-MAX_YAW_RAD, MAX_YAW_RAD) * scale)
            if spec.label in task.targets and arm_side(y) != arm_side(y0):
                ok = False
                break
            quad = _corners(x, y, spec.size[0], spec.size[1], yaw)
            if spec is not task.destination and not (
                task.support_x[0] <= quad[:, 0].min() and quad[:, 0].max() <= task.support_x[1]
            ):
                ok = False
                break
            if any(_overlap(quad, q, 0.02) for q in quads):
                ok = False
                break
            quads.append(quad)
            base_z = TABLE_TOP_Z if spec is task.destination else task.support_z
            out.append(Placement(spec.label, (float(x), float(y), base_z + spec.size[2] / 2), yaw))
        if ok:
            return out
    raise RuntimeError(f"no collision-free layout for {task.name} variant {variant}")  # pragma: no cover
