"""Depth back-projection: ``P_cam = D · K⁻¹ (u, v, 1)ᵀ``, and the three depth modes.

Pixel conventions. ``K`` follows ROS/OpenCV: integer (u, v) are pixel *centres*, so pixel (i, j)
sits at u = i, v = j. Boxes are ``[x1, y1, x2, y2]`` in pixel-*edge* coordinates, as detectors report
them (the image spans [0, W] x [0, H]); a box's centre in K's coordinates is ((x1+x2)/2 − ½, (y1+y2)/2 − ½).
Depth is float32 metres along the optical axis (z), 0/NaN where the sensor saw nothing.

Depth modes (``[graph] depth``):
- ``center``: the paper's F_center: the depth of the pixel under the box centre, back-projected through
  the box centre. It sees the object's near surface, so the point lies ~ half an object in front of
  the centre.
- ``median``: the median of the valid depth over the mask (or, without a mask, the central half of
  the box), back-projected through the box centre.
- ``centroid`` (default): the mean of the back-projected mask points after outlier rejection, then
  corrected for the visible-surface bias: the mean of the visible surface of a convex, roughly
  ellipsoidal object lies on the ray through its centre, at 2/3 of the way from the centre to the
  near surface on that ray (exact for any ellipsoid under orthographic viewing, with pixels sampling
  the projected area uniformly). With ``z_c`` the mean's depth and ``z_s`` the surface depth under the
  mean's pixel, the centre is at depth ``z_s + 3 (z_c − z_s)`` on that ray. The correction needs no
  object model or size (a flat plate gets ~0, a ball 2/3 of its radius) and is capped by the points'
  lateral extent. Without a mask, the mask is the depth foreground inside the box. A view partly
  hidden by something nearer (``occluded`` > ``AMODAL_MIN_OCCLUDED``: a hand holding the object)
  has its visible mean pulled towards the visible part; its centre is then completed from the outline
  the object shows where it meets something farther (an ellipse fit to that silhouette) and a fit of
  the ellipsoid's visible-surface profile to the visible depth (``_amodal_centre``), still with no
  object size; when the outline does not determine an ellipse, the corrected mean stands.

Invalid depth (zero, NaN, out of [min, max]) never yields a point at the origin: the estimate is
returned with ``valid=False``, NaN coordinates and a reason.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from annotator.errors import GeometryError

DEPTH_MODES = ("center", "median", "centroid")
# Outlier rejection of the centroid mode: keep |z − median| <= max(K_MAD · 1.4826 · MAD, MIN_BAND_M).
K_MAD = 3.0
MIN_BAND_M = 0.01


def intrinsics_matrix(info: dict[str, Any], where: str = "camera_info") -> np.ndarray:
    """K (3x3 float64) from an ingest/camera_info.json entry (``K`` row-major 9 values)."""
    k = info.get("K") or info.get("k")
    if k is None or len(k) != 9:
        raise GeometryError(f"{where}: no 3x3 K; the camera needs a CameraInfo topic or [cameras.*] intrinsics")
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.isfinite(K).all()):
        raise GeometryError(f"{where}: K = {list(k)} has no positive focal length; check the CameraInfo topic")
    return K


def backproject(u: np.ndarray, v: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the camera frame: ``D · K⁻¹ (u, v, 1)ᵀ`` for pixel coordinates in K's convention."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy
    x = (u - cx - s * y) / fx
    return np.stack([x * d, y * d, d], axis=-1)


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) in K's convention of camera-frame points (N, 3) (z > 0 expected)."""
    p = np.asarray(points, dtype=np.float64)
    uvw = p @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uvw[..., :2] / uvw[..., 2:3]


def valid_depth(d: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d >= min_depth) & (d <= max_depth)


def mask_nonzero(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.nonzero`` of a 2-D mask (same arrays, same order), scanning only the mask's bounding box:
    a detection's mask covers a small part of a full-image array."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        empty_r, empty_c = np.nonzero(mask)
        return empty_r, empty_c
    r0, r1 = rows[0], rows[-1] + 1
    band = mask[r0:r1]
    cols = np.flatnonzero(band.any(axis=0))
    c0 = cols[0]
    rr, cc = np.nonzero(band[:, c0:cols[-1] + 1])
    return rr + r0, cc + c0


@dataclass(frozen=True)
class DepthEstimate:
    """A detection's 3D point in the camera frame and how it was obtained."""

    point_cam: tuple[float, float, float]
    depth_m: float  # the depth (z) the point was placed at; NaN if none
    valid: bool
    reason: str  # "" when valid
    n_points: int  # depth pixels used
    # ``centroid`` mode: the visible object points kept (camera frame, (N, 3)), for grasp reasoning.
    points: np.ndarray | None = field(default=None, compare=False, repr=False)
    # ``centroid`` mode: fraction of the mask's outline where something nearer hides the object.
    occluded: float = 0.0
    # ``centroid`` mode (compiled kernel): the points' bounding box (2, 3): per-axis minimum, maximum.
    bounds: np.ndarray | None = field(default=None, compare=False, repr=False)


def _invalid(reason: str, n: int = 0) -> DepthEstimate:
    nan = float("nan")
    return DepthEstimate((nan, nan, nan), nan, False, reason, n)


def _box_pixels(bbox: Sequence[float], width: int, height: int, shrink: float = 1.0) -> tuple[int, int, int, int]:
    """Integer pixel ranges [c0, c1) x [r0, r1) whose centres lie in the (shrunken) box, clipped."""
    x1, y1, x2, y2 = (float(b) for b in bbox)
    cxe, cye = (x1 + x2) / 2, (y1 + y2) / 2
    hw, hh = (x2 - x1) / 2 * shrink, (y2 - y1) / 2 * shrink
    c0 = max(0, math.ceil(cxe - hw - 0.5))
    c1 = min(width, math.floor(cxe + hw - 0.5) + 1)
    r0 = max(0, math.ceil(cye - hh - 0.5))
    r1 = min(height, math.floor(cye + hh - 0.5) + 1)
    if c1 <= c0 or r1 <= r0:  # a box smaller than a pixel: its centre pixel
        c0, r0 = min(max(int(math.floor(cxe)), 0), width - 1), min(max(int(math.floor(cye)), 0), height - 1)
        c1, r1 = c0 + 1, r0 + 1
    return c0, c1, r0, r1


def box_center(bbox: Sequence[float]) -> tuple[float, float]:
    """The box centre in K's coordinates (pixel centres at integers)."""
    x1, y1, x2, y2 = (float(b) for b in bbox)
    return (x1 + x2) / 2 - 0.5, (y1 + y2) / 2 - 0.5


def _reason_for(d: np.ndarray, min_depth: float, max_depth: float, what: str) -> str:
    finite = d[np.isfinite(d) & (d > 0)]
    if finite.size == 0:
        return f"no depth {what} (zero or NaN)"
    return f"depth {what} out of range [{min_depth:g}, {max_depth:g}] m (median {float(np.median(finite)):.3f} m)"


def foreground_mask(depth: np.ndarray, K: np.ndarray, bbox: Sequence[float], min_depth: float,
                    max_depth: float) -> np.ndarray:
    """Without a detector mask: the box pixels at the depth of the box's central half (the object)."""
    h, w = depth.shape
    mask = np.zeros((h, w), dtype=bool)
    c0, c1, r0, r1 = _box_pixels(bbox, w, h, 0.5)
    core = depth[r0:r1, c0:c1]
    ok = valid_depth(core, min_depth, max_depth)
    if not ok.any():
        return mask
    z_ref = float(np.median(core[ok]))
    x1, y1, x2, y2 = (float(b) for b in bbox)
    size_m = max(x2 - x1, y2 - y1) * z_ref / K[0, 0]
    c0, c1, r0, r1 = _box_pixels(bbox, w, h)
    box = depth[r0:r1, c0:c1]
    with np.errstate(invalid="ignore"):
        keep = valid_depth(box, min_depth, max_depth) & (np.abs(box - z_ref) <= max(0.5 * size_m, MIN_BAND_M))
    mask[r0:r1, c0:c1] = keep
    return mask


def foreground_pixels(depth: np.ndarray, K: np.ndarray, bbox: Sequence[float], min_depth: float,
                      max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """``mask_nonzero(foreground_mask(...))`` (the same arrays) without a full-image mask."""
    h, w = depth.shape
    c0, c1, r0, r1 = _box_pixels(bbox, w, h, 0.5)
    core = depth[r0:r1, c0:c1]
    ok = valid_depth(core, min_depth, max_depth)
    if not ok.any():
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    z_ref = float(np.median(core[ok]))
    x1, y1, x2, y2 = (float(b) for b in bbox)
    size_m = max(x2 - x1, y2 - y1) * z_ref / K[0, 0]
    c0, c1, r0, r1 = _box_pixels(bbox, w, h)
    box = depth[r0:r1, c0:c1]
    with np.errstate(invalid="ignore"):
        keep = valid_depth(box, min_depth, max_depth) & (np.abs(box - z_ref) <= max(0.5 * size_m, MIN_BAND_M))
    rr, cc = np.nonzero(keep)
    return rr + r0, cc + c0


def estimate_point(
    depth: np.ndarray | None,
    K: np.ndarray,
    bbox: Sequence[float],
    mask: np.ndarray | None,
    mode: str,
    min_depth: float,
    max_depth: float,
) -> DepthEstimate:
    """One detection's 3D point (camera frame) by ``mode``; never a point at the origin."""
    if depth is None:
        return _invalid("no depth image at this frame")
    h, w = depth.shape
    uc, vc = box_center(bbox)
    if mode == "center":
        i = min(max(int(math.floor(uc + 0.5)), 0), w - 1)
        j = min(max(int(math.floor(vc + 0.5)), 0), h - 1)
        d = float(depth[j, i])
        if not valid_depth(np.array([d]), min_depth, max_depth)[0]:
            return _invalid(_reason_for(np.array([d]), min_depth, max_depth, "at the box centre"), 0)
        p = backproject(np.array([uc]), np.array([vc]), np.array([d]), K)[0]
        return DepthEstimate((float(p[0]), float(p[1]), float(p[2])), float(d), True, "", 1)
    if mode == "median":
        if mask is not None:
            vals = depth[mask]
            what = "in the mask"
        else:
            c0, c1, r0, r1 = _box_pixels(bbox, w, h, 0.5)
            vals = depth[r0:r1, c0:c1].ravel()
            what = "in the box's central half"
        ok = valid_depth(vals, min_depth, max_depth)
        if not ok.any():
            return _invalid(_reason_for(vals, min_depth, max_depth, what), 0)
        d = float(np.median(vals[ok]))
        p = backproject(np.array([uc]), np.array([vc]), np.array([d]), K)[0]
        return DepthEstimate((float(p[0]), float(p[1]), float(p[2])), d, True, "", int(ok.sum()))
    if mode == "centroid":
        return _centroid(depth, K, bbox, mask, min_depth, max_depth)
    raise GeometryError(f"[graph] depth: unknown mode '{mode}'; use one of {', '.join(DEPTH_MODES)}")


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D float array without NaN (the same value), with one partition call."""
    n = x.size
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, [k - 1, k])
    return float((part[k - 1] + part[k]) / 2.0)


def _centroid(depth: np.ndarray, K: np.ndarray, bbox: Sequence[float], mask: np.ndarray | None,
              min_depth: float, max_depth: float) -> DepthEstimate:
    if mask is None:
        mask = foreground_mask(depth, K, bbox, min_depth, max_depth)
        what = "in the box"
    else:
        what = "in the mask"
    nz = mask_nonzero(mask)
    return centroid_estimate(depth, K, nz, _window(depth, mask, nz), what, min_depth, max_depth)


def centroid_estimate(depth: np.ndarray, K: np.ndarray, nz: tuple[np.ndarray, np.ndarray], win: _Window | None,
                      what: str, min_depth: float, max_depth: float) -> DepthEstimate:
    """The ``centroid`` mode from a mask's pixels ``nz`` (rows, cols in row-major order) and its window
    (``_window``). The reference of the compiled ``perception.kernels.centroid_pixels``."""
    rows, cols = nz
    d = depth[rows, cols].astype(np.float64)
    ok = valid_depth(d, min_depth, max_depth)
    if not ok.any() or win is None:
        return _invalid(_reason_for(d, min_depth, max_depth, what) if d.size else f"empty mask {what}", 0)
    rows, cols, d = rows[ok], cols[ok], d[ok]
    med = _median(d)
    mad = _median(np.abs(d - med))
    keep = np.abs(d - med) <= max(K_MAD * 1.4826 * mad, MIN_BAND_M)
    rows, cols, d = rows[keep], cols[keep], d[keep]
    pts = backproject(cols.astype(np.float64), rows.astype(np.float64), d, K)
    # A pixel sees an area ∝ z² across its ray: weighting by z² makes the mean an area mean (what the
    # ellipsoid argument assumes) instead of favouring the near side of large, tilted surfaces.
    weights = d * d
    c_vis = (weights @ pts) / weights.sum()  # a matrix product: axis-0 sums of (N, 3) are slow in numpy
    u, v = project(c_vis[None], K)[0]
    z_s = _surface_depth(depth, win, u, v, min_depth, max_depth, rows, cols, d)
    z_c = float(c_vis[2])
    correction = max(0.0, 3.0 * (z_c - z_s))  # from the mean's depth to the centre: 2 (z_c − z_s)
    ray = c_vis / z_c
    # A guard against depth noise: the object cannot be deeper than it is wide. The half extent across
    # the ray: the largest distance of a point from the points' mean, without its part along the ray.
    half_extent = 0.0
    if len(pts) > 1:
        q = pts - (np.ones(len(pts)) @ pts) / len(pts)
        along = q @ (ray / math.sqrt(float(ray @ ray)))
        half_extent = math.sqrt(max(float(np.max(np.einsum("ij,ij->i", q, q) - along * along)), 0.0))
    correction = min(correction, 3.0 * half_extent) if len(pts) > 1 else 0.0
    z = z_s + correction if correction > 0.0 else z_c
    p = ray * z
    edges = _edges(win)
    occ = occluded_fraction(depth, win.mask, min_depth, max_depth, nz, win, edges)
    if occ > AMODAL_MIN_OCCLUDED and len(pts) > 1:  # partly hidden: the visible mean is pulled off-centre
        sil = silhouette_points(depth, win.mask, min_depth, max_depth, nz, win, edges)
        centre = _amodal_centre(K, sil, rows, cols, pts)
        if centre is not None:
            p, z = centre, float(centre[2])
    return DepthEstimate((float(p[0]), float(p[1]), float(p[2])), float(z), True, "", int(len(d)), pts, occ)


# Something at least this much nearer than the object's edge pixel hides the object there.
OCCLUSION_STEP_M = 0.01


@dataclass(frozen=True)
class _Window:
    """A mask's bounding box plus a one-pixel ring: the mask and the depth there (NaN beyond the image)."""

    r0: int
    c0: int
    mask: np.ndarray  # (h, w) the mask in the box
    depth: np.ndarray  # (h, w) the depth in the box, the image's dtype
    pad_mask: np.ndarray  # (h + 2, w + 2), False on the ring
    pad_depth: np.ndarray  # (h + 2, w + 2) float64, NaN beyond the image


def _window(depth: np.ndarray, mask: np.ndarray, nz: tuple[np.ndarray, np.ndarray]) -> _Window | None:
    """The window of ``mask`` whose pixels are ``nz``."""
    rows, cols = nz
    if rows.size == 0:
        return None
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols.min()), int(cols.max()) + 1  # rows are sorted
    H, W = depth.shape
    box = mask[r0:r1, c0:c1]
    pad_m = np.zeros((r1 - r0 + 2, c1 - c0 + 2), dtype=bool)
    pad_m[1:-1, 1:-1] = box
    pad_d = np.full(pad_m.shape, np.nan)
    rr0, rr1, cc0, cc1 = max(r0 - 1, 0), min(r1 + 1, H), max(c0 - 1, 0), min(c1 + 1, W)
    pad_d[rr0 - r0 + 1: rr1 - r0 + 1, cc0 - c0 + 1: cc1 - c0 + 1] = depth[rr0:rr1, cc0:cc1]
    return _Window(r0, c0, box, depth[r0:r1, c0:c1], pad_m, pad_d)


_DIRECTIONS = ((-1, 0), (1, 0), (0, -1), (0, 1))
_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=np.uint8)


def _edges(win: _Window) -> tuple[np.ndarray, np.ndarray]:
    """Padded-window coordinates (rows, cols; row-major) of the mask's edge pixels: those with a
    4-neighbour outside the mask (an erosion by the 4-cross; the ring is outside)."""
    import cv2

    m = win.pad_mask.view(np.uint8)
    inner = cv2.erode(m, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    r, c = np.nonzero(m > inner)
    return r, c


def occluded_fraction(depth: np.ndarray, mask: np.ndarray, min_depth: float, max_depth: float,
                      nz: tuple[np.ndarray, np.ndarray] | None = None, win: _Window | None = None,
                      edges: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """Fraction of the mask's edge pixels that have a 4-neighbour outside the mask which is nearer (by
    ``OCCLUSION_STEP_M``) with valid depth: the object continues behind something there.
    ``nz``: ``mask_nonzero(mask)``, ``win``: its ``_window``, ``edges``: ``_edges(win)``, when the
    caller has them. Only the edge pixels are tested."""
    win = win or _window(depth, mask, mask_nonzero(mask) if nz is None else nz)
    if win is None:
        return 0.0
    r, c = _edges(win) if edges is None else edges
    if r.size == 0:
        return 0.0
    # The pixel's own depth in the image's dtype, as ``depth - step`` is computed there.
    limit = win.depth[r - 1, c - 1] - OCCLUSION_STEP_M
    occ = np.zeros(r.size, dtype=bool)
    with np.errstate(invalid="ignore"):
        for dy, dx in _DIRECTIONS:
            nd = win.pad_depth[r + dy, c + dx]
            occ |= ~win.pad_mask[r + dy, c + dx] & (nd < limit) & valid_depth(nd, min_depth, max_depth)
    return float(np.count_nonzero(occ)) / r.size


def _surface_depth(depth: np.ndarray, win: _Window, u: float, v: float, min_depth: float,
                   max_depth: float, rows: np.ndarray, cols: np.ndarray, d: np.ndarray) -> float:
    """Depth of the object's surface at (u, v): bilinear over the 4 neighbours when all are on the
    object (the mask, read through its window), else the nearest kept pixel."""
    h, w = depth.shape
    i0, j0 = int(math.floor(u)), int(math.floor(v))
    if 0 <= i0 < w - 1 and 0 <= j0 < h - 1:
        quad = depth[j0:j0 + 2, i0:i0 + 2].astype(np.float64)
        jj, ii = j0 - win.r0 + 1, i0 - win.c0 + 1  # the quad in the padded window (False beyond it)
        inside = 0 <= jj <= win.pad_mask.shape[0] - 2 and 0 <= ii <= win.pad_mask.shape[1] - 2
        if inside and win.pad_mask[jj:jj + 2, ii:ii + 2].all() and valid_depth(quad, min_depth, max_depth).all():
            a, b = u - i0, v - j0
            return float((1 - b) * ((1 - a) * quad[0, 0] + a * quad[0, 1]) + b * ((1 - a) * quad[1, 0] + a * quad[1, 1]))
    k = int(np.argmin((cols - u) ** 2 + (rows - v) ** 2))
    return float(d[k])


# ``centroid`` mode, partly hidden objects (``occluded`` above this): the centre of the object's whole
# silhouette, completed from the outline it shows where it meets something farther (its own edge).
AMODAL_MIN_OCCLUDED = 0.05
# At least this many silhouette points for the ellipse fit, and at most this fraction of the mask's
# pixels outside the fitted ellipse (by more than AMODAL_OUTSIDE in normalised radius) for it to stand.
AMODAL_MIN_POINTS = 12
AMODAL_MAX_OUTSIDE = 0.05
AMODAL_OUTSIDE = 1.3


def silhouette_points(depth: np.ndarray, mask: np.ndarray, min_depth: float, max_depth: float,
                      nz: tuple[np.ndarray, np.ndarray] | None = None, win: _Window | None = None,
                      edges: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Sub-pixel points (N, 2) in K's convention on the mask's outline where the object meets something
    not nearer (by ``OCCLUSION_STEP_M``) with valid depth: the object's own silhouette, not an occluder's
    edge, the image border or a hole in the depth. Per direction (up, down, left, right), row-major.
    ``nz`` / ``win`` / ``edges`` as for ``occluded_fraction``."""
    win = win or _window(depth, mask, mask_nonzero(mask) if nz is None else nz)
    if win is None:
        return np.zeros((0, 2))
    r, c = _edges(win) if edges is None else edges
    limit = win.pad_depth[r, c] - OCCLUSION_STEP_M
    u0, v0 = c + (win.c0 - 1), r + (win.r0 - 1)
    out = []
    with np.errstate(invalid="ignore"):
        for dy, dx in _DIRECTIONS:
            nd = win.pad_depth[r + dy, c + dx]
            sel = ~win.pad_mask[r + dy, c + dx] & valid_depth(nd, min_depth, max_depth) & ~(nd < limit)
            out.append(np.stack([u0[sel] + 0.5 * dx, v0[sel] + 0.5 * dy], axis=1))
    return np.concatenate(out).astype(np.float64)


def _amodal_centre(K: np.ndarray, sil: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                   pts: np.ndarray) -> np.ndarray | None:
    """The centre (camera frame) of a convex, roughly ellipsoidal object partly hidden by something nearer,
    or None when its visible outline does not determine one.

    The silhouette of an ellipsoid is an ellipse: fit one (``cv2.fitEllipseDirect``) to the points where
    the object's own outline shows (``silhouette_points``); its centre is the object's in the image. Along
    the ray through it, an ellipsoid's visible surface at normalised silhouette radius ρ lies at
    ``t0 + a·Δu + b·Δv − c·√(1 − ρ²)`` (the chords' midpoints lie on a plane; exact under orthographic
    viewing): a linear least-squares fit to the visible points gives the centre's distance t0, with no
    object size, from whatever part of the object is visible.
    """
    import cv2

    if len(sil) < AMODAL_MIN_POINTS:
        return None
    (u0, v0), (ew, eh), ang = cv2.fitEllipseDirect(sil.astype(np.float32))
    if not (np.isfinite([u0, v0, ew, eh, ang]).all() and ew > 0 and eh > 0):
        return None
    t = math.radians(ang)
    du, dv = cols - u0, rows - v0
    x = (du * math.cos(t) + dv * math.sin(t)) / (ew / 2)
    y = (-du * math.sin(t) + dv * math.cos(t)) / (eh / 2)
    rho2 = x * x + y * y
    if float(np.mean(rho2 > AMODAL_OUTSIDE ** 2)) > AMODAL_MAX_OUTSIDE:
        return None  # the visible pixels do not fit inside the ellipse: not one convex object's outline
    ray = backproject(np.array([u0]), np.array([v0]), np.array([1.0]), K)[0]
    ray /= np.linalg.norm(ray)
    A = np.stack([np.ones_like(du), du, dv, -np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))], axis=1)
    along = pts @ ray
    # Least squares by the normal equations (4 unknowns; lstsq's SVD costs more than the rest together).
    try:
        t0, _, _, c = np.linalg.solve(A.T @ A, A.T @ along)
    except np.linalg.LinAlgError:
        (t0, _, _, c), *_ = np.linalg.lstsq(A, along, rcond=None)
    # The centre lies behind the visible surface, and no deeper than the silhouette is wide.
    half_width = 0.5 * max(ew, eh) * _median(np.ascontiguousarray(pts[:, 2])) / K[0, 0]
    if not (np.isfinite(t0) and 0.0 <= c <= 3.0 * half_width
            and float(along.min()) <= t0 <= float(along.max()) + 3.0 * half_width):
        return None
    return np.asarray(ray * t0, dtype=np.float64)
