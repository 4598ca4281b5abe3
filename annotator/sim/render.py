"""Offscreen RGB-D + instance-segmentation rendering of the scene's cameras (MuJoCo, EGL).

Two passes per camera instead of ``mujoco.Renderer``'s three: a shaded pass for colour, and one
segmentation-coloured pass whose colour buffer gives the instance ids and whose depth buffer gives the
depth (``mujoco.Renderer`` renders depth in that same segmentation mode, so the depth is identical).
The depth conversion follows ``mujoco.Renderer.render`` (reverse-Z perspective, float64).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np


class SceneRenderer:
    """Renders one camera of a compiled scene into RGB uint8, depth float32 metres and geom ids."""

    def __init__(self, model: Any, width: int, height: int) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self._mj = mujoco
        self.model = model
        self.width, self.height = width, height
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 4 * model.ngeom))
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), dtype=np.uint8)
        self._ids = np.empty((height, width, 3), dtype=np.uint8)
        self._depth = np.empty((height, width), dtype=np.float32)
        extent = model.stat.extent
        self.znear = float(model.vis.map.znear * extent)
        self.zfar = float(model.vis.map.zfar * extent)

    def render(self, data: Any, camera_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres along the optical axis, geom id (H, W) int32, -1 = none)."""
        mj = self._mj
        self._gl.make_current()
        self._cam.fixedcamid = camera_id
        mj.mjv_updateScene(
            self.model, data, self._opt, self._pert, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene
        )
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._rgb, None, self._rect, self._con)
        flags = self._scene.flags.copy()
        try:
            self._scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = True
            self._scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = True
            mj.mjr_render(self._rect, self._scene, self._con)
            mj.mjr_readPixels(self._ids, self._depth, self._rect, self._con)
        finally:
            np.copyto(self._scene.flags, flags)
        rgb = np.flipud(self._rgb).copy()
        depth = self._linear_depth(np.flipud(self._depth))
        seg = np.flipud(self._ids).astype(np.int64)
        segid = seg[:, :, 0] + (seg[:, :, 1] << 8) + (seg[:, :, 2] << 16)
        ngeom = self._scene.ngeom
        lut = np.full(ngeom + 2, -1, dtype=np.int32)
        for g in self._scene.geoms[:ngeom]:
            if g.segid != -1 and g.objtype == mj.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return rgb, depth, lut[np.clip(segid, 0, ngeom + 1)]

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        zfar, znear = np.float32(self.zfar), np.float32(self.znear)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        return (d_coef / (raw.astype(np.float64) + c_coef)).astype(np.float32)

    def close(self) -> None:
        self._con.free()
        self._gl.free()
