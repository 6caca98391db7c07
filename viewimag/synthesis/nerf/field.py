"""The field: decoder f(z, x, d) → (c, σ) of the paper's Appendix B and the static room.

z is decoded once per time step into three axis-aligned feature planes over the workspace box (a
tri-plane); a point's features are read from the planes, and (optionally, ``pixel_channels``) from the
input views' full-resolution U-Net feature maps where the point projects, with its depth in that camera;
a small MLP with positional encodings of x and d gives colour and density. The static room (floor,
walls, robot pedestal) is a learned dense grid that does not depend on z. Under bf16 autocast the
networks run in bf16, the projection onto the input views and the densities in fp32.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from viewimag.errors import UserError
from viewimag.synthesis.nerf.config import NerfConfig
from viewimag.synthesis.nerf.encoder import Encoder, PixelEncoder, camera_features, scatter_views

ROOM_SPLIT = 16384  # room-grid points per thread on a CPU (see NerfField.room_field)
# oneDNN, which runs the CPU's bf16 matrix products, builds and caches a kernel for every new row count:
# the MLP's varying count of occupied samples cost a build per call and a few MB of cache per count.
# Counts padded to a multiple of ROW_QUANTUM keep the shapes few; rows do not interact, so the rows
# kept are the same numbers.
ROW_QUANTUM = 2048


def positional_encoding(x: torch.Tensor, freqs: int) -> torch.Tensor:
    scales = 2.0 ** torch.arange(freqs, device=x.device, dtype=x.dtype) * math.pi
    xs = (x[..., None] * scales).flatten(-2)
    return torch.cat([x, torch.sin(xs), torch.cos(xs)], -1)


def padded_index(idx: torch.Tensor) -> torch.Tensor:
    """Indices ``idx`` (n,) followed by zeros (a valid index) up to a multiple of ``ROW_QUANTUM``."""
    return F.pad(idx, (0, -len(idx) % ROW_QUANTUM))


def cell_index(cell: torch.Tensor, res: int) -> torch.Tensor:
    """Flat indices (...) into a res³ grid of continuous cell coordinates (..., 3), clamped to the grid.
    Integer arithmetic: a matmul would run in bf16 under autocast, which holds integers exactly only up
    to 256 and would send most points to a neighbouring cell, the top ones past the grid."""
    c = cell.floor().clamp_(0, res - 1).long()
    return (c[..., 0] * res + c[..., 1]) * res + c[..., 2]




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




class NerfField(nn.Module):
    """The encoder, the tri-plane decoder and the fields a step's :class:`Latent` conditions, and the room grid."""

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

    @torch.no_grad()
    def occupancy(self, latent: Latent, res: int = 32, threshold: float = 2.0,
                  coarse: float | None = 0.5) -> torch.Tensor:
        """(B, res, res, res) bool: cells of the workspace box where the field may have density.

        A cell is kept where the density exceeds ``threshold`` at any of its eight corners; rendering
        then skips the MLP in the other cells. The corners are evaluated coarse to fine: first every
        second one (the corners of a grid of res/2 cells), then the others only inside the coarse cells
        with a corner above ``coarse · threshold`` (None: every corner, exactly); what the coarse pass misses
        and saves: docs/view-synthesis-experiments.md.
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
                sigma.view(B, -1)[:, idx] = density(x.view(-1, 3)[padded_index(idx)])[:, :len(idx)]
        return F.max_pool3d((sigma > threshold).float()[:, None], 2, 1)[:, 0] > 0

