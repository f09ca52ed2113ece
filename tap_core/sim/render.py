"""Offscreen rendering of the observation: RGB and segmentation in one read-back.

Software EGL spends most of a frame's time in the read-back that waits for rasterisation,
so the RGB image and the segmentation image are drawn side by side into one framebuffer
(two viewports) and read with a single `mjr_readPixels`. Shadows, reflections, the skybox
and multisampling are off (they dominate software-rendering cost).
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
from mujoco import gl_context

from tap_core.sim.views import View, view_of

_OFF_FLAGS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
              mujoco.mjtRndFlag.mjRND_SKYBOX)
_SEG_FLAGS = (mujoco.mjtRndFlag.mjRND_SEGMENT, mujoco.mjtRndFlag.mjRND_IDCOLOR)


class FrameRenderer:
    """Renders (rgb, segment-id image) pairs of one camera at a fixed square size."""

    def __init__(self, model: mujoco.MjModel, size: int, camera: str, with_seg: bool) -> None:
        self.model, self.size, self.with_seg = model, size, with_seg
        width = 2 * size if with_seg else size
        model.vis.global_.offwidth, model.vis.global_.offheight = width, size
        self._gl = gl_context.GLContext(width, size)
        self._gl.make_current()
        self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self.scene = mujoco.MjvScene(model, maxgeom=1000)
        for flag in _OFF_FLAGS:
            self.scene.flags[flag] = False
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = model.camera(camera).id
        self._left = mujoco.MjrRect(0, 0, size, size)
        self._right = mujoco.MjrRect(size, 0, size, size)
        self._full = mujoco.MjrRect(0, 0, width, size)
        self._buf = np.empty((size, width, 3), dtype=np.uint8)
        self._segid_lut: np.ndarray | None = None
        self._lut_ngeom = -1

    def render(self, data: mujoco.MjData, geom_lut: np.ndarray,
               camera: mujoco.MjvCamera | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """RGB (H, W, 3) uint8 and, if enabled, per-pixel `geom_lut[geom id + 1]` values.

        `camera` (e.g. a free close-up camera) replaces the fixed camera for this frame."""
        self._gl.make_current()
        scn = self.scene
        mujoco.mjv_updateScene(self.model, data, self._opt, None, camera or self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL, scn)
        mujoco.mjr_render(self._left, scn, self._ctx)
        if self.with_seg:
            for flag in _SEG_FLAGS:
                scn.flags[flag] = True
            mujoco.mjr_render(self._right, scn, self._ctx)
            for flag in _SEG_FLAGS:
                scn.flags[flag] = False
        mujoco.mjr_readPixels(self._buf, None, self._full, self._ctx)
        img = self._buf[::-1]
        rgb = img[:, : self.size].copy()
        if not self.with_seg:
            return rgb, None
        lut = self._scene_lut(geom_lut)
        ids = img[:, self.size:].astype(np.int32)
        segid = ids[..., 0] | (ids[..., 1] << 8) | (ids[..., 2] << 16)
        return rgb, lut[np.minimum(segid, len(lut) - 1)]

    def view(self) -> View:
        """The pinhole View of the last rendered frame (for projecting world points)."""
        return view_of(self.scene, self.size)

    def _scene_lut(self, geom_lut: np.ndarray) -> np.ndarray:
        """Map from scene segment id (+1; 0 = background) to the value of its model geom."""
        scn = self.scene
        if self._segid_lut is None or scn.ngeom != self._lut_ngeom:
            lut = np.zeros(scn.ngeom + 2, dtype=geom_lut.dtype)
            for g in scn.geoms[: scn.ngeom]:
                if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                    lut[g.segid + 1] = geom_lut[g.objid + 1]
            self._segid_lut, self._lut_ngeom = lut, scn.ngeom
        return self._segid_lut

    def close(self) -> None:
        """Release the GL resources."""
        if getattr(self, "_ctx", None) is not None:
            self._gl.make_current()
            self._ctx.free()
            self._gl.free()
            self._ctx = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown may have freed GL already
            pass


def release_gl() -> None:
    """Unbind this thread's EGL context: a cached scene is rendered from whichever thread runs
    the next Streamlit rerun, and EGL refuses a context still current on another thread."""
    if os.environ.get("MUJOCO_GL", "").lower() != "egl":
        return
    from mujoco import egl  # EGL only: fails to import without libEGL
    from OpenGL import EGL  # EGL only

    if egl.EGL_DISPLAY is not None:
        EGL.eglMakeCurrent(egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                           EGL.EGL_NO_CONTEXT)
