"""A labelled picture of every viewpoint of a set, for one state."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def views_figure(images: np.ndarray, names: list[str], out: str | Path, title: str = "") -> Path:
    """Save a grid of images (V, H, W, 3) with one label per view; PNG or PDF by suffix."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    cols = min(n, 6)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.0 * cols, 2.15 * rows + (0.3 if title else 0)), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, img, name in zip(axes.flat, images, names, strict=False):  # the grid may have spare cells
        ax.imshow(img, interpolation="nearest")
        ax.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
