"""Causal temporal fusion of object estimates: one track per object (``[graph] temporal = "causal"``).

The graph stage feeds a ``Tracker`` one frame at a time, in frame order: the frame's measurements (a
detection's label and base-frame position from the depth modes, or no position when its depth is
invalid; the end effector holding it, from the held-object rule; whether the view is partly hidden).
The tracker answers with the frame's object nodes. A frame's answer depends on that frame and earlier
ones only, so the same code can run online (a policy building its graph at inference time).

- Association: per label, measurements to tracks by 3D distance within a gate around each track's
  prediction (optimal assignment, confirmed tracks preferred); then confirmed tracks left over that a
  gripper is near take measurements left over within ``WIDE_GATE_M`` (a fast pick-up: no ghost left
  behind). Unmatched measurements start tentative tracks.
- Confirmation: a track becomes a node at its ``CONFIRM_HITS``-th detection; a tentative track missed
  more than ``TENTATIVE_MAX_MISSES`` frames is dropped. A lone false box never becomes a node.
- Resting objects (a new track starts at rest): the node is the per-axis median of the latest
  ``REST_WINDOW`` measurements (``method = "fused"``): steady under box jitter. Objects move only when a
  gripper moves them: out of every end effector's reach (``REACH_M``) every measurement is a sample of
  the rest; within reach, one outside ``REST_TOL_M`` is held off and ``MOVE_FRAMES`` consecutive ones
  start a motion. A partly hidden view within ``OCCLUDED_TOL_M`` leaves the estimate as it is.
- Moving objects: the node is the frame's measurement (method: the depth mode), with a velocity for
  predictions; ``SETTLE_FRAMES`` measurements within ``SETTLE_TOL_M`` of their mean, or out of reach,
  and it is at rest again (a rest within ``REST_TOL_M`` of the previous one takes back its samples).
- Held objects: a measurement the held-object rule placed at an end effector is used as is
  (``method = "grasp"``); while missed, or for one view the rule does not call held, the node follows
  that end effector.
- Missed objects: a confirmed track without a detection is carried forward for up to
  ``MAX_PREDICTED`` frames (``method = "predicted"``): resting at its estimate, held at its end
  effector, moving by its velocity (at most ``MAX_PREDICT_S`` ahead, for ``MAX_PREDICTED_MOVING``
  frames); then dropped.
- Invalid depth: a detection without a position may stand for a confirmed track of its label that
  nothing else matched (the track is predicted; the record is that detection's). Otherwise it becomes
  an invalid node when its label had such detections in ``CONFIRM_HITS`` consecutive frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CONFIRM_HITS = 2
TENTATIVE_MAX_MISSES = 1
MAX_PREDICTED = 10
MAX_PREDICTED_MOVING = 3
MAX_PREDICT_S = 0.1
GATE_M = 0.06
WIDE_GATE_M = 0.15
REST_TOL_M = 0.012
OCCLUDED_TOL_M = 0.05
MOVE_FRAMES = 2
SETTLE_FRAMES = 4
SETTLE_TOL_M = 0.006
REST_WINDOW = 60
# Objects move only when a gripper moves them: out of every end effector's reach by this much, an
# object's measurements are samples of its rest (and a moving one settles after SETTLE_FRAMES of them).
REACH_M = 0.1
# Methods of a node obtained other than from this frame's depth estimate.
FUSED, PREDICTED, GRASP = "fused", "predicted", "grasp"


@dataclass(frozen=True)
class Measurement:
    """One detection of a frame, as the tracker sees it."""

    label: str
    position: np.ndarray | None  # (3,) base frame; None: no valid depth
    held_by: int | None = None  # end effector index (the held-object rule placed it there)
    occluded: bool = False  # partly hidden view
    payload: Any = None  # the caller's (e.g. the detection's record); handed back with the node


@dataclass(frozen=True)
class Node:
    """One object node of a frame."""

    track: int  # -1: an invalid detection, not a track
    label: str
    position: np.ndarray  # (3,) base frame; NaN for an invalid node
    method: str  # FUSED, PREDICTED, GRASP, or "" (this frame's measurement as is)
    measurement: int | None  # index of the frame's measurement used (None: carried forward)
    payload: Any  # that measurement's payload, or the track's latest one when carried forward
    held_by: int | None = None  # the end effector holding it (the track is held)


@dataclass
class _Track:
    id: int
    label: str
    position: np.ndarray  # the latest node position
    stamp_s: float  # time of the latest measurement
    payload: Any
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    mode: str = "moving"  # "rest" | "moving" | "held"
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    held_by: int | None = None
    rest: list[np.ndarray] = field(default_factory=list)
    estimate: np.ndarray | None = None  # the resting estimate
    previous_rest: list[np.ndarray] = field(default_factory=list)
    pending: list[np.ndarray] = field(default_factory=list)  # consecutive measurements off the rest
    recent: list[np.ndarray] = field(default_factory=list)  # the latest moving measurements
    far: int = 0  # consecutive moving measurements out of every end effector's reach

    def predict(self, stamp_s: float, ee: np.ndarray | None) -> np.ndarray:
        if self.mode == "held" and ee is not None and self.held_by is not None and np.isfinite(ee[self.held_by]).all():
            return np.asarray(ee[self.held_by], dtype=np.float64)
        if self.mode == "rest" and self.estimate is not None:
            return self.estimate
        dt = min(max(stamp_s - self.stamp_s, 0.0), MAX_PREDICT_S)
        return self.position + self.velocity * dt


def _median(points: list[np.ndarray]) -> np.ndarray:
    """Per-axis median (one sort: numpy's axis-0 median of a narrow array is slow)."""
    a = np.sort(np.stack(points), axis=0)
    n = len(a)
    return np.asarray((a[(n - 1) // 2] + a[n // 2]) / 2.0, dtype=np.float64)


class Tracker:
    """The causal tracker of one camera's objects over one episode (see the module docstring)."""

    def __init__(self, labels: Sequence[str] = ()) -> None:
        self.order = {lab: i for i, lab in enumerate(labels)}
        self.tracks: list[_Track] = []
        self.next_id = 0
        self.invalid_run: dict[str, int] = {}

    def _rank(self, label: str) -> int:
        if label not in self.order:
            self.order[label] = len(self.order)
        return self.order[label]

    def step(self, stamp_s: float, measurements: Sequence[Measurement], ee: np.ndarray | None = None) -> list[Node]:
        """The object nodes of the next frame, in (label order, track id) order; invalid nodes last."""
        from scipy.optimize import linear_sum_assignment

        matched: dict[int, int] = {}  # track index -> measurement index
        used: set[int] = set()
        jumped: set[int] = set()  # tracks matched through the wide gate
        valid = [i for i, m in enumerate(measurements) if m.position is not None]
        for label in sorted({measurements[i].label for i in valid}, key=self._rank):
            ti = [k for k, t in enumerate(self.tracks) if t.label == label]
            mi = [i for i in valid if measurements[i].label == label]
            if not ti:
                continue
            cost = np.full((len(ti), len(mi)), 1e6)
            for a, k in enumerate(ti):
                t = self.tracks[k]
                pred = t.predict(stamp_s, ee)
                dt = min(max(stamp_s - t.stamp_s, 0.0), MAX_PREDICT_S)
                gate = GATE_M + math.hypot(*t.velocity) * dt
                for b, i in enumerate(mi):
                    p = measurements[i].position
                    assert p is not None
                    dist = math.dist(p, pred)
                    if measurements[i].held_by is not None and t.mode == "held" and measurements[i].held_by == t.held_by:
                        dist = 0.0  # held by the same hand: the same object
                    if dist <= gate:
                        cost[a, b] = dist + (0.0 if t.confirmed else GATE_M)
            rows, cols = linear_sum_assignment(cost)
            for a, b in zip(rows, cols, strict=True):
                if cost[a, b] < 1e6:
                    matched[ti[a]] = mi[b]
                    used.add(mi[b])
            # A confirmed track a gripper is near may have been moved farther than the gate in one frame (a
            # fast pick-up): it takes a measurement left over within WIDE_GATE_M, rather than leave a ghost.
            left_t = [k for k in ti if k not in matched and self.tracks[k].confirmed]
            left_m = [i for i in mi if i not in used]
            if left_t and left_m:
                wide = np.full((len(left_t), len(left_m)), 1e6)
                for a, k in enumerate(left_t):
                    pred = self.tracks[k].predict(stamp_s, ee)
                    if not _near(ee, pred):
                        continue
                    for b, i in enumerate(left_m):
                        p = measurements[i].position
                        assert p is not None
                        dist = math.dist(p, pred)
                        if dist <= WIDE_GATE_M:
                            wide[a, b] = dist
                rows, cols = linear_sum_assignment(wide)
                for a, b in zip(rows, cols, strict=True):
                    if wide[a, b] < 1e6:
                        matched[left_t[a]] = left_m[b]
                        used.add(left_m[b])
                        jumped.add(left_t[a])
        out: list[tuple[_Track, Node]] = []
        keep: list[_Track] = []
        for k, t in enumerate(self.tracks):
            if k in matched:
                i = matched[k]
                m = measurements[i]
                assert m.position is not None
                if k in jumped and t.mode == "rest":  # it moved: a motion starts now
                    t.previous_rest, t.mode, t.rest, t.estimate, t.pending = t.rest, "moving", [], None, []
                    t.recent, t.far = [], 0
                pos, method = self._update(t, m.position, m, stamp_s, ee)
                t.payload = m.payload
                if t.confirmed or t.hits >= CONFIRM_HITS:
                    t.confirmed = True
                    out.append((t, Node(t.id, t.label, pos, method, i, m.payload, _holder(t))))
                keep.append(t)
                continue
            t.misses += 1
            if not t.confirmed:
                if t.misses <= TENTATIVE_MAX_MISSES:
                    keep.append(t)
                continue
            if t.misses > (MAX_PREDICTED if t.mode != "moving" else MAX_PREDICTED_MOVING):
                continue
            keep.append(t)
            pos = t.predict(stamp_s, ee)
            # A detection of this label without a valid depth: most likely this object; its record stands.
            stand_in = next((i for i, mm in enumerate(measurements)
                             if mm.position is None and mm.label == t.label and i not in used), None)
            if stand_in is not None:
                used.add(stand_in)
            payload = measurements[stand_in].payload if stand_in is not None else t.payload
            out.append((t, Node(t.id, t.label, np.array(pos, dtype=np.float64), PREDICTED, stand_in, payload,
                                _holder(t))))
        for i, m in enumerate(measurements):
            if i in used or m.position is None:
                continue
            t = _Track(self.next_id, m.label, np.array(m.position, dtype=np.float64), stamp_s, m.payload)
            self.next_id += 1
            if m.held_by is not None:
                t.mode, t.held_by = "held", m.held_by
            elif not m.occluded:  # first seen: at rest until its measurements say otherwise
                t.mode, t.rest, t.estimate = "rest", [t.position], t.position.copy()
            keep.append(t)
            if CONFIRM_HITS <= 1:
                t.confirmed = True
                out.append((t, Node(t.id, t.label, t.position.copy(), GRASP if m.held_by is not None else "", i,
                                    m.payload, _holder(t))))
        self.tracks = keep
        nodes = [n for _, n in sorted(out, key=lambda tn: (self._rank(tn[0].label), tn[0].id))]
        return nodes + self._invalid_nodes(measurements, used)

    def _invalid_nodes(self, measurements: Sequence[Measurement], used: set[int]) -> list[Node]:
        left = [i for i, m in enumerate(measurements) if m.position is None and i not in used]
        labels = {measurements[i].label for i in left}
        self.invalid_run = {lab: self.invalid_run.get(lab, 0) + 1 for lab in labels}
        nan = np.full(3, np.nan)
        return [Node(-1, measurements[i].label, nan.copy(), "", i, measurements[i].payload) for i in left
                if self.invalid_run[measurements[i].label] >= CONFIRM_HITS]

    def _update(self, t: _Track, p: np.ndarray, m: Measurement, stamp_s: float,
                ee: np.ndarray | None) -> tuple[np.ndarray, str]:
        """Fold one matched measurement into its track: the node's position and method."""
        p = np.asarray(p, dtype=np.float64)
        dt = stamp_s - t.stamp_s
        if dt > 0 and t.mode == "moving":  # velocity from consecutive moving measurements only
            t.velocity = 0.5 * (t.velocity + (p - t.position) / dt)
        t.hits += 1
        t.misses = 0
        t.stamp_s = stamp_s
        if m.held_by is not None:
            t.mode, t.held_by = "held", m.held_by
            t.rest, t.estimate, t.pending, t.recent = [], None, [], []
            t.position, t.velocity = p, np.zeros(3)
            return p, GRASP
        if t.mode == "rest" and t.estimate is not None:
            dev = math.dist(p, t.estimate)
            near = _near(ee, t.estimate)
            if dev <= REST_TOL_M or not near:
                # Within the rest's tolerance, or out of every gripper's reach (nothing moves it): a sample
                # of the rest position; the median discounts the outliers among them.
                t.pending = []
                if not m.occluded:
                    t.rest = [*t.rest[-(REST_WINDOW - 1):], p]
                    t.estimate = _median(t.rest)
                t.position = t.estimate
                t.velocity = np.zeros(3)
                return t.estimate, FUSED
            if m.occluded and dev <= OCCLUDED_TOL_M:
                t.velocity = np.zeros(3)
                return t.estimate, FUSED
            t.pending.append(p)
            if len(t.pending) < MOVE_FRAMES:
                t.velocity = np.zeros(3)
                return t.estimate, FUSED
            t.previous_rest = t.rest
            t.mode, t.rest, t.estimate, t.recent, t.pending = "moving", [], None, list(t.pending), []
            t.far = 0
        else:
            if t.mode == "held":
                hand = ee[t.held_by] if ee is not None and t.held_by is not None else None
                t.pending.append(p)
                if hand is not None and np.isfinite(hand).all() and len(t.pending) < MOVE_FRAMES:
                    # One view the held-object rule missed (a jittered box): still in the hand.
                    t.position, t.velocity = np.asarray(hand, dtype=np.float64), np.zeros(3)
                    return t.position, GRASP
                t.mode, t.held_by, t.recent, t.pending = "moving", None, t.pending[:-1], []
                t.far = 0
                t.velocity = np.zeros(3)
            t.recent = [*t.recent[-(SETTLE_FRAMES - 1):], p]
        t.position = p
        t.far = 0 if _near(ee, p) else t.far + 1
        if len(t.recent) >= SETTLE_FRAMES:
            mean = np.mean(np.stack(t.recent), axis=0)
            steady = max(math.dist(r, mean) for r in t.recent) <= SETTLE_TOL_M
            if steady or t.far >= SETTLE_FRAMES:
                t.mode = "rest"
                back = bool(t.previous_rest) and math.dist(_median(t.previous_rest), mean) <= REST_TOL_M
                t.rest = [*t.previous_rest, *t.recent][-REST_WINDOW:] if back else list(t.recent)
                t.estimate = _median(t.rest)
                t.recent, t.velocity = [], np.zeros(3)
                t.position = t.estimate
                return t.estimate, FUSED
        return p, ""


def _holder(t: _Track) -> int | None:
    return t.held_by if t.mode == "held" else None


def _near(ee: np.ndarray | None, p: np.ndarray) -> bool:
    """Whether an end effector is within ``REACH_M`` of ``p`` (unknown end effectors: assumed near)."""
    if ee is None or len(ee) == 0:
        return True
    for e in ee:
        d = math.dist(e, p)
        if not d > REACH_M:  # within reach, or unknown (NaN)
            return True
    return False
