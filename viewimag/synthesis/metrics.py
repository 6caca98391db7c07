"""Image-quality measures of imagined views: PSNR (overall and over moving pixels) and SSIM."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def psnr(pred: torch.Tensor, true: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR (dB) of images in [0, 1] (…, H, W, 3), over the pixels of ``mask`` (…, H, W) if given."""
    err = (pred - true).pow(2).mean(-1)
    mse = err[mask].mean() if mask is not None else err.mean()
    return float(-10 * torch.log10(mse.clamp(min=1e-10)))


def ssim(pred: torch.Tensor, true: torch.Tensor) -> float:
    """Mean SSIM (Gaussian window 11, σ 1.5; Wang et al. 2004) of images (N, H, W, 3) in [0, 1]."""
    g = torch.exp(-((torch.arange(11, dtype=torch.float32) - 5) ** 2) / (2 * 1.5**2))
    g = g / g.sum()
    rows, cols = g.view(1, 1, 11, 1).expand(3, 1, 11, 1), g.view(1, 1, 1, 11).expand(3, 1, 1, 11)
    x, y = pred.permute(0, 3, 1, 2).float(), true.permute(0, 3, 1, 2).float()

    def blur(t):  # the 2-D Gaussian is separable: a column pass then a row pass
        return F.conv2d(F.conv2d(F.pad(t, (5, 5, 5, 5), mode="reflect"), rows, groups=3), cols, groups=3)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s.mean())


def moving_mask(true: torch.Tensor, mean: torch.Tensor, threshold: float = 0.05) -> torch.Tensor:
    """Pixels where the true image (…, H, W, 3) in [0, 1] differs from its viewpoint's mean image."""
    return (true - mean).abs().amax(-1) > threshold


def moving_gain(pred: torch.Tensor, true: torch.Tensor, mean: torch.Tensor) -> float | None:
    """Moving-pixel PSNR of ``pred`` minus that of the viewpoint's mean image (dB), over images (N, H, W, 3)
    in [0, 1]; None where nothing moves."""
    mask = moving_mask(true, mean.expand_as(true))
    return psnr(pred, true, mask) - psnr(mean.expand_as(true), true, mask) if bool(mask.any()) else None
