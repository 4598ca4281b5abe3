"""Depth registered to colour: a depth image with intrinsics (and a frame) of its own, as the colour image sees it.

RealSense-style logs carry depth with its own CameraInfo (``[cameras.<name>] depth_info``; D4xx depth fx
388 vs colour fx 604, another size) and optical frame (``depth_frame``, a few centimetres beside the
colour one, resolved through /tf_static and the URDF like ``frame``). ``register_depth`` back-projects
every valid depth pixel with the depth K (``P_d = z · K_d⁻¹ (u, v, 1)ᵀ``), moves it into the colour
frame (``P_c = T_color_depth @ P_d``) and projects it into the colour image (``K_c``), keeping the nearest
point per colour pixel (a z-buffer). Each depth pixel covers its footprint in colour pixels
(``fx_c / fx_d · z_d / z_c`` wide), so a coarser depth image leaves no holes inside surfaces. The result is
an ordinary depth image of the colour camera (metres along the colour optical axis, 0 where nothing
landed): the detections (boxes and masks in the colour image) and every ``[graph] depth`` mode work on
it unchanged, with the colour K.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from annotator.perception.backprojection import backproject, project

# Depth pixels wider than this many colour pixels are splatted over at most this many (a guard against a
# depth K that makes every pixel cover half the image).
MAX_SPLAT_PX = 8


@dataclass(frozen=True)
class DepthRegistration:
    """How one camera's depth image maps into its colour image."""

    K_depth: np.ndarray  # 3x3, the depth stream's CameraInfo
    depth_size: tuple[int, int]  # (width, height) the depth CameraInfo declares (0, 0: not declared)
    # T_color_depth (F, 4, 4) per frame (one mount on a moving link moves with it); NaN rows where unknown.
    T_color_depth: np.ndarray


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_color: np.ndarray, T_color_depth: np.ndarray,
                   color_size: tuple[int, int]) -> np.ndarray:
    """The depth image ``depth`` (H_d, W_d) float32 metres of a camera with ``K_depth``, seen from the colour
    camera (``K_color``, ``color_size`` = (width, height)) as (H_c, W_c) float32 metres; 0 where no depth landed."""
    w_c, h_c = color_size
    out = np.full(h_c * w_c, np.inf)
    with np.errstate(invalid="ignore"):
        rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    if rows.size and np.isfinite(T_color_depth).all():
        z = depth[rows, cols].astype(np.float64)
        pts = backproject(cols.astype(np.float64), rows.astype(np.float64), z, K_depth)
        pc = pts @ T_color_depth[:3, :3].T + T_color_depth[:3, 3]
        ahead = pc[:, 2] > 0
        pc, z = pc[ahead], z[ahead]
        uv = project(pc, K_color)
        zc = pc[:, 2]
        # Half the footprint of a depth pixel in colour pixels, per axis.
        half_u = 0.5 * (K_color[0, 0] / K_depth[0, 0]) * z / zc
        half_v = 0.5 * (K_color[1, 1] / K_depth[1, 1]) * z / zc
        reach = min(int(math.ceil(float(max(half_u.max(initial=0.0), half_v.max(initial=0.0))))), MAX_SPLAT_PX)
        iu0, iv0 = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        for dv in range(-reach, reach + 1):
            for du in range(-reach, reach + 1):
                iu, iv = iu0 + du, iv0 + dv
                # Colour pixel centres (iu, iv) inside this depth pixel's footprint (the centre one always).
                inside = ((np.abs(iu - uv[:, 0]) <= np.maximum(half_u, 0.5))
                          & (np.abs(iv - uv[:, 1]) <= np.maximum(half_v, 0.5))
                          & (iu >= 0) & (iu < w_c) & (iv >= 0) & (iv < h_c))
                if du == 0 and dv == 0:
                    inside |= (iu >= 0) & (iu < w_c) & (iv >= 0) & (iv < h_c)
                np.minimum.at(out, iv[inside] * w_c + iu[inside], zc[inside])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(h_c, w_c).astype(np.float32)
