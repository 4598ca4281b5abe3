"""Compiled (Numba) kernels of the graph stage's per-detection work: the ``centroid`` depth mode, and
``estimate_pixels``, the depth modes from a detection's pixel list (the graph's path; no full-image mask).

``centroid_pixels`` equals ``backprojection.centroid_estimate`` (the readable reference, which the tests
compare it with) up to the order of floating-point sums: one pass over a detection's mask pixels does
the validity filter, the median/MAD outlier band, the z²-weighted mean of the back-projected points,
the surface depth under it, the lateral extent, and the occlusion and silhouette tests on the mask's
edge pixels. The amodal completion of a partly hidden view (an ellipse fit, ``cv2``) stays in
``backprojection``. Compiled once per machine (``cache=True``: a few seconds the first time, then
loaded from Numba's cache); single-threaded and without fast-math, so results are identical run to run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

from annotator.errors import GeometryError
from annotator.perception.backprojection import (
    AMODAL_MAX_OUTSIDE,
    AMODAL_MIN_OCCLUDED,
    AMODAL_MIN_POINTS,
    AMODAL_OUTSIDE,
    DEPTH_MODES,
    K_MAD,
    MIN_BAND_M,
    OCCLUSION_STEP_M,
    DepthEstimate,
    _invalid,
    _reason_for,
    backproject,
    box_center,
    estimate_point,
    foreground_pixels,
    valid_depth,
)

# The 4-neighbours in the order of backprojection._DIRECTIONS (up, down, left, right).
_DY = np.array([-1, 1, 0, 0], dtype=np.int64)
_DX = np.array([0, 0, -1, 1], dtype=np.int64)


@njit(cache=True)
def _valid(z: float, lo: float, hi: float) -> bool:
    return math.isfinite(z) and z >= lo and z <= hi


@njit(cache=True)
def _centroid_kernel(depth: Any, rows: Any, cols: Any, K: Any, lo: float, hi: float, step32: Any,
                     k_mad: float, min_band: float, occ_step: float, dy: Any, dx: Any) -> Any:
    H, W = depth.shape
    n = rows.size
    # The valid pixels, in order.
    vr = np.empty(n, dtype=np.int64)
    vc = np.empty(n, dtype=np.int64)
    vd = np.empty(n, dtype=np.float64)
    nv = 0
    for i in range(n):
        z = np.float64(depth[rows[i], cols[i]])
        if _valid(z, lo, hi):
            vr[nv], vc[nv], vd[nv] = rows[i], cols[i], z
            nv += 1
    empty_pts = np.zeros((0, 3))
    empty_i = np.zeros(0, dtype=np.int64)
    if nv == 0:
        return 0, np.zeros(3), 0.0, 0, 0.0, np.zeros((0, 2)), empty_pts, empty_i, empty_i, np.zeros((2, 3))
    vd = vd[:nv]
    med = np.median(vd)
    mad = np.median(np.abs(vd - med))
    band = max(k_mad * 1.4826 * mad, min_band)
    kr = np.empty(nv, dtype=np.int64)
    kc = np.empty(nv, dtype=np.int64)
    pts = np.empty((nv, 3))
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    m = 0
    sw = 0.0
    sx = sy = sz = 0.0
    for i in range(nv):
        z = vd[i]
        if abs(z - med) <= band:
            y = (np.float64(vr[i]) - cy) / fy
            x = (np.float64(vc[i]) - cx - s * y) / fx
            px, py = x * z, y * z
            kr[m], kc[m] = vr[i], vc[i]
            pts[m, 0], pts[m, 1], pts[m, 2] = px, py, z
            w = z * z
            sw += w
            sx += w * px
            sy += w * py
            sz += w * z
            m += 1
    kr, kc, pts = kr[:m], kc[:m], pts[:m]
    bounds = np.empty((2, 3))
    for j in range(3):
        bounds[0, j] = pts[:, j].min()
        bounds[1, j] = pts[:, j].max()
    c0x, c0y, c0z = sx / sw, sy / sw, sz / sw
    uu = K[0, 0] * c0x + K[0, 1] * c0y + K[0, 2] * c0z
    vv = K[1, 0] * c0x + K[1, 1] * c0y + K[1, 2] * c0z
    ww = K[2, 0] * c0x + K[2, 1] * c0y + K[2, 2] * c0z
    u, v = uu / ww, vv / ww
    # The mask in its bounding box plus a one-pixel ring (all mask pixels, valid depth or not).
    r0, r1 = rows[0], rows[n - 1] + 1
    c0, c1 = cols[0], cols[0]
    for i in range(n):
        c0 = min(c0, cols[i])
        c1 = max(c1, cols[i])
    c1 += 1
    ph, pw = r1 - r0 + 2, c1 - c0 + 2
    pad = np.zeros((ph, pw), dtype=np.bool_)
    for i in range(n):
        pad[rows[i] - r0 + 1, cols[i] - c0 + 1] = True
    # The surface depth under the mean: bilinear when the 4 pixels are on the mask with valid depth.
    z_s = np.nan
    i0, j0 = int(math.floor(u)), int(math.floor(v))
    if 0 <= i0 < W - 1 and 0 <= j0 < H - 1:
        jj, ii = j0 - r0 + 1, i0 - c0 + 1
        if 0 <= jj <= ph - 2 and 0 <= ii <= pw - 2:
            q00, q01 = np.float64(depth[j0, i0]), np.float64(depth[j0, i0 + 1])
            q10, q11 = np.float64(depth[j0 + 1, i0]), np.float64(depth[j0 + 1, i0 + 1])
            if (pad[jj, ii] and pad[jj, ii + 1] and pad[jj + 1, ii] and pad[jj + 1, ii + 1]
                    and _valid(q00, lo, hi) and _valid(q01, lo, hi) and _valid(q10, lo, hi) and _valid(q11, lo, hi)):
                a, b = u - i0, v - j0
                z_s = (1 - b) * ((1 - a) * q00 + a * q01) + b * ((1 - a) * q10 + a * q11)
    if math.isnan(z_s):
        best, k = np.inf, 0
        for i in range(m):
            dd = (kc[i] - u) ** 2 + (kr[i] - v) ** 2
            if dd < best:
                best, k = dd, i
        z_s = pts[k, 2]
    correction = max(0.0, 3.0 * (c0z - z_s))
    rx, ry, rz = c0x / c0z, c0y / c0z, c0z / c0z
    half_extent = 0.0
    if m > 1:
        mx = my = mz = 0.0
        for i in range(m):
            mx += pts[i, 0]
            my += pts[i, 1]
            mz += pts[i, 2]
        mx, my, mz = mx / m, my / m, mz / m
        norm = math.sqrt(rx * rx + ry * ry + rz * rz)
        ux, uy, uz = rx / norm, ry / norm, rz / norm
        best = -np.inf
        for i in range(m):
            qx, qy, qz = pts[i, 0] - mx, pts[i, 1] - my, pts[i, 2] - mz
            al = qx * ux + qy * uy + qz * uz
            best = max(best, qx * qx + qy * qy + qz * qz - al * al)
        half_extent = math.sqrt(max(best, 0.0))
        correction = min(correction, 3.0 * half_extent)
    else:
        correction = 0.0
    z_out = z_s + correction if correction > 0.0 else c0z
    p = np.array([rx * z_out, ry * z_out, rz * z_out])
    # Edge pixels (a 4-neighbour off the mask): occluded where that neighbour is nearer with valid depth;
    # silhouette points, per direction, where it is not nearer.
    edges = np.empty(n, dtype=np.int64)
    n_edge = 0
    for i in range(n):
        pr, pc = rows[i] - r0 + 1, cols[i] - c0 + 1
        if not (pad[pr - 1, pc] and pad[pr + 1, pc] and pad[pr, pc - 1] and pad[pr, pc + 1]):
            edges[n_edge] = i
            n_edge += 1
    n_occ = 0
    sil = np.empty((4, n_edge, 2))
    n_sil = np.zeros(4, dtype=np.int64)
    for e in range(n_edge):
        i = edges[e]
        pr, pc = rows[i] - r0 + 1, cols[i] - c0 + 1
        occ = False
        own = depth[rows[i], cols[i]]
        limit32 = np.float64(own - step32)
        limit64 = np.float64(own) - occ_step
        for k in range(4):
            if pad[pr + dy[k], pc + dx[k]]:
                continue
            ir, ic = rows[i] + dy[k], cols[i] + dx[k]
            nd = np.nan
            if 0 <= ir < H and 0 <= ic < W:
                nd = np.float64(depth[ir, ic])
            if not _valid(nd, lo, hi):
                continue
            if nd < limit32:
                occ = True
            if not nd < limit64:
                j = n_sil[k]
                sil[k, j, 0] = cols[i] + 0.5 * dx[k]
                sil[k, j, 1] = rows[i] + 0.5 * dy[k]
                n_sil[k] = j + 1
        if occ:
            n_occ += 1
    total = n_sil.sum()
    out = np.empty((total, 2))
    j = 0
    for k in range(4):
        out[j:j + n_sil[k]] = sil[k, :n_sil[k]]
        j += n_sil[k]
    frac = n_occ / n_edge if n_edge else 0.0
    return 1, p, z_out, m, frac, out, pts, kr, kc, bounds


@njit(cache=True)
def _amodal_system(rows: Any, cols: Any, pts: Any, u0: float, v0: float, ew: float, eh: float, ang: float,
                   ray: Any, outside2: float) -> Any:
    """``backprojection._amodal_centre`` after the ellipse fit: the fraction of pixels outside the ellipse
    (beyond ``sqrt(outside2)``), the normal equations of the profile fit, the range of the points along the
    ray and their median depth."""
    n = rows.size
    t = math.radians(ang)
    ct, st = math.cos(t), math.sin(t)
    AtA = np.zeros((4, 4))
    Atb = np.zeros(4)
    lo, hi = np.inf, -np.inf
    n_out = 0
    a = np.empty(4)
    for i in range(n):
        du, dv = cols[i] - u0, rows[i] - v0
        x = (du * ct + dv * st) / (ew / 2)
        y = (-du * st + dv * ct) / (eh / 2)
        rho2 = x * x + y * y
        if rho2 > outside2:
            n_out += 1
        a[0], a[1], a[2], a[3] = 1.0, du, dv, -math.sqrt(min(max(1.0 - rho2, 0.0), 1.0))
        b = pts[i, 0] * ray[0] + pts[i, 1] * ray[1] + pts[i, 2] * ray[2]
        lo, hi = min(lo, b), max(hi, b)
        for j in range(4):
            Atb[j] += a[j] * b
            for k in range(4):
                AtA[j, k] += a[j] * a[k]
    return n_out / n, AtA, Atb, lo, hi, np.median(pts[:, 2])


def amodal_centre(K: np.ndarray, sil: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                  pts: np.ndarray) -> np.ndarray | None:
    """``backprojection._amodal_centre`` (the same tests and fit), its per-pixel work compiled."""
    import cv2

    if len(sil) < AMODAL_MIN_POINTS:
        return None
    (u0, v0), (ew, eh), ang = cv2.fitEllipseDirect(sil.astype(np.float32))
    if not (all(math.isfinite(v) for v in (u0, v0, ew, eh, ang)) and ew > 0 and eh > 0):
        return None
    ray = backproject(np.array([u0]), np.array([v0]), np.array([1.0]), K)[0]
    ray /= math.sqrt(float(ray @ ray))
    outside, AtA, Atb, lo, hi, z_med = _amodal_system(rows, cols, pts, float(u0), float(v0), float(ew), float(eh),
                                                      float(ang), ray, AMODAL_OUTSIDE ** 2)
    if outside > AMODAL_MAX_OUTSIDE:
        return None
    try:
        t0, _, _, c = np.linalg.solve(AtA, Atb)
    except np.linalg.LinAlgError:
        return None
    half_width = 0.5 * max(ew, eh) * float(z_med) / K[0, 0]
    if not (math.isfinite(t0) and 0.0 <= c <= 3.0 * half_width and lo <= t0 <= hi + 3.0 * half_width):
        return None
    return np.asarray(ray * t0, dtype=np.float64)


def centroid_pixels(depth: np.ndarray, K: np.ndarray, nz: tuple[np.ndarray, np.ndarray], what: str,
                    min_depth: float, max_depth: float) -> DepthEstimate:
    """``backprojection.centroid_estimate`` of a mask's pixels ``nz`` (rows, cols; row-major), compiled."""
    rows, cols = (np.ascontiguousarray(a, dtype=np.int64) for a in nz)
    if rows.size == 0:
        return _invalid(f"empty mask {what}", 0)
    if depth.dtype not in (np.float32, np.float64):
        depth = depth.astype(np.float32)
    status, p, z, n, occ, sil, pts, kr, kc, bounds = _centroid_kernel(
        np.ascontiguousarray(depth), rows, cols, np.ascontiguousarray(K, dtype=np.float64), float(min_depth),
        float(max_depth), depth.dtype.type(OCCLUSION_STEP_M), K_MAD, MIN_BAND_M, OCCLUSION_STEP_M, _DY, _DX)
    if status == 0:
        return _invalid(_reason_for(depth[rows, cols].astype(np.float64), min_depth, max_depth, what), 0)
    if occ > AMODAL_MIN_OCCLUDED and n > 1:  # partly hidden: the visible mean is pulled off-centre
        centre = amodal_centre(K, sil, kr, kc, pts)
        if centre is not None:
            p, z = centre, float(centre[2])
    return DepthEstimate((float(p[0]), float(p[1]), float(p[2])), float(z), True, "", int(n), pts, float(occ),
                         bounds)


def estimate_pixels(depth: np.ndarray | None, K: np.ndarray, bbox: Sequence[float], pixels: np.ndarray | None,
                    mode: str, min_depth: float, max_depth: float) -> DepthEstimate:
    """``backprojection.estimate_point`` with the mask given as flat pixel indices in ascending order (``Detection.pixels``)
    or None (box only): the same estimate (``centroid``: by the compiled kernel, equal up to the order of
    floating-point sums), without any full-image array but the depth image."""
    if depth is None or mode == "center":
        return estimate_point(depth, K, bbox, None, mode, min_depth, max_depth)
    w = depth.shape[1]
    if pixels is not None:
        rows = pixels // w
        nz = rows, pixels - rows * w
        what = "in the mask"
    elif mode == "centroid":
        nz = foreground_pixels(depth, K, bbox, min_depth, max_depth)
        what = "in the box"
    else:
        return estimate_point(depth, K, bbox, None, mode, min_depth, max_depth)
    if mode == "median":
        uc, vc = box_center(bbox)
        vals = depth[nz]
        ok = valid_depth(vals, min_depth, max_depth)
        if not ok.any():
            return _invalid(_reason_for(vals, min_depth, max_depth, what), 0)
        d = float(np.median(vals[ok]))
        p = backproject(np.array([uc]), np.array([vc]), np.array([d]), K)[0]
        return DepthEstimate((float(p[0]), float(p[1]), float(p[2])), d, True, "", int(ok.sum()))
    if mode == "centroid":  # compiled; backprojection.centroid_estimate is its reference
        return centroid_pixels(depth, K, nz, what, min_depth, max_depth)
    raise GeometryError(f"[graph] depth: unknown mode '{mode}'; use one of {', '.join(DEPTH_MODES)}")
