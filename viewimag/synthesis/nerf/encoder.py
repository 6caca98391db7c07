"""Encoder Ω: each input view and its camera (pose and intrinsics) is embedded by a CNN and an MLP; the
embeddings are averaged over views, so any number of views (one, at run time) gives one latent z per
time step. With ``proprio`` the step's proprioception, which the environment gives beside the camera, is
embedded and added to z. The pixel encoder gives the input views' full-resolution feature maps."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from viewimag.envs.tasks import PROPRIO_POSE
from viewimag.errors import UserError
from viewimag.synthesis.nerf.config import NerfConfig


def camera_features(c2w: torch.Tensor, K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(…, 16): the camera's rotation and position, and its intrinsics relative to the image size."""
    k = torch.stack([K[..., 0, 0] / width, K[..., 1, 1] / height, K[..., 0, 2] / width, K[..., 1, 2] / height], -1)
    return torch.cat([c2w[..., :3, :4].flatten(-2), k], -1)



def scatter_views(present: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-view outputs computed on the views present (``x[mask]``) back to (B, V, …), zero elsewhere:
    the networks never run on padding."""
    return present.new_zeros(*mask.shape, *present.shape[1:]).index_put((mask,), present)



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
