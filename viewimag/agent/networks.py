"""The networks of DreamerV1 (Hafner et al. 2020), with a viewpoint input on every image.

Each view is encoded by one shared CNN; its camera pose (the top 3x4 of its camera-to-world
matrix) is projected to the CNN's feature size and added, so the model knows where a view was
taken from; the per-view embeddings are concatenated (one slot per view of the configuration).
The decoder is shared too: it reconstructs a view from the latent feature and that view's pose.
Optionally (``film``) the pose also scales and shifts every layer's channels, in the encoder, the decoder or both
(FiLM): a multiplicative path for how a view's appearance depends on where it is seen from.
"""

from __future__ import annotations

import torch
from torch import nn

POSE_DIM = 12  # c2w[:3, :4], flattened


def pose_features(c2w: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) camera-to-world matrices -> (..., 12) encoder/decoder inputs."""
    return c2w[..., :3, :4].flatten(-2)


ACTIVATIONS = {"elu": nn.ELU, "silu": nn.SiLU}


def mlp(inp: int, out: int, layers: int, units: int, act: str = "elu", norm: bool = False,
        zero_out: bool = False) -> nn.Sequential:
    """``layers`` hidden layers of ``units`` (DreamerV1: ELU; DreamerV3: LayerNorm then SiLU), then a
    linear output, zero at initialisation with ``zero_out`` (DreamerV3's reward and value heads: the
    first predictions are 0, not noise the actor could climb)."""
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [nn.Linear(inp, units), *([nn.LayerNorm(units)] if norm else []), ACTIVATIONS[act]()]
        inp = units
    head = nn.Linear(inp, out)
    if zero_out:
        nn.init.zeros_(head.weight)
        nn.init.zeros_(head.bias)
    return nn.Sequential(*mods, head)


class PoseFiLM(nn.Module):
    """A view's pose (N, 12) -> per layer of ``channels`` a channel scale 1 + γ and shift β, each (N, C, 1, 1)
    (FiLM, Perez et al. 2018). The MLP's output starts at zero: the modulated network starts as the plain one."""

    def __init__(self, channels: list[int], units: int = 200):
        super().__init__()
        self.sizes = [c for c in channels for _ in range(2)]
        self.net = mlp(POSE_DIM, sum(self.sizes), 1, units, zero_out=True)

    def forward(self, poses: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        out = [x[..., None, None] for x in self.net(poses).split(self.sizes, -1)]
        return [(1 + out[i], out[i + 1]) for i in range(0, len(out), 2)]


def preprocess(images: torch.Tensor) -> torch.Tensor:
    """uint8 (or float, for saliency) (..., H, W, 3) in [0, 255] -> float (..., 3, H, W) in [-0.5, 0.5]."""
    x = images.permute(*range(images.ndim - 3), -1, -3, -2)
    return (x if x.is_floating_point() else x.float()) / 255.0 - 0.5


class MultiViewEncoder(nn.Module):
    """(..., V, H, W, 3) uint8 images and (..., V, 12) poses -> (..., V * 32 * depth) embedding."""

    def __init__(self, views: int, depth: int = 32, film: bool = False):
        super().__init__()
        self.views, self.view_dim = views, 32 * depth
        self.cnn = nn.Sequential(
            nn.Conv2d(3, depth, 4, 2), nn.ReLU(),
            nn.Conv2d(depth, 2 * depth, 4, 2), nn.ReLU(),
            nn.Conv2d(2 * depth, 4 * depth, 4, 2), nn.ReLU(),
            nn.Conv2d(4 * depth, 8 * depth, 4, 2), nn.ReLU(),
        )
        self.pose = nn.Linear(POSE_DIM, self.view_dim)
        self.film = PoseFiLM([depth, 2 * depth, 4 * depth, 8 * depth]) if film else None

    @property
    def out_dim(self) -> int:
        return self.views * self.view_dim

    def embed_views(self, images: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """Per-view embeddings (..., view_dim) of images (..., H, W, 3) seen from poses (..., 12)."""
        lead = images.shape[:-3]
        x = preprocess(images).reshape(-1, 3, *images.shape[-3:-1])
        if self.film is None:
            x = self.cnn(x)
        else:
            for (conv, relu), (scale, shift) in zip(zip(self.cnn[::2], self.cnn[1::2], strict=True),
                                                    self.film(poses.reshape(-1, POSE_DIM).to(x.dtype)), strict=True):
                x = relu(conv(x)) * scale + shift
        return x.reshape(*lead, self.view_dim) + self.pose(poses.to(x.dtype))

    def fuse(self, per_view: torch.Tensor) -> torch.Tensor:
        """(..., V, view_dim) -> (..., V * view_dim)."""
        if per_view.shape[-2] != self.views:
            raise ValueError(f"the encoder was built for {self.views} views per step, got {per_view.shape[-2]}")
        return per_view.flatten(-2)

    def forward(self, images: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        if images.shape[-4] != self.views:
            raise ValueError(f"the encoder was built for {self.views} views per step, got {images.shape[-4]}")
        return self.fuse(self.embed_views(images, poses))


class ViewDecoder(nn.Module):
    """Latent feature (..., F) and a view's pose (..., V, 12) -> mean image (..., V, 3, 64, 64)."""

    def __init__(self, feat_dim: int, depth: int = 32, film: bool = False):
        super().__init__()
        self.depth = depth
        self.inp = nn.Linear(feat_dim + POSE_DIM, 32 * depth)
        self.deconv = nn.Sequential(
            nn.ConvTranspose2d(32 * depth, 4 * depth, 5, 2), nn.ReLU(),
            nn.ConvTranspose2d(4 * depth, 2 * depth, 5, 2), nn.ReLU(),
            nn.ConvTranspose2d(2 * depth, depth, 6, 2), nn.ReLU(),
            nn.ConvTranspose2d(depth, 3, 6, 2),
        )
        # FiLM of the input (1 x 1) and of the three hidden layers' channels
        self.film = PoseFiLM([32 * depth, 4 * depth, 2 * depth, depth]) if film else None

    def forward(self, feat: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        V = poses.shape[-2]
        feat = feat.unsqueeze(-2).expand(*feat.shape[:-1], V, feat.shape[-1])
        x = self.inp(torch.cat([feat, poses.to(feat.dtype)], -1))
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        films = self.film(poses.reshape(-1, POSE_DIM).to(x.dtype)) if self.film is not None else None
        if films is not None:
            x = x * films[0][0][..., 0, 0] + films[0][1][..., 0, 0]
        # The first transposed convolution sees a 1x1 input: each output pixel is x times a slice of the
        # kernel, one matmul (the convolution kernels take many times longer, backward above all).
        first = self.deconv[0]
        x = (x @ first.weight.flatten(1)).view(-1, *first.weight.shape[1:]) + first.bias[:, None, None]
        if films is None:
            x = self.deconv[1:](x)
        else:
            for layer, (relu, deconv) in enumerate(zip(self.deconv[1::2], self.deconv[2::2], strict=True), 1):
                x = deconv(relu(x) * films[layer][0] + films[layer][1])
        return x.reshape(*lead, *x.shape[1:])
