"""A labelled picture of every viewpoint of a set, for one state."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from viewimag.config import add_flags, from_args
from viewimag.envs.tasks import EnvConfig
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


# The command line: ``viewimag views``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_flags(p.add_argument_group("environment"), EnvConfig)
    p.add_argument("--out", required=True, help="output .png or .pdf")
    p.add_argument("--seed", type=int, default=0, help="reset seed of the state shown")
    p.add_argument("--data", help="show a step of this dataset instead of a fresh reset")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--step", type=int, default=0, help="agent step of the episode (default: 0)")


def main(args: argparse.Namespace) -> None:
    env_cfg = None
    if not args.data:
        env_cfg = from_args(EnvConfig, args, views="22")
        env_cfg.validate()
    print(views_report(args.out, data=args.data, episode=args.episode, step=args.step, env_cfg=env_cfg, seed=args.seed))
