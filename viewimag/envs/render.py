"""Fast offscreen rendering of any viewpoint, live or from a saved MuJoCo state.

Speed on a CPU (Mesa llvmpipe) comes from: no multisample anti-aliasing, no reflections, an
offscreen buffer the size of the image, and drawing only visual geoms (group 1; the collision
geoms in group 0 would otherwise show as solid green and yellow). Every frame is checked: an
all-constant or noise image is re-rendered, never returned.
"""

from __future__ import annotations

import atexit
import os
import re
import weakref
from dataclasses import dataclass
from pathlib import Path

import mujoco
import mujoco.gl_context
import numpy as np

from viewimag.envs.cameras import Viewpoint, free_c2w, intrinsics
from viewimag.errors import RenderError, UserError
from viewimag.gl import GL_HELP

VISUAL_GROUP = 1

# The MuJoCo state saved per step: everything the physics needs, plus mocap bodies for rendering.
STATE_SPEC = (
    mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)


@dataclass
class RenderConfig:
    antialias: bool = False
    reflections: bool = False
    shadows: bool = True
    retries: int = 3  # re-renders of a broken frame before giving up


def state_layout(model: mujoco.MjModel) -> list[tuple[str, int]]:
    """(component, size) pairs of a saved state vector, in order (MuJoCo's ``mj_getState``)."""
    layout = []
    for i in range(mujoco.mjtState.mjNSTATE.value):
        bit = 1 << i
        if STATE_SPEC & bit:
            size = mujoco.mj_stateSize(model, bit)
            if size:
                layout.append((mujoco.mjtState(bit).name.removeprefix("mjSTATE_").lower(), size))
    return layout


def get_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, STATE_SPEC))
    mujoco.mj_getState(model, data, state, STATE_SPEC)
    return state


def set_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    mujoco.mj_setState(model, data, np.asarray(state, dtype=np.float64), STATE_SPEC)
    mujoco.mj_forward(model, data)


def frame_is_broken(img: np.ndarray) -> bool:
    """True for an all-constant image or one that looks like uninitialised memory (noise).

    Rendered scenes are piecewise smooth: neighbouring pixels differ by a few levels on average,
    while uniform noise differs by ~85.
    """
    if int(img.max()) - int(img.min()) <= 2:
        return True
    return float(np.abs(np.diff(img.astype(np.int16), axis=1)).mean()) > 60.0


_live: weakref.WeakSet = weakref.WeakSet()


def _close_all() -> None:
    """Close GL contexts before the interpreter tears down the GL libraries."""
    for renderer in list(_live):
        renderer.close()


class ViewRenderer:
    """Renders RGB, depth and segmentation images of a model at any list of viewpoints."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, config: RenderConfig | None = None):
        if height <= 0 or width <= 0:
            raise UserError(f"image size must be positive (got {height}x{width})")
        self.model, self.height, self.width = model, height, width
        self.config = config or RenderConfig()
        if not self.config.antialias:
            model.vis.quality.offsamples = 0
        model.vis.global_.offwidth, model.vis.global_.offheight = width, height
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as e:  # GL libraries missing or unusable
            used = mujoco.gl_context.GLContext.__module__
            raise UserError(
                f"{GL_HELP} (MUJOCO_GL={os.environ.get('MUJOCO_GL')}, mujoco uses {used}: {e}; "
                "if mujoco was imported before viewimag, set MUJOCO_GL first)"
            ) from None
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.config.reflections
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.config.shadows
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        self._option.geomgroup[VISUAL_GROUP] = 1
        self._option.sitegroup[:] = 0  # sites are debug markers (robosuite hides them at run time)
        self._free = mujoco.MjvCamera()
        self._free.type = mujoco.mjtCamera.mjCAMERA_FREE
        if not _live:  # registered after mujoco's GL module, so that it runs before mujoco's own clean-up
            atexit.unregister(_close_all)
            atexit.register(_close_all)
        _live.add(self)

    # -- cameras -------------------------------------------------------------------------
    def camera_id(self, vp: Viewpoint) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, vp.camera)
        if cid < 0:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise UserError(f"viewpoint '{vp.name}': the scene has no camera '{vp.camera}'; valid: {names}")
        return cid

    def c2w(self, data: mujoco.MjData, vp: Viewpoint) -> np.ndarray:
        if vp.is_free:
            return free_c2w(vp.lookat, vp.distance, vp.azimuth, vp.elevation)
        cid = self.camera_id(vp)
        m = np.eye(4)
        m[:3, :3] = data.cam_xmat[cid].reshape(3, 3)
        m[:3, 3] = data.cam_xpos[cid]
        return m

    def fovy(self, vp: Viewpoint) -> float:
        return vp.fovy if vp.is_free else float(self.model.cam_fovy[self.camera_id(vp)])

    def cameras(self, data: mujoco.MjData, viewpoints: list[Viewpoint]) -> tuple[np.ndarray, np.ndarray]:
        """(c2w (V, 4, 4), K (V, 3, 3)) of the viewpoints in the current state."""
        c2w = [self.c2w(data, vp) for vp in viewpoints]
        K = [intrinsics(self.fovy(vp), self.height, self.width) for vp in viewpoints]
        return np.array(c2w).reshape(-1, 4, 4), np.array(K).reshape(-1, 3, 3)

    def _update(self, data: mujoco.MjData, vp: Viewpoint) -> None:
        if vp.is_free:
            self._free.lookat[:] = vp.lookat
            self._free.distance, self._free.azimuth, self._free.elevation = vp.distance, vp.azimuth, vp.elevation
            saved = self.model.vis.global_.fovy
            self.model.vis.global_.fovy = vp.fovy  # free cameras take their fovy from the model
            self._renderer.update_scene(data, camera=self._free, scene_option=self._option)
            self.model.vis.global_.fovy = saved
        else:
            self._renderer.update_scene(data, camera=self.camera_id(vp), scene_option=self._option)

    @property
    def scene(self) -> mujoco.MjvScene:
        return self._renderer.scene

    # -- images --------------------------------------------------------------------------
    def gl_renderer(self) -> str:
        """The backend and the GL renderer drawing the images (a GPU's name, or llvmpipe: Mesa's software)."""
        backend = os.environ.get("MUJOCO_GL", "?")
        try:
            from OpenGL import GL

            self._renderer._gl_context.make_current()
            name = GL.glGetString(GL.GL_RENDERER).decode()
        except Exception as e:  # noqa: BLE001  (the name is for the log; rendering itself already works)
            name = f"unknown ({type(e).__name__})"
        device = os.environ.get("MUJOCO_EGL_DEVICE_ID")
        return f"MUJOCO_GL={backend}" + (f", EGL device {device}" if device else "") + f": {name}"

    def render(self, data: mujoco.MjData, viewpoints: list[Viewpoint]) -> np.ndarray:
        """RGB images (V, H, W, 3) uint8, right side up, each checked for broken frames."""
        out = np.empty((len(viewpoints), self.height, self.width, 3), dtype=np.uint8)
        for i, vp in enumerate(viewpoints):
            self._update(data, vp)
            for _ in range(self.config.retries + 1):
                img = self._renderer.render()
                if not frame_is_broken(img):
                    break
            else:
                raise RenderError(
                    f"viewpoint '{vp.name}': the renderer returned a constant or noise image "
                    f"{self.config.retries + 1} times (MUJOCO_GL={os.environ.get('MUJOCO_GL')})"
                )
            out[i] = img
        return out

    def depth(self, data: mujoco.MjData, vp: Viewpoint) -> np.ndarray:
        """Depth along the optical axis (metres), (H, W)."""
        self._update(data, vp)
        self._renderer.enable_depth_rendering()
        try:
            return self._renderer.render().copy()
        finally:
            self._renderer.disable_depth_rendering()

    def segmentation(self, data: mujoco.MjData, vp: Viewpoint) -> np.ndarray:
        """Geom id per pixel, (H, W) int; −1 where no geom is drawn."""
        self._update(data, vp)
        self._renderer.enable_segmentation_rendering()
        try:
            seg = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        return np.where(types == mujoco.mjtObj.mjOBJ_GEOM, ids, -1)

    def close(self) -> None:
        renderer = getattr(self, "_renderer", None)
        if renderer is not None:
            self._renderer = None
            renderer.close()


_ASSET = re.compile(r'file="([^"]*?/robosuite/)([^"]*)"')


def relocate_assets(xml: str) -> str:
    """Point mesh and texture paths of a saved robosuite model at this machine's robosuite."""
    import robosuite

    root = str(Path(robosuite.__file__).parent) + "/"

    def fix(m: re.Match) -> str:
        path = m.group(1) + m.group(2)
        return m.group(0) if os.path.exists(path) else f'file="{root}{m.group(2)}"'

    return _ASSET.sub(fix, xml)


class StateRenderer:
    """Re-renders an episode from its saved MJCF model and per-step MuJoCo states."""

    def __init__(self, model_xml: str, height: int, width: int, config: RenderConfig | None = None):
        try:
            self.model = mujoco.MjModel.from_xml_string(relocate_assets(model_xml))
        except ValueError as e:
            raise UserError(f"cannot load the episode's model XML: {e}") from None
        self.data = mujoco.MjData(self.model)
        self.renderer = ViewRenderer(self.model, height, width, config)

    def render(self, state: np.ndarray, viewpoints: list[Viewpoint]) -> np.ndarray:
        set_state(self.model, self.data, state)
        return self.renderer.render(self.data, viewpoints)

    def close(self) -> None:
        self.renderer.close()
