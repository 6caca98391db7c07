"""Choose MuJoCo's offscreen GL backend before mujoco is imported.

EGL covers both an NVIDIA GPU and Mesa's software EGL; OSMesa is the fallback. A user's own
``MUJOCO_GL`` (and ``MUJOCO_EGL_DEVICE_ID``) always wins; otherwise EGL renders on the first GPU in
``CUDA_VISIBLE_DEVICES``.
"""

import ctypes.util
import os


def configure_gl() -> str:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) if unset; return the backend in use."""
    backend = os.environ.get("MUJOCO_GL")
    if not backend:
        if ctypes.util.find_library("EGL"):
            backend = "egl"
        elif ctypes.util.find_library("OSMesa"):
            backend = "osmesa"
        else:
            backend = "egl"  # the renderer reports the missing packages when it starts
        os.environ["MUJOCO_GL"] = backend
    if backend == "egl" and "MUJOCO_EGL_DEVICE_ID" not in os.environ:
        # render on the GPU this process was given (a Ray trial's, a sweep worker's), not always on device 0
        visible = os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",")[0].strip()
        if visible.isdigit():
            os.environ["MUJOCO_EGL_DEVICE_ID"] = visible
    os.environ.setdefault("PYOPENGL_PLATFORM", backend if backend in ("egl", "osmesa") else "")
    if not os.environ["PYOPENGL_PLATFORM"]:
        del os.environ["PYOPENGL_PLATFORM"]
    return backend


GL_HELP = (
    "offscreen rendering failed; install the Debian packages 'libegl1 libegl-mesa0 libgl1-mesa-dri "
    "libgbm1' (MUJOCO_GL=egl) or 'libosmesa6' (MUJOCO_GL=osmesa), or run scripts/setup.sh"
)
