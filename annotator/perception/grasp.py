"""The two episode-level rules of the graph's default ``centroid`` mode (pipelines/README.md, [graph]).

An object between the fingers of a gripper and touching its TCP is *held* and placed at the end
effector (``held_by``, from ``gripper_states``; the hand hides most of it), and a resting object seen
partly hidden keeps the estimate of its latest clear view when its visible points have not moved
(``keep_through_occlusion`` over the episode's ``ObjectView``s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from annotator.config import PipelineConfig
from annotator.perception.inputs import GraphInputs

# Views of an object with at most this fraction of its outline hidden are references.
OCCLUDED_MAX = 0.05
# An occluded view whose visible points lie within this (plus half a pixel's footprint) of a
# reference's points shows an object that has not moved.
VIEW_TOL_M = 0.005
# Occluded views are compared by at most this many of their points; references are kept as the means
# of their points in cubes of this size (the tolerance grows by its half diagonal).
VIEW_POINTS = 400
VIEW_VOXEL_M = 0.004


@dataclass(frozen=True)
class ObjectView:
    frame: int
    det: int  # index in the frame's detections
    node: int
    label: str
    position: np.ndarray  # the estimate (base frame)
    cloud: np.ndarray  # visible points (base frame), subsampled
    occluded: float
    tol: float


def subsample(points: np.ndarray | None, n: int) -> np.ndarray:
    if points is None:
        return np.zeros((0, 3))
    step = max(1, -(-len(points) // n))
    return points[::step]


def voxel_means(points: np.ndarray | None, size: float) -> np.ndarray:
    """The mean point of each occupied cube of side ``size`` (a deterministic, even thinning)."""
    if points is None or len(points) == 0:
        return np.zeros((0, 3))
    keys = np.floor(points / size).astype(np.int64)
    lo = keys.min(axis=0)
    span = [int(s) for s in keys.max(axis=0) - lo + 1]
    cells = span[0] * span[1] * span[2]
    if not np.isfinite(points).all() or cells >= 1 << 62:  # not packable into one int64 key
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
    else:
        # One int64 key per cube whose order is the rows' lexicographic order (np.unique's, axis=0).
        packed = ((keys[:, 0] - lo[0]) * span[1] + (keys[:, 1] - lo[1])) * span[2] + (keys[:, 2] - lo[2])
        if cells <= max(4 * len(points), 1 << 16):  # linear time: a dense count over the cubes
            counts = np.bincount(packed, minlength=cells)
            occupied = np.flatnonzero(counts)
            lut = np.zeros(cells, dtype=np.intp)
            lut[occupied] = np.arange(len(occupied))
            inverse, counts = lut[packed], counts[occupied]
        else:
            _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    # bincount sums in point order, as np.add.at does: the same float64 sums, bit for bit.
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=len(counts)) for k in range(3)], axis=1)
    return sums / counts[:, None]


def keep_through_occlusion(views: list[ObjectView], cols: dict[str, list[Any]]) -> int:
    """Objects at rest seen partly hidden keep the estimate of their latest unhidden view.

    A hidden part shifts the visible centroid. When a view is occluded (more than OCCLUDED_MAX of its
    outline lies against something nearer) and its visible points all lie on the latest unoccluded
    view of the same label (the object has not moved, only lost pixels), that view's estimate stands.
    Runs forward, then backward (an object hidden from the start takes its first clear view).
    """
    from scipy.spatial import cKDTree

    changed = 0
    done: set[tuple[int, int]] = set()
    trees: dict[int, Any] = {}
    for order in (views, views[::-1]):
        ref: dict[str, ObjectView] = {}
        for v in order:
            if v.occluded <= OCCLUDED_MAX:
                ref[v.label] = v
                continue
            r = ref.get(v.label)
            if r is None or (v.frame, v.det) in done or len(v.cloud) == 0:
                continue
            if id(r) not in trees:
                trees[id(r)] = cKDTree(r.cloud)
            d, _ = trees[id(r)].query(v.cloud)
            if float(np.percentile(d, 90)) > max(v.tol, r.tol) + 0.87 * VIEW_VOXEL_M:
                continue
            pos = [float(x) for x in r.position]
            cols["node_positions"][v.frame][v.node] = pos
            det = cols["detections"][v.frame][v.det]
            det["point_base"] = pos
            det["method"] = f"occluded: kept from frame {int(cols['frame_index'][r.frame])}"
            done.add((v.frame, v.det))
            changed += 1
    return changed


# Slack (m) on the finger opening when testing that an object lies between the fingers.
FINGER_SLACK_M = 0.01


@dataclass(frozen=True)
class GripperStates:
    """Per frame and end effector: its TCP, closing axis, finger opening and approach direction."""

    tcp: np.ndarray  # (F, E, 3)
    axis: np.ndarray  # (F, E, 3) unit vector between the two finger links
    opening: np.ndarray  # (F, E) distance between the finger links (m)
    approach: np.ndarray  # (F, E, 3) unit vector from the arm's last joint towards the TCP, ⟂ axis
    # (F, E) how far each gripper has closed, 0 = open .. 1 = closed (kinematics.Gripper.closure), NaN unknown.
    closure: np.ndarray | None = None
    # End effector -> why the grasp rule cannot use its gripper ("" entries left out).
    unusable: tuple[tuple[str, str], ...] = ()


def gripper_states(inp: GraphInputs, cfg: PipelineConfig) -> GripperStates:
    """The episode's ``GripperStates`` from its forward kinematics."""
    return gripper_states_from(inp.model, inp.layout, cfg.robot.end_effectors, inp.link_T, inp.robot_positions,
                               inp.q, cfg.robot.joints)


def gripper_states_from(model: Any, layout: Any, end_effectors: Sequence[str], link_T: dict[str, np.ndarray],
                        robot_positions: np.ndarray, q: np.ndarray | None = None,
                        joints: Sequence[str] = ()) -> GripperStates:
    """``GripperStates`` of F frames from forward kinematics: ``link_T`` maps each finger link to its
    ``T_base_link`` (F, 4, 4), ``robot_positions`` (F, R, 3) are the layout's node positions (the graph
    stage passes a whole episode, the closed-loop evaluation one live frame); ``q`` (F, J) the joint
    vector in ``joints`` order, for each gripper's closure (NaN where not given)."""
    n = robot_positions.shape[0]
    ees = list(end_effectors)
    axis = np.full((n, len(ees), 3), np.nan)
    opening = np.full((n, len(ees)), np.nan)
    closure = np.full((n, len(ees)), np.nan)
    unusable: list[tuple[str, str]] = []
    tcp = robot_positions[:, list(layout.end_effector_nodes)]
    joint_list = list(joints)
    for e, ee in enumerate(ees):
        g = model.gripper(ee)
        if q is not None and g.joints and g.joints[0] in joint_list and n:
            closure[:, e] = g.closure(q[:, joint_list.index(g.joints[0])])
        if not g.joints or len(g.finger_links) != 2:
            unusable.append((ee, f"{len(g.finger_links)} finger links ({', '.join(g.finger_links) or 'none'}) and "
                                 f"{'joint ' + g.joints[0] if g.joints else 'no gripper joint in [robot] joints'}; "
                                 f"name the two finger pads in [robot] grippers"))
            continue
        if n == 0:
            continue
        d = link_T[g.finger_links[1]][:, :3, 3] - link_T[g.finger_links[0]][:, :3, 3]
        opening[:, e] = np.linalg.norm(d, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            axis[:, e] = d / opening[:, e, None]
    approach = np.full_like(axis, np.nan)
    for e, node in enumerate(layout.end_effector_nodes):
        if node > 0 and layout.types[node - 1] == "joint":
            a = tcp[:, e] - robot_positions[:, node - 1]
            a -= np.einsum("fi,fi->f", a, np.nan_to_num(axis[:, e]))[:, None] * np.nan_to_num(axis[:, e])
            with np.errstate(invalid="ignore", divide="ignore"):
                approach[:, e] = a / np.linalg.norm(a, axis=1, keepdims=True)
    return GripperStates(tcp, axis, opening, approach, closure, tuple(unusable))


def held_by(points_base: np.ndarray | None, grippers: GripperStates, f: int, radius: float) -> int | None:
    """The end effector holding an object, from its visible points (base frame) at frame ``f``, or None.

    A held object is mostly hidden by the hand, so its visible points say little about its centre;
    the closed fingers do: the object lies between them, centred on the TCP. An object is held by a
    gripper when its visible points come within ``radius`` of the TCP, lie between the fingers (90% of
    them within half the finger opening + ``FINGER_SLACK_M`` along the closing axis: a large support
    such as the table or a plate under the fingers is not) and surround the TCP along the approach
    direction (an object still below the fingertips is not held yet).
    """
    if points_base is None or radius <= 0 or len(points_base) == 0:
        return None
    best, best_d = None, np.inf
    for e in range(grippers.tcp.shape[1]):
        if not (np.isfinite(grippers.axis[f, e]).all() and np.isfinite(grippers.approach[f, e]).all()):
            continue
        rel = points_base - grippers.tcp[f, e]
        d = math.sqrt(float(np.min(np.einsum("ij,ij->i", rel, rel))))
        if d > radius or d >= best_d:  # not within reach (or another gripper is nearer): the rest is moot
            continue
        across = np.abs(rel @ grippers.axis[f, e])
        along = rel @ grippers.approach[f, e]
        between = float(np.partition(across, int(0.9 * (len(across) - 1)))[int(0.9 * (len(across) - 1))]) \
            <= grippers.opening[f, e] / 2 + FINGER_SLACK_M
        around = float(along.min()) - FINGER_SLACK_M <= 0.0 <= float(along.max()) + FINGER_SLACK_M
        if d <= radius and between and around and d < best_d:
            best, best_d = e, d
    return best
