"""The paper's Figure 2 (left): true views of held-out steps above the views a synthesizer imagines of them."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from viewimag.analysis.nerf_eval import add_synthesizer_arguments, load_synthesizer, open_eval_data, view_indices
from viewimag.plotting import pyplot, save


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


# The command line: ``viewimag nerf-figure``'s options and what it runs (viewimag/cli.py lists the commands).
def add_arguments(p: argparse.ArgumentParser) -> None:
    add_synthesizer_arguments(p)
    p.add_argument("--out", required=True, help=".png or .pdf")
    p.add_argument("--views", help="four viewpoint names (default: spread over the set)")


def main(args: argparse.Namespace) -> None:
    synth, meta = load_synthesizer(args)
    with open_eval_data(args.data, meta) as data:
        names = data.viewpoint_names
        (real,) = view_indices(data, [args.real_view], "--real-view")
        picks = view_indices(data, args.views.split(","), "--views") if args.views else \
            [i for i in range(len(names)) if i != real][:: max(1, (len(names) - 1) // 4)][:4]
        rows = imagined_rows(synth, data, real, picks)
    given = "view and the proprioception" if meta.proprio_dim else "view alone"
    iterations = meta.extra.get("iterations")
    trained = f"\nby a NeRF of {iterations:,} iterations ({args.checkpoint})" if iterations else ""
    title = f"{meta.task}: true (top) and imagined from the {args.real_view} {given} (bottom){trained}"
    print(true_vs_imagined_figure(rows, [names[i] for i in picks], args.out, title))
