"""The figures a run draws of itself as it trains: its return curve, the world model's open-loop
filmstrip, captioned episode frames, and a NeRF run's held-out curve."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from viewimag.plotting import pyplot, save


def return_curve(metrics: list[dict], out: str | Path, title: str = "", prefill_policy: str = "random",
                 baselines: dict[str, float] | None = None) -> Path:
    """Train and test return against environment steps, with the mean return of the prefill
    episodes (the ``prefill_policy``'s) and the ``baselines`` ({label: return}) as reference lines."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    train = [(m["step"], m["train/return"]) for m in metrics if "train/return" in m and not m.get("train/prefill")]
    prefill = [m["train/return"] for m in metrics if m.get("train/prefill")]
    test = [(m["step"], m["test/return"], m.get("test/return_std", 0.0)) for m in metrics if "test/return" in m]
    if train:
        s, r = np.array(train).T
        ax.plot(s, r, ".", color="tab:blue", alpha=0.35, label="train episodes (exploring)")
    if test:
        s, r, sd = np.array(test).T
        ax.plot(s, r, "o-", color="tab:red", label="test (deterministic actor)")
        ax.fill_between(s, r - sd, r + sd, color="tab:red", alpha=0.15)
    if prefill:
        ax.axhline(float(np.mean(prefill)), color="gray", ls="--",
                   label=f"{prefill_policy} policy, prefill ({len(prefill)} episodes)")
    for (label, value), color in zip((baselines or {}).items(), ("black", "tab:green", "tab:purple"), strict=False):
        ax.axhline(value, color=color, ls=":", label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, out)


def heldout_curve(runs: dict[str, list[dict]], out: str | Path, goal: float = 3.0) -> Path:
    """The NeRF's held-out moving-pixel gain over the mean image against training iterations, one colour per
    run ({label: metrics}): the mean over viewpoints (solid) and the weakest viewpoint (dashed), with the goal."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (label, metrics), color in zip(runs.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"],
                                       strict=False):
        rows = heldout_rows(metrics)
        if rows:
            it = np.array(sorted(rows))
            mean, low = np.array([rows[i] for i in it]).T
            ax.plot(it, mean, "o-", color=color, label=f"{label}: mean over viewpoints")
            ax.plot(it, low, "s--", color=color, alpha=0.7, label=f"{label}: weakest viewpoint")
    ax.axhline(goal, color="gray", ls=":", label=f"goal (+{goal:g} dB on every viewpoint)")
    ax.set_xlabel("training iteration")
    ax.set_ylabel("moving-pixel gain (dB)")
    ax.set_title("held-out moving-pixel PSNR of the NeRF over the mean image's", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, out)


def heldout_rows(metrics: list[dict]) -> dict[int, tuple[float, float]]:
    """{iteration: (mean gain, weakest viewpoint's gain)} of a NeRF run's held-out scores."""
    return {m["iteration"]: (m["heldout_gain_mean"], m["heldout_gain_min"]) for m in metrics
            if "heldout_gain_mean" in m}


def filmstrip(true: np.ndarray, pred: np.ndarray, stride: int = 3) -> np.ndarray:
    """Rows of true, predicted and |error| frames for sequences (B, T, V, H, W, 3) uint8; the views
    of a step are stacked vertically. One (H', W', 3) uint8 picture."""
    rows = []
    for b in range(true.shape[0]):
        t, p = true[b, ::stride], pred[b, ::stride]
        err = np.abs(t.astype(np.int16) - p.astype(np.int16)).astype(np.uint8)
        for x in (t, p, err):  # (T, V, H, W, 3) -> (V*H, T*W, 3)
            rows.append(np.concatenate(np.concatenate(list(x), 2), 0))
    return np.concatenate(rows, 0)


def label_frames(frames: np.ndarray, labels: list[str], scale: int = 2) -> np.ndarray:
    """Frames (T, H, W, 3) uint8 enlarged ``scale`` times with a caption strip under each."""
    from PIL import Image, ImageDraw

    out = []
    for frame, label in zip(frames, labels, strict=True):
        img = Image.fromarray(frame).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST)
        canvas = Image.new("RGB", (img.width, img.height + 14), "white")
        canvas.paste(img, (0, 0))
        ImageDraw.Draw(canvas).text((3, img.height + 1), label, fill="black")
        out.append(np.asarray(canvas))
    return np.stack(out)


def eval_baselines(run_dir: Path) -> dict[str, float]:
    """{label: mean return} of the baseline policies evaluated on a run (``eval --policy P``)."""
    out = {}
    for path in sorted(run_dir.glob("eval-*.json")):
        r = json.loads(path.read_text())
        out[f"{r['policy']} policy, test episodes ({r['episodes']})"] = r["return_mean"]
    return out


def plot_run(run_dir: Path, metrics: list[dict], prefill_policy: str) -> Path:
    """The run's returns.png, with the baselines evaluated on it."""
    return return_curve(metrics, run_dir / "returns.png", str(run_dir), prefill_policy, eval_baselines(run_dir))
