"""Pictures of the viewpoint policy at work: the critic's value of every candidate viewpoint next
to its imagined view, and the policy's choice; and how its choices changed over a run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from viewimag.plotting import pyplot, save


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


def choice_phases(metrics: list[dict], phases: int = 10) -> tuple[list[str], list[tuple[int, int]], np.ndarray]:
    """How often each candidate was chosen in consecutive phases of a run's training episodes (the
    prefill's choices, uniform by construction, left out): the candidates' names, each phase's first
    and last environment step, and the shares (phases, N), each row the mean of its episodes'
    ``viewpoint/chosen/*``. The episodes are split into ``phases`` groups of (nearly) equal count."""
    rows = [m for m in metrics if any(k.startswith("viewpoint/chosen/") for k in m) and not m.get("train/prefill")]
    if not rows:
        return [], [], np.zeros((0, 0))
    names = [k.removeprefix("viewpoint/chosen/") for k in rows[0] if k.startswith("viewpoint/chosen/")]
    groups = np.array_split(np.arange(len(rows)), min(phases, len(rows)))  # none empty
    shares = np.array([[np.mean([rows[i][f"viewpoint/chosen/{n}"] for i in g]) for n in names] for g in groups])
    return names, [(rows[g[0]]["step"], rows[g[-1]]["step"]) for g in groups], shares


def choices_figure(metrics: list[dict], title: str = ""):
    """A matplotlib figure of π's choices over a run: the share of each candidate per phase of training
    (:func:`choice_phases`); and, where a policy learns, its entropy on the value-learning states, the
    entropy of each episode's choices, and how often its most likely candidate is the critic's best.
    None for a run without view-imagination or with only prefill episodes."""
    names, spans, shares = choice_phases(metrics)
    if not names:
        return None
    learn = [m for m in metrics if "viewpoint/policy_entropy" in m]
    plt = pyplot()
    fig, axes = plt.subplots(1, 2 if learn else 1, figsize=(11 if learn else 5.5, 3.2), squeeze=False)
    a = axes[0, 0]
    im = a.imshow(shares, aspect="auto", cmap="viridis", vmin=0)
    a.set_xticks(range(len(names)), names, rotation=90, fontsize=6)
    a.set_yticks(range(len(spans)), [f"{lo / 1000:.1f}k-{hi / 1000:.1f}k" for lo, hi in spans], fontsize=6)
    a.set_ylabel("training episodes (env steps)", fontsize=7)
    a.set_title("share of steps at each viewpoint (prefill left out)", fontsize=8)
    fig.colorbar(im, ax=a, fraction=0.04)
    if learn:
        b = axes[0, 1]
        b.plot([m["step"] for m in learn], [m["viewpoint/policy_entropy"] for m in learn], lw=1,
               label="π's entropy (value-learning states)")
        episodes = [m for m in metrics if "viewpoint/episode_entropy" in m and not m.get("train/prefill")]
        b.plot([m["step"] for m in episodes], [m["viewpoint/episode_entropy"] for m in episodes], ".", ms=3,
               label="entropy of an episode's choices")
        b.axhline(np.log(len(names)), color="gray", ls="--", lw=1, label="uniform")
        b.set_xlabel("environment steps")
        b.set_ylabel("nats")
        agree = [m for m in learn if "viewpoint/agreement" in m]
        if agree:
            c = b.twinx()
            c.plot([m["step"] for m in agree], [m["viewpoint/agreement"] for m in agree], color="tab:red", lw=1,
                   alpha=0.7)
            c.axhline(1 / len(names), color="tab:red", ls=":", lw=1)
            c.set_ylim(0, 1)
            c.set_ylabel("π's argmax = critic's best (red; dotted: chance)", fontsize=7)
        b.legend(fontsize=6, loc="lower left")
        b.set_title("the viewpoint policy", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
