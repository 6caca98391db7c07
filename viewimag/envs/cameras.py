"""Viewpoints, camera matrices and rays.

Convention (OpenGL / NeRF): a camera looks along its −z axis with +y up and +x right. ``c2w`` is
the 4×4 camera-to-world matrix whose columns are (right, up, back, position). Intrinsics ``K`` map
camera coordinates to pixels with the origin at the top-left corner of the image, u to the right,
v down, pixel centres at +0.5: ``u = cx + fx·x/(−z)``, ``v = cy − fy·y/(−z)``. MuJoCo's ``fovy`` is
the vertical field of view; pixels are square.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from viewimag.errors import UserError

CONVENTION = (
    "opengl: camera looks along -z, +y up, +x right; c2w columns are right, up, back, position; "
    "K has the pixel origin at the top-left, v down, pixel centres at +0.5"
)

# Short names for robosuite's world-fixed cameras.
NAMED_CAMERAS = {"front": "frontview", "side": "sideview", "bird": "birdview", "agent": "agentview"}

# A look-at point beyond these bounds (metres, world frame) is outside any scene of ours.
SCENE_BOUNDS = (np.array([-2.5, -2.5, 0.0]), np.array([2.5, 2.5, 3.0]))


@dataclass(frozen=True)
class Viewpoint:
    """A camera pose and field of view: a named MJCF camera, or a free camera orbiting ``lookat``.

    Free cameras follow MuJoCo's free-camera parametrisation: azimuth (degrees about +z; 0 looks
    along +x), elevation (degrees; negative looks down), distance from the look-at point.
    """

    name: str
    camera: str | None = None
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.9)
    distance: float = 1.5
    azimuth: float = 180.0
    elevation: float = -30.0
    fovy: float = 45.0

    def __post_init__(self) -> None:
        if self.camera is not None:
            return
        if not self.distance > 0:
            raise UserError(f"viewpoint '{self.name}': distance must be > 0 (got {self.distance})")
        if not 0 < self.fovy < 180:
            raise UserError(f"viewpoint '{self.name}': fovy must be in (0, 180) degrees (got {self.fovy})")
        if not -90 <= self.elevation <= 90:
            raise UserError(f"viewpoint '{self.name}': elevation must be in [-90, 90] (got {self.elevation})")
        p = np.asarray(self.lookat, dtype=float)
        if p.shape != (3,) or np.any(p < SCENE_BOUNDS[0]) or np.any(p > SCENE_BOUNDS[1]):
            lo, hi = SCENE_BOUNDS
            raise UserError(
                f"viewpoint '{self.name}': look-at {tuple(p.tolist())} is outside the scene "
                f"(valid: x, y in [{lo[0]}, {hi[0]}], z in [{lo[2]}, {hi[2]}])"
            )

    @property
    def is_free(self) -> bool:
        return self.camera is None


def free_c2w(lookat, distance: float, azimuth: float, elevation: float) -> np.ndarray:
    """Camera-to-world matrix of a MuJoCo free camera (same formula as ``mjv_updateCamera``)."""
    az, el = math.radians(azimuth), math.radians(elevation)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    right = np.cross(forward, up)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2] = right, up, -forward
    c2w[:3, 3] = np.asarray(lookat, dtype=float) - distance * forward
    return c2w


def intrinsics(fovy: float, height: int, width: int) -> np.ndarray:
    """3×3 pinhole intrinsics for a vertical field of view in degrees."""
    f = 0.5 * height / math.tan(math.radians(fovy) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def rays_through(c2w, K, u, v):
    """World-space ray origins and unit directions through pixel coordinates (u, v).

    Works on NumPy arrays and on (batched) torch tensors alike: ``c2w`` (..., 4, 4), ``K``
    (..., 3, 3), ``u`` and ``v`` (..., P) give origins and directions (..., P, 3).
    """
    xp = np if isinstance(u, np.ndarray) else __import__("torch")
    fx, fy, cx, cy = (K[..., i, j][..., None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    d_cam = xp.stack([(u - cx) / fx, -(v - cy) / fy, -xp.ones_like(u)], -1)
    d = d_cam @ xp.swapaxes(c2w[..., :3, :3], -1, -2)
    d = d / xp.linalg.norm(d, axis=-1, keepdims=True) if xp is np else d / d.norm(dim=-1, keepdim=True)
    o = xp.broadcast_to(c2w[..., None, :3, 3], d.shape)
    return o, d


def pixel_rays(c2w: np.ndarray, K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """World-space ray origins and unit directions, each (H, W, 3), through every pixel centre."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    o, d = rays_through(c2w, K, u.ravel(), v.ravel())
    return o.reshape(height, width, 3).copy(), d.reshape(height, width, 3)


def hemisphere(
    n: int,
    lookat,
    distance: float,
    elevation_range: tuple[float, float] = (-15.0, -70.0),
    azimuth_range: tuple[float, float] = (30.0, 330.0),
    prefix: str = "hemi",
) -> list[Viewpoint]:
    """N free viewpoints spread evenly (equal-area spiral) over a spherical cap around ``lookat``.

    The default azimuth range leaves out a 60° wedge behind the robot (azimuth 0 looks along +x,
    so a camera at azimuth 0 stands behind the robot base, which is at −x).
    """
    if n < 1:
        raise UserError(f"a viewpoint set needs n >= 1 viewpoints (got {n})")
    golden = (math.sqrt(5) - 1) / 2
    s0, s1 = (math.sin(math.radians(e)) for e in elevation_range)
    a0, a1 = azimuth_range
    views = []
    for i in range(n):
        elevation = math.degrees(math.asin(s0 + (s1 - s0) * (i + 0.5) / n))
        azimuth = a0 + (a1 - a0) * ((0.5 + i * golden) % 1.0)
        views.append(
            Viewpoint(f"{prefix}{i:02d}", None, tuple(float(x) for x in lookat), distance, azimuth, elevation)
        )
    return views


def load_viewpoints(path: str | Path) -> list[Viewpoint]:
    """Read a user-defined set: a JSON or YAML list of viewpoints (fields of :class:`Viewpoint`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise UserError(f"{path}: cannot read viewpoint file ({e.strerror})") from None
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            items = yaml.safe_load(text)
        else:
            items = json.loads(text)
    except Exception as e:
        raise UserError(f"{path}: not valid {path.suffix.lstrip('.') or 'JSON'}: {e}") from None
    if isinstance(items, dict):
        items = items.get("viewpoints")
    if not isinstance(items, list) or not items:
        raise UserError(f"{path}: expected a non-empty list of viewpoints (or a 'viewpoints:' list)")
    valid = {f.name for f in fields(Viewpoint)}
    views = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or set(item) - valid:
            bad = set(item) - valid if isinstance(item, dict) else item
            raise UserError(f"{path}: viewpoint {i}: unknown fields {bad}; valid: {sorted(valid)}")
        item = dict(item)
        item.setdefault("name", f"view{i:02d}")
        if "lookat" in item:
            item["lookat"] = tuple(float(x) for x in item["lookat"])
        if item.get("camera") is not None:
            item["camera"] = camera_name(item["camera"])
        views.append(Viewpoint(**item))
    return views


def camera_name(name: str) -> str:
    """The MJCF name of a fixed camera, accepting the short names front/side/bird/agent."""
    if name in NAMED_CAMERAS:
        return NAMED_CAMERAS[name]
    if name in NAMED_CAMERAS.values():
        return name
    valid = ", ".join([*NAMED_CAMERAS, *NAMED_CAMERAS.values()])
    raise UserError(f"unknown camera '{name}'; valid: {valid}")
