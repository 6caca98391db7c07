"""A latent-conditioned dynamic-scene NeRF (the paper's Appendix B) and its fast renderer.

Encoder Ω: each input view and its camera (pose and intrinsics) is embedded by a CNN and an MLP;
the embeddings are averaged over views, so any number of views (one, at run time) gives one
latent z per time step. With ``proprio`` (on in the ``cpu`` training preset; off, as in the paper, in
``paper-gpu``), the step's proprioception, which the environment gives beside the camera, is embedded
and added to z.

Decoder f(z, x, d) → (c, σ): z is decoded once per time step into three axis-aligned feature
planes over the workspace box (a tri-plane); a point's features are read from the planes, and
(optionally, ``pixel_channels``) from the input views' full-resolution U-Net feature maps where
the point projects, with its depth in that camera; a small MLP with positional encodings of x
and d gives colour and density. The static room (floor, walls, robot pedestal) is a learned
dense grid that does not depend on z.

Rendering evaluates the volume-rendering integral C(r) = Σ T_i (1 − exp(−σ_i δ_i)) c_i with
stratified samples clipped to the workspace box (where the MLP runs) plus stratified samples of
the cheap room grid. Decoding z once and reusing it for every ray and every candidate viewpoint
is what makes imagining all N candidates affordable. Under bf16 autocast the networks run in
bf16, the projection onto the input views and the compositing in fp32. ``render_naive`` is the
textbook renderer of the same network (64 coarse + 128 importance samples along the whole ray,
the field evaluated at every one of them) that the speed benchmark compares against.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from viewimag.device import autocast, resolve_precision
from viewimag.envs.cameras import Viewpoint, free_c2w, intrinsics, rays_through
from viewimag.envs.tasks import PROPRIO_POSE
from viewimag.errors import UserError
from viewimag.synthesis.base import Scene, Synthesizer, register

Box = tuple[tuple[float, float, float], tuple[float, float, float]]
RENDER_CHUNK = 8192  # rays of one step per inference pass (see ViewNeRF.render_views)
# Workspace samples per ray when imagining, as a multiple of the count trained with: 1.5 times as many take about 1.5
# times the render time and gain 0.08 dB of moving-pixel PSNR on held-out Door, nearly all that twice as many do
# (docs/view-synthesis-experiments.md).
RENDER_SAMPLES_FACTOR = 1.5
RAY_CACHE = 256  # viewpoints whose rays NerfSynthesizer keeps (0.3 MB each at 64x64)
ROOM_SPLIT = 16384  # room-grid points per thread on a CPU (see ViewNeRF.room_field)


@dataclass
class NerfConfig:
    latent_dim: int = 256
    encoder_depth: int = 32
    plane_res: int = 32
    plane_channels: int = 16
    hidden: int = 128
    pos_freqs: int = 4
    dir_freqs: int = 2
    workspace_samples: int = 32
    room_samples: int = 32
    room_res: tuple[int, int, int] = (96, 112, 56)  # x, y, z cells of the static room grid
    pixel_channels: int = 16  # pixel-aligned features read from the input views (0: none)
    # Add the step's proprioception (joint angles, gripper, end-effector pose: robosuite's robot0_proprio-state,
    # which the environment gives beside the camera) to z: the arm's pose without inferring it from one view.
    # Off: the paper's encoder (the cpu training preset turns it on).
    proprio: bool = False
    workspace: Box = ((-0.7, -0.8, 0.75), (0.4, 0.45, 1.7))
    room: Box = ((-2.1, -3.1, -0.05), (3.1, 3.1, 3.05))


def positional_encoding(x: torch.Tensor, freqs: int) -> torch.Tensor:
    scales = 2.0 ** torch.arange(freqs, device=x.device, dtype=x.dtype) * math.pi
    xs = (x[..., None] * scales).flatten(-2)
    return torch.cat([x, torch.sin(xs), torch.cos(xs)], -1)


def camera_features(c2w: torch.Tensor, K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(…, 16): the camera's rotation and position, and its intrinsics relative to the image size."""
    k = torch.stack([K[..., 0, 0] / width, K[..., 1, 1] / height, K[..., 0, 2] / width, K[..., 1, 2] / height], -1)
    return torch.cat([c2w[..., :3, :4].flatten(-2), k], -1)


def ray_box(o: torch.Tensor, d: torch.Tensor, box: Box) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through an axis-aligned box (exit < entry: a miss)."""
    lo, hi = (torch.tensor(b, dtype=o.dtype, device=o.device) for b in box)
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    near = torch.minimum(t0, t1).amax(-1).clamp(min=0.0)
    far = torch.maximum(t0, t1).amin(-1)
    return near, far


def cell_index(cell: torch.Tensor, res: int) -> torch.Tensor:
    """Flat indices (...) into a res³ grid of continuous cell coordinates (..., 3), clamped to the grid.
    Integer arithmetic: a matmul would run in bf16 under autocast, which holds integers exactly only up
    to 256 and would send most points to a neighbouring cell, the top ones past the grid."""
    c = cell.floor().clamp_(0, res - 1).long()
    return (c[..., 0] * res + c[..., 1]) * res + c[..., 2]


def stratified(near: torch.Tensor, far: torch.Tensor, n: int, jitter: bool) -> torch.Tensor:
    u = (torch.arange(n, device=near.device, dtype=near.dtype) + 0.5) / n
    if jitter:
        u = u + (torch.rand(*near.shape, n, device=near.device, dtype=near.dtype) - 0.5) / n
    return near[..., None] + (far - near)[..., None] * u


def scatter_views(present: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-view outputs computed on the views present (``x[mask]``) back to (B, V, …), zero elsewhere:
    the networks never run on padding."""
    return present.new_zeros(*mask.shape, *present.shape[1:]).index_put((mask,), present)


class Latent(NamedTuple):
    """One step's encoding: the tri-plane decoded from z, and the input views' pixel features."""

    planes: torch.Tensor  # (B, 3, C, R, R)
    pixels: torch.Tensor | None  # (B, V, C', h, w) feature maps of the input views
    w2c: torch.Tensor  # (B, V, 4, 4)
    K: torch.Tensor  # (B, V, 3, 3)
    mask: torch.Tensor  # (B, V) views present
    size: tuple[int, int]  # (H, W) of the input images

    def select(self, b: int) -> Latent:
        return Latent(self.planes[b:b + 1], None if self.pixels is None else self.pixels[b:b + 1],
                      self.w2c[b:b + 1], self.K[b:b + 1], self.mask[b:b + 1], self.size)


class Encoder(nn.Module):
    """Ω(o¹..ᵛ, K¹..ᵛ) → z: per-view CNN and camera embeddings, averaged over the views given; with
    ``proprio_dim``, plus an embedding of the step's proprioception: its pose entries (``PROPRIO_POSE``; not
    the velocities), standardised by the training data's mean and spread, which are saved with the weights."""

    def __init__(self, cfg: NerfConfig, image_size: int, proprio_dim: int = 0):
        super().__init__()
        d = cfg.encoder_depth
        self.cnn = nn.Sequential(
            nn.Conv2d(3, d, 4, 2), nn.ReLU(), nn.Conv2d(d, 2 * d, 4, 2), nn.ReLU(),
            nn.Conv2d(2 * d, 4 * d, 4, 2), nn.ReLU(), nn.Conv2d(4 * d, 8 * d, 4, 2), nn.ReLU(), nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, 3, image_size, image_size)).shape[1]
        self.camera = nn.Sequential(nn.Linear(16, 128), nn.ReLU())
        self.fuse = nn.Sequential(nn.Linear(flat + 128, 512), nn.ReLU(), nn.Linear(512, cfg.latent_dim))
        self.proprio, self.proprio_dim = None, proprio_dim
        if proprio_dim:
            if proprio_dim <= max(PROPRIO_POSE):
                raise UserError(f"model.proprio reads the Panda's {max(PROPRIO_POSE) + 1}+ proprio entries; the data "
                                f"has {proprio_dim}")
            self.register_buffer("proprio_keep", torch.tensor(PROPRIO_POSE), persistent=False)
            self.proprio = nn.Sequential(nn.Linear(len(PROPRIO_POSE), 256), nn.ELU(), nn.Linear(256, 256), nn.ELU(),
                                         nn.Linear(256, cfg.latent_dim))
            self.register_buffer("proprio_mean", torch.zeros(len(PROPRIO_POSE)))
            self.register_buffer("proprio_std", torch.ones(len(PROPRIO_POSE)))

    def forward(self, images: torch.Tensor, cams: torch.Tensor, mask: torch.Tensor,
                proprio: torch.Tensor | None = None) -> torch.Tensor:
        """images (B, V, 3, H, W) in [0, 1], cams (B, V, 16), mask (B, V) of views present, and with
        ``proprio_dim`` the steps' proprioception (B, P) → (B, latent)."""
        e = self.fuse(torch.cat([self.cnn(images[mask] - 0.5), self.camera(cams[mask])], -1))
        z = scatter_views(e, mask).sum(1) / mask.sum(1, keepdim=True).clamp(min=1).to(e.dtype)
        if self.proprio is None:
            return z
        if proprio is None:
            raise UserError("this NeRF was trained with model.proprio: it needs the steps' proprioception "
                            "(Scene.proprio), and none was given")
        if tuple(proprio.shape) != (len(z), self.proprio_dim):
            raise UserError(f"this NeRF takes proprioception ({len(z)}, {self.proprio_dim}) for {len(z)} steps, "
                            f"got {tuple(proprio.shape)}")
        pose = proprio.float()[:, self.proprio_keep]
        return z + self.proprio((pose - self.proprio_mean) / self.proprio_std)

    def standardise_proprio(self, proprio: torch.Tensor) -> None:
        """Sets the standardisation of the proprio embedding from the training data's rows (N, proprio_dim)."""
        pose = proprio.float()[:, self.proprio_keep.cpu()]
        self.proprio_mean.copy_(pose.mean(0))
        self.proprio_std.copy_(pose.std(0).clamp(min=1e-3))


class PlaneDecoder(nn.Module):
    """z → three feature planes (xy, xz, yz) over the workspace box."""

    def __init__(self, cfg: NerfConfig):
        super().__init__()
        if cfg.plane_res < 8 or cfg.plane_res & (cfg.plane_res - 1):  # doubled from 4x4
            raise UserError(f"model.plane_res must be a power of two from 8 up, got {cfg.plane_res}")
        self.channels, self.res = cfg.plane_channels, cfg.plane_res
        ups = int(math.log2(cfg.plane_res // 4))
        layers: list[nn.Module] = []
        ch = 128
        for i in range(ups):
            out = 3 * cfg.plane_channels if i == ups - 1 else ch
            layers += [nn.ConvTranspose2d(ch, out, 4, 2, 1)] + ([nn.ReLU()] if i < ups - 1 else [])
        self.fc = nn.Linear(cfg.latent_dim, 128 * 16)
        self.up = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc(z)).view(-1, 128, 4, 4)
        return self.up(x).view(-1, 3, self.channels, self.res, self.res)


class PixelEncoder(nn.Module):
    """A small U-Net: per-pixel features at full resolution, each with a receptive field of about
    80 pixels (an arm link's depth is read from its context, not from a 3x3 patch)."""

    def __init__(self, channels: int):
        super().__init__()
        widths = (16, 32, 64, 96, 128)  # 64, 32, 16, 8, 4 pixels
        self.down = nn.ModuleList([nn.Conv2d(3, widths[0], 3, 1, 1)] +
                                  [nn.Conv2d(a, b, 4, 2, 1) for a, b in zip(widths, widths[1:], strict=False)])
        outs = (channels, *widths[1:-1])  # each up level's output width
        self.up = nn.ModuleList([nn.Conv2d(widths[i] + (widths[i + 1] if i == len(outs) - 1 else outs[i + 1]),
                                           outs[i], 3, 1, 1) for i in range(len(outs))])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for conv in self.down:
            x = F.relu(conv(x))
            skips.append(x)
        x = skips.pop()
        for i in reversed(range(len(self.up))):
            x = self.up[i](torch.cat([F.interpolate(x, scale_factor=2.0, mode="nearest"), skips[i]], 1))
            x = F.relu(x) if i else x
        return x


class ViewNeRF(nn.Module):
    def __init__(self, cfg: NerfConfig, image_size: int, proprio_dim: int = 0):
        super().__init__()
        if cfg.proprio and not proprio_dim:
            raise UserError("model.proprio needs the size of the proprioception vector (a dataset that records it)")
        self.cfg = cfg
        self.encoder = Encoder(cfg, image_size, proprio_dim if cfg.proprio else 0)
        self.planes = PlaneDecoder(cfg)
        c = cfg.pixel_channels
        self.pixel_cnn = PixelEncoder(c) if c else None
        in_dim = 3 * cfg.plane_channels + (c + 1 if c else 0) + 3 * (1 + 2 * cfg.pos_freqs)
        self.trunk = nn.Sequential(nn.Linear(in_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden),
                                   nn.ReLU())
        self.sigma = nn.Linear(cfg.hidden, 1)
        self.color = nn.Sequential(nn.Linear(cfg.hidden + 3 * (1 + 2 * cfg.dir_freqs), cfg.hidden // 2), nn.ReLU(),
                                   nn.Linear(cfg.hidden // 2, 3))
        rx, ry, rz = cfg.room_res
        self.room = nn.Parameter(torch.cat([torch.full((1, 1, rz, ry, rx), -6.0), torch.zeros(1, 3, rz, ry, rx)], 1))
        self.beyond = nn.Parameter(torch.zeros(3))  # colour of rays that leave the room (never, in practice)
        for name in ("workspace", "room"):
            lo, hi = getattr(cfg, name)
            self.register_buffer(f"{name}_lo", torch.tensor(lo), persistent=False)
            self.register_buffer(f"{name}_hi", torch.tensor(hi), persistent=False)

    # -- fields -----------------------------------------------------------------------------
    def pixel_features(self, latent: Latent, x: torch.Tensor) -> torch.Tensor:
        """(B, P, C' + 1): the input views' features where x projects, and x's depth in that camera
        (metres − 1.5), averaged over the views that see it. Only the views present are sampled."""
        b, _ = latent.mask.nonzero(as_tuple=True)  # (n,) the step of each present view
        w2c, K = latent.w2c[latent.mask], latent.K[latent.mask]
        with torch.autocast(x.device.type, enabled=False):  # pixel coordinates need fp32, not bf16
            xc = x[b] @ w2c[:, :3, :3].transpose(-1, -2) + w2c[:, None, :3, 3]  # (n, P, 3)
        depth = -xc[..., 2]
        H, W = latent.size
        u = K[:, 0, 0, None] * xc[..., 0] / depth.clamp(min=1e-4) + K[:, 0, 2, None]
        v = K[:, 1, 2, None] - K[:, 1, 1, None] * xc[..., 1] / depth.clamp(min=1e-4)
        grid = torch.stack([u / W * 2 - 1, v / H * 2 - 1], -1)  # (n, P, 2), pixel centres at +0.5
        seen = (depth > 0) & (grid.abs() <= 1).all(-1)
        f = F.grid_sample(latent.pixels[latent.mask], grid[:, None], align_corners=False)[:, :, 0].transpose(1, 2)
        f = torch.cat([f, depth[..., None] - 1.5], -1)  # (n, P, C' + 1)
        w = seen[..., None].to(f.dtype)
        B, P = x.shape[:2]
        total = f.new_zeros(B, P, f.shape[-1]).index_add_(0, b, f * w)
        return total / f.new_zeros(B, P, 1).index_add_(0, b, w).clamp(min=1.0)

    def workspace_density(self, latent: Latent, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, P, 3) → the trunk's features h (B, P, hidden) and σ (B, P); σ is zero outside the box."""
        u = (x - self.workspace_lo) / (self.workspace_hi - self.workspace_lo) * 2 - 1
        inside = (u.abs() <= 1).all(-1)
        B, P = x.shape[:2]
        pairs = torch.stack([u[..., 0:2], u[..., 0::2], u[..., 1:3]], 1)  # (B, 3, P, 2): xy, xz, yz
        planes = F.grid_sample(latent.planes.flatten(0, 1), pairs.flatten(0, 1)[:, None], align_corners=False)
        feats = [planes.view(B, -1, P).transpose(1, 2)]  # (B, P, 3·C), one sampling pass for the three planes
        if latent.pixels is not None:
            feats.append(self.pixel_features(latent, x))
        # Inputs are joined in the networks' dtype (bf16 under autocast): joining fp32 with bf16 would
        # promote to fp32 and cost a second copy back.
        dt = torch.get_autocast_dtype(x.device.type) if torch.is_autocast_enabled(x.device.type) else x.dtype
        h = self.trunk(torch.cat([f.to(dt) for f in (*feats, positional_encoding(u, self.cfg.pos_freqs))], -1))
        return h, F.softplus(self.sigma(h)[..., 0].float() - 1.0) * inside  # compositing runs in fp32

    def workspace_field(self, latent: Latent, x: torch.Tensor, d: torch.Tensor):
        """x and d (B, P, 3) → σ (B, P), rgb (B, P, 3) of the scenes ``latent`` encodes; zero outside the box."""
        h, sigma = self.workspace_density(latent, x)
        # The colour head's first layer on [h, PE(d)], as two products: the gradient then flows to h alone
        # (the gradient of the joined input took more time than the rest of the MLP).
        first, hidden = self.color[0], h.shape[-1]
        c = F.linear(h, first.weight[:, :hidden], first.bias) + F.linear(
            positional_encoding(d, self.cfg.dir_freqs).to(h.dtype), first.weight[:, hidden:])
        return sigma, torch.sigmoid(self.color[1:](c).float())

    def room_field(self, x: torch.Tensor):
        """x (B, P, 3) → σ (B, P), rgb (B, P, 3) of the static room; zero inside the workspace box."""
        u = ((x - self.room_lo) / (self.room_hi - self.room_lo) * 2 - 1).reshape(-1, 3)
        B, P = x.shape[:2]
        # grid_sample's CPU kernel runs each batch entry on one thread: the points are split into k entries
        # of at least ROOM_SPLIT points each, one per thread, over k views of the one grid.
        k = max(1, min(torch.get_num_threads(), len(u) // ROOM_SPLIT)) if x.device.type == "cpu" else 1
        n = -(-len(u) // k)
        u = F.pad(u, (0, 0, 0, n * k - len(u)))
        g = F.grid_sample(self.room.expand(k, -1, -1, -1, -1), u.view(k, 1, 1, n, 3), align_corners=True,
                          padding_mode="border")
        g = g.view(k, 4, n).transpose(0, 1).reshape(4, -1)[:, :B * P].view(4, B, P)
        outside = ((x < self.workspace_lo) | (x > self.workspace_hi)).any(-1)
        return F.softplus(g[0]) * 10.0 * outside, torch.sigmoid(g[1:]).permute(1, 2, 0)

    # -- encoding ---------------------------------------------------------------------------
    def encode(self, images: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor,
               mask: torch.Tensor | None = None, proprio: torch.Tensor | None = None) -> Latent:
        """uint8 or float images (B, V, H, W, 3) with their cameras (and, for a model with ``proprio``,
        the steps' proprioception (B, P)) → the steps' :class:`Latent`."""
        imgs = images.permute(0, 1, 4, 2, 3)
        imgs = imgs.float() / 255.0 if imgs.dtype == torch.uint8 else imgs
        H, W = imgs.shape[-2:]
        if mask is None:
            mask = torch.ones(images.shape[:2], dtype=torch.bool, device=images.device)
        c2w, K = c2w.float(), K.float()
        z = self.encoder(imgs, camera_features(c2w, K, H, W), mask, proprio)
        pixels = None
        if self.pixel_cnn is not None:
            pixels = scatter_views(self.pixel_cnn(imgs[mask] - 0.5), mask)
        return Latent(self.planes(z), pixels, torch.linalg.inv(c2w), K, mask, (H, W))

    # -- rendering ---------------------------------------------------------------------------
    # A ray crosses the room, then (maybe) the workspace box, then the room again. The room's
    # density is zero inside the box, so the three segments composite in order without sorting:
    # C = C_pre + T_pre · (C_box + T_box · C_post). The room segments do not depend on the state.
    @staticmethod
    def _segment(t: torch.Tensor, sigma: torch.Tensor, rgb: torch.Tensor, end: torch.Tensor):
        """Colour, transmittance and Σ wᵢtᵢ (the expected ray distance's share) through one segment
        sampled at t (…, S) and ending at ``end``."""
        delta = torch.cat([t[..., 1:] - t[..., :-1], end[..., None] - t[..., -1:]], -1).clamp(min=0)
        alpha = 1.0 - torch.exp(-sigma * delta)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], -1), -1)
        w = alpha * trans[..., :-1]
        return (w[..., None] * rgb).sum(-2), trans[..., -1], (w * t).sum(-1)

    def _room(self, o, d, near, far, jitter):
        t = stratified(near, far, self.cfg.room_samples, jitter)
        x = o[..., None, :] + d[..., None, :] * t[..., None]
        B, R = o.shape[:2]
        sigma, rgb = self.room_field(x.reshape(B, -1, 3))
        return self._segment(t, sigma.view(B, R, -1), rgb.view(B, R, -1, 3), far)

    def room_segments(self, o: torch.Tensor, d: torch.Tensor, jitter: bool = False) -> dict:
        """The state-independent parts of rays o, d (B, R, 3); reusable for every state."""
        w_near, w_far = ray_box(o, d, self.cfg.workspace)
        r_near, r_far = ray_box(o, d, self.cfg.room)
        hit = w_far > w_near
        pre_end = torch.where(hit, w_near, r_far)
        post_start = torch.where(hit, w_far, r_far)
        c_pre, t_pre, d_pre = self._room(o, d, r_near, pre_end, jitter)
        c_post, t_post, d_post = self._room(o, d, post_start, r_far, jitter)
        c_post = c_post + t_post[..., None] * torch.sigmoid(self.beyond)
        return {"hit": hit, "near": w_near, "far": torch.where(hit, w_far, w_near), "c_pre": c_pre, "t_pre": t_pre,
                "c_post": c_post, "d_pre": d_pre, "d_post": d_post + t_post * r_far}

    @staticmethod
    def pre_box_opacity(room: dict) -> torch.Tensor:
        """Mean opacity of the room between the camera and the workspace box, over the rays of
        :meth:`room_segments` that enter the box (a training penalty: nothing static stands there)."""
        hit = room["hit"]
        return ((1 - room["t_pre"]) * hit).sum() / hit.sum()  # masked, not indexed: no device sync

    @torch.no_grad()
    def occupancy(self, latent: Latent, res: int = 32, threshold: float = 2.0,
                  coarse: float | None = 0.125) -> torch.Tensor:
        """(B, res, res, res) bool: cells of the workspace box where the field may have density.

        A cell is kept where the density exceeds ``threshold`` at any of its eight corners; rendering
        then skips the MLP in the other cells. The corners are evaluated coarse to fine: first every
        second one (the corners of a grid of res/2 cells), then the others only inside the coarse cells
        with a corner above ``coarse · threshold`` (None: every corner, exactly). On the 16-episode Door
        NeRF this keeps 10-13% of the cells; the coarse-to-fine grid misses 28 of ~105k occupied cells
        over 33 held-out steps, changes eval-nerf's PSNR by at most 0.001 dB per viewpoint, and takes
        54 ms instead of 90: one view renders 1.20x faster, 22 views 1.01x.
        """
        B, n = latent.planes.shape[0], res + 1
        c = torch.arange(n, dtype=torch.float32, device=latent.planes.device) / res
        grid = torch.stack(torch.meshgrid(c, c, c, indexing="ij"), -1)
        x = torch.minimum(self.workspace_lo + grid * (self.workspace_hi - self.workspace_lo), self.workspace_hi)

        def density(points: torch.Tensor) -> torch.Tensor:  # (P, 3) → (B, P)
            return self.workspace_density(latent, points.reshape(1, -1, 3).expand(B, -1, -1))[1]

        if coarse is None:
            sigma = density(x).view(B, n, n, n)
        else:
            if res % 2:
                raise ValueError(f"a coarse-to-fine occupancy grid needs an even res, got {res}")
            sigma = x.new_zeros(B, n, n, n)  # corners never evaluated count as empty
            sigma[:, ::2, ::2, ::2] = density(x[::2, ::2, ::2]).view(B, res // 2 + 1, res // 2 + 1, res // 2 + 1)
            maybe = F.max_pool3d((sigma[:, None, ::2, ::2, ::2] > coarse * threshold).float(), 2, 1)
            cells = F.interpolate(maybe, scale_factor=2.0, mode="nearest")  # each coarse cell's 8 fine cells
            need = F.max_pool3d(F.pad(cells, (1,) * 6), 2, 1)[:, 0] > 0  # the corners of those fine cells
            need[:, ::2, ::2, ::2] = False
            idx = need.any(0).view(-1).nonzero()[:, 0]
            if len(idx):
                sigma.view(B, -1)[:, idx] = density(x.view(-1, 3)[idx])
        return F.max_pool3d((sigma > threshold).float()[:, None], 2, 1)[:, 0] > 0

    def render(self, latent: Latent, o: torch.Tensor, d: torch.Tensor, jitter: bool = False,
               occupancy: torch.Tensor | None = None, room: dict | None = None, depth: bool = False,
               samples: int | None = None):
        """Colours (B, R, 3) of rays o, d (B, R, 3) through the scenes that ``latent`` encodes.

        ``room``: this ray batch's :meth:`room_segments`, if cached. ``occupancy``: one step's
        :meth:`occupancy` grid (B = 1): skip the MLP in its empty cells (inference). ``depth``: also
        return the expected distance along each ray (B, R), Σ wᵢtᵢ over all samples (rays that leave
        the room count as ending where they leave it). ``samples``: workspace samples per ray (default: the
        count it trains with, ``cfg.workspace_samples``).
        """
        room = self.room_segments(o, d, jitter) if room is None else room
        B, R = o.shape[:2]
        t = stratified(room["near"], room["far"], samples or self.cfg.workspace_samples, jitter)
        if occupancy is None:
            x = (o[..., None, :] + d[..., None, :] * t[..., None]).reshape(B, -1, 3)
            sigma, rgb = self.workspace_field(latent, x, d[..., None, :].expand(B, R, t.shape[-1], 3).reshape(B, -1, 3))
        else:
            sigma, rgb = self._occupied_field(latent, occupancy, o, d, t, room["hit"])
        c_box, t_box, d_box = self._segment(t, sigma.view(B, R, -1) * room["hit"][..., None], rgb.view(B, R, -1, 3),
                                            room["far"])
        colour = room["c_pre"] + room["t_pre"][..., None] * (c_box + t_box[..., None] * room["c_post"])
        if not depth:
            return colour
        return colour, room["d_pre"] + room["t_pre"] * (d_box + t_box * room["d_post"])

    @property
    def inference_samples(self) -> int:
        """Workspace samples per ray when imagining (see ``RENDER_SAMPLES_FACTOR``)."""
        return round(RENDER_SAMPLES_FACTOR * self.cfg.workspace_samples)

    @torch.no_grad()
    def render_views(self, latent: Latent, o: torch.Tensor, d: torch.Tensor, room: dict,
                     chunk: int = RENDER_CHUNK, samples: int | None = None) -> torch.Tensor:
        """Colours (B, R, 3) of rays o, d (1, R, 3) shared by every step of ``latent`` (inference: empty
        cells skipped, ``samples`` workspace samples per ray, default :attr:`inference_samples`);
        ``room``: the rays' :meth:`room_segments`. One step and ``chunk`` rays per pass,
        whatever B, so that a pass's tensors stay small: under glibc malloc (the agent's training loop)
        passes of 16,384 rays of every step ran 1.4x slower, from page faults; under jemalloc, as fast."""
        out = []
        for b in range(latent.planes.shape[0]):
            step = latent.select(b)
            occ = self.occupancy(step)
            for i in range(0, o.shape[1], chunk):
                c = slice(i, i + chunk)
                segs = {k: v[:, c] for k, v in room.items()}
                out.append(self.render(step, o[:, c], d[:, c], occupancy=occ, room=segs,
                                       samples=samples or self.inference_samples))
        return torch.cat(out, 1).view(latent.planes.shape[0], o.shape[1], 3)

    def _occupied_field(self, latent: Latent, occupancy: torch.Tensor, o, d, t, hit):
        """σ (1, R·S) and rgb (1, R·S, 3) at samples t (1, R, S) of rays o, d (1, R, 3) through one step's
        scene: the MLP runs only on samples in occupied cells of rays that enter the box, zero elsewhere."""
        if o.shape[0] != 1:
            raise ValueError(f"an occupancy grid renders one step at a time, got {o.shape[0]}")
        R, S = t.shape[1:]
        res = occupancy.shape[-1]
        scale = res / (self.workspace_hi - self.workspace_lo)
        cell = torch.addcmul(((o[0] - self.workspace_lo) * scale)[:, None], (d[0] * scale)[:, None], t[0, ..., None])
        keep = occupancy.reshape(-1)[cell_index(cell, res)] & hit[0, :, None]
        idx = keep.view(-1).nonzero()[:, 0]
        sigma, rgb = o.new_zeros(R * S), o.new_zeros(R * S, 3)
        if len(idx):
            ray = idx // S
            dirs = d[0, ray]
            s, c = self.workspace_field(latent, (o[0, ray] + dirs * t.reshape(-1)[idx, None])[None], dirs[None])
            sigma[idx], rgb[idx] = s[0], c[0]
        return sigma[None], rgb[None]

    def _full_field(self, latent: Latent, x, d):
        B, R, S = x.shape[:3]
        s_w, c_w = self.workspace_field(latent, x.reshape(B, -1, 3), d[..., None, :].expand_as(x).reshape(B, -1, 3))
        s_r, c_r = self.room_field(x.reshape(B, -1, 3))
        x = x.reshape(B, -1, 3)
        inside = ((x >= self.workspace_lo) & (x <= self.workspace_hi)).all(-1)  # the fields never overlap
        sigma = torch.where(inside, s_w, s_r)
        rgb = torch.where(inside[..., None], c_w, c_r)
        return sigma.view(B, R, S), rgb.view(B, R, S, 3)

    def render_naive(self, latent: Latent, o, d, coarse: int = 64, fine: int = 128) -> torch.Tensor:
        """The textbook renderer of the same field: 64 stratified + 128 importance samples along the
        whole ray, the network evaluated at every sample."""
        near, far = ray_box(o, d, self.cfg.room)
        t_c = stratified(near, far, coarse, jitter=False)
        x = o[..., None, :] + d[..., None, :] * t_c[..., None]
        sigma, rgb = self._full_field(latent, x, d)
        delta = torch.cat([t_c[..., 1:] - t_c[..., :-1], far[..., None] - t_c[..., -1:]], -1)
        alpha = 1.0 - torch.exp(-sigma * delta)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1 - alpha + 1e-10], -1), -1)
        weights = alpha * trans[..., :-1]
        # Inverse-CDF sampling of the coarse weights.
        pdf = weights + 1e-5
        cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf / pdf.sum(-1, keepdim=True), -1)], -1)
        edges = torch.cat([t_c, far[..., None]], -1)
        u = ((torch.arange(fine, dtype=o.dtype, device=o.device) + 0.5) / fine).expand(*cdf.shape[:-1], fine)
        idx = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True).clamp(1, cdf.shape[-1] - 1)
        c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
        b0, b1 = edges.gather(-1, idx - 1), edges.gather(-1, idx)
        t_f = b0 + (u - c0) / (c1 - c0).clamp(min=1e-6) * (b1 - b0)
        t = torch.cat([t_c, t_f], -1).sort(-1).values
        x = o[..., None, :] + d[..., None, :] * t[..., None]
        sigma, rgb = self._full_field(latent, x, d)
        color, trans, _ = self._segment(t, sigma, rgb, far)
        return color + trans[..., None] * torch.sigmoid(self.beyond)


def to_uint8(colours: torch.Tensor) -> torch.Tensor:
    """Rendered colours in [0, 1] (any shape) as the uint8 images a synthesizer returns (rounded)."""
    return (colours.clamp(0, 1) * 255 + 0.5).to(torch.uint8)


def full_image_rays(c2w: torch.Tensor, K: torch.Tensor, height: int, width: int):
    """Rays through every pixel of each camera: c2w (N, 4, 4), K (N, 3, 3) → o, d (N, H·W, 3)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=c2w.dtype) + 0.5, torch.arange(width, dtype=c2w.dtype) + 0.5,
                          indexing="ij")
    u, v = u.reshape(1, -1).to(c2w.device), v.reshape(1, -1).to(c2w.device)
    return rays_through(c2w, K, u.expand(c2w.shape[0], -1), v.expand(c2w.shape[0], -1))


@dataclass
class NerfCheckpoint:
    """Everything a trained NeRF needs at run time, saved beside its weights."""

    config: NerfConfig
    image_size: int
    task: str
    viewpoints: list[Viewpoint]  # the training viewpoints (named cameras resolved via c2w/K below)
    c2w: np.ndarray  # (V, 4, 4)
    K: np.ndarray  # (V, 3, 3)
    mean_images: np.ndarray  # (V, H, W, 3) uint8, the mean training image per viewpoint
    extra: dict = field(default_factory=dict)
    proprio_dim: int = 0  # the proprio vector's size, for a model with config.proprio

    def to_dict(self) -> dict:
        d = asdict(self)
        d["config"] = asdict(self.config)
        return d

    @staticmethod
    def from_dict(d: dict) -> NerfCheckpoint:
        cfg = NerfConfig(**{k: tuple(map(tuple, v)) if k in ("workspace", "room") else
                            tuple(v) if isinstance(v, list) else v for k, v in d["config"].items()})
        vps = [Viewpoint(**{**v, "lookat": tuple(v["lookat"])}) for v in d["viewpoints"]]
        return NerfCheckpoint(cfg, d["image_size"], d["task"], vps, d["c2w"], d["K"], d["mean_images"],
                              d.get("extra", {}), d.get("proprio_dim", 0))


def load_model(path: str | Path, device: torch.device | str = "cpu") -> tuple[ViewNeRF, NerfCheckpoint]:
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such NeRF checkpoint")
    try:
        blob = torch.load(path, map_location=device, weights_only=False)
        meta = NerfCheckpoint.from_dict(blob["meta"])
    except Exception as e:
        raise UserError(f"{path}: not a readable viewimag NeRF checkpoint ({type(e).__name__}: {e})") from None
    model = ViewNeRF(meta.config, meta.image_size, meta.proprio_dim).to(device)
    try:
        model.load_state_dict(blob["model"])
    except RuntimeError as e:
        detail = next((line.strip() for line in str(e).splitlines()[1:] if line.strip()), str(e))
        detail = detail if len(detail) <= 160 else detail[:157] + "..."
        raise UserError(f"{path}: weights do not fit this architecture ({detail}); a NeRF trained by another "
                        "version of viewimag must be retrained") from None
    model.eval()
    return model, meta


@register("nerf")
class NerfSynthesizer(Synthesizer):
    """Imagines views with a trained :class:`ViewNeRF` (``config.checkpoint``)."""

    option_names = ("precision", "samples", "chunk")

    def __init__(self, config, device="cpu"):
        super().__init__(config, device)
        if not config.checkpoint:
            raise UserError("the nerf synthesizer needs a checkpoint (synthesis.checkpoint=PATH)")
        self.precision = resolve_precision(str(config.options.get("precision", "auto")), self.device,
                                           "synthesis.options.precision")
        self.model, self.meta = load_model(config.checkpoint, self.device)
        self.samples = self._int_option("samples", self.model.inference_samples, 2, "workspace samples per ray")
        self.chunk = self._int_option("chunk", RENDER_CHUNK, 1, "rays of one step per inference pass")
        self._known = {v.name: (c, k) for v, c, k in zip(self.meta.viewpoints, self.meta.c2w, self.meta.K,
                                                       strict=True)}
        self._rays: dict[Viewpoint, tuple] = {}  # viewpoint → its rays and their room segments (see rays)

    def _int_option(self, name: str, default: int, minimum: int, what: str) -> int:
        value = self.config.options.get(name, default)
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            raise UserError(f"synthesis.options.{name}={value!r}: {what}, an integer >= {minimum}")
        return value

    def check(self, task: str, targets: list[Viewpoint]) -> None:
        path = self.config.checkpoint
        if self.meta.task != task:
            raise UserError(f"{path}: the NeRF was trained on {self.meta.task}, not {task}")
        trained = {v.name for v in self.meta.viewpoints}
        missing = [v.name for v in targets if v.name not in trained]
        if missing:
            raise UserError(f"{path}: the NeRF was not trained on the candidate viewpoints {', '.join(missing[:5])}"
                            f"{' ...' if len(missing) > 5 else ''} (it knows {len(trained)} views)")

    def target_cameras(self, targets: list[Viewpoint]) -> tuple[torch.Tensor, torch.Tensor]:
        size = self.meta.image_size
        c2w, K = [], []
        for vp in targets:
            if vp.is_free:
                self._check_range(vp)
                c2w.append(free_c2w(vp.lookat, vp.distance, vp.azimuth, vp.elevation))
                K.append(intrinsics(vp.fovy, size, size))
            elif vp.name in self._known:
                c2w.append(self._known[vp.name][0])
                K.append(self._known[vp.name][1])
            else:
                raise UserError(f"camera '{vp.camera}' was not among the NeRF's training views; "
                                "give free viewpoints or named cameras it was trained on")
        as_t = lambda a: torch.tensor(np.array(a), dtype=torch.float32, device=self.device)  # noqa: E731
        return as_t(c2w), as_t(K)

    def _check_range(self, vp: Viewpoint) -> None:
        free = [v for v in self.meta.viewpoints if v.is_free]
        if not free:
            return
        dist = [v.distance for v in free]
        elev = [v.elevation for v in free]
        lo, hi = self.meta.config.workspace
        inside = all(lo[i] <= vp.lookat[i] <= hi[i] for i in range(3))
        if not (min(dist) * 0.8 <= vp.distance <= max(dist) * 1.25 and min(elev) - 10 <= vp.elevation <= max(elev) + 10
                and inside):
            warnings.warn(f"viewpoint '{vp.name}' lies outside the range the NeRF was trained on "
                          f"(distance {min(dist):.2f}-{max(dist):.2f}, elevation {min(elev):.0f}-{max(elev):.0f}); "
                          "expect a poor image", stacklevel=3)

    @torch.no_grad()
    def synthesize(self, scene: Scene, targets: list[Viewpoint]) -> torch.Tensor:
        size = self.meta.image_size
        if tuple(scene.images.shape[2:4]) != (size, size):
            raise ValueError(f"the NeRF was trained on {size}x{size} images, got {tuple(scene.images.shape[2:4])}")
        o, d, room = self.rays(targets)
        with autocast(self.device, self.precision):
            latent = self.model.encode(scene.images.to(self.device), scene.c2w.to(self.device),
                                       scene.K.to(self.device), None,
                                       None if scene.proprio is None else scene.proprio.to(self.device))
            colours = self.model.render_views(latent, o, d, room, self.chunk, self.samples)
        B, N = latent.planes.shape[0], len(targets)
        return to_uint8(colours.view(B, N, size, size, 3))

    def rays(self, targets: list[Viewpoint]):
        """Rays through every pixel of the targets (1, N·H·W, 3) and their room segments. Both depend on
        the viewpoint alone: each is computed once (the agent asks for one view per step, a different
        one each time, and for all N of the candidate set) and kept for up to ``RAY_CACHE`` viewpoints."""
        new = [vp for vp in dict.fromkeys(targets) if vp not in self._rays]
        if new:
            size = self.meta.image_size
            c2w, K = self.target_cameras(new)
            o, d = full_image_rays(c2w, K, size, size)
            segs = self.model.room_segments(o, d)
            for i, vp in enumerate(new):
                self._rays[vp] = (o[i:i + 1], d[i:i + 1], {k: v[i:i + 1] for k, v in segs.items()})
        parts = [self._rays[vp] for vp in targets]
        for vp in list(self._rays)[:max(0, len(self._rays) - RAY_CACHE)]:  # the first computed go first
            del self._rays[vp]
        if len(parts) == 1:
            return parts[0]
        return (torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1),
                {k: torch.cat([p[2][k] for p in parts], 1) for k in parts[0][2]})
