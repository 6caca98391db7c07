"""Volume rendering: rays, samples along them, and the one compositing function every renderer uses,
C(r) = Σ T_i (1 − exp(−σ_i δ_i)) c_i over a ray's samples."""

from __future__ import annotations

from typing import NamedTuple

import torch

from viewimag.envs.cameras import rays_through
from viewimag.synthesis.nerf.config import Box

RENDER_CHUNK = 8192  # rays of one step per inference pass (see ViewNeRF.render_views)
# Workspace samples per ray when imagining, as a multiple of the count trained with (the measurement:
# docs/view-synthesis-experiments.md).
RENDER_SAMPLES_FACTOR = 1.25


def ray_box(o: torch.Tensor, d: torch.Tensor, box: Box) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through an axis-aligned box (exit < entry: a miss)."""
    lo, hi = (torch.tensor(b, dtype=o.dtype, device=o.device) for b in box)
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    near = torch.minimum(t0, t1).amax(-1).clamp(min=0.0)
    far = torch.maximum(t0, t1).amin(-1)
    return near, far



def stratified(near: torch.Tensor, far: torch.Tensor, n: int, jitter: bool) -> torch.Tensor:
    u = (torch.arange(n, device=near.device, dtype=near.dtype) + 0.5) / n
    if jitter:
        u = u + (torch.rand(*near.shape, n, device=near.device, dtype=near.dtype) - 0.5) / n
    return near[..., None] + (far - near)[..., None] * u




class Composite(NamedTuple):
    """What a segment of samples along rays (…, S) gives."""

    colour: torch.Tensor  # (…, 3)
    transmittance: torch.Tensor  # (…): what passes the segment's end
    distance: torch.Tensor  # (…): Σ wᵢtᵢ, the segment's share of the expected ray distance
    weights: torch.Tensor  # (…, S): wᵢ = Tᵢ (1 − exp(−σᵢδᵢ))


def composite(t: torch.Tensor, sigma: torch.Tensor, rgb: torch.Tensor, end: torch.Tensor) -> Composite:
    """Composite samples at distances t (…, S) with densities σ (…, S) and colours (…, S, 3) through a
    segment that ends at ``end`` (…): the last sample's interval reaches to it."""
    delta = torch.cat([t[..., 1:] - t[..., :-1], end[..., None] - t[..., -1:]], -1).clamp(min=0)
    alpha = 1.0 - torch.exp(-sigma * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], -1), -1)
    w = alpha * trans[..., :-1]
    return Composite((w[..., None] * rgb).sum(-2), trans[..., -1], (w * t).sum(-1), w)


class RoomSegments(NamedTuple):
    """The state-independent parts of a batch of rays (B, R): a ray crosses the room, then (maybe) the
    workspace box, then the room again. The room's density is zero inside the box, so the three segments
    composite in order without sorting: C = C_pre + T_pre · (C_box + T_box · C_post)."""

    hit: torch.Tensor  # (B, R) bool: the ray enters the workspace box
    near: torch.Tensor  # (B, R): where it enters the box
    far: torch.Tensor  # (B, R): where it leaves it (= near for a miss)
    c_pre: torch.Tensor  # (B, R, 3): the room's colour before the box
    t_pre: torch.Tensor  # (B, R): its transmittance
    c_post: torch.Tensor  # (B, R, 3): the room's colour after the box (and beyond the room)
    d_pre: torch.Tensor  # (B, R): the pre-box segment's Σ wᵢtᵢ
    d_post: torch.Tensor  # (B, R): the post-box segment's, rays that leave the room ending where they leave

    def rays(self, index) -> RoomSegments:
        """The segments of the rays ``index`` selects on the ray axis (a slice, or the rays of one view)."""
        return RoomSegments(*(x[:, index] for x in self))

    @staticmethod
    def cat(parts: list[RoomSegments]) -> RoomSegments:
        return RoomSegments(*(torch.cat(xs, 1) for xs in zip(*parts, strict=True)))

    def pre_box_opacity(self) -> torch.Tensor:
        """Mean opacity of the room between the camera and the workspace box, over the rays that enter
        the box (a training penalty: nothing static stands there)."""
        return ((1 - self.t_pre) * self.hit).sum() / self.hit.sum()  # masked, not indexed: no device sync


def to_uint8(colours: torch.Tensor) -> torch.Tensor:
    """Rendered colours in [0, 1] (any shape) as the uint8 images a synthesizer returns (rounded)."""
    return (colours.clamp(0, 1) * 255 + 0.5).to(torch.uint8)


def full_image_rays(c2w: torch.Tensor, K: torch.Tensor, height: int, width: int):
    """Rays through every pixel of each camera: c2w (N, 4, 4), K (N, 3, 3) → o, d (N, H·W, 3)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=c2w.dtype) + 0.5, torch.arange(width, dtype=c2w.dtype) + 0.5,
                          indexing="ij")
    u, v = u.reshape(1, -1).to(c2w.device), v.reshape(1, -1).to(c2w.device)
    return rays_through(c2w, K, u.expand(c2w.shape[0], -1), v.expand(c2w.shape[0], -1))

