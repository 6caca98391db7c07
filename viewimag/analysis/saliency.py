"""Saliency of the actor's output with respect to each input view (the paper's Figure 2, right).

The actor's output at step t is a function of that step's views, with the RSSM prior fixed (the
state before the step's observation): f(o) = ||tanh μ(posterior mean(prior_t, embed(o)))||². Two
methods, both from Captum: gradient saliency |∂f/∂o| and occlusion (the change of f when an
8×8 patch of a view is greyed out). Maps are summed over colour channels and normalised per
step over all its views, so that the views of a step compare.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from viewimag.plotting import pyplot, save


class ActorOutput(torch.nn.Module):
    """f(views) for a batch of steps: images (B, V, H, W, 3) as floats in [0, 255]."""

    def __init__(self, agent, prior, c2w: torch.Tensor):
        super().__init__()
        self.agent, self.prior, self.c2w = agent, prior, c2w

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        wm = self.agent.wm
        state = wm.rssm.posterior(self.prior, wm.embed(images, self.c2w))
        feat = torch.cat([state.mean, state.deter], -1)  # the posterior mean: f must not be random
        return (self.agent.ac.actor(feat).mode() ** 2).sum(-1)


def saliency_maps(agent, prior, images: np.ndarray, c2w: np.ndarray, method: str = "gradient") -> np.ndarray:
    """Maps (B, V, H, W) >= 0 for steps with views ``images`` (B, V, H, W, 3) uint8 seen from ``c2w``."""
    from captum.attr import Occlusion, Saliency

    f = ActorOutput(agent, prior, torch.as_tensor(c2w, device=agent.device).float())
    x = torch.as_tensor(images, device=agent.device).float().requires_grad_()
    if method == "gradient":
        attr = Saliency(f).attribute(x, abs=True)
    elif method == "occlusion":
        attr = Occlusion(f).attribute(x, sliding_window_shapes=(1, 8, 8, 3), strides=(1, 4, 4, 3),
                                      baselines=127.5).abs()
    else:
        raise ValueError(f"unknown saliency method '{method}'")
    maps = attr.sum(-1).detach().cpu().numpy()
    peak = maps.reshape(maps.shape[0], -1).max(-1)[:, None, None, None]  # per step, over its views
    return maps / np.where(peak > 0, peak, 1)


def overlay(image: np.ndarray, sal: np.ndarray) -> np.ndarray:
    """The frame darkened, with the saliency in red on top."""
    out = image.astype(np.float32) * 0.45
    out[..., 0] += 255 * 0.55 * sal
    return out.clip(0, 255).astype(np.uint8)


def saliency_figure(panels: list[dict], out: str | Path, title: str = "") -> Path:
    """``panels``: per run ``name``, ``labels`` (V view names), ``steps``, ``images`` (S, V, H, W, 3),
    ``maps`` {method: (S, V, H, W)}. Runs side by side, steps in rows, views x methods in columns."""
    plt = pyplot()
    methods = list(panels[0]["maps"])
    cols = [(p, v, m) for p in panels for v in range(len(p["labels"])) for m in methods]
    rows = len(panels[0]["steps"])
    fig, axes = plt.subplots(rows, len(cols), figsize=(1.6 * len(cols), 1.75 * rows), squeeze=False)
    for c, (p, v, m) in enumerate(cols):
        for r in range(rows):
            ax = axes[r, c]
            ax.imshow(overlay(p["images"][r, v], p["maps"][m][r, v]))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{p['name']}\n{p['labels'][v]}, {m}", fontsize=6)
            if c == 0:
                ax.set_ylabel(f"t={p['steps'][r]}", fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return save(fig, out)


def run_panel(run: str | Path, seed: int, states: int) -> dict:
    """One run's panel of :func:`saliency_figure`: both maps of ``states`` steps, evenly spaced, of a greedy
    episode of its agent (the analysis episode ``seed``)."""
    from viewimag.envs.tasks import resolve_views
    from viewimag.run.checkpoint import greedy_episode

    agent, imaginer, cfg, episode, _ = greedy_episode(run, seed)
    T = len(episode["reward"])
    steps = [int(t) for t in np.linspace(1, T - 1, states).round()]
    prior = agent.step_priors(episode, steps)
    labels = [v.name for v in resolve_views(cfg.env.views, cfg.env.task)]
    if imaginer is not None:
        labels.append("imagined")
    maps = {m: saliency_maps(agent, prior, episode["images"][steps], episode["c2w"][steps], m)
            for m in ("gradient", "occlusion")}
    path = Path(run).resolve()
    name = f"{path.parent.name}/{path.name}" if path.name.startswith("seed") else path.name  # <preset>/seed<k>
    return {"name": name, "labels": labels, "steps": steps, "images": episode["images"][steps], "maps": maps}


# The command line: ``viewimag saliency``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="training run directory (e.g. vi-learn-3)")
    p.add_argument("--baseline", help="a baseline run shown beside it (e.g. single-front)")
    p.add_argument("--states", type=int, default=3, help="steps of a test episode shown")
    p.add_argument("--seed", type=int, default=0, help="which test episode")
    p.add_argument("--out", help=".png or .pdf (default: <run>/saliency.png)")


def main(args: argparse.Namespace) -> None:
    panels = [run_panel(run, args.seed, args.states) for run in (args.baseline, args.run) if run]
    out = args.out or Path(args.run) / "saliency.png"
    print(saliency_figure(panels, out, "saliency of the actor's output (red) on each input view"))
