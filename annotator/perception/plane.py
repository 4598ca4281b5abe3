"""Object nodes without depth (``[graph] depth = "plane"``): a detection's box and a known support surface.

An RGB-only camera sees an object's outline; with the camera pose (FK + mount), its K and the height of
the horizontal surface the objects rest on (``[graph] support_z_m``: the plane z = support_z_m in
``[robot] base_frame``, e.g. the table top), the box determines an upright object standing on that
plane. ``plane_point`` solves for its centre (x, y), horizontal radius r and half height h (four
unknowns) so that the object's outline, projected exactly under perspective, has the detection's box
(four edges), by Gauss-Newton from a sphere on the box centre's ray:

- ``cylinder`` (``[graph] plane_shape``, the default): an upright cylinder; its outline's box is the union
  of the boxes of its top and bottom discs (flat discs: plates, boxes, cups);
- ``ellipsoid``: an ellipsoid of revolution, whose outline is the conic of its dual quadric ``P Q* Pᵀ``
  (fruit, balls).

The node is ``(x, y, support_z_m + h)``. No object size or model is needed; what a box cannot tell is
the object's extent along the line of sight, taken equal to its width: an elongated object seen
lengthwise comes out taller and nearer than it is. Boxes cut by the image's bottom edge (the contact is
not seen), boxes that do not look down onto the plane, boxes that no object resting on the plane fits
within ``FIT_TOL_PX`` (the object rests on another surface, or ``support_z_m`` is wrong) and points
outside [min_depth_m, max_depth_m] give invalid nodes (kept, flagged with the reason).

Held objects (``held_in_image``): a gripper that is closed on something (its closure between
``HOLD_MIN_CLOSURE`` and ``HOLD_MAX_CLOSURE``: closing, but not closed on nothing) holds the smallest
detected box that contains its TCP's image; that object's node goes to the end effector, as in the
depth modes (a carried object is off the plane).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from annotator.geometry import invert_transform
from annotator.perception.backprojection import DepthEstimate

# A gripper closed at least this far (0 = open, 1 = closed) and at most this far holds what is at its TCP.
HOLD_MIN_CLOSURE = 0.1
HOLD_MAX_CLOSURE = 0.97
# The TCP's image may lie this fraction of the box's size outside the box (the hand covers the object's edge).
HOLD_BOX_MARGIN = 0.1
# Gauss-Newton iterations of the box fit.
PLANE_ITERATIONS = 12
# The fitted object is at most this much taller (half height) than wide (radius).
MAX_HALF_HEIGHT_PER_RADIUS = 10.0
# A fit whose box is off the detection's by more than this (pixels) is no object resting on the plane.
FIT_TOL_PX = 2.0
# Bottom edges within this many pixels of the image's bottom border are cut by it.
BORDER_PX = 1.0


@dataclass(frozen=True)
class PlaneEstimate:
    """A detection's node from the support plane (base frame) and the camera-frame point."""

    point_base: tuple[float, float, float]
    point_cam: tuple[float, float, float]
    depth_m: float  # the point's z in the camera frame; NaN if none
    valid: bool
    reason: str  # "" when valid
    radius_m: float = float("nan")  # the estimated horizontal radius R
    height_m: float = float("nan")  # the estimated height H


def _invalid(reason: str) -> PlaneEstimate:
    nan = float("nan")
    return PlaneEstimate((nan, nan, nan), (nan, nan, nan), nan, False, reason)


def _ray_base(K: np.ndarray, T_base_cam: np.ndarray, u: float, v: float) -> np.ndarray:
    """The direction (base frame) of the ray through pixel (u, v) in K's convention, with camera z = 1."""
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return np.asarray(T_base_cam[:3, :3] @ np.array([x, y, 1.0]), dtype=np.float64)


def ellipsoid_box(P: np.ndarray, centre: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    """The image box (u1, v1, u2, v2) in K's convention of an upright ellipsoid of revolution (horizontal
    radius ``radius``, vertical semi-axis ``half_height``) centred at ``centre`` (base frame), seen by the
    camera ``P = K [R | t]`` (3x4, base to pixels): the tangent lines of its outline (the dual conic
    ``P Q* Pᵀ``), exact under perspective. NaN where the camera sees no closed outline."""
    H = np.eye(4)
    H[:3, 3] = centre
    Q = H @ np.diag([radius * radius, radius * radius, half_height * half_height, -1.0]) @ H.T
    C = P @ Q @ P.T
    with np.errstate(invalid="ignore", divide="ignore"):
        du = math.sqrt(C[0, 2] ** 2 - C[0, 0] * C[2, 2]) if C[0, 2] ** 2 >= C[0, 0] * C[2, 2] else math.nan
        dv = math.sqrt(C[1, 2] ** 2 - C[1, 1] * C[2, 2]) if C[1, 2] ** 2 >= C[1, 1] * C[2, 2] else math.nan
        u = (C[0, 2] + np.array([-du, du])) / C[2, 2]
        v = (C[1, 2] + np.array([-dv, dv])) / C[2, 2]
    return np.array([u.min(), v.min(), u.max(), v.max()])


def object_box(P: np.ndarray, centre: np.ndarray, radius: float, half_height: float, shape: str) -> np.ndarray:
    """The image box of the object model: an upright cylinder (the union of its top and bottom discs'
    boxes) for ``shape`` "cylinder", else the ellipsoid of revolution."""
    if shape == "ellipsoid":
        return ellipsoid_box(P, centre, radius, half_height)
    top = ellipsoid_box(P, centre + [0.0, 0.0, half_height], radius, 0.0)
    bottom = ellipsoid_box(P, centre - [0.0, 0.0, half_height], radius, 0.0)
    return np.array([min(top[0], bottom[0]), min(top[1], bottom[1]), max(top[2], bottom[2]), max(top[3], bottom[3])])


def plane_point(K: np.ndarray, T_base_cam: np.ndarray, bbox: Sequence[float], image_height: int,
                support_z: float, min_depth: float, max_depth: float, shape: str = "cylinder") -> PlaneEstimate:
    """One detection's node above the support plane z = ``support_z`` (base frame); see the module docstring."""
    x1, y1, x2, y2 = (float(b) for b in bbox)
    if not (np.isfinite(T_base_cam).all() and math.isfinite(x1 + y1 + x2 + y2)):
        return _invalid("no camera pose at this frame (joint state missing)")
    if image_height and y2 >= image_height - BORDER_PX:
        return _invalid("the box is cut by the image's bottom edge: its contact with the support is not seen")
    o = T_base_cam[:3, 3]
    d = _ray_base(K, T_base_cam, (x1 + x2) / 2 - 0.5, (y1 + y2) / 2 - 0.5)
    if not d[2] < -1e-9 or not o[2] > support_z:
        return _invalid(f"the box does not look down onto the support plane z = {support_z:g} m "
                        "(check [graph] support_z_m and the camera pose)")
    T_cam_base = invert_transform(T_base_cam)
    P = K @ T_cam_base[:3]
    target = np.array([x1, y1, x2, y2]) - 0.5  # pixel edges -> K's convention
    # Start: the box centre's ray on the plane, a sphere as wide as the box.
    s = (support_z - o[2]) / d[2]
    r0 = 0.5 * (x2 - x1) * s / K[0, 0]
    x = np.array([*(o + s * d)[:2], r0, r0])  # centre x, y, radius, half height
    scale = np.array([r0, r0, r0, r0]) + 1e-6

    def residual(x: np.ndarray) -> np.ndarray:
        c = np.array([x[0], x[1], support_z + x[3]])
        return object_box(P, c, x[2], x[3], shape) - target

    for _ in range(PLANE_ITERATIONS):  # Gauss-Newton on the four box edges, numerical Jacobian
        f0 = residual(x)
        if not np.isfinite(f0).all():
            break
        J = np.empty((4, 4))
        for k in range(4):
            dx = np.zeros(4)
            dx[k] = 1e-4 * scale[k]
            J[:, k] = (residual(x + dx) - f0) / dx[k]
        if not np.isfinite(J).all():
            break
        step, *_ = np.linalg.lstsq(J, -f0, rcond=None)
        step *= min(1.0, 0.5 * x[2] / max(float(np.abs(step).max()), 1e-12))  # at most half a radius a step
        x = x + step
        x[2] = max(x[2], 1e-4)
        x[3] = min(max(x[3], 1e-4), MAX_HALF_HEIGHT_PER_RADIUS * x[2])
        if float(np.abs(step).max()) < 1e-5:
            break
    fit = residual(x)
    if not (np.isfinite(x).all() and np.isfinite(fit).all()) or float(np.abs(fit).max()) > FIT_TOL_PX:
        return _invalid(f"the box does not fit an object resting on the support plane z = {support_z:g} m (off by "
                        f"{float(np.nanmax(np.abs(fit))):.1f} px): it rests on another surface, or "
                        "[graph] support_z_m is wrong")
    p = np.array([x[0], x[1], support_z + x[3]])
    p_cam = T_cam_base @ np.append(p, 1.0)
    z = float(p_cam[2])
    if not (min_depth <= z <= max_depth):
        return _invalid(f"the plane point's depth {z:.3f} m is out of range [{min_depth:g}, {max_depth:g}] m")
    return PlaneEstimate((float(p[0]), float(p[1]), float(p[2])),
                         (float(p_cam[0]), float(p_cam[1]), float(p_cam[2])), z, True, "", float(x[2]), 2 * float(x[3]))


def held_in_image(K: np.ndarray, T_base_cam: np.ndarray, boxes: Sequence[Sequence[float]], tcp: np.ndarray,
                  closure: np.ndarray) -> dict[int, int]:
    """Detection index -> end effector holding it: per gripper closed on something (``closure`` (E,)),
    the smallest box containing its TCP's image (``tcp`` (E, 3), base frame)."""
    if not len(boxes) or not np.isfinite(T_base_cam).all():
        return {}
    T_cam_base = invert_transform(T_base_cam)
    held: dict[int, int] = {}
    for e in range(len(tcp)):
        c = float(closure[e]) if e < len(closure) else float("nan")
        if not (np.isfinite(tcp[e]).all() and HOLD_MIN_CLOSURE <= c <= HOLD_MAX_CLOSURE):
            continue
        p = T_cam_base @ np.append(tcp[e], 1.0)
        if p[2] <= 0:
            continue
        u, v = (K @ p[:3])[:2] / p[2]
        u, v = u + 0.5, v + 0.5  # K's pixel centres -> the boxes' pixel-edge coordinates
        best, best_area = None, math.inf
        for i, (x1, y1, x2, y2) in enumerate(boxes):
            mx, my = HOLD_BOX_MARGIN * (x2 - x1), HOLD_BOX_MARGIN * (y2 - y1)
            area = (x2 - x1) * (y2 - y1)
            if x1 - mx <= u <= x2 + mx and y1 - my <= v <= y2 + my and area < best_area and i not in held:
                best, best_area = i, area
        if best is not None:
            held[best] = e
    return held


def plane_depth_estimate(K: np.ndarray, T_base_cam: np.ndarray, bbox: Sequence[float], image_height: int,
                         graph: Any, held: int | None = None, tcp: np.ndarray | None = None) -> DepthEstimate:
    """The graph's hook: ``plane_point`` by ``[graph]`` (a ``GraphConfig``) as a ``DepthEstimate`` in the
    camera frame; a detection held by end effector ``held`` is placed at its TCP (``tcp`` (E, 3), base)."""
    if held is not None and tcp is not None and np.isfinite(T_base_cam).all() and np.isfinite(tcp[held]).all():
        p = invert_transform(T_base_cam) @ np.append(tcp[held], 1.0)
        return DepthEstimate((float(p[0]), float(p[1]), float(p[2])), float(p[2]), True, "", 0)
    est = plane_point(K, T_base_cam, bbox, image_height, float(graph.support_z_m), graph.min_depth_m,
                      graph.max_depth_m, graph.plane_shape)
    return DepthEstimate(est.point_cam, est.depth_m, est.valid, est.reason, 0)
