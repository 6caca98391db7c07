"""Pictures of the viewpoint policy at work: the critic's value of every candidate viewpoint next
to its imagined view, and the policy's choice."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from viewimag.analysis.views import pyplot, save


def viewpoint_figure(rows: list[dict], names: list[str], out: str | Path, title: str = "") -> Path:
    """``rows``: per state ``t``, ``real`` (H, W, 3), ``imagined`` (N, H, W, 3), ``values`` (N,),
    ``probs`` (N,). The policy's choice is framed in red, the critic's best candidate in green."""
    plt = pyplot()
    N = len(names)
    fig, axes = plt.subplots(len(rows), N + 1, figsize=(1.05 * (N + 1), 1.45 * len(rows)), squeeze=False)
    for r, row in enumerate(rows):
        ax = axes[r, 0]
        ax.imshow(row["real"])
        ax.set_title(f"real, t={row['t']}", fontsize=7)
        choice, best = int(np.argmax(row["probs"])), int(np.argmax(row["values"]))
        for i in range(N):
            ax = axes[r, i + 1]
            ax.imshow(row["imagined"][i])
            ax.set_title(f"{names[i]}\nV={row['values'][i]:.2f} π={row['probs'][i]:.2f}", fontsize=6)
            for spine in ax.spines.values():
                spine.set_visible(i in (choice, best))
                spine.set_color("red" if i == choice else "limegreen")
                spine.set_linewidth(2.5)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(title + "\nred: the policy's choice; green: the critic's best candidate", fontsize=8)
    fig.tight_layout()
    return save(fig, out)
