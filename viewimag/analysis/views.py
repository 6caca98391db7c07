"""A labelled picture of every viewpoint of a set, for one state."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from viewimag.errors import UserError
from viewimag.plotting import pyplot, save


def views_figure(images: np.ndarray, names: list[str], out: str | Path, title: str = "") -> Path:
    """Save a grid of images (V, H, W, 3) with one label per view; PNG or PDF by suffix."""
    plt = pyplot()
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
    return save(fig, out)


def true_vs_imagined_figure(rows: list[tuple[str, np.ndarray, np.ndarray]], names: list[str], out: str | Path,
                            title: str = "") -> Path:
    """The paper's Figure 2 (left): for each sequence, true views on top and imagined views below.

    ``rows``: (label, true (N, H, W, 3), imagined (N, H, W, 3)) per sequence; ``names``: the N viewpoints.
    """
    plt = pyplot()
    n = len(names)
    fig, axes = plt.subplots(2 * len(rows), n, figsize=(1.9 * n + 0.8, 2.0 * 2 * len(rows)), squeeze=False)
    for r, (label, true, imagined) in enumerate(rows):
        for c in range(n):
            for k, (img, kind) in enumerate(((true, "true"), (imagined, "imagined"))):
                ax = axes[2 * r + k, c]
                ax.imshow(img[c], interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                if r == 0 and k == 0:
                    ax.set_title(names[c], fontsize=9)
                if c == 0:
                    ax.set_ylabel(f"{label}\n{kind}", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save(fig, out)


def step_scene(group, t: int, real: int):
    """The :class:`Scene` of recorded step ``t`` of a dataset episode (``data.group(e)``) seen from view ``real``
    alone: its image and camera, the simulator state and the proprioception."""
    import torch

    from viewimag.synthesis.base import Scene

    return Scene(torch.from_numpy(group["images"][t:t + 1, real:real + 1]),
                 torch.from_numpy(group["c2w"][()][None, real:real + 1]).float(),
                 torch.from_numpy(group["intrinsics"][()][None, real:real + 1]).float(), group["states"][t:t + 1],
                 [str(group.attrs["model_xml"])], torch.from_numpy(group["proprio"][t:t + 1]))


def imagined_rows(synth, data, real: int, picks: list[int],
                  episodes: int = 2) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, true images, imagined images) of the middle step of the first ``episodes`` episodes of a
    dataset: the views ``picks`` imagined by ``synth`` from view ``real`` of that step (its camera,
    state and proprioception), beside the recorded ones."""
    rows = []
    for e in range(min(episodes, len(data))):
        g = data.group(e)
        t = g["images"].shape[0] // 2
        imagined = synth.synthesize(step_scene(g, t, real), [data.viewpoints[i] for i in picks])[0].cpu().numpy()
        step = int(g["frames"][t]) if "frames" in g else t  # data collected --every k labels agent steps
        rows.append((f"sequence {e + 1}, step {step}", g["images"][t][picks], imagined))  # picks in any order
    return rows


def views_report(out: str | Path, data: str | None = None, episode: int = 0, step: int = 0, env_cfg=None,
                 seed: int = 0) -> Path:
    """``views_figure`` of one recorded step of a dataset (``data``, ``episode``, ``step``), or of every viewpoint of
    ``env_cfg`` at the reset state of ``seed``."""
    if data:
        from viewimag.envs.dataset import MultiViewDataset

        with MultiViewDataset(data) as d:
            if not 0 <= episode < len(d):
                raise UserError(f"{data}: episode {episode} out of range (0..{len(d) - 1})")
            frame, names = d.group(episode)["images"][d.row(episode, step)], d.viewpoint_names
            title = f"{d.task}: {data}, episode {episode}, step {step}"
    else:
        from viewimag.envs.tasks import ViewEnv

        env = ViewEnv(env_cfg)
        try:
            obs, _ = env.reset(seed=seed)
            frame, names = obs["images"], [vp.name for vp in env.viewpoints]
        finally:
            env.close()
        title = f"{env_cfg.task}: viewpoint set '{env_cfg.views}', reset seed {seed}"
    return views_figure(frame, names, out, title)
